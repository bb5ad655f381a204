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

from bevkit.stores.checkpoint import file_hash
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import TMP_PREFIX, atomic_dir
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
        self.dir = Dataset(root).slots_dir(name)
        if not self.dir.exists():
            raise SchemaError(f"{self.dir}: no slots store (run `bevkit slots extract` first)")
        self.episodes = sorted(p.name[:-5] for p in self.dir.glob("*.zarr") if not p.name.startswith(TMP_PREFIX))

    @lru_cache(maxsize=None)
    def group(self, episode: str) -> zarr.Group:
        path = self.dir / f"{episode}.zarr"
        if not path.exists():
            raise SchemaError(f"{path}: episode missing from the slots store")
        g = zarr.open_group(path, mode="r")
        if g.attrs.get("schema") != schema_tag(SCHEMA):
            raise SchemaError(f"{path}: slots schema {g.attrs.get('schema')!r}, this bevkit reads {schema_tag(SCHEMA)!r}")
        return g

    def read(self, episode: str) -> np.ndarray:
        return self.group(episode)["slots"][:]

    def checkpoints(self) -> set[str]:
        return {self.group(e).attrs["checkpoint"] for e in self.episodes}


def find_savi_checkpoint(root: Path, slots_name: str = "default") -> tuple[Path, bool]:
    """The SAVi checkpoint the slots store DATASET/slots/NAME was extracted with (found among
    DATASET/savi/*/checkpoint.pt by hash) and whether extraction ran under bf16."""
    ds = Dataset(root)
    store = SlotStore(root, slots_name)
    digests = store.checkpoints() if store.episodes else set()
    if len(digests) != 1:
        raise SchemaError(f"{store.dir}: expected slots of exactly one SAVi checkpoint, found {len(digests)}")
    digest = digests.pop()
    for path in ds.savi_checkpoints():
        if file_hash(path) == digest:
            return path, ds.slots_extraction_bf16(slots_name)
    raise SchemaError(f"no SAVi checkpoint under {ds.savi_runs} matches the slots store {store.dir} "
                      f"(checkpoint {digest}); pass --savi PATH")


def check_savi_checkpoint(root: Path, path: Path, slots_name: str = "default") -> None:
    """A SAVi checkpoint given by hand must be the one the slots were extracted with."""
    if not Path(path).exists():
        raise SchemaError(f"{path}: no such SAVi checkpoint")
    store = SlotStore(root, slots_name)
    digest = file_hash(path)
    if store.episodes and digest not in store.checkpoints():
        raise SchemaError(f"SAVi checkpoint {path} ({digest}) is not the one the slots store {store.dir} was "
                          f"extracted with ({', '.join(sorted(store.checkpoints()))})")
