"""`bevkit rasterize`: every collected frame -> BEV channels, SAVi image, instance ids."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from bevkit.raster.bev import MapRaster
from bevkit.raster.render import EpisodeRasterizer, RasterConfig, colour_seed, map_from_tables
from bevkit.raster.store import open_episode, write_episode
from bevkit.stages import collect_entry, prepare_stage, run_tasks
from bevkit.stores import layout
from bevkit.stores.io import TMP_PREFIX, read_json, read_parquet
from bevkit.stores.names import bev_store_name, plain_name, remove_inside


def stage_name(output: str) -> str:
    return f"rasterize:{plain_name(output, 'BEV store name')}"


@dataclass(frozen=True)
class RasterTask:
    root: str
    output: str
    config: RasterConfig
    episode: str


_MAPS: dict[tuple[str, str], MapRaster] = {}  # per worker process: (root, town) -> static raster


def map_raster_for(root: Path, town: str, cfg: RasterConfig) -> MapRaster:
    """The town's static map raster (cached per process)."""
    key = (str(root), town, json.dumps(cfg.bev.to_dict(), sort_keys=True))
    if key not in _MAPS:
        lanes = read_parquet(layout.map_path(root, town), "map_lanes")
        _MAPS.clear()  # one town at a time is plenty; a town raster is tens of MB
        _MAPS[key] = MapRaster(map_from_tables(town, lanes), cfg.bev)
    return _MAPS[key]


def episode_tables(root: Path, episode: str) -> tuple[list, str]:
    """The recorded tables the rasteriser reads (frames, actors, lights, route) and the town."""
    ep_dir = layout.episode_dir(root, episode)
    town = read_json(ep_dir / "episode.json")["route"]["town"]
    return [read_parquet(ep_dir / f"{n}.parquet", n) for n in ("frames", "actors", "lights", "route")], town


def rasterize_episode(task: RasterTask) -> dict:
    cv2.setNumThreads(1)  # one core per worker; the pool provides the parallelism
    root = Path(task.root)
    tables, town = episode_tables(root, task.episode)
    rasterizer = EpisodeRasterizer(task.config, map_raster_for(root, town, task.config))
    t0 = time.perf_counter()
    raster = rasterizer.run(*tables, episode_seed=colour_seed(task.config, task.episode))
    seconds = time.perf_counter() - t0
    nbytes = write_episode(bev_path(root, task.output, task.episode), raster, task.config.params())
    return dict(frames=len(raster.bev), bytes=nbytes, seconds=seconds)


def bev_path(root: Path, output: str, episode: str) -> Path:
    return Path(root) / plain_name(output, "BEV store name") / f"{episode}.zarr"


@dataclass
class RasterSummary:
    episodes: int = 0
    skipped: int = 0
    frames: int = 0
    bytes: int = 0
    wall_time: float = 0.0
    errors: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        per = self.bytes / max(self.frames, 1)
        return [f"episodes {self.episodes} ({self.skipped} already done), frames {self.frames}, "
                f"{per / 1024:.1f} KiB/frame on disk, wall time {self.wall_time:.1f} s"]


def rasterize_episodes(root: Path, cfg: RasterConfig, episodes: list[str], output: str = "bev", workers: int = 1,
                       progress: bool = True) -> RasterSummary:
    """Rasterise those of `episodes` that DATASET/OUTPUT lacks; touches no manifest entry (the
    caller's stage records the work: `rasterize`, or a DAgger round's own episodes)."""
    root = Path(root)
    # an episode's own files are read in its task: a damaged one fails that episode, not the stage
    tasks = [RasterTask(str(root), output, cfg, e) for e in episodes]
    todo = [t for t in tasks if not bev_path(root, output, t.episode).exists()]
    summary = RasterSummary(episodes=len(tasks), skipped=len(tasks) - len(todo))
    summary.errors = run_tasks(rasterize_episode, todo, len(tasks), workers, "rasterize", "episode", progress,
                               name=lambda t: t.episode)
    for e in episodes:
        p = bev_path(root, output, e)
        if p.exists():
            summary.frames += int(open_episode(p).attrs["frames"])
            summary.bytes += sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return summary


def rasterize(root: Path, cfg: RasterConfig, output: str = "bev", workers: int = 1, force: bool = False,
              progress: bool = True) -> RasterSummary:
    root = Path(root)
    t0 = time.perf_counter()
    collect = collect_entry(root)
    bev_store_name(output)
    params = {**cfg.params(), "collect": collect["params_hash"]}
    name = stage_name(output)
    manifest = prepare_stage(root, name, params, force, lambda: remove_inside(root, root / output),
                             inputs={"collect": collect["params_hash"]})
    episodes = layout.kept_episodes(root)
    summary = rasterize_episodes(root, cfg, episodes, output, workers, progress)
    summary.wall_time = time.perf_counter() - t0
    done = not summary.errors and all(bev_path(root, output, e).exists() for e in episodes)
    manifest.complete(name, counts=dict(episodes=summary.episodes, frames=summary.frames,
                                        bytes_per_frame=summary.bytes / max(summary.frames, 1)),
                      status="complete" if done else "partial")
    return summary


__all__ = ["RasterConfig", "rasterize", "rasterize_episodes", "stage_name", "bev_path", "TMP_PREFIX"]
