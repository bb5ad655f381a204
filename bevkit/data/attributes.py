"""PlanT object vectors: per vehicle x, y, yaw, speed, width, length in the ego frame."""
from __future__ import annotations

import numpy as np
import pyarrow as pa

ATTRIBUTE_FIELDS = ("x", "y", "yaw", "speed", "width", "length")
VEHICLE_CLASSES = ("car", "truck", "bus", "motorcycle", "bicycle")


def object_vectors(actors: pa.Table, frames: int, max_objects: int = 16, radius: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """-> vectors (F, M, 6) float32 (nearest first, zero padded) and counts (F,) int.

    Vehicles only (pedestrians are not part of PlanT's object set), within `radius` [m].
    """
    out = np.zeros((frames, max_objects, 6), np.float32)
    counts = np.zeros(frames, np.int64)
    if not actors.num_rows:
        return out, counts
    f = np.asarray(actors["frame"], dtype=np.int64)
    x, y = np.asarray(actors["ego_x"]), np.asarray(actors["ego_y"])
    cls = actors["cls"].to_numpy(zero_copy_only=False)
    dist = np.hypot(x, y)
    keep = np.isin(cls, VEHICLE_CLASSES) & (dist <= radius) & (f < frames)
    if not keep.any():
        return out, counts
    f, dist = f[keep], dist[keep]
    vec = np.column_stack([x[keep], y[keep], np.asarray(actors["ego_yaw"])[keep], np.asarray(actors["speed"])[keep],
                           np.asarray(actors["width"])[keep], np.asarray(actors["length"])[keep]])
    order = np.lexsort((dist, f))  # by frame, nearest first
    f, vec = f[order], vec[order]
    starts = np.searchsorted(f, np.arange(frames))
    rank = np.arange(len(f)) - starts[f]  # position within its frame
    ok = rank < max_objects
    out[f[ok], rank[ok]] = vec[ok]
    counts = np.minimum(np.bincount(f, minlength=frames), max_objects)
    return out, counts
