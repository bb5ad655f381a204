"""Which part of a slots forecast costs FG-ARI: the slot vector or its position, the slots that
hold a vehicle or the others? Decodes, on the same test samples as `bevkit eval forecast`, slots
that take each part either from the forecast or from frame t (Input-Copy) and scores them
against frame t + f.

    python bench/forecast_parts.py data/cpu-ref --checkpoint data/cpu-ref/carformer/slots-cpu-reference-f1/best.pt --samples 2000

Rows: `forecast` (the head's slots), `copy` (frame t's), `forecast position` (frame t's vector
with the forecast centroid and spread), `forecast centroid` and `forecast spread` (the same with
only that half of the place forecast), `forecast vector` (the forecast vector at frame t's
position), `forecast owners` (the forecast for the slots that own vehicle pixels at frame t, in
the argmax of their decoded alphas, frame t's slots for the rest), `forecast others` (the
reverse), and `true frame` (SAVi on frame t + f). Each row's paired difference to `copy` follows its mean (±
standard error), then its mIoU and how much the decoded slots draw (FG-ARI looks only at the
true vehicles' pixels: a forecast that draws more around them is not charged for it). Then, for
the owners and for the rest: how far their centroid moves from t to t + f, how far the
forecast's is from t + f's, and the same for the slot vector (mean over slots, in grid units
and in the vector's own units); and the spread of each part's forecast target over the
training samples (what `slots.forecast_standardise` divides by). Needs a SAVi with slot positions.
"""
import argparse
from pathlib import Path

import numpy as np
import torch

from bevkit.carformer.infer import load_policy
from bevkit.carformer.train import forecast_scale
from bevkit.data.carformer import CarFormerDataset
from bevkit.eval.forecast import ForecastSamples, drawn
from bevkit.metrics.objects import fg_ari_batch, masks_to_ids, miou_batch, paired_difference, summarise


@torch.inference_mode()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--split", default="test", choices=("train", "val", "test"))
    args = ap.parse_args()
    policy = load_policy(args.checkpoint)
    fs = ForecastSamples(args.dataset, policy, split=args.split, samples=args.samples, checkpoint=args.checkpoint)
    savi = fs.savi
    if not savi.config.slot_position:
        raise SystemExit("this SAVi's slots carry no position")
    d, K = savi.config.slot_size, savi.config.num_slots  # the vector; then centroid and spread
    rows = ("forecast", "copy", "forecast position", "forecast centroid", "forecast spread", "forecast vector",
            "forecast owners", "forecast others", "true frame")
    scores = {r: [] for r in rows}
    mious = {r: [] for r in rows}
    pixels = {r: np.zeros(2) for r in rows}  # drawn, of them outside the true vehicles
    # owns vehicle pixels at t -> rows of (centroid move, forecast centroid error, vector move,
    # forecast vector error)
    moves = {True: [], False: []}
    for fb in fs.batches():
        pred, copy, fut = fb.forecast, fb.now, fb.future  # (B, K, D)
        now = fs.truth(fb.rows)
        ids = masks_to_ids(savi.decode(copy)[2])  # (B, h, w); K for pixels no slot drew
        own = torch.zeros(copy.shape[:2], dtype=torch.bool)
        for j in range(len(fb.rows)):
            owners = [k for k in np.unique(ids[j][now[j] > 0]).tolist() if k < K]
            own[j, owners] = True
            for k in range(K):
                moves[bool(own[j, k])].append([float((fut[j, k, d:d + 2] - copy[j, k, d:d + 2]).norm()),
                                               float((fut[j, k, d:d + 2] - pred[j, k, d:d + 2]).norm()),
                                               float((fut[j, k, :d] - copy[j, k, :d]).norm()),
                                               float((fut[j, k, :d] - pred[j, k, :d]).norm())])
        slots = {"forecast": pred, "copy": copy,
                 "forecast position": torch.cat([copy[..., :d], pred[..., d:]], -1),
                 "forecast centroid": torch.cat([copy[..., :d], pred[..., d:d + 2], copy[..., d + 2:]], -1),
                 "forecast spread": torch.cat([copy[..., :d + 2], pred[..., d + 2:]], -1),
                 "forecast vector": torch.cat([pred[..., :d], copy[..., d:]], -1),
                 "forecast owners": torch.where(own[..., None], pred, copy),
                 "forecast others": torch.where(own[..., None], copy, pred),
                 "true frame": fut}
        vehicles = fb.truth > 0  # (B, h, w) the true vehicles at t + f
        for r, z in slots.items():
            recon, _, masks = savi.decode(z)
            ids = masks_to_ids(masks)
            scores[r].append(fg_ari_batch(fb.truth, ids))
            mious[r].append(miou_batch(fb.truth, ids))
            shown = drawn(recon)  # (B, h, w)
            pixels[r] += np.array([shown.sum(), (shown & ~vehicles).sum()])
    print(f"{len(fs.pick)} {fs.split} samples, t+{fs.sc.forecast}, {args.checkpoint}")
    copied = np.concatenate(scores["copy"])
    for r in rows:
        v = np.concatenate(scores[r])
        s, diff = summarise(v), paired_difference(v, copied)  # (d stays the vector's dimension)
        shown, outside = pixels[r]
        print(f"{r:33s} FG-ARI {s['mean']:.3f} ± {s['std']:.3f}   - copy {diff['mean']:+.3f} ± {diff['se']:.3f}   "
              f"mIoU {summarise(np.concatenate(mious[r]))['mean']:.3f}   "
              f"drawn {shown / len(fs.pick):.1f} px a sample, {outside / max(shown, 1):.0%} off the vehicles")
    train = CarFormerDataset(args.dataset, "train", fs.sc, tokenizers=policy.tokenizers)
    scale = forecast_scale(train, policy.model.config.forecast_residual).numpy()
    print(f"spread of the training targets: vector dimensions {scale[:d].mean():.3f} on average, position "
          + " / ".join(f"{v:.3f}" for v in scale[d:d + 4]) + " (y, x, sy, sx)")
    for owns, m in moves.items():
        a = np.asarray(m)
        print(f"slots {'owning' if owns else 'without'} vehicle pixels at t ({len(a)}): centroid moves {a[:, 0].mean():.4f}, "
              f"forecast centroid off by {a[:, 1].mean():.4f}; vector moves {a[:, 2].mean():.3f}, forecast vector "
              f"off by {a[:, 3].mean():.3f}")


if __name__ == "__main__":
    main()
