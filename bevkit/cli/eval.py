"""`bevkit eval drive | ...`: closed-loop evaluation (others add `forecast`, `timing` to the group:
`from bevkit.cli.eval import eval_group` and `@eval_group.command(...)`)."""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import UserError, WorkFailed, cli, config_from_options, config_options, executor_options, \
    plain_name_option, require_dataset, run_file_option
from bevkit.control import LATERAL
from bevkit.failures import TaskFailure, by_cause


def _errors():
    from bevkit.stores.manifest import StageConflict
    from bevkit.stores.schema import SchemaError
    return (ValueError, StageConflict, SchemaError, FileNotFoundError)


@cli.group("eval")
def eval_group() -> None:
    """Evaluate trained models: closed-loop driving (drive), forecast slots (forecast), per-step latency (timing)."""


def _drive_config() -> type:
    from bevkit.eval.drive import DriveConfig
    return DriveConfig


@eval_group.command("drive")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--policy", help="Registered policy: carformer (needs --checkpoint), expert, constant-velocity, or "
                               "expert-waypoints (the expert's own next waypoints through the agent's controller: "
                               "the ceiling the controller leaves to a learned policy) [default: carformer].")
@click.option("--checkpoint", type=click.Path(path_type=Path), help="CarFormer checkpoint (e.g. DATASET/carformer/NAME/best.pt), or "
                   "pretrained:NAME for a model shipped with bevkit (`bevkit models list`).")
@click.option("--benchmark", help="Named benchmark: sumo-longest6 (36 routes), sumo-longest6-lite (6), sumo-smoke (2) "
                                  "in SUMO; highway-4 (40), highway-4-lite (8) in highway-env [default: sumo-longest6].")
@click.option("--runs", type=click.IntRange(min=1),
              help="Repetitions of every route, each with its own traffic seed (the same for every policy) [default: 3].")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True, help="Parallel episodes (processes).")
@click.option("--no-creep", is_flag=True, help="Turn off creeping (the forced crawl after 12.5 s standing).")
@click.option("--video", is_flag=True, help="Write an MP4 of every rollout into DATASET/results/videos/.")
@click.option("--lateral", type=click.Choice(LATERAL),
              help="How the controller steers to its aim point: PlanT's turn PID, or pure pursuit (a shorter "
                   "aim point that follows junction turns more closely, see bench/route_tracking.py) [default: pid].")
@click.option("--savi", type=click.Path(path_type=Path), callback=run_file_option,
              help="SAVi checkpoint for slot policies (default: the one the slots store was extracted with).")
@click.option("--mode", type=click.Choice(["gru", "lm"]),
              help="CarFormer action head: GRU waypoints or greedy decoding of the waypoint tokens [default: gru].")
@click.option("--device", help="Torch device of the models [default: cpu].")
@click.option("--threads", type=click.IntRange(min=1),
              help="Torch threads per episode process (batch-1 inference: 1 is usually fastest on CPU) [default: 1].")
@config_options(_drive_config, "[eval] (benchmark, runs, creep)", "min_speed=3.0")
@click.option("--name", callback=plain_name_option, help="Variant name in the results (default: from policy, checkpoint and creeping).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@executor_options
def drive_cmd(dataset: Path, policy: str | None, checkpoint: Path | None, benchmark: str | None, runs: int | None,
              workers: int, no_creep: bool, video: bool, lateral: str | None, savi: Path | None, mode: str | None,
              device: str | None, threads: int | None, config_file: Path | None, sets: tuple[str, ...],
              name: str | None, quiet: bool) -> None:
    """Drive POLICY over a benchmark's routes in closed loop and score it with the expert's
    metrics (DS = RC x IS, CARLA leaderboard rules). Writes DATASET/results/drive-BENCHMARK-VARIANT
    .json / .md, and refreshes DATASET/results/drive-BENCHMARK.md / .png with every variant so far.
    Every key (`--list-keys`) goes through --set or --config too, e.g. min_speed."""
    from bevkit.agent.pretrained import checkpoint_file
    from bevkit.eval.drive import DriveConfig, drive_command, evaluate
    from bevkit.eval.report import write_results

    require_dataset(dataset)
    options = {"policy": policy, "checkpoint": str(checkpoint) if checkpoint else None, "benchmark": benchmark,
               "runs": runs, "creep": False if no_creep else None, "video": video or None, "lateral": lateral,
               "savi": str(savi) if savi else None, "mode": mode, "device": device, "threads": threads, "name": name}
    cfg = config_from_options(DriveConfig, config_file, sets, options)
    # a shipped model's name is resolved here: an unknown one is refused naming those there are
    if cfg.checkpoint is not None and not checkpoint_file(cfg.checkpoint).exists():
        raise UserError(f"{cfg.checkpoint}: no such checkpoint")
    try:
        result = evaluate(dataset, cfg, workers=workers, progress=not quiet,
                          command=drive_command(dataset, cfg, workers), log=lambda m: click.echo(m, err=True))
    except _errors() as e:
        raise UserError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    paths = write_results(dataset, result.to_dict())
    s = result.summary
    click.echo(f"{result.variant} on {cfg.benchmark}: DS {s['DS']['mean']:.1f} ± {s['DS']['std']:.1f}, "
               f"RC {s['RC']['mean']:.1f} ± {s['RC']['std']:.1f}, IS {s['IS']['mean']:.3f} ± {s['IS']['std']:.3f} "
               f"({s['runs']} runs, {s['episodes']} episodes, {result.wall_time:.0f} s)")
    for w in result.warnings:
        click.echo(f"warning: {w}", err=True)
    click.echo(f"results: {paths['json']}, {paths['markdown']}, {paths['plot']}")
    if s["errors"] == s["episodes"]:
        raise click.ClickException("every episode failed to run (see the messages above)")
    if s["errors"]:  # the figures above score them as not driven: the work asked for is not all done
        failed = [TaskFailure(f"{e['route_id']} run {e['run']}", e.get("error", "failed"))
                  for e in result.episodes if e["status"] != "ok"]
        raise WorkFailed([f"bevkit: error: {len(failed)} of {s['episodes']} episodes failed to run (the result "
                          f"above scores them 0, as the leaderboard scores a crashed route); run the same command "
                          f"again to drive them all:",
                          *("  " + line for line in by_cause(failed))])
