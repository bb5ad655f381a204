"""`bevkit fit-tokenizers`"""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import UserError, build_stage, cli, require_dataset


@cli.command("fit-tokenizers")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--speed-bins", type=click.IntRange(min=1), default=14, show_default=True)
@click.option("--waypoint-bins", type=click.IntRange(min=1), default=24, show_default=True, help="Per axis.")
@click.option("--target-bins", type=click.IntRange(min=1), default=16, show_default=True, help="Per axis.")
@click.option("--split", "split_text", default="94/3/3", show_default=True,
              help="train/val/test shares, by route.")
@click.option("--split-seed", type=int, default=0, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True, help="k-means seed.")
@click.option("--force", is_flag=True, help="Refit, replacing the split and tokenizers.")
@click.option("--quiet", is_flag=True, help="Print only the line naming what was fitted, not the bins.")
def fit_tokenizers(dataset: Path, speed_bins: int, waypoint_bins: int, target_bins: int, split_text: str,
                   split_seed: int, seed: int, force: bool, quiet: bool) -> None:
    """Split DATASET by route (train/val/test) and fit the k-means tokenizers on the training
    split: speed, traffic-light flag (2), waypoints and target point (per axis). Writes
    DATASET/split.json and DATASET/tokenizers.json and prints the bins and their errors."""
    from bevkit.stages.base import RunContext
    from bevkit.stages.tokenize import TokenizeStage
    from bevkit.stores.manifest import StageConflict
    from bevkit.stores.schema import SchemaError

    require_dataset(dataset)
    stage = build_stage(TokenizeStage, dict(speed_bins=speed_bins, waypoint_bins=waypoint_bins,
                                            target_bins=target_bins, split=split_text, split_seed=split_seed,
                                            seed=seed))
    try:
        result = stage.run(dataset, RunContext(force=force, progress=not quiet))
    except (ValueError, StageConflict, SchemaError) as e:
        raise UserError(str(e)) from None
    for line in result.lines[:1] if quiet else result.lines:
        click.echo(line)
