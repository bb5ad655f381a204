"""What a DAgger round adds: how often its labels brake hard from speed, against the expert's
own episodes (the states a learner reaches and the expert avoids).

    python bench/dagger_labels.py DATASET --round d1

Per training-split frame: the speed the label asks for over its first 0.5 s (|wp1| / 0.5 s)
against the ego's speed. "Hard braking" is a label at most half the current speed from above
5 m/s. "Stops dead" is a label that covers under 0.25 m in its first 0.5 s from above 5 m/s,
which no SUMO vehicle can brake to (even at its 9 m/s^2 emergency deceleration it covers
1.4 m): such labels are artefacts of the fork, as the rounds made before the fork moved into
its own process had (bevkit.backends.sumo.fork). Prints counts and shares for the expert's
episodes and for the round's.

A second table: of the frames in which the ego stands (below 0.1 m/s), the share whose label
moves it at least 0.5 m or 2 m over the whole horizon (|wp_W|, 2 s). The expert's own
labels say "stay" where it stands; a round's say "go" where the learner stands and the
expert would not (a learner stopping short of a queue or a stop line, or starting late).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from bevkit.stages.dagger_round import dagger_episodes
from bevkit.stores import layout
from bevkit.stores.dataset import Dataset
from bevkit.tokenize.split import load_split


W = 4  # waypoints per label (bevkit.episode.N_WAYPOINTS)
STANDING = 0.1  # [m/s]


def label_speeds(root: Path, episodes: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame with a label: the ego's speed [m/s], the label's first-0.5 s speed [m/s] and
    its travel over the horizon [m] (NaN where fewer than W waypoints are valid)."""
    speed, asked, travel = [], [], []
    for e in episodes:
        f = pq.read_table(layout.episode_dir(root, e) / "frames.parquet",
                          columns=["ego_speed", "wp1_x", "wp1_y", f"wp{W}_x", f"wp{W}_y", "waypoints_valid"])
        valid = np.asarray(f["waypoints_valid"])
        ok = valid >= 1
        speed.append(np.asarray(f["ego_speed"])[ok])
        asked.append(np.hypot(np.asarray(f["wp1_x"]), np.asarray(f["wp1_y"]))[ok] / 0.5)
        far = np.hypot(np.asarray(f[f"wp{W}_x"]), np.asarray(f[f"wp{W}_y"]))
        travel.append(np.where(valid >= W, far, np.nan)[ok])
    return np.concatenate(speed), np.concatenate(asked), np.concatenate(travel)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--round", default="d1")
    a = ap.parse_args()
    split = load_split(Dataset(a.dataset).split_path)["routes"]
    expert = [e for e, r in Dataset(a.dataset).episode_routes().items() if split.get(r) == "train"]
    rows = [("expert episodes", expert), (f"round {a.round}", dagger_episodes(a.dataset, a.round))]
    print(f"{'':18} {'frames':>8} {'moving >5 m/s':>14} {'hard braking':>13} {'share of moving':>16} "
          f"{'stops dead':>11} {'share':>7}")
    labels = {name: label_speeds(a.dataset, eps) for name, eps in rows}
    for name, (v, asked, _) in labels.items():
        moving = v > 5.0
        hard = moving & (asked <= 0.5 * v)
        dead = moving & (asked < 0.5)
        n = max(moving.sum(), 1)
        print(f"{name:18} {len(v):8d} {moving.sum():14d} {hard.sum():13d} {100 * hard.sum() / n:15.1f}% "
              f"{dead.sum():11d} {100 * dead.sum() / n:6.1f}%")
    print(f"\n{'':18} {'standing':>8} {'label moves >= 0.5 m':>21} {'>= 2 m':>7} {'median move':>12}")
    for name, (v, _, travel) in labels.items():
        t = travel[(v < STANDING) & ~np.isnan(travel)]
        n = max(len(t), 1)
        print(f"{name:18} {len(t):8d} {100 * (t >= 0.5).sum() / n:20.1f}% {100 * (t >= 2).sum() / n:6.1f}% "
              f"{np.median(t) if len(t) else float('nan'):10.2f} m")


if __name__ == "__main__":
    main()
