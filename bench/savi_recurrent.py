"""Windowed against recurrent slots: does carrying SAVi's slots through a whole episode keep
each vehicle in its slot without losing segmentation quality?

    python bench/savi_recurrent.py data/cpu-ref --checkpoint data/cpu-ref/savi/p32/checkpoint.pt

`windowed` is what extraction does now: each frame from its own clip (t-1, t), from the
initial slots. `recurrent` runs the episode frame by frame, each frame starting from the
predictor's forecast of the one before (SAVi's own recurrence). For each: FG-ARI of the
decoded masks on every frame of the test episodes, and the share of object slots that keep
their index between frames (bench/slot_identity.py).
"""
import argparse
import time

import numpy as np
import torch

from bevkit.metrics.objects import fg_ari_batch, masks_to_ids, summarise
from bevkit.slots.data import FrameBank
from bevkit.slots.extract import encode_windows
from bevkit.slots.model import load_checkpoint
from slot_identity import index_kept


@torch.inference_mode()
def recurrent(model, bank: FrameBank, frames: np.ndarray) -> np.ndarray:
    """Slots (F, K, slot_dim) of consecutive frames, each continuing from the one before."""
    out, prev = [], None
    for f in frames:
        slots = model.encode(bank.rgb(np.array([f]))[None], prev)  # (1, 1, K, slot_dim)
        prev = slots[:, 0]
        out.append(slots[0, 0].numpy())
    return np.stack(out)


@torch.inference_mode()
def fg_ari(model, slots: np.ndarray, gt: np.ndarray) -> np.ndarray:
    _, _, masks = model.decode(torch.from_numpy(slots))  # (F, K, 1, h, w)
    return fg_ari_batch(gt, masks_to_ids(masks))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--episodes", type=int, default=5)
    args = ap.parse_args()
    model, _ = load_checkpoint(args.checkpoint)
    model.eval()
    bank = FrameBank(args.dataset, args.split, model.config.resolution, with_instances=True,
                     max_episodes=args.episodes)
    encoders = {"windowed": lambda prev, cur: encode_windows(model, bank, prev, cur),
                "recurrent": lambda prev, cur: recurrent(model, bank, cur)}
    aris = {name: [] for name in encoders}
    kept, total, seconds = dict.fromkeys(encoders, 0), dict.fromkeys(encoders, 0), dict.fromkeys(encoders, 0.0)
    for e in range(len(bank.episodes)):
        prev, cur = bank.windows(e)
        for name, encode in encoders.items():
            t = time.perf_counter()
            slots = encode(prev, cur)
            seconds[name] += time.perf_counter() - t
            aris[name].append(fg_ari(model, slots, bank.instances[cur]))
            k, n = index_kept(slots)
            kept[name], total[name] = kept[name] + k, total[name] + n
    frames = sum(len(a) for a in aris["windowed"])
    print(f"{len(bank.episodes)} {args.split} episodes, {frames} frames at {model.config.resolution} px")
    for name in encoders:
        a = summarise(np.concatenate(aris[name]))
        print(f"{name:9s}  FG-ARI {a['mean']:.3f} ± {a['std']:.3f}  slots keeping their index "
              f"{kept[name] / total[name]:.1%}  ({seconds[name]:.1f} s)")

if __name__ == "__main__":
    main()
