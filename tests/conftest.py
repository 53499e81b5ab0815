"""Fixtures shared by every test folder.

Plain helpers live in importable modules beside this file (``tests/scenes.py``, ``tests/stores.py``);
pytest puts ``tests/`` on the path (``pythonpath`` in pyproject.toml).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import pytest
from stores import SmokeStore, run_smoke_grid

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

PLUGINS = Path(__file__).parent / "plugins"


@contextmanager
def installed_package(source: Path, workdir: Path) -> Iterator[str]:
    """pip-install the package at ``source`` for the duration; yields its distribution name.

    A copy is built in ``workdir`` (never in the checkout, which must stay clean); it is
    uninstalled afterwards, so later tests see the registries without it.
    """
    name = tomllib.loads((source / "pyproject.toml").read_text())["project"]["name"]
    build = workdir / source.name
    shutil.copytree(source, build, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", str(build)],
                   check=True, cwd=build)
    try:
        yield name
    finally:
        subprocess.run([sys.executable, "-m", "pip", "uninstall", "-q", "-y", name], check=False)


@pytest.fixture(scope="module")
def install_plugin(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[[str | Path], str]]:
    """``install_plugin("capo_crossing_scenario")`` (a package of tests/plugins/) or a path:
    installs it until the end of the test module; returns its distribution name."""
    with ExitStack() as stack:
        def install(package: str | Path) -> str:
            source = Path(package) if Path(package).is_absolute() else PLUGINS / str(package)
            return stack.enter_context(installed_package(source, tmp_path_factory.mktemp("plugin")))

        yield install


@pytest.fixture(scope="session")
def smoke_store(tmp_path_factory: pytest.TempPathFactory) -> SmokeStore:
    """The smoke grid, run once by ``capo grid`` for every test that needs a finished store.

    Read it in place; copy it (``stores.copy_store``) before anything writes to it.
    """
    return run_smoke_grid(tmp_path_factory.mktemp("smoke") / "store")
