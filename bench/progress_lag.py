"""How far a dataset's recorded route progress lags the ego's place on the route.

    python bench/progress_lag.py DATASET

For every frame of the expert's episodes: the ego centre projected onto the episode's route
(`bevkit.records.Route`, which drops duplicate points, and the nearest projection within
[progress - 2 m, progress + 20 m], the scorer's window) minus the recorded `progress`.
Before BEHAVIOUR["sumo"] 3 the scorer's progress stalled on the duplicate point where two
lane shapes meet, so datasets collected then lag after every junction entry and exit.
Prints the share of frames lagging more than 1 m and 3 m, and the p99 and max lag [m].
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bevkit.fit_tokenizers import episode_routes
from bevkit.metrics.geometry import project_to_polyline
from bevkit.records import Route
from bevkit.stores import layout
from bevkit.stores.io import read_parquet

WINDOW = (2.0, 20.0)  # [m] behind / ahead of the recorded progress, as the scorer searches


def episode_lags(ep_dir: Path) -> np.ndarray:
    r = read_parquet(ep_dir / "route.parquet", "route").to_pydict()
    f = read_parquet(ep_dir / "frames.parquet", "frames", columns=["ego_x", "ego_y", "progress"]).to_pydict()
    route = Route(np.c_[r["x"], r["y"]], r["left"], r["right"], r["in_junction"])
    out = []
    for x, y, p in zip(f["ego_x"], f["ego_y"], f["progress"]):
        lo = max(int(np.searchsorted(route.s, p - WINDOW[0])) - 1, 0)
        hi = max(min(int(np.searchsorted(route.s, p + WINDOW[1])), len(route.s) - 1), lo + 1)
        s, _, _, _ = project_to_polyline(route.points, route.s, np.array([x, y]), lo, hi)
        out.append(s - p)
    return np.asarray(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    root = ap.parse_args().dataset
    lag = np.concatenate([episode_lags(layout.episode_dir(root, e)) for e in sorted(episode_routes(root))])
    print(f"{len(lag)} frames: lag > 1 m {np.mean(lag > 1):.1%}, > 3 m {np.mean(lag > 3):.1%}, "
          f"p99 {np.percentile(lag, 99):.2f} m, max {lag.max():.2f} m")


if __name__ == "__main__":
    main()
