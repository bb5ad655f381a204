"""`bevkit export`: a dataset's expert episodes (BEV, SAVi input, state, waypoints) in formats
other tools read: the LeRobot dataset v3.0 layout (`lerobot`, bevkit.export.lerobot) or
Parquet shards for Hugging Face `datasets` (`hf`, bevkit.export.hf).

The export is written into a hidden folder beside OUT and renamed into place once whole: an
interrupted export leaves no OUT (and an old OUT, replaced with `force`, stays until then).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from bevkit.export.hf import INSTALL, MissingDatasets, hf_schema, hf_features, write_hf
from bevkit.export.lerobot import CODEBASE_VERSION, write_lerobot
from bevkit.export.source import open_source
from bevkit.progress import progress_bar
from bevkit.raster.store import BEVStore
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import atomic_dir

FORMATS = ("lerobot", "hf")


class BadOutput(ValueError):
    """OUT cannot take the export (it exists, or it holds the dataset)."""


@dataclass
class ExportSummary:
    format: str
    out: Path
    episodes: int = 0
    frames: int = 0
    splits: dict[str, int] = field(default_factory=dict)  # split -> episodes
    bytes: int = 0
    wall_time: float = 0.0

    def lines(self) -> list[str]:
        kind = f"LeRobot dataset {CODEBASE_VERSION}" if self.format == "lerobot" else "Hugging Face Parquet"
        splits = ", ".join(f"{s} {n}" for s, n in self.splits.items())
        return [f"exported {self.episodes} episodes ({splits}), {self.frames} frames as {kind} to {self.out}",
                f"{self.bytes / 2**20:.1f} MiB, {self.bytes / max(self.frames, 1) / 1024:.1f} KiB/frame, "
                f"wall time {self.wall_time:.1f} s"]


def check_output(dataset: Path, out: Path, force: bool) -> None:
    """Refuse an OUT that exists (unless `force`), and any OUT whose replacement would remove
    the dataset itself or another bevkit dataset."""
    root, target = Path(dataset).resolve(), Path(out).resolve()
    if target == root or target in root.parents:
        raise BadOutput(f"{out} holds the dataset {dataset}; choose another output folder")
    if Dataset(target).exists():
        raise BadOutput(f"{out} is a bevkit dataset; choose another output folder")
    if target.exists() and not force:
        raise BadOutput(f"{out} exists; pass --force to replace it")
    if target.exists() and not target.is_dir():
        raise BadOutput(f"{out} exists and is not a folder")


def export_dataset(dataset: Path, out: Path, fmt: str, bev: str = "bev", force: bool = False,
                   file_size_mb: float = 100, progress: bool = True) -> ExportSummary:
    """Export the expert's episodes of `dataset` (those of its BEV store `bev`) to `out` as
    `fmt` (one of FORMATS). Raises BadOutput, MissingDatasets (hf without `datasets`) or
    SchemaError (no such dataset, episodes not rasterised) before writing anything."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r} (choose from {', '.join(FORMATS)})")
    check_output(dataset, out, force)
    src = open_source(Path(dataset), bev)
    if fmt == "hf":
        hf_schema(hf_features(src))  # the missing extra is refused before any work
    elif src.fps != round(src.fps):
        raise BadOutput(f"LeRobot records whole frames per second; {dataset} was collected at {src.fps}")
    t0 = time.monotonic()
    summary = ExportSummary(fmt, Path(out), episodes=len(src.episodes),
                            splits={s: b - a for s, (a, b) in src.split_ranges().items()})
    store = BEVStore(src.root, src.bev)
    total = sum(store.frames(e) for e in src.episodes)
    with progress_bar(total, f"export {fmt}", unit="frame", enabled=progress) as bar, atomic_dir(Path(out)) as tmp:
        writer = write_lerobot if fmt == "lerobot" else write_hf
        writer(src, tmp, file_size_mb, bar.update)
        summary.bytes = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
    summary.frames = total
    summary.wall_time = time.monotonic() - t0
    return summary


__all__ = ["FORMATS", "INSTALL", "BadOutput", "ExportSummary", "MissingDatasets", "check_output", "export_dataset"]
