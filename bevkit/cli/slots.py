"""`bevkit slots train | extract | eval | probe`"""
from __future__ import annotations

import json
from pathlib import Path

import click

from bevkit.cli.group import UserError, cli, config_from_options, config_options, executor_options, \
    plain_name_option, report, log_option, require_dataset, run_file_option, tensorboard_wanted
from bevkit.stages.base import StageResult
from bevkit.stores.dataset import Dataset


def _errors():
    from bevkit.stores.manifest import StageConflict
    from bevkit.stores.schema import SchemaError
    return (ValueError, StageConflict, SchemaError, FileNotFoundError)


@cli.group()
def slots() -> None:
    """SAVi object-centric slots: train the model, extract frozen slots, evaluate, probe."""


def _slot_train_config() -> type:
    from bevkit.slots.train import SlotTrainConfig
    return SlotTrainConfig


@slots.command("train")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--preset", help="SAVi size: light, base (the paper's), cpu (small, for CPU runs), cpu-fg (cpu, with "
                               "slot attention reading only the cells of non-black patches), cpu-colour (cpu-fg "
                               "comparing the cells by colour alone, with learned initial slots), cpu-colour-place "
                               "(cpu-colour whose slot latents also hold their vehicle's place) or "
                               "cpu-colour-fourier (an experiment: cpu-colour whose encoder also reads Fourier "
                               "features of the colour) [default: cpu].")
@click.option("--slots", "num_slots", type=click.IntRange(min=1), help="Number of slots [default: the preset's].")
@click.option("--resolution", type=click.IntRange(min=8), help="Input size [px] [default: the preset's].")
@click.option("--steps", type=click.IntRange(min=1), help="Optimiser steps [default: 3000].")
@click.option("--batch-size", type=click.IntRange(min=1), help="Clips per step [default: 32].")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), help="Peak learning rate [default: 4e-4].")
@click.option("--clip-length", type=click.IntRange(min=2),
              help="Frames per training clip, 0.5 s apart (the paper: 2) [default: 2]. Longer clips train the "
                   "predictor to carry each object in its slot for more than one step.")
@click.option("--bf16", is_flag=True, default=None, help="bfloat16 autocast on CPU (CUDA always uses mixed precision).")
@click.option("--seed", type=int, help="Random seed [default: 0].")
@config_options(_slot_train_config, "[slots.train]", "fg_weight=4 --set warmup=500")
@click.option("--name", callback=plain_name_option, default="default", show_default=True, help="Run name: DATASET/savi/NAME.")
@click.option("--bev", "bev_name", callback=plain_name_option, default="bev", show_default=True,
              help="BEV store to train on: DATASET/NAME.")
@click.option("--threads", type=click.IntRange(min=1),
              help="torch intra-op CPU threads [default: torch's]. On a CPU shared with other jobs use 1: "
                   "OpenMP threads spin waiting for busy cores.")
@click.option("--force", is_flag=True, help="Start over, discarding this run's checkpoints.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@log_option
def train_cmd(dataset: Path, preset: str | None, num_slots: int | None, resolution: int | None, steps: int | None,
              batch_size: int | None, lr: float | None, clip_length: int | None, bf16: bool | None,
              seed: int | None, config_file: Path | None, sets: tuple[str, ...], name: str, bev_name: str,
              threads: int | None, force: bool, quiet: bool, log_to: str) -> None:
    """Train SAVi on DATASET's SAVi input images (training split, 2-frame clips at 2 fps by default).
    Resumable: the same command continues from the last checkpoint. Ends with FG-ARI and mIoU
    on the test split. The options set the common keys; every other one (warmup, fg_weight,
    checkpoint_every, ...) goes through --set or --config, as in a pipeline's [slots.train]."""
    from bevkit.slots.train import SlotTrainConfig, train

    require_dataset(dataset)
    options = {"preset": preset, "num_slots": num_slots, "resolution": resolution, "steps": steps,
               "batch_size": batch_size, "lr": lr, "clip_length": clip_length, "bf16": bf16, "seed": seed}
    cfg = config_from_options(SlotTrainConfig, config_file, sets, options)
    tensorboard = tensorboard_wanted(log_to)
    if threads:
        import torch
        torch.set_num_threads(threads)
    try:
        result = train(dataset, cfg, name=name, bev_name=bev_name, force=force, progress=not quiet, log=click.echo,
                       tensorboard=tensorboard)
    except _errors() as e:
        raise UserError(str(e)) from None
    _print_eval(result)
    click.echo(f"checkpoint: {Dataset(dataset).savi_checkpoint(name)}")


@slots.command("extract")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--checkpoint", type=click.Path(path_type=Path), callback=run_file_option,
              help="SAVi checkpoint [default: DATASET/savi/default/best.pt].")
@click.option("--name", callback=plain_name_option, default="default", show_default=True, help="Slots store: DATASET/slots/NAME.")
@click.option("--bev", "bev_name", callback=plain_name_option, default="bev", show_default=True,
              help="BEV store to read: DATASET/NAME.")
@click.option("--batch-size", type=click.IntRange(min=1), default=64, show_default=True)
@click.option("--bf16", is_flag=True, help="bfloat16 autocast on CPU.")
@click.option("--force", is_flag=True, help="Re-extract everything.")
@click.option("--quiet", is_flag=True)
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Parallel processes, one episode each (1: this process, batched over every episode).")
@executor_options
def extract_cmd(dataset: Path, checkpoint: Path | None, name: str, bev_name: str, batch_size: int, bf16: bool,
                force: bool, quiet: bool, workers: int) -> None:
    """Run the frozen SAVi over every rasterised episode (each frame with its 2-frame
    context) and store the slots (frames x K x D) in DATASET/slots/NAME. The checkpoint's
    hash is recorded: slots of another checkpoint are never mixed in."""
    from bevkit.slots.extract import extract

    require_dataset(dataset)
    checkpoint = checkpoint or Dataset(dataset).savi_checkpoint()
    try:
        summary = extract(dataset, checkpoint, name=name, bev_name=bev_name, batch=batch_size, bf16=bf16,
                          force=force, progress=not quiet, workers=workers)
    except _errors() as e:
        raise UserError(str(e)) from None
    report(StageResult(summary.lines(), list(summary.errors or [])), "episode")


@slots.command("eval")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--checkpoint", type=click.Path(path_type=Path), callback=run_file_option,
              help="SAVi checkpoint [default: DATASET/savi/default/best.pt].")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="test", show_default=True)
@click.option("--clips", type=click.IntRange(min=1), default=256, show_default=True)
@click.option("--bev", "bev_name", callback=plain_name_option, default="bev", show_default=True,
              help="BEV store to read: DATASET/NAME.")
@click.option("--bf16", is_flag=True, help="Run SAVi under bfloat16 autocast on CPU, as `slots extract --bf16` does.")
@click.option("--out", type=click.Path(path_type=Path), help="Write the result as JSON here.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def eval_cmd(dataset: Path, checkpoint: Path | None, split: str, clips: int, bev_name: str, bf16: bool,
             out: Path | None, quiet: bool) -> None:
    """FG-ARI and mIoU of SAVi's reconstruction masks against the instance ids."""
    from bevkit.slots.train import evaluate
    from bevkit.stores.io import atomic_write_json

    require_dataset(dataset)
    checkpoint = checkpoint or Dataset(dataset).savi_checkpoint()
    if not checkpoint.exists():
        raise UserError(f"{checkpoint}: no such SAVi checkpoint (run `bevkit slots train` first)")
    try:
        result = evaluate(dataset, checkpoint, split=split, bev_name=bev_name, clips=clips, bf16=bf16,
                          progress=not quiet)
    except _errors() as e:
        raise UserError(str(e)) from None
    _print_eval(result)
    if out:
        atomic_write_json(out, result)


@slots.command("probe")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--checkpoint", type=click.Path(path_type=Path), callback=run_file_option,
              help="The SAVi the slots were extracted with [default: DATASET/savi/default/best.pt].")
@click.option("--slots-name", "--name", "slots_name", callback=plain_name_option, default="default",
              show_default=True, help="Slots store to probe: DATASET/slots/NAME.")
@click.option("--split-seed", type=int,
              help="Draw the route split afresh with this seed and split.json's shares [default: split.json as it is].")
@click.option("--alpha", type=click.FloatRange(min=0.0), default=1.0, show_default=True,
              help="Ridge penalty on the standardised latent.")
@click.option("--out", type=click.Path(path_type=Path),
              help="Write the figures as JSON here [default: DATASET/results/slots-probe-NAME.json].")
def probe_cmd(dataset: Path, checkpoint: Path | None, slots_name: str, split_seed: int | None, alpha: float,
              out: Path | None) -> None:
    """Linear probe from each object slot's latent (without its centroid and spread) to its
    vehicle's ego-frame x, y, heading (sin, cos) and speed: fitted on the training routes,
    R^2 on the held-out (val, test) routes, beside the goals of a good SAVi. A slot is paired
    with the vehicle its centroid lies on (within 2 m, one slot per vehicle); the stored slot of
    frame t has seen frame t - 1 through SAVi's predictor, so speed is read from that."""
    from bevkit.slots.probe import jsonable, lines, probe_dataset, result_path
    from bevkit.stores.io import atomic_write_json

    require_dataset(dataset)
    checkpoint = checkpoint or Dataset(dataset).savi_checkpoint()
    try:
        result = probe_dataset(dataset, checkpoint, slots_name, split_seed, alpha)
    except _errors() as e:
        raise UserError(str(e)) from None
    for line in lines(result):
        click.echo(line)
    out = out or result_path(dataset, slots_name)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, jsonable(result))
    click.echo(f"figures: {out}")


def _print_eval(r: dict) -> None:
    a, m = r["fg_ari"], r["miou"]
    click.echo(f"{r['split']} split, {r['frames']} frames: FG-ARI {a['mean']:.3f} +- {a['std']:.3f} (n={a['n']}), "
               f"mIoU {m['mean']:.3f} +- {m['std']:.3f}; {r['parameters']:,} parameters")


__all__ = ["slots", "json"]
