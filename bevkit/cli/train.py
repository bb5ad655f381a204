"""`bevkit train`: the CarFormer policy / world model."""
from __future__ import annotations

from pathlib import Path

import click

from bevkit.cli import UserError, cli, plain_name_option


def _errors():
    from bevkit.stores.manifest import StageConflict
    from bevkit.stores.schema import SchemaError
    return (ValueError, StageConflict, SchemaError, FileNotFoundError)


@cli.command("train")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--representation", type=click.Choice(["slots", "attributes", "bev"]), default="slots",
              show_default=True, help="Scene input: SAVi slots (needs a slots store), PlanT attribute vectors "
              "(from the recorded actors), or BEV as VQ-VAE codes (needs a VQ-VAE checkpoint).")
@click.option("--preset", default="quickstart", show_default=True,
              help="Model and optimisation sizes: quickstart (tiny, minutes on CPU), cpu-reference "
              "(learns on a ~10k-frame dataset in ~30 min on 2 CPU cores) or paper (distilgpt2 size, "
              "the paper's hyper-parameters, for a GPU).")
@click.option("--context", type=click.IntRange(1, 4), default=1, show_default=True, help="Time steps per sample.")
@click.option("--history", type=click.Choice(["all", "scene"]), default="all", show_default=True,
              help="With --context > 1, what a step sees of the earlier ones: all their tokens, or only "
              "their scene (no past speed or actions to copy).")
@click.option("--forecast", "horizon", type=click.IntRange(min=1), default=4, show_default=True,
              help="Forecast the scene at t + f (steps of 0.5 s).")
@click.option("--forecast-weight", type=click.FloatRange(min=0), help="alpha of the forecasting loss [default: 40].")
@click.option("--no-forecast", is_flag=True, help="Ablation: switch the forecasting loss off.")
@click.option("--no-gru", is_flag=True, help="Switch the GRU waypoint loss off.")
@click.option("--no-lm", is_flag=True, help="Switch the quantised-waypoint (LM) loss off.")
@click.option("--no-block-attention", is_flag=True, help="Ablation: plain causal attention.")
@click.option("--block", "block_members", metavar="MEMBERS",
              help="Comma-separated block members among target_point, light, speed, objects, route "
                   "[default: objects,route].")
@click.option("--init", type=click.Path(path_type=Path, exists=True, dir_okay=False),
              help="Initialise the backbone from a local GPT-2 / distilgpt2 state dict (.bin, .pt, "
                   ".safetensors; its hidden size and head count must match the preset, paper: distilgpt2), "
                   "or every weight from a CarFormer checkpoint of the same model and tokenizers (fine-tuning).")
@click.option("--warmup-epochs", type=click.FloatRange(min=0.0), help="Override the preset's learning-rate warm-up.")
@click.option("--epochs", type=click.IntRange(min=1), help="Override the preset's epochs.")
@click.option("--batch-size", type=click.IntRange(min=1), help="Per-process micro-batch (preset's by default).")
@click.option("--effective-batch", type=click.IntRange(min=1),
              help="Samples per optimizer step; gradients are accumulated over micro-batches and processes.")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), help="Peak learning rate (preset's by default).")
@click.option("--schedule", type=click.Choice(["cosine", "linear"]), help="Decay after warm-up [default: cosine].")
@click.option("--slots-name", callback=plain_name_option, default="default", show_default=True, help="Slots store: DATASET/slots/NAME.")
@click.option("--vqvae", type=click.Path(path_type=Path),
              help="bev: VQ-VAE checkpoint [default: DATASET/vqvae/default/checkpoint.pt].")
@click.option("--continuous-speed", is_flag=True,
              help="Add the exact speed [m/s] to the speed token's embedding (the paper: its k-means bin only).")
@click.option("--forecast-residual", is_flag=True,
              help="slots: forecast each slot's change from t, not the slot itself (Input-Copy is then "
                   "where the head starts).")
@click.option("--forecast-base", type=click.Choice(["copy", "kinematic"]), default=None,
              help="slots, with --forecast-residual and --slot-velocity: the forecast's change starts from each slot "
                   "as at t (copy), or moved at its velocity over the ground while the ego drives straight on at its "
                   "speed (kinematic) [default: copy].")
@click.option("--forecast-place-only", is_flag=True,
              help="slots, with --forecast-residual: the forecast moves and resizes each slot (centroid and "
                   "spread) and keeps its vector as at t; the head is still trained on the vector's change.")
@click.option("--forecast-standardise", is_flag=True,
              help="slots: the forecast's MSE in units of each slot dimension's spread over the training "
                   "samples, so where a slot is weighs as much as what it holds.")
@click.option("--scene-standardise", is_flag=True,
              help="slots: standardise each slot dimension (the training samples' mean and spread) before "
                   "the model sees it, so where a slot is counts as much as what it holds.")
@click.option("--slot-motion", is_flag=True,
              help="slots: give each slot's token how far its centroid moved since the frame before, so "
                   "the model can tell a standing queue from traffic moving off (needs a SAVi whose slots "
                   "carry their place, such as the cpu-colour preset's).")
@click.option("--slot-velocity", is_flag=True,
              help="slots: give each slot's token its velocity over the ground [m/s] (its centroid's change "
                   "with the ego's own move taken out), so a standing queue reads 0 while the ego drives, as "
                   "an attribute vector's speed does (needs slots that carry their place).")
@click.option("--blank-empty-slots", is_flag=True,
              help="slots: a slot that holds no single vehicle (its attention spread wide) reads as the "
                   "learned empty object, as an absent attribute object does (needs slots that carry their place).")
@click.option("--blank-duplicate-slots", is_flag=True,
              help="slots: an object slot within 1 m of a nearer one (SAVi's slots of colours absent from the "
                   "frame settle on vehicles other slots hold) reads as the learned empty object, so each "
                   "vehicle is one token (needs slots that carry their place).")
@click.option("--speed-dropout", type=click.FloatRange(0.0, 1.0, max_open=True), default=None, metavar="SHARE",
              help="Hide the ego's speed from this share of the training steps (a learned 'speed unknown' token), "
                   "so the model cannot just ask for the speed it has [default: 0].")
@click.option("--nearest-first", is_flag=True,
              help="slots: each step's slots nearest the ego first (by their centroid), as PlanT's objects, "
                   "instead of SAVi's order (needs slots that carry their place).")
@click.option("--slot-features", type=click.Choice(["all", "place"]),
              help="slots: what of each slot the model reads: the whole slot (all), or only where it is, its "
                   "attention centroid and spread (place), without the latent numbers [default: all].")
@click.option("--forecast-decoded", type=click.FloatRange(min=0.0), metavar="WEIGHT",
              help="slots: also score the forecast by the frozen SAVi decoder's masks (cross-entropy "
                   "against the true next slots' masks on vehicle pixels, what FG-ARI looks at), with this "
                   "weight [default: 0, off].")
@click.option("--forecast-decoded-pixels", type=click.Choice(["vehicles", "all"]), default=None,
              help="slots, with --forecast-decoded: score the vehicle pixels only, or every pixel (then a "
                   "forecast slot drawn wider than its vehicle costs) [default: vehicles].")
@click.option("--augment-shift", type=click.FloatRange(min=0.0), metavar="METRES",
              help="attributes: move the ego of half the training samples up to this far sideways, so the "
                   "model learns to steer back onto its path [default: 0, off].")
@click.option("--augment-turn", type=click.FloatRange(min=0.0), metavar="DEGREES",
              help="attributes: and turn it up to this much [default: 0].")
@click.option("--object-radius", type=click.FloatRange(min=0.0, min_open=True), metavar="METRES",
              help="attributes: vehicles within this distance are the model's objects [default: 30, PlanT's; "
                   "the data records 50].")
@click.option("--object-slots", callback=plain_name_option, metavar="SLOTS_NAME",
              help="attributes: read each object vector off the object slots of this slots store (centroid, "
                   "velocity over the ground, spread) instead of the simulator's actors: the attributes model's "
                   "path, fed what SAVi sees (needs slots that carry their place).")
@click.option("--slot-velocity-match", is_flag=True,
              help="With --slot-velocity or --object-slots: a slot whose own velocity is not known (its colour "
                   "just settled on the vehicle, or jumped) takes the one from the nearest object slot of the "
                   "frame before, of any colour.")
@click.option("--keep-standing", type=click.FloatRange(min=0.0, max=1.0, min_open=True), metavar="SHARE",
              help="Keep this share of the training samples in which the ego stands and stays standing "
                   "(most of a drive is waiting; the few start-offs teach when to go) [default: 1, all].")
@click.option("--dagger-standing", type=click.FloatRange(0.0, 1.0), metavar="SHARE",
              help="Keep this share of the DAgger rounds' samples in which the learner stands (their labels "
                   "mostly say 'move up': bench/dagger_labels.py) [default: 1, all].")
@click.option("--dagger", "dagger", callback=plain_name_option, multiple=True, metavar="ROUND",
              help="Add the learner-driven, expert-labelled episodes of this DAgger round (`bevkit dagger`) "
                   "to the training split; repeatable.")
@click.option("--bf16", is_flag=True, help="bfloat16 autocast on CPU (CUDA always uses mixed precision).")
@click.option("--workers", type=click.IntRange(min=0), help="DataLoader worker processes [default: 0].")
@click.option("--brake-repeat", type=click.IntRange(min=1), metavar="N",
              help="Put each training sample in which the ego moves and the expert's waypoints brake N times "
                   "into an epoch (the controller's brake rule) [default: 1, the data as recorded].")
@click.option("--threads", type=click.IntRange(min=1),
              help="torch intra-op CPU threads [default: torch's]. On a CPU shared with other jobs, 1 is "
                   "often much faster than one per core (OpenMP threads spin waiting for busy cores).")
@click.option("--seed", type=int, help="Random seed [default: 0].")
@click.option("--name", callback=plain_name_option, help="Run name: DATASET/carformer/NAME [default: REPRESENTATION-PRESET].")
@click.option("--force", is_flag=True, help="Start over, discarding this run's checkpoints.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def train_cmd(dataset: Path, representation: str, preset: str, context: int, history: str, horizon: int,
              forecast_weight: float | None, no_forecast: bool, no_gru: bool, no_lm: bool, no_block_attention: bool,
              block_members: str | None, init: Path | None, warmup_epochs: float | None, epochs: int | None, batch_size: int | None,
              effective_batch: int | None, lr: float | None, schedule: str | None, slots_name: str,
              vqvae: Path | None, continuous_speed: bool, forecast_residual: bool, forecast_base: str | None,
              forecast_place_only: bool, forecast_standardise: bool,
              scene_standardise: bool, slot_motion: bool, slot_velocity: bool, blank_empty_slots: bool,
              blank_duplicate_slots: bool, object_slots: str | None, slot_velocity_match: bool,
              speed_dropout: float | None, nearest_first: bool, slot_features: str | None,
              forecast_decoded: float | None, forecast_decoded_pixels: str | None, augment_shift: float | None, augment_turn: float | None, object_radius: float | None,
              keep_standing: float | None, dagger_standing: float | None, brake_repeat: int | None, dagger: tuple[str, ...], bf16: bool, workers: int | None,
              threads: int | None, seed: int | None, name: str | None, force: bool, quiet: bool) -> None:
    """Train CarFormer on DATASET's training split; keep the best validation-loss checkpoint.

    Each time step is the token sequence  g_x g_y l v | z_1..z_K | r_1 r_2 | q_1..q_2W
    (target point, light, speed, scene tokens, route vectors, waypoint tokens). The loss is
    L1 of the GRU waypoints + cross-entropy of the waypoint tokens + alpha x forecasting of
    the scene at t + f (MSE on slots / attribute vectors, cross-entropy on VQ-VAE codes).

    Writes DATASET/carformer/NAME/{best.pt, last.pt, metrics.jsonl, result.json}; the same
    command resumes from last.pt. Under `torchrun --nproc-per-node N bevkit train ...` it
    trains with DDP. Ends with validation waypoint L1 next to a constant-velocity baseline.

    \b
    Examples:
      bevkit train data/ds --representation attributes --preset cpu-reference
      bevkit train data/ds --representation slots --preset paper --init distilgpt2.bin
      bevkit train data/ds --representation slots --no-block-attention --name slots-noba
    """
    from bevkit.carformer.config import PRESETS, TrainConfig, run_dir
    from bevkit.carformer.train import train

    if not (dataset / "manifest.json").exists():
        raise UserError(f"{dataset} holds no bevkit dataset (no manifest.json)")
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}: use one of {', '.join(PRESETS)}")
    if no_forecast and forecast_weight:
        raise UserError("--no-forecast and --forecast-weight contradict each other")
    if forecast_standardise and representation != "slots":
        raise UserError(f"--forecast-standardise is for slots (a {representation} model's forecast has its own loss)")
    if scene_standardise and representation != "slots":
        raise UserError(f"--scene-standardise is for slots (a {representation} model's vectors are standardised "
                        f"by the dataset)")
    if nearest_first and representation != "slots":
        raise UserError(f"--nearest-first is for slots (a {representation} model's objects come nearest first)")
    if slot_motion and representation != "slots":
        raise UserError(f"--slot-motion is for slots (a {representation} model's vectors hold each vehicle's speed)")
    if slot_velocity and representation != "slots":
        raise UserError(f"--slot-velocity is for slots (a {representation} model's vectors hold each vehicle's speed)")
    if blank_empty_slots and representation != "slots":
        raise UserError(f"--blank-empty-slots is for slots (a {representation} model marks absent objects itself)")
    if slot_features and representation != "slots":
        raise UserError(f"--slot-features is for slots (a {representation} model has no slots)")
    if slot_features == "place" and scene_standardise:
        raise UserError("--slot-features place scales the place itself: drop --scene-standardise")
    if forecast_decoded and representation != "slots":
        raise UserError(f"--forecast-decoded is for slots (a {representation} model has no SAVi decoder)")
    if forecast_decoded_pixels and not (forecast_decoded and representation == "slots"):
        raise UserError("--forecast-decoded-pixels says which pixels --forecast-decoded scores: it needs "
                        "--forecast-decoded (slots)")
    if forecast_residual and representation != "slots":
        raise UserError(f"--forecast-residual is for slots (a {representation} model's objects are not kept in order)")
    if forecast_place_only and not (forecast_residual and representation == "slots"):
        raise UserError("--forecast-place-only keeps each slot's vector from t: it is for slots, with "
                        "--forecast-residual")
    if (augment_shift or augment_turn) and representation != "attributes":
        raise UserError(f"--augment-shift / --augment-turn are for attributes (a {representation} model's scene "
                        f"comes from a rendered image, which they do not move)")
    if blank_duplicate_slots and representation != "slots":
        raise UserError(f"--blank-duplicate-slots is for slots (a {representation} model has one object per vehicle)")
    if object_slots and representation != "attributes":
        raise UserError(f"--object-slots is for attributes (a {representation} model reads its own scene)")
    if dagger_standing is not None and not dagger:
        raise UserError("--dagger-standing thins the samples of DAgger rounds: name one with --dagger")
    if threads:
        import torch
        torch.set_num_threads(threads)
    members = None
    if block_members is not None:
        members = tuple(m.strip() for m in block_members.split(",") if m.strip())
    overrides = dict(
        representation=representation, context=context, history=history, forecast=horizon,
        forecast_weight=0.0 if no_forecast else forecast_weight, gru_weight=0.0 if no_gru else None,
        lm_weight=0.0 if no_lm else None, block_attention=not no_block_attention, block_members=members,
        init=str(init) if init else None, warmup_epochs=warmup_epochs, epochs=epochs, batch_size=batch_size,
        effective_batch=effective_batch,
        lr=lr, schedule=schedule, slots_name=slots_name, vqvae=str(vqvae) if vqvae else None, bf16=bf16 or None,
        continuous_speed=continuous_speed or None, forecast_residual=forecast_residual or None,
        forecast_base=forecast_base, forecast_place_only=forecast_place_only or None,
        forecast_standardise=forecast_standardise or None, scene_standardise=scene_standardise or None,
        slot_motion=slot_motion or None, slot_velocity=slot_velocity or None, nearest_first=nearest_first or None,
        slot_features=slot_features, blank_empty_slots=blank_empty_slots or None, speed_dropout=speed_dropout,
        blank_duplicate_slots=blank_duplicate_slots or None,
        forecast_decoded=forecast_decoded, forecast_decoded_pixels=forecast_decoded_pixels,
        augment_shift=augment_shift, augment_turn=augment_turn, keep_standing=keep_standing,
        object_radius=object_radius, object_slots=object_slots, slot_velocity_match=slot_velocity_match or None,
        dagger=dagger or None, dagger_standing=dagger_standing, brake_repeat=brake_repeat,
        workers=workers,
        seed=seed)
    try:
        cfg = TrainConfig.from_preset(preset, **overrides)
        if slot_velocity_match and not cfg.velocity_match_here:
            raise UserError("--slot-velocity-match acts on slot velocities: give --slot-velocity (slots) or "
                            "--object-slots (attributes)")
        if batch_size and not effective_batch and cfg.effective_batch % batch_size:
            cfg = TrainConfig.from_preset(preset, **{**overrides, "effective_batch": batch_size})
        result = train(dataset, cfg, name=name, force=force, progress=not quiet, log=click.echo)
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
    click.echo(f"checkpoint: {run_dir(dataset, result['name']) / 'best.pt'}")
