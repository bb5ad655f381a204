"""The train stage: one CarFormer per representation, same settings,
and named variants, each its own settings over them:

    [train.variants.attributes-from-slots]   # run DATASET/carformer/attributes-from-slots
    representation = "attributes"
    object_slots = "col32"                    # any key of [train.config], over it

Each run keeps its own manifest entry (`train:REPRESENTATION-PRESET`, as `bevkit train`
writes it); the stage's entry `train` records the settings of all of them, so a pipeline can
tell before any work whether the checkpoints it would make are already there.

`[train.forecast_tune]` adds, per slots run, a forecasting model as the paper's forecasting
table has one: the run fine-tuned to forecast t + horizon with the decoded mask loss
(`bevkit.carformer.decoded`), named RUN-fHORIZON. The eval stage forecasts with it and does not
drive it (the driving model forecasts t + 4, as the paper's does)."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from bevkit.carformer.config import TrainConfig, default_name
from bevkit.carformer.train import train
from bevkit.pipeline_config import ConfigError, Key, build_dataclass, dataclass_keys
from bevkit.stages.base import HashOf, RunContext, Stage, StageResult, vs_constant_velocity
from bevkit.stores.dataset import TRAIN, Dataset
from bevkit.stores.manifest import Manifest, StageConflict, prepare_stage
from bevkit.stores.names import plain_name


@dataclass(frozen=True)
class ForecastTune:
    """The fine-tune of a slots run into a forecasting model (`bevkit train --init RUN/best.pt
    --forecast H --forecast-decoded W ...`). The MSE-trained forecast decodes to blurred masks
    that lose to Input-Copy at t + 1; scoring it in mask space from the trained run closes that
    (reports/cpu-reference.md)."""
    horizon: int = 1  # forecast t + horizon [steps of 0.5 s]
    decoded: float = 10.0  # weight of the decoded mask loss (TrainConfig.slots.forecast_decoded)
    forecast_weight: float = 1.0  # weight of the forecast's MSE beside it
    epochs: int = 5
    lr: float = 2e-4
    warmup_epochs: float = 0.5
    place_only: bool | None = None  # only each slot's place changes (slots.forecast_place_only); None: as the run's
    decoded_pixels: str | None = None  # the pixels the decoded loss scores (slots.forecast_decoded_pixels)

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.epochs < 1:
            raise ValueError("horizon and epochs must be >= 1")
        if self.decoded <= 0:
            raise ValueError(f"decoded must be > 0 (the point of the fine-tune), got {self.decoded}")

    def config(self, base: TrainConfig, init: str) -> TrainConfig:
        # the optional fields: the run's own value where the tune leaves them out
        optional = {"forecast_place_only": self.place_only, "forecast_decoded_pixels": self.decoded_pixels}
        slots = replace(base.slots, forecast_decoded=self.decoded, **{k: v for k, v in optional.items() if v is not None})
        return replace(base, forecast=self.horizon, forecast_weight=self.forecast_weight, epochs=self.epochs,
                       lr=self.lr, warmup_epochs=self.warmup_epochs, init=init, slots=slots)


@dataclass(frozen=True)
class TrainStageConfig:
    config: TrainConfig = field(default_factory=TrainConfig)
    representations: tuple[str, ...] = ()  # empty: config.representation alone
    forecast_tune: ForecastTune | None = None  # per slots run, a forecasting model fine-tuned from it
    # (run name, config): runs beside the representations' with settings of their own
    variants: tuple[tuple[str, TrainConfig], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "representations", tuple(self.representations) or (self.config.representation,))
        object.__setattr__(self, "variants", tuple((str(n), c) for n, c in self.variants))
        if len(set(self.representations)) != len(self.representations):
            raise ValueError(f"representations: one is named twice in {list(self.representations)}")
        for rep in self.representations:
            replace(self.config, representation=rep)  # validates the name
        taken = {default_name(replace(self.config, representation=rep)) for rep in self.representations}
        for name, _ in self.variants:
            plain_name(name, "variants: run name")
            if name in taken:
                raise ValueError(f"variants: {name!r} is the name of another run")
            taken.add(name)

    def runs(self) -> list[tuple[str, TrainConfig]]:
        """(run name, config) per representation, named as `bevkit train` names them, then the
        variants."""
        out = []
        for rep in self.representations:
            cfg = replace(self.config, representation=rep)
            out.append((default_name(cfg), cfg))
        return out + list(self.variants)

    def tune_runs(self, root: Path | None = None) -> list[tuple[str, TrainConfig, str]]:
        """(run name, config, base run name) of the forecasting fine-tunes. Their `init` is the
        base run's best.pt under `root` (the dataset, resolved), or relative to it without one
        (what the stage records, so the records do not depend on how the dataset is named)."""
        if self.forecast_tune is None:
            return []
        out = []
        for name, cfg in self.runs():
            if cfg.representation == "slots":
                init = Dataset(Path(root).resolve() if root is not None else "").carformer_checkpoint(name)
                out.append((f"{name}-f{self.forecast_tune.horizon}", self.forecast_tune.config(cfg, str(init)), name))
        return out


def build(values: dict) -> TrainStageConfig:
    """From a pipeline table: `config` is applied over its preset's sizes, as `bevkit train --preset` does."""
    values = dict(values)
    config = dict(values.pop("config", {}))
    if "forecast_tune" in values:
        try:
            values["forecast_tune"] = build_dataclass(ForecastTune, values["forecast_tune"])
        except ConfigError as e:
            raise ConfigError(str(e), f"forecast_tune.{e.key}" if e.key else "forecast_tune") from None
    variants = []
    for name, over in (values.pop("variants", None) or {}).items():
        over = dict(over)
        if "representation" not in over and "representation" not in config:
            raise ConfigError("name its representation (representation = \"attributes\", ...)", f"variants.{name}")
        try:
            variants.append((name, TrainConfig.from_values(merged(config, over))))
        except ValueError as e:
            raise ConfigError(str(e), f"variants.{name}") from None
    return TrainStageConfig(config=TrainConfig.from_values(config), variants=tuple(variants), **values)


def merged(base: dict, over: dict) -> dict:
    """`over` applied on `base`, nested tables key by key (a variant's [slots] keeps the
    [train.config.slots] keys it does not name)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


RECORD = TRAIN


def params(cfg: TrainStageConfig) -> dict:
    return {name: c.params() for name, c in cfg.runs()} | {name: c.params() for name, c, _ in cfg.tune_runs()}


def run(root: Path, cfg: TrainStageConfig, force: bool = False, progress: bool = True, log=print,
        changed: tuple[str, ...] | None = None) -> StageResult:
    """Train (or resume) every run.

    changed: with force, the runs whose parameters changed (a pipeline's redo for changed
    parameters). Any other run is kept if its own record still matches (its tokenizers and
    model included), and redone otherwise. None: force redoes every run."""
    root = Path(root)
    prepare_stage(root, RECORD, params(cfg), force, lambda: None)  # each run clears its own folder on force
    lines, counts = [], {}
    tunes = {name: c for name, c, _ in cfg.tune_runs(root)}
    for name, c in cfg.runs() + list(tunes.items()):
        redo = force and (changed is None or name in changed)
        # a fine-tune records its starting checkpoint's hash: tried as it stands, it is redone
        # when the run it starts from was retrained since (this call or an interrupted one)
        keep = not redo and (force or name in tunes)
        r = train_or_keep(root, c, name, force, keep, progress, log)
        l1, cv = r["val"].get("waypoint_l1"), r["constant_velocity"]["waypoint_l1"]
        counts[name] = {"val_waypoint_l1": l1, "constant_velocity_l1": cv, "parameters": r["trainable_parameters"],
                        "best_epoch": r["best_epoch"]}
        lines.append(f"{name}: {r['trainable_parameters']:,} parameters, best epoch {r['best_epoch']}/{r['epochs']}, "
                     f"val waypoint L1 {l1:.3f} m, {vs_constant_velocity(l1, cv)} constant velocity's {cv:.3f} m")
    Manifest.load(root).complete(RECORD, counts=counts)
    return StageResult(lines, counts=counts)


def train_or_keep(root: Path, c, name: str, force: bool, keep: bool, progress: bool = True, log=print) -> dict:
    """train(), except that with `keep` a finished run whose own record still matches only
    reloads its best checkpoint (a pipeline's redo for parameters of other runs)."""
    if keep:
        try:
            return train(root, c, name=name, force=False, progress=progress, log=log)
        except StageConflict:  # its own parameters moved after all (say, refitted tokenizers)
            pass
    return train(root, c, name=name, force=force or keep, progress=progress, log=log)


class TrainStage(Stage):
    """One CarFormer per representation, the named variants and the forecasting fine-tunes."""
    name = RECORD
    config_class = TrainStageConfig
    requires = ("tokenize",)
    unit = "run"

    @classmethod
    def keys(cls) -> dict[str, Key]:
        return {"config": Key(TrainConfig, dataclass_keys(TrainConfig)), "representations": Key("list[str]"),
                "forecast_tune": Key(ForecastTune, dataclass_keys(ForecastTune)),
                "variants": Key("tables", dataclass_keys(TrainConfig))}

    @classmethod
    def from_values(cls, values: dict) -> "TrainStage":
        return cls(build(values))

    def params(self, hash_of: HashOf) -> dict:
        return params(self.config)

    def run(self, root: Path, ctx: RunContext) -> StageResult:
        return run(root, self.config, force=ctx.force, progress=ctx.progress, log=ctx.log, changed=ctx.changed)

    def outputs(self, root: Path) -> list[Path]:
        names = [name for name, _ in self.config.runs()] + [name for name, _, _ in self.config.tune_runs()]
        return [Dataset(root).carformer_checkpoint(name) for name in names]

    @staticmethod
    def figures(entry: dict) -> str:
        parts = []
        for name, c in (entry.get("counts") or {}).items():
            l1, cv = c.get("val_waypoint_l1"), c.get("constant_velocity_l1")
            if isinstance(l1, (int, float)) and isinstance(cv, (int, float)) and cv:
                parts.append(f"{name} L1 {l1:.2f} m ({vs_constant_velocity(l1, cv)} CV)")
        return ", ".join(parts) or "-"
