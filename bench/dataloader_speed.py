"""Loading speed: CarFormer DataLoader samples/s for `slots` and `attributes`, and random
single-frame reads of the BEV store (frames/s, bytes per frame on disk).

    python bench/dataloader_speed.py [DATASET] [--seconds 6] [--rounds 2] [--routes 24]

Without DATASET a small one is built in a temporary folder first (`bevkit run` of collect,
rasterize and tokenize on `--routes` SUMO grid routes: a few minutes). DATASET must hold
tokenizers (`bevkit fit-tokenizers`) and a BEV store; its slots store `default` is used when
present, otherwise one of random slots (K = 30, D = 128, the paper's SAVi-30 size) is written
to DATASET/slots/bench-random so that the loader moves real-sized data.

Loaders (samples/s over wall time; each loader runs `--rounds` times, interleaved with the
others, and its best round is shown, which a loaded machine skews least):
  trainer default   the DataLoader `bevkit train` builds (carformer.train.train_loader) with the
                    quickstart preset's batch (64) and its default loader_workers (0)
  512, 2 workers    make_loader(ds, 512, workers=2): each worker gathers whole batches and sends
                    each as one shared-memory block
  512, 0 workers    make_loader(ds, 512, workers=0)
  naive             the reference: the same Dataset through __getitem__ and default_collate
                    (batch 512, 2 workers)
Target: >= 50,000 samples/s for slots, trainer default and 512 with 2 workers.

BEV reads (this process's CPU time): `BEVStore.read(episode, frame, ("bev",))`, one frame
(8, H, W) at a time, at uniformly random (episode, frame) over the whole store; cold (a new
store, each chunk decoded at the first frame read of it) and warm (the same frames again,
from the cache of decoded chunks while it holds the store), against zarr reading each frame
itself; whole episodes in order for comparison; bytes of `bev` per frame on disk.
Targets: >= 5,000 random frames/s, <= 4 KB per frame.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

PIPELINE = """name = "loading-bench"
dataset = "data/loading-bench"
workers = 2
[collect]
backend = "sumo"
towns = ["grid"]
routes = {routes}
seeds = 1
route_length = 250.0
min_ds = 50.0
[rasterize]
enlarge = true
[tokenize]
split = "80/10/10"
speed_bins = 14
waypoint_bins = 24
target_bins = 16
"""


def build_dataset(folder: Path, routes: int) -> Path:
    """A small dataset (collect, rasterize, tokenize) under `folder`."""
    pipeline = folder / "pipeline.toml"
    pipeline.write_text(PIPELINE.format(routes=routes))
    root = folder / "ds"
    print(f"building a {routes}-route dataset in {root} ...", flush=True)
    subprocess.run([sys.executable, "-m", "bevkit", "run", str(pipeline), "--dataset", str(root),
                    "--to", "tokenize", "--quiet"], check=True, stdout=subprocess.DEVNULL)
    return root


def slots_store(root: Path) -> str:
    """The slots store to load: `default`, or random slots of the paper's size written once."""
    from bevkit.slots.store import SlotStore, write_slots
    from bevkit.stores import layout
    from bevkit.stores.dataset import Dataset
    try:
        SlotStore(root)
        return "default"
    except Exception:
        for e in layout.kept_episodes(root):
            p = Dataset(root).slots_episode("bench-random", e)
            if not p.exists():
                n = pq.ParquetFile(layout.episode_dir(root, e) / "frames.parquet").metadata.num_rows
                write_slots(p, np.random.default_rng(0).standard_normal((n, 30, 128)), "random")
        return "bench-random"


def throughput(loader, seconds: float) -> float:
    """Samples/s over wall time, after the first batch (which pays the workers' start-up)."""
    it, n, t0 = iter(loader), 0, None
    while True:
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        if t0 is None:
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


def loaders(ds, rep: str) -> dict:
    import torch
    from torch.utils.data import DataLoader

    from bevkit.carformer.config import TrainConfig
    from bevkit.carformer.train import train_loader
    from bevkit.data.carformer import make_loader
    return {
        "trainer default": train_loader(ds, TrainConfig.from_values({"representation": rep}), True, 0, 1)[0],
        "512, 2 workers": make_loader(ds, 512, workers=2),
        "512, 0 workers": make_loader(ds, 512, workers=0),
        "naive": DataLoader(PerSample(ds), batch_size=512, shuffle=True, num_workers=2, multiprocessing_context="fork",
                            persistent_workers=True, collate_fn=torch.utils.data.default_collate),
    }


def bench_loaders(root: Path, seconds: float, rounds: int) -> None:
    from bevkit.data.carformer import CarFormerDataset, SampleConfig
    name = slots_store(root)
    for rep in ("slots", "attributes"):
        ds = CarFormerDataset(root, "train", SampleConfig(representation=rep, slots_name=name))
        found = loaders(ds, rep)
        best = {k: 0.0 for k in found}
        for _ in range(rounds):
            for k, loader in found.items():
                best[k] = max(best[k], throughput(loader, seconds))
        scene = tuple(ds.scene.shape[1:])
        print(f"{rep} ({len(ds)} samples, scene {scene} {ds.scene.dtype}):")
        for k, v in best.items():
            target = "  (target >= 50000)" if rep == "slots" and k in ("trainer default", "512, 2 workers") else ""
            print(f"  {k:16s} {v:9.0f} samples/s, {v / best['naive']:5.1f}x naive{target}")


def random_frames(store, picks: list[tuple[str, int]]) -> float:
    """Frames/s (CPU time) of one BEVStore.read of `bev` per (episode, frame)."""
    t0 = time.process_time()
    for e, f in picks:
        store.read(e, f, ("bev",))
    return len(picks) / (time.process_time() - t0)


def zarr_frames(store, picks: list[tuple[str, int]]) -> float:
    """The same reads with zarr reading each frame (the array opened once per episode)."""
    from bevkit.raster.store import unpack_bev
    arrays = {e: store.group(e)["bev"] for e in store.episodes}
    h, w = int(store.group(store.episodes[0]).attrs["height"]), int(store.group(store.episodes[0]).attrs["width"])
    t0 = time.process_time()
    for e, f in picks:
        unpack_bev(arrays[e][f], h, w)
    return len(picks) / (time.process_time() - t0)


def bench_bev_reads(root: Path, count: int) -> None:
    from bevkit.raster.store import BEVStore
    store = BEVStore(root)
    lengths = {e: store.frames(e) for e in store.episodes}
    frames = sum(lengths.values())
    rng = np.random.default_rng(0)
    eps = rng.choice(store.episodes, count, p=np.array(list(lengths.values())) / frames)
    picks = [(str(e), int(rng.integers(lengths[e]))) for e in eps]
    fresh = BEVStore(root)
    cold = random_frames(fresh, picks)
    warm = random_frames(fresh, picks)
    direct = zarr_frames(store, picks[:max(count // 20, 50)])
    t0 = time.process_time()
    for e in store.episodes:
        store.read(e, arrays=("bev",))
    in_order = frames / (time.process_time() - t0)
    on_disk = sum(f.stat().st_size for f in store.dir.glob("*.zarr/bev/**/*") if f.is_file())
    decoded = sum(store.group(e)["bev"].nbytes for e in store.episodes)
    cache = getattr(fresh, "cache", None)  # the store's cache of decoded chunks, where it has one
    print(f"BEV reads ({frames} frames, {len(store.episodes)} episodes; {decoded / 2 ** 20:.0f} MiB decoded"
          + (f", cache {cache.max_bytes / 2 ** 20:.0f} MiB" if cache else ", no cache") + "):")
    print(f"  random single frames  cold {cold:8.0f} frames/s, warm {warm:8.0f} frames/s (target >= 5000); "
          f"zarr per frame {direct:6.0f} frames/s: {cold / direct:.1f}x cold, {warm / direct:.1f}x warm")
    print(f"  whole episodes        {in_order:8.0f} frames/s")
    print(f"  on disk               {on_disk / frames:8.0f} B/frame of bev (target <= 4096)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path, nargs="?", help="a dataset folder; without it a small one is built")
    ap.add_argument("--seconds", type=float, default=6.0, help="[s] per loader and round")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of every loader, interleaved")
    ap.add_argument("--routes", type=int, default=24, help="routes of the dataset built without DATASET")
    ap.add_argument("--reads", type=int, default=20000, help="random BEV frames read")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bevkit-loading-") as tmp:
        root = args.dataset or build_dataset(Path(tmp), args.routes)
        bench_loaders(root, args.seconds, args.rounds)
        bench_bev_reads(root, args.reads)


if __name__ == "__main__":
    main()
