"""The BEV store: one Zarr v3 group per episode under DATASET/NAME/ (default NAME = bev).

    EPISODE.zarr/
      bev        (F, 8, H*W/8) uint8   the 8 binary channels, bit-packed per channel
      savi       (F, H, W) uint8        SAVi input: palette index, 0 = background
      instances  (F, H, W) uint8        instance ids of the same components, 0 = background
      attrs: schema "bev/vN", channels, palette, raster parameters

Chunked along time and zstd-compressed. Written under a temporary name and renamed.
"""
from __future__ import annotations

from collections import OrderedDict
from functools import lru_cache
from pathlib import Path
from typing import Callable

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


CACHE_BYTES = 256 * 2 ** 20  # [bytes] decoded chunks a BEVStore keeps for reads of fewer frames than a chunk


class ChunkCache:
    """Decoded chunks by key, the least recently used dropped beyond `max_bytes`. Chunks are
    read-only: readers copy what they return."""

    def __init__(self, max_bytes: int = CACHE_BYTES):
        self.max_bytes, self.bytes = max_bytes, 0
        self._chunks: OrderedDict[tuple, np.ndarray] = OrderedDict()

    def get(self, key: tuple, load: Callable[[], np.ndarray]) -> np.ndarray:
        chunk = self._chunks.get(key)
        if chunk is not None:
            self._chunks.move_to_end(key)
            return chunk
        chunk = load()
        chunk.flags.writeable = False
        if chunk.nbytes <= self.max_bytes:
            self._chunks[key] = chunk
            self.bytes += chunk.nbytes
            while self.bytes > self.max_bytes:
                self.bytes -= self._chunks.popitem(last=False)[1].nbytes
        return chunk


def _frame_numbers(frames: slice | np.ndarray | int, count: int) -> np.ndarray | None:
    """The frame numbers (N,) a selection picks, where it is a valid int, slice or integer
    array; None for anything else (zarr reads it, and raises what it raises)."""
    if isinstance(frames, slice):
        return np.arange(*frames.indices(count))
    if isinstance(frames, (int, np.integer)):
        return np.array([frames + count if frames < 0 else frames]) if -count <= frames < count else None
    if isinstance(frames, np.ndarray) and frames.ndim == 1 and frames.dtype.kind in "iu":
        rows = np.where(frames < 0, frames + count, frames)
        return rows if (rows >= 0).all() and (rows < count).all() else None
    return None


class BEVStore:
    """Random access by (episode, frame) to a dataset's BEV store. Reads of fewer frames than a
    chunk go through a cache of decoded chunks (`cache_bytes`): zarr decodes a whole chunk
    (64 frames) for any frame of it, so single random frames cost a chunk each without it."""

    def __init__(self, root: Path, name: str = "bev", cache_bytes: int = CACHE_BYTES):
        self.dataset, self.name = Dataset(root), name
        self.dir = self.dataset.bev_dir(name)
        if not self.dir.exists():
            raise SchemaError(f"{self.dir}: no BEV store (run `bevkit rasterize {root}` first)")
        self.episodes = self.dataset.bev_episodes(name)
        self.cache = ChunkCache(cache_bytes)

    @lru_cache(maxsize=64)
    def group(self, episode: str) -> zarr.Group:
        return open_episode(self.dataset.bev_episode(self.name, episode))

    @lru_cache(maxsize=256)
    def _array(self, episode: str, name: str) -> zarr.Array:
        with decoding(self.dataset.bev_episode(self.name, episode) / name, "BEV store array"):
            return self.group(episode)[name]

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
            data = self._read_stored(episode, name.removesuffix("_packed"), frames)
            if name == "bev":
                data = unpack_bev(data, g.attrs["height"], g.attrs["width"])
            out[name] = data
        return out

    def _read_stored(self, episode: str, name: str, frames: slice | np.ndarray | int) -> np.ndarray:
        a = self._array(episode, name)
        length = a.chunks[0]  # frames per chunk
        rows = _frame_numbers(frames, a.shape[0])
        with decoding(self.dataset.bev_episode(self.name, episode) / name, "BEV store array"):  # a damaged chunk
            if rows is None or len(rows) >= min(length, a.shape[0]):  # a chunk's worth, or a whole short episode
                return a.get_orthogonal_selection((frames,)) if isinstance(frames, np.ndarray) else a[frames]
            out = np.empty((len(rows),) + a.shape[1:], a.dtype)
            for c in np.unique(rows // length):
                chunk = self.cache.get((episode, name, int(c)), lambda: a[c * length:(c + 1) * length])
                sel = rows // length == c
                out[sel] = chunk[rows[sel] - c * length]
        return out[0] if isinstance(frames, (int, np.integer)) else out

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
