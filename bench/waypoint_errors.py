"""Where waypoint error comes from: constant velocity per split (standing vs moving frames),
and, with --checkpoint, how much of the expert's braking and starting a CarFormer predicts
(and how often the controller brakes for its waypoints where it brakes for the expert's),
and how far it would move where the expert stands.

    python bench/waypoint_errors.py data/cpu-ref
    python bench/waypoint_errors.py data/cpu-ref --checkpoint data/cpu-ref/carformer/attributes-cpu-reference/best.pt

Speeds are what the agent's controller reads from waypoints (`bevkit.control.desired_speed`).
"""
import argparse

import numpy as np
import torch

from bevkit.carformer.baselines import constant_velocity
from bevkit.control import brakes, desired_speed
from bevkit.data.carformer import STANDING, STANDING_TRAVEL, CarFormerDataset, SampleConfig
from bevkit.stores.io import read_parquet
from bevkit.stores.layout import episode_dir


HALF_LANE = 1.6  # [m] a vehicle this near the ego's axis is in its lane


def frame_leads(ds: CarFormerDataset, max_range: float = np.inf) -> np.ndarray:
    """(F, 2) for each frame of ds's episodes: the ego-frame (x, y) [m] of the nearest vehicle
    ahead in the ego's lane (its centre within HALF_LANE of the ego's axis) within max_range,
    as the episode's actors table records it; nan where there is none."""
    out = np.full((int(ds.offsets[-1]), 2), np.nan)
    for e, ep in enumerate(ds.episodes):
        a = read_parquet(episode_dir(ds.root, ep) / "actors.parquet", "actors").to_pandas()
        a = a[(a.ego_x > 0) & (a.ego_x <= max_range) & (a.ego_y.abs() < HALF_LANE)]
        first = a.sort_values("ego_x").groupby("frame").head(1)
        out[ds.offsets[e] + first.frame.to_numpy()] = first[["ego_x", "ego_y"]].to_numpy()
    return out


def leads(ds: CarFormerDataset, max_range: float = np.inf) -> np.ndarray:
    """(N, 2) frame_leads for each sample of ds."""
    return frame_leads(ds, max_range)[ds.index]


def lead_gaps(ds: CarFormerDataset) -> np.ndarray:
    """(N,) for each sample of ds: the distance [m] ahead of its lead (leads), centre to
    centre; inf where there is none."""
    return np.nan_to_num(leads(ds)[:, 0], nan=np.inf)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--checkpoint", help="a CarFormer best.pt: compare its speed changes with the expert's (val)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for split in ("train", "val", "test"):
        ds = CarFormerDataset(args.dataset, split, SampleConfig(representation="attributes", forecast=0))
        t = ds.index
        v, wp = ds.speed_value[t], ds.waypoints[t]
        err = np.abs(constant_velocity(v, wp.shape[1]) - wp)
        still = v < STANDING
        print(f"{split:5s} {len(t):5d} samples: constant velocity L1 {err.mean():.3f} m; standing {still.mean():.0%} "
              f"(L1 {err[still].mean():.3f} m), moving L1 {err[~still].mean():.3f} m")
        stays = still & (np.linalg.norm(wp[:, -1], axis=-1) < STANDING_TRAVEL)  # what --keep-standing thins
        print(f"      standing and staying so {stays.mean():.0%}, starting off {int((still & ~stays).sum())}")
    if not args.checkpoint:
        return
    from bevkit.carformer.infer import load_policy
    policy = load_policy(args.checkpoint)
    ds = CarFormerDataset(args.dataset, "val", policy.sample_config, tokenizers=policy.tokenizers)
    pred = np.concatenate([policy.predict(ds.__getitems__(np.arange(s, min(s + 256, len(ds)))))
                           for s in range(0, len(ds), 256)])
    t = ds.index
    v, truth = ds.speed_value[t], ds.waypoints[t]
    want, got = desired_speed(truth), desired_speed(pred)
    cases = {"expert brakes (desired < 0.8 x speed, speed > 2)": (want < 0.8 * v) & (v > 2),
             "... at speed (speed > 8)": (want < 0.8 * v) & (v > 8),
             "controller brakes for the labels (bevkit.control.brakes, speed >= 1)": brakes(truth, v) & (v >= 1),
             "expert starts (speed < 0.5, desired > speed + 1)": (want > v + 1) & (v < 0.5),
             "steady (|desired - speed| < 0.3, speed > 2)": (np.abs(want - v) < 0.3) & (v > 2)}
    model_brakes = brakes(pred, v)
    gap = lead_gaps(ds)
    for name, m in cases.items():
        print(f"{name}: n={m.sum()}, speed {v[m].mean():.2f}, expert desired {want[m].mean():.2f}, "
              f"model desired {got[m].mean():.2f} m/s; the controller brakes for the model's in {model_brakes[m].mean():.0%}")
        g = gap[m]
        print(f"    vehicle ahead in the ego's lane: within 30 m (what the BEV shows ahead) {(g <= 30).mean():.0%}, "
              f"30 to 50 m {((g > 30) & (g <= 50)).mean():.0%}, none within 50 m {(g > 50).mean():.0%}")
    stays = (v < STANDING) & (np.linalg.norm(truth[:, -1], axis=-1) < STANDING_TRAVEL)
    print(f"expert stands and stays (speed < {STANDING}, last waypoint within {STANDING_TRAVEL} m): n={stays.sum()}, "
          f"model's last waypoint {np.linalg.norm(pred[stays][:, -1], axis=-1).mean():.2f} m ahead "
          f"(expert {np.linalg.norm(truth[stays][:, -1], axis=-1).mean():.2f} m)")


if __name__ == "__main__":
    main()
