"""Shared fixtures of the grid tests: the hostile plugin package, installed into a folder of its own."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HOSTILE = Path(__file__).parents[1] / "plugins" / "capo_hostile_plugins"


@pytest.fixture(scope="session")
def hostile_site(tmp_path_factory) -> Path:
    """A folder holding the installed hostile plugin package (its entry points included).

    Installed with ``--target`` rather than into the environment, so only processes that put the
    folder on their path (``hostile_env``; grid workers inherit it) see its planners.
    """
    root = tmp_path_factory.mktemp("hostile")
    source, site = root / "src", root / "site"
    shutil.copytree(HOSTILE, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--target", str(site), str(source)], check=True, cwd=source, capture_output=True)
    return site


@pytest.fixture(scope="session")
def hostile_env(hostile_site) -> dict[str, str]:
    """The environment of a ``capo`` subprocess that finds the hostile plugins."""
    path = os.pathsep.join(p for p in (str(hostile_site), os.environ.get("PYTHONPATH")) if p)
    return {**os.environ, "PYTHONPATH": path}
