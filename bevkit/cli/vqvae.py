"""`bevkit vqvae train`: the scene-level representation (BEV -> 12 x 12 VQ-VAE codes)."""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import UserError, build_stage, cli, log_option, plain_name_option, require_dataset, \
    tensorboard_wanted


def _errors():
    from bevkit.stores.manifest import StageConflict
    from bevkit.stores.schema import SchemaError
    return (ValueError, StageConflict, SchemaError, FileNotFoundError)


@cli.group()
def vqvae() -> None:
    """VQ-VAE over the 8-channel BEV: CarFormer's scene-level representation (12 x 12 codes)."""


@vqvae.command("train")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--preset", "preset_name", default="cpu", show_default=True,
              help="Model size: cpu (small, trains on a CPU) or paper (wider, for a GPU).")
@click.option("--codebook-size", type=click.IntRange(min=2), help="Codes in the codebook [default: the preset's].")
@click.option("--steps", type=click.IntRange(min=1), default=2000, show_default=True)
@click.option("--batch-size", type=click.IntRange(min=1), default=16, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=1e-3, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--name", callback=plain_name_option, default="default", show_default=True, help="Run name: DATASET/vqvae/NAME.")
@click.option("--bev", "bev_name", callback=plain_name_option, default="bev", show_default=True,
              help="BEV store to train on: DATASET/NAME.")
@click.option("--force", is_flag=True, help="Start over, discarding this run's checkpoints.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@log_option
def train_cmd(dataset: Path, preset_name: str, codebook_size: int | None, steps: int, batch_size: int, lr: float,
              seed: int, name: str, bev_name: str, force: bool, quiet: bool, log_to: str) -> None:
    """Train the VQ-VAE on DATASET's BEV frames (training split; needs `bevkit rasterize` and
    `bevkit fit-tokenizers` for the split). Resumable: the same command continues from the last
    checkpoint. Writes DATASET/vqvae/NAME/{best.pt, last.pt, metrics.jsonl, loss.png, result.json} and
    ends with per-channel IoU and codebook usage on the test split (val if it has none)."""
    from bevkit.stages.vqvae import VqvaeStage, train

    stage = build_stage(VqvaeStage, dict(preset=preset_name, codebook_size=codebook_size, steps=steps,
                                         batch_size=batch_size, lr=lr, seed=seed, name=name, bev=bev_name))
    require_dataset(dataset)
    if not (dataset / bev_name).is_dir():
        raise UserError(f"{dataset / bev_name}: no BEV store (run `bevkit rasterize {dataset}` first)")
    tensorboard = tensorboard_wanted(log_to)
    try:
        result = train(dataset, stage.config, force=force, progress=not quiet, log=click.echo,
                       tensorboard=tensorboard)
    except _errors() as e:
        raise UserError(str(e)) from None
    for line in result.lines:
        click.echo(line)
