"""The stages a pipeline can name: one `StageSpec` per stage (its keys, how its config is built,
the parameters it records, how it runs, its key figures), each a thin adapter over the stage's
own Python API. Adding a stage = one entry in `STAGES` and its name in `ORDER`."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from bevkit import dagger_stage
from bevkit.backends import make_backend
from bevkit.carformer import stage as train_stage
from bevkit.carformer.config import TrainConfig
from bevkit.carformer.stage import ForecastTune
from bevkit.collect import CollectConfig, collect
from bevkit.eval import stage as eval_stage
from bevkit.fit_tokenizers import fit
from bevkit.pipeline_config import ConfigError, Key, build_dataclass, dataclass_keys
from bevkit.raster.render import RasterConfig
from bevkit.rasterize import rasterize
from bevkit.slots import stage as slots_stage
from bevkit.stores.dataset import Dataset, rasterize_record
from bevkit.stores.names import bev_store_name
from bevkit.tokenize.kmeans import DEFAULT_BINS, describe
from bevkit.tokenize.split import parse_fractions

# The canonical order; stages not in STAGES yet give "not available yet" when a pipeline names them.
ORDER: tuple[str, ...] = ("collect", "rasterize", "tokenize", "slots", "train", "dagger", "eval")


@dataclass
class StageRun:
    """What a stage's run function returns: lines to print, and per-item errors (any error
    means the stage failed; what succeeded stays on disk and resumes next time)."""
    lines: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class RunContext:
    workers: int = 1
    force: bool = False  # discard what the dataset holds of this stage first
    progress: bool = True
    changed: tuple[str, ...] | None = None  # with force for changed parameters: the keys that changed
    requested: bool = False  # with force: the user asked for it (--force STAGE), not the stages before
    # the stages this run of the pipeline ran before this one: (name, the parameters it was
    # redone for, None where it ran for any other reason)
    ran_before: tuple[tuple[str, tuple[str, ...] | None], ...] = ()


@dataclass(frozen=True)
class StageSpec:
    """One stage a pipeline can name.

    keys      the allowed keys of its table, with types (`dataclass_keys(Config)` for a
              config dataclass).
    build     typed values (only the keys the file gives) -> the stage's config object;
              raises ValueError / ConfigError for bad values (use `build_dataclass`).
    params    (config, hash_of) -> the parameters the stage records in the manifest, exactly
              as its own function computes them; `hash_of(stage)` is the params hash another
              stage of the pipeline will have (for parameters that name their inputs).
    record    config -> the stage's name in the manifest (e.g. "rasterize:bev").
    run       (dataset root, config, RunContext) -> StageRun; does or resumes the work and
              leaves the manifest entry "complete" when everything is done.
    figures   manifest entry (params, counts, ...) -> the key figures for the final table.
    requires  stages whose outputs it reads; they must come before it in the pipeline.
    outputs   (dataset root, config) -> what a complete stage leaves in the dataset; one that
              is gone (deleted by hand) makes the stage, and so the stages after it, run again.
    """
    keys: dict[str, Key]
    build: Callable[[dict], Any]
    params: Callable[[Any, Callable[[str], str]], dict]
    record: Callable[[Any], str]
    run: Callable[[Path, Any, RunContext], StageRun]
    figures: Callable[[dict], str]
    requires: tuple[str, ...] = ()
    outputs: Callable[[Path, Any], list[Path]] = lambda root, cfg: []


# collect ---------------------------------------------------------------------------------

def _collect_keys() -> dict[str, Key]:
    return dataclass_keys(CollectConfig)


def _collect_build(values: dict) -> Any:
    cfg = build_dataclass(CollectConfig, values)
    backend = make_backend(cfg.backend, **cfg.backend_options())
    if "towns" not in values:  # the backend's first town, as `bevkit collect` does
        cfg = dataclasses.replace(cfg, towns=(backend.towns()[0],))
    if len(set(cfg.towns)) != len(cfg.towns):
        raise ConfigError(f"a town is named twice: {list(cfg.towns)}", "towns")
    for town in cfg.towns:
        try:
            backend.check_town(town)
        except ValueError as e:
            raise ConfigError(str(e), "towns") from None
    return cfg


def _collect_run(root: Path, cfg: Any, ctx: RunContext) -> StageRun:
    s = collect(root, cfg, workers=ctx.workers, force=ctx.force, progress=ctx.progress)
    return StageRun(s.lines(), s.errors)


def _collect_figures(entry: dict) -> str:
    c = entry.get("counts", {})
    ds = c.get("expert_mean_ds")
    ds_text = f"{ds:.1f}" if isinstance(ds, (int, float)) and ds == ds else "-"
    return (f"episodes {c.get('kept', '?')}/{c.get('episodes', '?')}, frames {c.get('frames', '?')}, "
            f"expert mean DS {ds_text}")


# rasterize -------------------------------------------------------------------------------

@dataclass(frozen=True)
class RasterizeStage:
    raster: Any  # RasterConfig
    bev: str = "bev"  # the BEV store DATASET/BEV, as every command's --bev


def _rasterize_keys() -> dict[str, Key]:
    return {**dataclass_keys(RasterConfig), "bev": Key(str)}


def _rasterize_build(values: dict) -> RasterizeStage:
    values = dict(values)
    bev = values.pop("bev", "bev")
    try:
        bev_store_name(bev)
    except ValueError as e:
        raise ConfigError(str(e), "bev") from None
    return RasterizeStage(build_dataclass(RasterConfig, values), bev)


def _rasterize_params(cfg: RasterizeStage, hash_of: Callable[[str], str]) -> dict:
    return {**cfg.raster.params(), "collect": hash_of("collect")}  # as bevkit.rasterize.rasterize


def _rasterize_record(cfg: RasterizeStage) -> str:
    return rasterize_record(cfg.bev)


def _rasterize_run(root: Path, cfg: RasterizeStage, ctx: RunContext) -> StageRun:
    s = rasterize(root, cfg.raster, output=cfg.bev, workers=ctx.workers, force=ctx.force, progress=ctx.progress)
    return StageRun(s.lines(), s.errors)


def _rasterize_figures(entry: dict) -> str:
    c = entry.get("counts", {})
    bpf = c.get("bytes_per_frame")
    return f"frames {c.get('frames', '?')}, " + (f"{bpf / 1024:.1f} KiB/frame" if bpf is not None else "? KiB/frame")


# tokenize --------------------------------------------------------------------------------

@dataclass(frozen=True)
class TokenizeConfig:
    """The split by route and the k-means tokenizers (as `bevkit fit-tokenizers`)."""
    speed_bins: int = 14
    waypoint_bins: int = 24  # per axis
    target_bins: int = 16  # per axis
    split: str = "94/3/3"  # train/val/test shares, by route
    split_seed: int = 0
    seed: int = 0  # k-means

    def __post_init__(self) -> None:
        for name in ("speed_bins", "waypoint_bins", "target_bins"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive count, got {getattr(self, name)}")
        self.fractions()

    def fractions(self) -> tuple[float, float, float]:
        return parse_fractions(self.split)

    def bins(self) -> dict[str, int]:
        return {**DEFAULT_BINS, "speed": self.speed_bins, "waypoints": self.waypoint_bins,
                "target_point": self.target_bins}


def _tokenize_params(cfg: TokenizeConfig, hash_of: Callable[[str], str]) -> dict:
    # as bevkit.fit_tokenizers.fit
    return {"bins": cfg.bins(), "split": list(cfg.fractions()), "split_seed": cfg.split_seed, "seed": cfg.seed,
            "collect": hash_of("collect")}


def _tokenize_run(root: Path, cfg: TokenizeConfig, ctx: RunContext) -> StageRun:
    ts = fit(root, cfg.bins(), split=cfg.fractions(), split_seed=cfg.split_seed, seed=cfg.seed, force=ctx.force)
    f = ts.fitted_on
    return StageRun([f"fitted on the {f['split']} split: {f['episodes']} episodes, {f['frames']} frames",
                     *("  " + line for line in describe(ts))])


def _tokenize_figures(entry: dict) -> str:
    c, b = entry.get("counts", {}), entry.get("params", {}).get("bins", {})
    return (f"train frames {c.get('train_frames', '?')}, bins speed {b.get('speed', '?')} / "
            f"waypoints {b.get('waypoints', '?')} / target {b.get('target_point', '?')}")


# slots ------------------------------------------------------------------------------------

def _slots_keys() -> dict[str, Key]:
    return dataclass_keys(slots_stage.SlotsStageConfig)


def _slots_run(root: Path, cfg: Any, ctx: RunContext) -> StageRun:
    return StageRun(slots_stage.run(root, cfg, force=ctx.force, progress=ctx.progress, log=lambda *_: None))


def _slots_figures(entry: dict) -> str:
    c = entry.get("counts", {})
    f = lambda k: f"{c[k]:.3f}" if isinstance(c.get(k), (int, float)) else "-"  # noqa: E731
    return f"SAVi {c.get('eval_split', '?')} FG-ARI {f('fg_ari')}, mIoU {f('miou')}, {c.get('parameters', '?')} params"


# train ------------------------------------------------------------------------------------

def _train_keys() -> dict[str, Key]:
    return {"config": Key(TrainConfig, dataclass_keys(TrainConfig)), "representations": Key("list[str]"),
            "forecast_tune": Key(ForecastTune, dataclass_keys(ForecastTune)),
            "variants": Key("tables", dataclass_keys(TrainConfig))}


def _train_run(root: Path, cfg: Any, ctx: RunContext) -> StageRun:
    lines, _ = train_stage.run(root, cfg, force=ctx.force, progress=ctx.progress, log=lambda *_: None,
                            changed=ctx.changed)
    return StageRun(lines)


# dagger -----------------------------------------------------------------------------------

def _dagger_keys() -> dict[str, Key]:
    return dataclass_keys(dagger_stage.DaggerStageConfig, exclude=("train",))


def _dagger_run(root: Path, cfg: Any, ctx: RunContext) -> StageRun:
    return StageRun(*dagger_stage.run(root, cfg, workers=ctx.workers, force=ctx.force, progress=ctx.progress,
                                   changed=ctx.changed, requested=ctx.requested,
                                   train_changed_only=_train_changed_only(ctx)))


def _train_changed_only(ctx: RunContext) -> bool:
    """Only [train] ran before, redone for some runs' parameters: nothing those runs read
    (episodes, BEV, tokenizers, slots) was made again."""
    return len(ctx.ran_before) == 1 and ctx.ran_before[0][0] == "train" and ctx.ran_before[0][1] is not None


# eval -------------------------------------------------------------------------------------

def _eval_keys() -> dict[str, Key]:
    return dataclass_keys(eval_stage.EvalStageConfig)


def _eval_run(root: Path, cfg: Any, ctx: RunContext) -> StageRun:
    # a drive result records what it depends on (its policy's config, the checkpoint's hash),
    # so a redo because earlier stages changed keeps those that still match: the baselines and
    # every model that was not retrained. --force eval drives everything again.
    lines, _ = eval_stage.run(root, cfg, list(cfg.checkpoints), workers=ctx.workers, force=ctx.force,
                           progress=ctx.progress, redrive=ctx.requested)
    return StageRun(lines)


def link(stages: list) -> None:
    """Cross-stage defaults: [dagger] retrains runs of [train]; [eval] drives every run the
    [train] and [dagger] stages make, and forecasts with [train]'s forecasting fine-tunes,
    unless it names its own. ValueError on a mismatch."""
    by_name = {s.name: s for s in stages}
    if "dagger" in by_name:
        if "train" not in by_name:
            raise ValueError("[dagger] needs [train] before it")
        try:
            by_name["dagger"].config = dagger_stage.link(by_name["dagger"].config, by_name["train"].config)
        except ValueError as e:
            raise ValueError(f"[dagger] {e}") from None
    if "eval" in by_name and "train" in by_name:
        runs = tuple(name for name, _ in by_name["train"].config.runs())
        if "dagger" in by_name:
            runs += tuple(name for name, _ in by_name["dagger"].config.runs())
        tunes = tuple(name for name, _, _ in by_name["train"].config.tune_runs())
        cfg = by_name["eval"].config
        if not cfg.checkpoints:
            by_name["eval"].config = dataclasses.replace(cfg, checkpoints=runs, forecast_checkpoints=tunes)
        for key, known in (("checkpoints", runs), ("forecast_checkpoints", tunes)):
            unknown = [n for n in getattr(by_name["eval"].config, key) if n not in known]
            if unknown:
                raise ValueError(f"[eval] {key}: {', '.join(unknown)} not among the runs this pipeline makes "
                                 f"({', '.join(known) or 'none'})")


def _train_outputs(root: Path, cfg: Any) -> list[Path]:
    names = [name for name, _ in cfg.runs()] + [name for name, _, _ in cfg.tune_runs()]
    return [Dataset(root).carformer_checkpoint(name) for name in names]


STAGES: dict[str, StageSpec] = {
    "collect": StageSpec(
        keys=_collect_keys(), build=_collect_build, params=lambda cfg, hash_of: cfg.params(),
        record=lambda cfg: "collect", run=_collect_run, figures=_collect_figures,
        outputs=lambda root, cfg: [Dataset(root).index_dir, Dataset(root).episodes_dir]),
    "rasterize": StageSpec(
        keys=_rasterize_keys(), build=_rasterize_build, params=_rasterize_params, record=_rasterize_record,
        run=_rasterize_run, figures=_rasterize_figures, requires=("collect",),
        outputs=lambda root, cfg: [Dataset(root).bev_dir(cfg.bev)]),
    "tokenize": StageSpec(
        keys=dataclass_keys(TokenizeConfig), build=lambda v: build_dataclass(TokenizeConfig, v),
        params=_tokenize_params, record=lambda cfg: "tokenize", run=_tokenize_run, figures=_tokenize_figures,
        requires=("collect",), outputs=lambda root, cfg: [Dataset(root).split_path, Dataset(root).tokenizers_path]),
    "slots": StageSpec(
        keys=_slots_keys(), build=lambda v: build_dataclass(slots_stage.SlotsStageConfig, v),
        params=lambda cfg, hash_of: slots_stage.params(cfg), record=lambda cfg: slots_stage.record(cfg),
        run=_slots_run, figures=_slots_figures, requires=("rasterize", "tokenize"),
        outputs=lambda root, cfg: [Dataset(root).savi_checkpoint(cfg.name), Dataset(root).slots_dir(cfg.name)]),
    "train": StageSpec(
        keys=_train_keys(), build=lambda v: train_stage.build(v), params=lambda cfg, hash_of: train_stage.params(cfg),
        record=lambda cfg: train_stage.RECORD, run=_train_run, figures=lambda e: train_stage.figures(e),
        requires=("tokenize",), outputs=_train_outputs),
    "dagger": StageSpec(
        keys=_dagger_keys(), build=lambda v: build_dataclass(dagger_stage.DaggerStageConfig, v),
        params=lambda cfg, hash_of: dagger_stage.params(cfg), record=lambda cfg: dagger_stage.RECORD,
        run=_dagger_run, figures=lambda e: dagger_stage.figures(e), requires=("train",)),
    "eval": StageSpec(
        keys=_eval_keys(), build=lambda v: build_dataclass(eval_stage.EvalStageConfig, v),
        params=lambda cfg, hash_of: eval_stage.params(cfg, list(cfg.checkpoints)), record=lambda cfg: eval_stage.RECORD,
        run=_eval_run, figures=lambda e: eval_stage.figures(e), requires=("tokenize",)),
}
