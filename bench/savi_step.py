"""What a SAVi training step costs at 64 px against 32 px: the `cpu` preset at both input
sizes (the decoder's broadcast grid scales with them), batch 16, one thread, the same clips.

    python bench/savi_step.py data/cpu-ref --steps 20

Prints seconds per step for each and their ratio (64 px is the reference, measured in the
same run). Run it on an otherwise idle machine.
"""
import argparse
import time

import numpy as np
import torch

from bevkit.slots.data import FrameBank
from bevkit.slots.model import SAVi, preset
from bevkit.slots.train import SlotTrainConfig, train_step


def seconds_per_step(resolution: int, root: str, steps: int, batch: int) -> float:
    cfg = SlotTrainConfig(preset="cpu", resolution=resolution, batch_size=batch, steps=steps)
    torch.manual_seed(0)
    model = SAVi(preset("cpu", resolution=resolution))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    bank = FrameBank(root, "train", resolution)
    rng = np.random.default_rng(0)
    clips = [bank.sample(rng, batch) for _ in range(steps + 2)]
    for video in clips[:2]:  # warm-up: first calls pay for allocation
        train_step(model, opt, video, 0, cfg)
    t0 = time.perf_counter()
    for i, video in enumerate(clips[2:]):
        train_step(model, opt, video, i, cfg)
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=16)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ref = seconds_per_step(64, args.dataset, args.steps, args.batch_size)
    print(f"64 px: {ref:.3f} s/step (reference)")
    t = seconds_per_step(32, args.dataset, args.steps, args.batch_size)
    print(f"32 px: {t:.3f} s/step, {ref / t:.1f}x faster")


if __name__ == "__main__":
    main()
