"""The rasterize stage (`bevkit rasterize`): every collected frame -> BEV channels, SAVi image, instance ids."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from bevkit.executor import run_tasks
from bevkit.pipeline_config import ConfigError, Key, build_dataclass, dataclass_keys
from bevkit.raster.render import EpisodeRasterizer, RasterConfig, colour_seed, episode_tables, map_raster_for
from bevkit.raster.store import open_episode, write_episode
from bevkit.stores.dataset import Dataset, rasterize_record
from bevkit.stores.manifest import prepare_stage
from bevkit.stores.names import bev_store_name, remove_inside
from bevkit.stages.base import HashOf, RunContext, Stage, StageResult


@dataclass(frozen=True)
class RasterTask:
    root: str
    bev: str  # the BEV store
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
    nbytes = write_episode(Dataset(root).bev_episode(task.bev, task.episode), raster, task.config.params())
    return dict(frames=len(raster.savi), bytes=nbytes, seconds=seconds)


def rasterize_episodes(root: Path, cfg: RasterConfig, episodes: list[str], bev: str = "bev", workers: int = 1,
                       progress: bool = True) -> StageResult:
    """Rasterise those of `episodes` that DATASET/BEV lacks; touches no manifest entry (the
    caller's stage records the work: `rasterize`, or a DAgger round's own episodes). Counts:
    episodes, skipped (done before), frames and bytes on disk of all of them."""
    root = Path(root)
    # an episode's own files are read in its task: a damaged one fails that episode, not the stage
    ds = Dataset(root)
    tasks = [RasterTask(str(root), bev, cfg, e) for e in episodes]
    todo = [t for t in tasks if not ds.bev_episode(bev, t.episode).exists()]
    errors = run_tasks(rasterize_episode, todo, len(tasks), workers, "rasterize", "episode", progress,
                       name=lambda t: t.episode)
    frames = nbytes = 0
    for e in episodes:
        p = ds.bev_episode(bev, e)
        if p.exists():
            frames += int(open_episode(p).attrs["frames"])
            nbytes += sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    counts = dict(episodes=len(tasks), skipped=len(tasks) - len(todo), frames=frames, bytes=nbytes)
    return StageResult([f"episodes {len(tasks)} ({counts['skipped']} already done), frames {frames}, "
                        f"{nbytes / max(frames, 1) / 1024:.1f} KiB/frame on disk"], errors, counts)


def rasterize(root: Path, cfg: RasterConfig, bev: str = "bev", workers: int = 1, force: bool = False,
              progress: bool = True) -> StageResult:
    """Run (or resume) the rasterize stage of BEV store DATASET/BEV."""
    root = Path(root)
    ds = Dataset(root)
    t0 = time.perf_counter()
    collect = ds.collect_entry()
    bev_store_name(bev)
    params = {**cfg.params(), "collect": collect["params_hash"]}
    name = rasterize_record(bev)
    manifest = prepare_stage(root, name, params, force, lambda: remove_inside(root, ds.bev_dir(bev)),
                             inputs={"collect": collect["params_hash"]})
    episodes = ds.kept_episodes()
    made = rasterize_episodes(root, cfg, episodes, bev, workers, progress)
    done = not made.errors and all(ds.bev_episode(bev, e).exists() for e in episodes)
    c = made.counts
    counts = dict(episodes=c["episodes"], frames=c["frames"], bytes_per_frame=c["bytes"] / max(c["frames"], 1))
    manifest.complete(name, counts=counts, status="complete" if done else "partial")
    made.lines[-1] += f", wall time {time.perf_counter() - t0:.1f} s"
    return StageResult(made.lines, made.errors, counts)


@dataclass(frozen=True)
class RasterizeConfig:
    """The rasterize stage: one BEV store made with one raster config."""
    raster: RasterConfig = field(default_factory=RasterConfig)
    bev: str = "bev"  # the BEV store DATASET/BEV, as every command's --bev

    def __post_init__(self) -> None:
        bev_store_name(self.bev)


class RasterizeStage(Stage):
    """Every collected frame -> BEV channels, SAVi image, instance ids (`bevkit rasterize`)."""
    name = "rasterize"
    repeatable = True  # one store per table: [[rasterize]] tables side by side
    config_class = RasterizeConfig
    requires = ("collect",)

    @classmethod
    def keys(cls) -> dict[str, Key]:
        return {**dataclass_keys(RasterConfig), "bev": Key(str)}  # the raster keys at the table's top

    @classmethod
    def from_values(cls, values: dict) -> "RasterizeStage":
        values = dict(values)
        bev = values.pop("bev", "bev")
        try:
            bev_store_name(bev)
        except ValueError as e:
            raise ConfigError(str(e), "bev") from None
        return cls(RasterizeConfig(build_dataclass(RasterConfig, values), bev))

    def record(self) -> str:
        return rasterize_record(self.config.bev)

    def params(self, hash_of: HashOf) -> dict:
        return {**self.config.raster.params(), "collect": hash_of("collect")}  # as rasterize() records them

    def run(self, root: Path, ctx: RunContext) -> StageResult:
        return rasterize(root, self.config.raster, bev=self.config.bev, workers=ctx.workers, force=ctx.force,
                         progress=ctx.progress)

    def outputs(self, root: Path) -> list[Path]:
        return [Dataset(root).bev_dir(self.config.bev)]

    @staticmethod
    def figures(entry: dict) -> str:
        c = entry.get("counts", {})
        bpf = c.get("bytes_per_frame")
        return f"frames {c.get('frames', '?')}, " + (f"{bpf / 1024:.1f} KiB/frame" if bpf is not None else "? KiB/frame")
