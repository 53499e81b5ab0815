"""Executors: map a picklable function over argument tuples, results in completion order.

A task runs in a worker process (a local one, or a Ray worker), so a plugin that hangs or
kills its process fails that task and nothing else: a task past its time limit has its worker
killed, a worker that dies is replaced, and either comes back as a :class:`TaskFailure`. Inside
a task, :func:`report_stage` and :func:`report_progress` send the driver the task's current
stage (named in a failure) and its finished episodes (the progress bar).
"""

from __future__ import annotations

import os
import pickle
import signal
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Protocol, Sequence

from capo.grid.config import ConfigError

POLL_S = 0.5  # [s] how often the driver looks at the clock and at Ray's event log while tasks run


@dataclass(frozen=True)
class TaskFailure:
    """What a task gives back when it returns nothing."""

    reason: Literal["timeout", "died", "raised"]  # past its time limit / its worker process died / it raised
    message: str  # one line saying what happened
    stage: str | None = None  # the last stage the task reported (report_stage); None before its first
    detail: str = ""  # the traceback of a task that raised


Outcome = tuple[int, Any]  # (index into the items, the task's return value or a TaskFailure)


class Executor(Protocol):
    def map_unordered(self, fn: Callable[..., Any], items: Sequence[tuple[Any, ...]], limit_s: float = 0.0,
                      on_progress: Callable[[int], None] | None = None) -> Iterator[Outcome]: ...

    def close(self) -> None: ...


# ----------------------------------------------------------------------------- inside a task

_reporter: Callable[[str, Any], None] | None = None  # set in a worker while it runs a task


def report_stage(stage: str) -> None:
    """Tell the driver the running task entered ``stage`` (e.g. "train", "eval"); a no-op outside a task."""
    if _reporter is not None:
        _reporter("stage", stage)


def report_progress(n: int = 1) -> None:
    """Tell the driver the running task finished ``n`` more episodes; a no-op outside a task."""
    if _reporter is not None:
        _reporter("progress", n)


def _limit_failure(limit_s: float, stage: str | None) -> TaskFailure:
    return TaskFailure("timeout", f"ran past the grid's time limit of {limit_s:g} s (cell_timeout_s); "
                                  "its worker process was killed", stage)


def _death_message(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        how = f"was killed by {name}"
    else:
        how = f"exited with status {exitcode}"
    return (f"lost its worker process, which {how} (a crash in native code, the out-of-memory killer, "
            "or a plugin that ended its own process)")


# ----------------------------------------------------------------------------- local worker processes

def _watch_parent(parent_pid: int) -> None:
    """End this worker when the driver is gone (killed), so no orphan keeps computing."""
    while True:
        time.sleep(1.0)
        if os.getppid() != parent_pid:
            os._exit(1)


def _worker_main(conn: Any, parent_pid: int) -> None:
    """A local worker: run ``(fn, args)`` tasks from ``conn`` until an empty message or the driver closes the pipe.

    Sends ``("started", None)``, then any ``("stage" | "progress", value)``, then ``("done", result)``
    or ``("raised", traceback)``.
    """
    global _reporter
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's: it stops the workers
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()

    def send(kind: str, value: Any) -> None:
        conn.send((kind, value))

    _reporter = send
    while True:
        try:
            blob = conn.recv_bytes()
        except EOFError:
            return
        if not blob:  # the driver's "stop"
            return
        conn.send(("started", None))
        try:
            fn, args = pickle.loads(blob)  # imports the task's modules: their errors are the task's
            conn.send(("done", fn(*args)))
        except Exception:  # noqa: BLE001 - a task's exception goes back to the driver as its outcome
            conn.send(("raised", traceback.format_exc()))


class _Worker:
    """One local worker process and the driver's end of its pipe."""

    def __init__(self, ctx: Any) -> None:
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, os.getpid()), name="capo-grid-worker")
        self.process.start()
        child.close()
        self.task: int | None = None  # index of the running task
        self.started: float | None = None  # time.monotonic() when it started it
        self.stage: str | None = None

    def kill(self) -> None:
        self.process.kill()
        self.process.join()
        self.conn.close()


class LocalExecutor:
    """``workers`` spawned worker processes, kept for the whole grid; ``workers=0`` runs each task here.

    In this process (``workers=0``) there is no time limit and a plugin that ends its process
    ends the grid: for a debugger, or a planner registered in-process (``register_planner``).
    """

    def __init__(self, workers: int = 1) -> None:
        if workers < 0:
            raise ValueError(f"workers must be >= 0 (0 = in this process), got {workers}")
        self.workers = workers
        self._idle: list[_Worker] = []

    @property
    def in_process(self) -> bool:
        return self.workers == 0

    def map_unordered(self, fn: Callable[..., Any], items: Sequence[tuple[Any, ...]], limit_s: float = 0.0,
                      on_progress: Callable[[int], None] | None = None) -> Iterator[Outcome]:
        """Run ``fn(*args)`` for every item; yield ``(index, result or TaskFailure)`` as tasks finish.

        ``limit_s`` [s] (0 = none) bounds each task from its start in its worker.
        """
        if self.in_process:
            yield from self._here(fn, items, on_progress)
            return
        import multiprocessing as mp
        from multiprocessing.connection import wait

        ctx = mp.get_context("spawn")
        pending = deque(enumerate(items))
        busy: list[_Worker] = []
        try:
            while pending or busy:
                while pending and len(busy) < self.workers:
                    worker = self._take_idle() or _Worker(ctx)
                    index, args = pending.popleft()
                    worker.task, worker.started, worker.stage = index, None, None
                    try:
                        worker.conn.send((fn, args))
                    except Exception as exc:  # noqa: BLE001 - e.g. unpicklable arguments: that task fails
                        self._idle.append(worker)
                        yield index, TaskFailure("raised", f"could not be sent to a worker: {exc}")
                        continue
                    busy.append(worker)
                ready = set(wait([w.conn for w in busy] + [w.process.sentinel for w in busy],
                                 timeout=self._wait_s(busy, limit_s)))
                for worker in list(busy):
                    outcome = self._drain(worker, worker.conn in ready or worker.process.sentinel in ready,
                                          on_progress)
                    if outcome is None and limit_s > 0 and worker.started is not None \
                            and time.monotonic() - worker.started > limit_s:
                        worker.kill()
                        outcome = (worker.task, _limit_failure(limit_s, worker.stage))
                    if outcome is not None:
                        busy.remove(worker)
                        if worker.process.is_alive():
                            self._idle.append(worker)
                        yield outcome
        finally:
            for worker in busy:  # abandoned mid-grid (an error or Ctrl-C in the driver)
                worker.kill()

    def _take_idle(self) -> _Worker | None:
        """A live idle worker (one that died between tasks is dropped), or None."""
        while self._idle:
            worker = self._idle.pop()
            if worker.process.is_alive():
                return worker
            worker.kill()
        return None

    @staticmethod
    def _wait_s(busy: Sequence[_Worker], limit_s: float) -> float | None:
        if limit_s <= 0:
            return None
        now = time.monotonic()
        left = [w.started + limit_s - now for w in busy if w.started is not None]
        return max(0.0, min(left, default=POLL_S)) + 0.01

    @staticmethod
    def _drain(worker: _Worker, ready: bool, on_progress: Callable[[int], None] | None) -> Outcome | None:
        """Read ``worker``'s messages; its task's outcome once it finished or died, else None."""
        if not ready:
            return None
        try:
            while worker.conn.poll():
                kind, value = worker.conn.recv()
                if kind == "started":
                    worker.started = time.monotonic()
                elif kind == "stage":
                    worker.stage = value
                elif kind == "progress":
                    if on_progress is not None:
                        on_progress(value)
                elif kind == "done":
                    return worker.task, value
                elif kind == "raised":
                    return worker.task, TaskFailure("raised", value.strip().splitlines()[-1], worker.stage, value)
        except (EOFError, OSError):
            pass  # the pipe closed: the process is dead, told below
        if worker.process.is_alive():
            return None
        worker.process.join()
        failure = TaskFailure("died", _death_message(worker.process.exitcode), worker.stage)
        worker.conn.close()
        return worker.task, failure

    @staticmethod
    def _here(fn: Callable[..., Any], items: Sequence[tuple[Any, ...]],
              on_progress: Callable[[int], None] | None) -> Iterator[Outcome]:
        global _reporter
        stage: list[str | None] = [None]

        def reporter(kind: str, value: Any) -> None:
            if kind == "stage":
                stage[0] = value
            elif kind == "progress" and on_progress is not None:
                on_progress(value)

        for index, args in enumerate(items):
            stage[0], _reporter = None, reporter
            try:
                outcome: Any = fn(*args)
            except Exception:  # noqa: BLE001 - the task's outcome, as from a worker
                tb = traceback.format_exc()
                outcome = TaskFailure("raised", tb.strip().splitlines()[-1], stage[0], tb)
            finally:
                _reporter = None
            yield index, outcome

    def close(self) -> None:
        """Stop the worker processes."""
        for worker in self._idle:
            try:
                worker.conn.send_bytes(b"")
            except OSError:
                pass
        for worker in self._idle:
            worker.process.join(timeout=5.0)
            if worker.process.is_alive():
                worker.kill()
        self._idle = []


# ----------------------------------------------------------------------------- Ray

class _EventLog:
    """A Ray actor collecting the running tasks' ``(key, kind, value)`` reports for the driver to drain."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, Any]] = []

    def record(self, key: str, kind: str, value: Any) -> None:
        self.events.append((key, kind, value))

    def drain(self) -> list[tuple[str, str, Any]]:
        events, self.events = self.events, []
        return events


def _ray_task(events: Any, key: str, fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
    """``fn(*args)`` in a Ray worker, its reports sent to the ``events`` actor under ``key``."""
    global _reporter
    from ray import get as ray_get

    stage: list[str | None] = [None]

    def send(kind: str, value: Any) -> None:
        ref = events.record.remote(key, kind, value)
        if kind == "stage":
            stage[0] = value
        if kind != "progress":  # a task that dies next must have told its stage first
            ray_get(ref)

    _reporter = send
    try:
        send("started", None)
        return fn(*args)
    except Exception:  # noqa: BLE001 - the task's outcome, as from a local worker
        tb = traceback.format_exc()
        return TaskFailure("raised", tb.strip().splitlines()[-1], stage[0], tb)
    finally:
        _reporter = None


class RayExecutor:
    """Ray tasks on a local Ray started here, or on an existing cluster (``address``)."""

    def __init__(self, workers: int = 1, address: str | None = None) -> None:
        try:
            import ray
        except ImportError as exc:  # an optional extra
            raise ImportError('the Ray executor needs the ray extra: pip install -e ".[ray]"') from exc
        self.ray = ray
        self.started_here = not ray.is_initialized()
        if self.started_here:
            kwargs: dict[str, Any] = {"address": address} if address else {"num_cpus": max(1, workers)}
            # The workers import what this process can: the checkout, then this process's PYTHONPATH.
            path = os.pathsep.join(p for p in (str(Path(__file__).resolve().parents[2]),
                                               os.environ.get("PYTHONPATH")) if p)
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False,
                     runtime_env={"env_vars": {"PYTHONPATH": path}}, **kwargs)
        # No retry of a task whose worker died: a plugin that crashes would crash again; the failure is
        # recorded and the next run of the grid retries the cell.
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        self._events = ray.remote(num_cpus=0)(_EventLog).remote()
        self._calls = 0

    def map_unordered(self, fn: Callable[..., Any], items: Sequence[tuple[Any, ...]], limit_s: float = 0.0,
                      on_progress: Callable[[int], None] | None = None) -> Iterator[Outcome]:
        """As :meth:`LocalExecutor.map_unordered`; a task's clock starts when a Ray worker starts it."""
        ray = self.ray
        self._calls += 1
        call = str(self._calls)
        refs = {self._remote.remote(self._events, f"{call}:{i}", fn, args): i for i, args in enumerate(items)}
        started: dict[int, float] = {}
        stages: dict[int, str] = {}
        try:
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=POLL_S)
                for key, kind, value in ray.get(self._events.drain.remote()):
                    source, index = key.split(":")
                    if source != call:
                        continue
                    if kind == "started":
                        started[int(index)] = time.monotonic()
                    elif kind == "stage":
                        stages[int(index)] = value
                    elif kind == "progress" and on_progress is not None:
                        on_progress(value)
                for ref in ready:
                    index = refs.pop(ref)
                    yield index, self._get(ref, stages.get(index))
                now = time.monotonic()
                for ref, index in list(refs.items()):
                    if limit_s > 0 and index in started and now - started[index] > limit_s:
                        ray.cancel(ref, force=True)  # ends the worker process running it
                        del refs[ref]
                        yield index, _limit_failure(limit_s, stages.get(index))
        finally:
            for ref in refs:  # abandoned mid-grid
                ray.cancel(ref, force=True)

    def _get(self, ref: Any, stage: str | None) -> Any:
        from ray import exceptions as rx

        try:
            return self.ray.get(ref)
        except rx.RayTaskError as exc:  # the task raised: its own traceback
            text = str(exc)
            return TaskFailure("raised", text.strip().splitlines()[-1], stage, text)
        except rx.RayError as exc:  # the worker (or its node) died: crashed, out of memory, killed
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            return TaskFailure("died", f"lost its Ray worker process ({type(exc).__name__}: {first})", stage)

    def close(self) -> None:
        if self.started_here:
            self.ray.shutdown()


EXECUTORS = ("local", "ray")


def make_executor(kind: str, workers: int, address: str | None = None) -> LocalExecutor | RayExecutor:
    if kind == "local":
        return LocalExecutor(workers)
    if kind == "ray":
        return RayExecutor(workers, address)
    raise ConfigError(f"unknown executor {kind!r}; known executors: {', '.join(EXECUTORS)}")


__all__ = ["Executor", "LocalExecutor", "RayExecutor", "EXECUTORS", "TaskFailure", "make_executor", "report_progress",
           "report_stage"]
