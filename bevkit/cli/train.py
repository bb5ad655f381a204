"""`bevkit train`: the CarFormer policy / world model.

The common choices are options; every other key of `TrainConfig` (`--list-keys`) is set with
`--set KEY=VALUE` or read from `--config FILE.toml`, the same keys as a pipeline's
[train.config], so the command and a pipeline record the same run identically."""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli.group import (UserError, cli, config_options, log_option, plain_name_option, require_dataset,
                              tensorboard_wanted)
from bevkit.pipeline_config import command_values
from bevkit.stores.dataset import Dataset


REPRESENTATIONS = ("slots", "attributes", "bev")


def _errors():
    from bevkit.stores.manifest import StageConflict
    from bevkit.stores.schema import SchemaError
    return (ValueError, StageConflict, SchemaError, FileNotFoundError)


def _train_config() -> type:
    from bevkit.carformer.config import TrainConfig
    return TrainConfig


@cli.command("train")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--representation", type=click.Choice(REPRESENTATIONS),
              help="Scene input: SAVi slots (needs a slots store), PlanT attribute vectors, or BEV as VQ-VAE "
                   "codes [default: slots].")
@click.option("--preset", help="Model and optimisation sizes: quickstart (tiny, minutes on CPU), cpu-reference "
                               "(~30 min on 2 CPU cores) or paper (distilgpt2 size, for a GPU) [default: quickstart].")
@config_options(_train_config, "[train.config]", "slots.velocity=true --set forecast_weight=0")
@click.option("--context", type=click.IntRange(1, 4), help="Time steps per sample [default: 1].")
@click.option("--forecast", "horizon", type=click.IntRange(min=1), help="Forecast the scene at t + f "
                                                                        "(steps of 0.5 s) [default: 4].")
@click.option("--epochs", type=click.IntRange(min=1), help="Override the preset's epochs.")
@click.option("--batch-size", type=click.IntRange(min=1), help="Per-process micro-batch (preset's by default).")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), help="Peak learning rate (preset's by default).")
@click.option("--init", type=click.Path(path_type=Path, exists=True),
              help="Start the backbone from a local GPT-2 / distilgpt2 state dict (.bin, .pt, .safetensors) or "
                   "Hugging Face GPT-2 folder (config.json of this model's sizes + model.safetensors or "
                   "pytorch_model.bin), or every weight from a CarFormer checkpoint of the same model and "
                   "tokenizers (fine-tuning).")
@click.option("--slots-name", callback=plain_name_option, help="slots: the slots store DATASET/slots/NAME "
                                                                "(the key slots.store) [default: default].")
@click.option("--dagger", "dagger", callback=plain_name_option, multiple=True, metavar="ROUND",
              help="Add the learner-driven, expert-labelled episodes of this DAgger round to the training split; "
                   "repeatable.")
@click.option("--threads", type=click.IntRange(min=1),
              help="torch CPU threads [default: torch's]; on a CPU shared with other jobs 1 is often faster.")
@click.option("--seed", type=int, help="Random seed [default: 0].")
@click.option("--name", callback=plain_name_option, help="Run name: DATASET/carformer/NAME [default: "
                                                          "REPRESENTATION-PRESET].")
@click.option("--force", is_flag=True, help="Start over, discarding this run's checkpoints.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@log_option
def train_cmd(dataset: Path, representation: str | None, preset: str | None, config_file: Path | None,
              sets: tuple[str, ...], context: int | None, horizon: int | None, epochs: int | None,
              batch_size: int | None, lr: float | None, init: Path | None, slots_name: str | None,
              dagger: tuple[str, ...], threads: int | None, seed: int | None, name: str | None, force: bool,
              quiet: bool, log_to: str) -> None:
    """Train CarFormer on DATASET's training split; keep the best validation-loss checkpoint.

    Each time step is the token sequence  g_x g_y l v | z_1..z_K | r_1 r_2 | q_1..q_2W
    (target point, light, speed, scene tokens, route vectors, waypoint tokens). The loss is
    L1 of the GRU waypoints + cross-entropy of the waypoint tokens + alpha x forecasting of
    the scene at t + f (MSE on slots / attribute vectors, cross-entropy on VQ-VAE codes).

    Writes DATASET/carformer/NAME/{best.pt, last.pt, metrics.jsonl, loss.png, result.json}; the same
    command resumes from last.pt. Under `torchrun --nproc-per-node N -m bevkit train ...` it
    trains with DDP. Ends with validation waypoint L1 next to a constant-velocity baseline.

    \b
    Examples:
      bevkit train data/ds --representation attributes --preset cpu-reference
      bevkit train data/ds --preset cpu-reference --set slots.velocity=true --set slots.nearest_first=true
      bevkit train data/ds --set block_attention=false --name slots-noba      # an ablation
      bevkit train data/ds --config my-run.toml --epochs 20
    """
    from bevkit.carformer.config import TrainConfig
    from bevkit.carformer.train import train

    require_dataset(dataset)
    options = {"representation": representation, "preset": preset, "context": context, "forecast": horizon,
               "epochs": epochs, "batch_size": batch_size, "lr": lr, "init": str(init) if init else None,
               "slots.store": slots_name, "dagger": list(dagger) or None, "seed": seed}
    try:
        values = command_values(TrainConfig, config_file, sets, options)
        if batch_size and "effective_batch" not in values:  # a micro-batch the preset's batch is no multiple of
            preset_batch = TrainConfig.from_values({"preset": values.get("preset", "quickstart")}).effective_batch
            if preset_batch % batch_size:
                values["effective_batch"] = batch_size
        cfg = TrainConfig.from_values(values)
        for text in sets:  # a key of another representation's table, asked for on this command line
            section = text.split(".", 1)[0]
            if section in REPRESENTATIONS and section != cfg.representation:
                raise ValueError(f"{text.split('=', 1)[0]} acts on {section} runs; this run's representation is "
                                 f"{cfg.representation}")
    except ValueError as e:
        raise UserError(str(e)) from None
    tensorboard = tensorboard_wanted(log_to)
    if threads:
        import torch
        torch.set_num_threads(threads)
    try:
        result = train(dataset, cfg, name=name, force=force, progress=not quiet, log=click.echo, tensorboard=tensorboard)
    except _errors() as e:
        raise UserError(str(e)) from None
    if not result:  # a DDP worker other than rank 0
        return
    v, cv = result["val"], result["constant_velocity"]
    click.echo(f"best epoch {result['best_epoch']}/{result['epochs']}: val loss {v['loss']:.4f}"
               + "".join(f", {k} {v[k]:.4f}" for k in ("gru", "lm", "forecast") if k in v))
    if "waypoint_l1" in v:
        click.echo(f"val waypoint L1 {v['waypoint_l1']:.3f} m (ADE {v['waypoint_ade']:.3f} m); constant velocity "
                   f"{cv['waypoint_l1']:.3f} m (ADE {cv['waypoint_ade']:.3f} m): "
                   + (f"{100 * gain:.1f}% lower" if (gain := result['l1_vs_constant_velocity']) >= 0
                      else f"{-100 * gain:.1f}% higher"))
    click.echo(f"checkpoint: {Dataset(dataset).carformer_checkpoint(result['name'])}")
