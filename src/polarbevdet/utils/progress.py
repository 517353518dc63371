"""Progress bars for long loops: a rich bar with count, rate and ETA, on stderr.

`progress(iterable)` yields the items of `iterable` while a bar advances. When stderr is not a terminal
(CI logs, pipes, pytest capture) the bar is disabled entirely, so that a command's stderr holds only its
messages (one line for a `UserError`). `POLARBEV_PROGRESS=1` forces the bar on, `=0` off.
"""

from __future__ import annotations

import os
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")


def progress_enabled() -> bool:
    """Whether bars are shown: forced by POLARBEV_PROGRESS, else only when stderr is a terminal."""
    forced = os.environ.get("POLARBEV_PROGRESS", "").strip()
    if forced in ("0", "1"):
        return forced == "1"
    try:
        return os.isatty(2)
    except (OSError, ValueError):  # pragma: no cover - closed stderr
        return False


def _make_bar(description: str, total: int | None):
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    class _Rate(TextColumn):
        """Items per second (rich's own speed columns only exist for byte transfers)."""

        def __init__(self) -> None:
            super().__init__("")

        def render(self, task):  # type: ignore[override]
            from rich.text import Text

            speed = task.finished_speed or task.speed
            return Text("?/s" if speed is None else f"{speed:,.0f}/s" if speed >= 10 else f"{speed:.2f}/s",
                        style="progress.data.speed")

    columns = [TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
               _Rate(), TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn()]
    bar = Progress(*columns, console=Console(stderr=True), transient=False)
    task = bar.add_task(description, total=total)
    return bar, task


def progress(iterable: Iterable[T], total: int | None = None, description: str = "") -> Iterator[T]:
    """Iterate `iterable` with a rich progress bar (rate and ETA); silent when not on a terminal.

    `total` defaults to `len(iterable)` when it has one. The bar is closed when the loop ends, breaks
    or raises.
    """
    if total is None:
        try:
            total = len(iterable)  # type: ignore[arg-type]
        except TypeError:
            total = None
    if not progress_enabled():
        yield from iterable
        return
    bar, task = _make_bar(description, total)
    with bar:
        for item in iterable:
            yield item
            bar.advance(task)


class ProgressSteps:
    """A bar advanced by hand, for work that is vectorised in chunks rather than a Python loop.

    with ProgressSteps(total=n, description="boxes") as p:
        ...; p.advance(k)
    """

    def __init__(self, total: int | None, description: str = "") -> None:
        self.total = total
        self.description = description
        self._bar = None
        self._task = None

    def __enter__(self) -> "ProgressSteps":
        if progress_enabled():
            self._bar, self._task = _make_bar(self.description, self.total)
            self._bar.start()
        return self

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.advance(self._task, n)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()
