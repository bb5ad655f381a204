"""Driving around wrecks: a lateral offset along the expert's path past crashed cars.

Why: highway-env's background cars crash into each other (nothing yields at the roundabout,
and a car leaving the circle from the inner lane cuts across the outer one), and a crashed
car never moves again. IDM would stop the expert behind it for good: the route times out,
and a car standing in the circle is rear-ended by traffic that sees it only once on its
lane piece. A driver passes the wreck: in the circle's other lane, or beside a single lane
with up to OFF_ROAD metres beyond its edge.

An offset is positive to the right of the path (highway-env's lateral coordinate). A path
is a `planner.Path` (this module is imported by the planner, so it does not import it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CLEARANCE = 0.8  # [m] between the ego's side and a wreck's box while passing it
OFF_ROAD = 1.5  # [m] the ego's centre may go this far beyond the road's outer lane edges
RAMP = 12.0  # [m] of path over which the offset grows to its full value, and back
LOOK_AHEAD = 45.0  # [m] wrecks this far ahead along the path are passed
JUNCTION_EXTRA = 3.0  # [m] more room sideways on junction roads (wide_roads): the
# intersection's middle is open ground; wrecks pile up there
MERGE_GAP = 3.0  # [m] wrecks closer than a car and this along the path are passed in one go
SETTLED = 1.0  # [m/s] a crashed car slower than this is driven around


@dataclass
class Pass:
    """Pass wrecks `ids` at `offset` [m] from arc s0 to s1 [m] of the path (ramps outside)."""

    s0: float
    s1: float
    offset: float
    ids: tuple


def box_corners(v) -> np.ndarray:
    c, s = np.cos(v.heading), np.sin(v.heading)
    d, n = np.array([c, s]), np.array([-s, c])
    return np.array([v.position + sx * v.LENGTH / 2 * d + sy * v.WIDTH / 2 * n
                     for sx in (-1, 1) for sy in (-1, 1)])


def in_path_frame(path, a_lo: float, a_hi: float, xy: np.ndarray):
    """Arc position [m] and lateral offset [m] (right positive) of points (N, 2) near the
    path between arc a_lo and a_hi."""
    q = np.arange(a_lo, a_hi + 0.25, 0.25)
    line = path.at(q)
    i = np.argmin(np.linalg.norm(line[None, :, :] - xy[:, None, :], axis=-1), axis=1)
    lat = np.einsum("ij,ij->i", xy - line[i], path.normal(q[i]))
    return q[i], lat


def road_band(network, index, wide_roads=frozenset()) -> tuple[float, float]:
    """(most left, most right) lateral offset [m] the ego's centre may take on lane `index`:
    the road's other lanes, and OFF_ROAD beyond its outer edges (plus JUNCTION_EXTRA on the
    roads (from, to) in `wide_roads`)."""
    a, b, i = index
    lanes = network.graph[a][b]
    w = lanes[i].width_at(0.0)
    extra = OFF_ROAD + (JUNCTION_EXTRA if (a, b) in wide_roads else 0.0)
    return -(w / 2 + w * i + extra), w / 2 + w * (len(lanes) - 1 - i) + extra


def plan_passes(network, path, a_ego: float, ego, others, wide_roads=frozenset(),
                before=()) -> tuple[list[Pass], list]:
    """The passes around crashed cars in the ego's way, and the wrecks that cannot be passed.
    Wrecks still sliding faster than SETTLED are left to braking. `before`: the last step's
    passes; a pass keeps its side while that side stays free (the wrecks' boxes settle)."""
    half = ego.WIDTH / 2 + CLEARANCE
    boxes, ahead = [], []  # every settled wreck near the path; those across the ego's corridor
    passing = {id(v) for p in before for v in p.ids}
    for v in others:
        if not v.crashed or v.speed > SETTLED or np.linalg.norm(v.position - ego.position) > LOOK_AHEAD + 10:
            continue
        s, lat = in_path_frame(path, a_ego - ego.LENGTH - 10, a_ego + LOOK_AHEAD + 5, box_corners(v))
        # a wreck whose front is behind the ego's centre falls back as the ego drives on: no
        # new pass for it; one being passed is passed until the ego's tail is clear of it
        behind = a_ego - (ego.LENGTH / 2 + 1.0 if id(v) in passing else 0.0)
        if s.max() < behind or s.min() > a_ego + LOOK_AHEAD:
            continue
        box = (s.min(), s.max(), lat.min() - half, lat.max() + half, v)
        boxes.append(box)
        if lat.min() < half and lat.max() > -half:
            ahead.append(box)
    ahead.sort(key=lambda b: b[0])
    clusters: list[list] = []  # wrecks passed in one go: closer along the path than a car and a gap
    for b in ahead:
        if clusters and b[0] <= max(c[1] for c in clusters[-1]) + ego.LENGTH + MERGE_GAP:
            clusters[-1].append(b)
        else:
            clusters.append([b])
    passes, blocked = [], []
    for cl in clusters:
        s0, s1 = min(b[0] for b in cl), max(b[1] for b in cl)
        bands = [road_band(network, path.lane_at(q), wide_roads) for q in (s0, s1)]
        left, right = max(b[0] for b in bands), min(b[1] for b in bands)
        near = [(b[2], b[3]) for b in boxes if b[0] < s1 + ego.LENGTH and b[1] > s0 - ego.LENGTH]
        prior = [p.offset for p in before if p.s0 < s1 and p.s1 > s0]
        offset = _free_offset(near, left, right, prior[0] if prior else 0.0)
        if offset is None:
            blocked.extend(b[4] for b in cl)
            continue
        passes.append(Pass(s0 - ego.LENGTH / 2 - 1.0, s1 + ego.LENGTH / 2 + 1.0, offset, tuple(b[4] for b in cl)))
    return passes, blocked


def _free_offset(blocked: list[tuple[float, float]], left: float, right: float,
                 prefer: float = 0.0) -> float | None:
    """The offset [m] within left..right that no blocked interval covers, nearest `prefer`
    on `prefer`'s side of 0 if there is one there, else nearest 0."""
    options = [x for lo, hi in blocked for x in (lo, hi)]
    free = [x for x in options if left <= x <= right and not any(lo < x < hi for lo, hi in blocked)]
    same_side = [x for x in free if x * prefer > 0]
    if same_side:
        return min(same_side, key=lambda x: abs(x - prefer))
    return min(free, key=abs) if free else None


def offset_at(passes: list[Pass], q) -> np.ndarray:
    """The lateral offset [m] wanted at arc positions `q` (largest pass there wins)."""
    q = np.asarray(q, dtype=np.float64)
    out = np.zeros(q.shape)
    for p in passes:
        w = np.clip((q - (p.s0 - RAMP)) / RAMP, 0.0, 1.0) * np.clip(((p.s1 + RAMP) - q) / RAMP, 0.0, 1.0)
        val = p.offset * w
        out = np.where(np.abs(val) > np.abs(out), val, out)
    return out
