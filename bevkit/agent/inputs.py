"""Live state -> the CarFormer batch of size 1, with the context history.

Parity with training is by construction, not by re-implementation:
- the frame's recorded fields (target point, route vectors, light flag, speed, actors in the
  ego frame) come from the collection `Recorder` itself, run on this one frame;
- tokens and normalisation come from `bevkit.data.carformer.frame_inputs` /
  `normalise_attributes`, which the training dataset calls too;
- object vectors come from `bevkit.data.attributes.object_vectors`, slots from the
  extraction's own `encode_windows`, BEV from the shared per-frame rasteriser.

`tests/agent/test_parity.py` replays recorded episodes through this path and checks that it
reproduces `CarFormerDataset` samples exactly.
"""
from __future__ import annotations

from collections import deque

import numpy as np
import pyarrow as pa

from bevkit.backends.base import Observation
from bevkit.data.attributes import object_vectors
from bevkit.data.carformer import POSE_COLUMNS, SampleConfig, frame_inputs, normalise_attributes
from bevkit.data.slot_features import nearest_first, slot_object_vectors, slot_velocity
from bevkit.episode import Recorder
from bevkit.records import Route, SimState
from bevkit.tokenize.kmeans import ROUTE_COLUMNS, TokenizerSet

FRAME_COLUMNS = ["ego_speed", "light_hazard", "target_x", "target_y"] + ROUTE_COLUMNS


def live_frame_tables(route: Route, dt: float, state: SimState, obs: Observation,
                      progress: float) -> tuple[pa.Table, pa.Table, pa.Table]:
    """The frames / actors / lights tables the collector would record for this one frame."""
    rec = Recorder(route, dt)
    rec.record(state, None, obs, progress)
    return rec.finish()


def attribute_scene(actors: pa.Table, cfg: SampleConfig, tokenizers: TokenizerSet) -> tuple[np.ndarray, np.ndarray]:
    """One frame's actors table -> PlanT object vectors (M, 6) float32 and mask (M,) bool."""
    v, count = object_vectors(actors, 1, cfg.max_objects, cfg.object_radius)
    mask = np.arange(cfg.max_objects)[None, :] < count[:, None]
    return normalise_attributes(v, mask, tokenizers, cfg.normalise)[0], mask[0]


def slot_scene(slots: np.ndarray, velocity: np.ndarray, cfg: SampleConfig,
               tokenizers: TokenizerSet) -> tuple[np.ndarray, np.ndarray]:
    """One frame's slots (K, D) and their slot_velocity (K, 3) -> PlanT object vectors (M, 6)
    float32 read off them (SampleConfig.object_slots) and mask (M,) bool."""
    v, count = slot_object_vectors(slots[None], velocity[None], cfg.slot_grid, cfg.max_objects, cfg.object_radius)
    mask = np.arange(cfg.max_objects)[None, :] < count[:, None]
    return normalise_attributes(v, mask, tokenizers, cfg.normalise)[0], mask[0]


class InputBuilder:
    """Keeps the last `context` frames' inputs; `batch()` is what `CarFormerDataset.__getitems__`
    gives for a sample ending at the newest frame (batch size 1, oldest frame first).

    Before `context` frames exist (the episode's start) the oldest frame is repeated: the
    dataset never samples there, and repeating the first frame reads as "standing still", which
    is what the ego was doing."""

    def __init__(self, tokenizers: TokenizerSet, cfg: SampleConfig):
        self.tokenizers, self.cfg = tokenizers, cfg
        self._history: deque[dict[str, np.ndarray]] = deque(maxlen=cfg.context)
        self._last_scene: np.ndarray | None = None  # slot_velocity: the frame before's slots
        self._last_pose: np.ndarray | None = None  # slot_velocity: ... and the ego's pose then

    def reset(self) -> None:
        self._history.clear()
        self._last_scene = self._last_pose = None

    def __len__(self) -> int:
        return len(self._history)

    def push(self, frames: pa.Table, scene: np.ndarray, scene_mask: np.ndarray | None = None) -> None:
        """frames: a one-row frames table (as recorded); scene: slots (K, D) float16,
        attributes (M, 6) float32 with scene_mask (M,), or BEV (8, H, W) uint8; attributes read
        off slots (SampleConfig.object_slots): the slots (K, D), without a mask."""
        if frames.num_rows != 1:
            raise ValueError(f"push takes one frame, got {frames.num_rows}")
        if (scene_mask is None) != (self.cfg.representation != "attributes" or self.cfg.object_slots is not None):
            raise ValueError("scene_mask is given exactly for the attributes representation (not read off slots)")
        cols = {k: np.asarray(frames[k]) for k in FRAME_COLUMNS}
        item = {k: v[0] for k, v in frame_inputs(cols, self.tokenizers, self.cfg.normalise).items()}
        item["scene"] = np.asarray(scene)
        # the episode's first frame pairs with itself, as in the dataset: it moved nowhere
        before = item["scene"] if self._last_scene is None else self._last_scene
        if self.cfg.slot_grid is not None:
            pose = np.array([np.asarray(frames[k])[0] for k in POSE_COLUMNS], np.float64)
            item["scene_velocity"] = slot_velocity(item["scene"], before, pose,
                                                   pose if self._last_pose is None else self._last_pose,
                                                   self.cfg.slot_grid, self.cfg.velocity_match)
            self._last_pose = pose
        self._last_scene = item["scene"]
        if self.cfg.object_slots is not None:
            item["scene"], scene_mask = slot_scene(item["scene"], item.pop("scene_velocity"), self.cfg, self.tokenizers)
        if self.cfg.slot_ego is not None:  # after the velocity, which pairs slots in SAVi's order
            order = nearest_first(item["scene"], self.cfg.slot_ego)
            item.update({k: item[k][order] for k in ("scene", "scene_velocity") if k in item})
        if scene_mask is not None:
            item["scene_mask"] = np.asarray(scene_mask, dtype=bool)
        self._history.append(item)

    def record_prediction(self, waypoints: np.ndarray) -> None:
        """The waypoints (W, 2) [m] driven from the newest frame. With a context of more than
        one step, the earlier steps' waypoint tokens are model inputs: in training those of the
        expert's path, in closed loop the agent's own earlier predictions, tokenised alike."""
        if not self._history:
            raise RuntimeError("no frame pushed yet")
        wp = np.asarray(waypoints, dtype=np.float32)[None]  # (1, W, 2) as the dataset holds them
        self._history[-1]["waypoint_tokens"] = self.tokenizers["waypoints"].encode(wp).reshape(-1)

    def _rest_tokens(self, w: int) -> np.ndarray:
        """Tokens of standing still (all waypoints at the ego): before the first prediction."""
        return self.tokenizers["waypoints"].encode(np.zeros((1, w, 2), np.float32)).reshape(-1)

    def batch(self, waypoints: int = 4) -> dict:
        """-> dict of torch tensors (1, T, ...) with the dataset's keys and dtypes;
        `waypoint_tokens` (1, T, 2W) only when the context has earlier steps."""
        import torch

        if not self._history:
            raise RuntimeError("no frame pushed yet")
        items = list(self._history)
        items = [items[0]] * (self.cfg.context - len(items)) + items
        keys = [k for k in items[0] if k != "waypoint_tokens"]
        out = {k: torch.from_numpy(np.stack([it[k] for it in items])[None]) for k in keys}
        if self.cfg.context > 1:
            rest = self._rest_tokens(waypoints)
            # the newest step's tokens come after everything the prediction reads (causal),
            # so any value does there; earlier padded steps stood still
            toks = [it.get("waypoint_tokens", rest) for it in items[:-1]] + [rest]
            if len(self._history) < self.cfg.context:
                toks[:self.cfg.context - len(self._history)] = [rest] * (self.cfg.context - len(self._history))
            out["waypoint_tokens"] = torch.from_numpy(np.stack(toks)[None])
        return out
