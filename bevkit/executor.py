"""Per-episode work goes through an Executor, so stages never care where it runs.

`LocalExecutor` is a process pool (libsumo allows one simulation per process); a distributed
executor (e.g. Ray) only has to implement `map_unordered`.
"""
from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Callable, Iterable, Iterator, Protocol, TypeVar

T = TypeVar("T")
R = TypeVar("R")


class Executor(Protocol):
    def map_unordered(self, fn: Callable[[T], R], tasks: Iterable[T]) -> Iterator[tuple[T, R | BaseException]]:
        """Yield (task, result or the exception it raised) as tasks finish, in any order."""
        ...

    def shutdown(self) -> None: ...


class InlineExecutor:
    """Runs tasks one by one in this process (workers = 1: simplest to debug)."""

    def map_unordered(self, fn, tasks):
        for task in tasks:
            try:
                yield task, fn(task)
            except Exception as e:  # a task failure is a result, not the end of the run
                yield task, e

    def shutdown(self) -> None:
        pass


class LocalExecutor:
    """A pool of `workers` processes, started with spawn so no simulator state is inherited."""

    def __init__(self, workers: int):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None

    def map_unordered(self, fn, tasks):
        self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
        pending: dict[Future, object] = {}
        it = iter(tasks)
        for task in it:  # keep the queue short so an interrupt loses little queued work
            pending[self._pool.submit(fn, task)] = task
            if len(pending) >= 2 * self.workers:
                break
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                task = pending.pop(fut)
                exc = fut.exception()
                yield task, (exc if exc is not None else fut.result())
                nxt = next(it, None)
                if nxt is not None:
                    pending[self._pool.submit(fn, nxt)] = nxt

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def make_executor(workers: int) -> Executor:
    return InlineExecutor() if workers == 1 else LocalExecutor(workers)
