"""Do the slots say where the vehicles are? Each vehicle in the BEV against the nearest object
slot's attention centroid, in metres; the vehicle ahead in the ego's lane on its own.

    python bench/slot_positions.py data/cpu-ref --name col32 --split val

A slot's last 4 numbers are its attention centroid (y, x) and spread on SAVi's input grid
(bevkit.slots.model, `slot_position`); the grid's cells are evenly spaced from 0 to 1 over
the BEV, which is downsampled to SAVi's resolution, so a centroid maps back to BEV pixels and
through the BEV geometry to the ego frame. Object slots: mean spread below --max-spread. A
CarFormer on slots can brake for a vehicle only as well as these positions allow.
"""
import argparse
import json

import numpy as np

from bevkit.slots.grid import COMPACT_SPREAD
from bevkit.fit_tokenizers import episode_routes, split_path
from bevkit.raster.bev import BEVConfig
from bevkit.slots.grid import slot_ego_positions
from bevkit.slots.store import SlotStore
from bevkit.stores.io import read_parquet
from bevkit.stores.layout import episode_dir
from bevkit.tokenize.split import load_split


def slot_bench_args(description: str, split_help: str = "the split read") -> argparse.Namespace:
    """The options the slot benches share."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("dataset")
    ap.add_argument("--name", default="default", help="slots store")
    ap.add_argument("--split", default="val", help=split_help)
    ap.add_argument("--resolution", type=int, default=32, help="SAVi's input size [px]")
    ap.add_argument("--max-spread", type=float, default=COMPACT_SPREAD,
                    help="object slots: mean spread below this [grid units]")
    return ap.parse_args()


def split_episodes(dataset: str, store: SlotStore, split: str) -> list[str]:
    """The store's episodes whose route is in `split`."""
    routes, of = load_split(split_path(dataset))["routes"], episode_routes(dataset)
    return [e for e in store.episodes if routes.get(of.get(e)) == split]


def main() -> None:
    args = slot_bench_args(__doc__.splitlines()[0])
    bev = BEVConfig()
    store = SlotStore(args.dataset, args.name)
    episodes = split_episodes(args.dataset, store, args.split)
    errors, lead_errors, lead_dx, lone, spreads = [], [], [], [], []
    front, back, half = bev.view  # [m]
    for ep in episodes:
        s = store.read(ep)  # (F, K, D)
        spreads.append(s.reshape(-1, s.shape[-1]).astype(np.float64))
        pos = slot_ego_positions(s, bev, args.resolution)  # (F, K, 2)
        compact = s[..., -2:].mean(-1) < args.max_spread  # (F, K)
        a = read_parquet(episode_dir(args.dataset, ep) / "actors.parquet", "actors").to_pandas()
        a = a[(a.ego_x > -back + 1) & (a.ego_x < front - 1) & (a.ego_y.abs() < half - 1)]
        for f, g in a.groupby("frame"):
            if f >= len(s) or not compact[f].any():
                continue
            p = pos[f][compact[f]]  # (k, 2)
            v = g[["ego_x", "ego_y"]].to_numpy()  # (n, 2)
            d = np.linalg.norm(v[:, None] - p[None], axis=-1)  # (n, k)
            errors.append(d.min(1))
            lone.append(d.min(0))
            lane = np.flatnonzero((v[:, 0] > 0) & (np.abs(v[:, 1]) < 1.6))
            if len(lane):
                i = lane[v[lane, 0].argmin()]
                j = d[i].argmin()
                lead_errors.append(d[i, j])
                lead_dx.append(p[j, 0] - v[i, 0])
    e, le, dx, lo = map(np.concatenate, (errors, [lead_errors], [lead_dx], lone))
    out = {"episodes": len(episodes), "vehicles": len(e), "median_m": float(np.median(e)),
           "within_1m": float((e < 1).mean()), "within_2m": float((e < 2).mean()),
           "p90_m": float(np.percentile(e, 90)), "leads": len(le), "lead_median_m": float(np.median(le)),
           "lead_within_1m": float((le < 1).mean()), "lead_dx_median_m": float(np.median(dx)),
           "object_slots_without_vehicle_2m": float((lo > 2).mean())}
    print(f"{args.split} split, {out['episodes']} episodes, {out['vehicles']} vehicle-frames in the BEV: "
          f"nearest object slot median {out['median_m']:.2f} m, p90 {out['p90_m']:.2f} m, "
          f"within 1 m {out['within_1m']:.1%}, within 2 m {out['within_2m']:.1%}")
    print(f"vehicle ahead in the ego's lane ({out['leads']} frames): median {out['lead_median_m']:.2f} m, "
          f"within 1 m {out['lead_within_1m']:.1%}, slot minus vehicle along x: median {out['lead_dx_median_m']:+.2f} m")
    sd = np.concatenate(spreads).std(axis=0)  # (D,)
    print(f"spread of a slot's numbers: latent median {np.median(sd[:-4]):.2f} (range {sd[:-4].min():.2f} to "
          f"{sd[:-4].max():.2f}); centroid (y, x) {sd[-4]:.3f}, {sd[-3]:.3f} grid units "
          f"(1 m = {1 / (bev.size / bev.pixels_per_metre):.3f})")
    print(f"object slots with no vehicle within 2 m: {out['object_slots_without_vehicle_2m']:.1%}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
