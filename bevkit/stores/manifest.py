"""The dataset manifest: which stages ran, with which parameters, and what they produced.

Every stage calls `begin` before writing anything: it refuses (StageConflict) to mix outputs
made with other parameters, unless asked to redo the stage.
"""
from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
import platform
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterable

from bevkit import __version__
from bevkit.stores.io import TMP_PREFIX, atomic_write_json, read_json
from bevkit.stores.lock import acquire, remove_dead_tmp
from bevkit.stores.read import require, unreadable

FORMAT = "bevkit-dataset"
MANIFEST = "manifest.json"  # the file in the dataset folder
VERSION = 1


class StageConflict(ValueError):
    """The folder holds this stage's output made with other parameters."""


def params_hash(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()[:16]


def omit_at_default(record: dict, config, keys: Iterable[str]) -> dict:
    """`record` (a dataclass config's parameters) without those of `keys` that `config` leaves
    at their default. For options added after runs were recorded: a run that does not use one
    records what it recorded before the option existed, so its params_hash stays the same."""
    defaults = {f.name: f.default for f in dataclasses.fields(config)}
    for key in keys:
        if getattr(config, key) == defaults[key]:
            record.pop(key, None)
    return record


class Manifest:
    def __init__(self, root: Path, data: dict):
        self.root, self.data = Path(root), data

    @property
    def path(self) -> Path:
        return self.root / MANIFEST

    @classmethod
    def load(cls, root: Path) -> "Manifest":
        path = Path(root) / MANIFEST
        if not path.exists():
            return cls(root, {"format": FORMAT, "version": VERSION, "stages": {}})
        data = read_json(path)
        if data.get("format") != FORMAT or data.get("version") != VERSION:
            raise StageConflict(f"{path}: not a bevkit dataset manifest of version {VERSION} (another bevkit made "
                                f"it); collect the data anew into another folder: `bevkit collect NEW_FOLDER ...`")
        check_stages(path, data)
        return cls(root, data)

    @classmethod
    def exists(cls, root: Path) -> bool:
        return (Path(root) / MANIFEST).exists()

    def stage(self, name: str) -> dict | None:
        return self.data["stages"].get(name)

    def check(self, name: str, params: dict) -> bool:
        """True when the stage already ran (fully or partly) with these parameters."""
        st = self.stage(name)
        if st is None:
            return False
        if st["params_hash"] != params_hash(params):
            changed = sorted(k for k in set(params) | set(st["params"])
                             if params.get(k) != st["params"].get(k))
            raise StageConflict(f"{self.root} holds a '{name}' stage made with other parameters "
                                f"({', '.join(changed)}); use --force to redo it or another output folder")
        return True

    def begin(self, name: str, params: dict, inputs: dict | None = None) -> None:
        def change(stages: dict) -> None:
            st = stages.get(name) or {}
            stages[name] = {
                "params": params, "params_hash": params_hash(params), "inputs": inputs or {},
                "status": "running", "started": st.get("started", _now()), "finished": None,
                "counts": st.get("counts", {}), "versions": _versions(),
                # who runs it: `bevkit info` tells a live run from one that was killed
                "pid": os.getpid(), "host": platform.node()}
        self._update(change)

    def complete(self, name: str, counts: dict, status: str = "complete") -> None:
        def change(stages: dict) -> None:
            if name not in stages:  # dropped by a --force elsewhere meanwhile: record what we know
                stages[name] = dict(self.data["stages"][name])
            stages[name].update(status=status, finished=_now(), counts=counts)
        self._update(change)

    def drop(self, name: str) -> None:
        self._update(lambda stages: stages.pop(name, None))

    def annotate(self, name: str, key: str, value) -> None:
        """Set one field of a stage's entry (e.g. which pipeline made it)."""
        self._update(lambda stages: stages[name].__setitem__(key, value) if name in stages else None)

    def _update(self, change) -> None:
        """Read-modify-write under an exclusive lock, from the file as it is now: stages that
        run at the same time on one dataset (SAVi training beside a CarFormer run) each
        change only their own entries and never write back a stale copy of the others'."""
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / ".manifest.lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                fresh = Manifest.load(self.root).data
                change(fresh["stages"])
                fresh["bevkit_version"] = __version__
                atomic_write_json(self.path, fresh)
                self.data = fresh
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)


STAGE_KEYS = {"params": dict, "params_hash": str, "status": str}


def check_stages(path: Path, data: dict) -> None:
    """A manifest whose stages lack what every stage records was damaged or hand-edited:
    refused in one line rather than failing later on a missing key."""
    stages = data.get("stages")
    if not isinstance(stages, dict):
        raise unreadable(path, "no 'stages' table: not a whole bevkit manifest")
    for name, st in stages.items():
        require(path, st if isinstance(st, dict) else {}, STAGE_KEYS, f"a whole manifest (stage {name!r})")


def _now() -> str:
    # to the microsecond: a stage redone within the same second must get another stamp, or the
    # stages after it (whose up-to-date token chains these stamps) would not see it was redone
    return datetime.now(timezone.utc).astimezone().isoformat(timespec="microseconds")


def _versions() -> dict:
    out = {"python": platform.python_version(), "bevkit": __version__}
    for mod in ("libsumo", "highway_env", "numpy", "pyarrow"):
        try:
            from importlib.metadata import version
            out[mod] = version(mod.replace("_", "-"))
        except Exception:  # not installed: not part of this run
            pass
    return out


def prepare_stage(root: Path, name: str, params: dict, force: bool, clear: Callable[[], None],
                  inputs: dict | None = None) -> Manifest:
    """What every stage does before work: take the stage's lock (a second writer of it is
    refused: StageBusy), refuse other parameters (unless `force`, which clears the stage's
    outputs first), remove what killed writers left behind, and mark the stage as running."""
    acquire(root, name)
    manifest = Manifest.load(root)
    if force and manifest.stage(name):
        clear()
        manifest.drop(name)
    manifest.check(name, params)
    remove_dead_tmp(Path(root), TMP_PREFIX)
    manifest.begin(name, params, inputs)
    return manifest
