"""Does a CarFormer slow down for the vehicle ahead? Its asked speed on the val samples with a
vehicle ahead in the ego's lane within 30 m, as the sample is and with that vehicle taken out
of its input.

    python bench/lead_removal.py data/cpu-ref --checkpoint data/cpu-ref/carformer/attributes-cpu-reference/best.pt
    python bench/lead_removal.py data/cpu-ref --checkpoint data/cpu-ref/carformer/slots-cpu-reference/best.pt

Taking it out: attributes mask every object vector within 2 m of it (the model's empty object
stands in); slots replace every object slot within 2 m of it (SAVi gives many a vehicle two;
before session 19 only the nearest was taken out) with the frame's widest slot, one that holds
no single vehicle, and give them that slot's motion and velocity
(frames whose slots all hold a vehicle have none to put there: those samples are left out). A model that
reads the vehicle ahead asks for more speed without it; one that ignores it asks the same.
Then, on the same samples, how far the asked speed moves (mean absolute change) when each
sample gets another sample's scene, when the scene is zeroed, and when one input channel is
set to its mean (attributes: each of x, y, yaw, speed, width, length; slots: the motion and
velocity channels it reads).
Speeds are what the agent's controller reads from waypoints (`bevkit.control.desired_speed`).
"""
import argparse
import json

import numpy as np
import torch
from waypoint_errors import leads

from bevkit.carformer.infer import load_policy
from bevkit.control import desired_speed
from bevkit.data.attributes import ATTRIBUTE_FIELDS
from bevkit.data.carformer import CarFormerDataset
from bevkit.raster.bev import BEVConfig
from bevkit.slots.grid import holds_vehicle, slot_ego_positions

RANGE = 30.0  # [m] what the BEV shows ahead
MATCH = 2.0  # [m] the lead's object (slot centroid or attribute position) lies this near it


def remove_lead(batch: dict, lead: np.ndarray, policy, bev: BEVConfig, resolution: int) -> np.ndarray:
    """Takes each sample's lead out of `batch` (in place, last context step): every object (or
    object slot) within MATCH of it, as SAVi often gives one vehicle two slots
    (bench/slot_objects.py). -> (B,) int: how many were taken out (0: not found)."""
    if policy.representation == "attributes":
        st = policy.tokenizers.normalisation["attributes"]
        mean, std = np.float32(st["mean"][:2]), np.float32(st["std"][:2])
        xy = batch["scene"][:, -1, :, :2].numpy() * std + mean  # (B, M, 2) [m]
        near = (np.linalg.norm(xy - lead[:, None], axis=-1) < MATCH) & batch["scene_mask"][:, -1].numpy()
        batch["scene_mask"][:, -1][torch.from_numpy(near)] = False
        return near.sum(1)
    s = batch["scene"][:, -1].float().numpy()  # (B, K, D)
    spread, vehicle = s[..., -2:].mean(-1), holds_vehicle(s)
    near = (np.linalg.norm(slot_ego_positions(s, bev, resolution) - lead[:, None], axis=-1) < MATCH) & vehicle
    found = np.zeros(len(lead), np.int64)
    for b in range(len(lead)):
        wide = spread[b].argmax()
        if near[b].any() and not vehicle[b, wide]:
            found[b] = near[b].sum()
            for key in ("scene", "scene_motion", "scene_velocity"):
                if key in batch:
                    batch[key][b, -1, torch.from_numpy(np.flatnonzero(near[b]))] = batch[key][b, -1, wide].clone()
    return found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--checkpoint", required=True, help="a CarFormer best.pt (attributes or slots)")
    ap.add_argument("--split", default="val")
    ap.add_argument("--resolution", type=int, default=32, help="slots: SAVi's input size [px]")
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy = load_policy(args.checkpoint)
    if policy.representation not in ("attributes", "slots"):
        raise SystemExit(f"{args.checkpoint}: a {policy.representation} model has no objects to take out")
    ds = CarFormerDataset(args.dataset, args.split, policy.sample_config, tokenizers=policy.tokenizers)
    print(json.dumps(measure(policy, ds, args.resolution, f"{args.checkpoint} ({policy.representation}), {args.split}")))


def measure(policy, ds: CarFormerDataset, resolution: int = 32, title: str = "") -> dict:
    """Prints and returns what taking the lead out of ds's samples, and changing their scene,
    does to `policy`'s asked speed."""
    lead = leads(ds, RANGE)
    rows = np.flatnonzero(~np.isnan(lead[:, 0]))
    v = ds.speed_value[ds.index[rows]]
    want = desired_speed(ds.waypoints[ds.index[rows]])
    b = ds.__getitems__(rows)
    asked = desired_speed(policy.predict(b))
    taken_out = {k: v.clone() for k, v in b.items()}
    found = remove_lead(taken_out, lead[rows], policy, BEVConfig(), resolution)
    without = desired_speed(policy.predict(taken_out))
    gap = lead[rows, 0]
    print(f"{title}: {len(rows)} samples with a vehicle ahead "
          f"within {RANGE:.0f} m, taken out of {(found > 0).mean():.0%} (found, and a slot of no vehicle to put there; "
          f"{found[found > 0].mean():.2f} objects each)")
    found = found > 0
    out = {"samples": int(found.sum())}
    for name, m in {"all": found, "lead within 10 m": found & (gap <= 10), "10 to 20 m": found & (gap > 10) & (gap <= 20),
                    "20 to 30 m": found & (gap > 20), "expert brakes": found & (want < 0.8 * v) & (v > 2)}.items():
        rise = without[m] - asked[m]
        print(f"  {name:17s} n={m.sum():5d}: speed {v[m].mean():.2f}, expert asks {want[m].mean():.2f}, model asks "
              f"{asked[m].mean():.2f}, without the vehicle {without[m].mean():.2f} m/s (rise {rise.mean():+.2f}; "
              f"> 1 m/s in {(rise > 1).mean():.0%})")
        out[name] = {"n": int(m.sum()), "asked": float(asked[m].mean()), "without": float(without[m].mean()),
                     "rise_over_1": float((rise > 1).mean())}
    keys = [k for k in ("scene", "scene_mask", "scene_motion", "scene_velocity") if k in b]
    perm = torch.randperm(len(rows), generator=torch.Generator().manual_seed(0))
    changed = {"another sample's scene": {k: b[k][perm] for k in keys},
               "scene zeroed": {k: torch.zeros_like(b[k]) for k in keys}}
    if policy.representation == "attributes":
        for i, name in enumerate(ATTRIBUTE_FIELDS):  # normalised: 0 is the training mean
            changed[f"{name} at its mean"] = {"scene": b["scene"].clone().index_fill_(-1, torch.tensor([i]), 0.0)}
    for key in ("scene_motion", "scene_velocity"):
        if key in b:
            changed[f"{key} zeroed"] = {key: torch.zeros_like(b[key])}
    out["changes"] = {}
    for name, repl in changed.items():
        moved = np.abs(desired_speed(policy.predict({**b, **repl})) - asked).mean()
        print(f"  {name:24s}: asked speed moves {moved:.2f} m/s")
        out["changes"][name] = float(moved)
    return out


if __name__ == "__main__":
    main()
