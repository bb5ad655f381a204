"""The slots store: one Zarr v3 group per episode under DATASET/slots/NAME/.

    EPISODE.zarr/slots  (F, K, D) float16   slots of every frame, in frame order
    attrs: schema "slots/vN", checkpoint (hash of the SAVi checkpoint), K, D, frames
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from bevkit.raster.store import recorded_raster_config
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import atomic_dir
from bevkit.stores.read import decoding
from bevkit.stores.schema import SchemaError, schema_tag

SCHEMA = "slots"


def write_slots(path: Path, slots: np.ndarray, checkpoint: str, extra: dict | None = None) -> None:
    """slots (F, K, D) -> one episode's group, atomically."""
    slots = np.asarray(slots, dtype=np.float16)
    with atomic_dir(Path(path)) as tmp:
        g = zarr.open_group(tmp, mode="w")
        a = g.create_array("slots", shape=slots.shape, chunks=(256,) + slots.shape[1:], dtype="float16",
                           compressors=ZstdCodec(level=1))
        if len(slots):
            a[:] = slots
        g.attrs.update({"schema": schema_tag(SCHEMA), "checkpoint": checkpoint, "frames": int(slots.shape[0]),
                        "num_slots": int(slots.shape[1]), "slot_size": int(slots.shape[2]), **(extra or {})})


class SlotStore:
    def __init__(self, root: Path, name: str = "default"):
        self.dataset, self.name = Dataset(root), name
        self.dir = self.dataset.slots_dir(name)
        if not self.dir.exists():
            raise SchemaError(f"{self.dir}: no slots store (run `bevkit slots extract` first)")
        self.episodes = self.dataset.slots_episodes(name)

    @lru_cache(maxsize=None)
    def group(self, episode: str) -> zarr.Group:
        path = self.dataset.slots_episode(self.name, episode)
        if not path.exists():
            raise SchemaError(f"{path}: episode missing from the slots store")
        with decoding(path, "slots store episode"):
            g = zarr.open_group(path, mode="r")
            tag = g.attrs.get("schema")
        if tag != schema_tag(SCHEMA):
            raise SchemaError.mismatch(path, tag, SCHEMA, "slots ")
        return g

    def read(self, episode: str) -> np.ndarray:
        with decoding(self.dataset.slots_episode(self.name, episode) / "slots", "slots store array"):  # a damaged chunk
            return self.group(episode)["slots"][:]

    def checkpoints(self) -> set[str]:
        return {self.group(e).attrs["checkpoint"] for e in self.episodes}


def slot_geometry(root: Path, slots_name: str):
    """(BEV config, SAVi resolution) of slots/NAME, from the BEV store it was extracted from."""
    store = SlotStore(root, slots_name)
    if not store.episodes:
        raise SchemaError(f"{store.dir}: the slots store holds no episodes")
    attrs = store.group(store.episodes[0]).attrs
    return recorded_raster_config(root, attrs.get("bev", "bev")).bev, int(attrs["resolution"])
