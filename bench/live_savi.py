"""The closed-loop agent's SAVi step: the previous frame's encoder features kept from its own
step (`bevkit.agent.savi.LiveSlotEncoder`: one frame through the encoder per step) against
encoding the whole 2-frame clip again every step (the pair through `encode_windows`), on the
same frames, interleaved, batch 1, this process's CPU time.

Frames are the SAVi images of DATASET's first rasterised episode, or random vehicles on black
without one. Prints ms per step of each, the ratio, and the largest difference of the slots
(they differ only by float rounding: one frame per encoder call against two).

    python bench/live_savi.py [--dataset DATASET] [--preset light] [--slots 30] [--steps 30] [--threads 2]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bevkit.agent.savi import LiveSlotEncoder
from bevkit.raster.instances import PALETTE_WITH_BG
from bevkit.slots.config import preset
from bevkit.slots.extract import encode_windows
from bevkit.slots.grid import downsample
from bevkit.slots.model import SAVi


def frames(dataset: str | None, n: int, size: int = 192) -> np.ndarray:
    """(n, size, size) uint8 palette indices."""
    if dataset:
        from bevkit.raster.store import BEVStore
        store = BEVStore(dataset)
        return store.read(store.episodes[0])["savi"][:n]
    rng = np.random.default_rng(0)
    out = np.zeros((n, size, size), np.uint8)
    for k in range(12):  # vehicles drifting across the frame
        x, y, c = rng.integers(10, size - 30), rng.integers(10, size - 30), 1 + k % 14
        for t in range(n):
            out[t, y + t % 8:y + t % 8 + 20, x:x + 9] = c
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset")
    ap.add_argument("--preset", default="light")
    ap.add_argument("--slots", type=int, default=30)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = SAVi(preset(args.preset, num_slots=args.slots)).eval()
    imgs = frames(args.dataset, args.steps)
    kept = LiveSlotEncoder(model, PALETTE_WITH_BG, imgs.shape[-1])
    pair = type(kept._bank)(kept._bank.palette)  # the same palette -> RGB conversion, for two frames
    t_kept = t_again = 0.0
    worst = 0.0
    previous = None
    for t, img in enumerate(imgs):
        t0 = time.process_time()
        a = kept.encode(img)
        t1 = time.process_time()
        # the clip encoded again: this frame and the one before it through the encoder together
        small = np.ascontiguousarray(downsample(img, kept.stride))
        pair.images = np.stack([previous if previous is not None else small, small])
        b = encode_windows(model, pair, np.array([0]), np.array([1]), batch=1)[0].astype(np.float16)
        t2 = time.process_time()
        previous = small
        if t:  # the first step pairs the frame with itself either way
            t_kept, t_again = t_kept + t1 - t0, t_again + t2 - t1
        worst = max(worst, float(np.abs(a.astype(np.float32) - b.astype(np.float32)).max()))
    n = max(len(imgs) - 1, 1)
    print(f"SAVi {args.preset}, {args.slots} slots, {model.config.resolution} px, {args.threads} threads, "
          f"{len(imgs)} frames: features kept {1000 * t_kept / n:.1f} ms/step, clip encoded again "
          f"{1000 * t_again / n:.1f} ms/step ({t_again / t_kept:.2f}x); largest slot difference {worst:.2e}")


if __name__ == "__main__":
    main()
