"""Executor tasks (module-level, so a worker process can import them) for tests of capo.grid.executors."""

from __future__ import annotations

import os
import signal
import time
from typing import Any, Callable

from capo.grid.executors import report_progress, report_stage


def square(x: int) -> int:
    return x * x


def hang(stage: str) -> None:
    """Report ``stage``, then hang."""
    report_stage(stage)
    time.sleep(600.0)


def die(stage: str) -> None:
    """Report ``stage``, then SIGKILL this process."""
    report_stage(stage)
    os.kill(os.getpid(), signal.SIGKILL)


def fail(stage: str) -> None:
    report_stage(stage)
    raise RuntimeError(f"failed in {stage}")


def episodes(n: int) -> int:
    """Report ``n`` finished episodes, one at a time; returns ``n``."""
    for _ in range(n):
        report_progress(1)
    return n


def run(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)``: one function to map over a list of different tasks."""
    return fn(*args)
