"""Where each stage's files live inside a dataset folder.

    DATASET/
      manifest.json            stages, parameters, counts
      routes.parquet           planned routes
      attempts.parquet         the episode index: every expert attempt
      index/EPISODE.json       per-episode attempts (the unit of resume)
      episodes/EPISODE/        frames, actors, lights, route (.parquet), episode.json
      maps/TOWN.lanes.parquet  static map geometry, once per town
"""
from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa

from bevkit.backends.base import MapGeometry
from bevkit.stores.io import TMP_PREFIX, read_json, write_parquet
from bevkit.stores.schema import SchemaError


def episode_dir(root: Path, episode_id: str) -> Path:
    return Path(root) / "episodes" / episode_id


def index_entry(root: Path, episode_id: str) -> Path:
    return Path(root) / "index" / f"{episode_id}.json"


def routes_path(root: Path) -> Path:
    return Path(root) / "routes.parquet"


def attempts_path(root: Path) -> Path:
    return Path(root) / "attempts.parquet"


def map_path(root: Path, town: str) -> Path:
    return Path(root) / "maps" / f"{town}.lanes.parquet"


def stop_lines_path(root: Path, town: str) -> Path:
    return Path(root) / "maps" / f"{town}.stop_lines.parquet"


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
    for p in sorted((Path(root) / "index").glob("*.json")):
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
    for name in ("episodes", "index", "maps"):
        shutil.rmtree(Path(root) / name, ignore_errors=True)
    for p in (routes_path(root), attempts_path(root)):
        p.unlink(missing_ok=True)


def kept_episodes(root: Path) -> list[str]:
    d = Path(root) / "episodes"
    if not d.exists():
        return []
    return sorted(p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith(TMP_PREFIX))


__all__ = ["SchemaError", "episode_dir", "index_entry", "routes_path", "attempts_path", "map_path",
           "write_map", "consolidate_index", "clear_collect", "kept_episodes"]
