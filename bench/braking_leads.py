"""How far ahead is the nearest vehicle in the ego's lane when the expert brakes?

    python bench/braking_leads.py data/cpu-ref

Frames with the ego above 2 m/s, desired speed (first two waypoints) below 0.8 x its speed
and no light hazard; "in lane": ego-frame x > 0 and |y| < 1.6 m. An attribute model sees
vehicles within its object radius (30 m by default) only. Then by the ego's speed: how many
braking frames have their lead in the lane beyond the BEV's view ahead (the slots models see
that far), and how far the nearest vehicle ahead in lane is (median).
"""
import argparse

import numpy as np

from bevkit.agent.raster import recorded_raster_config
from bevkit.stores.io import read_parquet
from bevkit.stores.layout import episode_dir, kept_episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    args = ap.parse_args()
    leads, speeds = [], []
    for ep in kept_episodes(args.dataset):
        f = read_parquet(episode_dir(args.dataset, ep) / "frames.parquet", "frames").to_pandas()
        a = read_parquet(episode_dir(args.dataset, ep) / "actors.parquet", "actors").to_pandas()
        desired = np.hypot(f.wp2_x - f.wp1_x, f.wp2_y - f.wp1_y).to_numpy() / 0.5
        v = f.ego_speed.to_numpy()
        ahead = a[(a.ego_x > 0) & (a.ego_y.abs() < 1.6)].groupby("frame").ego_x.min()
        lead = np.full(len(f), np.inf)
        lead[ahead.index.to_numpy()] = ahead.to_numpy()
        braking = (v > 2) & (desired < 0.8 * v) & (f.waypoints_valid.to_numpy() >= 4) & ~f.light_hazard.to_numpy()
        leads.append(lead[braking])
        speeds.append(v[braking])
    d, v = np.concatenate(leads), np.concatenate(speeds)
    print(f"{len(d)} braking frames: nearest vehicle ahead in lane within 30 m {100 * (d < 30).mean():.0f}%, "
          f"30-50 m {100 * ((d >= 30) & (d < 50)).mean():.0f}%, none within 50 m {100 * np.isinf(d).mean():.0f}%")
    view = recorded_raster_config(args.dataset).bev.view[0]  # [m] ahead
    for lo, hi in ((2, 6), (6, 10), (10, np.inf)):
        band = (v >= lo) & (v < hi) & np.isfinite(d)
        print(f"  ego {lo:g} to {hi:g} m/s: {band.sum()} braking frames with a vehicle ahead in lane within 50 m, "
              f"its median distance {np.median(d[band]):.1f} m, beyond the BEV's {view:.1f} m ahead in "
              f"{100 * (d[band] > view).mean():.0f}%")


if __name__ == "__main__":
    main()
