"""The eval stage: closed-loop driving of the baselines and of every
trained CarFormer, forecasting of the slots models, the timing table, and one summary report.

Each drive writes its own results (DATASET/results/drive-BENCHMARK-VARIANT.*, as `bevkit eval
drive` does); an interrupted stage resumes at the first variant whose result is missing, and
a redo keeps every result whose policy config and checkpoint are unchanged."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from bevkit.agent.policies import NEEDS_CHECKPOINT, POLICIES
from bevkit.agent.pretrained import PREFIX, resolve
from bevkit.backends import BEHAVIOUR, CLOSED_LOOP
from bevkit.carformer.infer import load_policy
from bevkit.eval import drive
from bevkit.eval.benchmarks import get_benchmark
from bevkit.eval.drive import DriveConfig, checkpoint_sha
from bevkit.eval.forecast import evaluate_forecast, markdown
from bevkit.eval.report import write_results
from bevkit.eval.timing import markdown as timing_md, measure
from bevkit.metrics import driving
from bevkit.stages.base import HashOf, RunContext, Stage, StageResult
from bevkit.stores.dataset import EVAL, Dataset
from bevkit.stores.io import atomic_write_bytes, atomic_write_json, read_json
from bevkit.stores.manifest import Manifest, omit_at_default, prepare_stage

RECORD = EVAL


@dataclass(frozen=True)
class EvalStageConfig:
    benchmark: str = "sumo-smoke"
    runs: int = 3
    baselines: tuple[str, ...] = ("expert", "constant-velocity")
    checkpoints: tuple[str, ...] = ()  # CarFormer runs (DATASET/carformer/NAME); empty: every run of [train]
    # runs that are only forecast, not driven; empty with `checkpoints`: [train]'s forecast_tune runs
    forecast_checkpoints: tuple[str, ...] = ()
    pretrained: tuple[str, ...] = ()  # shipped models driven beside the runs (`bevkit models list`)
    no_creep: tuple[str, ...] = ()  # runs of `checkpoints` driven once more with creeping off (an ablation)
    creep: bool = True
    forecast: bool = True  # `eval forecast` for the slots models
    timing: bool = True  # `eval timing` over the CarFormer models
    forecast_samples: int = 256

    def __post_init__(self) -> None:
        get_benchmark(self.benchmark)  # unknown names fail here, before any work
        object.__setattr__(self, "baselines", tuple(self.baselines))
        object.__setattr__(self, "checkpoints", tuple(self.checkpoints))
        object.__setattr__(self, "forecast_checkpoints", tuple(self.forecast_checkpoints))
        object.__setattr__(self, "pretrained", tuple(self.pretrained))
        object.__setattr__(self, "no_creep", tuple(self.no_creep))
        for name in self.pretrained:
            resolve(PREFIX + name)  # an unknown name fails here, naming the models there are
        for b in self.baselines:
            if b not in POLICIES or b in NEEDS_CHECKPOINT:
                raise ValueError(f"baselines: {b!r} is not a checkpoint-free policy "
                                 f"({', '.join(p for p in POLICIES if p not in NEEDS_CHECKPOINT)})")
        if self.runs < 1 or self.forecast_samples < 1:
            raise ValueError("runs and forecast_samples must be >= 1")


def params(cfg: EvalStageConfig, runs: list[str]) -> dict:
    """The stage's settings, the versions of how its benchmark's backend drives and of how its
    episodes are scored (its drive results record them, `stored_result`): a change there makes
    the stage stale."""
    backend = get_benchmark(cfg.benchmark).backend
    d = {**asdict(cfg), "baselines": list(cfg.baselines), "checkpoints": runs,
         "forecast_checkpoints": list(cfg.forecast_checkpoints), "pretrained": list(cfg.pretrained),
         "no_creep": list(cfg.no_creep),
         "backend_behaviour": BEHAVIOUR[backend], "closed_loop": CLOSED_LOOP[backend],
         "scorer": driving.SCORER_VERSION}  # looked up when asked, so that a test may stand in another version
    # keys added later: records made before them stay current
    return omit_at_default(d, cfg, ("forecast_checkpoints", "pretrained", "no_creep"))


def stored_result(path: Path, d, sha: str | None) -> dict | None:
    """The drive result at `path` if it was made with config `d` on the benchmark as defined
    now, by the backend as it drives now (`bevkit.backends.BEHAVIOUR` and `CLOSED_LOOP`),
    scored as episodes are scored now (`bevkit.metrics.driving.SCORER_VERSION`) and, for a
    checkpoint, with the file whose hash is `sha`: a checkpoint retrained at the same path is
    not that result."""
    if not path.exists():
        return None
    old = read_json(path)
    bench = get_benchmark(d.benchmark)
    backend = bench.backend
    # the benchmark's definition too: a name whose routes changed is another benchmark
    same = (old.get("config") == asdict(d) and old.get("benchmark") == bench.to_dict()
            and old.get("backend_behaviour", 1) == BEHAVIOUR[backend]
            and old.get("closed_loop", 1) == CLOSED_LOOP[backend] and old.get("scorer", 1) == driving.SCORER_VERSION)
    return old if same and old.get("checkpoint_sha") == sha else None


def run(root: Path, cfg: EvalStageConfig, runs: list[str], workers: int = 1, force: bool = False,
        progress: bool = True, redrive: bool | None = None) -> StageResult:
    """Drive, forecast, time.

    A drive whose stored result matches its config and checkpoint hash is not driven again,
    unless `redrive` (default: `force`)."""
    redrive = force if redrive is None else redrive

    root = Path(root)
    prepare_stage(root, RECORD, params(cfg, runs), force, lambda: None)
    ds = Dataset(root)
    checkpoints = [ds.carformer_checkpoint(n) for n in runs]
    forecast_only = [ds.carformer_checkpoint(n) for n in cfg.forecast_checkpoints]
    for ck in checkpoints + forecast_only:  # before any work
        if not ck.exists():
            raise FileNotFoundError(f"{ck}: no checkpoint (run the train stage)")
    drives = [DriveConfig(policy=b, benchmark=cfg.benchmark, runs=cfg.runs, creep=cfg.creep) for b in cfg.baselines]
    models = [(str(ck), cfg.creep) for ck in checkpoints] + \
        [(str(ds.carformer_checkpoint(n)), False) for n in cfg.no_creep] + \
        [(PREFIX + name, cfg.creep) for name in cfg.pretrained]  # (checkpoint, creep)
    drives += [DriveConfig(policy="carformer", checkpoint=ck, benchmark=cfg.benchmark, runs=cfg.runs, creep=creep)
               for ck, creep in models]
    lines, counts = [], {"drive": {}}
    for d in drives:
        path = ds.drive_result(cfg.benchmark, d.variant())
        sha = checkpoint_sha(d)
        result = None if redrive else stored_result(path, d, sha)  # done before an interruption or redo
        stored = result is not None
        if result is None:
            # drive.evaluate looked up here, so that a test can stand in for it
            result = drive.evaluate(root, d, workers=workers, progress=progress,
                                    command=drive.drive_command(root, d, workers), log=lambda *_: None).to_dict()
            write_results(root, result)
        s = result["summary"]
        counts["drive"][d.variant()] = {k: s[k]["mean"] for k in ("DS", "RC", "IS")} | \
            {"DS_std": s["DS"]["std"], "runs": s["runs"]}
        lines.append(f"{d.variant()}: DS {s['DS']['mean']:.1f} ± {s['DS']['std']:.1f}, RC {s['RC']['mean']:.1f}, "
                     f"IS {s['IS']['mean']:.3f} ({s['runs']} runs{', stored result' if stored else ''})")
    if cfg.forecast:
        counts["forecast"] = {}
        for ck in checkpoints + forecast_only:
            policy = load_policy(ck)
            if policy.representation != "slots" or policy.sample_config.forecast < 1:
                continue
            r = evaluate_forecast(root, ck, samples=cfg.forecast_samples, policy=policy)
            r.pop("overlays")
            atomic_write_json(ds.forecast_result(ck.parent.name, r["horizon"]), r)
            atomic_write_bytes(ds.forecast_result(ck.parent.name, r["horizon"], suffix=".md"), markdown(r).encode())
            d = r["vs_input_copy"]["fg_ari"]
            counts["forecast"][ck.parent.name] = {row: m["fg_ari"]["mean"] for row, m in r["rows"].items()} | \
                {"horizon": r["horizon"], "vs_input_copy": d["mean"], "vs_input_copy_se": d["se"]}
            lines.append(f"{ck.parent.name} forecast t+{r['horizon']} FG-ARI: " + ", ".join(
                f"{row} {m['fg_ari']['mean']:.3f}" for row, m in r["rows"].items()) +
                f" (CarFormer - Input-Copy, paired: {d['mean']:+.3f} ± {d['se']:.3f})")
    if cfg.timing and checkpoints:
        rows = [measure(root, ck) for ck in checkpoints]
        atomic_write_json(ds.timing_result(), {"rows": rows})
        atomic_write_bytes(ds.timing_result(".md"), timing_md(rows).encode())
        counts["timing_ms"] = {r["run"]: r["total_ms"] for r in rows}  # two runs may share a representation
        lines.append("per-step latency: " + ", ".join(f"{r['run']} {r['total_ms']:.1f} ms" for r in rows))
    Manifest.load(root).complete(RECORD, counts=counts)
    return StageResult(lines, counts=counts)


class EvalStage(Stage):
    """Closed-loop driving of the baselines and the trained runs, forecasting, timing."""
    name = RECORD
    config_class = EvalStageConfig
    requires = ("tokenize",)
    unit = "drive"

    def params(self, hash_of: HashOf) -> dict:
        return params(self.config, list(self.config.checkpoints))

    def run(self, root: Path, ctx: RunContext) -> StageResult:
        # a drive result records what it depends on (its policy's config, the checkpoint's hash),
        # so a redo because earlier stages changed keeps those that still match: the baselines and
        # every model that was not retrained. --force eval drives everything again.
        return run(root, self.config, list(self.config.checkpoints), workers=ctx.workers, force=ctx.force,
                   progress=ctx.progress, redrive=ctx.requested)

    @staticmethod
    def figures(entry: dict) -> str:
        counts = entry.get("counts") or {}
        parts = [f"{v} DS {c['DS']:.1f}" for v, c in counts.get("drive", {}).items()]
        parts += [f"{name} t+{c['horizon']} FG-ARI {c['CarFormer']:.3f} (Input-Copy {c['Input-Copy']:.3f})"
                  for name, c in counts.get("forecast", {}).items() if "horizon" in c]
        return ", ".join(parts) or "-"
