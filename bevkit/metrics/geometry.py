"""2D geometry for the driving metrics: oriented boxes, segments, polyline projection.

Boxes are rows [x, y, yaw, length, width] (centre [m], heading ccw from +x [rad], extents [m]),
matching the first five columns of an actor array in `bevkit.records`.
"""
from __future__ import annotations

import math

import numpy as np

# Corner offsets in box units (length, width), counter-clockwise from front-left.
_CORNER_SIGNS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 5) boxes -> (N, 4, 2) world corners, ccw: front-left, rear-left, rear-right, front-right."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    # Local corner offsets (N, 4): along the heading (lx) and to the left of it (ly).
    lx = _CORNER_SIGNS[:, 0] * boxes[:, 3:4]
    ly = _CORNER_SIGNS[:, 1] * boxes[:, 4:5]
    wx = boxes[:, 0:1] + lx * c[:, None] - ly * s[:, None]
    wy = boxes[:, 1:2] + lx * s[:, None] + ly * c[:, None]
    return np.stack([wx, wy], axis=-1)


def boxes_overlap(box: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Whether the box (5,) overlaps each of `others` (N, 5); touching counts as overlap.

    Separating axis theorem for two rectangles: they are disjoint iff their projections
    are disjoint on one of the four edge normals (two per box).
    """
    others = np.asarray(others, dtype=np.float64)
    n = len(others)
    if n == 0:
        return np.zeros(0, dtype=bool)
    bx, by, byaw = float(box[0]), float(box[1]), float(box[2])
    bhl, bhw = 0.5 * float(box[3]), 0.5 * float(box[4])  # half length / width [m]

    # Prefilter on bounding circles: skip the SAT work unless a pair can touch.
    own = math.hypot(bhl, bhw)
    dx = others[:, 0] - bx
    dy = others[:, 1] - by
    reach = 0.5 * np.hypot(others[:, 3], others[:, 4]) + own
    near = dx * dx + dy * dy <= reach * reach
    if not near.any():
        return near
    idx = np.flatnonzero(near)
    dx, dy, o = dx[idx], dy[idx], others[idx]

    c1, s1 = math.cos(byaw), math.sin(byaw)
    c2, s2 = np.cos(o[:, 2]), np.sin(o[:, 2])
    hl2, hw2 = 0.5 * o[:, 3], 0.5 * o[:, 4]
    # |cos| and |sin| of the relative heading give all cross-projections of the edge axes.
    dyaw = o[:, 2] - byaw
    ac, as_ = np.abs(np.cos(dyaw)), np.abs(np.sin(dyaw))

    sep = np.abs(dx * c1 + dy * s1) > bhl + hl2 * ac + hw2 * as_  # axis: box heading
    sep |= np.abs(-dx * s1 + dy * c1) > bhw + hl2 * as_ + hw2 * ac  # axis: box left
    sep |= np.abs(dx * c2 + dy * s2) > hl2 + bhl * ac + bhw * as_  # axis: other heading
    sep |= np.abs(-dx * s2 + dy * c2) > hw2 + bhl * as_ + bhw * ac  # axis: other left

    near[idx] = ~sep
    return near


def overlapping_indices(box: tuple, others: np.ndarray) -> list[int]:
    """Indices of `others` (N, >=5) that overlap `box` (x, y, yaw, length, width).

    Same test as `boxes_overlap`, for the per-step collision check: with the usual handful
    of nearby actors, plain Python beats numpy's per-call overhead several times over.
    """
    n = len(others)
    if n > 32:
        return np.flatnonzero(boxes_overlap(np.asarray(box), others[:, :5])).tolist()
    bx, by, byaw, bl, bw = box
    bhl, bhw = 0.5 * bl, 0.5 * bw
    own = math.hypot(bhl, bhw)
    c1, s1 = math.cos(byaw), math.sin(byaw)
    hits = []
    for i, (x, y, yaw, length, width) in enumerate(others[:, :5].tolist()):
        dx, dy = x - bx, y - by
        hl2, hw2 = 0.5 * length, 0.5 * width
        reach = math.hypot(hl2, hw2) + own
        if dx * dx + dy * dy > reach * reach:
            continue
        c2, s2 = math.cos(yaw), math.sin(yaw)
        ac, as_ = abs(c1 * c2 + s1 * s2), abs(s2 * c1 - c2 * s1)  # |cos|, |sin| of the relative yaw
        if (abs(dx * c1 + dy * s1) > bhl + hl2 * ac + hw2 * as_
                or abs(-dx * s1 + dy * c1) > bhw + hl2 * as_ + hw2 * ac
                or abs(dx * c2 + dy * s2) > hl2 + bhl * ac + bhw * as_
                or abs(-dx * s2 + dy * c2) > hw2 + bhl * as_ + bhw * ac):
            continue
        hits.append(i)
    return hits


def _orient(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> float:
    """Twice the signed area of triangle abc (> 0: c left of a->b)."""
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


def _on_segment(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> bool:
    """For c collinear with a-b: whether c lies within the segment's bounding box."""
    return min(ax, bx) <= cx <= max(ax, bx) and min(ay, by) <= cy <= max(ay, by)


def segments_intersect(p1, p2, q1, q2) -> bool:
    """Whether segments p1-p2 and q1-q2 share a point (proper crossing or touching)."""
    ax, ay = float(p1[0]), float(p1[1])
    bx, by = float(p2[0]), float(p2[1])
    cx, cy = float(q1[0]), float(q1[1])
    dx, dy = float(q2[0]), float(q2[1])
    o1 = _orient(ax, ay, bx, by, cx, cy)
    o2 = _orient(ax, ay, bx, by, dx, dy)
    o3 = _orient(cx, cy, dx, dy, ax, ay)
    o4 = _orient(cx, cy, dx, dy, bx, by)
    if ((o1 > 0 and o2 < 0) or (o1 < 0 and o2 > 0)) and ((o3 > 0 and o4 < 0) or (o3 < 0 and o4 > 0)):
        return True
    # Touching / collinear cases: an endpoint lies on the other segment.
    return ((o1 == 0 and _on_segment(ax, ay, bx, by, cx, cy))
            or (o2 == 0 and _on_segment(ax, ay, bx, by, dx, dy))
            or (o3 == 0 and _on_segment(cx, cy, dx, dy, ax, ay))
            or (o4 == 0 and _on_segment(cx, cy, dx, dy, bx, by)))


def point_segment_distance(p, a, b) -> float:
    """Distance [m] from point p to segment a-b."""
    px, py = float(p[0]), float(p[1])
    ax, ay = float(a[0]), float(a[1])
    ex, ey = float(b[0]) - ax, float(b[1]) - ay
    l2 = ex * ex + ey * ey
    t = 0.0 if l2 == 0.0 else min(1.0, max(0.0, ((px - ax) * ex + (py - ay) * ey) / l2))
    return math.hypot(px - ax - t * ex, py - ay - t * ey)


def project_to_polyline(points: np.ndarray, s: np.ndarray, p: np.ndarray, lo: int,
                        hi: int) -> tuple[float, float, float, int]:
    """Project p (2,) onto the polyline segments [lo, hi) and return the nearest projection.

    Segment i runs from points[i] to points[i + 1]; `s` is the arc length [m] at each point.
    Returns (s_proj [m], lateral [m], dist [m], seg_index): `lateral` is the signed offset
    from the matched segment's line, positive left of the direction of travel; it equals
    +-dist unless the projection is clamped to a segment end, where it leaves out the
    longitudinal overshoot (a car reversing behind the window is not "beside" the route).
    """
    nseg = len(points) - 1
    lo = max(0, min(int(lo), nseg - 1))
    hi = max(lo + 1, min(int(hi), nseg))
    a = points[lo:hi]
    e = points[lo + 1:hi + 1] - a  # segment vectors
    seg_len = s[lo + 1:hi + 1] - s[lo:hi]  # [m]; equals |e| by construction of s
    px, py = float(p[0]), float(p[1])
    ax, ay = a[:, 0], a[:, 1]
    ex, ey = e[:, 0], e[:, 1]
    rx, ry = px - ax, py - ay
    # The tiny term makes a zero-length segment project onto its start (0 / 1e-300 = 0)
    # and changes nothing else; ndarray.clip is much cheaper than np.clip on small arrays.
    t = ((rx * ex + ry * ey) / (seg_len * seg_len + 1e-300)).clip(0.0, 1.0)
    fx, fy = rx - t * ex, ry - t * ey  # foot point -> p
    d2 = fx * fx + fy * fy
    k = int(d2.argmin())

    # Scalar follow-up for the winner only: cheaper than more array ops.
    i = lo + k
    tk = float(t[k])
    dist = math.sqrt(float(d2[k]))
    lk = float(seg_len[k])
    cross = float(ex[k]) * float(ry[k]) - float(ey[k]) * float(rx[k])
    lateral = cross / lk if lk > 0.0 else dist
    return float(s[i]) + tk * lk, lateral, dist, i
