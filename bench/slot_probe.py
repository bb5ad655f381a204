"""Do the slots say how fast the vehicle ahead moves? A probe from the lead vehicle's slot to
its speed, fitted on the train split and scored on another.

    python bench/slot_probe.py data/cpu-ref --name col32 --split val

For each frame with a vehicle ahead in the ego's lane inside the BEV, the object slot nearest
to it (as in bench/slot_positions.py) is the input, and the targets are the lead's speed and
its closing speed (the ego's speed minus the lead's speed along the ego's heading) [m/s]. A
single BEV frame shows no motion, so whatever the slot knows of speed comes from SAVi's
2-frame clip (t - 1, t). Attribute vectors carry each vehicle's speed exactly; a slots
CarFormer can tell a queue from moving traffic only as well as this probe can.

Rows: the train mean (no information), ridge regression and a small MLP on the whole slot, the
same MLP on the slot's place alone (its last 4 numbers: centroid and spread), and on its place
with the change of its centroid since the frame before (the same slot index in the stored
slots of t - 1, a separate clip).
"""
import json

import numpy as np
from sklearn.linear_model import Ridge
from sklearn.neural_network import MLPRegressor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from slot_positions import slot_bench_args, split_episodes

from bevkit.raster.bev import BEVConfig
from bevkit.slots.grid import slot_ego_positions
from bevkit.slots.store import SlotStore
from bevkit.stores.io import read_parquet
from bevkit.stores.layout import episode_dir

LANE = 1.6  # [m] half a lane: a vehicle this near the ego's axis is in its lane


def lead_samples(dataset: str, store: SlotStore, episodes: list[str], bev: BEVConfig, resolution: int,
                 max_spread: float) -> tuple[np.ndarray, np.ndarray]:
    """-> slots (N, D + 2) of the lead vehicle's nearest object slot with its centroid's change
    since the frame before, targets (N, 2): lead speed and closing speed [m/s]."""
    front, _, half = bev.view  # [m]
    xs, ys = [], []
    for ep in episodes:
        s = store.read(ep)  # (F, K, D)
        pos = slot_ego_positions(s, bev, resolution)  # (F, K, 2)
        compact = s[..., -2:].mean(-1) < max_spread  # (F, K)
        d = episode_dir(dataset, ep)
        ego_speed = read_parquet(d / "frames.parquet", "frames").column("ego_speed").to_numpy()
        a = read_parquet(d / "actors.parquet", "actors").to_pandas()
        a = a[(a.ego_x > 0) & (a.ego_x < front - 1) & (a.ego_y.abs() < min(LANE, half - 1))]
        for f, g in a.groupby("frame"):
            if f >= len(s) or not compact[f].any():
                continue
            lead = g.loc[g.ego_x.idxmin()]
            k = np.flatnonzero(compact[f])
            j = k[np.linalg.norm(pos[f, k] - [lead.ego_x, lead.ego_y], axis=-1).argmin()]
            along = lead.speed * np.cos(lead.ego_yaw)  # ego_yaw: the lead's heading in the ego frame
            # the same slot one frame earlier: with slots bound by colour, slot j then is mostly
            # the same vehicle, so the change of its centroid is the lead's motion in the ego frame
            xs.append(np.concatenate([s[f, j], s[f, j, -4:-2] - s[max(f - 1, 0), j, -4:-2]]))
            ys.append((lead.speed, ego_speed[f] - along))
    return np.asarray(xs, np.float64), np.asarray(ys, np.float64)


def main() -> None:
    args = slot_bench_args(__doc__.splitlines()[0], "the split scored (the probes fit on train)")
    bev = BEVConfig()
    store = SlotStore(args.dataset, args.name)
    split = {n: split_episodes(args.dataset, store, n) for n in ("train", args.split)}
    xtr, ytr = lead_samples(args.dataset, store, split["train"], bev, args.resolution, args.max_spread)
    xte, yte = lead_samples(args.dataset, store, split[args.split], bev, args.resolution, args.max_spread)
    print(f"lead vehicles: {len(xtr)} train frames, {len(xte)} {args.split} frames; "
          f"{args.split}: lead standing (< 0.5 m/s) in {(yte[:, 0] < 0.5).mean():.1%}")

    def mlp():
        return make_pipeline(StandardScaler(), MLPRegressor(hidden_layer_sizes=(128, 128), max_iter=300,
                                                            early_stopping=True, random_state=0))

    probes = {"train mean": None, "ridge, whole slot": lambda: make_pipeline(StandardScaler(), Ridge(1.0)),
              "MLP, whole slot": mlp, "MLP, place only": mlp, "MLP, place and its change since t - 1": mlp}
    out = {"train_frames": len(xtr), "frames": len(xte)}
    print(f"| probe | lead speed MAE [m/s] | R2 | closing speed MAE [m/s] | R2 | standing told apart |")
    print("|---|---|---|---|---|---|")
    for name, make in probes.items():
        cols = {"MLP, place only": slice(-6, -2), "MLP, place and its change since t - 1": slice(-6, None)}.get(
            name, slice(None, -2))
        row = {}
        for t, target in ((0, "lead_speed"), (1, "closing_speed")):
            if make is None:
                pred = np.full(len(yte), ytr[:, t].mean())
            else:
                pred = make().fit(xtr[:, cols], ytr[:, t]).predict(xte[:, cols])
            err = np.abs(pred - yte[:, t])
            r2 = 1 - ((pred - yte[:, t]) ** 2).sum() / ((yte[:, t] - yte[:, t].mean()) ** 2).sum()
            row[target] = {"mae": float(err.mean()), "r2": float(r2)}
            if t == 0:
                # standing leads: is the predicted speed below 0.5 m/s exactly where the truth is
                row["standing_accuracy"] = float(((pred < 0.5) == (yte[:, 0] < 0.5)).mean())
        out[name] = row
        print(f"| {name} | {row['lead_speed']['mae']:.2f} | {row['lead_speed']['r2']:.2f} | "
              f"{row['closing_speed']['mae']:.2f} | {row['closing_speed']['r2']:.2f} | {row['standing_accuracy']:.1%} |")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
