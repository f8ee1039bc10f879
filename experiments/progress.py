"""A progress bar for long experiments: rich's on a terminal, one plain line per step elsewhere."""

from __future__ import annotations

import sys
from types import TracebackType
from typing import Any

__all__ = ["Progress"]


class Progress:
    """``with Progress(total, "points") as bar: bar.advance(done, "what just finished")``.

    A bar is also the callback ``fdi.api``'s experiments take, ``bar(done, total, what)``:
    ``total`` may be unknown until the work starts.
    """

    def __init__(self, total: int, unit: str) -> None:
        self.total = total
        self.unit = unit
        self._rich: Any = None
        self._task: Any = None

    def __enter__(self) -> Progress:
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
            from rich.progress import Progress as RichProgress

            self._rich = RichProgress(
                TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                TextColumn("eta"), TimeRemainingColumn(), console=Console(stderr=True), transient=False,
            )  # fmt: skip
            self._rich.start()
            self._task = self._rich.add_task(self.unit, total=self.total)
        return self

    def __call__(self, done: int, total: int, what: str) -> None:
        self.total = total
        self.advance(done, what)

    def advance(self, done: int, what: str) -> None:
        if self._rich is not None and self._task is not None:
            self._rich.update(self._task, completed=done, total=self.total)
            self._rich.console.print(f"  {what}", highlight=False)
        else:
            sys.stderr.write(f"[{done}/{self.total} {self.unit}] {what}\n")
            sys.stderr.flush()

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None) -> None:
        if self._rich is not None:
            self._rich.stop()
