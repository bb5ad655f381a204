"""How far the expert drives from the route polyline the policies are given.

    python bench/route_offset.py data/cpu-ref

A learned policy sees the route polyline (route vectors, target point) and no lane markings,
so frames where the expert drives a lane beside the polyline teach it that an offset of a
lane width is as good as none, and it never learns to steer back. Prints percentiles of the
ego centre's distance to the polyline over all kept episodes, and the share beyond 1.5 m
(about half a lane).
"""
import argparse

import numpy as np

from bevkit.stores.io import read_parquet
from bevkit.stores.layout import episode_dir, kept_episodes


def distances(root, episode: str) -> np.ndarray:
    """(F,) [m] of the ego centre to the nearest route point (points are about 1 m apart)."""
    d = episode_dir(root, episode)
    frames = read_parquet(d / "frames.parquet", "frames", columns=["ego_x", "ego_y"])
    route = read_parquet(d / "route.parquet", "route")
    ego = np.stack([frames["ego_x"].to_numpy(), frames["ego_y"].to_numpy()], axis=1)  # (F, 2)
    pts = np.stack([route["x"].to_numpy(), route["y"].to_numpy()], axis=1)  # (N, 2)
    return np.sqrt(((ego[:, None] - pts[None]) ** 2).sum(-1)).min(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    args = ap.parse_args()
    episodes = kept_episodes(args.dataset)
    d = np.concatenate([distances(args.dataset, e) for e in episodes])
    p = np.percentile(d, [50, 90, 95, 99])
    print(f"{len(episodes)} episodes, {len(d)} frames: distance to the route polyline [m] "
          f"p50 {p[0]:.2f}  p90 {p[1]:.2f}  p95 {p[2]:.2f}  p99 {p[3]:.2f}; "
          f"beyond 1.5 m: {100 * (d > 1.5).mean():.1f}% of frames")


if __name__ == "__main__":
    main()
