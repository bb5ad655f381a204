"""`bevkit rasterize`"""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import (UserError, build_stage, cli, executor_options, plain_name_option, report,
                              require_dataset)


@cli.command()
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--enlarge/--no-enlarge", default=True, show_default=True,
              help="Grow small vehicles in the SAVi image and instance masks (SAVi misses them otherwise).")
@click.option("--enlarge-method", type=click.Choice(["components", "boxes"]), default="components", show_default=True,
              help="components: dilate connected components of the occupancy until they pass 200 px; "
                   "boxes: clamp every box to at least 4.9 m x 2.12 m (privileged).")
@click.option("--bev", "bev_name", callback=plain_name_option, default="bev", show_default=True,
              help="BEV store to write: DATASET/NAME (another name keeps several rasterisations side by side).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the random colour choices.")
@click.option("--crowded-colours", type=click.Choice(["random", "nearest"]), default="random", show_default=True,
              help="A frame with more vehicles than the 14 colours: nearest gives the 14 nearest the ego their "
                   "own colours and leaves the farther ones out of the SAVi image; random lets colours be "
                   "shared wherever the draws fall.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Parallel processes, one episode each (as every command's --workers).")
@click.option("--force", is_flag=True, help="Redo this store, discarding what it holds.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@executor_options
def rasterize(dataset: Path, enlarge: bool, enlarge_method: str, bev_name: str, seed: int, crowded_colours: str, workers: int,
              force: bool, quiet: bool) -> None:
    """Rasterise every collected frame of DATASET into the BEV store DATASET/BEV/.

    Per frame: a 192 x 192 px BEV at 5 px/m, ego heading up, 40 px above the bottom edge, with
    8 binary channels (road, lane markings, route, vehicles, pedestrians, green / yellow / red
    lights at stop lines); the SAVi input (other vehicles only, each in one of 14 colours kept
    over time by overlap); and the instance ids of the same components. Resumable per episode.
    """
    from bevkit.stages.base import RunContext
    from bevkit.stages.rasterize import RasterizeStage
    from bevkit.stores.manifest import StageConflict
    from bevkit.stores.schema import SchemaError

    require_dataset(dataset)
    stage = build_stage(RasterizeStage, dict(enlarge=enlarge, enlarge_method=enlarge_method, seed=seed,
                                             crowded_colours=crowded_colours, bev=bev_name))
    try:
        result = stage.run(dataset, RunContext(workers=workers, force=force, progress=not quiet))
    except (ValueError, StageConflict, SchemaError) as e:
        raise UserError(str(e)) from None
    report(result, stage.unit)
