"""Parquet shards for the Hugging Face `datasets` library (`datasets.load_dataset(OUT)`):

    OUT/README.md                                   dataset card; its YAML header maps splits to shards
    OUT/data/SPLIT-NNNNN-of-MMMMM.parquet           the frames of one split, shards of about `file_size_mb`
    OUT/bevkit.json                                 source dataset, BEV encoding, episode ids and splits

The columns are those of the LeRobot export (bevkit.export.source) plus each frame's
`episode_id` and `route_id`. The shards' schema is the one the installed `datasets` builds
from the features, so its own loader decodes the images (as PIL images).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import pyarrow as pa
import pyarrow.parquet as pq

from bevkit.export.source import Source, episode_table, export_record, features, hf_feature
from bevkit.stores.io import atomic_write_bytes, atomic_write_json

INSTALL = "pip install 'bevkit[hf]'  (or: pip install 'datasets>=5.0,<5.1')"


class MissingDatasets(ImportError):
    """`--format hf` without the `datasets` package."""


def hf_features(src: Source) -> dict[str, dict]:
    feats = features(src)
    one = {"dtype": "string", "shape": [1], "names": None}
    return {**feats, "episode_id": one, "route_id": one}


def hf_schema(feats: dict[str, dict]) -> pa.Schema:
    try:
        import datasets  # lazy: an optional extra, needed by this format only
    except ImportError:
        raise MissingDatasets(f"--format hf needs the `datasets` package: {INSTALL}") from None
    return datasets.Features.from_dict({k: hf_feature(ft) for k, ft in feats.items()}).arrow_schema


def write_hf(src: Source, out: Path, file_size_mb: float = 100, step: Callable[[int], None] = lambda n: None) -> dict:
    """Write the export of `src` into the (empty) folder `out`. -> {split: frames}."""
    feats = hf_features(src)
    schema = hf_schema(feats)
    limit = file_size_mb * 1024 * 1024
    shards: dict[str, list[Path]] = {}
    frames: dict[str, int] = {}
    writer, current, index = None, None, 0
    try:
        for i, split in enumerate(src.splits):  # ordered by split: a split's shards follow each other
            if writer is None or split != current or shards[split][-1].stat().st_size >= limit:
                if writer is not None:
                    writer.close()
                current = split
                path = out / "data" / f".{split}-{len(shards.get(split, [])):05d}.parquet"
                path.parent.mkdir(parents=True, exist_ok=True)
                shards.setdefault(split, []).append(path)
                writer = pq.ParquetWriter(path, schema, compression="zstd")
            table = episode_table(src, i, index)
            n = table.num_rows
            table = table.append_column("episode_id", pa.array([src.episodes[i]] * n, pa.string()))
            table = table.append_column("route_id", pa.array([src.routes[i]] * n, pa.string()))
            writer.write_table(table.select(schema.names).cast(schema), row_group_size=256)
            frames[split] = frames.get(split, 0) + n
            index += n
            step(n)
    finally:
        if writer is not None:
            writer.close()
    _name_shards(shards)
    atomic_write_bytes(out / "README.md", card(src, frames).encode())
    atomic_write_json(out / "bevkit.json", export_record(src, "hf"))
    return frames


def _name_shards(shards: dict[str, list[Path]]) -> None:
    """The shards' final names, once each split's count is known: SPLIT-00000-of-00002.parquet
    (the pattern `datasets` recognises)."""
    for split, paths in shards.items():
        for k, p in enumerate(paths):
            p.rename(p.with_name(f"{split}-{k:05d}-of-{len(paths):05d}.parquet"))


def card(src: Source, frames: dict[str, int]) -> str:
    configs = "\n".join(f"  - split: {s}\n    path: data/{s}-*.parquet" for s in frames)
    counts = ", ".join(f"{s} {n} frames" for s, n in frames.items())
    return (f"---\nconfigs:\n- config_name: default\n  data_files:\n{configs}\n---\n\n"
            f"# bevkit export\n\n{len(src.episodes)} episodes of {src.backend} expert driving at {src.fps:g} "
            f"frames/s ({counts}), exported from `{src.root.name}` by `bevkit export --format hf`.\n\n"
            "One row per frame. `observation.images.bev` is a grey PNG whose bit c is BEV channel c "
            "(see `bevkit.json`: channels, palette, episodes); `observation.images.savi` the SAVi input; "
            "`action` the expert's 4 future waypoints in the ego frame.\n")


__all__ = ["INSTALL", "MissingDatasets", "write_hf"]
