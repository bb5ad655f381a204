"""The dagger stage: DAgger rounds driven by a [train] run, each followed
by the [train] runs of the named representations trained again with the rounds so far.

    [dagger]
    policy = "attributes-cpu-reference"   # the [train] run that drives the first round
    name = "d"                            # rounds d1, d2, ...
    rounds = 2
    beta = 0.25
    representations = ["attributes"]      # retrained as attributes-cpu-reference-d1, then -d2

Round k > 1 is driven by the policy's run retrained after round k - 1 (so the policy's
representation must be retrained), or `later_policy`'s where it is named (a run that should
learn from its own states, as the slot-read attributes run does from round 2), in traffic seed
`seed + k - 1`; the run retrained after round k learns from rounds 1..k, as `bevkit train
--dagger d1 --dagger d2` does.

Each round writes its own manifest entry (`dagger:NAME`, as `bevkit dagger` does) and each run
its own (`train:RUN-NAME`); the stage's entry `dagger` records all their settings, so a
pipeline knows before any work whether they are done.

Slots and BEV runs need the rounds' scenes: a round's episodes are rasterised into each BEV
store a retrained run reads, as the [rasterize] stage did the expert's (the parameters the store
recorded), and for slots encoded by the frozen SAVi of the run's slots store, before training
(BEV runs encode their frames with their frozen VQ-VAE as they train). Those stages' entries are
left alone (their counts stay the expert data's); a stage redone upstream redoes this one."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from bevkit.backends import CLOSED_LOOP
from bevkit.pipeline_config import dataclass_keys
from bevkit.raster.store import recorded_raster_config
from bevkit.slots.extract import extract_episodes
from bevkit.stages import train as train_stage
from bevkit.stages.base import HashOf, RunContext, Stage, StageResult, vs_constant_velocity
from bevkit.stages.dagger_round import DaggerConfig, dagger, dagger_episodes
from bevkit.stages.rasterize import rasterize_episodes
from bevkit.stages.train import TrainStageConfig, train_or_keep
from bevkit.stores.dataset import DAGGER, Dataset
from bevkit.stores.manifest import Manifest, StageConflict, params_hash, prepare_stage

RECORD = DAGGER
RETRAINED = ("attributes", "slots", "bev")


@dataclass(frozen=True)
class DaggerStageConfig:
    policy: str = ""  # the [train] run (DATASET/carformer/NAME) that drives the round
    name: str = "d"  # round k is NAME + k: episodes ROUTE-NAMEk-sSS, runs RUN-NAMEk
    rounds: int = 1
    beta: float = 0.25
    seeds: int = 1
    seed: int = 0
    creep: bool = True
    representations: tuple[str, ...] = ("attributes",)  # the [train] runs retrained with the round
    later_policy: str = ""  # the [train] run whose retrained runs drive rounds 2, 3, ... (empty: policy)
    train: TrainStageConfig | None = field(default=None, compare=False)  # from [train] (link)

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {self.rounds}")
        DaggerConfig(checkpoint=self.policy, name=self.round_name(1), beta=self.beta, seeds=self.seeds, seed=self.seed)
        object.__setattr__(self, "representations", tuple(self.representations))
        for rep in self.representations:
            if rep not in RETRAINED:
                raise ValueError(f"{rep!r} runs are not retrained by a round "
                                 f"(use {', '.join(RETRAINED[:-1])} or {RETRAINED[-1]})")
        if not self.policy:
            raise ValueError("name the [train] run that drives the round (e.g. attributes-cpu-reference)")

    def round_name(self, k: int) -> str:
        return f"{self.name}{k}"

    def round(self, root: Path, k: int = 1):
        """Round k's DaggerConfig (k from 1): the policy drives the first, the policy's run
        retrained after round k - 1 each later one."""
        driver = self.policy if k == 1 else f"{self.later_policy or self.policy}-{self.round_name(k - 1)}"
        return DaggerConfig(checkpoint=str(Dataset(root).carformer_checkpoint(driver)), name=self.round_name(k),
                            beta=self.beta, seeds=self.seeds, seed=self.seed + k - 1, creep=self.creep)

    def runs(self, k: int | None = None) -> list[tuple[str, object]]:
        """(run name, TrainConfig): the [train] runs of `representations` with rounds 1..k
        added, for round k (every round's when k is None)."""
        if self.train is None:
            raise ValueError("the dagger stage needs a [train] stage before it")
        out = []
        for j in ([k] if k is not None else range(1, self.rounds + 1)):
            names = tuple(self.round_name(i) for i in range(1, j + 1))
            out += [(f"{name}-{self.round_name(j)}", replace(c, dagger=(*c.dagger, *names)))
                    for name, c in self.train.runs() if c.representation in self.representations]
        return out


def link(dagger: DaggerStageConfig, train: TrainStageConfig) -> DaggerStageConfig:
    cfg = replace(dagger, train=train)
    names = [n for n, _ in train.runs()]
    if cfg.policy not in names:
        raise ValueError(f"policy: {cfg.policy!r} is not a run of [train] ({', '.join(names)})")
    if not cfg.runs():
        raise ValueError(f"representations: [train] has no run of {list(cfg.representations)}")
    if cfg.later_policy and cfg.later_policy not in names:
        raise ValueError(f"later_policy: {cfg.later_policy!r} is not a run of [train] ({', '.join(names)})")
    later = cfg.later_policy or cfg.policy
    if cfg.rounds > 1 and dict(train.runs())[later].representation not in cfg.representations:
        raise ValueError(f"rounds: round 2 is driven by {later} retrained after round 1, so "
                         f"representations must name its representation")
    return cfg


def params(cfg: DaggerStageConfig) -> dict:
    """The round's settings, the [train] stage's parameters hash (its runs drive the round),
    the retrained runs' parameters, and the backend's closed-loop version (a round records
    it: a round driven before a change of how the learner's ego is simulated is stale)."""
    d = {k: v for k, v in asdict(cfg).items() if k != "train"}
    d["representations"] = list(cfg.representations)
    if not cfg.later_policy:  # added later: records made before it stay current
        d.pop("later_policy")
    return {**d, "train": params_hash(train_stage.params(cfg.train)),
            "runs": {name: c.params() for name, c in cfg.runs()}, "closed_loop": CLOSED_LOOP["sumo"]}


def run(root: Path, cfg: DaggerStageConfig, workers: int = 1, force: bool = False, progress: bool = True,
        changed: tuple[str, ...] | None = None, requested: bool = True,
        train_changed_only: bool = False) -> StageResult:
    """Each round, then its runs (errors: a round's per-episode errors).

    changed: with force, the parameters that changed (a pipeline's redo for them): the rounds
    and each run are then kept where their own records still match (a run added to
    `representations` leaves the rounds as they were). None: force redoes everything, except
    that a redo nobody asked for (`requested` False: an earlier stage was redone) keeps each
    round whose record still matches, as the eval stage keeps its drives. A round records the
    hash of the checkpoint that drove it, so a retrained policy drives it again; the runs are
    retrained, since what changed upstream may be an input their records do not hold, unless
    `train_changed_only` (the pipeline redid only [train], for some runs' parameters): then a
    run is kept where its record still matches, its rounds' hashes included, so a round
    driven again by a retrained policy retrains the runs that learn from it."""
    root = Path(root)
    keep = force and changed is not None
    keep_rounds = keep or (force and not requested)
    keep_runs = keep or (keep_rounds and train_changed_only)
    prepare_stage(root, RECORD, params(cfg), force, lambda: None)  # parts clear their own on force
    lines: list[str] = []
    counts: dict = {"rounds": {}, "runs": {}}
    for k in range(1, cfg.rounds + 1):
        round_cfg = cfg.round(root, k)
        try:
            summary = dagger(root, round_cfg, workers=workers, force=force and not keep_rounds, progress=progress)
        except StageConflict:
            if not keep_rounds:
                raise
            summary = dagger(root, round_cfg, workers=workers, force=True, progress=progress)
        lines += [f"round {round_cfg.name}: " + line for line in summary.lines]
        if summary.errors:
            return StageResult(lines, list(summary.errors))
        scene_lines, errors = round_scenes(root, cfg, k, workers, progress)
        lines += scene_lines
        if errors:
            return StageResult(lines, errors)  # the stage stays "running": the next run resumes
        c = summary.counts
        counts["rounds"][round_cfg.name] = {"episodes": c["episodes"], "mixed_mean_ds": c["mixed_mean_ds"],
                                            "expert_share": c["expert_share"]}
        for name, c in cfg.runs(k):
            r = train_or_keep(root, c, name, force, keep_runs, progress, log=lambda *_: None)
            l1, cv = r["val"].get("waypoint_l1"), r["constant_velocity"]["waypoint_l1"]
            counts["runs"][name] = {"val_waypoint_l1": l1, "constant_velocity_l1": cv}
            lines.append(f"{name}: val waypoint L1 {l1:.3f} m against constant velocity's {cv:.3f} m")
    Manifest.load(root).complete(RECORD, counts=counts)
    return StageResult(lines, counts=counts)


def scene_stores(cfg: DaggerStageConfig, k: int = 1) -> list[tuple[str, str | None]]:
    """(BEV store, slots store) pairs that round k's retrained runs read: slots runs' own, the
    object slots of attribute runs read off them, and BEV runs' frames (no slots store: None)."""
    pairs = set()
    for _, c in cfg.runs(k):
        if c.representation == "slots":
            pairs.add((c.bev.store, c.slots.store))
        elif c.object_slots_here:
            pairs.add((c.bev.store, c.object_slots_here))
        elif c.representation == "bev":
            pairs.add((c.bev.store, None))
    return sorted(pairs, key=lambda p: (p[0], p[1] or ""))


def round_scenes(root: Path, cfg: DaggerStageConfig, k: int = 1, workers: int = 1,
                 progress: bool = True) -> tuple[list[str], list[str]]:
    """Round k's episodes rasterised and their slots extracted, for each slots store the
    retrained runs read (slots runs, and attribute runs read off object slots); -> (summary
    lines, per-episode errors)."""
    stores = scene_stores(cfg, k)
    if not stores:
        return [], []
    name = cfg.round_name(k)
    episodes = dagger_episodes(root, name)
    lines = []
    for bev, slots in stores:
        r = rasterize_episodes(root, recorded_raster_config(root, bev), episodes, bev, workers, progress)
        if r.errors:
            return lines, r.errors
        done = f"round {name} in {bev}/: {r.counts['episodes']} episodes ({r.counts['skipped']} rasterised before)"
        if slots is not None:
            x = extract_episodes(root, Dataset(root).savi_checkpoint(slots), slots, bev, episodes, progress=progress)
            done += f", {x.frames} frames encoded into slots/{slots}/"
        lines.append(done)
    return lines, []


class DaggerStage(Stage):
    """DAgger rounds driven by a [train] run, each followed by the retrained runs."""
    name = RECORD
    config_class = DaggerStageConfig
    requires = ("train",)

    @classmethod
    def keys(cls):
        return dataclass_keys(DaggerStageConfig, exclude=("train",))  # [train] links in (bevkit.pipeline)

    def params(self, hash_of: HashOf) -> dict:
        return params(self.config)

    def run(self, root: Path, ctx: RunContext) -> StageResult:
        # only [train] ran before, redone for some runs' parameters: nothing those runs read
        # (episodes, BEV, tokenizers, slots) was made again
        train_only = len(ctx.ran_before) == 1 and ctx.ran_before[0][0] == "train" and ctx.ran_before[0][1] is not None
        return run(root, self.config, workers=ctx.workers, force=ctx.force, progress=ctx.progress,
                   changed=ctx.changed, requested=ctx.requested, train_changed_only=train_only)

    @staticmethod
    def figures(entry: dict) -> str:
        c = entry.get("counts") or {}
        parts = []
        for name, r in (c.get("rounds") or {}).items():
            if isinstance(r.get("mixed_mean_ds"), (int, float)):
                parts.append(f"round {name} of {r.get('episodes')} episodes, mixed driver DS {r['mixed_mean_ds']:.1f}")
        for name, v in (c.get("runs") or {}).items():
            if isinstance(v.get("val_waypoint_l1"), (int, float)) and v.get("constant_velocity_l1"):
                parts.append(f"{name} L1 {v['val_waypoint_l1']:.2f} m "
                             f"({vs_constant_velocity(v['val_waypoint_l1'], v['constant_velocity_l1'])} CV)")
        return ", ".join(parts) or "-"
