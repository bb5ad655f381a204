"""Which part of a slots forecast costs FG-ARI: the slot vector or its position? Decodes, on
the same test samples as `bevkit eval forecast`, slots that take each part either from the
forecast or from frame t (Input-Copy) and scores them against frame t + f.

    python bench/forecast_parts.py data/cpu-ref --checkpoint data/cpu-ref/carformer/slots-col32-f1-res/best.pt

Rows: `forecast` (the head's slots), `copy` (frame t's), `forecast position` (frame t's vector
with the forecast centroid and spread), `forecast vector` (the forecast vector at frame t's
position), and `true frame` (SAVi on frame t + f). Then, for the slots that own vehicle pixels
at frame t (in the argmax of their decoded alphas) and for the rest: how far their centroid
moves from t to t + f, how far the forecast's is from t + f's, and the same for the slot vector
(mean over slots, in grid units and in the vector's own units); and the spread of each part's
forecast target over the training samples (what `--forecast-standardise` divides by). Needs a
SAVi with slot positions.
"""
import argparse
from pathlib import Path

import numpy as np
import torch

from bevkit.carformer.infer import load_policy
from bevkit.carformer.train import forecast_scale
from bevkit.data.carformer import CarFormerDataset
from bevkit.eval.forecast import _truth, savi_for
from bevkit.metrics.objects import fg_ari_batch, masks_to_ids, summarise
from bevkit.raster.store import BEVStore


@torch.inference_mode()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--samples", type=int, default=256)
    args = ap.parse_args()
    policy = load_policy(args.checkpoint)
    sc = policy.sample_config
    savi = savi_for(args.dataset, sc.slots_name)
    if not savi.config.slot_position:
        raise SystemExit("this SAVi's slots carry no position")
    d = savi.config.slot_size  # the vector; then centroid and spread
    ds = CarFormerDataset(args.dataset, "test", sc, tokenizers=policy.tokenizers)
    store = BEVStore(args.dataset, sc.bev_name)
    pick = np.unique(np.linspace(0, len(ds) - 1, min(args.samples, len(ds))).round().astype(int))
    rows = ("forecast", "copy", "forecast position", "forecast vector", "true frame")
    scores = {r: [] for r in rows}
    # owns vehicle pixels at t -> rows of (centroid move, forecast centroid error, vector move,
    # forecast vector error)
    moves = {True: [], False: []}
    for i in range(0, len(pick), 32):
        idx = pick[i:i + 32]
        b = ds.__getitems__(idx)
        pred = policy.model(policy._inputs(b), heads=("forecast",))["forecast"][:, -1].float()  # (B, K, D)
        copy = b["scene"][:, -1].float()
        slots = {"forecast": pred, "copy": copy,
                 "forecast position": torch.cat([copy[..., :d], pred[..., d:]], -1),
                 "forecast vector": torch.cat([pred[..., :d], copy[..., d:]], -1),
                 "true frame": b["scene_future"][:, -1].float()}
        gt = _truth(store, ds, ds.index[idx] + sc.forecast, savi.config.resolution)
        now = _truth(store, ds, ds.index[idx], savi.config.resolution)
        ids = masks_to_ids(savi.decode(copy)[2])  # (B, h, w)
        fut = slots["true frame"]
        for j in range(len(idx)):
            owners = set(np.unique(ids[j][now[j] > 0]).tolist())
            for k in range(copy.shape[1]):
                moves[k in owners].append([float((fut[j, k, d:d + 2] - copy[j, k, d:d + 2]).norm()),
                                           float((fut[j, k, d:d + 2] - pred[j, k, d:d + 2]).norm()),
                                           float((fut[j, k, :d] - copy[j, k, :d]).norm()),
                                           float((fut[j, k, :d] - pred[j, k, :d]).norm())])
        for r, z in slots.items():
            scores[r].append(fg_ari_batch(gt, masks_to_ids(savi.decode(z)[2])))
    print(f"{len(pick)} test samples, t+{sc.forecast}, {args.checkpoint}")
    for r in rows:
        s = summarise(np.concatenate(scores[r]))
        print(f"{r:18s} FG-ARI {s['mean']:.3f} ± {s['std']:.3f}")
    train = CarFormerDataset(args.dataset, "train", sc, tokenizers=policy.tokenizers)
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
