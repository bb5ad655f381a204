"""One writer per stage of a dataset: DATASET/.locks/STAGE.lock, held while the stage runs.

Different stages of one dataset may run side by side (SAVi training beside a CarFormer run);
a second writer of the same stage is refused (StageBusy, exit 2: nothing was written)
with the holder's pid. The lock is an flock: the kernel drops it when its process ends, so a
killed run never leaves a stale lock behind, and the next run takes it at once.

Temporary files carry their writer's pid (`tmp_name`), so that clean-up at a stage's start
removes only the leftovers of processes that are gone (`remove_dead_tmp`).
"""
from __future__ import annotations

import fcntl
import os
import re
import shutil
from pathlib import Path

from bevkit.stores.schema import SchemaError

LOCKS = ".locks"
_held: dict[tuple[str, str], int] = {}  # (dataset, stage) -> the open lock file's descriptor


class StageBusy(SchemaError):
    """Another live process is writing this stage of this dataset (bad input to the CLI: exit 2)."""


def lock_path(root: Path, stage: str) -> Path:
    return Path(root) / LOCKS / (stage.replace("/", "_") + ".lock")


def acquire(root: Path, stage: str) -> None:
    """Take the stage's lock for this process (again: a no-op), or StageBusy naming the holder."""
    key = (str(Path(root).absolute()), stage)
    if key in _held:
        return
    path = lock_path(root, stage)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise StageBusy(f"{root}: stage '{stage}' is being written by process {holder}; wait for it to "
                        f"end (or stop it), then run the command again") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _held[key] = fd


def release(root: Path, stage: str) -> None:
    fd = _held.pop((str(Path(root).absolute()), stage), None)
    if fd is not None:
        os.close(fd)  # closing the descriptor drops the flock


def release_all() -> None:
    """Drop every lock this process holds (the end of a command: a later command in the same
    process, such as a test calling `bevkit.cli.main` again, must be able to take them)."""
    for fd in _held.values():
        os.close(fd)
    _held.clear()


# .tmp-NAME.PID-RANDOM[.SUFFIX]: written by process PID
_TMP_PID = re.compile(r"\.(\d+)-[0-9a-f]{6,}(\.[^.]*)?$")


def tmp_owner(name: str) -> int | None:
    m = _TMP_PID.search(name)
    return int(m.group(1)) if m else None


def alive(pid: int) -> bool:
    """Whether process `pid` of this machine runs."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_dead_tmp(root: Path, prefix: str) -> int:
    """Delete the temporary files and folders (names starting with `prefix`) of writers that
    were killed; those of live processes (another stage writing beside this one) are left
    alone. Names without a pid come from older versions and count as dead. Returns how many."""
    n = 0
    if not Path(root).exists():
        return 0
    for p in sorted(Path(root).rglob(f"{prefix}*")):
        if not os.path.lexists(p):  # inside a folder removed just before
            continue
        pid = tmp_owner(p.name)
        if pid is not None and (pid == os.getpid() or alive(pid)):
            continue
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        n += 1
    return n


__all__ = ["StageBusy", "acquire", "alive", "lock_path", "release", "release_all", "remove_dead_tmp", "tmp_owner"]
