"""Frames for SAVi: the SAVi input images (and instance ids) of a split, in memory, served as
random 2-frame clips (consecutive frames, 0.5 s apart) or as per-episode windows."""
from __future__ import annotations

import numpy as np
import torch

from bevkit.raster.store import BEVStore
from bevkit.slots.grid import downsample
from bevkit.stores.dataset import Dataset
from bevkit.stores.schema import SchemaError
from bevkit.tokenize.split import SPLITS, load_split


def split_episodes(root, split: str | None, store: BEVStore) -> list[str]:
    """The store's episodes of one split (None: all of them)."""
    if split is None:
        return list(store.episodes)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}")
    ds = Dataset(root)
    assignment = load_split(ds.split_path)["routes"]
    routes = ds.episode_routes()
    eps = [e for e in store.episodes if assignment.get(routes.get(e)) == split]
    return eps


class FrameBank:
    """Palette-index images (N, h, w) uint8 of some episodes, downsampled by `stride`, with
    the instance ids beside them and the episode boundaries."""

    def __init__(self, root, split: str | None, resolution: int, bev_name: str = "bev", with_instances: bool = False,
                 max_episodes: int | None = None, episodes: list[str] | None = None):
        """`episodes` picks these of the store's episodes instead of a split."""
        store = BEVStore(root, bev_name)
        self.split = split
        if episodes is not None:
            missing = sorted(set(episodes) - set(store.episodes))
            if missing:
                raise SchemaError(f"{store.dir}: {len(missing)} episode(s) not rasterised (e.g. {missing[0]})")
            self.episodes = list(episodes)[:max_episodes]
        else:
            self.episodes = split_episodes(root, split, store)[:max_episodes]
        if not self.episodes:
            raise SchemaError(f"no rasterised episodes in the {split} split of {root}")
        g = store.group(self.episodes[0])
        size = int(g.attrs["height"])
        if size % resolution:
            raise ValueError(f"resolution {resolution} does not divide the BEV size {size}")
        self.stride = size // resolution
        s = self.stride
        arrays = ("savi", "instances") if with_instances else ("savi",)
        data = [store.read(e, arrays=arrays) for e in self.episodes]
        self.images = np.concatenate([downsample(d["savi"], s) for d in data])
        self.instances = (np.concatenate([downsample(d["instances"], s) for d in data])
                          if with_instances else None)
        lengths = np.array([len(d["savi"]) for d in data])
        self.offsets = np.concatenate([[0], np.cumsum(lengths)])
        self.palette = torch.from_numpy(store.palette.astype(np.float32) / 255.0)  # (15, 3)
        self._starts: dict[int, np.ndarray] = {}  # clip length -> its starts, built once (sample runs every step)
        self.clip_starts = self.starts(2)

    def starts(self, length: int) -> np.ndarray:
        """Global indices of the frames a `length`-frame clip can start at without leaving its episode."""
        if length not in self._starts:
            lengths = np.diff(self.offsets)
            starts = [np.arange(o, o + n - length + 1) for o, n in zip(self.offsets[:-1], lengths) if n >= length]
            self._starts[length] = np.concatenate(starts) if starts else np.zeros(0, np.int64)
        return self._starts[length]

    def __len__(self) -> int:
        return len(self.images)

    def rgb(self, idx: np.ndarray) -> torch.Tensor:
        """Frames idx (...,) -> (..., 3, h, w) float RGB in [0, 1]."""
        img = torch.from_numpy(self.images[idx].astype(np.int64))
        return self.palette[img].movedim(-1, -3)

    def clips(self, starts: np.ndarray, length: int = 2) -> torch.Tensor:
        """(B,) clip starts -> (B, length, 3, h, w)."""
        return self.rgb(starts[:, None] + np.arange(length)[None, :])

    def sample(self, rng: np.random.Generator, batch: int, length: int = 2) -> torch.Tensor:
        starts = self.starts(length)
        if not len(starts):
            raise SchemaError(f"no episode of the {self.split} split has {length} frames for a clip")
        return self.clips(rng.choice(starts, size=batch), length)

    def windows(self, episode_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame pairs (t-1, t) of one episode (t = 0 pairs with itself): (F,), (F,) global indices."""
        o, n = self.offsets[episode_index], self.offsets[episode_index + 1] - self.offsets[episode_index]
        t = np.arange(o, o + n)
        return np.maximum(t - 1, o), t
