"""Run one function over many jobs, in this process or a spawn pool, with an optional progress bar."""
from __future__ import annotations

import multiprocessing as mp
from typing import Callable, Iterator, Sequence, TypeVar

J = TypeVar("J")
R = TypeVar("R")


def run_jobs(fn: Callable[[J], R], jobs: Sequence[J], workers: int, progress: bool,
             label: str) -> Iterator[R]:
    """Yield ``fn(job)`` for every job as each finishes (any order when ``workers > 1``).

    ``fn`` must be a module-level function (the pool pickles it). Closing the generator early
    stops the pool, so a caller may bail out at the first bad result.
    """
    if not jobs:
        return
    bar = task = None
    if progress:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn
        bar = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                       TimeElapsedColumn(), console=Console(stderr=True))
        bar.start()
        task = bar.add_task(label, total=len(jobs))
    try:
        if workers == 1 or len(jobs) == 1:
            for job in jobs:
                result = fn(job)
                if bar:
                    bar.advance(task)
                yield result
        else:
            ctx = mp.get_context("spawn")      # safe with threads (torch) in the parent
            with ctx.Pool(min(workers, len(jobs))) as pool:
                for result in pool.imap_unordered(fn, jobs):
                    if bar:
                        bar.advance(task)
                    yield result
    finally:
        if bar:
            bar.stop()
