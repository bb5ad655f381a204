"""The vqvae stage (`bevkit vqvae train`): the scene-level representation, a VQ-VAE over the
8-channel BEV whose 12 x 12 codes the `bev` CarFormer runs read (`bevkit.vqvae`)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bevkit.stages.base import HashOf, RunContext, Stage, StageResult, number
from bevkit.stores.dataset import Dataset, vqvae_train_record
from bevkit.stores.names import plain_name
from bevkit.vqvae import PRESETS, VQVAEConfig, preset, train_vqvae


@dataclass(frozen=True)
class VqvaeConfig:
    preset: str = "cpu"  # model size: cpu (trains on a CPU) or paper (wider, for a GPU)
    codebook_size: int | None = None  # codes in the codebook; None: the preset's
    steps: int = 2000
    batch_size: int = 16
    lr: float = 1e-3
    seed: int = 0
    name: str = "default"  # the run DATASET/vqvae/NAME
    bev: str = "bev"  # the BEV store it learns from

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown VQ-VAE preset {self.preset!r}: use one of {', '.join(PRESETS)}")
        self.model()  # validates codebook_size
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("steps and batch_size must be >= 1, lr > 0")
        plain_name(self.name, "name")
        plain_name(self.bev, "bev")

    def model(self) -> VQVAEConfig:
        return preset(self.preset, codebook_size=self.codebook_size)

    def params(self) -> dict:
        """As `bevkit.vqvae.train_vqvae` records them."""
        return {"steps": self.steps, "batch_size": self.batch_size, "lr": self.lr, "seed": self.seed,
                "bev": self.bev, "model": self.model().to_dict()}


def train(root: Path, cfg: VqvaeConfig, force: bool = False, progress: bool = True, log=print,
          tensorboard: bool = False) -> StageResult:
    """Train (or resume) the run; its held-out evaluation as lines and counts. `tensorboard`:
    TensorBoard events beside the metrics log (`bevkit vqvae train --log tensorboard`)."""
    r = train_vqvae(root, cfg.model(), steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, name=cfg.name,
                    force=force, progress=progress, seed=cfg.seed, bev_name=cfg.bev, log=log, tensorboard=tensorboard)
    ious = ", ".join(f"{k} {number(v)}" for k, v in r["iou"].items())
    return StageResult([f"{r['split']} split, {r['frames']} frames: mIoU {number(r['miou'])} ({ious})",
                        f"codebook: perplexity {r['perplexity']:.1f}, {r['codes_used']}/{r['codebook_size']} codes "
                        f"used; {r['parameters']:,} parameters",
                        f"checkpoint: {Dataset(root).vqvae_checkpoint(cfg.name)}"],
                       counts={"miou": r["miou"], "perplexity": r["perplexity"], "parameters": r["parameters"]})


class VqvaeStage(Stage):
    name = "vqvae"
    repeatable = True  # one store per table: [[vqvae]] tables side by side
    config_class = VqvaeConfig
    requires = ("rasterize", "tokenize")  # its BEV store, and the split it trains on
    unit = "run"

    def record(self) -> str:
        return vqvae_train_record(self.config.name)

    def params(self, hash_of: HashOf) -> dict:
        return self.config.params()

    def run(self, root: Path, ctx: RunContext) -> StageResult:
        return train(root, self.config, force=ctx.force, progress=ctx.progress, log=ctx.log)

    def outputs(self, root: Path) -> list[Path]:
        return [Dataset(root).vqvae_checkpoint(self.config.name)]

    @staticmethod
    def figures(entry: dict) -> str:
        c = entry.get("counts", {})
        return f"VQ-VAE mIoU {number(c.get('miou'))}, perplexity {number(c.get('perplexity'), 1)}"
