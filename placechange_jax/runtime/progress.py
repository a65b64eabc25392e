"""The one progress bar of the project: counts, rate, elapsed and remaining time on stderr.

Every stage that can take more than a few seconds at paper scale (extraction, frame matching,
farthest-point mining, each bank's training chunks, the queries, the run's page) reports through
:func:`progress_bar` or :func:`track`. A bar is drawn only when stderr is a terminal (a log
file, a pipe or pytest's capture see nothing) and ``enabled``; it never changes what a stage
computes. Only one bar is live at a time: a bar opened while another is live stays quiet.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

from rich.console import Console
from rich.errors import LiveError
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

__all__ = ["progress_bar", "shown", "track"]

T = TypeVar("T")

console = Console(stderr=True)


class _RateColumn(ProgressColumn):
    """Items per second, e.g. ``12.3 frames/s``."""

    def __init__(self, unit: str) -> None:
        super().__init__()
        self.unit = unit

    def render(self, task: Any) -> Text:
        speed = task.finished_speed or task.speed
        return Text(f"-- {self.unit}/s" if speed is None else f"{speed:.1f} {self.unit}/s")


def shown(enabled: bool = True) -> bool:
    """Whether a bar would be drawn: ``enabled`` and stderr is a terminal."""
    return bool(enabled) and sys.stderr.isatty()


@contextlib.contextmanager
def progress_bar(
    description: str, total: int, *, completed: int = 0, unit: str = "", enabled: bool = True
) -> Iterator[Callable[[int], None]]:
    """A bar of ``total`` items; yields ``advance(k=1)``.

    Args:
      description: what is counted, e.g. ``"nuisance bank chunks"``.
      total: the number of items.
      completed: items already done (a resumed extraction).
      unit: the items' name for the rate column (``frames`` -> ``frames/s``); none when empty.
      enabled: False keeps the bar quiet whatever the terminal.
    """
    columns: list[Any] = [TextColumn("[bold]{task.description}"), BarColumn(),
                          MofNCompleteColumn()]  # fmt: skip
    columns += [_RateColumn(unit)] if unit else []
    columns += [TimeElapsedColumn(), TimeRemainingColumn()]
    bar = Progress(*columns, console=console, disable=not shown(enabled) or total <= 0)
    try:
        bar.start()
    except LiveError:  # another bar is live (a nested stage): this one stays quiet
        bar = Progress(console=console, disable=True)
    try:
        task = bar.add_task(description, total=total, completed=completed)
        yield lambda k=1: bar.advance(task, k)
    finally:
        bar.stop()


def track(
    items: Iterable[T], description: str, total: int | None = None, *, enabled: bool = True
) -> Iterator[T]:
    """``items`` with a bar advanced after each one (``total`` default ``len(items)``)."""
    n = len(items) if total is None else total  # type: ignore[arg-type]
    with progress_bar(description, n, enabled=enabled) as advance:
        for item in items:
            yield item
            advance()
