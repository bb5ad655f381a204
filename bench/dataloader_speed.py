"""CarFormer DataLoader throughput (batch 512, 2 workers) for `slots` and `attributes`, against
a naive per-sample loader (the same Dataset through __getitem__, default collate) in the same
run. Target: >= 20,000 samples/s for `slots` on a 2-core machine.

    python bench/dataloader_speed.py DATASET [--seconds 10]

DATASET must hold tokenizers (`bevkit fit-tokenizers`); a slots store is used when present,
otherwise one of random slots (K = 30, D = 128, the paper's SAVi-30 size) is written to
DATASET/slots/bench-random so the loader moves real-sized data.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq


def throughput(loader, seconds: float) -> float:
    it, n, t0 = iter(loader), 0, None
    while True:
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        if t0 is None:  # the first batch pays the workers' start-up
            t0 = time.perf_counter()
            continue
        n += len(b["speed"])
        if time.perf_counter() - t0 > seconds:
            return n / (time.perf_counter() - t0)


class PerSample:
    """The same samples through __getitem__ only: what a plain map-style Dataset gives."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict:
        return self.ds[i]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--seconds", type=float, default=8.0)
    args = ap.parse_args()
    import torch
    from torch.utils.data import DataLoader

    from bevkit.data.carformer import CarFormerDataset, SampleConfig, make_loader
    from bevkit.slots.store import SlotStore, write_slots
    from bevkit.stores import layout
    from bevkit.stores.dataset import Dataset

    root = args.dataset
    try:
        SlotStore(root)
        name = "default"
    except Exception:
        name = "bench-random"
        for e in layout.kept_episodes(root):
            p = Dataset(root).slots_episode(name, e)
            if not p.exists():
                n = pq.ParquetFile(layout.episode_dir(root, e) / "frames.parquet").metadata.num_rows
                write_slots(p, np.random.default_rng(0).standard_normal((n, 30, 128)), "random")
    for rep in ("slots", "attributes"):
        ds = CarFormerDataset(root, "train", SampleConfig(representation=rep, slots_name=name))
        fast = throughput(make_loader(ds, 512, workers=2), args.seconds)
        naive = throughput(DataLoader(PerSample(ds), batch_size=512, shuffle=True, num_workers=2,
                                      multiprocessing_context="fork", persistent_workers=True,
                                      collate_fn=torch.utils.data.default_collate), args.seconds)
        print(f"{rep:10s} ({len(ds)} samples): batched {fast:9.0f} samples/s, naive per-sample {naive:8.0f} "
              f"samples/s, ratio {fast / naive:.1f}x" + ("  (target >= 20000)" if rep == "slots" else ""))


if __name__ == "__main__":
    main()
