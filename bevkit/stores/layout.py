"""The collected part of a dataset folder (episodes, index, maps; the layout is
`bevkit.stores.dataset`'s), as functions of the folder, and what collection writes there."""
from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa

from bevkit.backends.base import MapGeometry
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import TMP_PREFIX, read_json, write_parquet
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


def write_map(root: Path, geometry: MapGeometry) -> None:
    lanes = pa.table({
        "lane_id": [l.id for l in geometry.lanes], "edge": [l.edge for l in geometry.lanes],
        "in_junction": [l.in_junction for l in geometry.lanes], "width": [l.width for l in geometry.lanes],
        "xs": [l.shape[:, 0].tolist() for l in geometry.lanes], "ys": [l.shape[:, 1].tolist() for l in geometry.lanes]})
    lines = pa.table({"id": pa.array([s.id for s in geometry.stop_lines], pa.string()),
                      **{k: pa.array([getattr(s, k) for s in geometry.stop_lines], pa.float64())
                         for k in ("x1", "y1", "x2", "y2")}})
    write_parquet(lines, stop_lines_path(root, geometry.town), "map_stop_lines")
    write_parquet(lanes, map_path(root, geometry.town), "map_lanes")  # last: its presence means done


def consolidate_index(root: Path) -> pa.Table:
    """attempts.parquet from the per-episode index entries (sorted, so it is reproducible)."""
    rows = []
    for p in sorted(Dataset(root).index_dir.glob("*.json")):
        if p.name.startswith(TMP_PREFIX):
            continue
        for a in read_json(p)["attempts"]:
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
           "stop_lines_path", "write_map", "consolidate_index", "clear_collect", "kept_episodes"]
