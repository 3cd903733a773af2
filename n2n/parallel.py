"""Run one function over many jobs, in this process or a spawn pool, with an optional progress bar."""
from __future__ import annotations

import multiprocessing as mp
from typing import Callable, Iterator, Sequence, TypeVar

from n2n.progress import progress_bar

J = TypeVar("J")
R = TypeVar("R")


def run_jobs(fn: Callable[[J], R], jobs: Sequence[J], workers: int, progress: bool,
             label: str) -> Iterator[R]:
    """Yield ``fn(job)`` for every job as each finishes (any order when ``workers > 1``), with a
    bar on a terminal when ``progress`` (n2n.progress).

    ``fn`` must be a module-level function (the pool pickles it). Closing the generator early
    stops the pool, so a caller may bail out at the first bad result.
    """
    if not jobs:
        return
    with progress_bar(label, total=len(jobs), enabled=progress) as bar:
        if workers == 1 or len(jobs) == 1:
            for job in jobs:
                result = fn(job)
                bar.advance()
                yield result
        else:
            ctx = mp.get_context("spawn")      # safe with threads (torch) in the parent
            with ctx.Pool(min(workers, len(jobs))) as pool:
                for result in pool.imap_unordered(fn, jobs):
                    bar.advance()
                    yield result
