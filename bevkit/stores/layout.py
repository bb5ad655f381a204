"""The collected part of a dataset folder (episodes, index, maps; the layout is
`bevkit.stores.dataset`'s), as functions of the folder, and what collection writes there."""
from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa

from bevkit.stores.dataset import Dataset
from bevkit.stores.io import write_parquet
from bevkit.stores.schema import SchemaError


def episode_dir(root: Path, episode_id: str) -> Path:
    return Dataset(root).episode_dir(episode_id)


def index_entry(root: Path, episode_id: str) -> Path:
    return Dataset(root).index_entry(episode_id)


def routes_path(root: Path) -> Path:
    return Dataset(root).routes_path


def attempts_path(root: Path) -> Path:
    return Dataset(root).attempts_path


def map_path(root: Path, town: str) -> Path:
    return Dataset(root).map_path(town)


def stop_lines_path(root: Path, town: str) -> Path:
    return Dataset(root).stop_lines_path(town)


def consolidate_index(root: Path) -> pa.Table:
    """attempts.parquet from the per-episode index entries (sorted, so it is reproducible)."""
    rows = []
    for a in Dataset(root).index_attempts():
        a = dict(a)
        a.pop("traceback", None)
        rows.append(a)
    rows.sort(key=lambda r: (r["episode_id"], r["attempt"]))
    table = pa.Table.from_pylist(rows) if rows else pa.table({})
    if rows:
        write_parquet(table, attempts_path(root), "attempts")
    return table


def clear_collect(root: Path) -> None:
    ds = Dataset(root)
    for d in (ds.episodes_dir, ds.index_dir, ds.maps_dir):
        shutil.rmtree(d, ignore_errors=True)
    for p in (ds.routes_path, ds.attempts_path):
        p.unlink(missing_ok=True)


def kept_episodes(root: Path) -> list[str]:
    return Dataset(root).kept_episodes()


__all__ = ["SchemaError", "episode_dir", "index_entry", "routes_path", "attempts_path", "map_path",
           "stop_lines_path", "consolidate_index", "clear_collect", "kept_episodes"]
