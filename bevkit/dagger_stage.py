"""The dagger stage as a pipeline runs it: one DAgger round driven by a [train] run, then the
[train] runs of the named representations trained again with the round's episodes.

    [dagger]
    policy = "attributes-cpu-reference"   # the [train] run that drives
    name = "d1"
    beta = 0.25
    representations = ["attributes"]      # retrained as attributes-cpu-reference-d1

The round writes its own manifest entry (`dagger:NAME`, as `bevkit dagger` does) and each run
its own (`train:RUN-NAME`); the stage's entry `dagger` records all their settings, so a
pipeline knows before any work whether they are done.

Slots runs need the round's scenes: its episodes are rasterised into the BEV store as the
[rasterize] stage did the expert's (the parameters the store recorded) and encoded by the
[slots] stage's frozen SAVi into its store, before training. Those two stages' entries are
left alone (their counts stay the expert data's); a stage redone upstream redoes this one.
BEV runs (a VQ-VAE over the frames) are not retrained here."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from bevkit.carformer.stage import TrainStageConfig

RECORD = "dagger"
RETRAINED = ("attributes", "slots")


@dataclass(frozen=True)
class DaggerStageConfig:
    policy: str = ""  # the [train] run (DATASET/carformer/NAME) that drives the round
    name: str = "d1"
    beta: float = 0.25
    seeds: int = 1
    seed: int = 0
    creep: bool = True
    representations: tuple[str, ...] = ("attributes",)  # the [train] runs retrained with the round
    train: TrainStageConfig | None = field(default=None, compare=False)  # from [train] (link)

    def __post_init__(self) -> None:
        from bevkit.dagger import DaggerConfig

        DaggerConfig(checkpoint=self.policy, name=self.name, beta=self.beta, seeds=self.seeds, seed=self.seed)
        object.__setattr__(self, "representations", tuple(self.representations))
        for rep in self.representations:
            if rep not in RETRAINED:
                raise ValueError(f"{rep!r} runs are not retrained by a round "
                                 f"(use {' or '.join(RETRAINED)})")
        if not self.policy:
            raise ValueError("name the [train] run that drives the round (e.g. attributes-cpu-reference)")

    def round(self, root: Path):
        from bevkit.dagger import DaggerConfig
        return DaggerConfig(checkpoint=str(Path(root) / "carformer" / self.policy / "best.pt"), name=self.name,
                            beta=self.beta, seeds=self.seeds, seed=self.seed, creep=self.creep)

    def runs(self) -> list[tuple[str, object]]:
        """(run name, TrainConfig): the [train] runs of `representations` with the round added."""
        if self.train is None:
            raise ValueError("the dagger stage needs a [train] stage before it")
        return [(f"{name}-{self.name}", replace(c, dagger=(*c.dagger, self.name)))
                for name, c in self.train.runs() if c.representation in self.representations]


def link(dagger: DaggerStageConfig, train: TrainStageConfig) -> DaggerStageConfig:
    cfg = replace(dagger, train=train)
    names = [n for n, _ in train.runs()]
    if cfg.policy not in names:
        raise ValueError(f"policy: {cfg.policy!r} is not a run of [train] ({', '.join(names)})")
    if not cfg.runs():
        raise ValueError(f"representations: [train] has no run of {list(cfg.representations)}")
    return cfg


def params(cfg: DaggerStageConfig) -> dict:
    """The round's settings, the [train] stage's parameters hash (its runs drive the round) and
    the retrained runs' parameters."""
    from bevkit.carformer import stage as train_stage
    from bevkit.stores.manifest import params_hash

    d = {k: v for k, v in asdict(cfg).items() if k != "train"}
    d["representations"] = list(cfg.representations)
    return {**d, "train": params_hash(train_stage.params(cfg.train)),
            "runs": {name: c.params() for name, c in cfg.runs()}}


def run(root: Path, cfg: DaggerStageConfig, workers: int = 1, force: bool = False, progress: bool = True,
        changed: tuple[str, ...] | None = None) -> tuple[list[str], list[str]]:
    """The round, then its runs; -> (summary lines, the round's per-episode errors).

    changed: with force, the parameters that changed (a pipeline's redo for them): the round
    and each run are then kept where their own records still match (a run added to
    `representations` leaves the round as it was). None: force redoes everything."""
    from bevkit.carformer.stage import train_or_keep
    from bevkit.dagger import dagger
    from bevkit.stages import prepare_stage
    from bevkit.stores.manifest import Manifest, StageConflict

    root = Path(root)
    keep = force and changed is not None
    prepare_stage(root, RECORD, params(cfg), force, lambda: None)  # parts clear their own on force
    try:
        summary = dagger(root, cfg.round(root), workers=workers, force=force and not keep, progress=progress)
    except StageConflict:
        if not keep:
            raise
        summary = dagger(root, cfg.round(root), workers=workers, force=True, progress=progress)
    lines = [f"round {cfg.name}: " + line for line in summary.lines()]
    if summary.errors:
        return lines, list(summary.errors)
    scene_lines, errors = round_scenes(root, cfg, workers, progress)
    lines += scene_lines
    if errors:
        return lines, errors  # the stage stays "running": the next run resumes
    counts = {"round": {"episodes": summary.episodes, "mixed_mean_ds": summary.learner_ds,
                        "expert_share": summary.expert_share}}
    for name, c in cfg.runs():
        r = train_or_keep(root, c, name, force, keep, progress, log=lambda *_: None)
        l1, cv = r["val"].get("waypoint_l1"), r["constant_velocity"]["waypoint_l1"]
        counts[name] = {"val_waypoint_l1": l1, "constant_velocity_l1": cv}
        lines.append(f"{name}: val waypoint L1 {l1:.3f} m against constant velocity's {cv:.3f} m")
    Manifest.load(root).complete(RECORD, counts=counts)
    return lines, []


def round_scenes(root: Path, cfg: DaggerStageConfig, workers: int = 1,
                 progress: bool = True) -> tuple[list[str], list[str]]:
    """The round's episodes rasterised and their slots extracted, for each slots store the
    retrained runs read; -> (summary lines, per-episode errors)."""
    from bevkit.agent.raster import recorded_raster_config
    from bevkit.dagger import dagger_episodes
    from bevkit.rasterize import rasterize_episodes
    from bevkit.slots.extract import extract_episodes
    from bevkit.slots.train import run_dir

    stores = sorted({(c.bev_name, c.slots_name) for _, c in cfg.runs() if c.representation == "slots"})
    if not stores:
        return [], []
    episodes = dagger_episodes(root, cfg.name)
    lines = []
    for bev, slots in stores:
        r = rasterize_episodes(root, recorded_raster_config(root, bev), episodes, bev, workers, progress)
        if r.errors:
            return lines, r.errors
        x = extract_episodes(root, run_dir(root, slots) / "checkpoint.pt", slots, bev, episodes, progress=progress)
        lines.append(f"round {cfg.name} in {bev}/ and slots/{slots}/: {r.episodes} episodes "
                     f"({r.skipped} rasterised before), {x.frames} frames encoded")
    return lines, []


def figures(entry: dict) -> str:
    c = entry.get("counts") or {}
    r = c.get("round", {})
    parts = []
    if isinstance(r.get("mixed_mean_ds"), (int, float)):
        parts.append(f"round of {r.get('episodes')} episodes, mixed driver DS {r['mixed_mean_ds']:.1f}")
    for name, v in c.items():
        if name != "round" and isinstance(v.get("val_waypoint_l1"), (int, float)) and v.get("constant_velocity_l1"):
            pct = 100 * (1 - v["val_waypoint_l1"] / v["constant_velocity_l1"])
            parts.append(f"{name} L1 {v['val_waypoint_l1']:.2f} m ({abs(pct):.0f}% "
                         f"{'below' if pct >= 0 else 'above'} CV)")
    return ", ".join(parts) or "-"
