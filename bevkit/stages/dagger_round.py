"""One DAgger round (`bevkit dagger`; the dagger stage runs several): the learner drives, the
expert labels what it sees.

A model trained on expert driving never sees the states its own mistakes lead to (a fast ego
close behind a standing queue, in this toolkit's SUMO runs: reports/cpu-reference.md). A
round lets a trained CarFormer drive the training split's routes in closed loop, with the
agent of `bevkit eval drive`, and at every recorded frame forks the simulation: SUMO's
expert drives the ego on from exactly that state for W x 0.5 s (`Backend.expert_waypoints`),
and those positions become the frame's waypoint labels in place of the episode's own
future. With probability `beta` per policy step the car follows the expert's waypoints
instead of the model's (DAgger's policy mixture, Ross et al. 2011), so a round still gets
past the first queue it would have driven into.

Episodes are written as ROUTE-NAME-sSS beside the expert's, with a `driver` entry in their
episode.json and no index entry (the collect stage's counts stay the expert's). Tokenizers,
the split and SAVi's training frames stay expert-only; `bevkit train --dagger NAME` adds a
round's episodes to the training split, so runs trained before are unchanged.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from bevkit.agent.loop import AgentDriver
from bevkit.backends import CLOSED_LOOP, worker_backend
from bevkit.backends.base import RouteSpec
from bevkit.stages.base import StageResult
from bevkit.stages.collect import CollectConfig, attempt_seed, write_episode
from bevkit.episode import N_WAYPOINTS, run_episode
from bevkit.eval.drive import DriveConfig, worker_policy
from bevkit.executor import run_tasks
from bevkit.records import to_ego_frame
from bevkit.stores import layout
from bevkit.stores.checkpoint import file_hash
from bevkit.stores.dataset import DAGGER, Dataset, dagger_record
from bevkit.stores.io import read_json, read_parquet
from bevkit.stores.manifest import prepare_stage
from bevkit.stores.names import plain_name, remove_inside
from bevkit.stores.schema import SchemaError
from bevkit.tokenize.split import load_split

STAGE = DAGGER  # also the `driver.kind` of a round's episodes
_SEED_SALT = 0xDA66E  # DAgger traffic seeds differ from the expert's seeds of the same route


def episode_name(route_id: str, name: str, seed_index: int) -> str:
    return f"{route_id}-{name}-s{seed_index:02d}"


@dataclass(frozen=True)
class DaggerConfig:
    checkpoint: str  # the CarFormer that drives
    name: str = "d1"  # the round: episodes ROUTE-NAME-sSS, `bevkit train --dagger NAME`
    beta: float = 0.25  # chance per policy step that the expert's waypoints drive instead
    seeds: int = 1  # traffic seeds per training route
    seed: int = 0
    creep: bool = True
    savi: str | None = None  # SAVi override for a slots model (its recorded one by default)

    def __post_init__(self) -> None:
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must be within 0..1, got {self.beta}")
        if self.seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds}")
        plain_name(self.name, "round name")
        if not self.name.replace("-", "").replace("_", "").isalnum() or self.name[0] == "s":
            raise ValueError(f"bad round name {self.name!r}: letters, digits, - and _, not starting with 's'")

    def drive_config(self):
        """The policy as `bevkit eval drive` builds it (bevkit.eval.drive.worker_policy)."""
        return DriveConfig(policy="carformer", checkpoint=self.checkpoint, savi=self.savi)

    def params(self, checkpoint_hash: str, collect: str) -> dict:
        d = asdict(self)
        d.pop("checkpoint")
        d.update(checkpoint_hash=checkpoint_hash, collect=collect)
        # the learner drives externally, so a change to how that is simulated makes a new round
        # (the expert's fork is SUMO's: bevkit.backends.sumo.fork)
        d["closed_loop"] = CLOSED_LOOP["sumo"]
        return d


class DaggerDriver(AgentDriver):
    """The agent's driver, with the expert's fork at every frame: its waypoints are kept as
    the frame's labels and, with probability `beta`, driven instead of the policy's."""

    def __init__(self, policy, episode: str, town: str, beta: float, seed: int, every: int, creep: bool = True):
        super().__init__(policy, episode, town, creep=creep)
        self.beta, self.every = beta, every
        self.rng = np.random.default_rng([seed, _SEED_SALT])
        self.labels: list[np.ndarray] = []  # per frame: (n <= W, 2) ego frame [m]
        self.expert_steps = 0  # policy steps driven by the expert's waypoints

    def frame(self, state, obs, progress: float) -> None:
        world = self.backend.expert_waypoints(N_WAYPOINTS, self.every)  # (n, 2) world [m]
        e = state.ego
        self.labels.append(to_ego_frame(world, e.x, e.y, e.yaw) if len(world) else world)
        super().frame(state, obs, progress)
        if len(world) >= 2 and self.rng.random() < self.beta:
            self.follow(world, e)
            self.expert_steps += 1

    def stats(self) -> dict:
        return {**super().stats(), "expert_steps": self.expert_steps}


def relabel(frames, labels: list[np.ndarray]):
    """The frames table with the expert's waypoints (past a short fork, the last one held)."""
    import pyarrow as pa

    n = frames.num_rows
    if len(labels) != n:
        raise RuntimeError(f"{len(labels)} expert labels for {n} frames")
    wp = np.zeros((n, N_WAYPOINTS, 2))
    valid = np.array([len(lab) for lab in labels], dtype=np.int32)
    for i, lab in enumerate(labels):
        if len(lab):
            wp[i, :len(lab)] = lab
            wp[i, len(lab):] = lab[-1]
    cols = {c: frames[c] for c in frames.column_names}
    for k in range(N_WAYPOINTS):
        cols[f"wp{k + 1}_x"], cols[f"wp{k + 1}_y"] = pa.array(wp[:, k, 0]), pa.array(wp[:, k, 1])
    cols["waypoints_valid"] = pa.array(valid)
    return pa.table(cols)


@dataclass(frozen=True)
class DaggerTask:
    root: str
    config: DaggerConfig
    collect: CollectConfig
    route: dict  # RouteSpec.to_dict()
    seed_index: int
    stage_hash: str

    @property
    def episode_id(self) -> str:
        return episode_name(self.route["route_id"], self.config.name, self.seed_index)


def run_dagger_task(task: DaggerTask) -> dict:
    """One learner-driven, expert-labelled episode, written with its `driver` entry."""
    import torch

    cfg, col = task.config, task.collect
    torch.set_num_threads(1)  # batch-1 inference: threads cost more than they give (eval.drive)
    spec = RouteSpec(**{**task.route, "edges": tuple(task.route["edges"])})
    seed = attempt_seed(col.seed + _SEED_SALT + cfg.seed, spec.route_id, task.seed_index, 0)
    backend = worker_backend(col.backend, **col.backend_options())
    policy = worker_policy(cfg.drive_config(), Path(task.root))
    every = max(int(round(1.0 / (col.fps * backend.dt))), 1)
    driver = DaggerDriver(policy, task.episode_id, spec.town, cfg.beta, seed, every, creep=cfg.creep)
    t0 = time.perf_counter()
    ep = run_episode(backend, spec, seed, fps=col.fps, driver=driver)
    ep.frames = relabel(ep.frames, driver.labels)
    r = ep.result
    meta = dict(route=task.route,
                driver=dict(kind=STAGE, name=cfg.name, stage_hash=task.stage_hash, seed=seed, beta=cfg.beta,
                            checkpoint=str(cfg.checkpoint), wall_time=time.perf_counter() - t0, **driver.stats()))
    write_episode(layout.episode_dir(task.root, task.episode_id), ep, meta)
    return dict(episode_id=task.episode_id, frames=ep.frames.num_rows, driving_score=r.driving_score)


def dagger_episodes(root: Path, name: str) -> list[str]:
    """The episodes of round `name` on disk."""
    return [e for e in layout.kept_episodes(root) if (d := episode_driver(root, e)) and d.get("name") == name]


def episode_driver(root: Path, episode: str) -> dict | None:
    """An episode's `driver` entry: None for the expert's own episodes."""
    return read_json(layout.episode_dir(root, episode) / "episode.json").get("driver")


def dagger(root: Path, cfg: DaggerConfig, workers: int = 1, force: bool = False, progress: bool = True) -> StageResult:
    """Run (or resume) DAgger round `cfg.name` over the training split's routes. Counts: episodes
    done, frames relabelled, the mixed driver's mean DS (not a benchmark) and the share of policy
    steps the expert's waypoints drove."""
    root = Path(root)
    t0 = time.perf_counter()
    ds = Dataset(root)
    collect = ds.collect_entry()
    if not ds.split_path.exists():
        raise SchemaError(f"{root} has no split (run `bevkit fit-tokenizers` first)")
    if not Path(cfg.checkpoint).is_file():
        raise SchemaError(f"no checkpoint at {cfg.checkpoint}")
    known = {f.name for f in fields(CollectConfig)}
    col = CollectConfig(**{k: (tuple(v) if k == "towns" else v) for k, v in collect["params"].items() if k in known})
    if col.backend != "sumo":
        raise ValueError(f"DAgger needs the sumo backend's expert fork; {root} was collected with {col.backend}")
    # the policy once here: a checkpoint that does not fit the dataset fails in one line, not per worker
    worker_policy(cfg.drive_config(), root)
    params = cfg.params(file_hash(cfg.checkpoint), collect["params_hash"])
    stage = dagger_record(cfg.name)

    def clear() -> None:
        for e in dagger_episodes(root, cfg.name):
            remove_inside(root, layout.episode_dir(root, e))
            # and what was made from it: its BEV (any store) and slots (any store)
            for made in ds.made_from(e):
                remove_inside(root, made)

    manifest = prepare_stage(root, stage, params, force, clear, inputs={"collect": collect["params_hash"]})
    stage_hash = manifest.stage(stage)["params_hash"]
    split = load_split(ds.split_path)["routes"]
    routes = [r for r in read_parquet(layout.routes_path(root), "routes").to_pylist() if split.get(r["route_id"]) == "train"]
    tasks = [DaggerTask(str(root), cfg, col, r, j, stage_hash) for r in routes for j in range(cfg.seeds)]
    todo = [t for t in tasks if not layout.episode_dir(root, t.episode_id).exists()]
    errors = run_tasks(run_dagger_task, todo, len(tasks), workers, f"dagger {cfg.name}", "episode", progress,
                       name=lambda t: t.episode_id)
    done = [t for t in tasks if layout.episode_dir(root, t.episode_id).exists()]
    scores, expert, frames = [], 0, 0
    for t in done:
        meta = read_json(layout.episode_dir(root, t.episode_id) / "episode.json")
        scores.append(meta["result"]["driving_score"])
        expert += meta["driver"]["expert_steps"]
        frames += meta["driver"]["policy_steps"]  # one policy step per recorded frame
    counts = dict(episodes=len(done), frames=frames, mixed_mean_ds=float(np.mean(scores)) if scores else float("nan"),
                  expert_share=expert / frames if frames else float("nan"))
    manifest.complete(stage, counts=counts, status="complete" if len(done) == len(tasks) else "partial")
    return StageResult([f"episodes {len(tasks)} ({len(tasks) - len(todo)} already done), {frames} frames relabelled",
                        f"mixed driver mean DS {counts['mixed_mean_ds']:.1f}, expert-driven steps "
                        f"{100 * counts['expert_share']:.0f}%, wall time {time.perf_counter() - t0:.1f} s"],
                       errors, counts)


__all__ = ["DaggerConfig", "DaggerDriver", "dagger", "dagger_episodes", "episode_driver", "relabel"]
