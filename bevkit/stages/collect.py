"""The collect stage (`bevkit collect`): expert rollouts over routes x seeds, with seed-repeat filtering.

Every (route, seed index) pair is one task. A task runs the expert; an attempt whose driving
score is below `min_ds` (or that hits a simulator error) is discarded and repeated with a new
seed, up to `max_attempts`, so the dataset keeps its size. Every attempt is recorded in the
episode index. Tasks are independent, written atomically, and skipped on resume. A task whose
every attempt hit a simulator error has failed: it writes no index entry, the command exits 1
naming the cause, and the next run retries it.
"""
from __future__ import annotations

import json
import shutil
import time
import traceback
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa

from bevkit.backends import BACKENDS, BEHAVIOUR, make_backend, worker_backend
from bevkit.backends.base import MapGeometry, RouteSpec
from bevkit.episode import run_episode
from bevkit.executor import run_tasks
from bevkit.pipeline_config import ConfigError, build_dataclass
from bevkit.stages.base import HashOf, RunContext, Stage, StageResult, number
from bevkit.stores import layout
from bevkit.stores.dataset import COLLECT, Dataset
from bevkit.stores.io import atomic_dir, atomic_write_json, write_parquet
from bevkit.stores.manifest import Manifest, prepare_stage

STAGE = COLLECT


@dataclass(frozen=True)
class CollectConfig:
    backend: str = "sumo"
    towns: tuple[str, ...] = ("grid",)
    routes: int = 8  # per town
    seeds: int = 1  # traffic seeds per route
    route_length: float = 400.0  # [m] wanted route length
    density: float = 8.0  # [vehicles / km of lane]
    step_length: float = 0.1  # [s] simulation step
    fps: float = 2.0  # recorded frames per second
    radius: float = 50.0  # [m] actors recorded around the ego
    min_ds: float = 50.0  # attempts below this driving score are repeated
    max_attempts: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown backend {self.backend!r}: use one of {', '.join(BACKENDS)}")
        if not self.towns:
            raise ValueError("at least one town is needed")
        for name in ("routes", "seeds", "max_attempts"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive count, got {getattr(self, name)}")
        for name in ("route_length", "step_length", "fps", "radius"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.density < 0 or not 0 <= self.min_ds <= 100:
            raise ValueError("density must be >= 0, min_ds within 0..100")
        if self.fps * self.step_length > 1:
            raise ValueError(f"fps {self.fps} is faster than the simulation step {self.step_length} s")

    def params(self) -> dict:
        d = asdict(self)
        d["towns"] = list(self.towns)
        d["sabotage_attempts"] = 0  # a key every collection recorded once: their records stay current
        if BEHAVIOUR[self.backend] > 1:
            d["backend_behaviour"] = BEHAVIOUR[self.backend]
        return d

    def backend_options(self) -> dict:
        """Every backend takes these (see bevkit.backends.base.Backend)."""
        return dict(step_length=self.step_length, radius=self.radius, density=self.density)


@dataclass(frozen=True)
class Task:
    """One (route, seed index); the route is planned where the task runs (`plan_route`)."""
    root: str
    config: CollectConfig
    town: str
    route_index: int  # within its town
    seed_index: int

    @property
    def route_id(self) -> str:
        return route_id(self.town, self.route_index)

    @property
    def episode_id(self) -> str:
        return f"{self.route_id}-s{self.seed_index:02d}"


def route_id(town: str, index: int) -> str:
    return f"{town}-r{index:03d}"


def attempt_seed(base: int, route_id: str, seed_index: int, attempt: int) -> int:
    """A seed per attempt, stable across runs and machines."""
    ss = np.random.SeedSequence([base, zlib.crc32(route_id.encode()), seed_index, attempt])
    return int(ss.generate_state(1)[0] % (2**31 - 1))


def write_map(root: Path, geometry: MapGeometry) -> None:
    """A town's static map, once per dataset (`bevkit.raster.render.map_from_tables` reads it back)."""
    lanes = pa.table({
        "lane_id": [l.id for l in geometry.lanes], "edge": [l.edge for l in geometry.lanes],
        "in_junction": [l.in_junction for l in geometry.lanes], "width": [l.width for l in geometry.lanes],
        "xs": [l.shape[:, 0].tolist() for l in geometry.lanes], "ys": [l.shape[:, 1].tolist() for l in geometry.lanes]})
    lines = pa.table({"id": pa.array([s.id for s in geometry.stop_lines], pa.string()),
                      **{k: pa.array([getattr(s, k) for s in geometry.stop_lines], pa.float64())
                         for k in ("x1", "y1", "x2", "y2")}})
    write_parquet(lines, Dataset(root).stop_lines_path(geometry.town), "map_stop_lines")
    write_parquet(lanes, Dataset(root).map_path(geometry.town), "map_lanes")  # last: its presence means done


def run_attempt(backend, spec, seed: int, fps: float, attempt: int):
    """One expert attempt at a route -> the episode (`bevkit.episode.run_episode`)."""
    return run_episode(backend, spec, seed, fps=fps)


def run_task(task: Task) -> dict:
    """All attempts of one (route, seed index); writes the kept episode and its index entry."""
    cfg, root = task.config, Path(task.root)
    backend = worker_backend(cfg.backend, **cfg.backend_options())
    route = plan_route(cfg, task.town, task.route_index, backend)
    spec = RouteSpec(**{**route, "edges": tuple(route["edges"])})
    attempts = []
    kept, first_error = None, None
    for attempt in range(cfg.max_attempts):
        seed = attempt_seed(cfg.seed, spec.route_id, task.seed_index, attempt)
        row = dict(episode_id=task.episode_id, route_id=spec.route_id, town=spec.town,
                   seed_index=task.seed_index, attempt=attempt, seed=seed, route_length=spec.length)
        t0 = time.perf_counter()
        try:
            ep = run_attempt(backend, spec, seed, cfg.fps, attempt)
        except Exception as e:  # a simulator failure costs one attempt, never the run
            row.update(status="error", reason=f"{type(e).__name__}: {e}"[:500], driving_score=0.0,
                       route_completion=0.0, infraction_score=0.0, termination="error", infractions="[]",
                       frames=0, steps=0, distance_driven=0.0, sim_time=0.0,
                       wall_time=time.perf_counter() - t0, traceback=traceback.format_exc()[-2000:])
            attempts.append(row)
            first_error = first_error or e
            continue
        r = ep.result
        good = r.driving_score >= cfg.min_ds
        row.update(status="kept" if good else "discarded",
                   reason="" if good else f"driving score {r.driving_score:.1f} < {cfg.min_ds:g} ({r.termination})",
                   driving_score=r.driving_score, route_completion=r.route_completion,
                   infraction_score=r.infraction_score, termination=r.termination,
                   infractions=json.dumps([asdict(i) for i in r.infractions]), frames=ep.frames.num_rows,
                   steps=ep.steps, distance_driven=r.distance_driven, sim_time=r.duration,
                   wall_time=time.perf_counter() - t0)
        attempts.append(row)
        if good:
            kept = ep
            break
    ep_dir = layout.episode_dir(root, task.episode_id)
    if first_error is not None and all(a["status"] == "error" for a in attempts):
        # the simulator never ran the route: not a result, a failure the next run retries (no
        # index entry), unlike an episode whose attempts all drove and scored too low
        if ep_dir.exists():
            shutil.rmtree(ep_dir)
        raise first_error
    if kept is not None:
        write_episode(ep_dir, kept, dict(route=route, attempt=attempts[-1]))
    elif ep_dir.exists():
        shutil.rmtree(ep_dir)
    atomic_write_json(layout.index_entry(root, task.episode_id), dict(attempts=attempts))
    return dict(episode_id=task.episode_id, kept=kept is not None, attempts=len(attempts),
                frames=attempts[-1]["frames"] if kept is not None else 0, route=route)


def write_episode(ep_dir: Path, ep, meta: dict) -> None:
    """One episode's tables and its episode.json (`meta` and the driving result), atomically."""
    with atomic_dir(ep_dir) as tmp:
        write_parquet(ep.frames, tmp / "frames.parquet", "frames")
        write_parquet(ep.actors, tmp / "actors.parquet", "actors")
        write_parquet(ep.lights, tmp / "lights.parquet", "lights")
        write_parquet(ep.route, tmp / "route.parquet", "route")
        atomic_write_json(tmp / "episode.json", dict(meta, result=ep.result.to_dict()))


_PLANNED: dict[tuple, dict] = {}  # this process's planned routes, for the tasks of a route's other seeds


def plan_route(cfg: CollectConfig, town: str, index: int, backend) -> dict:
    """Route `index` of `town` (RouteSpec.to_dict()), reproducible from `cfg.seed`; planned
    once per process."""
    rid = route_id(town, index)
    key = (cfg.backend, json.dumps(cfg.backend_options(), sort_keys=True), town, rid, cfg.route_length, cfg.seed)
    if key not in _PLANNED:
        seed = attempt_seed(cfg.seed, rid, 0, 0)
        _PLANNED[key] = backend.plan_route(town, rid, cfg.route_length, seed=seed).to_dict()
    return _PLANNED[key]


def collect(root: Path, cfg: CollectConfig, workers: int = 1, force: bool = False,
            progress: bool = True) -> StageResult:
    """Run (or resume) the collect stage into dataset folder `root`."""
    root = Path(root)
    t0 = time.perf_counter()
    backend = make_backend(cfg.backend, **cfg.backend_options())
    for town in cfg.towns:
        backend.check_town(town)
    if not force:
        Manifest.load(root).check(STAGE, cfg.params())  # other parameters: refused before any work
        Dataset(root).index_attempts()  # so is a damaged index entry (it would fail the run at its end)
    # before the stage is recorded: each town's map reads (and builds) its network, and a town
    # that cannot be built leaves no record of a stage that never ran
    maps = [backend.map_geometry(town) for town in cfg.towns]
    manifest = prepare_stage(root, STAGE, cfg.params(), force, lambda: layout.clear_collect(root))
    for geometry in maps:  # static geometry, once per town
        if not layout.map_path(root, geometry.town).exists():
            write_map(root, geometry)
    # each task plans its own route, in the workers: none waits for the others' planning
    tasks = [Task(str(root), cfg, town, i, j) for town in cfg.towns for i in range(cfg.routes) for j in range(cfg.seeds)]
    todo = [t for t in tasks if not layout.index_entry(root, t.episode_id).exists()]
    planned: dict[str, dict] = {}
    errors = run_tasks(run_task, todo, len(tasks), workers, "collect", "episode", progress, name=lambda t: t.episode_id,
                       on_result=lambda _task, res: planned.setdefault(res["route"]["route_id"], res["route"]))
    # the routes of tasks done before (or failed) are planned here
    routes = [planned.get(route_id(town, i)) or plan_route(cfg, town, i, backend)
              for town in cfg.towns for i in range(cfg.routes)]
    write_parquet(pa.Table.from_pylist([{k: r[k] for k in ("route_id", "town", "edges", "length")} for r in routes]),
                  layout.routes_path(root), "routes")
    counts = index_counts(layout.consolidate_index(root), len(tasks))
    done = counts["kept"] + counts["failed"] == counts["episodes"]
    manifest.complete(STAGE, counts=counts, status="complete" if done else "partial")
    # given up: every attempt drove and scored below min_ds; failed: the simulator never ran it
    c = counts
    lines = [f"episodes {c['episodes']}: kept {c['kept']}, retried {c['retried']}, given up {c['failed']}"
             + (f", failed {len(errors)}" if errors else "")
             + f" ({c['attempts']} attempts; {len(tasks) - len(todo)} already done)",
             f"frames {c['frames']}, expert mean DS {c['expert_mean_ds']:.1f}, "
             f"wall time {time.perf_counter() - t0:.1f} s"]
    return StageResult(lines, errors, counts)


def index_counts(index: pa.Table, episodes: int) -> dict:
    """The collect stage's counts from its episode index (every attempt of every episode)."""
    rows = index.to_pylist()
    by_ep: dict[str, list[dict]] = {}
    for r in rows:
        by_ep.setdefault(r["episode_id"], []).append(r)
    kept = [r for r in rows if r["status"] == "kept"]
    return dict(episodes=episodes, kept=len(kept),
                retried=sum(1 for a in by_ep.values() if len(a) > 1),
                failed=sum(1 for a in by_ep.values() if not any(r["status"] == "kept" for r in a)),
                attempts=len(rows), frames=sum(r["frames"] for r in kept),
                expert_mean_ds=float(np.mean([r["driving_score"] for r in kept])) if kept else float("nan"))


class CollectStage(Stage):
    """Expert rollouts over routes x seeds (`bevkit collect`)."""
    name = STAGE
    config_class = CollectConfig

    @classmethod
    def from_values(cls, values: dict) -> "CollectStage":
        cfg = build_dataclass(CollectConfig, values)
        backend = make_backend(cfg.backend, **cfg.backend_options())
        if "towns" not in values:  # the backend's first town
            cfg = replace(cfg, towns=(backend.towns()[0],))
        if len(set(cfg.towns)) != len(cfg.towns):
            raise ConfigError(f"a town is named twice: {list(cfg.towns)}", "towns")
        for town in cfg.towns:
            try:
                backend.check_town(town)
            except ValueError as e:
                raise ConfigError(str(e), "towns") from None
        return cls(cfg)

    def params(self, hash_of: HashOf) -> dict:
        return self.config.params()

    def run(self, root: Path, ctx: RunContext) -> StageResult:
        return collect(root, self.config, workers=ctx.workers, force=ctx.force, progress=ctx.progress)

    def outputs(self, root: Path) -> list[Path]:
        return [Dataset(root).index_dir, Dataset(root).episodes_dir]

    @staticmethod
    def figures(entry: dict) -> str:
        c = entry.get("counts", {})
        return (f"episodes {c.get('kept', '?')}/{c.get('episodes', '?')}, frames {c.get('frames', '?')}, "
                f"expert mean DS {number(c.get('expert_mean_ds'), 1)}")
