"""Simulator-neutral state records shared by backends, metrics, recorder and agent.

Conventions (every backend converts to these):
- World frame: x east, y north [m]; yaw counter-clockwise from +x [rad].
- Ego frame: x forward, y left [m]; yaw counter-clockwise from the ego heading [rad].
- A pose is the centre of the vehicle's bounding box (SUMO reports the front bumper; the
  SUMO backend shifts it).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ACTOR_CLASSES: tuple[str, ...] = ("car", "truck", "bus", "motorcycle", "bicycle", "pedestrian")
CLASS_ID: dict[str, int] = {name: i for i, name in enumerate(ACTOR_CLASSES)}
PEDESTRIAN = CLASS_ID["pedestrian"]

# Columns of an actor array (N, 6).
X, Y, YAW, LENGTH, WIDTH, SPEED = range(6)


@dataclass(slots=True)
class EgoState:
    x: float  # [m]
    y: float  # [m]
    yaw: float  # [rad]
    speed: float  # [m/s]
    length: float  # [m]
    width: float  # [m]

    def as_row(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw, self.length, self.width, self.speed])


@dataclass(slots=True)
class StopLine:
    """A stop line controlled by a traffic light (or a stop sign, state 's')."""

    id: str  # unique per stop line, e.g. "tls3:5"
    x1: float
    y1: float
    x2: float
    y2: float
    state: str  # 'r' red, 'y' yellow, 'g' green, 's' stop sign


@dataclass(slots=True)
class SimState:
    """Everything the metrics need at one simulation step."""

    time: float  # [s] since the ego started
    ego: EgoState
    actor_ids: list[str]  # other actors near the ego
    actor_classes: np.ndarray  # (N,) int8 indices into ACTOR_CLASSES
    actors: np.ndarray  # (N, 6) float: x, y, yaw, length, width, speed
    stop_lines: list[StopLine] = field(default_factory=list)  # those on the ego's way


MIN_SEGMENT = 1e-6  # [m] shorter route segments are duplicate points


def distinct_points(points: np.ndarray) -> np.ndarray:
    """(N,) bool: the points of a polyline (N, 2) to keep so that no segment has zero length,
    dropping the first of each duplicate pair (the end of one lane shape where the next one
    starts, so the flags kept are those of the lane that starts there)."""
    seg = np.linalg.norm(np.diff(np.asarray(points, dtype=np.float64), axis=0), axis=1)
    return np.concatenate([seg > MIN_SEGMENT, [True]])


@dataclass
class Route:
    """The desired route as a dense polyline with the lateral extent of its lanes.

    `left` / `right` are how far the route's drivable lanes reach either side of the
    polyline [m]; driving beyond them is driving outside the route lanes.
    """

    points: np.ndarray  # (N, 2) world [m], spaced about 1 m
    left: np.ndarray  # (N,) [m]
    right: np.ndarray  # (N,) [m]
    in_junction: np.ndarray  # (N,) bool
    s: np.ndarray = field(init=False)  # (N,) arc length [m]

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64)
        n = len(self.points)
        if n < 2 or self.points.shape != (n, 2):
            raise ValueError(f"route needs at least 2 points of shape (N, 2), got {self.points.shape}")
        self.left = np.broadcast_to(np.asarray(self.left, dtype=np.float64), (n,)).copy()
        self.right = np.broadcast_to(np.asarray(self.right, dtype=np.float64), (n,)).copy()
        self.in_junction = np.broadcast_to(np.asarray(self.in_junction, dtype=bool), (n,)).copy()
        # Consecutive lane shapes share their end and start point. A zero-length segment has no
        # direction: a projection walking the polyline stalls on it (the scorer's progress froze
        # there for metres at every junction).
        keep = distinct_points(self.points)
        if not keep.all():
            self.points, self.left, self.right = self.points[keep], self.left[keep], self.right[keep]
            self.in_junction = self.in_junction[keep]
            if len(self.points) < 2:
                raise ValueError("route needs at least 2 distinct points")
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def point_at(self, s: np.ndarray | float) -> np.ndarray:
        """Interpolated point(s) at arc length s (clamped to the route)."""
        s = np.clip(s, 0.0, self.length)
        return np.stack([np.interp(s, self.s, self.points[:, 0]),
                         np.interp(s, self.s, self.points[:, 1])], axis=-1)


def to_ego_frame(xy: np.ndarray, ego_x: float, ego_y: float, ego_yaw: float) -> np.ndarray:
    """World points (..., 2) -> ego frame (x forward, y left). The pose may be arrays that
    broadcast against the points' leading axes (one pose per row of points)."""
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    d = np.asarray(xy, dtype=np.float64) - np.stack([np.asarray(ego_x), np.asarray(ego_y)], axis=-1)
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)


def to_world_frame(xy: np.ndarray, ego_x: float, ego_y: float, ego_yaw: float) -> np.ndarray:
    """Ego-frame points (..., 2) -> world frame (the pose broadcasts as in to_ego_frame)."""
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    p = np.asarray(xy, dtype=np.float64)
    return np.stack([ego_x + p[..., 0] * c - p[..., 1] * s, ego_y + p[..., 0] * s + p[..., 1] * c], axis=-1)


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
