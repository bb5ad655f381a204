"""`bevkit rasterize`: every collected frame -> BEV channels, SAVi image, instance ids."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from bevkit.executor import run_tasks
from bevkit.raster.render import EpisodeRasterizer, RasterConfig, colour_seed, episode_tables, map_raster_for
from bevkit.raster.store import open_episode, write_episode
from bevkit.stores.dataset import Dataset, rasterize_record
from bevkit.stores.io import TMP_PREFIX
from bevkit.stores.manifest import prepare_stage
from bevkit.stores.names import bev_store_name, remove_inside


@dataclass(frozen=True)
class RasterTask:
    root: str
    output: str
    config: RasterConfig
    episode: str


def rasterize_episode(task: RasterTask) -> dict:
    cv2.setNumThreads(1)  # one core per worker; the pool provides the parallelism
    root = Path(task.root)
    tables, town = episode_tables(root, task.episode)
    rasterizer = EpisodeRasterizer(task.config, map_raster_for(root, town, task.config))
    t0 = time.perf_counter()
    raster = rasterizer.run(*tables, episode_seed=colour_seed(task.config, task.episode))
    seconds = time.perf_counter() - t0
    nbytes = write_episode(Dataset(root).bev_episode(task.output, task.episode), raster, task.config.params())
    return dict(frames=len(raster.bev), bytes=nbytes, seconds=seconds)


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
    ds = Dataset(root)
    tasks = [RasterTask(str(root), output, cfg, e) for e in episodes]
    todo = [t for t in tasks if not ds.bev_episode(output, t.episode).exists()]
    summary = RasterSummary(episodes=len(tasks), skipped=len(tasks) - len(todo))
    summary.errors = run_tasks(rasterize_episode, todo, len(tasks), workers, "rasterize", "episode", progress,
                               name=lambda t: t.episode)
    for e in episodes:
        p = ds.bev_episode(output, e)
        if p.exists():
            summary.frames += int(open_episode(p).attrs["frames"])
            summary.bytes += sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return summary


def rasterize(root: Path, cfg: RasterConfig, output: str = "bev", workers: int = 1, force: bool = False,
              progress: bool = True) -> RasterSummary:
    root = Path(root)
    ds = Dataset(root)
    t0 = time.perf_counter()
    collect = ds.collect_entry()
    bev_store_name(output)
    params = {**cfg.params(), "collect": collect["params_hash"]}
    name = rasterize_record(output)
    manifest = prepare_stage(root, name, params, force, lambda: remove_inside(root, ds.bev_dir(output)),
                             inputs={"collect": collect["params_hash"]})
    episodes = ds.kept_episodes()
    summary = rasterize_episodes(root, cfg, episodes, output, workers, progress)
    summary.wall_time = time.perf_counter() - t0
    done = not summary.errors and all(ds.bev_episode(output, e).exists() for e in episodes)
    manifest.complete(name, counts=dict(episodes=summary.episodes, frames=summary.frames,
                                        bytes_per_frame=summary.bytes / max(summary.frames, 1)),
                      status="complete" if done else "partial")
    return summary


__all__ = ["RasterConfig", "rasterize", "rasterize_episodes", "TMP_PREFIX"]
