"""Reference predictors to judge a trained CarFormer against."""
from __future__ import annotations

import numpy as np

from bevkit.carformer.model import STEP_SECONDS


def constant_velocity(speed: np.ndarray, waypoints: int = 4, dt: float = STEP_SECONDS) -> np.ndarray:
    """Keep driving straight ahead at the current speed: speed (N,) [m/s] -> (N, W, 2) [m] in
    the ego frame (x forward), waypoint i at (speed * dt * i, 0)."""
    speed = np.asarray(speed, dtype=np.float64)
    steps = dt * np.arange(1, waypoints + 1)  # [s]
    out = np.zeros(speed.shape + (waypoints, 2))
    out[..., 0] = speed[..., None] * steps
    return out


def waypoint_l1(pred: np.ndarray, target: np.ndarray) -> float:
    """Mean absolute error per coordinate [m] (the GRU loss's metric)."""
    return float(np.abs(np.asarray(pred, np.float64) - np.asarray(target, np.float64)).mean())


def waypoint_ade(pred: np.ndarray, target: np.ndarray) -> float:
    """Mean Euclidean distance per waypoint [m]."""
    return float(np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(target, np.float64), axis=-1).mean())
