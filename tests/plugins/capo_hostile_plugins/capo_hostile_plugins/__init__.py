"""Planners that take down the call they are in: the IDM planner until its ``on_call``-th plan call, then
:class:`SleeperPlanner` sleeps ``sleep_s`` and :class:`KillerPlanner` SIGKILLs its own process.

The count is per planner object; a grid task builds its planner afresh, so in a grid the third
call falls in the first stage that plans: the data collection of a trained cell, the test
episodes of a baseline cell.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import asdict
from typing import Any, ClassVar

from torch import Tensor

from planners.base import PlannerInput
from planners.idm import IDMPlanner


class _HostilePlanner(IDMPlanner):
    name: ClassVar[str]
    on_call: ClassVar[int] = 3  # the plan call that misbehaves

    def spec(self) -> dict[str, Any]:
        return {"name": self.name, "config": asdict(self.config)}

    def compute_plan(self, inp: PlannerInput) -> Tensor:
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls == self.on_call:
            self.misbehave()
        return super().compute_plan(inp)

    def misbehave(self) -> None:
        raise NotImplementedError


class SleeperPlanner(_HostilePlanner):
    """Hangs (sleeps ``sleep_s``) on its third call."""

    name = "hostile_sleeper"
    sleep_s: ClassVar[float] = 600.0

    def misbehave(self) -> None:
        time.sleep(self.sleep_s)


class KillerPlanner(_HostilePlanner):
    """Kills its own process on its third call (as a segfault or the out-of-memory killer would)."""

    name = "hostile_killer"

    def misbehave(self) -> None:
        os.kill(os.getpid(), signal.SIGKILL)
