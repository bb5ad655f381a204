"""`bevkit collect`"""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.backends import BACKENDS
from bevkit.cli.group import UserError, build_stage, check_output_dir, cli, executor_options, report
from bevkit.stages.collect import CollectConfig
from bevkit.stores.manifest import StageConflict
from bevkit.stores.schema import SchemaError


@cli.command()
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--backend", type=click.Choice(sorted(BACKENDS)), default="sumo", show_default=True,
              help="Simulator.")
@click.option("--town", "towns", multiple=True,
              help="Town name, KIND or KIND@SEED (sumo kinds: grid, spider, random; default grid). "
                   "Repeat for several.")
@click.option("--scenario", "scenarios", multiple=True,
              help="For --backend highway: highway, merge, roundabout or intersection (same as --town).")
@click.option("--routes", type=click.IntRange(min=1), default=8, show_default=True, help="Routes per town.")
@click.option("--seeds", type=click.IntRange(min=1), default=1, show_default=True,
              help="Traffic seeds per route (episodes = towns x routes x seeds).")
@click.option("--route-length", type=click.FloatRange(min=0, min_open=True), default=400.0, show_default=True,
              help="Wanted route length [m].")
@click.option("--density", type=click.FloatRange(min=0), default=CollectConfig.density, show_default=True,
              help="Background traffic [vehicles per km of lane]. sumo: mixed cars, trucks, buses, motorcycles, "
                   "bicycles; highway: the highway and intersection scenarios (merge and roundabout have "
                   "fixed traffic).")
@click.option("--min-ds", type=click.FloatRange(0, 100), default=50.0, show_default=True,
              help="Attempts with a lower expert driving score are discarded and repeated with a new seed.")
@click.option("--max-attempts", type=click.IntRange(min=1), default=5, show_default=True,
              help="Attempts per episode before it is given up.")
@click.option("--step-length", type=click.FloatRange(min=0, min_open=True), default=0.1, show_default=True,
              help="Simulation step [s]; frames are recorded at 2 per second.")
@click.option("--seed", type=int, default=0, show_default=True, help="Base seed: routes and traffic derive from it.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Parallel simulations (one process each).")
@click.option("--force", is_flag=True, help="Redo the stage, discarding what this folder holds of it.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@executor_options
def collect(dataset: Path, backend: str, towns: tuple[str, ...], scenarios: tuple[str, ...], routes: int, seeds: int, route_length: float,
            density: float, min_ds: float, max_attempts: int, step_length: float, seed: int, workers: int,
            force: bool, quiet: bool) -> None:
    """Collect expert driving into DATASET (a folder).

    For every route x seed the expert drives the route in traffic; each attempt is scored
    with the CARLA leaderboard metrics, and an attempt below --min-ds is discarded and
    repeated with another seed. Every attempt is listed in DATASET/attempts.parquet.
    Interrupted runs resume where they stopped when the same command is run again.
    """
    from bevkit.stages.base import RunContext
    from bevkit.stages.collect import CollectStage

    values = dict(backend=backend, routes=routes, seeds=seeds, route_length=route_length, density=density,
                  step_length=step_length, min_ds=min_ds, max_attempts=max_attempts, seed=seed)
    if towns + scenarios:
        values["towns"] = towns + scenarios
    stage = build_stage(CollectStage, values)  # as a pipeline's [collect] table
    check_output_dir(dataset)
    try:
        result = stage.run(dataset, RunContext(workers=workers, force=force, progress=not quiet))
    except (StageConflict, SchemaError) as e:
        raise UserError(str(e)) from None
    report(result, stage.unit)
