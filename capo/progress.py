"""Progress display: rich bars on stderr, or nothing when quiet (one module for every command)."""

from __future__ import annotations

from typing import Any


class Progress:
    """Named bars (``add(key, description, total)``, ``advance(key, n)``) and printed lines.

    A context manager; with ``enabled=False`` every call is a no-op, so callers never branch.
    """

    def __init__(self, enabled: bool = True, first: tuple[str, int] | None = None) -> None:
        self.enabled = enabled
        self._first = first  # (description, total) of a bar "main" added on entry
        self._tasks: dict[str, Any] = {}

    def __enter__(self) -> Progress:
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as RichProgress

            self.console = Console(stderr=True)
            self._bars = RichProgress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                      TimeElapsedColumn(), console=self.console, transient=True)
            self._bars.__enter__()
            if self._first is not None:
                self.add("main", *self._first)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            self._bars.__exit__(*exc)

    def add(self, key: str, description: str, total: int) -> None:
        if self.enabled:
            self._tasks[key] = self._bars.add_task(description, total=total)

    def advance(self, key: str, n: int = 1) -> None:
        if self.enabled and key in self._tasks:
            self._bars.advance(self._tasks[key], n)

    def print(self, text: str) -> None:
        if self.enabled:
            self.console.print(text)

    def advancer(self, key: str) -> Any:
        """A callback ``f(n)`` advancing bar ``key`` (for ``on_episode_done`` hooks)."""
        return lambda n=1: self.advance(key, n)


def bar(description: str, total: int, quiet: bool = False) -> Progress:
    """One bar under the key ``"main"``: ``with bar("eval", 100) as p: run(..., p.advancer("main"))``."""
    return Progress(enabled=not quiet, first=(description, total))


__all__ = ["Progress", "bar"]
