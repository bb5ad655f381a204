"""`bevkit eval drive | ...`: closed-loop evaluation (others add `forecast`, `timing` to the group:
`from bevkit.cli.eval import eval_group` and `@eval_group.command(...)`)."""
from __future__ import annotations

import shlex
from pathlib import Path

import click

from bevkit.cli.group import UserError, cli, plain_name_option, require_dataset
from bevkit.control import LATERAL


def _errors():
    from bevkit.stores.manifest import StageConflict
    from bevkit.stores.schema import SchemaError
    return (ValueError, StageConflict, SchemaError, FileNotFoundError)


@cli.group("eval")
def eval_group() -> None:
    """Evaluate trained models: closed-loop driving (drive), forecast slots (forecast), per-step latency (timing)."""


@eval_group.command("drive")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--policy", default="carformer", show_default=True,
              help="Registered policy: carformer (needs --checkpoint), expert, constant-velocity, or "
                   "expert-waypoints (the expert's own next waypoints through the agent's controller: "
                   "the ceiling the controller leaves to a learned policy).")
@click.option("--checkpoint", type=click.Path(path_type=Path), help="CarFormer checkpoint (e.g. DATASET/carformer/NAME/best.pt).")
@click.option("--benchmark", default="sumo-longest6", show_default=True, help="Named benchmark: sumo-longest6 (36 routes), sumo-longest6-lite (6), sumo-smoke (2).")
@click.option("--runs", type=click.IntRange(min=1), default=3, show_default=True,
              help="Repetitions of every route, each with its own traffic seed (the same for every policy).")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True, help="Parallel episodes (processes).")
@click.option("--no-creep", is_flag=True, help="Turn off creeping (the forced crawl after 12.5 s standing).")
@click.option("--video", is_flag=True, help="Write an MP4 of every rollout into DATASET/results/videos/.")
@click.option("--lateral", type=click.Choice(LATERAL), default="pid", show_default=True,
              help="How the controller steers to its aim point: PlanT's turn PID, or pure pursuit (a shorter "
                   "aim point that follows junction turns more closely, see bench/route_tracking.py).")
@click.option("--savi", type=click.Path(path_type=Path),
              help="SAVi checkpoint for slot policies (default: the one the slots store was extracted with).")
@click.option("--mode", type=click.Choice(["gru", "lm"]), default="gru", show_default=True,
              help="CarFormer action head: GRU waypoints or greedy decoding of the waypoint tokens.")
@click.option("--min-speed", type=click.FloatRange(min=0), default=5.0, show_default=True,
              help="constant-velocity: speed floor [m/s] (the ego starts at rest).")
@click.option("--device", default="cpu", show_default=True, help="Torch device of the models.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="Torch threads per episode process (batch-1 inference: 1 is usually fastest on CPU).")
@click.option("--name", callback=plain_name_option, help="Variant name in the results (default: from policy, checkpoint and creeping).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def drive_cmd(dataset: Path, policy: str, checkpoint: Path | None, benchmark: str, runs: int, workers: int,
              no_creep: bool, video: bool, lateral: str, savi: Path | None, mode: str, min_speed: float,
              device: str, threads: int, name: str | None, quiet: bool) -> None:
    """Drive POLICY over a benchmark's routes in closed loop and score it with the expert's
    metrics (DS = RC x IS, CARLA leaderboard rules). Writes DATASET/results/drive-BENCHMARK-VARIANT
    .json / .md, and refreshes DATASET/results/drive-BENCHMARK.md / .png with every variant so far."""
    from bevkit.eval.drive import DriveConfig, evaluate
    from bevkit.eval.report import write_results

    require_dataset(dataset)
    if checkpoint is not None and not checkpoint.exists():
        raise UserError(f"{checkpoint}: no such checkpoint")
    # the canonical command line that reproduces these numbers (printed into the report)
    args = [str(dataset), "--policy", policy] + (["--checkpoint", str(checkpoint)] if checkpoint else []) + \
        ["--benchmark", benchmark, "--runs", str(runs), "--workers", str(workers)] + \
        (["--no-creep"] if no_creep else []) + (["--lateral", lateral] if lateral != "pid" else []) + \
        (["--savi", str(savi)] if savi else []) + \
        (["--mode", mode] if mode != "gru" else []) + \
        (["--min-speed", f"{min_speed:g}"] if policy == "constant-velocity" and min_speed != 5.0 else []) + \
        (["--threads", str(threads)] if threads != 1 else []) + (["--name", name] if name else [])
    command = "bevkit eval drive " + " ".join(shlex.quote(a) for a in args)
    try:
        cfg = DriveConfig(policy=policy, checkpoint=str(checkpoint) if checkpoint else None,
                          savi=str(savi) if savi else None, benchmark=benchmark, runs=runs, creep=not no_creep,
                          video=video, device=device, mode=mode, min_speed=min_speed, name=name,
                          threads=threads, lateral=lateral)
        result = evaluate(dataset, cfg, workers=workers, progress=not quiet, command=command,
                          log=lambda m: click.echo(m, err=True))
    except _errors() as e:
        raise UserError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    paths = write_results(dataset, result.to_dict())
    s = result.summary
    click.echo(f"{result.variant} on {benchmark}: DS {s['DS']['mean']:.1f} ± {s['DS']['std']:.1f}, "
               f"RC {s['RC']['mean']:.1f} ± {s['RC']['std']:.1f}, IS {s['IS']['mean']:.3f} ± {s['IS']['std']:.3f} "
               f"({s['runs']} runs, {s['episodes']} episodes, {result.wall_time:.0f} s)")
    for w in result.warnings:
        click.echo(f"warning: {w}", err=True)
    click.echo(f"results: {paths['json']}, {paths['markdown']}, {paths['plot']}")
    if s["errors"] == s["episodes"]:
        raise click.ClickException("every episode failed to run (see the messages above)")
