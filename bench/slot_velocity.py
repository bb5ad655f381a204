"""How well a slot's velocity over the ground (`bevkit.data.slot_features.slot_velocity`, what
`bevkit train --slot-velocity` feeds) tells each vehicle's true velocity.

    python bench/slot_velocity.py data/cpu-ref --name col32 --split val

Each vehicle in the BEV's view is paired with the nearest object slot (within 1 m, as in
bench/slot_positions.py); its true velocity is the recorded speed along its heading, in the
ego frame. Prints how often the slot's velocity is known and how far it is from the truth.
"""
import json

import numpy as np
from slot_positions import slot_bench_args
from waypoint_errors import frame_leads

from bevkit.carformer.train import slot_grid
from bevkit.data.carformer import CarFormerDataset, SampleConfig
from bevkit.data.slot_features import VELOCITY_SCALE
from bevkit.raster.bev import BEVConfig
from bevkit.slots.grid import holds_vehicle, slot_ego_positions
from bevkit.stores.io import read_parquet
from bevkit.stores.layout import episode_dir

MATCH = 1.0  # [m]
LEAD_RANGE = 30.0  # [m] the vehicle ahead in the ego's lane, as bench/lead_removal.py finds it


def main() -> None:
    args = slot_bench_args(__doc__.splitlines()[0])
    bev = BEVConfig()
    cfg = SampleConfig(representation="slots", slots_name=args.name, forecast=0,
                       slot_grid=slot_grid(args.dataset, args.name))
    ds = CarFormerDataset(args.dataset, args.split, cfg)
    front, back, half = bev.view  # [m]
    truth, est, known, ego_moving, lead = [], [], [], [], []
    lead_xy = frame_leads(ds, LEAD_RANGE)  # (F, 2)
    for e, ep in enumerate(ds.episodes):
        a = read_parquet(episode_dir(ds.root, ep) / "actors.parquet", "actors").to_pandas()
        a = a[(a.ego_x > -back + 1) & (a.ego_x < front - 1) & (a.ego_y.abs() < half - 1) & (a.frame > 0)]
        for f, g in a.groupby("frame"):
            r = ds.offsets[e] + f
            s = ds.scene[r].astype(np.float32)  # (K, D)
            d = np.linalg.norm(slot_ego_positions(s, bev, args.resolution)[None] - g[["ego_x", "ego_y"]].to_numpy()[:, None],
                               axis=-1)  # (n, K)
            d[:, ~holds_vehicle(s)] = np.inf
            j = d.argmin(1)
            ok = d[np.arange(len(j)), j] < MATCH
            v = ds.scene_velocity[r, j[ok]]  # (m, 3)
            yaw, speed = g.ego_yaw.to_numpy()[ok], g.speed.to_numpy()[ok]
            truth.append(np.column_stack([speed * np.cos(yaw), speed * np.sin(yaw)]))
            est.append(v[:, :2] / VELOCITY_SCALE)
            known.append(v[:, 2] > 0)
            ego_moving.append(np.full(ok.sum(), ds.speed_value[r] > 1.0))
            lead.append((g[["ego_x", "ego_y"]].to_numpy() == lead_xy[r]).all(1)[ok])  # the same table's numbers
    truth, est, known, ego_moving, lead = map(np.concatenate, (truth, est, known, ego_moving, lead))
    err, speed = np.linalg.norm(est - truth, axis=-1), np.linalg.norm(truth, axis=-1)
    print(f"{args.split} split: {len(err)} vehicle-frames paired with an object slot; its velocity known in {known.mean():.0%}")
    out = {"vehicle_frames": len(err), "known": float(known.mean())}
    kinds = {"all": np.ones_like(known), "standing (< 0.5 m/s)": speed < 0.5,
             "moving 0.5 to 5 m/s": (speed >= 0.5) & (speed < 5), "moving >= 5 m/s": speed >= 5,
             "the ego moving (> 1 m/s)": ego_moving, f"the vehicle ahead (<= {LEAD_RANGE:.0f} m)": lead,
             "... moving >= 5 m/s": lead & (speed >= 5)}
    for name, kind in kinds.items():
        m = kind & known
        print(f"  {name:25s} n={kind.sum():5d}, known in {m.sum() / kind.sum():.0%}: error median "
              f"{np.median(err[m]):.2f} m/s, p90 {np.percentile(err[m], 90):.2f}")
        out[name] = {"n": int(kind.sum()), "known": float(m.sum() / kind.sum()), "median": float(np.median(err[m])),
                     "p90": float(np.percentile(err[m], 90))}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
