"""`bevkit dagger`"""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import UserError, cli, executor_options, plain_name_option, report, run_file_option


@cli.command("dagger")
@click.argument("dataset", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("--checkpoint", type=click.Path(path_type=Path, exists=True, dir_okay=False), required=True,
              help="The CarFormer that drives (a best.pt of `bevkit train`).")
@click.option("--name", callback=plain_name_option, default="d1", show_default=True,
              help="The round: episodes ROUTE-NAME-sSS; `bevkit train --dagger NAME` trains on them.")
@click.option("--beta", type=click.FloatRange(0, 1), default=0.25, show_default=True,
              help="Chance per policy step (0.5 s) that the expert's waypoints drive instead of the model's.")
@click.option("--seeds", type=click.IntRange(min=1), default=1, show_default=True,
              help="Traffic seeds per training route (other seeds than the expert's episodes).")
@click.option("--seed", type=int, default=0, show_default=True, help="Base seed of the round's traffic and mixture.")
@click.option("--savi", type=click.Path(path_type=Path, dir_okay=False), callback=run_file_option,
              help="slots models: the SAVi checkpoint to run [default: the one the model was trained on].")
@click.option("--no-creep", is_flag=True, help="Switch the agent's creeping off.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Parallel simulations (one process each).")
@click.option("--force", is_flag=True, help="Redo the round, discarding its episodes.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@executor_options
def dagger_cmd(dataset: Path, checkpoint: Path, name: str, beta: float, seeds: int, seed: int, savi: Path | None,
               no_creep: bool, workers: int, force: bool, quiet: bool) -> None:
    """One DAgger round on DATASET's training routes: the model drives, the expert labels.

    At every recorded frame (2 Hz) the simulation is forked and SUMO's expert drives the ego
    on from that very state for 2 s; its positions become the frame's waypoint labels. With
    probability --beta per step the car follows the expert's waypoints instead of the
    model's. The forks make a round take a few times as long as
    `bevkit collect`. The episodes join training only with `bevkit train --dagger NAME`;
    tokenizers, the split and SAVi's frames stay the expert's. Resumable; rasterise the new
    episodes (`bevkit rasterize` again) and extract their slots before training a slots
    model on them.

    \b
    Example:
      bevkit dagger data/ds --checkpoint data/ds/carformer/attributes-cpu-reference/best.pt --workers 2
      bevkit train data/ds --representation attributes --preset cpu-reference --dagger d1 --name attributes-d1
    """
    from bevkit.stages.dagger_round import DaggerConfig, dagger
    from bevkit.cli.train import _errors

    if savi is not None and not savi.exists():
        raise UserError(f"{savi}: no such SAVi checkpoint")
    try:
        cfg = DaggerConfig(checkpoint=str(checkpoint), name=name, beta=beta, seeds=seeds, seed=seed,
                           creep=not no_creep, savi=str(savi) if savi else None)
        summary = dagger(dataset, cfg, workers=workers, force=force, progress=not quiet)
    except _errors() as e:
        raise UserError(str(e)) from None
    report(summary, "episode")
