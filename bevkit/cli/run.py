"""`bevkit run PIPELINE.toml`"""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import StageFailed, UserError, check_output_dir, cli, executor_spec
from bevkit.failures import by_cause
from bevkit.stores.dataset import Dataset


@cli.command("run")
@click.argument("pipeline", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--from", "start", metavar="STAGE", help="Start at this stage (the ones before must be done).")
@click.option("--to", "stop", metavar="STAGE", help="Stop after this stage.")
@click.option("--force", "force", multiple=True, metavar="STAGE",
              help="Redo this stage (and so every later one) from scratch. Repeat for several.")
@click.option("--dataset", type=click.Path(path_type=Path), help="Dataset folder instead of the pipeline's.")
@click.option("--workers", type=click.IntRange(min=1), help="Parallel processes instead of the pipeline's.")
@click.option("--dry-run", is_flag=True, help="Validate and show what would run; write nothing.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
@click.option("--executor", type=click.Choice(["local", "ray"]), help="Where episodes run, instead of the "
                                                                      "pipeline's [executor] (see `collect --help`).")
@click.option("--ray-address", metavar="ADDR", help="The Ray cluster to join, instead of the pipeline's.")
def run(pipeline: Path, start: str | None, stop: str | None, force: tuple[str, ...], dataset: Path | None,
        workers: int | None, dry_run: bool, quiet: bool, executor: str | None, ray_address: str | None) -> None:
    """Run the stages of PIPELINE (a TOML file, see pipelines/) into its dataset folder.

    The whole file is checked before any work. A stage whose manifest entry matches its
    parameters and inputs is skipped; a stage whose parameters changed is redone, and so is
    every stage after it. An interrupted run resumes when the same command is run again.
    Ends with a table: stage, done / skipped / failed, time, key figures.
    """
    from bevkit.executor import using
    from bevkit.pipeline import PipelineError, Runner, load_pipeline, plan_table, results_table
    from bevkit.stores.manifest import StageConflict

    try:
        pipe = load_pipeline(pipeline)
        root = dataset or pipe.dataset
        if root is None:
            raise PipelineError(f"{pipeline}: no dataset folder (add dataset = \"...\" or pass --dataset)")
        if root.exists() and not root.is_dir():
            raise PipelineError(f"{root} exists and is not a folder")
        if root.is_dir() and any(root.iterdir()) and not Dataset(root).exists():
            raise PipelineError(f"{root} is not empty and holds no bevkit dataset; choose another dataset folder")
        runner = Runner(pipe, root, start, stop, force)
        steps = runner.plan()
    except (PipelineError, StageConflict) as e:
        raise UserError(str(e)) from None
    click.echo(f"pipeline {pipe.name} ({pipeline}) -> {root}")
    if dry_run:
        for line in plan_table(steps):
            click.echo(line)
        return
    check_output_dir(root)
    try:
        with using(executor_spec(executor, ray_address, default=pipe.executor)):
            results = runner.run(workers=workers or pipe.workers, progress=not quiet, echo=click.echo)
    except KeyboardInterrupt:
        _table(runner.results, results_table)
        raise
    _table(results, results_table)
    failed = [r for r in results if r.status == "failed"]
    if failed:
        r = failed[0]
        if r.traceback:
            click.echo(r.traceback.rstrip(), err=True)
        for line in by_cause(r.errors):
            click.echo(f"  {line}", err=True)
        raise StageFailed(f"stage {r.stage} failed: {r.figures} (work done so far is kept: "
                          f"the same command resumes)")


def _table(results, fmt) -> None:
    click.echo("")
    for line in fmt(results):
        click.echo(line)
