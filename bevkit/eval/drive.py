"""`bevkit eval drive`: a policy over a benchmark's routes x runs, in closed loop, scored by the
same episode loop and DrivingScorer that scored the expert during collection.

Every (route, run) pair is one task, run in a worker process (one simulator per process);
run r of a route meets the same traffic seed whatever the policy, so variants are compared
on equal terms. Results: DS / RC / IS as mean +- std over runs (each run's score is the mean
over its routes), a per-route table, infraction and failure counts per km driven.
"""
from __future__ import annotations

import dataclasses
import json
import shlex
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bevkit.agent.loop import AgentDriver
from bevkit.agent.policies import NEEDS_CHECKPOINT, POLICIES, make_policy
from bevkit.agent.pretrained import checkpoint_file, is_pretrained
from bevkit.backends import BEHAVIOUR, CLOSED_LOOP, make_backend, worker_backend
from bevkit.backends.base import Backend, RouteSpec
from bevkit.control import LATERAL, ControllerConfig
from bevkit.episode import run_episode
from bevkit.eval.benchmarks import get_benchmark, seen_seeds, seen_towns
from bevkit.eval.paper import paper_row
from bevkit.executor import make_executor
from bevkit.metrics.driving import PENALTY, SCORER_VERSION
from bevkit.progress import progress_bar
from bevkit.raster.bev import MapRaster
from bevkit.raster.instances import PALETTE_WITH_BG
from bevkit.raster.render import EpisodeRasterizer, RasterConfig, colour_seed
from bevkit.raster.store import recorded_raster_config
from bevkit.stores.checkpoint import file_hash
from bevkit.stores.dataset import COLLECT, Dataset
from bevkit.stores.manifest import Manifest
from bevkit.stores.names import plain_name
from bevkit.viz import episode_video, frame_tile

FAILURES = ("blocked", "route_deviation", "timeout")


def _key(default, help: str):
    """A field with its line of help (`bevkit eval drive --list-keys` prints it)."""
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class DriveConfig:
    """The keys of `bevkit eval drive` (--set, --config); benchmark, runs and creep mean what they
    mean in a pipeline's [eval], whose drives are these configs."""
    policy: str = _key("carformer", "registered policy: carformer, expert, constant-velocity, expert-waypoints")
    checkpoint: str | None = _key(None, "CarFormer checkpoint (carformer)")
    savi: str | None = _key(None, "SAVi checkpoint of slots policies [default: the slots store's]")
    benchmark: str = _key("sumo-longest6", "named benchmark: sumo-longest6, sumo-longest6-lite, sumo-smoke, "
                                           "highway-4, highway-4-lite")
    runs: int = _key(3, "repetitions of every route, each with its own traffic seed")
    creep: bool = _key(True, "creep: the forced crawl after 12.5 s standing")
    lateral: str = _key("pid", "how the controller steers to its aim point: pid or pursuit (pure pursuit)")
    video: bool = _key(False, "an MP4 of every rollout into DATASET/results/videos/")
    device: str = _key("cpu", "torch device of the models")
    mode: str = _key("gru", "carformer action head: gru waypoints or lm (greedy decoding of the tokens)")
    min_speed: float = _key(5.0, "constant-velocity: speed floor [m/s] (the ego starts at rest)")
    name: str | None = _key(None, "variant name in the results [default: from policy, checkpoint, creep]")
    # torch threads per episode process: the agent runs batch-1 inference, where thread hand-off
    # costs more than it gains (measured here: 7 ms per step on 1 thread, 176 ms on 2 under load)
    threads: int = _key(1, "torch threads per episode process")

    def __post_init__(self) -> None:
        if self.runs < 1 or self.threads < 1:
            raise ValueError(f"runs and threads must be >= 1, got {self.runs}, {self.threads}")
        if self.mode not in ("gru", "lm"):
            raise ValueError(f"unknown mode {self.mode!r}: use gru or lm")
        if self.name is not None:
            plain_name(self.name, "variant name")
        if self.lateral not in LATERAL:
            raise ValueError(f"unknown lateral {self.lateral!r}: use one of {', '.join(LATERAL)}")

    def variant(self) -> str:
        if self.name:
            return self.name
        base = self.policy
        if is_pretrained(self.checkpoint):
            base += "-" + self.checkpoint.replace(":", "-")  # carformer-pretrained-NAME
        elif self.checkpoint:
            p = Path(self.checkpoint)
            base += f"-{p.parent.name}" if p.parent.name else f"-{p.stem}"
            if self.mode != "gru":
                base += f"-{self.mode}"
        if self.policy == "expert":
            return base
        return base + ("" if self.creep else "-nocreep") + ("" if self.lateral == "pid" else f"-{self.lateral}")

    def policy_options(self, root: Path) -> dict:
        if self.policy == "carformer":
            return dict(dataset=str(root), checkpoint=self.checkpoint, savi=self.savi, device=self.device,
                        mode=self.mode)
        if self.policy == "constant-velocity":
            return dict(min_speed=self.min_speed)
        return {}


# keys with an option of their own in the command line that reproduces a result; video and
# device change no figure, every other key is written as --set
_SHOWN = {"checkpoint": "--checkpoint", "savi": "--savi", "lateral": "--lateral", "mode": "--mode",
          "threads": "--threads", "name": "--name"}


def drive_command(dataset: Path, cfg, workers: int) -> str:
    """The canonical `bevkit eval drive` line of `cfg` (printed into its report)."""
    default = type(cfg)()
    args = [str(dataset), "--policy", cfg.policy, "--benchmark", cfg.benchmark, "--runs", str(cfg.runs),
            "--workers", str(workers)]
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name in ("policy", "benchmark", "runs", "video", "device") or value == getattr(default, f.name):
            continue
        if f.name == "creep":
            args.append("--no-creep")
        elif f.name in _SHOWN:
            args += [_SHOWN[f.name], str(value)]
        else:
            args += ["--set", f"{f.name}={json.dumps(value)}"]  # JSON scalars read as TOML
    return "bevkit eval drive " + " ".join(shlex.quote(a) for a in args)


@dataclass(frozen=True)
class DriveTask:
    root: str
    config: DriveConfig
    benchmark: str
    route: dict  # RouteSpec.to_dict()
    run: int
    seed: int
    video_dir: str | None = None
    threads: int | None = None  # torch threads per episode process (None: torch's default)


# ---- worker side ---------------------------------------------------------------------------
_POLICY: tuple | None = None


def worker_policy(cfg: DriveConfig, root: Path):
    """One policy per process, reused across its episodes (a model loads once)."""
    global _POLICY
    options = cfg.policy_options(Path(root))
    key = (cfg.policy, json.dumps(options, sort_keys=True, default=str))
    if _POLICY is None or _POLICY[0] != key:
        _POLICY = None  # free the old model before loading the next
        _POLICY = (key, make_policy(cfg.policy, **options))
    return _POLICY[1]


def drive_task(task: DriveTask) -> dict:
    """One closed-loop episode; never raises for a simulator or policy failure (the row says)."""
    import cv2

    cv2.setNumThreads(1)
    bench = get_benchmark(task.benchmark)
    spec = RouteSpec(**{**task.route, "edges": tuple(task.route["edges"])})
    row = dict(route_id=spec.route_id, town=spec.town, run=task.run, seed=task.seed, route_length=spec.length)
    t0 = time.perf_counter()
    try:
        backend = worker_backend(bench.backend, **bench.backend_options())
        policy = worker_policy(task.config, Path(task.root))
        if task.threads and "torch" in sys.modules:  # only a model policy has imported torch
            sys.modules["torch"].set_num_threads(task.threads)
        driver = AgentDriver(policy, f"{spec.route_id}-run{task.run}", spec.town, creep=task.config.creep,
                             controller=ControllerConfig(lateral=task.config.lateral))
        ep = run_episode(backend, spec, task.seed, fps=bench.fps, driver=driver)
    except Exception as e:  # one failed episode must not end the evaluation
        row.update(status="error", error=f"{type(e).__name__}: {e}"[:500], traceback=traceback.format_exc()[-2000:],
                   wall_time=time.perf_counter() - t0)
        return row
    r = ep.result
    row.update(status="ok", driving_score=r.driving_score, route_completion=r.route_completion,
               infraction_score=r.infraction_score, termination=r.termination, counts=r.counts(),
               infractions=[asdict(i) for i in r.infractions], distance_driven=r.distance_driven,
               outside_route_distance=r.outside_route_distance, sim_time=r.duration, steps=ep.steps,
               frames=ep.frames.num_rows, wall_time=time.perf_counter() - t0, **driver.stats())
    if task.video_dir:
        row["video"] = str(_write_video(task, ep, backend))
    return row


def _write_video(task: DriveTask, ep, backend) -> Path:
    """The rollout's frames rasterised (offline, the same per-frame path as live) -> MP4."""
    try:
        cfg = recorded_raster_config(Path(task.root))
    except Exception:  # a dataset without a BEV store still gets a video, with the defaults
        cfg = RasterConfig(enlarge=True)
    raster = EpisodeRasterizer(cfg, MapRaster(backend.map_geometry(task.route["town"]), cfg.bev)).run(
        ep.frames, ep.actors, ep.lights, ep.route, colour_seed(cfg, f"{task.route['route_id']}-run{task.run}"))
    path = Path(task.video_dir) / f"{task.route['route_id']}-run{task.run}.mp4"
    tiles = (frame_tile(b, s, PALETTE_WITH_BG) for b, s in zip(raster.bev, raster.savi))
    return episode_video(tiles, path, fps=get_benchmark(task.benchmark).fps)


# ---- main side -----------------------------------------------------------------------------
@dataclass
class DriveResult:
    variant: str
    config: dict
    benchmark: dict
    routes: list[dict]  # planned RouteSpecs
    episodes: list[dict]  # one row per (route, run)
    summary: dict = field(default_factory=dict)
    per_route: list[dict] = field(default_factory=list)
    per_km: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    command: str = ""
    wall_time: float = 0.0
    backend_behaviour: int = 1  # bevkit.backends.BEHAVIOUR of the benchmark's backend
    closed_loop: int = 1  # bevkit.backends.CLOSED_LOOP of the benchmark's backend
    scorer: int = 1  # bevkit.metrics.driving.SCORER_VERSION that scored the episodes
    # file_hash of the checkpoint driven: the eval stage keeps a stored drive (the CLI's too)
    # only for the same file, not for one retrained at the same path
    checkpoint_sha: str | None = None
    paper: dict | None = None  # the paper's row of the same setting (bevkit.eval.paper), where it has one

    def to_dict(self) -> dict:
        return asdict(self)


def _mean_std(values: list[float]) -> dict:
    v = np.asarray(values, dtype=np.float64)
    if not len(v):
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    # sample std over runs (ddof 1) when there are several; 0 for a single run
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "n": int(len(v))}


def _score(row: dict, key: str) -> float:
    """An episode that errored counts as 0 (the leaderboard scores a crashed route so)."""
    if row["status"] != "ok":
        return 0.0 if key != "infraction_score" else 1.0
    return float(row[key])


def run_means(episodes: list[dict], key: str) -> list[float]:
    """Each run's mean of an episode score (`driving_score`, ...) over its routes, by run."""
    by_run: dict[int, list[dict]] = {}
    for e in episodes:
        by_run.setdefault(e["run"], []).append(e)
    return [float(np.mean([_score(e, key) for e in by_run[r]])) for r in sorted(by_run)]


def aggregate(episodes: list[dict], routes: list[dict], runs: int) -> tuple[dict, list[dict], dict]:
    """-> summary (DS/RC/IS mean +- std over runs), per-route rows, per-km counts."""
    keys = {"DS": "driving_score", "RC": "route_completion", "IS": "infraction_score"}
    summary = {name: _mean_std(run_means(episodes, k)) for name, k in keys.items()}
    summary["episodes"] = len(episodes)
    summary["errors"] = sum(e["status"] != "ok" for e in episodes)
    summary["runs"] = runs
    per_route = []
    for spec in routes:
        rows = sorted((e for e in episodes if e["route_id"] == spec["route_id"]), key=lambda e: e["run"])
        ok = [e for e in rows if e["status"] == "ok"]
        per_route.append({"route_id": spec["route_id"], "town": spec["town"], "length": spec["length"],
                          **{name: _mean_std([_score(e, k) for e in rows]) for name, k in keys.items()},
                          "terminations": [e.get("termination", "error") for e in rows],
                          "infractions": int(sum(sum(e["counts"].values()) for e in ok)),
                          "creeps": int(sum(e.get("creeps", 0) for e in ok))})
    ok = [e for e in episodes if e["status"] == "ok"]
    km = sum(e["distance_driven"] for e in ok) / 1000.0
    counts = {k: int(sum(e["counts"].get(k, 0) for e in ok)) for k in PENALTY}
    counts.update({f: int(sum(e["termination"] == f for e in ok)) for f in FAILURES})
    counts["outside_route_km"] = sum(e["outside_route_distance"] for e in ok) / 1000.0
    per_km = {"km_driven": km, "counts": counts,
              "per_km": {k: (v / km if km > 0 else float("nan")) for k, v in counts.items() if k != "outside_route_km"}}
    return summary, per_route, per_km


def checkpoint_sha(cfg: DriveConfig) -> str | None:
    """The hash of the checkpoint a drive loads (None for a checkpoint-free policy)."""
    return file_hash(checkpoint_file(cfg.checkpoint)) if cfg.checkpoint else None


def evaluate(root: Path, cfg: DriveConfig, workers: int = 1, progress: bool = True, command: str = "",
             log=print) -> DriveResult:
    """Run the benchmark and return the result (written by `write_results`)."""
    root = Path(root)
    bench = get_benchmark(cfg.benchmark)
    if cfg.policy not in POLICIES:
        raise ValueError(f"unknown policy {cfg.policy!r}: use one of {', '.join(POLICIES)}")
    if cfg.policy in NEEDS_CHECKPOINT and not cfg.checkpoint:
        raise ValueError(f"--policy {cfg.policy} needs --checkpoint")
    if cfg.policy not in NEEDS_CHECKPOINT and cfg.checkpoint:
        raise ValueError(f"--policy {cfg.policy} takes no checkpoint")
    t0 = time.perf_counter()
    # Build the policy once here: a checkpoint that does not fit the dataset fails now, in one
    # line, not in every worker (and with one worker the episodes run on this very policy).
    agent = worker_policy(cfg, root)
    paper = paper_row(agent, cfg.creep, cfg.mode) if cfg.policy == "carformer" else None
    sha = checkpoint_sha(cfg)  # before the drives: the file they load
    warnings = []
    collect = Manifest.load(root).stage(COLLECT)
    if collect is not None:
        seen = seen_towns(bench, list(collect["params"].get("towns", [])))
        if seen:
            warnings.append(f"benchmark towns {', '.join(seen)} were also collected in {root}: not held out")
        seen = seen_seeds(bench, cfg.runs, {int(a["seed"]) for a in Dataset(root).index_attempts()})
        if seen:
            warnings.append(f"traffic seeds of {', '.join(seen)} were also collected in {root}: not held out")
    backend = make_backend(bench.backend, **bench.backend_options())
    if cfg.policy == "expert-waypoints" and type(backend).expert_waypoints is Backend.expert_waypoints:
        # every episode would fail at its first step: say so once, before planning
        raise ValueError(f"--policy expert-waypoints forks the simulation for the expert's labels, which the "
                         f"{bench.backend} backend of {bench.name} cannot")
    specs = [s.to_dict() for s in bench.plan(backend)]
    variant = cfg.variant()
    video_dir = str(Dataset(root).drive_videos(bench.name, variant)) if cfg.video else None
    workers = min(workers, cfg.runs * len(specs))
    tasks = [DriveTask(str(root), cfg, bench.name, s, run, bench.traffic_seed(s["route_id"], run), video_dir,
                       cfg.threads)
             for run in range(cfg.runs) for s in specs]
    executor = make_executor(workers)
    bar = progress_bar(total=len(tasks), desc=f"eval drive {variant}", unit="episode", enabled=progress)
    episodes = []
    try:
        for task, res in executor.map_unordered(drive_task, tasks):
            if isinstance(res, BaseException):  # the worker process itself failed
                res = dict(route_id=task.route["route_id"], town=task.route["town"], run=task.run, seed=task.seed,
                           route_length=task.route["length"], status="error", error=f"{type(res).__name__}: {res}")
            if res["status"] != "ok":
                log(f"episode {res['route_id']} run {res['run']} failed: {res['error']}")
            episodes.append(res)
            bar.update(1)
    finally:
        executor.shutdown()
        bar.close()
    episodes.sort(key=lambda e: (e["run"], [s["route_id"] for s in specs].index(e["route_id"])))
    summary, per_route, per_km = aggregate(episodes, specs, cfg.runs)
    return DriveResult(variant=variant, config=asdict(cfg), benchmark=bench.to_dict(), routes=specs,
                       episodes=episodes, summary=summary, per_route=per_route, per_km=per_km, warnings=warnings,
                       command=command, wall_time=time.perf_counter() - t0,
                       backend_behaviour=BEHAVIOUR[bench.backend], closed_loop=CLOSED_LOOP[bench.backend],
                       scorer=SCORER_VERSION, checkpoint_sha=sha, paper=paper)
