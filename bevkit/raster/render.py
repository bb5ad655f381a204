"""One collected episode -> BEV, SAVi image and instance masks, frame by frame."""
from __future__ import annotations

import json
import zlib
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from bevkit.backends.base import LaneGeometry, MapGeometry
from bevkit.raster.bev import (VEHICLES, BEVConfig, FrameObjects, MapRaster, StaticLayers, pack_bev, render_bev,
                               unpack_bev, world_to_pixel_matrix)
from bevkit.raster.instances import (ENLARGE_METHODS, MIN_AREA, ColourTracker, box_instances, components,
                                     enlarge_components)
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import read_json, read_parquet


CROWDED_COLOURS = ("random", "nearest")


@dataclass(frozen=True)
class RasterConfig:
    bev: BEVConfig = BEVConfig()
    # on by default: SAVi misses vehicles smaller than min_area (bicycles, motorcycles). params()
    # records it either way, so a store made while the default was off reads as it was made
    enlarge: bool = True
    enlarge_method: str = "components"
    min_area: int = MIN_AREA  # [px]
    seed: int = 0  # colour choices
    # more vehicles than colours: "nearest" gives the 14 nearest the ego their own colours and
    # leaves the others out of the SAVi image (ColourTracker), "random" lets the random draws
    # share colours as they fall (as before the option existed)
    crowded_colours: str = "random"

    def __post_init__(self) -> None:
        if self.enlarge_method not in ENLARGE_METHODS:
            raise ValueError(f"unknown enlarge method {self.enlarge_method!r}: use one of {', '.join(ENLARGE_METHODS)}")
        if self.crowded_colours not in CROWDED_COLOURS:
            raise ValueError(f"unknown crowded_colours {self.crowded_colours!r}: use one of {', '.join(CROWDED_COLOURS)}")
        if self.min_area < 1:
            raise ValueError("min_area must be >= 1")

    def params(self) -> dict:
        d = asdict(self)
        d["bev"] = self.bev.to_dict()
        if d["crowded_colours"] == "random":
            del d["crowded_colours"]  # as stores and checkpoints recorded before the option: they stay valid
        return d

    @classmethod
    def from_params(cls, params: dict) -> "RasterConfig":
        """The inverse of `params()` (as a BEV store records it; other keys are ignored)."""
        keys = {"enlarge", "enlarge_method", "min_area", "seed", "crowded_colours"}
        # a record without the key (none is known) dates from when enlargement was off by default
        recorded = {"enlarge": False, **{k: v for k, v in params.items() if k in keys}}
        return cls(bev=BEVConfig(**params["bev"]), **recorded)


@dataclass
class EpisodeRaster:
    packed: np.ndarray  # (F, 8, ceil(H*W/8)) uint8: the 8 binary channels bit-packed per channel, as stored
    savi: np.ndarray  # (F, H, W) uint8 palette index, 0 = background
    instances: np.ndarray  # (F, H, W) uint8 instance id, 0 = background

    @cached_property
    def bev(self) -> np.ndarray:
        """(F, 8, H, W) uint8 0/1, unpacked on first use."""
        return unpack_bev(self.packed, *self.savi.shape[1:])


def map_from_tables(town: str, lanes: pa.Table) -> MapGeometry:
    d = lanes.to_pydict()
    return MapGeometry(town=town, stop_lines=[], lanes=[
        LaneGeometry(id=i, edge=e, in_junction=j, width=w, shape=np.column_stack([xs, ys]))
        for i, e, j, w, xs, ys in zip(d["lane_id"], d["edge"], d["in_junction"], d["width"], d["xs"], d["ys"])])


_MAPS: dict[tuple[str, str], MapRaster] = {}  # per worker process: (root, town) -> static raster


def map_raster_for(root: Path, town: str, cfg: RasterConfig) -> MapRaster:
    """The town's static map raster (cached per process)."""
    key = (str(root), town, json.dumps(cfg.bev.to_dict(), sort_keys=True))
    if key not in _MAPS:
        lanes = read_parquet(Dataset(root).map_path(town), "map_lanes")
        _MAPS.clear()  # one town at a time is plenty; a town raster is tens of MB
        _MAPS[key] = MapRaster(map_from_tables(town, lanes), cfg.bev)
    return _MAPS[key]


def episode_tables(root: Path, episode: str) -> tuple[list, str]:
    """The recorded tables the rasteriser reads (frames, actors, lights, route) and the town."""
    ep_dir = Dataset(root).episode_dir(episode)
    town = read_json(ep_dir / "episode.json")["route"]["town"]
    return [read_parquet(ep_dir / f"{n}.parquet", n) for n in ("frames", "actors", "lights", "route")], town


def colour_seed(cfg: RasterConfig, episode: str) -> int:
    """The colour tracker's seed of one episode: the rasteriser's seed plus a stable hash of the
    episode id, so recorded and live rasterisation of the same episode pick the same colours."""
    return cfg.seed + zlib.crc32(episode.encode())


def route_window(route_xy: np.ndarray, route_s: np.ndarray, progress: float, reach: float) -> np.ndarray:
    """The part of the route polyline (N, 2) that can show in a BEV whose farthest corner is
    `reach` [m] from an ego at arc length `progress` [m], one point beyond each end."""
    lo = int(np.searchsorted(route_s, progress - reach))
    hi = int(np.searchsorted(route_s, progress + reach))
    return route_xy[max(lo - 1, 0):hi + 1]


def vehicle_instances(cfg: RasterConfig, occupancy: np.ndarray, obj: FrameObjects) -> tuple[np.ndarray, int]:
    """Instance labels (H, W) and their count for one frame: connected components of the
    vehicle occupancy (grown when enlarging), or the privileged clamped boxes."""
    if cfg.enlarge and cfg.enlarge_method == "boxes":
        vehicles = obj.boxes[~obj.is_pedestrian]
        labels = box_instances(vehicles, world_to_pixel_matrix(cfg.bev, *obj.ego), cfg.bev.size)
        present = np.flatnonzero(np.bincount(labels[labels > 0]))  # renumber to the boxes actually in view
        lut = np.zeros(len(vehicles) + 1, np.uint16)
        lut[present] = np.arange(1, len(present) + 1)
        return lut[labels], len(present)
    k, labels = components(occupancy)
    if cfg.enlarge and k:
        labels = enlarge_components(labels, k, cfg.min_area)
    return labels, k


class FrameRasterizer:
    """One frame at a time, with the colour memory carried from frame to frame: the single
    per-frame path shared by the recorded (`EpisodeRasterizer`) and live (agent) rasterisers,
    so that what the agent sees in closed loop is exactly what the training data holds."""

    def __init__(self, cfg: RasterConfig, map_raster: MapRaster, seed: int):
        self.cfg, self.map_raster = cfg, map_raster
        self.tracker = ColourTracker(seed=seed, centre=cfg.bev.centre if cfg.crowded_colours == "nearest" else None)
        self._lut = np.zeros(256, np.uint8)
        self._static = StaticLayers(cfg.bev, map_raster)
        self._occupancy = b""  # the last frame's vehicle channel, bytes
        self._instances: tuple[np.ndarray, int] = (np.zeros(0, np.uint16), 0)

    def instances(self, occupancy: np.ndarray, obj: FrameObjects) -> tuple[np.ndarray, int]:
        """`vehicle_instances`, the frame before's again while the occupancy is the same pixel
        for pixel (about a quarter of the frames of collected SUMO episodes: the ego and the
        vehicles in view stand still)."""
        if self.cfg.enlarge and self.cfg.enlarge_method == "boxes":
            return vehicle_instances(self.cfg, occupancy, obj)
        key = occupancy.tobytes()
        if key != self._occupancy:
            self._occupancy, self._instances = key, vehicle_instances(self.cfg, occupancy, obj)
        return self._instances

    def render(self, obj: FrameObjects, bev: np.ndarray | None = None, savi: np.ndarray | None = None,
               inst: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw one frame into zeroed `bev` (8, H, W), `savi` and `inst` (H, W) uint8 (allocated
        when None) and return them."""
        n = self.cfg.bev.size
        bev = np.zeros((8, n, n), np.uint8) if bev is None else bev
        savi = np.zeros((n, n), np.uint8) if savi is None else savi
        inst = np.zeros((n, n), np.uint8) if inst is None else inst
        render_bev(self.cfg.bev, self.map_raster, obj, out=bev, static=self._static)
        labels, k = self.instances(bev[VEHICLES], obj)
        if k == 0:
            self.tracker.assign(labels, 0)
            return bev, savi, inst
        labels8 = labels.astype(np.uint8) if k < 256 else np.minimum(labels, 255).astype(np.uint8)
        colours = self.tracker.assign(labels8, min(k, 255))
        self._lut[:] = 0
        self._lut[:len(colours)] = colours
        cv2.LUT(labels8, self._lut, dst=savi)
        inst[:] = labels8
        if not colours[1:].all():  # components left uncoloured (crowded_colours "nearest") are not instances either
            inst[savi == 0] = 0
        return bev, savi, inst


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
        progress = np.asarray(frames["progress"]).tolist()
        # the BEV is drawn into one frame and packed frame by frame: an episode's raster takes
        # a third of the memory, and memory written for the first time costs page faults
        frame_bev = np.zeros((8, n, n), np.uint8)
        packed = np.zeros((count, 8, (n * n + 7) // 8), np.uint8)
        savi = np.zeros((count, n, n), np.uint8)
        inst = np.zeros((count, n, n), np.uint8)
        a_bounds, boxes_all, ped_all = _by_frame(actors, count)
        l_bounds = np.searchsorted(np.asarray(lights["frame"]) if lights.num_rows else np.zeros(0), np.arange(count + 1))
        l_rows = list(zip(*(np.asarray(lights[c]).tolist() for c in ("x1", "y1", "x2", "y2")),
                          lights["state"].to_pylist())) if lights.num_rows else []
        r_xy = np.column_stack([np.asarray(route["x"]), np.asarray(route["y"])])
        r_s = np.asarray(route["s"])
        frame = FrameRasterizer(cfg, self.map_raster, episode_seed)
        for i in range(count):
            lo, hi = a_bounds[i], a_bounds[i + 1]
            obj = FrameObjects(ego=tuple(pose[i]), boxes=boxes_all[lo:hi], is_pedestrian=ped_all[lo:hi],
                               route=route_window(r_xy, r_s, progress[i], cfg.bev.reach),
                               stop_lines=l_rows[l_bounds[i]:l_bounds[i + 1]])
            frame_bev.fill(0)
            frame.render(obj, frame_bev, savi[i], inst[i])
            packed[i] = pack_bev(frame_bev)
        return EpisodeRaster(packed=packed, savi=savi, instances=inst)


def _by_frame(actors: pa.Table, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Actor rows are sorted by frame: slice bounds per frame, boxes (N, 5), pedestrian flags."""
    if not actors.num_rows:
        return np.zeros(count + 1, np.int64), np.zeros((0, 5)), np.zeros(0, bool)
    bounds = np.searchsorted(np.asarray(actors["frame"]), np.arange(count + 1))
    boxes = np.column_stack([np.asarray(actors[c]) for c in ("x", "y", "yaw", "length", "width")])
    ped = actors["cls"].to_numpy(zero_copy_only=False) == "pedestrian"
    return bounds, boxes, np.asarray(ped, dtype=bool)
