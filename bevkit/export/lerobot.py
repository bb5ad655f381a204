"""The LeRobot dataset v3.0 layout (what `lerobot.datasets.LeRobotDataset` reads):

    OUT/meta/info.json                              version, fps, totals, splits, path templates, features
    OUT/meta/stats.json                             every feature's statistics (bevkit.export.stats)
    OUT/meta/tasks.parquet                          task string (the pandas index) -> task_index
    OUT/meta/episodes/chunk-000/file-000.parquet    one row per episode: length, where its frames lie, stats
    OUT/meta/bevkit.json                            source dataset, BEV encoding, episode ids and splits
    OUT/data/chunk-CCC/file-FFF.parquet             the frames, several episodes a file, files of about
                                                    `file_size_mb`, 1000 files a chunk

Images are PNG cells in the data files (LeRobot's `image` features), not videos: see
bevkit.export.source for why. Episodes are ordered by split, so that info.json's `splits`
are episode ranges as LeRobot expects ("train": "0:40").
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bevkit.export.source import TASK, Source, arrow_schema, episode_table, export_record, features
from bevkit.export.stats import aggregate, episode_stats, jsonable
from bevkit.stores.io import atomic_write_bytes, atomic_write_json

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/" + CHUNK_FILE
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE
VIDEO_FILE_SIZE_MB = 200  # LeRobot's default, recorded although no video is written


class RollingParquet:
    """Tables appended to data/chunk-CCC/file-FFF.parquet, a new file once one reaches
    `limit` bytes on disk; a table (an episode) never spans two files."""

    def __init__(self, root: Path, schema: pa.Schema, limit: int):
        self.root, self.schema, self.limit = root, schema, limit
        self.chunk, self.file, self.writer, self.path = 0, 0, None, None

    def write(self, table: pa.Table) -> tuple[int, int]:
        """Append `table`; -> the (chunk, file) it went to."""
        if self.writer is None:
            self.path = self.root / DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(self.path, self.schema, compression="zstd")
        self.writer.write_table(table, row_group_size=256)  # row groups bound a reader's memory
        where = (self.chunk, self.file)
        if self.path.stat().st_size >= self.limit:
            self.close()
            self.chunk, self.file = divmod(self.chunk * CHUNKS_SIZE + self.file + 1, CHUNKS_SIZE)
        return where

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def write_lerobot(src: Source, out: Path, file_size_mb: float = 100, step: Callable[[int], None] = lambda n: None) -> dict:
    """Write the export of `src` into the (empty) folder `out`; `step(frames)` after each
    episode. -> the totals written to info.json."""
    feats = features(src)
    files = RollingParquet(out, arrow_schema(feats), int(file_size_mb * 1024 * 1024))
    rows, all_stats, index = [], [], 0
    try:
        for i in range(len(src.episodes)):
            table = episode_table(src, i, index)
            chunk, file = files.write(table)
            stats = episode_stats(table, feats)
            all_stats.append(stats)
            rows.append(_episode_row(src, i, table.num_rows, index, chunk, file, stats))
            index += table.num_rows
            step(table.num_rows)
    finally:
        files.close()
    write_episodes(out, rows)
    write_tasks(out)
    atomic_write_json(out / "meta" / "stats.json", jsonable(aggregate(all_stats)))
    info = info_json(src, feats, index, file_size_mb)
    # in column order (atomic_write_json sorts keys): info.json's features read as the data files' columns
    atomic_write_bytes(out / "meta" / "info.json", (json.dumps(info, indent=4) + "\n").encode())
    atomic_write_json(out / "meta" / "bevkit.json", export_record(src, "lerobot"))
    return info


def _episode_row(src: Source, i: int, length: int, first: int, chunk: int, file: int, stats: dict) -> dict:
    row = {"episode_index": i, "tasks": [TASK], "length": length,
           "data/chunk_index": chunk, "data/file_index": file,
           "dataset_from_index": first, "dataset_to_index": first + length,
           "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
           "episode_id": src.episodes[i], "route_id": src.routes[i], "split": src.splits[i]}
    for key, values in stats.items():
        for stat, value in values.items():
            row[f"stats/{key}/{stat}"] = np.asarray(value).tolist()
    return row


def write_episodes(out: Path, rows: list[dict]) -> None:
    path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path, compression="zstd")


def write_tasks(out: Path) -> None:
    """meta/tasks.parquet as pandas writes a frame indexed by task (LeRobot reads it with
    pandas and takes a task's string from the index)."""
    pandas = {"index_columns": ["task"], "column_indexes": [],
              "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                           "numpy_type": "int64", "metadata": None},
                          {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                           "metadata": None}]}
    table = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([TASK], pa.string())})
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas).encode()})
    pq.write_table(table, out / "meta" / "tasks.parquet")


def info_json(src: Source, feats: dict, frames: int, file_size_mb: float) -> dict:
    if src.fps != round(src.fps):
        raise ValueError(f"LeRobot records whole frames per second; the dataset has {src.fps}")
    return {"codebase_version": CODEBASE_VERSION, "robot_type": f"bevkit-{src.backend}",
            "total_episodes": len(src.episodes), "total_frames": frames, "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": int(file_size_mb) if float(file_size_mb).is_integer() else file_size_mb,
            "video_files_size_in_mb": VIDEO_FILE_SIZE_MB, "fps": int(round(src.fps)),
            "splits": {s: f"{a}:{b}" for s, (a, b) in src.split_ranges().items()},
            "data_path": DATA_PATH, "video_path": None, "features": feats}


__all__ = ["CODEBASE_VERSION", "DATA_PATH", "EPISODES_PATH", "write_lerobot"]
