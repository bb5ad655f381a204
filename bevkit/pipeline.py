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

The stages that make a store each (rasterize, slots, vqvae) may come as several tables,
`[[slots]]` with its own `name` (or `[[rasterize]]` with its own `bev`) in each: a pipeline then
calls each by its record (`slots:NAME`, `rasterize:BEV`), in --from, --to and --force too.

A stage is skipped when the manifest records it with the parameters hash the pipeline
expects, status "complete", its outputs in the dataset, and the pipeline token of the stage
before it (a hash of that stage's parameters and run stamps, chained back to the first stage)
unchanged: a stage redone by hand (`bevkit rasterize --force`) makes the later ones run again.
A stage that runs again from scratch forces every later stage too. The stages themselves are registered in
`bevkit.stages`; the key types of pipeline files live in `bevkit.pipeline_config`.
"""
from __future__ import annotations

import hashlib
import json
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from bevkit.executor import ExecutorSpec
from bevkit.pipeline_config import (ConfigError, PipelineError, _type_word, _value_word, build_dataclass, coerce,
                                    dataclass_keys, read_toml)
from bevkit.stages import dagger as dagger_stage
from bevkit.stages.base import RunContext, Stage
from bevkit.stages.registry import ORDER, STAGES
from bevkit.stores.manifest import Manifest, params_hash

TOP_KEYS = {"name": str, "dataset": str, "workers": int, "description": str}
__all__ = ["ConfigError", "PipelineError", "STAGES", "ORDER", "load_pipeline", "Runner", "plan_table", "results_table"]


# ---------------------------------------------------------------------------- loading

@dataclass
class Pipeline:
    path: Path
    name: str
    dataset: Path | None
    workers: int
    stages: list[Stage]
    description: str = ""
    executor: ExecutorSpec = field(default_factory=ExecutorSpec)  # where per-episode work runs ([executor])

    def names(self) -> list[str]:
        return [s.step for s in self.stages]

    def stage(self, name: str) -> Stage:
        return next(s for s in self.stages if s.step == name)

    def params(self, name: str) -> dict:
        return self.stage(name).params(self.params_hash)

    def params_hash(self, name: str) -> str:
        if name not in self.names():
            raise PipelineError(f"{self.path}: [{name}] is needed but not in the pipeline")
        return params_hash(self.params(name))

    def record(self, name: str) -> str:
        return self.stage(name).record()


def load_pipeline(path: Path | str) -> Pipeline:
    """Read and validate a pipeline file; PipelineError (one line naming the file) on
    anything wrong. Builds every stage's config, so bad values are found before any work."""
    path = Path(path)
    try:
        doc = read_toml(path)
    except ConfigError as e:
        raise PipelineError(str(e)) from None
    top: dict[str, Any] = {}
    tables: list[tuple[str, dict]] = []
    executor = ExecutorSpec()
    for key, value in doc.items():
        if key == "executor":
            executor = _executor(path, value)
        elif isinstance(value, dict):
            tables.append((key, value))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value) and key in STAGES:
            if not STAGES[key].repeatable:  # [[NAME]]: one stage per table
                raise PipelineError(f"{path}: [[{key}]]: a pipeline holds one [{key}] (several tables are for the "
                                    f"stages that make a store each: "
                                    f"{', '.join(n for n, k in STAGES.items() if k.repeatable)})")
            tables += [(key, v) for v in value]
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
        if stages and ORDER.index(name) < ORDER.index(stages[-1].name):
            raise PipelineError(f"{path}: [{name}] comes after [{stages[-1].name}]; stages run in the order "
                                f"{' -> '.join(ORDER)}")
        kind = STAGES[name]
        try:
            stage = kind.from_values(coerce(table, kind.keys(), ""))
        except ConfigError as e:
            raise PipelineError(f"{path}: [{name}] " + (f"{e.key}: {e}" if e.key else str(e))) from None
        except ValueError as e:
            raise PipelineError(f"{path}: [{name}] {e}") from None
        stages.append(stage)
    if not stages:
        raise PipelineError(f"{path}: no stages (add tables such as [collect])")
    name_steps(path, stages)
    names = [s.name for s in stages]
    try:
        link(stages)
    except ValueError as e:
        raise PipelineError(f"{path}: {e}") from None
    for st in stages:
        for req in st.requires:
            if req not in names:
                raise PipelineError(f"{path}: [{st.name}] needs [{req}] before it")
    return Pipeline(path=path, name=top.get("name", path.stem),
                    dataset=Path(top["dataset"]) if "dataset" in top else None,
                    workers=top.get("workers", 1), stages=stages, description=top.get("description", ""),
                    executor=executor)


def name_steps(path: Path, stages: list[Stage]) -> None:
    """A stage that the pipeline holds several of is called by its record (`slots:NAME`,
    `rasterize:BEV`), each of which must be its own."""
    kinds = [s.name for s in stages]
    for s in stages:
        if kinds.count(s.name) > 1:
            s.step = s.record()
    steps = [s.step for s in stages]
    twice = next((n for n in steps if steps.count(n) > 1), None)
    if twice is not None:
        raise PipelineError(f"{path}: two [[{twice.split(':')[0]}]] tables make the same store ({twice}): "
                            f"give each its own name")


def _executor(path: Path, table: Any) -> ExecutorSpec:
    """The [executor] table: kind = "local" | "ray", address = "HOST:PORT" (ray)."""
    if not isinstance(table, dict):
        raise PipelineError(f"{path}: executor: expected a table ([executor]), got {_value_word(table)}")
    try:
        return build_dataclass(ExecutorSpec, coerce(table, dataclass_keys(ExecutorSpec), ""))
    except ConfigError as e:
        raise PipelineError(f"{path}: [executor] " + (f"{e.key}: {e}" if e.key else str(e))) from None
    except (ValueError, ImportError) as e:
        raise PipelineError(f"{path}: [executor] {e}") from None


def link(stages: list[Stage]) -> None:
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
            by_name["eval"].config = replace(cfg, checkpoints=runs, forecast_checkpoints=tunes)
        for key, known in (("checkpoints", runs), ("forecast_checkpoints", tunes),
                           ("no_creep", by_name["eval"].config.checkpoints)):
            unknown = [n for n in getattr(by_name["eval"].config, key) if n not in known]
            if unknown:
                raise ValueError(f"[eval] {key}: {', '.join(unknown)} not among the runs this pipeline makes "
                                 f"({', '.join(known) or 'none'})")


# ---------------------------------------------------------------------------- deciding

@dataclass
class Step:
    """What the runner does with one stage: "skip", "run" (fresh), "resume", or "redo"
    (discard what the dataset holds of it first), and why."""
    stage: str
    action: str
    reason: str
    # a redo for changed parameters: the keys that changed (a stage made of parts, such as
    # [train]'s runs, keeps the parts whose own records still match); None: redo all of it
    changed: tuple[str, ...] | None = None
    requested: bool = False  # the user named the stage in --force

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
           upstream_forced: bool, upstream_ran: bool, missing: tuple[str, ...] = ()) -> Step:
    """The skip / run / resume / redo rule for one stage (see the module docstring);
    `missing`: the outputs of the stage that are not in the dataset."""
    if forced:
        return Step(stage, "redo", "--force", requested=True)
    if upstream_forced:
        return Step(stage, "redo", "an earlier stage was redone")
    if entry is None:
        return Step(stage, "run", "not in the dataset yet")
    if entry.get("params_hash") != params_hash(expected):
        old = entry.get("params", {})
        changed = sorted(k for k in set(expected) | set(old) if expected.get(k) != old.get(k))
        return Step(stage, "redo", f"parameters changed ({', '.join(changed) or 'hash'})", tuple(changed) or None)
    if entry.get("status") != "complete":
        return Step(stage, "resume", f"status {entry.get('status')}")
    if missing:
        return Step(stage, "redo", f"its output {missing[0]} is gone")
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
            avail = "not a stage" if name not in ORDER else "not in this pipeline"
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

    def missing(self, name: str) -> tuple[str, ...]:
        """The outputs of stage `name` that are not in the dataset (relative to it)."""
        st = self.pipe.stage(name)
        return tuple(str(p.relative_to(self.root)) for p in st.outputs(self.root) if not p.exists())

    def plan(self) -> list[Step]:
        """What a run would do now (nothing is written)."""
        manifest = Manifest.load(self.root)
        steps: list[Step] = []
        ran = forced = False
        for name in self.chosen:
            step = decide(name, manifest.stage(self.pipe.record(name)), self.pipe.params(name),
                          self.upstream_token(manifest, name), name in self.force, forced, ran, self.missing(name))
            steps.append(step)
            ran |= step.action != "skip"
            forced |= step.force
        return steps

    def run(self, workers: int = 1, progress: bool = True, echo: Callable[[str], None] = print) -> list["Result"]:
        """Run the chosen stages in order; stops at the first failure (its Result says so).
        KeyboardInterrupt propagates after the partial results are stored in `self.results`."""
        self.results: list[Result] = []
        ran = forced = False
        ran_before: list[tuple[str, tuple[str, ...] | None]] = []
        for k, name in enumerate(self.chosen, 1):
            st = self.pipe.stage(name)
            record = self.pipe.record(name)
            manifest = Manifest.load(self.root)
            upstream = self.upstream_token(manifest, name)
            step = decide(name, manifest.stage(record), self.pipe.params(name), upstream,
                          name in self.force, forced, ran, self.missing(name))
            if step.action == "skip":
                self.results.append(Result(name, "skipped", 0.0, st.figures(manifest.stage(record))))
                echo(f"[{k}/{len(self.chosen)}] {name}: skipped ({step.reason})")
                continue
            echo(f"[{k}/{len(self.chosen)}] {name}: {step.action} ({step.reason})")
            ran, forced = True, forced or step.force
            t0 = time.perf_counter()
            result = Result(name, "interrupted", 0.0, "")
            self.results.append(result)
            try:
                out = st.run(self.root, RunContext(workers=workers, force=step.force, progress=progress,
                                                   changed=step.changed, requested=step.requested,
                                                   ran_before=tuple(ran_before)))
                ran_before.append((name, step.changed if step.force else None))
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
            result.status, result.figures = "done", st.figures(entry)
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
