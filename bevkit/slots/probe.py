"""`bevkit slots probe`: does a slot's latent hold its vehicle's place, heading and speed?

A linear probe (standardised inputs, ridge regression) from each object slot's latent to its
vehicle's ego-frame x, y [m], heading (sin, cos of the yaw relative to the ego) and speed
[m/s], fitted on the training routes of the dataset's route-level split and scored (R^2) on
the held-out ones (val and test), so that no route is in both parts.

What the probe reads: the slot as the slots store holds it (what CarFormer reads), without its
centroid and spread (numbers slot_size .. slot_size + 3) and share: the first slot_size
numbers only. Those are the numbers that tell where the vehicle is only if SAVi learned to put
it there. The stored slot of frame t comes from the clip (t - 1, t): slot attention on t
started from the predictor's forecast of the slots of t - 1, so the latent has seen the
vehicle one frame (0.5 s) before; whatever it holds of speed came through that one step. An
episode's first frame is the clip (0, 0): its slots have seen no motion.

Which vehicle a slot holds: the object slots (mean spread below COMPACT_SPREAD) are paired
one-to-one with the vehicles whose centre the BEV shows, by their centroid's ego-frame place
(Hungarian assignment on the distance), a pair kept within MATCH of each other; a second slot
on a vehicle another slot holds is left out.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from sklearn.linear_model import Ridge
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from bevkit.records import ACTOR_CLASSES
from bevkit.slots.config import POSITION_DIM, SAViConfig
from bevkit.slots.grid import centroids_in_metres, ego_on_grid, holds_vehicle, metres_per_unit
from bevkit.slots.store import SlotStore, slot_geometry
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import file_hash, read_parquet
from bevkit.stores.schema import SchemaError
from bevkit.tokenize.split import load_split, split_routes

MATCH = 2.0  # [m] a centroid this near a vehicle's centre is on it (bench/slot_objects.py uses the same)
TARGETS = ("x", "y", "heading_sin", "heading_cos", "speed")  # columns of the probe's targets
# R^2 on the held-out routes that a good SAVi reaches; heading is sin and cos together
GOALS = {"x": 0.95, "y": 0.95, "heading": 0.8, "speed": 0.7}
ALPHA = 1.0  # ridge penalty on the standardised latent: keeps a probe on few pairs finite
VEHICLES = tuple(c for c in ACTOR_CLASSES if c != "pedestrian")  # PlanT's object set


@dataclass
class Pairs:
    """(slot, vehicle) pairs: latents (P, D), targets (P, 5: TARGETS), each pair's route (P,)."""
    latents: np.ndarray
    targets: np.ndarray
    routes: np.ndarray


def load_savi_config(path: Path) -> SAViConfig:
    """The SAVi configuration a checkpoint file carries; SchemaError in one line for anything
    else (a missing file, a CarFormer or VQ-VAE checkpoint, not a torch file)."""
    path = Path(path)
    if not path.is_file():
        raise SchemaError(f"{path}: no such SAVi checkpoint (run `bevkit slots train` first)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # torch's unpickling errors name no common class
        raise SchemaError(f"{path} is not a SAVi checkpoint (not a bevkit model file)") from None
    try:
        return SAViConfig.from_dict(dict(ckpt["config"]))
    except (KeyError, TypeError, ValueError) as e:  # another model's config, or none
        raise SchemaError(f"{path} is not a SAVi checkpoint ({str(e).splitlines()[0] if str(e) else 'no config'})") from None


def slot_parts(slots: np.ndarray, cfg: SAViConfig) -> tuple[np.ndarray, np.ndarray]:
    """Stored slots (..., K, slot_dim) -> latent (..., K, slot_size) and place (..., K, 4):
    centroid (y, x) and spread (y, x) in grid units. The share (slot_share) is neither."""
    if not cfg.slot_position:
        raise SchemaError("the probe pairs slots with vehicles by their centroids: this SAVi was trained "
                          "without slot_position (use a preset such as cpu-colour)")
    if slots.shape[-1] != cfg.slot_dim:
        raise SchemaError(f"slots of {slots.shape[-1]} numbers, the SAVi config gives {cfg.slot_dim}")
    d = cfg.slot_size
    return slots[..., :d], slots[..., d:d + POSITION_DIM]


def in_view(cls: np.ndarray, x: np.ndarray, y: np.ndarray, view: tuple[float, float, float]) -> np.ndarray:
    """Which actors (their class names and ego-frame x, y [m]) are vehicles whose centre lies
    in the BEV's `view` (ahead, behind, side) [m]."""
    ahead, behind, side = view
    return np.isin(cls, VEHICLES) & (x <= ahead) & (x >= -behind) & (np.abs(y) <= side)


def vehicles_in_view(actors, frames: int, view: tuple[float, float, float]) -> list[np.ndarray]:
    """actors.parquet table -> per frame (V, 4): ego-frame x, y [m], yaw [rad], speed [m/s] of
    the vehicles whose centre lies in the BEV's `view` (ahead, behind, side) [m]."""
    f = np.asarray(actors["frame"], np.int64)
    x, y = np.asarray(actors["ego_x"], np.float64), np.asarray(actors["ego_y"], np.float64)
    keep = in_view(actors["cls"].to_numpy(zero_copy_only=False), x, y, view) & (f < frames)
    rows = np.column_stack([x, y, np.asarray(actors["ego_yaw"], np.float64), np.asarray(actors["speed"], np.float64)])
    f, rows = f[keep], rows[keep]
    order = np.argsort(f, kind="stable")
    f, rows = f[order], rows[order]
    cuts = np.searchsorted(f, np.arange(frames + 1))
    return [rows[cuts[i]:cuts[i + 1]] for i in range(frames)]


def match_frame(centroids: np.ndarray, objects: np.ndarray, vehicles: np.ndarray,
                radius: float = MATCH) -> tuple[np.ndarray, np.ndarray]:
    """One frame's slot centroids (K, 2) [m], which slots hold a vehicle (K,) bool and the
    vehicles' ego-frame places (V, 2) [m] -> (slot indices, vehicle indices) of the pairs: a
    one-to-one assignment of least total distance among the object slots, kept within `radius`."""
    slots = np.flatnonzero(objects)
    if not len(slots) or not len(vehicles):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    d = np.linalg.norm(centroids[slots, None, :] - vehicles[None, :, :2], axis=-1)  # (S, V) [m]
    # pairs beyond the radius cost more than any kept one, so they never displace a near pair
    rows, cols = linear_sum_assignment(np.where(d <= radius, d, radius + 1e6))
    near = d[rows, cols] <= radius
    return slots[rows[near]], cols[near].astype(np.int64)


def episode_pairs(slots: np.ndarray, vehicles: list[np.ndarray], cfg: SAViConfig,
                  grid: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray, dict]:
    """One episode's stored slots (F, K, slot_dim) and vehicles in view (vehicles_in_view) ->
    latents (P, slot_size), targets (P, 5: TARGETS) and counts (object slots, vehicles)."""
    latent, place = slot_parts(np.asarray(slots, np.float32), cfg)
    centroids, objects = centroids_in_metres(place, grid), holds_vehicle(place)  # (F, K, 2) [m], (F, K)
    lat, tgt = [np.zeros((0, latent.shape[-1]), np.float32)], [np.zeros((0, len(TARGETS)))]
    for f, v in enumerate(vehicles):
        s, j = match_frame(centroids[f], objects[f], v)
        lat.append(latent[f, s])
        tgt.append(np.column_stack([v[j, 0], v[j, 1], np.sin(v[j, 2]), np.cos(v[j, 2]), v[j, 3]]))
    counts = {"object_slots": int(objects.sum()), "vehicles": int(sum(len(v) for v in vehicles))}
    return np.concatenate(lat), np.concatenate(tgt).reshape(-1, len(TARGETS)), counts


def r2(truth: np.ndarray, pred: np.ndarray) -> float:
    """1 - residual / total sum of squares over all columns of (N, C) arrays; NaN where the
    truth does not vary (R^2 says nothing there)."""
    total = float(((truth - truth.mean(0)) ** 2).sum())
    return 1.0 - float(((truth - pred) ** 2).sum()) / total if total > 0 else float("nan")


def split_parts(routes: np.ndarray, assignment: dict[str, str]) -> tuple[np.ndarray, np.ndarray]:
    """Each pair's route (P,) -> masks (P,) of the pairs on training and on held-out (val,
    test) routes; SchemaError where a route is not in the split or either part is empty."""
    missing = sorted(set(routes) - set(assignment))
    if missing:
        raise SchemaError(f"{len(missing)} route(s) not in the split (e.g. {missing[0]})")
    part = np.array([assignment[r] for r in routes])
    train, held = part == "train", np.isin(part, ("val", "test"))
    if not train.any() or not held.any():
        raise SchemaError(f"the probe needs (slot, vehicle) pairs on training and held-out routes: "
                          f"{int(train.sum())} on training, {int(held.sum())} on held-out routes")
    return train, held


def target_scores(truth: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """Targets and predictions (P, 5: TARGETS) -> R^2 of x, y, heading (sin and cos together),
    heading_sin, heading_cos and speed."""
    col = {name: i for i, name in enumerate(TARGETS)}
    scores = {name: r2(truth[:, [i]], pred[:, [i]]) for name, i in col.items()}
    heading = [col["heading_sin"], col["heading_cos"]]
    scores["heading"] = r2(truth[:, heading], pred[:, heading])
    return {k: scores[k] for k in ("x", "y", "heading", "heading_sin", "heading_cos", "speed")}


def fit_probe(latents: np.ndarray, targets: np.ndarray, routes: np.ndarray, assignment: dict[str, str],
              alpha: float = ALPHA) -> dict:
    """Fit on the pairs of the routes `assignment` puts in "train", score on those it puts in
    val or test -> {"r2": {x, y, heading (sin and cos together), heading_sin, heading_cos,
    speed}, pairs and routes of either part}. Standardised latents, ridge regression."""
    routes = np.asarray(routes).astype(str)
    train, held = split_parts(routes, assignment)
    model = make_pipeline(StandardScaler(), Ridge(alpha=alpha)).fit(latents[train], targets[train])
    return {"r2": target_scores(targets[held], model.predict(latents[held])),
            "pairs": {"train": int(train.sum()), "heldout": int(held.sum())},
            "routes": {"train": sorted(set(routes[train])), "heldout": sorted(set(routes[held]))}, "alpha": alpha}


def probe_assignment(root: Path, split_seed: int | None) -> tuple[dict[str, str], str]:
    """route -> split: the dataset's split.json, or (split_seed) a route split drawn afresh
    with its fractions; and a line saying which. A redrawn split keeps the probe's two parts
    apart by route, but SAVi itself trained on split.json's training routes: some held-out
    routes of the probe may then be routes SAVi saw."""
    split = load_split(Dataset(root).split_path)
    if split_seed is None:
        return dict(split["routes"]), f"split.json (seed {split.get('seed')})"
    fractions = tuple(split["fractions"])
    return split_routes(list(split["routes"]), fractions, split_seed), f"redrawn with seed {split_seed}"


def _geometry(root: Path, slots_name: str) -> tuple[tuple[float, float, float], tuple[float, float, float], int]:
    """SAVi's grid (ego y, ego x, metres per unit), the BEV's view (ahead, behind, side) [m] and
    the resolution of slots/NAME, from the BEV store it was extracted from."""
    bev, res = slot_geometry(root, slots_name)
    return (*ego_on_grid(bev, res), metres_per_unit(bev, res)), bev.view, res


def dataset_pairs(root: Path, checkpoint: Path, slots_name: str = "default") -> tuple[Pairs, dict]:
    """Every (slot, vehicle) pair of the expert's episodes in slots/NAME, and what was counted."""
    data = Dataset(root)
    cfg = load_savi_config(checkpoint)
    store = SlotStore(root, slots_name)
    data.check_savi_of_slots(checkpoint, slots_name)
    grid, view, res = _geometry(root, slots_name)
    if res != cfg.resolution:
        raise SchemaError(f"{store.dir} holds slots of {res} px images, the checkpoint's SAVi reads {cfg.resolution} px")
    routes = data.episode_routes()  # the expert's episodes: those the route split covers
    lat, tgt, rts = [], [], []
    counts = {"episodes": 0, "frames": 0, "object_slots": 0, "vehicles": 0}
    for e in (e for e in store.episodes if e in routes):
        slots = store.read(e)
        actors = read_parquet(data.episode_dir(e) / "actors.parquet", "actors")
        a, b, c = episode_pairs(slots, vehicles_in_view(actors, len(slots), view), cfg, grid)
        lat.append(a)
        tgt.append(b)
        rts.append(np.full(len(a), routes[e], dtype=object))
        for k, n in {**c, "episodes": 1, "frames": len(slots)}.items():
            counts[k] += n
    if not counts["episodes"]:
        raise SchemaError(f"{store.dir} holds none of the expert's episodes")
    pairs = Pairs(np.concatenate(lat), np.concatenate(tgt), np.concatenate(rts).astype(str))
    return pairs, {**counts, "grid": list(grid), "view": list(view), "encoder_position": cfg.encoder_position,
                   "value_position": cfg.value_position}


def probe_dataset(root: Path, checkpoint: Path, slots_name: str = "default", split_seed: int | None = None,
                  alpha: float = ALPHA) -> dict:
    """The probe of slots/NAME (extracted with `checkpoint`) on the dataset's route split."""
    assignment, source = probe_assignment(Path(root), split_seed)  # no split: refused before any reading
    pairs, counts = dataset_pairs(root, checkpoint, slots_name)
    result = fit_probe(pairs.latents, pairs.targets, pairs.routes, assignment, alpha)
    r = result["r2"]
    return {"dataset": str(root), "slots": slots_name, "checkpoint": str(checkpoint),
            "checkpoint_hash": file_hash(checkpoint), "split": source, "split_seed": split_seed,
            "latent": int(pairs.latents.shape[1]), "match_radius_m": MATCH, **result, "counts": counts,
            "goals": {k: {"target": g, "measured": r[k], "pass": bool(r[k] >= g)} for k, g in GOALS.items()}}


def result_path(root: Path, slots_name: str) -> Path:
    """Where `slots probe` writes its figures by default."""
    return Dataset(root).results_dir / f"slots-probe-{slots_name}.json"


def lines(result: dict) -> list[str]:
    """What `slots probe` prints: the pairs, then R^2 per target beside its goal."""
    p, c, rt = result["pairs"], result["counts"], result["routes"]
    out = [f"slots/{result['slots']}: {p['train'] + p['heldout']} (slot, vehicle) pairs from {c['frames']} frames "
           f"({c['object_slots']} object slots, {c['vehicles']} vehicles in view): {p['train']} on "
           f"{len(rt['train'])} training route(s), {p['heldout']} on {len(rt['heldout'])} held-out route(s); "
           f"split {result['split']}",
           f"ridge probe (alpha {result['alpha']:g}) on the {result['latent']}-number latent, without centroid "
           f"and spread; R^2 on the held-out routes:"]
    r = result["r2"]
    for name, g in result["goals"].items():
        extra = f"  (sin {r['heading_sin']:.3f}, cos {r['heading_cos']:.3f})" if name == "heading" else ""
        verdict = "pass" if g["pass"] else "miss"
        out.append(f"  {name:8s} {g['measured']:7.3f}   target >= {g['target']:.2f}  {verdict}{extra}")
    if not c.get("encoder_position", True) and not c.get("value_position", False):
        out.append("  (this SAVi's encoder has no position embedding: its latents read what the cells show, not "
                   "where they are; a vehicle's place reaches a slot as the centroid the probe leaves out)")
    return out


def jsonable(obj):
    """The result with NaN (an R^2 of a target that does not vary) as null: strict JSON."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [jsonable(v) for v in obj]
    return None if isinstance(obj, float) and obj != obj else obj
