"""Worker processes for the offline data tools (the FR3 recorder, the cloud builder).

Both split their work into independent episodes, run them in a pool of processes and write the
results in order in the calling process, so that their output does not depend on the number of
workers. ``multiprocessing.Pool.imap`` keeps the order too, but submits every task at once and
buffers results without bound (an FR3 episode's frames are ~50 MB); :func:`ordered_results` keeps
at most ``ahead`` tasks per worker in flight.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator


def default_workers(cap: int = 4) -> int:
    """The visible cores (CPU affinity, not the machine's count), at most ``cap``."""
    return max(1, min(len(os.sched_getaffinity(0)), cap))


@contextlib.contextmanager
def ordered_results(fn: Callable, tasks: Iterable[tuple], workers: int, ahead: int = 2) -> Iterator[Iterator]:
    """``fn(*task)`` for every task, computed by ``workers`` spawned processes and yielded in the
    tasks' order, with at most ``ahead * workers`` tasks submitted and not yet read. ``fn`` must be
    importable by the workers (a module-level function). A task's exception is raised where its
    result is read. Leaving the context terminates the workers (the unread tasks are dropped)."""
    # spawn, not fork: a forked child would inherit the caller's GL contexts and threads
    with multiprocessing.get_context("spawn").Pool(workers) as pool:

        def results() -> Iterator:
            todo = iter(tasks)
            pending: deque = deque()
            while True:
                while len(pending) < ahead * workers and (task := next(todo, None)) is not None:
                    pending.append(pool.apply_async(fn, task))
                if not pending:
                    return
                yield pending.popleft().get()

        yield results()
