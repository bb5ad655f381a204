"""`bevkit eval forecast` (slot forecasting decoded by the frozen SAVi) and `bevkit eval timing`."""
from __future__ import annotations

import shlex
from pathlib import Path

import click

from bevkit.cli.group import UserError, require_dataset, run_file_option
from bevkit.cli.eval import _errors, eval_group
from bevkit.stores.dataset import Dataset


@eval_group.command("forecast")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--checkpoint", type=click.Path(path_type=Path), required=True,
              help="A slots CarFormer checkpoint trained with forecasting (DATASET/carformer/NAME/best.pt).")
@click.option("--savi", type=click.Path(path_type=Path), callback=run_file_option,
              help="The SAVi checkpoint its slots came from [default: found among DATASET/savi/*/best.pt by hash].")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="test", show_default=True)
@click.option("--samples", type=click.IntRange(min=1), default=256, show_default=True,
              help="Evenly spread samples of the split.")
@click.option("--overlays", type=click.IntRange(min=0), default=8, show_default=True,
              help="R/G/B overlay pictures (truth, SAVi, forecast) to draw.")
@click.option("--quiet", is_flag=True, help="No progress bar; print only the paired difference and the files.")
def forecast_cmd(dataset: Path, checkpoint: Path, savi: Path | None, split: str, samples: int, overlays: int,
                 quiet: bool) -> None:
    """FG-ARI and mIoU of CarFormer's forecast slots at t+f (f: the checkpoint's horizon),
    decoded by the frozen SAVi decoder, beside Input-Copy (the slots of t) and SAVi on the true
    frame t+f, as in the paper's forecasting table. Writes DATASET/results/forecast-NAME.json /
    .md and an R/G/B overlay PNG (red truth, green SAVi, blue forecast)."""
    from bevkit.eval.forecast import evaluate_forecast, markdown, overlay_png
    from bevkit.stores.io import atomic_write_bytes, atomic_write_json

    require_dataset(dataset)
    if not checkpoint.exists():
        raise UserError(f"{checkpoint}: no such checkpoint")
    try:
        result = evaluate_forecast(dataset, checkpoint, savi, split=split, samples=samples, keep_overlays=overlays,
                                   progress=not quiet)
    except (*_errors(), KeyError) as e:
        raise UserError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    command = "bevkit eval forecast " + " ".join(shlex.quote(a) for a in (
        [str(dataset), "--checkpoint", str(checkpoint)] + (["--savi", str(savi)] if savi else []) +
        ["--split", split, "--samples", str(samples)]))
    path = lambda suffix: Dataset(dataset).forecast_result(checkpoint.parent.name, result["horizon"], split, suffix)  # noqa: E731
    pics = result.pop("overlays")
    result["command"] = command
    atomic_write_json(path(".json"), result)
    atomic_write_bytes(path(".md"), markdown(result, command).encode())
    f = result["horizon"]
    rows = {} if quiet else result["rows"]
    for row, m in rows.items():
        click.echo(f"{row:18s} FG-ARI t+{f} {m['fg_ari']['mean']:.3f}  mIoU t+{f} {m['miou']['mean']:.3f}")
    d = result["vs_input_copy"]
    click.echo(f"CarFormer - Input-Copy, paired (± s.e.): FG-ARI {d['fg_ari']['mean']:+.3f} ± {d['fg_ari']['se']:.3f}, "
               f"mIoU {d['miou']['mean']:+.3f} ± {d['miou']['se']:.3f} over {d['fg_ari']['n']} samples")
    if pics:
        png = overlay_png(pics, path('.png'))
        if not quiet:
            click.echo(f"overlay: {png}")
    click.echo(f"results: {path('.json')}, {path('.md')}")


@eval_group.command("timing")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--checkpoint", "checkpoints", type=click.Path(path_type=Path), multiple=True, required=True,
              help="CarFormer checkpoint(s); repeat to put several variants in one table.")
@click.option("--savi", type=click.Path(path_type=Path), callback=run_file_option,
              help="SAVi checkpoint for slots models [default: by hash].")
@click.option("--frames", type=click.IntRange(min=5), default=40, show_default=True, help="Frames timed per part.")
@click.option("--lm", is_flag=True, help="Also time greedy LM decoding of the waypoint tokens.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="Torch threads: 1, as each closed-loop episode process runs (batch 1 gains nothing from more).")
@click.option("--quiet", is_flag=True, help="No progress bar; print only the files written, not the table.")
def timing_cmd(dataset: Path, checkpoints: tuple[Path, ...], savi: Path | None, frames: int, lm: bool,
               threads: int, quiet: bool) -> None:
    """Per-step latency (batch 1) of rasterising, SAVi and CarFormer as the closed-loop agent
    runs them, with parameter counts, as in the paper's timing table. Writes
    DATASET/results/timing.json / .md."""
    from bevkit.eval.timing import markdown, measure
    from bevkit.progress import progress_bar
    from bevkit.stores.io import atomic_write_bytes, atomic_write_json

    require_dataset(dataset)
    for ck in checkpoints:  # all of them before any is timed
        if not ck.exists():
            raise UserError(f"{ck}: no such checkpoint")
    rows, bar = [], progress_bar(total=len(checkpoints), desc="eval timing", unit="model", enabled=not quiet)
    for ck in checkpoints:
        try:
            rows.append(measure(dataset, ck, savi, frames=frames, lm=lm, threads=threads))
        except (*_errors(), KeyError) as e:
            raise UserError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
        bar.update(1)
    bar.close()
    command = "bevkit eval timing " + " ".join(shlex.quote(a) for a in (
        [str(dataset)] + [x for ck in checkpoints for x in ("--checkpoint", str(ck))] +
        (["--savi", str(savi)] if savi else []) + ["--frames", str(frames)] + (["--lm"] if lm else []) +
        (["--threads", str(threads)] if threads != 1 else [])))
    atomic_write_json(Dataset(dataset).timing_result(), {"command": command, "rows": rows})
    text = markdown(rows, command)
    atomic_write_bytes(Dataset(dataset).timing_result(".md"), text.encode())
    click.echo(f"results: {Dataset(dataset).timing_result()}, {Dataset(dataset).timing_result('.md')}" if quiet else text)
