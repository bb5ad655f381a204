"""What CarFormer reads off SAVi's slots besides their latents: each slot's motion and velocity
over the ground, a nearest-first order, and PlanT object vectors (one per vehicle). The
dataset (bevkit.data.carformer) and the closed-loop agent (bevkit.agent.inputs) both call
these, so training and driving see the same values.

A slot's last four numbers are its place on SAVi's grid: attention centroid (y, x) and spread
(y, x); `grid` is SampleConfig.slot_grid: (ego y, ego x, metres per grid unit).
"""
from __future__ import annotations

import numpy as np

from bevkit.records import to_ego_frame, to_world_frame
from bevkit.slots.grid import centroids_in_metres, duplicate_slots, holds_vehicle

VELOCITY_SCALE = 0.25  # slot_velocity's unit: 4 m/s reads 1.0 (attribute speeds spread about 3.6 m/s)
# [m/s] faster reads as not known: the slot's colour went to another vehicle (more vehicles
# than palette colours) or it entered the view; town traffic drives at most 13.9 m/s
MAX_SLOT_SPEED = 20.0
# [m] object slots nearer each other than this hold one vehicle: their centroids pair within
# 0.1 m or from 1.5 m up (parked or queued vehicles' centres lie 5 m or more apart)
DUPLICATE_GAP = 1.0


def slot_velocity(slots: np.ndarray, previous: np.ndarray, pose: np.ndarray, previous_pose: np.ndarray,
                  grid: tuple[float, float, float], match: bool = False) -> np.ndarray:
    """Slots (..., K, D) of a frame and of the frame before, the ego's poses then (..., 4:
    POSE_COLUMNS) and SAVi's grid (SampleConfig.slot_grid) -> (..., K, 3) float32: each slot
    centroid's velocity over the ground [m/s] in the ego frame at t (x forward, y left), times
    VELOCITY_SCALE, and 1 where it is known. Not known (0, 0, 0): no time passed (an episode's
    first frame), the slot held no single vehicle in either frame (mean spread from
    COMPACT_SPREAD up), or it moved faster than MAX_SLOT_SPEED.

    A centroid's change alone is relative to the ego: a standing queue comes at the ego with
    its own speed, so the model would have to subtract the ego's speed token from every slot.
    Here the ego's own move between the frames is taken out, so a standing vehicle reads 0
    whether the ego drives or not, as an attribute vector's speed does.

    `match`: an object slot at t whose own velocity is not known is paired instead with the
    object slot of the frame before, of any colour, that lies nearest it over the ground (known
    if that gives at most MAX_SLOT_SPEED). A colour absent from the BEV lets its slot settle on
    a vehicle another slot holds: bench/slot_objects.py found 71% of the moving vehicles whose
    velocity was not known in that case (the slot held no single vehicle a frame before)."""
    now = centroids_in_metres(slots, grid)  # (..., K, 2) ego frame at t [m]
    p, q = np.asarray(pose, np.float64)[..., None, :], np.asarray(previous_pose, np.float64)[..., None, :]
    # where it was at t - 1, through the world, in the ego frame at t
    was = to_ego_frame(to_world_frame(centroids_in_metres(previous, grid), q[..., 1], q[..., 2], q[..., 3]),
                       p[..., 1], p[..., 2], p[..., 3])
    dt = p[..., 0] - q[..., 0]  # (..., 1) [s]
    step = np.where(dt > 0, dt, 1.0)[..., None]  # (..., 1, 1) [s], 1 where no time passed
    v = (now - was) / step  # (..., K, 2) [m/s]
    vehicle_now, vehicle_was = holds_vehicle(slots), holds_vehicle(previous)
    known = (dt > 0) & (np.linalg.norm(v, axis=-1) <= MAX_SLOT_SPEED) & vehicle_now & vehicle_was
    if match:
        d = np.linalg.norm(now[..., :, None, :] - was[..., None, :, :], axis=-1)  # (..., K, K): now i to was j [m]
        j = np.where(vehicle_was[..., None, :], d, np.inf).argmin(-1)[..., None]  # (..., K, 1)
        paired = (now - np.take_along_axis(was, j, -2)) / step  # (..., K, 2) [m/s]
        fill = ~known & (dt > 0) & vehicle_now & np.take_along_axis(vehicle_was, j[..., 0], -1) & \
            (np.linalg.norm(paired, axis=-1) <= MAX_SLOT_SPEED)
        v, known = np.where(fill[..., None], paired, v), known | fill
    return np.concatenate([np.where(known[..., None], v * VELOCITY_SCALE, 0.0), known[..., None]], -1).astype(np.float32)


def episode_slot_velocity(slots: np.ndarray, poses: np.ndarray, grid: tuple[float, float, float],
                          match: bool = False) -> np.ndarray:
    """slot_velocity of each frame of an episode (slots (F, K, D), poses (F, 4)) -> (F, K, 3);
    its first frame pairs with itself: no time passed, nothing known."""
    return slot_velocity(slots, np.concatenate([slots[:1], slots[:-1]]), poses,
                         np.concatenate([poses[:1], poses[:-1]]), grid, match)


def nearest_first(slots: np.ndarray, ego: tuple[float, float]) -> np.ndarray:
    """Slots (..., K, D) whose last 4 numbers are their place -> (..., K) int, an order: the
    object slots (mean spread below COMPACT_SPREAD) by their centroid's distance from `ego`
    (y, x) on SAVi's grid, then the others as they were. Slots bound to colours come in colour
    order, which says nothing; PlanT's objects come nearest first, so the first token is the
    vehicle most likely to matter. The dataset and the closed-loop agent both call this."""
    s = np.asarray(slots, np.float32)
    d = np.hypot(s[..., -4] - ego[0], s[..., -3] - ego[1])
    d = np.where(holds_vehicle(s), d, np.inf)
    return np.argsort(d, axis=-1, kind="stable")


def slot_object_vectors(slots: np.ndarray, velocity: np.ndarray, grid: tuple[float, float, float],
                        max_objects: int = 16, radius: float = 30.0,
                        gap: float = DUPLICATE_GAP) -> tuple[np.ndarray, np.ndarray]:
    """Slots (F, K, D) whose last 4 numbers are their place, their slot_velocity (F, K, 3) and
    SAVi's grid -> PlanT object vectors (F, M, 6) (x, y, yaw, speed, width, length in the ego
    frame, nearest first, zero padded) and counts (F,), as `object_vectors` gives from the
    simulator's actors: the object slots (holds_vehicle) within `radius` [m], one per vehicle
    (duplicate_slots within `gap` [m]; 0 keeps them all).

    What a slot does not carry is read off what it does: speed is its velocity's norm (0 where
    not known), yaw its velocity's heading above 1 m/s (0 below: a standing vehicle's heading
    is not seen), length and width those of a box whose spread along and across is the slot's
    (a box of side a has spread a / sqrt(12))."""
    s = np.asarray(slots, np.float64)
    xy = centroids_in_metres(s, grid)  # (F, K, 2) [m]
    known = np.asarray(velocity)[..., 2] > 0
    v = np.asarray(velocity, np.float64)[..., :2] / VELOCITY_SCALE  # (F, K, 2) [m/s]
    speed = np.where(known, np.linalg.norm(v, axis=-1), 0.0)
    yaw = np.where(speed > 1.0, np.arctan2(v[..., 1], v[..., 0]), 0.0)
    size = s[..., -2:] * grid[2] * np.sqrt(12.0)  # (F, K, 2): along grid y (forward), along x [m]
    vec = np.stack([xy[..., 0], xy[..., 1], yaw, speed, size[..., 1], size[..., 0]], -1)  # (F, K, 6)
    dist = np.where(holds_vehicle(s), np.linalg.norm(xy, axis=-1), np.inf)
    dist = np.where(dist <= radius, dist, np.inf)
    dist = np.where(duplicate_slots(s, gap / grid[2], rank=dist), np.inf, dist)  # the nearest kept
    order = np.argsort(dist, axis=-1, kind="stable")[:, :max_objects]  # (F, M')
    counts = np.isfinite(np.take_along_axis(dist, order, -1)).sum(-1)
    out = np.zeros((len(s), max_objects, 6), np.float32)
    out[:, :order.shape[1]] = np.take_along_axis(vec, order[..., None], axis=-2)
    out[np.arange(max_objects)[None, :] >= counts[:, None]] = 0.0
    return out, counts.astype(np.int64)
