"""`bevkit export`"""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import UserError, cli, plain_name_option, require_dataset


@cli.command("export")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["lerobot", "hf"]),
              help="(required) lerobot: the LeRobot dataset v3.0 layout (meta/info.json, stats, episodes, data/chunk-*/"
                   "file-*.parquet), for lerobot's LeRobotDataset. hf: Parquet shards per split with a dataset "
                   "card, for datasets.load_dataset (needs the `hf` extra).")
@click.option("--bev", callback=plain_name_option, default="bev", show_default=True,
              help="BEV store to export: DATASET/NAME.")
@click.option("--file-size-mb", type=click.IntRange(min=1), default=100, show_default=True,
              help="Start a new data file once one reaches this size (an episode never spans two).")
@click.option("--force", is_flag=True, help="Replace OUT if it exists (only once the new export is whole).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def export(dataset: Path, out: Path, fmt: str, bev: str, file_size_mb: int, force: bool, quiet: bool) -> None:
    """Export DATASET's expert episodes to OUT for other tools: per frame the BEV (a lossless
    grey PNG, bit c = channel c), the SAVi input (RGB PNG), the state (speed, target point,
    light flag, route vectors), the expert's waypoints as `action`, its controls and pose.

    Episodes are ordered train, val, test (DATASET/split.json; all train without one). OUT is
    written under a temporary name and appears only once whole; an existing OUT is refused
    unless --force.
    """
    from bevkit.export import BadOutput, MissingDatasets, export_dataset
    from bevkit.stores.schema import SchemaError

    if fmt is None:  # not click's required=True: its message lists the choices over three lines
        raise click.UsageError("missing option '--format': lerobot or hf")
    require_dataset(dataset)
    try:
        summary = export_dataset(dataset, out, fmt, bev=bev, force=force, file_size_mb=file_size_mb,
                                 progress=not quiet)
    except (BadOutput, MissingDatasets, SchemaError) as e:
        raise UserError(str(e)) from None
    for line in summary.lines():
        click.echo(line)
