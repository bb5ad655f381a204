"""Does a slots forecast's MSE say how well it decodes? Moves every slot part of the way from
frame t (Input-Copy) to CarFormer's forecast and prints, for each share of the way, the FG-ARI
of the decoded slots against frame t + f and their MSE against SAVi's slots of t + f, on the same
test samples as `bevkit eval forecast`.

    python bench/forecast_shrink.py data/cpu-big --checkpoint data/cpu-big/carformer/slots-col32-f1-e3/best.pt

The first share is the baseline of the last column (0: Input-Copy). Where the MSE falls and
the FG-ARI falls with it, the two disagree: the forecast is the conditional mean of the next
slot, which decodes to blurred masks (bevkit.carformer.decoded).
"""
import argparse
from pathlib import Path

import numpy as np
import torch

from bevkit.carformer.infer import load_policy
from bevkit.eval.forecast import ForecastSamples
from bevkit.metrics.objects import fg_ari_batch, masks_to_ids, paired_difference, summarise


@torch.inference_mode()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--shares", type=float, nargs="+", default=[0.0, 0.25, 0.5, 1.0])
    args = ap.parse_args()
    fs = ForecastSamples(args.dataset, load_policy(args.checkpoint), samples=args.samples, checkpoint=args.checkpoint)
    scores = {s: [] for s in args.shares}
    errors = {s: [] for s in args.shares}
    for fb in fs.batches():
        for s in args.shares:
            z = fb.now + s * (fb.forecast - fb.now)
            scores[s].append(fg_ari_batch(fb.truth, masks_to_ids(fs.savi.decode(z)[2])))
            errors[s].append(((z - fb.future) ** 2).mean(dim=(1, 2)).numpy())
    print(f"{len(fs.pick)} {fs.split} samples, t+{fs.sc.forecast}, {args.checkpoint}")
    print("share of the way to the forecast   FG-ARI          MSE to SAVi's t+f slots   FG-ARI - copy's (paired, ± s.e.)")
    copy = np.concatenate(scores[args.shares[0]])
    for s in args.shares:
        a = np.concatenate(scores[s])
        f, d = summarise(a), paired_difference(a, copy)  # frames without vehicles at t + f have no FG-ARI
        se = d["se"] if d["se"] == d["se"] else 0.0  # the baseline against itself
        print(f"{s:>32.2f}   {f['mean']:.3f} ± {f['std']:.3f}   {np.concatenate(errors[s]).mean():.4f}"
              f"                    {d['mean']:+.3f} ± {se:.3f}")


if __name__ == "__main__":
    main()
