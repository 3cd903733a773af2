"""Progress bars for the long commands: rich on stderr with elapsed time and an ETA.

A bar shows only where someone watches: stderr is a terminal and the user did not pass
``--no-progress``. Elsewhere (logs, pipes, CI, tests) a command prints its results alone. Library
functions take a ``Bar`` and advance it; ``NO_BAR`` (their default) does nothing, so they never
decide about terminals themselves. Training keeps Lightning's own bar (n2n.runner.trainer).

    with progress_bar("sim", total=20, enabled=not args.no_progress) as bar:
        for episode in episodes:
            ...
            bar.advance()
"""
from __future__ import annotations

import argparse
import contextlib
import sys
from typing import Any, Iterator

NO_PROGRESS_HELP = "no progress bar (there is none anyway when stderr is not a terminal)"


def add_progress_flag(parser: argparse.ArgumentParser) -> None:
    """The ``--no-progress`` option every long command takes."""
    parser.add_argument("--no-progress", action="store_true", help=NO_PROGRESS_HELP)


def shows(enabled: bool = True) -> bool:
    """Whether a bar would show: asked for and stderr is a terminal."""
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(enabled and isatty is not None and isatty())


class Bar:
    """One task of a rich ``Progress`` (or nothing, when ``progress`` is None)."""

    def __init__(self, progress: Any = None, task: Any = None, redraw: bool = False):
        self._progress, self._task = progress, task
        self._redraw = redraw   # steady bars draw on each change, there being no refresh thread

    @property
    def shown(self) -> bool:
        return self._progress is not None

    def advance(self, n: float = 1) -> None:
        if self._progress is not None:
            self._progress.update(self._task, advance=n, refresh=self._redraw)

    def set_total(self, total: float | None) -> None:
        """The amount of work, once the function doing it knows (e.g. the samples of a split)."""
        if self._progress is not None:
            self._progress.update(self._task, total=total, refresh=self._redraw)

    def describe(self, text: str) -> None:
        """What is being done now (e.g. which run of several)."""
        if self._progress is not None:
            self._progress.update(self._task, description=text, refresh=self._redraw)


NO_BAR = Bar()


@contextlib.contextmanager
def progress_bar(description: str, total: float | None = None, enabled: bool = True, *,
                 steady: bool = False) -> Iterator[Bar]:
    """A bar on stderr while the block runs, when ``shows(enabled)``; else ``NO_BAR``.

    ``total`` None: unknown until ``bar.set_total``. While the bar is live, lines printed to
    stdout or stderr appear above it. ``steady``: no refresh thread, the bar redraws only when it
    changes (for timing loops, which a redraw in the middle of a timed step would disturb).
    """
    if not shows(enabled):
        yield NO_BAR
        return
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    columns = (TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn())
    with Progress(*columns, console=Console(file=sys.stderr), auto_refresh=not steady) as progress:
        yield Bar(progress, progress.add_task(description, total=total), redraw=steady)
