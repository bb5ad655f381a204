"""Per-episode work goes through an Executor, so stages never care where it runs.

`LocalExecutor` is a process pool on this machine (libsumo allows one simulation per
process); `RayExecutor` runs the same tasks on a Ray cluster. Which one a command uses is an
`ExecutorSpec`, set for the duration of a command with `using(spec)`; `workers` caps how many
tasks run at once either way.

On Ray, a task's worker writes its episode straight into the dataset folder, which is on a
filesystem every node shares: episodes (Zarr stores of BEV frames, checkpoints' outputs) are
large, a driver that received and wrote them all would be the bottleneck, and the stores'
guarantees hold unchanged (each episode written under a temporary name and renamed, so a
killed worker leaves no half episode; a resumed stage redoes what is missing). Only small
results (a summary row, a drive's score) travel back to the driver.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import pickle
from contextlib import contextmanager
from dataclasses import dataclass
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, Iterator, Protocol, Sequence, TypeVar

from bevkit.failures import task_failure
from bevkit.progress import progress_bar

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


class _Portable:
    """fn, except that an exception the parent could not unpickle comes back as a RuntimeError
    naming it: the socket TraCI client's TraCIException, say, whose class `traci` names
    differently under LIBSUMO_AS_TRACI, would otherwise reach the parent as a PicklingError
    that hides what went wrong."""

    def __init__(self, fn: Callable):
        self.fn = fn

    def __call__(self, task):
        try:
            return self.fn(task)
        except Exception as e:
            try:
                pickle.loads(pickle.dumps(e))
            except Exception:
                raise RuntimeError(f"{type(e).__name__}: {e}") from None
            raise


class LocalExecutor:
    """A pool of `workers` processes, started with spawn so no simulator state is inherited.

    A worker that dies (a simulator crash takes the process with it) breaks the pool: the
    pool is rebuilt and the tasks it held are resubmitted, each at most `retries` times.
    """

    def __init__(self, workers: int, retries: int = 2):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers, self.retries = workers, retries
        self._pool: ProcessPoolExecutor | None = None

    def _new_pool(self) -> ProcessPoolExecutor:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
        return self._pool

    def map_unordered(self, fn, tasks):
        self._new_pool()
        fn = _Portable(fn)
        queue = list(tasks)
        queue.reverse()  # pop() from the end keeps the given order
        tries: dict[int, int] = {}
        pending: dict[Future, object] = {}

        def restart() -> None:  # every pending future is lost with a broken pool: resubmit them
            queue.extend(pending.values())
            pending.clear()
            self._new_pool()

        def fill() -> None:  # a short queue: an interrupt loses little submitted work
            while queue and len(pending) < 2 * self.workers:
                task = queue.pop()
                try:
                    pending[self._pool.submit(fn, task)] = task
                except BrokenProcessPool:  # the pool broke before we saw it in a result
                    queue.append(task)
                    restart()

        try:
            fill()
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                broken = False
                for fut in done:
                    task = pending.pop(fut)
                    exc = fut.exception()
                    if isinstance(exc, BrokenProcessPool) and tries.get(id(task), 0) < self.retries:
                        tries[id(task)] = tries.get(id(task), 0) + 1
                        queue.append(task)
                        broken = True
                        continue
                    yield task, (exc if exc is not None else fut.result())
                if broken:
                    restart()
                fill()
        except BaseException:  # interrupted (Ctrl-C; SIGTERM through bevkit.cli) or closed by the caller
            self.terminate()
            raise

    def terminate(self) -> None:
        """Stop the workers now, their tasks unfinished: waiting could take a whole episode, and
        a worker whose parent is gone would run on, orphaned. A resumed stage redoes the tasks."""
        if self._pool is None:
            return
        for proc in list((getattr(self._pool, "_processes", None) or {}).values()):
            proc.terminate()
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


RAY_INSTALL = "pip install 'bevkit[ray]'"


@dataclass(frozen=True)
class ExecutorSpec:
    kind: str = "local"  # local: processes on this machine; ray: tasks on a Ray cluster
    address: str | None = None  # ray: the cluster to join; None: RAY_ADDRESS, else this machine's (ray.init)

    def __post_init__(self) -> None:
        if self.kind not in ("local", "ray"):
            raise ValueError(f"unknown executor {self.kind!r}: use local or ray")
        if self.address is not None and self.kind != "ray":
            raise ValueError("an address is for the ray executor")
        if self.kind == "ray":
            import_ray()  # a missing extra is refused before any work


_spec = ExecutorSpec()


@contextmanager
def using(spec: ExecutorSpec) -> Iterator[None]:
    """Run the per-episode work started inside the block with `spec`'s executor."""
    global _spec
    before, _spec = _spec, spec
    try:
        yield
    finally:
        _spec = before


def current_executor() -> ExecutorSpec:
    """The executor the work started now runs on (`using`)."""
    return _spec


def make_executor(workers: int) -> Executor:
    if _spec.kind == "ray":
        return RayExecutor(workers, _spec.address)
    return InlineExecutor() if workers == 1 else LocalExecutor(workers)


def import_ray():
    """The `ray` module; ImportError naming the extra that installs it."""
    try:
        import ray  # lazy: an optional extra, for clusters only
    except ImportError:
        raise ImportError(f"the ray executor needs Ray: {RAY_INSTALL}") from None
    return ray


def _call(fn: Callable, task):
    """What a Ray worker runs: one task (module level, so that Ray can ship it by reference)."""
    return _Portable(fn)(task)


class RayExecutor:
    """Tasks on a Ray cluster, at most `workers` at once, one CPU each. A worker process that
    dies mid-task (a simulator crash, a node lost) is Ray's to retry: each task is run at most
    `retries` more times (Ray's `max_retries`, which covers system failures only; an exception
    the task raises is its result, as with the local pool)."""

    def __init__(self, workers: int, address: str | None = None, retries: int = 1):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers, self.retries = workers, retries
        self.ray = import_ray()
        if not self.ray.is_initialized():
            if address is None and not os.environ.get("RAY_ADDRESS"):
                # a Ray of our own on this machine: its workers at the local pool's priority
                # (Ray's default niceness, 15, would have them yield to any other load here)
                os.environ.setdefault("RAY_worker_niceness", "0")
            self.ray.init(address=address, log_to_driver=False, include_dashboard=False,
                          configure_logging=False)
        self._remote = self.ray.remote(num_cpus=1, max_retries=retries)(_call)

    def map_unordered(self, fn, tasks):
        ray = self.ray
        queue = list(tasks)
        queue.reverse()
        fn_ref = ray.put(fn)
        pending: dict = {}
        try:
            while queue or pending:
                while queue and len(pending) < self.workers:  # `workers` at once, however big the cluster
                    task = queue.pop()
                    pending[self._remote.remote(fn_ref, task)] = task
                (done,), _ = ray.wait(list(pending), num_returns=1)
                task = pending.pop(done)
                try:
                    yield task, ray.get(done)
                except ray.exceptions.RayTaskError as e:  # the task raised: its own exception
                    yield task, e.cause if isinstance(e.cause, BaseException) else RuntimeError(str(e))
                except ray.exceptions.RayError as e:  # its worker died, retries spent
                    yield task, RuntimeError(f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        except BaseException:  # interrupted or closed by the caller: the running tasks stop too
            for ref in pending:
                ray.cancel(ref, force=True)
            raise

    def shutdown(self) -> None:
        pass  # the connection stays for the command's next stage; Ray closes it at exit


def run_tasks(fn: Callable, todo: Sequence, total: int, workers: int, desc: str, unit: str,
              progress: bool = True, name: Callable[[object], str] = str,
              on_result: Callable[[object, object], None] | None = None) -> list[str]:
    """Run `fn` over `todo` (of `total` items; the rest are already done) with a progress
    bar; returns one `TaskFailure` line per task that raised (the others' results are on disk,
    and each is given to `on_result(task, result)` as it comes)."""
    errors: list[str] = []
    executor = make_executor(min(workers, max(len(todo), 1)))
    bar = progress_bar(total=total, initial=total - len(todo), desc=desc, unit=unit, enabled=progress)
    try:
        for task, res in executor.map_unordered(fn, todo):
            if isinstance(res, BaseException):
                errors.append(task_failure(name(task), res))
            elif on_result is not None:
                on_result(task, res)
            bar.update(1)
    finally:
        executor.shutdown()
        bar.close()
    return errors
