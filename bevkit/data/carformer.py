"""The model-ready CarFormer dataset.

A sample is the context window ending at frame t (T = `context` steps, 0.5 s apart):

    target_point     (T, 2) long     quantised target point (x, y bins)
    target_point_xy  (T, 2) float    the same, continuous [m], ego frame
    light            (T,)   long     traffic-light flag token
    speed            (T,)   long     quantised speed
    speed_value      (T,)   float    [m/s]
    route            (T, 2, 6) float the two PlanT route vectors (normalised)
    scene            slots: (T, K, D) float16 | attributes: (T, M, 6) float32 | bev: (T, 8, H, W) uint8 0/1
    scene_mask       attributes only: (T, M) bool, True where an object is present
    scene_velocity   slots with slot_grid: (T, K, 3) float32, each slot's velocity over the ground and whether it is known
With slot_ego set, the K slots of each step (and of its future scene) come nearest the ego first.
    scene_future     the scene at t + f for every context step (when forecast > 0)
    waypoints        (T, W, 2) float  [m], ego frame, 0.5 s apart
    waypoint_tokens  (T, 2W) long     x1, y1, x2, y2, ... bins

Everything a sample needs is gathered from in-memory arrays with one fancy index per field,
for a whole batch at once (`__getitems__`, used by torch's DataLoader), so loading never
loops over samples or files. Scenes keep their storage dtype (slots float16, BEV uint8): that
halves (or eighths) what worker processes pass to the trainer, which casts on its device.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from bevkit.control import brakes
from bevkit.data.attributes import object_vectors
from bevkit.data.augment import PoseShift, move_points, move_vectors
from bevkit.data.batch import Field, Gather, assemble
from bevkit.data.slot_features import episode_slot_velocity, nearest_first, slot_object_vectors
from bevkit.raster.store import BEVStore, unpack_bev
from bevkit.slots.store import SlotStore
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import read_parquet
from bevkit.stores.schema import SchemaError
from bevkit.tokenize.kmeans import ROUTE_COLUMNS, TokenizerSet
from bevkit.tokenize.split import SPLITS, load_split

REPRESENTATIONS = ("slots", "attributes", "bev")
W = 4
STANDING = 0.1  # [m/s] the ego stands below this speed
MOVING = 1.0  # [m/s] brake_repeat's samples: the ego drives at least this fast
STANDING_TRAVEL = 0.5  # [m] ... and goes on standing when its last waypoint is nearer than this
POSE_COLUMNS = ["time", "ego_x", "ego_y", "ego_yaw"]  # [s], [m], [m], [rad] world frame


@dataclass(frozen=True)
class SampleConfig:
    representation: str = "slots"
    context: int = 1  # time steps per sample
    forecast: int = 4  # f: scene_future is t + f; 0 turns it off
    max_objects: int = 16  # attributes: nearest vehicles kept
    object_radius: float = 30.0  # [m] attributes: vehicles this near the ego (PlanT's 30; recorded: 50)
    slots_name: str = "default"  # DATASET/slots/NAME
    bev_name: str = "bev"  # DATASET/NAME
    normalise: bool = True
    # slots: the ego's (y, x) on SAVi's grid; set, each step's slots come nearest it first
    # (nearest_first). The training run sets it from the BEV geometry; the checkpoint carries it.
    slot_ego: tuple[float, float] | None = None
    # slots: (ego y, ego x, metres per grid unit) of SAVi's grid; set, the samples carry
    # scene_velocity (slot_velocity). Set by the training run from the BEV geometry.
    slot_grid: tuple[float, float, float] | None = None
    # attributes: read the object vectors off this slots store's object slots
    # (slot_object_vectors) instead of the simulator's actors; needs slot_grid
    object_slots: str | None = None
    # with slot_grid: a slot whose own velocity is not known takes the one from the object
    # slot of the frame before that lies nearest over the ground (slot_velocity's `match`)
    velocity_match: bool = False

    @classmethod
    def from_dict(cls, d: dict) -> "SampleConfig":
        """As a checkpoint records it; slot_motion, a removed input, only where it was off."""
        if d.get("slot_motion"):
            raise ValueError("the checkpoint's samples use slot_motion, which bevkit no longer has (it drove no "
                             "better): retrain it with `bevkit train`")
        return cls(**{k: v for k, v in d.items() if k != "slot_motion"})

    def __post_init__(self) -> None:
        if self.slot_ego is not None:
            object.__setattr__(self, "slot_ego", tuple(float(v) for v in self.slot_ego))
            if len(self.slot_ego) != 2 or self.representation != "slots":
                raise ValueError("slot_ego is the ego's (y, x) on SAVi's grid, for slots")
        if self.slot_grid is not None:
            object.__setattr__(self, "slot_grid", tuple(float(v) for v in self.slot_grid))
            if len(self.slot_grid) != 3 or self.slot_grid[2] <= 0 or \
                    (self.representation != "slots" and self.object_slots is None):
                raise ValueError("slot_grid is (ego y, ego x, metres per unit) of SAVi's grid, for slots")
        if self.velocity_match and self.slot_grid is None:
            raise ValueError("velocity_match needs slot_grid (a slots model's slot velocity or object_slots)")
        if self.object_slots is not None and (self.representation != "attributes" or self.slot_grid is None):
            raise ValueError("object_slots is for attributes, with the slot_grid of that store")
        if self.representation not in REPRESENTATIONS:
            raise ValueError(f"unknown representation {self.representation!r}: use one of {', '.join(REPRESENTATIONS)}")
        if not 1 <= self.context <= 4:
            raise ValueError(f"context must be 1..4, got {self.context}")
        if self.forecast < 0 or self.max_objects < 1 or self.object_radius <= 0:
            raise ValueError("forecast must be >= 0, max_objects >= 1 and object_radius > 0")


def frame_inputs(c: dict[str, np.ndarray], tokenizers: TokenizerSet, normalise: bool = True) -> dict[str, np.ndarray]:
    """Per-frame model inputs from frame columns (N rows): the dataset and the closed-loop
    agent (bevkit.agent.inputs) both call this, so training and driving see the same values."""
    speed = np.asarray(c["ego_speed"])
    target_xy = np.column_stack([c["target_x"], c["target_y"]]).astype(np.float32)
    route = route_vectors(c)
    if normalise:
        route = normalise_route(route, tokenizers)
    return {"speed_value": speed.astype(np.float32), "speed": tokenizers["speed"].encode(speed),
            "light": tokenizers["light"].encode(np.asarray(c["light_hazard"]).astype(np.float64)),
            "target_point_xy": target_xy, "target_point": tokenizers["target_point"].encode(target_xy),
            "route": route}


def route_vectors(c: dict[str, np.ndarray]) -> np.ndarray:
    """The two PlanT route vectors of each frame, (N, 2, 6) float32, as recorded."""
    return np.column_stack([c[k] for k in ROUTE_COLUMNS]).astype(np.float32).reshape(-1, 2, 6)


def normalise_route(route: np.ndarray, tokenizers: TokenizerSet) -> np.ndarray:
    """Route vectors (..., 2, 6) -> normalised with the training split's statistics."""
    st = tokenizers.normalisation["route"]
    flat = route.reshape(*route.shape[:-2], 12)
    return ((flat - np.float32(st["mean"])) / np.float32(st["std"])).reshape(route.shape).astype(np.float32)


def normalise_attributes(v: np.ndarray, mask: np.ndarray, tokenizers: TokenizerSet, normalise: bool = True) -> np.ndarray:
    """Object vectors (N, M, 6) -> normalised with the training split's statistics, zero where absent."""
    st = tokenizers.normalisation.get("attributes")
    if normalise and st:
        return np.where(mask[..., None], (v - np.float32(st["mean"])) / np.float32(st["std"]), 0).astype(np.float32)
    return v


def _ordered(x: np.ndarray, order: np.ndarray) -> np.ndarray:
    """x (..., K, D) with its K axis taken in `order` (..., K)."""
    return np.take_along_axis(x, order[..., None], axis=-2)


class CarFormerDataset:
    def __init__(self, root: Path, split: str = "train", config: SampleConfig = SampleConfig(),
                 tokenizers: TokenizerSet | None = None, augment: PoseShift | None = None,
                 keep_standing: float = 1.0, seed: int = 0, dagger: Sequence[str] = (),
                 dagger_standing: float = 1.0, brake_repeat: int = 1):
        """Training options:
        - `augment` moves the ego of some samples off the expert's path (bevkit.data.augment),
          only where every input is an ego-frame vector (attributes);
        - `keep_standing` keeps this share (by `seed`) of the samples in which the ego stands
          and goes on standing for all W waypoints: most of a recorded drive is waiting at
          lights and in queues, and those samples all say the same (stay), while the few in
          which the expert starts off are what teaches a model when to go;
        - `dagger` adds the episodes of these DAgger rounds (bevkit.stages.dagger_round) to the split;
        - `dagger_standing` keeps this share of the rounds' samples in which the learner
          stands: a learner that stops short of where the expert would stand gets nearly all
          of them labelled "move up" (bench/dagger_labels.py);
        - `brake_repeat` puts each sample in which the ego moves and its labels brake (the
          controller's rule, bevkit.control.brakes) this many times into an epoch: a fast
          approach to a standing queue is a few frames of a drive, and the learned models'
          collisions are mostly there (reports/cpu-reference.md)."""
        if brake_repeat < 1:
            raise ValueError(f"brake_repeat must be >= 1, got {brake_repeat}")
        self.brake_repeat = brake_repeat
        if not 0.0 < keep_standing <= 1.0:
            raise ValueError(f"keep_standing must be within (0, 1], got {keep_standing}")
        if not 0.0 <= dagger_standing <= 1.0:
            raise ValueError(f"dagger_standing must be within [0, 1], got {dagger_standing}")
        self.keep_standing, self.seed, self.dagger_standing = keep_standing, seed, dagger_standing
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}: use one of {', '.join(SPLITS)}")
        if augment is not None and config.representation != "attributes":
            raise ValueError(f"pose augmentation needs the attributes representation, not {config.representation}")
        self.root, self.split, self.cfg, self.augment = Path(root), split, config, augment
        self.bev_encoded = False  # bev: scene holds VQ-VAE codes (encode_bev), not frames
        self.scene_velocity: np.ndarray | None = None  # slots with slot_grid: (N, K, 3)
        self.slot_order: np.ndarray | None = None  # slots with slot_ego: (N, K) nearest_first of each frame
        ds = Dataset(self.root)
        dataset = ds.collect_entry()["params_hash"]
        self.tokenizers = tokenizers or TokenizerSet.load(ds.tokenizers_path)
        if self.tokenizers.fitted_on.get("dataset") != dataset:
            raise SchemaError(f"the tokenizers were fitted on another dataset ({self.tokenizers.fitted_on.get('dataset')}"
                              f", this is {dataset}); run `bevkit fit-tokenizers {self.root} --force`")
        assignment = load_split(ds.split_path)
        if assignment["dataset"] != dataset:
            raise SchemaError(f"{ds.split_path} belongs to another dataset; rerun `bevkit fit-tokenizers --force`")
        routes = ds.episode_routes(dagger)
        self.episodes = [e for e, r in routes.items() if assignment["routes"].get(r) == split]
        expert = ds.episode_routes() if dagger else routes
        self.learner_driven = np.array([e not in expert for e in self.episodes], dtype=bool)
        self._load()

    # ---- loading: everything vectorised, once ------------------------------------------
    def _load(self) -> None:
        cfg = self.cfg
        cols = ["ego_speed", "light_hazard", "target_x", "target_y", "waypoints_valid"] + ROUTE_COLUMNS + \
            [f"wp{k}_{a}" for k in range(1, W + 1) for a in ("x", "y")]
        if cfg.slot_grid is not None:  # slot_velocity, of slots or of object_slots
            cols += POSE_COLUMNS
        tables, lengths = [], []
        for e in self.episodes:
            t = read_parquet(Dataset(self.root).episode_dir(e) / "frames.parquet", "frames", columns=cols)
            tables.append(t)
            lengths.append(t.num_rows)
        self.lengths = np.array(lengths, dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)])
        f = pa.concat_tables(tables) if tables else pa.table({c: pa.array([], pa.float64()) for c in cols})
        c = {k: np.asarray(f[k]) for k in cols}
        tk = self.tokenizers
        inputs = frame_inputs(c, tk, cfg.normalise)
        self.speed_value, self.speed, self.light = inputs["speed_value"], inputs["speed"], inputs["light"]
        self.target_xy, self.target, self.route = inputs["target_point_xy"], inputs["target_point"], inputs["route"]
        if self.augment is not None:  # moved samples are normalised after the move
            self._route_raw = route_vectors(c)
        self.waypoints = np.stack([np.column_stack([c[f"wp{k}_x"], c[f"wp{k}_y"]]) for k in range(1, W + 1)],
                                  axis=1).astype(np.float32)  # (N, W, 2)
        self.waypoint_tokens = tk["waypoints"].encode(self.waypoints).reshape(len(f), 2 * W)
        poses = np.column_stack([c[k] for k in POSE_COLUMNS]).astype(np.float64) \
            if cfg.slot_grid is not None else None  # (N, 4)
        self.scene, self.scene_mask = self._load_scene(poses)
        # valid sample ends: a full context before, the future scene and all W waypoints after
        valid = []
        for e, (off, n) in enumerate(zip(self.offsets[:-1], self.lengths)):
            t = np.arange(cfg.context - 1, n - cfg.forecast)
            t = t[c["waypoints_valid"][off + t] >= W] if len(t) else t
            valid.append(off + t)
        self.index = np.concatenate(valid).astype(np.int64) if valid else np.zeros(0, np.int64)
        if self.keep_standing < 1.0:
            waiting = (self.speed_value[self.index] < STANDING) & \
                (np.linalg.norm(self.waypoints[self.index, -1], axis=-1) < STANDING_TRAVEL)
            drop = waiting & (np.random.default_rng([self.seed, 7919]).random(len(self.index)) >= self.keep_standing)
            self.index = self.index[~drop]
        if self.dagger_standing < 1.0 and self.learner_driven.any():
            episode = np.searchsorted(self.offsets, self.index, side="right") - 1
            standing = self.learner_driven[episode] & (self.speed_value[self.index] < STANDING)
            drop = standing & (np.random.default_rng([self.seed, 104729]).random(len(self.index)) >= self.dagger_standing)
            self.index = self.index[~drop]
        if self.brake_repeat > 1:
            i = self.index
            braking = (self.speed_value[i] >= MOVING) & brakes(self.waypoints[i], self.speed_value[i])
            self.index = np.concatenate([i, np.repeat(i[braking], self.brake_repeat - 1)])

    def _load_scene(self, poses: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """The split's scenes (and attribute masks); `poses` (N, 4): the ego's, for slot_velocity."""
        cfg = self.cfg
        n = int(self.offsets[-1])
        if cfg.representation == "attributes":
            vecs, masks = [], []
            slots = self._read_slots(cfg.object_slots) if cfg.object_slots else None
            for i, (e, length) in enumerate(zip(self.episodes, self.lengths)):
                if slots is not None:
                    vel = episode_slot_velocity(slots[i], poses[self.offsets[i]:self.offsets[i + 1]], cfg.slot_grid,
                                                cfg.velocity_match)
                    v, cnt = slot_object_vectors(slots[i], vel, cfg.slot_grid, cfg.max_objects, cfg.object_radius)
                else:
                    v, cnt = object_vectors(read_parquet(Dataset(self.root).episode_dir(e) / "actors.parquet", "actors"),
                                            int(length), cfg.max_objects, cfg.object_radius)
                vecs.append(v)
                masks.append(np.arange(cfg.max_objects)[None, :] < cnt[:, None])
            v = np.concatenate(vecs) if vecs else np.zeros((0, cfg.max_objects, 6), np.float32)
            m = np.concatenate(masks) if masks else np.zeros((0, cfg.max_objects), bool)
            if self.augment is not None:
                self._objects_raw = v
            return normalise_attributes(v, m, self.tokenizers, cfg.normalise), m
        if cfg.representation == "slots":
            arrays = self._read_slots(cfg.slots_name)
            if cfg.slot_grid is not None:  # an episode's first frame pairs with itself: no time passed
                self.scene_velocity = np.concatenate([
                    episode_slot_velocity(a, p, cfg.slot_grid, cfg.velocity_match)
                    for a, p in zip(arrays, np.split(poses, self.offsets[1:-1]))]) \
                    if arrays else np.zeros((n, 1, 3), np.float32)
            if cfg.slot_ego is not None:
                self.slot_order = np.concatenate([nearest_first(a, cfg.slot_ego) for a in arrays]) \
                    if arrays else np.zeros((n, 1), np.int64)
            return (np.concatenate(arrays) if arrays else np.zeros((n, 1, 1), np.float16)), None
        store = BEVStore(self.root, cfg.bev_name)
        missing = [e for e in self.episodes if e not in store.episodes]
        if missing:
            raise SchemaError(f"{store.dir} lacks episodes of the {self.split} split (e.g. {missing[0]}); "
                              f"run `bevkit rasterize`")
        self._bev_hw = (192, 192)
        packed = [store.packed(e) for e in self.episodes]  # kept bit-packed in memory: 8x smaller
        if packed:
            g = store.group(self.episodes[0])
            self._bev_hw = (int(g.attrs["height"]), int(g.attrs["width"]))
        return (np.concatenate(packed) if packed else np.zeros((0, 8, 4608), np.uint8)), None

    def _read_slots(self, name: str) -> list[np.ndarray]:
        """Each episode's slots (F, K, D) from the store slots/NAME, checked against the frames."""
        store = SlotStore(self.root, name)
        missing = [e for e in self.episodes if e not in store.episodes]
        if missing:
            raise SchemaError(f"{store.dir} lacks {len(missing)} episodes of the {self.split} split "
                              f"(e.g. {missing[0]}); run `bevkit slots extract`")
        if len(store.checkpoints()) > 1:
            raise SchemaError(f"{store.dir} mixes slots of several SAVi checkpoints; re-extract it")
        arrays = [store.read(e) for e in self.episodes]
        for e, a, length in zip(self.episodes, arrays, self.lengths):
            if len(a) != length:
                raise SchemaError(f"{store.dir}/{e}: {len(a)} slot frames for {length} frames")
        return arrays

    # ---- access ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.index)

    def encode_bev(self, vqvae, batch_size: int = 256) -> None:
        """bev: replace the frames by their codes under the frozen `vqvae`, once, rather than
        every epoch (the VQ-VAE encoder costs far more than CarFormer on a CPU)."""
        import torch
        if self.cfg.representation != "bev" or self.bev_encoded:
            return
        device = next(vqvae.parameters()).device
        codes = np.zeros((len(self.scene), vqvae.config.grid ** 2), np.int32)  # codes < codebook_size
        with torch.inference_mode():
            for s in range(0, len(self.scene), batch_size):
                bev = torch.from_numpy(unpack_bev(self.scene[s:s + batch_size], *self._bev_hw)).to(device)
                codes[s:s + batch_size] = vqvae.encode_codes(bev).flatten(1).cpu().numpy()
        self.scene, self.bev_encoded = codes, True

    def _scene(self, rows: np.ndarray, order: np.ndarray | None = None) -> Field:
        """The scene of `rows`; slots in the order of the frames `order` (slot_ego): a future
        scene keeps the order of its sample's step, so slot k stays slot k."""
        if self.slot_order is not None:
            return _ordered(self.scene[rows], self.slot_order[rows if order is None else order])
        if self.bev_encoded:
            return self.scene[rows].astype(np.int64)
        if self.cfg.representation == "bev":
            return unpack_bev(self.scene[rows], *self._bev_hw)
        return Gather(self.scene, rows)

    def __getitems__(self, indices) -> dict:
        """A whole batch with one gather per field: tensors with a leading batch dimension (in
        a DataLoader worker, views of one shared block: bevkit.data.batch)."""
        return assemble(self._fields(indices))

    def _fields(self, indices) -> dict[str, Field]:
        """What each field of the batch of `indices` gathers (or holds, where computed)."""
        t = self.index[np.asarray(indices, dtype=np.int64)]
        rows = t[:, None] - np.arange(self.cfg.context - 1, -1, -1)[None, :]  # (B, T), oldest first
        fields: dict[str, Field] = {
            "target_point": Gather(self.target, rows),
            "target_point_xy": Gather(self.target_xy, rows),
            "light": Gather(self.light, rows),
            "speed": Gather(self.speed, rows),
            "speed_value": Gather(self.speed_value, rows),
            "route": Gather(self.route, rows),
            "waypoints": Gather(self.waypoints, rows),
            "waypoint_tokens": Gather(self.waypoint_tokens, rows),
            "scene": self._scene(rows),
        }
        if self.scene_mask is not None:
            fields["scene_mask"] = Gather(self.scene_mask, rows)
        if self.scene_velocity is not None:
            fields["scene_velocity"] = Gather(self.scene_velocity, rows) if self.slot_order is None else \
                _ordered(self.scene_velocity[rows], self.slot_order[rows])
        if self.augment is not None:
            fields.update(self._moved(np.asarray(indices), rows))
        if self.cfg.forecast:
            fields["scene_future"] = self._scene(rows + self.cfg.forecast, rows)
            if self.scene_mask is not None:
                fields["scene_future_mask"] = Gather(self.scene_mask, rows + self.cfg.forecast)
        return fields

    def _moved(self, indices: np.ndarray, rows: np.ndarray) -> dict[str, np.ndarray]:
        """The ego-frame fields of a batch with each sample's ego moved (`self.augment`); the
        future scene stays in the frame of t + f, which the move does not touch."""
        dy, dyaw = self.augment.draw(indices)  # (B,)
        tk, (b, t) = self.tokenizers, rows.shape
        target = move_points(self.target_xy[rows], dy, dyaw)  # (B, T, 2)
        waypoints = move_points(self.waypoints[rows], dy, dyaw)  # (B, T, W, 2)
        route = move_vectors(self._route_raw[rows], dy, dyaw)  # (B, T, 2, 6)
        if self.cfg.normalise:
            route = normalise_route(route, tk)
        mask = self.scene_mask[rows]
        scene = normalise_attributes(move_vectors(self._objects_raw[rows], dy, dyaw), mask, tk, self.cfg.normalise)
        return {"target_point_xy": target, "target_point": tk["target_point"].encode(target.reshape(-1, 2)).reshape(b, t, 2),
                "waypoints": waypoints, "route": route.astype(np.float32), "scene": scene,
                "waypoint_tokens": tk["waypoints"].encode(waypoints.reshape(-1, W, 2)).reshape(b, t, 2 * W)}

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        # plain arrays even in a worker: the sample is collated there, never sent as it is
        return {k: v[0] for k, v in assemble(self._fields([i % len(self)]), shared=False).items()}

    @staticmethod
    def collate(batch: dict) -> dict:
        """For DataLoader(collate_fn=...): `__getitems__` already returns the batch."""
        return batch


def make_loader(ds: CarFormerDataset, batch_size: int = 512, workers: int = 2, shuffle: bool = True,
                seed: int = 0, drop_last: bool = False):
    """A DataLoader that fetches whole batches through `__getitems__`."""
    import torch
    from torch.utils.data import DataLoader
    g = torch.Generator().manual_seed(seed)
    return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, num_workers=workers, collate_fn=ds.collate,
                      generator=g, drop_last=drop_last, persistent_workers=workers > 0,
                      multiprocessing_context="fork" if workers > 0 else None)
