"""The slots stage: train SAVi, then extract its slots with the checkpoint
it just made. Each half keeps its own manifest entry (so `bevkit slots train` / `extract`
and the pipeline see the same state); the stage's own entry records both halves' parameters,
so a pipeline can tell before any work whether the slots it would make are already there."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from bevkit.slots.extract import extract
from bevkit.stages.base import HashOf, RunContext, Stage, StageResult, number
from bevkit.slots.train import SlotTrainConfig, train
from bevkit.stores.dataset import Dataset, slots_extract_record, slots_record, slots_train_record
from bevkit.stores.manifest import Manifest, prepare_stage
from bevkit.stores.names import plain_name, remove_inside


@dataclass(frozen=True)
class SlotsConfig:
    train: SlotTrainConfig = field(default_factory=SlotTrainConfig)
    name: str = "default"  # DATASET/savi/NAME and DATASET/slots/NAME
    bev: str = "bev"  # the BEV store whose SAVi images it learns from
    extract_batch: int = 64  # frames per extraction batch
    extract_bf16: bool = False  # bfloat16 autocast for extraction on CPU

    def __post_init__(self) -> None:
        plain_name(self.name, "name")
        plain_name(self.bev, "bev")
        if self.extract_batch < 1:
            raise ValueError(f"extract_batch must be >= 1, got {self.extract_batch}")


def params(cfg: SlotsConfig) -> dict:
    """What the stage's manifest entry records (the pipeline compares it before running)."""
    return {"train": cfg.train.params(), "model": cfg.train.model_config().to_dict(), "bev": cfg.bev,
            "extract_bf16": cfg.extract_bf16}


def run(root: Path, cfg: SlotsConfig, force: bool = False, progress: bool = True, log=print) -> StageResult:
    """Train (or resume) SAVi, extract every episode's slots; returns summary lines."""
    root = Path(root)
    ds = Dataset(root)

    def clear() -> None:
        remove_inside(root, ds.savi_dir(cfg.name))
        remove_inside(root, ds.slots_dir(cfg.name))
        # and the halves' own entries: a redo interrupted after training would otherwise
        # resume into the old extraction's entry, made with the old checkpoint
        done = Manifest.load(root)
        for half in (slots_train_record(cfg.name), slots_extract_record(cfg.name)):
            if done.stage(half) is not None:
                done.drop(half)

    manifest = prepare_stage(root, slots_record(cfg.name), params(cfg), force, clear)
    result = train(root, cfg.train, name=cfg.name, bev_name=cfg.bev, force=force, progress=progress, log=log)
    ckpt = ds.savi_checkpoint(cfg.name)
    summary = extract(root, ckpt, name=cfg.name, bev_name=cfg.bev, batch=cfg.extract_batch, bf16=cfg.extract_bf16,
                      force=force, progress=progress)
    manifest = Manifest.load(root)  # the halves wrote their own entries in the meantime
    counts = {"fg_ari": result["fg_ari"]["mean"], "miou": result["miou"]["mean"], "eval_split": result["split"],
              "parameters": result["parameters"], "episodes": summary.episodes,
              "train_entry": slots_train_record(cfg.name), "extract_entry": slots_extract_record(cfg.name)}
    manifest.complete(slots_record(cfg.name), counts=counts)
    a, m = result["fg_ari"], result["miou"]
    return StageResult([f"SAVi {cfg.train.preset}: {result['parameters']:,} parameters; {result['split']} split "
                        f"FG-ARI {a['mean']:.3f} +- {a['std']:.3f}, mIoU {m['mean']:.3f} +- {m['std']:.3f}",
                        *summary.lines()], counts=counts)


class SlotsStage(Stage):
    """Train SAVi, extract its slots (`bevkit slots train`, then `bevkit slots extract`)."""
    name = "slots"
    repeatable = True  # one store per table: [[slots]] tables side by side
    config_class = SlotsConfig
    requires = ("rasterize", "tokenize")

    def record(self) -> str:
        return slots_record(self.config.name)

    def params(self, hash_of: HashOf) -> dict:
        return params(self.config)

    def run(self, root: Path, ctx: RunContext) -> StageResult:
        return run(root, self.config, force=ctx.force, progress=ctx.progress, log=ctx.log)

    def outputs(self, root: Path) -> list[Path]:
        return [Dataset(root).savi_checkpoint(self.config.name), Dataset(root).slots_dir(self.config.name)]

    @staticmethod
    def figures(entry: dict) -> str:
        c = entry.get("counts", {})
        return (f"SAVi {c.get('eval_split', '?')} FG-ARI {number(c.get('fg_ari'))}, mIoU {number(c.get('miou'))}, "
                f"{c.get('parameters', '?')} params")


