"""What every stage shares: the manifest check before work, stale-file clean-up, and the
per-item task loop (executor + progress bar). Stages only say what one task does."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

from bevkit.executor import make_executor
from bevkit.failures import task_failure
from bevkit.progress import progress_bar
from bevkit.stores.io import remove_stale_tmp
from bevkit.stores.manifest import Manifest


def prepare_stage(root: Path, name: str, params: dict, force: bool, clear: Callable[[], None],
                  inputs: dict | None = None) -> Manifest:
    """Refuse other parameters (unless `force`, which clears the stage's outputs first),
    remove what killed writers left behind, and mark the stage as running."""
    manifest = Manifest.load(root)
    if force and manifest.stage(name):
        clear()
        manifest.drop(name)
    manifest.check(name, params)
    remove_stale_tmp(Path(root))
    manifest.begin(name, params, inputs)
    return manifest


def collect_entry(root: Path) -> dict:
    """The collect stage's manifest entry; SchemaError if the folder holds no collected episodes."""
    from bevkit.stores import layout
    from bevkit.stores.schema import SchemaError

    st = Manifest.load(root).stage("collect")
    if st is None or not layout.attempts_path(root).exists():
        raise SchemaError(f"{root} holds no collected episodes (run `bevkit collect` first)")
    return st


def run_tasks(fn: Callable, todo: Sequence, total: int, workers: int, desc: str, unit: str,
              progress: bool = True, name: Callable[[object], str] = str) -> list[str]:
    """Run `fn` over `todo` (of `total` items; the rest are already done) with a progress
    bar; returns one `TaskFailure` line per task that raised (the others' results are on disk)."""
    errors: list[str] = []
    executor = make_executor(min(workers, max(len(todo), 1)))
    bar = progress_bar(total=total, initial=total - len(todo), desc=desc, unit=unit, enabled=progress)
    try:
        for task, res in executor.map_unordered(fn, todo):
            if isinstance(res, BaseException):
                errors.append(task_failure(name(task), res))
            bar.update(1)
    finally:
        executor.shutdown()
        bar.close()
    return errors
