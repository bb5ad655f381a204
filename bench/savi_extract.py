"""Slot extraction speed: the batched extractor (`bevkit.slots.extract.encode_windows`: the
encoder once per frame, windows gathered, large batches) against a plain per-frame loop over
the same model (each frame's 2-frame clip through `SAVi.encode`, batch 1), in the same run,
on the same frames. Target: >= 25 frames/s for SAVi-30-light at 192 px on 2 CPU cores.

    python bench/savi_extract.py DATASET [--preset light --slots 30] [--frames 128] [--checkpoint PATH]

Without --checkpoint the model has random weights: the cost of a forward pass does not
depend on them (fixed slot-attention rounds). The bf16 row reports its largest deviation from
the fp32 slots, so the speed-up can be weighed against what it changes.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bevkit.slots.data import FrameBank
from bevkit.slots.extract import encode_windows
from bevkit.slots.model import SAVi, load_checkpoint, preset


def timed(fn, repeats: int = 2):
    fn()  # warm-up: oneDNN picks its kernels on the first call
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--preset", default="light")
    ap.add_argument("--slots", type=int, default=30)
    ap.add_argument("--checkpoint")
    ap.add_argument("--frames", type=int, default=128)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = (load_checkpoint(args.checkpoint)[0] if args.checkpoint
             else SAVi(preset(args.preset, num_slots=args.slots))).eval()
    cfg = model.config
    bank = FrameBank(args.dataset, None, cfg.resolution, max_episodes=1)
    prev, cur = bank.windows(0)
    prev, cur = prev[:args.frames], cur[:args.frames]
    n = len(cur)
    print(f"SAVi {args.config}, {cfg.num_slots} slots, {cfg.resolution} px, {model.num_parameters():,} parameters; "
          f"{n} frames of {bank.episodes[0]}; {torch.get_num_threads()} threads")

    @torch.inference_mode()
    def per_frame():
        return np.stack([model.encode(torch.stack([bank.rgb(prev[i:i + 1]), bank.rgb(cur[i:i + 1])], dim=1))[0, 1]
                         .numpy() for i in range(n)])

    t_loop, ref = timed(per_frame, repeats=1)
    t_b32, fp32 = timed(lambda: encode_windows(model, bank, prev, cur, batch=args.batch))
    t_bf, bf = timed(lambda: encode_windows(model, bank, prev, cur, batch=args.batch, bf16=True))
    rows = [("per-frame loop (reference)", t_loop, None), (f"batched {args.batch}, fp32", t_b32, fp32),
            (f"batched {args.batch}, bf16 autocast", t_bf, bf)]
    print(f"{'':34s} {'frames/s':>9s} {'x loop':>7s}  max |slot - loop slot|")
    for name, t, out in rows:
        dev = "" if out is None else f"{np.abs(out - ref).max():.2e}"
        print(f"{name:34s} {n / t:9.1f} {t_loop / t:7.2f}  {dev}")


if __name__ == "__main__":
    main()
