"""What the SAVi input shows of the probe's targets: how well x, y, heading and speed can be
read off what a two-frame clip (t - 1, t) shows of a vehicle, at best.

SAVi sees the other vehicles only (no map, no ego), each as a box of one colour. Of a vehicle
in view at frames t - 1 and t, a clip shows its box's ego-frame place at t and at t - 1 (each in
that frame's own ego frame, as the pictures are), the box's orientation up to a half turn
(sin and cos of twice its ego-relative yaw) and its size. This script regresses the probe's
targets (`bevkit slots probe`: ego-frame x, y, heading sin and cos, speed) on those true
numbers, fitted on the training routes of the dataset's split and scored (R^2) on the held-out
ones, as the probe is:

- linear: a ridge regression on the numbers themselves, the probe's own kind of read-out;
- any function: gradient-boosted trees, near what any read-out of them could reach.

A slot latent that holds exactly what its clip shows is bounded by the second figure; a
target whose figure is below the probe's goal cannot reach it from these images.

    python bench/probe_ceiling.py data/cpu-ref
"""
import argparse

import numpy as np
import pandas as pd
from sklearn.ensemble import HistGradientBoostingRegressor

from bevkit.raster.store import recorded_raster_config
from bevkit.slots.probe import GOALS, TARGETS, fit_probe, in_view, split_parts, target_scores
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import read_parquet
from bevkit.tokenize.split import load_split

SHOWN = ("x", "y", "x_before", "y_before", "sin2", "cos2", "length", "width")  # what a clip shows


def episode_rows(actors: pd.DataFrame, view: tuple[float, float, float]) -> pd.DataFrame:
    """Vehicles in view at frames t - 1 and t -> one row per (vehicle, t): SHOWN and TARGETS."""
    a = actors[in_view(actors.cls.to_numpy(), actors.ego_x.to_numpy(), actors.ego_y.to_numpy(), view)]
    a = a[["frame", "actor_id", "ego_x", "ego_y", "ego_yaw", "speed", "length", "width"]]
    before = a[["frame", "actor_id", "ego_x", "ego_y"]].assign(frame=a.frame + 1)
    rows = a.merge(before, on=["frame", "actor_id"], suffixes=("", "_before"))
    return pd.DataFrame({"x": rows.ego_x, "y": rows.ego_y, "x_before": rows.ego_x_before,
                         "y_before": rows.ego_y_before, "sin2": np.sin(2 * rows.ego_yaw),
                         "cos2": np.cos(2 * rows.ego_yaw), "length": rows.length, "width": rows.width,
                         "heading_sin": np.sin(rows.ego_yaw), "heading_cos": np.cos(rows.ego_yaw),
                         "speed": rows.speed})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--bev", default="bev", help="the BEV store whose view bounds 'in view'")
    args = ap.parse_args()
    data = Dataset(args.dataset)
    view = recorded_raster_config(args.dataset, args.bev).bev.view
    assignment = load_split(data.split_path)["routes"]
    parts = []
    for episode, route in data.episode_routes().items():
        actors = read_parquet(data.episode_dir(episode) / "actors.parquet", "actors").to_pandas()
        parts.append(episode_rows(actors, view).assign(route=route))
    rows = pd.concat(parts, ignore_index=True)
    X, Y, routes = rows[list(SHOWN)].to_numpy(), rows[list(TARGETS)].to_numpy(), rows.route.to_numpy().astype(str)
    train, held = split_parts(routes, assignment)
    print(f"{len(rows)} (vehicle, frame) rows in view at t - 1 and t: {int(train.sum())} on training routes, "
          f"{int(held.sum())} held out")
    trees = [HistGradientBoostingRegressor(max_iter=300, random_state=0).fit(X[train], Y[train, i])
             for i in range(len(TARGETS))]
    results = {"linear": fit_probe(X, Y, routes, assignment)["r2"],  # the probe's own ridge read-out
               "any function": target_scores(Y[held], np.column_stack([t.predict(X[held]) for t in trees]))}
    print(f"{'target':8s} {'goal':>5s} {'linear':>7s} {'any function':>13s}")
    for name, goal in GOALS.items():
        print(f"{name:8s} {goal:5.2f} {results['linear'][name]:7.3f} {results['any function'][name]:13.3f}")


if __name__ == "__main__":
    main()
