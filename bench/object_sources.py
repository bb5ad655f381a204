"""Which part of what SAVi sees keeps a model from braking for the vehicle ahead? Trains the
attributes model on object vectors between the simulator's (`attributes-cpu-reference`,
brakes) and those read off the slots (`--object-slots col32`, does not), then takes the
vehicle ahead out of its val samples (bench/lead_removal.py's measure).

    python bench/object_sources.py data/cpu-ref --variant view
    python bench/object_sources.py data/cpu-ref --variant slots-true-speed

Variants (the pipeline's attributes recipe otherwise: radius 50 m, augmentation, keep-standing):
- `view`: the simulator's vectors of only the vehicles the BEV shows (30.4 m ahead, 8 m
  behind, 19.2 m to either side), nearest first;
- `slots-true-speed`: the vectors read off the slots, with each object's speed and yaw
  those of the simulator's vehicle nearest it (within MATCH); none near: speed and yaw 0.
The run goes to DATASET/carformer/objects-VARIANT (or --name); its checkpoint records
`object_slots` but not the variant, so only this bench can feed it (not `bevkit eval drive`),
and a second run of the same variant under the same name finds it trained.
"""
import argparse
import json
from pathlib import Path

import numpy as np
import torch
from lead_removal import measure

from bevkit.agent.raster import recorded_raster_config
from bevkit.carformer.infer import load_policy
from bevkit.carformer.config import TrainConfig
from bevkit.carformer.train import train
from bevkit.data.carformer import CarFormerDataset, normalise_attributes
from bevkit.stores.io import read_parquet
from bevkit.stores.layout import episode_dir

MATCH = 2.0  # [m]
VARIANTS = ("view", "slots-true-speed")


def raw_objects(ds: CarFormerDataset, scene: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The un-normalised object vectors (N, M, 6) behind a normalised scene."""
    st = ds.tokenizers.normalisation["attributes"]
    return np.where(mask[..., None], scene * np.float32(st["std"]) + np.float32(st["mean"]), 0).astype(np.float32)


def in_view(ds: CarFormerDataset, v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """mask, less the objects the dataset's BEV does not show."""
    ahead, behind, side = recorded_raster_config(ds.root, ds.cfg.bev_name).bev.view
    return mask & (v[..., 0] <= ahead) & (v[..., 0] >= -behind) & (np.abs(v[..., 1]) <= side)


def true_speeds(ds: CarFormerDataset, v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """v with each object's speed and yaw those of the recorded vehicle nearest it."""
    out = v.copy()
    out[..., 2:4] = 0.0
    for e, ep in enumerate(ds.episodes):
        a = read_parquet(episode_dir(ds.root, ep) / "actors.parquet", "actors").to_pandas()
        for f, g in a.groupby("frame"):
            row = ds.offsets[e] + int(f)
            objs = np.flatnonzero(mask[row])
            if not len(objs):
                continue
            xy = g[["ego_x", "ego_y"]].to_numpy()
            d = np.linalg.norm(v[row, objs, None, :2] - xy[None], axis=-1)  # (objects, actors)
            j, near = d.argmin(1), d.min(1) < MATCH
            out[row, objs[near], 2] = g.ego_yaw.to_numpy()[j[near]]
            out[row, objs[near], 3] = g.speed.to_numpy()[j[near]]
    return out


def patch(variant: str) -> None:
    """Makes CarFormerDataset build this variant's object vectors."""
    load_scene = CarFormerDataset._load_scene

    def _load_scene(self, poses=None):
        scene, mask = load_scene(self, poses)
        v = getattr(self, "_objects_raw", None)
        v = raw_objects(self, scene, mask) if v is None else v
        if variant == "view":
            mask = in_view(self, v, mask)
            order = np.argsort(~mask, axis=1, kind="stable")  # the kept ones first, still nearest first
            v, mask = np.take_along_axis(v, order[..., None], 1), np.take_along_axis(mask, order, 1)
        else:
            v = true_speeds(self, v, mask)
        if self.augment is not None:
            self._objects_raw = v
        return normalise_attributes(v, mask, self.tokenizers, self.cfg.normalise), mask

    CarFormerDataset._load_scene = _load_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--variant", choices=VARIANTS, required=True)
    ap.add_argument("--slots-name", default="col32")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--name", help="run name [default: objects-VARIANT]")
    args = ap.parse_args()
    torch.set_num_threads(1)
    patch(args.variant)
    cfg = TrainConfig.from_preset("cpu-reference", representation="attributes", forecast_weight=4.0, keep_standing=0.25,
                                  object_radius=50.0, augment_shift=1.0, augment_turn=5.0, epochs=args.epochs,
                                  object_slots=args.slots_name if args.variant.startswith("slots") else None)
    name = args.name or f"objects-{args.variant}"
    result = train(args.dataset, cfg, name=name, progress=False)
    print(f"{name}: val waypoint L1 {result['val']['waypoint_l1']:.3f} m, "
          f"{result['l1_vs_constant_velocity']:.1%} below constant velocity")
    policy = load_policy(args.dataset / "carformer" / name / "best.pt")
    ds = CarFormerDataset(args.dataset, "val", policy.sample_config, tokenizers=policy.tokenizers)
    print(json.dumps(measure(policy, ds, title=f"{name} (attributes), val")))


if __name__ == "__main__":
    main()
