"""One collected episode -> BEV, SAVi image and instance masks, frame by frame."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import pyarrow as pa

from bevkit.backends.base import LaneGeometry, MapGeometry
from bevkit.raster.bev import VEHICLES, BEVConfig, FrameObjects, MapRaster, render_bev, world_to_pixel_matrix
from bevkit.raster.instances import (ENLARGE_METHODS, MIN_AREA, ColourTracker, box_instances, components,
                                     enlarge_components)


@dataclass(frozen=True)
class RasterConfig:
    bev: BEVConfig = BEVConfig()
    enlarge: bool = False
    enlarge_method: str = "components"
    min_area: int = MIN_AREA  # [px]
    seed: int = 0  # colour choices

    def __post_init__(self) -> None:
        if self.enlarge_method not in ENLARGE_METHODS:
            raise ValueError(f"unknown enlarge method {self.enlarge_method!r}: use one of {', '.join(ENLARGE_METHODS)}")
        if self.min_area < 1:
            raise ValueError("min_area must be >= 1")

    def params(self) -> dict:
        d = asdict(self)
        d["bev"] = self.bev.to_dict()
        return d


@dataclass
class EpisodeRaster:
    bev: np.ndarray  # (F, 8, H, W) uint8 0/1
    savi: np.ndarray  # (F, H, W) uint8 palette index, 0 = background
    instances: np.ndarray  # (F, H, W) uint8 instance id, 0 = background


def map_from_tables(town: str, lanes: pa.Table) -> MapGeometry:
    d = lanes.to_pydict()
    return MapGeometry(town=town, stop_lines=[], lanes=[
        LaneGeometry(id=i, edge=e, in_junction=j, width=w, shape=np.column_stack([xs, ys]))
        for i, e, j, w, xs, ys in zip(d["lane_id"], d["edge"], d["in_junction"], d["width"], d["xs"], d["ys"])])


class EpisodeRasterizer:
    """Stateful across the frames of one episode (colour memory), reusable across episodes
    of a town (the static map raster)."""

    def __init__(self, cfg: RasterConfig, map_raster: MapRaster):
        self.cfg, self.map_raster = cfg, map_raster

    def run(self, frames: pa.Table, actors: pa.Table, lights: pa.Table, route: pa.Table,
            episode_seed: int) -> EpisodeRaster:
        cfg, n = self.cfg, self.cfg.bev.size
        count = frames.num_rows
        pose = np.column_stack([np.asarray(frames[c]) for c in ("ego_x", "ego_y", "ego_yaw")]).tolist()
        progress = np.asarray(frames["progress"])
        bev = np.zeros((count, 8, n, n), np.uint8)
        savi = np.zeros((count, n, n), np.uint8)
        inst = np.zeros((count, n, n), np.uint8)
        a_bounds, boxes_all, ped_all = _by_frame(actors, count)
        l_bounds = np.searchsorted(np.asarray(lights["frame"]) if lights.num_rows else np.zeros(0), np.arange(count + 1))
        l_rows = list(zip(*(lights[c].to_pylist() for c in ("x1", "y1", "x2", "y2", "state")))) if lights.num_rows else []
        r_xy = np.column_stack([np.asarray(route["x"]), np.asarray(route["y"])])
        r_s = np.asarray(route["s"])
        r_lo = np.searchsorted(r_s, progress - cfg.bev.reach)
        r_hi = np.searchsorted(r_s, progress + cfg.bev.reach)
        tracker = ColourTracker(seed=episode_seed)
        lut = np.zeros(256, np.uint8)
        for i in range(count):
            lo, hi = a_bounds[i], a_bounds[i + 1]
            obj = FrameObjects(ego=tuple(pose[i]), boxes=boxes_all[lo:hi], is_pedestrian=ped_all[lo:hi],
                               route=r_xy[max(r_lo[i] - 1, 0):r_hi[i] + 1],
                               stop_lines=l_rows[l_bounds[i]:l_bounds[i + 1]])
            render_bev(cfg.bev, self.map_raster, obj, out=bev[i])
            labels, k = self._instances(bev[i, VEHICLES], obj)
            if k == 0:
                tracker.assign(labels, 0)
                continue
            labels8 = labels.astype(np.uint8) if k < 256 else np.minimum(labels, 255).astype(np.uint8)
            colours = tracker.assign(labels8, min(k, 255))
            lut[:len(colours)] = colours
            cv2.LUT(labels8, lut, dst=savi[i])
            inst[i] = labels8
        return EpisodeRaster(bev=bev, savi=savi, instances=inst)

    def _instances(self, occupancy: np.ndarray, obj: FrameObjects) -> tuple[np.ndarray, int]:
        cfg = self.cfg
        if cfg.enlarge and cfg.enlarge_method == "boxes":
            vehicles = obj.boxes[~obj.is_pedestrian]
            labels = box_instances(vehicles, world_to_pixel_matrix(cfg.bev, *obj.ego), cfg.bev.size)
            present = np.unique(labels)  # renumber to the boxes actually in view
            present = present[present > 0]
            lut = np.zeros(len(vehicles) + 1, np.uint16)
            lut[present] = np.arange(1, len(present) + 1)
            return lut[labels], len(present)
        k, labels = components(occupancy)
        if cfg.enlarge and k:
            labels = enlarge_components(labels, k, cfg.min_area)
        return labels, k


def _by_frame(actors: pa.Table, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Actor rows are sorted by frame: slice bounds per frame, boxes (N, 5), pedestrian flags."""
    if not actors.num_rows:
        return np.zeros(count + 1, np.int64), np.zeros((0, 5)), np.zeros(0, bool)
    bounds = np.searchsorted(np.asarray(actors["frame"]), np.arange(count + 1))
    boxes = np.column_stack([np.asarray(actors[c]) for c in ("x", "y", "yaw", "length", "width")])
    ped = actors["cls"].to_numpy(zero_copy_only=False) == "pedestrian"
    return bounds, boxes, np.asarray(ped, dtype=bool)
