"""How many object slots does SAVi give each vehicle? Per val frame, the simulator's vehicles
the BEV shows against the object vectors read off the slots (`bevkit.data.carformer.
slot_object_vectors`), with every object slot kept and with one per vehicle (DUPLICATE_GAP).

    python bench/slot_objects.py data/cpu-ref --name col32-k18 [--velocity-match]

A vehicle counts as found when an object lies within MATCH of its centre; an object as on a
vehicle when one lies within MATCH of it. Speeds: the found vehicles', against the nearest
object's (0 where its slot's velocity is not known: it reads as standing).
"""
import argparse
from dataclasses import replace

import numpy as np

from bevkit.raster.store import recorded_raster_config
from bevkit.carformer.train import slot_grid
from bevkit.data.carformer import CarFormerDataset, SampleConfig
from bevkit.data.slot_features import DUPLICATE_GAP, slot_object_vectors
from bevkit.slots.grid import centroids_in_metres, holds_vehicle

MATCH = 2.0  # [m]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--name", default="col32", help="slots store")
    ap.add_argument("--split", default="val")
    ap.add_argument("--velocity-match", action="store_true",
                    help="slot velocities with SampleConfig.velocity_match (unknown ones from the nearest slot before)")
    args = ap.parse_args()
    sim = CarFormerDataset(args.dataset, args.split, SampleConfig(representation="attributes", object_radius=50.0))
    st = sim.tokenizers.normalisation["attributes"]
    truth = np.where(sim.scene_mask[..., None], sim.scene * np.float32(st["std"]) + np.float32(st["mean"]), np.nan)
    ahead, behind, side = recorded_raster_config(args.dataset, sim.cfg.bev_name).bev.view
    shown = sim.scene_mask & (truth[..., 0] <= ahead) & (truth[..., 0] >= -behind) & (np.abs(truth[..., 1]) <= side)
    grid = slot_grid(args.dataset, args.name)
    slots = CarFormerDataset(args.dataset, args.split, replace(SampleConfig(representation="slots", forecast=0),
                                                                  slots_name=args.name, slot_grid=grid,
                                                                  velocity_match=args.velocity_match),
                             tokenizers=sim.tokenizers)
    raw = slots.scene.astype(np.float64)  # (F, K, D), frames of the same episodes in the same order
    vel = slots.scene_velocity
    print(f"{args.split}: {len(raw)} frames, {shown.sum(1).mean():.2f} vehicles in the BEV's view per frame "
          f"({ahead:.1f} m ahead, {behind:.1f} m behind, {side:.1f} m to each side)")
    every = None  # (vectors, counts) of every object slot, for the pairs below
    for label, gap in (("every object slot", 0.0), (f"one per vehicle (gap {DUPLICATE_GAP} m)", DUPLICATE_GAP)):
        vec, count = slot_object_vectors(raw, vel, grid, max_objects=raw.shape[1], radius=50.0, gap=gap)
        every = every or (vec, count)
        per_vehicle, on_vehicle, speed_err, true_speed, read = [], [], [], [], []
        for f in range(len(raw)):
            t, o = truth[f][shown[f]], vec[f, :count[f]]
            if not len(t):
                continue
            d = np.linalg.norm(t[:, None, :2] - o[None, :, :2], axis=-1) if len(o) else np.full((len(t), 1), np.inf)
            per_vehicle += list((d < MATCH).sum(1))
            if len(o):
                on_vehicle += list(d.min(0) < MATCH)
                found = d.min(1) < MATCH
                speed_err += list(np.abs(t[found, 3] - o[d.argmin(1)[found], 3]))
                true_speed += list(t[found, 3])
                read += list(o[d.argmin(1)[found], 3])
        n = np.bincount(np.minimum(per_vehicle, 4), minlength=5) / len(per_vehicle)
        e, v, r = np.array(speed_err), np.array(true_speed), np.array(read)
        off, still = e > 3.0, r == 0  # a slot whose velocity is not known reads 0
        print(f"  {label}: {count.mean():.2f} objects per frame; a vehicle has 0 / 1 / 2 / 3 / 4+ objects on it in "
              f"{' / '.join(f'{x:.0%}' for x in n)}; {np.mean(on_vehicle):.0%} of objects lie on a vehicle; "
              f"speed error median {np.median(e):.2f} m/s, p90 {np.percentile(e, 90):.2f}; off by > 3 m/s: "
              f"{off.mean():.1%} of the vehicles found, {still[off].mean():.0%} of those read standing; moving "
              f"(> 1 m/s) and read standing: {(still & (v > 1)).mean():.1%}")
    # why a moving vehicle's slot has no known velocity (slot_velocity): the episode's first
    # frame, the slot held no single vehicle a frame before, or it moved faster than MAX_SLOT_SPEED
    xy, vehicle, known = centroids_in_metres(raw, grid), holds_vehicle(raw), vel[..., 2] > 0
    first = np.isin(np.arange(len(raw)), slots.offsets[:-1])
    reasons = np.zeros(3, np.int64)
    for f in range(len(raw)):
        for t in truth[f][shown[f] & (truth[f][:, 3] > 1.0)]:
            d = np.where(vehicle[f], np.linalg.norm(xy[f] - t[:2], axis=-1), np.inf)
            j = d.argmin()
            if d[j] < MATCH and not known[f, j]:
                reasons[0 if first[f] else 1 if not vehicle[f - 1, j] else 2] += 1
    print(f"  moving vehicles whose nearest object slot has no known velocity: {reasons.sum()}; the episode's first "
          f"frame {reasons[0]}, the slot held no single vehicle a frame before {reasons[1]}, it jumped {reasons[2]}")
    pairs = np.concatenate([np.linalg.norm(o[:c, None, :2] - o[None, :c, :2], axis=-1)[np.triu_indices(c, 1)]
                            for o, c in zip(*every)])
    edges = [0, 0.1, 0.5, 1.0, 1.5, 2, 3, 5, np.inf]
    hist = np.histogram(pairs, bins=edges)[0] / len(pairs)
    print("  distance between two object slots of a frame [m]: " +
          ", ".join(f"{a:g}-{b:g}: {h:.1%}" for a, b, h in zip(edges[:-1], edges[1:], hist)))


if __name__ == "__main__":
    main()
