"""`bevkit info`"""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import UserError, cli


@cli.command()
@click.argument("dataset", type=click.Path(path_type=Path))
def info(dataset: Path) -> None:
    """Summarise what DATASET holds: stages, episodes, retries, expert scores."""
    from bevkit.info import dataset_info
    from bevkit.stores.manifest import StageConflict
    from bevkit.stores.schema import SchemaError

    try:
        for line in dataset_info(dataset):
            click.echo(line)
    except (FileNotFoundError, StageConflict, SchemaError) as e:
        raise UserError(str(e)) from None
