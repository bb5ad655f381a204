"""The BEV store: one Zarr v3 group per episode under DATASET/NAME/ (default NAME = bev).

    EPISODE.zarr/
      bev        (F, 8, H*W/8) uint8   the 8 binary channels, bit-packed per channel
      savi       (F, H, W) uint8        SAVi input: palette index, 0 = background
      instances  (F, H, W) uint8        instance ids of the same components, 0 = background
      attrs: schema "bev/vN", channels, palette, raster parameters

Chunked along time and zstd-compressed. Written under a temporary name and renamed.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from bevkit.raster.bev import CHANNELS, unpack_bev
from bevkit.raster.instances import PALETTE
from bevkit.raster.render import EpisodeRaster, RasterConfig
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import atomic_dir
from bevkit.stores.read import decoding
from bevkit.stores.schema import SchemaError, load_schema, schema_tag

SCHEMA = "bev"
CHUNK = 64  # frames per chunk


def write_episode(path: Path, raster: EpisodeRaster, params: dict) -> int:
    """Write one episode atomically; returns the bytes on disk."""
    path = Path(path)
    count, h, w = raster.savi.shape
    with atomic_dir(path) as tmp:
        g = zarr.open_group(tmp, mode="w")
        codec = ZstdCodec(level=3)
        for name, data in (("bev", raster.packed), ("savi", raster.savi), ("instances", raster.instances)):
            arr = g.create_array(name, shape=data.shape, chunks=(CHUNK,) + data.shape[1:], dtype=data.dtype,
                                 compressors=codec)
            if count:
                arr[:] = data
        g.attrs.update({"schema": schema_tag(SCHEMA), "channels": list(CHANNELS), "height": h, "width": w,
                        "frames": count, "palette": PALETTE.tolist(), "params": params})
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def open_episode(path: Path) -> zarr.Group:
    """Open one episode's group, checking its schema tag."""
    path = Path(path)
    if not path.exists():
        raise SchemaError(f"{path}: no BEV store (run `bevkit rasterize` first)")
    with decoding(path, "BEV store episode"):
        g = zarr.open_group(path, mode="r")
        tag = g.attrs.get("schema")
    if tag != schema_tag(SCHEMA):
        raise SchemaError.mismatch(path, tag, SCHEMA, "BEV store ")
    missing = [a for a in load_schema(SCHEMA)["arrays"] if a not in g]
    if missing:
        raise SchemaError.in_file(path, SCHEMA, f"BEV store lacks arrays {missing}")
    return g


class BEVStore:
    """Random access by (episode, frame) to a dataset's BEV store."""

    def __init__(self, root: Path, name: str = "bev"):
        self.dataset, self.name = Dataset(root), name
        self.dir = self.dataset.bev_dir(name)
        if not self.dir.exists():
            raise SchemaError(f"{self.dir}: no BEV store (run `bevkit rasterize {root}` first)")
        self.episodes = self.dataset.bev_episodes(name)

    @lru_cache(maxsize=64)
    def group(self, episode: str) -> zarr.Group:
        return open_episode(self.dataset.bev_episode(self.name, episode))

    def __len__(self) -> int:
        return len(self.episodes)

    def frames(self, episode: str) -> int:
        return int(self.group(episode).attrs["frames"])

    def read(self, episode: str, frames: slice | np.ndarray | int = slice(None),
             arrays: tuple[str, ...] = ("bev", "savi", "instances")) -> dict[str, np.ndarray]:
        """Arrays of the frames asked for; `bev` unpacked to (F, 8, H, W)."""
        g = self.group(episode)
        out = {}
        for name in arrays:  # "bev_packed": the bev array as stored
            stored = name.removesuffix("_packed")
            with decoding(self.dataset.bev_episode(self.name, episode) / stored, "BEV store array"):  # a damaged chunk
                a = g[stored]
                data = a.get_orthogonal_selection((frames,)) if isinstance(frames, np.ndarray) else a[frames]
            if name == "bev":
                data = unpack_bev(data, g.attrs["height"], g.attrs["width"])
            out[name] = data
        return out

    def packed(self, episode: str) -> np.ndarray:
        """Every frame's `bev` as stored, bit-packed (F, 8, H*W/8)."""
        return self.read(episode, arrays=("bev_packed",))["bev_packed"]

    @property
    def palette(self) -> np.ndarray:
        """(15, 3) uint8 RGB, row 0 the background."""
        return np.vstack([np.zeros((1, 3), np.uint8), np.asarray(self.group(self.episodes[0]).attrs["palette"], np.uint8)])


class BEVDataset:
    """A torch-style map dataset over every frame of a BEV store: item i -> dict of tensors
    (`bev` float (8, H, W), `savi` RGB float (3, H, W) in [0, 1], `instances` long (H, W))."""

    def __init__(self, store: BEVStore, arrays: tuple[str, ...] = ("bev", "savi", "instances"),
                 episodes: list[str] | None = None):
        self.store, self.arrays = store, arrays
        self.episodes = episodes if episodes is not None else store.episodes
        counts = [store.frames(e) for e in self.episodes]
        self.offsets = np.concatenate([[0], np.cumsum(counts)])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[str, int]:
        if not 0 <= index < len(self):
            raise IndexError(index)
        e = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return self.episodes[e], int(index - self.offsets[e])

    def __getitem__(self, index: int) -> dict:
        import torch
        episode, frame = self.locate(index)
        data = self.store.read(episode, slice(frame, frame + 1), self.arrays)
        out = {}
        if "bev" in data:
            out["bev"] = torch.from_numpy(data["bev"][0].astype(np.float32))
        if "savi" in data:
            rgb = self.store.palette[data["savi"][0]]
            out["savi"] = torch.from_numpy(rgb.transpose(2, 0, 1).astype(np.float32) / 255.0)
        if "instances" in data:
            out["instances"] = torch.from_numpy(data["instances"][0].astype(np.int64))
        return out


def recorded_raster_config(root: Path, bev_name: str = "bev") -> RasterConfig:
    """The RasterConfig the BEV store DATASET/BEV_NAME was written with (`Dataset.raster_params`)."""
    return RasterConfig.from_params(Dataset(root).raster_params(bev_name))
