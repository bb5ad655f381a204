"""Recovery augmentation: samples in which the ego stands a little off the expert's path.

The expert always drives on its lane's centre line, so a policy trained on its frames alone
never sees an offset from the route, and in closed loop a small drift grows until the car
is in the next lane. Here a training sample is re-expressed as if the ego stood `dy` metres
to the side and `dyaw` turned: every ego-frame quantity (objects, route vectors, target
point) moves accordingly, and the labels stay the expert's own future positions, so they
lead back onto its path (the recovery the expert would have driven). A rigid move of the
ego frame: speeds, sizes and the light flag do not change.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from bevkit.records import wrap_angle


@dataclass(frozen=True)
class PoseShift:
    shift: float = 1.0  # [m] largest sideways offset, either side
    turn: float = 5.0  # [deg] largest heading offset, either side
    share: float = 0.5  # of the samples moved; the rest stay as recorded
    seed: int = 0

    def __post_init__(self) -> None:
        if self.shift < 0 or self.turn < 0:
            raise ValueError(f"augmentation shift and turn must be >= 0, got {self.shift} m, {self.turn} deg")
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"augmentation share must be within 0..1, got {self.share}")

    def draw(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Offsets for a batch of sample indices -> dy (B,) [m], dyaw (B,) [rad].

        Seeded by the batch's indices: a run that draws the same batches draws the same
        offsets, whatever DataLoader worker gathers them."""
        idx = np.ascontiguousarray(indices, dtype=np.int64)
        rng = np.random.default_rng([self.seed, zlib.crc32(idx.tobytes())])
        moved = rng.random(len(idx)) < self.share
        dy = np.where(moved, rng.uniform(-self.shift, self.shift, len(idx)), 0.0)
        dyaw = np.where(moved, rng.uniform(-1.0, 1.0, len(idx)) * math.radians(self.turn), 0.0)
        return dy, dyaw


def move_points(xy: np.ndarray, dy: np.ndarray, dyaw: np.ndarray) -> np.ndarray:
    """Ego-frame points (B, ..., 2) -> the frame of an ego at (0, dy) turned by dyaw (B,)."""
    shape = (len(dy),) + (1,) * (xy.ndim - 2)
    c, s = np.cos(dyaw).reshape(shape), np.sin(dyaw).reshape(shape)
    x, y = xy[..., 0], xy[..., 1] - dy.reshape(shape)
    return np.stack([x * c + y * s, -x * s + y * c], axis=-1).astype(xy.dtype)


def move_vectors(v: np.ndarray, dy: np.ndarray, dyaw: np.ndarray) -> np.ndarray:
    """Vectors (B, ..., >= 3) whose first three entries are x, y [m] and yaw [rad] in the
    ego frame (PlanT objects, route vectors) -> the same in the moved frame."""
    out = v.copy()
    out[..., :2] = move_points(v[..., :2], dy, dyaw)
    out[..., 2] = wrap_angle(v[..., 2] - dyaw.reshape((len(dy),) + (1,) * (v.ndim - 2)))
    return out
