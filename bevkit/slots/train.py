"""`bevkit slots train`: SAVi on the SAVi input images of the training split.

Adam with linear warm-up then cosine decay, gradient-norm clipping, 2-frame clips (0.5 s
apart, as in the paper). Checkpoints carry their config; `last.pt` makes training resumable;
the held-out evaluation (FG-ARI, mIoU on the test split) runs at the end. The run's files are
those of every trained run (`bevkit.stores.runs`): best.pt (the final step), last.pt,
metrics.jsonl, result.json.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from bevkit.metrics.objects import fg_ari_batch, masks_to_ids, miou_batch, summarise
from bevkit.precision import autocast
from bevkit.progress import progress_bar
from bevkit.slots.config import PRESETS, preset
from bevkit.slots.data import FrameBank
from bevkit.slots.model import SAVi, load_checkpoint, save_checkpoint
from bevkit.stores.dataset import Dataset, slots_train_record
from bevkit.stores.io import atomic_write_json, read_json
from bevkit.stores.jsonlog import MetricsLog, trim_log
from bevkit.stores.manifest import Manifest, omit_at_default, params_hash, prepare_stage
from bevkit.stores.names import remove_inside
from bevkit.stores.runs import BEST, CURVES, LAST, METRICS, RESULT, TENSORBOARD, adopt, run_file
from bevkit.stores.schema import SchemaError
from bevkit.viz import loss_curves

EVAL_BATCH = 32
VAL_CLIPS = 64  # clips of the periodic validation
LATER_KEYS = ("fg_weight",)  # options added after runs were recorded


def _key(default, help: str):
    """A field with its line of help (`bevkit slots train --list-keys` prints it)."""
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class SlotTrainConfig:
    """The keys of `bevkit slots train` (--set, --config) and of a pipeline's [slots.train]."""
    preset: str = _key("cpu", "SAVi size: light, base, cpu, cpu-fg, cpu-colour, cpu-colour-place, cpu-colour-fourier")
    num_slots: int | None = _key(None, "number of slots [default: the preset's]")
    resolution: int | None = _key(None, "input size [px] [default: the preset's]")
    steps: int = _key(3000, "optimiser steps")
    batch_size: int = _key(32, "clips per step")
    lr: float = _key(4e-4, "peak learning rate (linear warm-up, then cosine decay)")
    warmup: int = _key(200, "warm-up steps")
    grad_clip: float = _key(0.05, "gradient-norm clipping (the paper's)")
    clip_length: int = _key(2, "frames per training clip, 0.5 s apart")
    fg_weight: float = _key(1.0, "loss weight of the non-black (vehicle) pixels; the background's is 1")
    seed: int = _key(0, "random seed")
    bf16: bool = _key(False, "bfloat16 autocast on CPU (CUDA always uses mixed precision)")
    eval_clips: int = _key(256, "clips of the final evaluation (FG-ARI, mIoU)")
    checkpoint_every: int = _key(250, "steps between last.pt saves and a validation FG-ARI in metrics.jsonl")

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown SAVi preset {self.preset!r}: use one of {', '.join(PRESETS)}")
        for name in ("steps", "batch_size", "clip_length", "eval_clips", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.fg_weight < 1:
            raise ValueError(f"fg_weight must be >= 1, got {self.fg_weight}")
        if self.lr <= 0 or self.grad_clip <= 0 or self.warmup < 0:
            raise ValueError("lr and grad_clip must be > 0, warmup >= 0")
        if self.num_slots is not None and self.num_slots < 1:
            raise ValueError(f"num_slots must be >= 1, got {self.num_slots}")
        self.model_config()  # the SAVi configuration it asks for must exist

    def model_config(self):
        return preset(self.preset, num_slots=self.num_slots, resolution=self.resolution)

    def params(self) -> dict:
        """What decides the result (the manifest compares these): not how often it is saved."""
        p = asdict(self)
        p.pop("checkpoint_every")
        return omit_at_default(p, self, LATER_KEYS)


RESUME_KEYS = ("optimizer", "step", "rng", "torch_rng")  # what last.pt holds beside the weights


def lr_at(step: int, cfg: SlotTrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def train_step(model, opt: torch.optim.Optimizer, video: torch.Tensor, step: int,
               cfg: SlotTrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """One optimiser step on `video` at schedule position `step` -> (loss, gradient norm)."""
    for g in opt.param_groups:
        g["lr"] = lr_at(step, cfg)
    with autocast(video.device, cfg.bf16):
        loss, _ = model.loss(video, cfg.fg_weight)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    opt.step()
    return loss, gnorm


def _device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def train(root: Path, cfg: SlotTrainConfig, name: str = "default", bev_name: str = "bev", force: bool = False,
          progress: bool = True, log=print, tensorboard: bool = False) -> dict:
    """Train (or resume) SAVi; returns the final evaluation. `tensorboard`: also log to
    TensorBoard (RUN/tensorboard/)."""
    root = Path(root)
    out = Dataset(root).savi_dir(name)
    model_cfg = cfg.model_config()
    params = {**cfg.params(), "bev": bev_name, "model": model_cfg.to_dict()}
    done = Manifest.load(root).stage(slots_train_record(name))
    if not force and done and done["status"] == "complete" and done["params_hash"] == params_hash(params) \
            and run_file(out, RESULT).exists():
        # finished before: rewriting best.pt would change the hash its slots were extracted with
        return read_json(run_file(out, RESULT))
    # the frames first: a dataset without them refuses the run before it is recorded
    bank = FrameBank(root, "train", model_cfg.resolution, bev_name)
    try:
        val_bank = FrameBank(root, "val", model_cfg.resolution, bev_name, with_instances=True)
    except SchemaError:
        val_bank = None  # no val routes in a tiny dataset
    last = out / LAST
    if not force and last.exists():  # a damaged one: refused before the run is recorded
        load_checkpoint(last, needs=RESUME_KEYS)
    manifest = prepare_stage(root, slots_train_record(name), params, force, lambda: remove_inside(root, out))
    out.mkdir(parents=True, exist_ok=True)
    device = _device()
    torch.manual_seed(cfg.seed)
    model = SAVi(model_cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    step = 0
    if last.exists():  # resume exactly where the last checkpoint left off
        model, ck = load_checkpoint(last, map_location=device, needs=RESUME_KEYS)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
    log(f"SAVi {cfg.preset}: {model.num_parameters():,} parameters, {model_cfg.num_slots} slots, "
        f"{model_cfg.resolution} px; {len(bank)} training frames; device {device}")
    bar = progress_bar(total=cfg.steps, initial=step, desc="slots train", unit="step", enabled=progress)
    trim_log(adopt(out, METRICS), "step", step)  # rows past last.pt's step: a kill before it was saved
    logf = MetricsLog(out / METRICS, out / TENSORBOARD if tensorboard else None, resume_step=step)
    t0, every = time.perf_counter(), cfg.checkpoint_every
    try:
        model.train()
        while step < cfg.steps:
            video = bank.sample(rng, cfg.batch_size, cfg.clip_length).to(device, non_blocking=True)
            loss, gnorm = train_step(model, opt, video, step, cfg)
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.5f}")
            if step % 10 == 0:
                logf.write({"step": step, "loss": loss.item(), "grad_norm": float(gnorm), "lr": lr_at(step, cfg),
                            "time": time.perf_counter() - t0})
            if step % every == 0 or step == cfg.steps:
                if val_bank is not None:  # a learning curve in object terms, not only the loss
                    ev = evaluate_model(model, val_bank, VAL_CLIPS)
                    logf.write({"step": step, "val_fg_ari": ev["fg_ari"]["mean"], "val_miou": ev["miou"]["mean"]})
                    bar.set_postfix(loss=f"{loss.item():.5f}", val_fg_ari=f"{ev['fg_ari']['mean']:.3f}")
                logf.flush()
                save_checkpoint(last, model, {"optimizer": opt.state_dict(), "step": step,
                                              "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                                              "train": cfg.params()})
    finally:
        bar.close()
        logf.close()
    save_checkpoint(out / BEST, model, {"step": step, "train": cfg.params(), "bev": bev_name})
    result = evaluate(root, out / BEST, bev_name=bev_name, clips=cfg.eval_clips)
    result["train_seconds_this_run"] = time.perf_counter() - t0
    atomic_write_json(out / RESULT, result)
    loss_curves(out / METRICS, out / CURVES)
    manifest.complete(slots_train_record(name), counts={"steps": step, "parameters": model.num_parameters(),
                                                "fg_ari": result["fg_ari"]["mean"], "miou": result["miou"]["mean"]})
    return result


def _eval_bank(root: Path, split: str, resolution: int, bev_name: str) -> "FrameBank":
    try:
        return FrameBank(root, split, resolution, bev_name, with_instances=True)
    except SchemaError:
        if split != "test":
            raise
        return FrameBank(root, "val", resolution, bev_name, with_instances=True)  # tiny datasets: no test routes


@torch.inference_mode()
def evaluate_model(model, bank: FrameBank, clips: int = 256, bf16: bool = False, progress: bool = False) -> dict:
    """FG-ARI and mIoU of the reconstructions' masks (argmax over slots) against the instance
    ids, over both frames of `clips` evenly spread 2-frame clips of the bank (bf16: under
    bfloat16 autocast on CPU, to see what it costs in the metrics)."""
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    starts = bank.clip_starts[np.unique(np.linspace(0, len(bank.clip_starts) - 1, clips).round().astype(int))]
    aris, mious = [], []
    bar = progress_bar(total=len(starts), desc="slots eval", unit="clip", enabled=progress)
    for i in range(0, len(starts), EVAL_BATCH):
        s = starts[i:i + EVAL_BATCH]
        bar.update(len(s))
        with autocast(device, bf16):
            out = model(bank.clips(s).to(device))
        pred = masks_to_ids(out["masks"].float().cpu())  # (B, T, h, w)
        gt = bank.instances[s[:, None] + np.arange(2)[None, :]]
        aris.append(fg_ari_batch(gt.reshape(-1, *gt.shape[2:]), pred.reshape(-1, *pred.shape[2:])))
        mious.append(miou_batch(gt.reshape(-1, *gt.shape[2:]), pred.reshape(-1, *pred.shape[2:])))
    bar.close()
    model.train(was_training)
    return {"clips": int(len(starts)), "frames": int(2 * len(starts)),
            "fg_ari": summarise(np.concatenate(aris)), "miou": summarise(np.concatenate(mious))}


def evaluate(root: Path, checkpoint: Path, split: str = "test", bev_name: str = "bev", clips: int = 256,
             bf16: bool = False, progress: bool = False) -> dict:
    """evaluate_model on `split` (the test split; val when a tiny dataset has no test routes)."""
    model, _ = load_checkpoint(checkpoint, map_location=_device())
    bank = _eval_bank(Path(root), split, model.config.resolution, bev_name)
    split = bank.split
    return {"split": split, **evaluate_model(model, bank, clips, bf16, progress), "bf16": bf16, "parameters": model.num_parameters(),
            "config": model.config.to_dict()}
