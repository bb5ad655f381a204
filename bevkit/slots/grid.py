"""SAVi's input grid inside the BEV. SAVi sees every `stride`-th BEV pixel, starting half a
stride in (nearest neighbour keeps palette indices and instance ids exact), and a slot's
centroid (its numbers -4, -3 with `slot_position`) is in grid units: 0 to 1 over those cells.
Training, extraction, the closed-loop agent and the benches all map through here."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from bevkit.raster.bev import BEVConfig

COMPACT_SPREAD = 0.1  # [grid units] a slot attending wider than this (mean of its 2 spreads) holds no single vehicle


def holds_vehicle(slots):
    """(..., K, D) slots whose last 2 numbers are their spread, numpy or torch -> (..., K) bool:
    the slots that hold a single vehicle (mean spread below COMPACT_SPREAD)."""
    spread = slots[..., -2:]
    spread = spread.float() if hasattr(spread, "float") else np.asarray(spread, np.float64)
    return spread.mean(-1) < COMPACT_SPREAD


def duplicate_slots(slots, gap: float, rank=None):
    """(..., K, D) slots whose last 4 numbers are their place, numpy or torch, and `gap` [grid
    units] -> (..., K) bool: the object slots (holds_vehicle) whose centroid lies within `gap`
    of an object slot before them: of lower `rank` (..., K), or as low and earlier in order
    (no rank: earlier in order). SAVi's slots of colours absent from a frame often settle on a
    vehicle another slot holds (bench/slot_objects.py): those read as that vehicle again."""
    torch_in = hasattr(slots, "float")
    c = slots[..., -4:-2].float() if torch_in else np.asarray(slots, np.float64)[..., -4:-2]  # (..., K, 2)
    vehicle = holds_vehicle(slots)  # (..., K)
    d = (((c[..., :, None, :] - c[..., None, :, :]) ** 2).sum(-1)) ** 0.5  # (..., K, K): slot i to slot j
    earlier = np.tri(c.shape[-2], k=-1, dtype=bool)  # (K, K): j < i
    if torch_in:
        import torch
        earlier = torch.as_tensor(earlier, device=c.device)
    if rank is not None:
        ri, rj = rank[..., :, None], rank[..., None, :]
        earlier = (rj < ri) | ((rj == ri) & earlier)
    return vehicle & (earlier & (d < gap) & vehicle[..., None, :]).any(-1)


def downsample(image: np.ndarray, stride: int) -> np.ndarray:
    """(..., H, W) BEV-sized image -> (..., H / stride, W / stride): the pixels SAVi sees."""
    return image[..., stride // 2::stride, stride // 2::stride]


def grid_to_pixel(g: np.ndarray | float, stride: int, resolution: int) -> np.ndarray | float:
    """Grid units -> BEV pixels [px] (along one axis)."""
    return stride // 2 + g * (resolution - 1) * stride


def pixel_to_grid(p: np.ndarray | float, stride: int, resolution: int) -> np.ndarray | float:
    """BEV pixels [px] -> grid units (along one axis)."""
    return (p - stride // 2) / (stride * (resolution - 1))


def ego_on_grid(bev: BEVConfig, resolution: int) -> tuple[float, float]:
    """The ego's (y, x) on the grid."""
    stride = bev.size // resolution
    col, row = bev.centre  # [px]
    return float(pixel_to_grid(row, stride, resolution)), float(pixel_to_grid(col, stride, resolution))


def metres_per_unit(bev: BEVConfig, resolution: int) -> float:
    """[m] one grid unit (the span from the first cell's centre to the last's)."""
    return (bev.size // resolution) * (resolution - 1) / bev.pixels_per_metre


def centroids_in_metres(slots: np.ndarray, grid: tuple[float, float, float]) -> np.ndarray:
    """(..., K, D) slots -> (..., K, 2) ego-frame (x forward, y left) [m] of their centroids,
    for `grid` = (ego y, ego x, metres per unit): grid y grows backwards, grid x to the right."""
    ego_y, ego_x, m = grid
    s = np.asarray(slots, np.float64)
    return np.stack([(ego_y - s[..., -4]) * m, (ego_x - s[..., -3]) * m], -1)


def slot_ego_positions(slots: np.ndarray, bev: BEVConfig, resolution: int) -> np.ndarray:
    """(..., K, D) slots -> (..., K, 2) ego-frame (x forward, y left) [m] of their centroids."""
    return centroids_in_metres(slots, (*ego_on_grid(bev, resolution), metres_per_unit(bev, resolution)))
