"""Declarative pipelines: a TOML file names the stages in order with their parameters;
`bevkit run` validates it up front, then runs each stage, skipping what the dataset's
manifest shows as done with the same parameters and inputs.

    name = "quickstart"
    dataset = "data/quickstart"      # relative to the current directory
    workers = 2
    [collect]
    towns = ["grid"]
    routes = 4
    [rasterize]
    enlarge = true
    [tokenize]
    split = "94/3/3"

Adding a stage = one `StageSpec` entry in `STAGES` (see its docstring) and its name in
`ORDER`. A stage is skipped when the manifest records it with the parameters hash the
pipeline expects, status "complete", and the pipeline token of the stage before it (a hash
of that stage's parameters and run stamps, chained back to the first stage) unchanged; a
stage that runs again from scratch forces every later stage too.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import time
import traceback
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from bevkit.stores.manifest import Manifest, params_hash

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    try:
        import tomli as tomllib  # type: ignore[no-redef]
    except ModuleNotFoundError:
        tomllib = None  # type: ignore[assignment]

# The canonical order; stages not in STAGES yet give "not available yet" when a pipeline names them.
ORDER: tuple[str, ...] = ("collect", "rasterize", "tokenize", "slots", "train", "eval")
TOP_KEYS = {"name": str, "dataset": str, "workers": int, "description": str}


class PipelineError(ValueError):
    """The pipeline file (or how it is run) is wrong; one line, nothing was written."""


class ConfigError(ValueError):
    """A bad value in one stage table; `key` names the key when it is known."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


# ---------------------------------------------------------------------------- keys and types

@dataclass(frozen=True)
class Key:
    """One allowed key of a stage table. `type`: bool, int, float, str, "list[str]", or a
    dataclass (a nested table whose keys are `keys`)."""
    type: Any
    keys: dict[str, "Key"] | None = None


_TYPE_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
               "list[str]": "a list of strings"}


def _type_word(t: Any) -> str:
    return _TYPE_WORDS.get(t, "a table")


def _value_word(v: Any) -> str:
    kinds = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
             dict: "a table"}
    return f"{kinds.get(type(v), type(v).__name__)} ({v!r})" if not isinstance(v, dict) else "a table"


def dataclass_keys(cls: type, exclude: tuple[str, ...] = ()) -> dict[str, Key]:
    """The keys of a config dataclass, typed from its annotations (nested dataclasses become
    nested tables)."""
    hints = typing.get_type_hints(cls)
    keys: dict[str, Key] = {}
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        t = hints[f.name]
        args = typing.get_args(t)
        if len(args) == 2 and type(None) in args:  # `int | None`: the key may be left out, not set to none
            t = next(a for a in args if a is not type(None))
        if dataclasses.is_dataclass(t):
            keys[f.name] = Key(t, dataclass_keys(t))
        elif t in (bool, int, float, str):
            keys[f.name] = Key(t)
        elif typing.get_origin(t) in (tuple, list) and typing.get_args(t)[:1] == (str,):
            keys[f.name] = Key("list[str]")
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no TOML type for {t!r}")
    return keys


def coerce(table: dict, keys: dict[str, Key], where: str) -> dict:
    """Check names and types of a TOML table; returns the values in their Python types
    (nested tables as dicts, lists of strings as tuples). ConfigError names the key."""
    out: dict[str, Any] = {}
    for name, value in table.items():
        key = keys.get(name)
        path = f"{where}{name}"
        if key is None:
            raise ConfigError(f"unknown key (allowed: {', '.join(keys)})", path)
        t = key.type
        if t is bool:
            ok = isinstance(value, bool)
        elif t is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif t is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            value = float(value) if ok else value
        elif t is str:
            ok = isinstance(value, str)
        elif t == "list[str]":
            ok = isinstance(value, list) and all(isinstance(v, str) for v in value)
            value = tuple(value) if ok else value
        else:
            ok = isinstance(value, dict)
            if ok:
                value = coerce(value, key.keys or {}, f"{path}.")
        if not ok:
            raise ConfigError(f"expected {_type_word(t)}, got {_value_word(value)}", path)
        out[name] = value
    return out


def build_dataclass(cls: type, values: dict) -> Any:
    """cls(**values), nested tables built into their dataclasses. A ValueError from a
    __post_init__ becomes a ConfigError naming the key that alone causes it, if one does."""
    hints = typing.get_type_hints(cls)

    def make(vals: dict) -> Any:
        kw = {}
        for k, v in vals.items():
            if isinstance(v, dict):
                try:
                    v = build_dataclass(hints[k], v)
                except ConfigError as e:
                    raise ConfigError(str(e), f"{k}.{e.key}" if e.key else k) from None
            kw[k] = v
        return cls(**kw)

    try:
        return make(values)
    except ConfigError:
        raise
    except ValueError as e:
        for k in values:
            try:
                make({k: values[k]})
            except ValueError as alone:
                msg = str(alone)
                raise ConfigError(msg[len(k) + 1:] if msg.startswith(k + " ") else msg, k) from None
        raise ConfigError(str(e)) from None


# ---------------------------------------------------------------------------- the registry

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
    """
    keys: dict[str, Key]
    build: Callable[[dict], Any]
    params: Callable[[Any, Callable[[str], str]], dict]
    record: Callable[[Any], str]
    run: Callable[[Path, Any, RunContext], StageRun]
    figures: Callable[[dict], str]
    requires: tuple[str, ...] = ()


# collect ---------------------------------------------------------------------------------

def _collect_keys() -> dict[str, Key]:
    from bevkit.collect import CollectConfig
    return dataclass_keys(CollectConfig, exclude=("sabotage_attempts",))


def _collect_build(values: dict) -> Any:
    from bevkit.backends import make_backend
    from bevkit.collect import CollectConfig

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
    from bevkit.collect import collect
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
    output: str = "bev"


def _rasterize_keys() -> dict[str, Key]:
    from bevkit.raster.render import RasterConfig
    return {**dataclass_keys(RasterConfig), "output": Key(str)}


def _rasterize_build(values: dict) -> RasterizeStage:
    from bevkit.raster.render import RasterConfig

    values = dict(values)
    output = values.pop("output", "bev")
    if not output or "/" in output or output.startswith(".") or output in ("episodes", "index", "maps"):
        raise ConfigError(f"bad store name {output!r}", "output")
    return RasterizeStage(build_dataclass(RasterConfig, values), output)


def _rasterize_params(cfg: RasterizeStage, hash_of: Callable[[str], str]) -> dict:
    return {**cfg.raster.params(), "collect": hash_of("collect")}  # as bevkit.rasterize.rasterize


def _rasterize_record(cfg: RasterizeStage) -> str:
    return f"rasterize:{cfg.output}"  # bevkit.rasterize.stage_name


def _rasterize_run(root: Path, cfg: RasterizeStage, ctx: RunContext) -> StageRun:
    from bevkit.rasterize import rasterize
    s = rasterize(root, cfg.raster, output=cfg.output, workers=ctx.workers, force=ctx.force, progress=ctx.progress)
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
        from bevkit.tokenize.split import parse_fractions
        return parse_fractions(self.split)

    def bins(self) -> dict[str, int]:
        from bevkit.tokenize.kmeans import DEFAULT_BINS
        return {**DEFAULT_BINS, "speed": self.speed_bins, "waypoints": self.waypoint_bins,
                "target_point": self.target_bins}


def _tokenize_params(cfg: TokenizeConfig, hash_of: Callable[[str], str]) -> dict:
    # as bevkit.fit_tokenizers.fit
    return {"bins": cfg.bins(), "split": list(cfg.fractions()), "split_seed": cfg.split_seed, "seed": cfg.seed,
            "collect": hash_of("collect")}


def _tokenize_run(root: Path, cfg: TokenizeConfig, ctx: RunContext) -> StageRun:
    from bevkit.fit_tokenizers import fit
    from bevkit.tokenize.kmeans import describe

    ts = fit(root, cfg.bins(), split=cfg.fractions(), split_seed=cfg.split_seed, seed=cfg.seed, force=ctx.force)
    f = ts.fitted_on
    return StageRun([f"fitted on the {f['split']} split: {f['episodes']} episodes, {f['frames']} frames",
                     *("  " + line for line in describe(ts))])


def _tokenize_figures(entry: dict) -> str:
    c, b = entry.get("counts", {}), entry.get("params", {}).get("bins", {})
    return (f"train frames {c.get('train_frames', '?')}, bins speed {b.get('speed', '?')} / "
            f"waypoints {b.get('waypoints', '?')} / target {b.get('target_point', '?')}")


# slots ------------------------------------------------------------------------------------

def _slots():
    from bevkit.slots import stage
    return stage


def _slots_config_cls() -> type:
    return _slots().SlotsStageConfig


def _slots_keys() -> dict[str, Key]:
    return dataclass_keys(_slots_config_cls())


def _slots_run(root: Path, cfg: Any, ctx: RunContext) -> StageRun:
    return StageRun(_slots().run(root, cfg, force=ctx.force, progress=ctx.progress, log=lambda *_: None))


def _slots_figures(entry: dict) -> str:
    c = entry.get("counts", {})
    f = lambda k: f"{c[k]:.3f}" if isinstance(c.get(k), (int, float)) else "-"  # noqa: E731
    return f"SAVi {c.get('eval_split', '?')} FG-ARI {f('fg_ari')}, mIoU {f('miou')}, {c.get('parameters', '?')} params"


# train ------------------------------------------------------------------------------------

def _train():
    from bevkit.carformer import stage
    return stage


def _train_keys() -> dict[str, Key]:
    from bevkit.carformer.train import TrainConfig
    return {"config": Key(TrainConfig, dataclass_keys(TrainConfig)), "representations": Key("list[str]")}


def _train_run(root: Path, cfg: Any, ctx: RunContext) -> StageRun:
    lines, _ = _train().run(root, cfg, force=ctx.force, progress=ctx.progress, log=lambda *_: None)
    return StageRun(lines)


# eval -------------------------------------------------------------------------------------

def _eval():
    from bevkit.eval import stage
    return stage


def _eval_keys() -> dict[str, Key]:
    return dataclass_keys(_eval().EvalStageConfig)


def _eval_run(root: Path, cfg: Any, ctx: RunContext) -> StageRun:
    lines, _ = _eval().run(root, cfg, list(cfg.checkpoints), workers=ctx.workers, force=ctx.force,
                           progress=ctx.progress)
    return StageRun(lines)


def _link(stages: list["Stage"]) -> None:
    """Cross-stage defaults: [eval] drives every run the [train] stage makes unless it names its own."""
    by_name = {s.name: s for s in stages}
    if "eval" in by_name and not by_name["eval"].config.checkpoints and "train" in by_name:
        runs = tuple(name for name, _ in by_name["train"].config.runs())
        by_name["eval"].config = dataclasses.replace(by_name["eval"].config, checkpoints=runs)


STAGES: dict[str, StageSpec] = {
    "collect": StageSpec(
        keys=_collect_keys(), build=_collect_build, params=lambda cfg, hash_of: cfg.params(),
        record=lambda cfg: "collect", run=_collect_run, figures=_collect_figures),
    "rasterize": StageSpec(
        keys=_rasterize_keys(), build=_rasterize_build, params=_rasterize_params, record=_rasterize_record,
        run=_rasterize_run, figures=_rasterize_figures, requires=("collect",)),
    "tokenize": StageSpec(
        keys=dataclass_keys(TokenizeConfig), build=lambda v: build_dataclass(TokenizeConfig, v),
        params=_tokenize_params, record=lambda cfg: "tokenize", run=_tokenize_run, figures=_tokenize_figures,
        requires=("collect",)),
    "slots": StageSpec(
        keys=_slots_keys(), build=lambda v: build_dataclass(_slots_config_cls(), v),
        params=lambda cfg, hash_of: _slots().params(cfg), record=lambda cfg: _slots().record(cfg),
        run=_slots_run, figures=_slots_figures, requires=("rasterize", "tokenize")),
    "train": StageSpec(
        keys=_train_keys(), build=lambda v: _train().build(v), params=lambda cfg, hash_of: _train().params(cfg),
        record=lambda cfg: _train().RECORD, run=_train_run, figures=lambda e: _train().figures(e),
        requires=("tokenize",)),
    "eval": StageSpec(
        keys=_eval_keys(), build=lambda v: build_dataclass(_eval().EvalStageConfig, v),
        params=lambda cfg, hash_of: _eval().params(cfg, list(cfg.checkpoints)), record=lambda cfg: _eval().RECORD,
        run=_eval_run, figures=lambda e: _eval().figures(e), requires=("tokenize",)),
}


# ---------------------------------------------------------------------------- loading

@dataclass
class Stage:
    name: str
    spec: StageSpec
    config: Any


@dataclass
class Pipeline:
    path: Path
    name: str
    dataset: Path | None
    workers: int
    stages: list[Stage]
    description: str = ""

    def names(self) -> list[str]:
        return [s.name for s in self.stages]

    def stage(self, name: str) -> Stage:
        return next(s for s in self.stages if s.name == name)

    def params(self, name: str) -> dict:
        st = self.stage(name)
        return st.spec.params(st.config, self.params_hash)

    def params_hash(self, name: str) -> str:
        if name not in self.names():
            raise PipelineError(f"{self.path}: [{name}] is needed but not in the pipeline")
        return params_hash(self.params(name))

    def record(self, name: str) -> str:
        st = self.stage(name)
        return st.spec.record(st.config)


def load_pipeline(path: Path | str) -> Pipeline:
    """Read and validate a pipeline file; PipelineError (one line naming the file) on
    anything wrong. Builds every stage's config, so bad values are found before any work."""
    path = Path(path)
    if tomllib is None:
        raise PipelineError("reading pipelines needs Python 3.11+ (tomllib) or the tomli package")
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise PipelineError(f"{path}: not valid TOML: {e}") from None
    except OSError as e:
        raise PipelineError(f"{path}: {e.strerror or e}") from None
    top: dict[str, Any] = {}
    tables: list[tuple[str, dict]] = []
    for key, value in doc.items():
        if isinstance(value, dict):
            tables.append((key, value))
        elif key in TOP_KEYS:
            t = TOP_KEYS[key]
            if not isinstance(value, t) or isinstance(value, bool):
                raise PipelineError(f"{path}: {key}: expected {_type_word(t)}, got {_value_word(value)}")
            top[key] = value
        elif key in ORDER or key in STAGES:
            raise PipelineError(f"{path}: {key}: a stage is a table ([{key}]), got {_value_word(value)}")
        else:
            raise PipelineError(f"{path}: unknown key {key!r} (allowed at the top: {', '.join(TOP_KEYS)}; "
                                f"stages as tables: {', '.join(ORDER)})")
    if "workers" in top and top["workers"] < 1:
        raise PipelineError(f"{path}: workers must be >= 1, got {top['workers']}")
    stages: list[Stage] = []
    for name, table in tables:
        if name not in ORDER:
            raise PipelineError(f"{path}: unknown stage [{name}] (stages: {', '.join(ORDER)})")
        if name not in STAGES:
            raise PipelineError(f"{path}: stage '{name}' is not available yet")
        if stages and ORDER.index(name) < ORDER.index(stages[-1].name):
            raise PipelineError(f"{path}: [{name}] comes after [{stages[-1].name}]; stages run in the order "
                                f"{' -> '.join(ORDER)}")
        spec = STAGES[name]
        try:
            config = spec.build(coerce(table, spec.keys, ""))
        except ConfigError as e:
            raise PipelineError(f"{path}: [{name}] " + (f"{e.key}: {e}" if e.key else str(e))) from None
        except ValueError as e:
            raise PipelineError(f"{path}: [{name}] {e}") from None
        stages.append(Stage(name, spec, config))
    if not stages:
        raise PipelineError(f"{path}: no stages (add tables such as [collect])")
    names = [s.name for s in stages]
    _link(stages)
    for st in stages:
        for req in st.spec.requires:
            if req not in names:
                raise PipelineError(f"{path}: [{st.name}] needs [{req}] before it")
    return Pipeline(path=path, name=top.get("name", path.stem),
                    dataset=Path(top["dataset"]) if "dataset" in top else None,
                    workers=top.get("workers", 1), stages=stages, description=top.get("description", ""))


# ---------------------------------------------------------------------------- deciding

@dataclass
class Step:
    """What the runner does with one stage: "skip", "run" (fresh), "resume", or "redo"
    (discard what the dataset holds of it first), and why."""
    stage: str
    action: str
    reason: str

    @property
    def force(self) -> bool:
        return self.action == "redo"


def _token(upstream: str, entry: dict | None) -> str:
    """Identifies a stage's finished output: its parameters and run stamps, chained to the
    stages before it."""
    if entry is None:
        return hashlib.sha256(f"{upstream}|none".encode()).hexdigest()[:16]
    parts = [upstream, entry.get("params_hash"), entry.get("started"), entry.get("finished"), entry.get("status")]
    return hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()[:16]


def decide(stage: str, entry: dict | None, expected: dict, upstream: str, forced: bool,
           upstream_forced: bool, upstream_ran: bool) -> Step:
    """The skip / run / resume / redo rule for one stage (see the module docstring)."""
    if forced:
        return Step(stage, "redo", "--force")
    if upstream_forced:
        return Step(stage, "redo", "an earlier stage was redone")
    if entry is None:
        return Step(stage, "run", "not in the dataset yet")
    if entry.get("params_hash") != params_hash(expected):
        old = entry.get("params", {})
        changed = sorted(k for k in set(expected) | set(old) if expected.get(k) != old.get(k))
        return Step(stage, "redo", f"parameters changed ({', '.join(changed) or 'hash'})")
    if entry.get("status") != "complete":
        return Step(stage, "resume", f"status {entry.get('status')}")
    record = entry.get("pipeline")
    if record is None:  # made outside a pipeline: trust it unless something before it ran now
        return Step(stage, "redo", "an earlier stage ran") if upstream_ran else Step(stage, "skip", "up to date")
    if record.get("upstream") != upstream:
        return Step(stage, "redo", "its inputs changed")
    return Step(stage, "skip", "up to date")


def select(pipe: Pipeline, start: str | None, stop: str | None, force: tuple[str, ...]) -> list[str]:
    """The stages within --from / --to; PipelineError for names the pipeline lacks."""
    names = pipe.names()

    def check(opt: str, name: str) -> None:
        if name not in names:
            avail = "not available yet" if name in ORDER and name not in STAGES else \
                "not a stage" if name not in ORDER else "not in this pipeline"
            raise PipelineError(f"{opt} {name}: {avail} (this pipeline: {', '.join(names)})")

    for opt, name in (("--from", start), ("--to", stop)):
        if name is not None:
            check(opt, name)
    i = names.index(start) if start else 0
    j = names.index(stop) + 1 if stop else len(names)
    if i >= j:
        raise PipelineError(f"--from {start} comes after --to {stop}")
    chosen = names[i:j]
    for name in force:
        check("--force", name)
        if name not in chosen:
            raise PipelineError(f"--force {name}: outside the stages run ({', '.join(chosen)})")
    return chosen


class Runner:
    def __init__(self, pipe: Pipeline, root: Path, start: str | None = None, stop: str | None = None,
                 force: tuple[str, ...] = ()):
        self.pipe, self.root, self.force = pipe, Path(root), tuple(force)
        self.chosen = select(pipe, start, stop, self.force)
        self.before = pipe.names()[:pipe.names().index(self.chosen[0])]
        manifest = Manifest.load(self.root)  # StageConflict when it is not a bevkit manifest
        for name in self.before:  # --from: what comes before must be there, as this pipeline says
            entry = manifest.stage(pipe.record(name))
            if entry is None or entry.get("status") != "complete" or \
                    entry.get("params_hash") != pipe.params_hash(name):
                state = "missing" if entry is None else entry.get("status") if entry.get("status") != "complete" \
                    else "made with other parameters"
                raise PipelineError(f"--from {self.chosen[0]}: stage {name} in {self.root} is {state}; "
                                    f"run it first (drop --from)")

    def upstream_token(self, manifest: Manifest, name: str) -> str:
        token = ""
        for n in self.pipe.names():
            if n == name:
                return token
            token = _token(token, manifest.stage(self.pipe.record(n)))
        raise KeyError(name)

    def plan(self) -> list[Step]:
        """What a run would do now (nothing is written)."""
        manifest = Manifest.load(self.root)
        steps: list[Step] = []
        ran = forced = False
        for name in self.chosen:
            step = decide(name, manifest.stage(self.pipe.record(name)), self.pipe.params(name),
                          self.upstream_token(manifest, name), name in self.force, forced, ran)
            steps.append(step)
            ran |= step.action != "skip"
            forced |= step.force
        return steps

    def run(self, workers: int = 1, progress: bool = True, echo: Callable[[str], None] = print) -> list["Result"]:
        """Run the chosen stages in order; stops at the first failure (its Result says so).
        KeyboardInterrupt propagates after the partial results are stored in `self.results`."""
        self.results: list[Result] = []
        ran = forced = False
        for k, name in enumerate(self.chosen, 1):
            st = self.pipe.stage(name)
            record = self.pipe.record(name)
            manifest = Manifest.load(self.root)
            upstream = self.upstream_token(manifest, name)
            step = decide(name, manifest.stage(record), self.pipe.params(name), upstream,
                          name in self.force, forced, ran)
            if step.action == "skip":
                self.results.append(Result(name, "skipped", 0.0, st.spec.figures(manifest.stage(record))))
                echo(f"[{k}/{len(self.chosen)}] {name}: skipped ({step.reason})")
                continue
            echo(f"[{k}/{len(self.chosen)}] {name}: {step.action} ({step.reason})")
            ran, forced = True, forced or step.force
            t0 = time.perf_counter()
            result = Result(name, "interrupted", 0.0, "")
            self.results.append(result)
            try:
                out = st.spec.run(self.root, st.config, RunContext(workers=workers, force=step.force,
                                                                   progress=progress))
            except KeyboardInterrupt:
                result.seconds = time.perf_counter() - t0
                raise
            except Exception as e:  # the stage failed: report it, stop the pipeline
                result.seconds = time.perf_counter() - t0
                result.status, result.figures = "failed", f"{type(e).__name__}: {e}".splitlines()[0][:200]
                if not isinstance(e, (ValueError, OSError, RuntimeError)):
                    result.traceback = traceback.format_exc()
                return self.results
            result.seconds = time.perf_counter() - t0
            for line in out.lines:
                echo("  " + line)
            manifest = Manifest.load(self.root)
            entry = manifest.stage(record)
            if out.errors or entry is None or entry.get("status") != "complete":
                result.status = "failed"
                result.errors = list(out.errors)
                result.figures = (f"{len(out.errors)} item(s) failed: {out.errors[0]}"[:200] if out.errors
                                  else f"stage left {entry.get('status') if entry else 'unrecorded'}")
                return self.results
            entry["pipeline"] = {"name": self.pipe.name, "upstream": upstream}
            manifest.annotate(record, "pipeline", entry["pipeline"])
            result.status, result.figures = "done", st.spec.figures(entry)
        return self.results


@dataclass
class Result:
    stage: str
    status: str  # done / skipped / failed / interrupted
    seconds: float
    figures: str
    errors: list[str] = field(default_factory=list)
    traceback: str = ""


def format_seconds(s: float) -> str:
    if s < 60:
        return f"{s:.1f} s"
    m, sec = divmod(int(round(s)), 60)
    return f"{m} min {sec:02d} s" if m < 60 else f"{m // 60} h {m % 60:02d} min"


def table(rows: list[list[str]], header: list[str]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    return [fmt(header), fmt(["-" * w for w in widths]), *map(fmt, rows)]


def results_table(results: list[Result]) -> list[str]:
    return table([[r.stage, r.status, "-" if r.status == "skipped" else format_seconds(r.seconds), r.figures]
                  for r in results], ["stage", "status", "time", "key figures"])


def plan_table(steps: list[Step]) -> list[str]:
    return table([[s.stage, s.action, s.reason] for s in steps], ["stage", "action", "why"])
