"""Executors: map a picklable function over argument tuples, results in completion order."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterable, Protocol, Sequence

from capo.grid.config import ConfigError


class Executor(Protocol):
    def map_unordered(self, fn: Callable[..., Any], items: Sequence[tuple[Any, ...]]) -> Iterable[Any]: ...

    def close(self) -> None: ...


class LocalExecutor:
    """In-process for one worker (episode progress shown), else a spawn process pool."""

    def __init__(self, workers: int = 1) -> None:
        self.workers = max(1, workers)

    @property
    def in_process(self) -> bool:
        return self.workers == 1

    def map_unordered(self, fn: Callable[..., Any], items: Sequence[tuple[Any, ...]]) -> Iterable[Any]:
        if self.in_process:
            for args in items:
                yield fn(*args)
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(fn, *args) for args in items]
            for fut in as_completed(futures):
                yield fut.result()

    def close(self) -> None:
        return None


class RayExecutor:
    """Ray tasks on a local Ray started here, or on an existing cluster (``address``)."""

    in_process = False

    def __init__(self, workers: int = 1, address: str | None = None) -> None:
        try:
            import ray
        except ImportError as exc:  # an optional extra
            raise ImportError('the Ray executor needs the ray extra: pip install -e ".[ray]"') from exc
        self.ray = ray
        self.started_here = not ray.is_initialized()
        if self.started_here:
            kwargs: dict[str, Any] = {"address": address} if address else {"num_cpus": max(1, workers)}
            root = str(Path(__file__).resolve().parents[2])
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False,
                     runtime_env={"env_vars": {"PYTHONPATH": root}}, **kwargs)

    def map_unordered(self, fn: Callable[..., Any], items: Sequence[tuple[Any, ...]]) -> Iterable[Any]:
        remote = self.ray.remote(num_cpus=1)(fn)
        pending = [remote.remote(*args) for args in items]
        while pending:
            done, pending = self.ray.wait(pending, num_returns=1)
            yield self.ray.get(done[0])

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


__all__ = ["Executor", "LocalExecutor", "RayExecutor", "EXECUTORS", "make_executor"]
