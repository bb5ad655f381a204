"""`bevkit train`: CarFormer on a dataset's training split, best validation loss kept.

AdamW with linear warm-up (in epochs) then cosine or linear decay, gradient-norm clipping,
gradient accumulation up to an effective batch, CUDA mixed precision, DDP under `torchrun`
(WORLD_SIZE set). Output: DATASET/carformer/NAME/{best.pt, last.pt, metrics.jsonl, result.json}.
Resumable at epoch boundaries from last.pt.
"""
from __future__ import annotations

import math
import os
import time
from contextlib import nullcontext
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from bevkit.carformer.baselines import constant_velocity, waypoint_ade, waypoint_l1
from bevkit.carformer.checkpoint import (check_compatible, code_version, init_model, init_sha, load_checkpoint,
                                        save_checkpoint, to_device)
from bevkit.carformer.config import TrainConfig, default_name
from bevkit.carformer.decoded import decoded_loss
from bevkit.carformer.loss import compute_loss
from bevkit.carformer.model import CarFormer, CarFormerConfig
from bevkit.data.carformer import CarFormerDataset
from bevkit.data.slot_features import DUPLICATE_GAP
from bevkit.precision import autocast
from bevkit.progress import progress_bar
from bevkit.raster.store import recorded_raster_config
from bevkit.slots.grid import ego_on_grid, metres_per_unit
from bevkit.slots.model import savi_for
from bevkit.slots.store import slot_geometry
from bevkit.stores.dataset import Dataset, train_record
from bevkit.stores.io import atomic_write_json
from bevkit.stores.jsonlog import MetricsLog, trim_log
from bevkit.stores.manifest import Manifest, prepare_stage
from bevkit.stores.names import remove_inside
from bevkit.stores.runs import CURVES, METRICS, TENSORBOARD
from bevkit.stores.schema import SchemaError
from bevkit.viz import loss_curves
from bevkit.vqvae import load_frozen_vqvae


RESUME_KEYS = ("epoch", "optimizer", "step", "best_val", "torch_rng")  # what last.pt holds beside the weights


def lr_at(step: int, total: int, warmup: int, cfg: TrainConfig) -> float:
    if step < warmup:
        return cfg.lr * (step + 1) / warmup
    t = min((step - warmup) / max(total - warmup, 1), 1.0)
    return cfg.lr * (0.5 * (1 + math.cos(math.pi * t)) if cfg.schedule == "cosine" else 1 - t)


def model_config(cfg: TrainConfig, ds: CarFormerDataset, vqvae=None, duplicate_gap: float = 0.0) -> CarFormerConfig:
    tk = ds.tokenizers
    if cfg.representation == "bev":
        num_objects, scene_dim = vqvae.config.grid ** 2, vqvae.config.codebook_size
    else:
        num_objects, scene_dim = int(ds.scene.shape[1]), int(ds.scene.shape[2])
    return CarFormerConfig(
        representation=cfg.representation, context=cfg.context, num_objects=num_objects, scene_dim=scene_dim,
        target_bins=tuple(tk["target_point"].bins), light_bins=tk["light"].bins[0], speed_bins=tk["speed"].bins[0],
        waypoint_bins=tuple(tk["waypoints"].bins), n_layer=cfg.n_layer, n_head=cfg.n_head, n_embd=cfg.n_embd,
        n_inner=cfg.n_inner, dropout=cfg.dropout, block_attention=cfg.block_attention,
        block_members=cfg.block_members, continuous_speed=cfg.continuous_speed,
        forecast_residual=cfg.residual, history=cfg.history,
        slot_features=cfg.slots.features if cfg.representation == "slots" else "all",
        slot_velocity=ds.cfg.slot_grid is not None and cfg.representation == "slots",
        blank_empty_slots=cfg.blank_slots, blank_duplicate_slots=duplicate_gap,
        forecast_place_only=cfg.place_only_forecast)


def _dist() -> tuple[int, int, int]:
    """(rank, local_rank, world) from torchrun's environment; (0, 0, 1) otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")), world


def train_loader(ds: CarFormerDataset, cfg: TrainConfig, shuffle: bool = True, rank: int = 0, world: int = 1):
    """(DataLoader, its sampler) as `train` reads the training split: batches of
    cfg.batch_size through `__getitems__`, cfg.loader_workers processes."""
    from torch.utils.data import DataLoader, DistributedSampler
    # DistributedSampler with world 1 is a seeded, per-epoch reshuffled permutation: the same
    # order after a resume, and one code path for one or many processes
    sampler = DistributedSampler(ds, num_replicas=world, rank=rank, shuffle=shuffle, seed=cfg.seed, drop_last=False)
    return DataLoader(ds, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.loader_workers,
                      collate_fn=ds.collate, persistent_workers=cfg.loader_workers > 0,
                      multiprocessing_context="fork" if cfg.loader_workers > 0 else None), sampler


def train(root: Path, cfg: TrainConfig, name: str | None = None, force: bool = False, progress: bool = True,
          log=print, tensorboard: bool = False) -> dict:
    """Train (or resume) CarFormer; returns the final result (best validation metrics and the
    constant-velocity baseline on the same samples). `tensorboard`: also log to TensorBoard
    (RUN/tensorboard/)."""
    root = Path(root)
    name = name or default_name(cfg)
    out = Dataset(root).carformer_dir(name)
    rank, local_rank, world = _dist()
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    main_proc = rank == 0
    if world > 1 and (cfg.effective_batch // cfg.batch_size) % world:
        raise ValueError(f"effective_batch / batch_size = {cfg.effective_batch // cfg.batch_size} micro-batches "
                         f"do not split over {world} processes")
    accum = cfg.effective_batch // (cfg.batch_size * world)

    sample = cfg.sample_config()
    duplicate_gap = 0.0  # [grid units] CarFormerConfig.blank_duplicate_slots
    so = cfg.slots
    if sample.representation == "slots" and (so.nearest_first or so.velocity or so.features == "place" or so.blank
                                             or so.forecast_place_only):
        check_slot_positions(root, so.store)
        grid = slot_grid(root, so.store)  # (ego y, ego x, metres per unit)
        if so.nearest_first:
            sample = replace(sample, slot_ego=grid[:2])
        if so.velocity:
            sample = replace(sample, slot_grid=grid)
        if so.blank:
            duplicate_gap = DUPLICATE_GAP / grid[2]
    if cfg.object_slots_here:
        check_slot_positions(root, cfg.object_slots_here)
        sample = replace(sample, slot_grid=slot_grid(root, cfg.object_slots_here), object_slots=cfg.object_slots_here)
    if cfg.velocity_match_here:
        sample = replace(sample, velocity_match=True)
    train_ds = CarFormerDataset(root, "train", sample, augment=cfg.augmentation(), keep_standing=cfg.keep_standing,
                                seed=cfg.seed, dagger=cfg.dagger, dagger_standing=cfg.dagger_standing,
                                brake_repeat=cfg.brake_repeat)
    val_ds = CarFormerDataset(root, "val", sample, tokenizers=train_ds.tokenizers)
    if len(train_ds) == 0 or len(val_ds) == 0:
        raise SchemaError(f"{root}: {len(train_ds)} training and {len(val_ds)} validation samples for context "
                          f"{cfg.context} and forecast {cfg.forecast}; need both > 0")
    standardise = cfg.slots.forecast_standardise and cfg.representation == "slots"
    fscale = forecast_scale(train_ds, cfg.residual).to(device) if standardise else None  # (D,), once per run
    decoded = decoded_loss(root, cfg, device)
    vqvae = None
    if cfg.representation == "bev":
        vqvae_path = Path(cfg.bev.vqvae) if cfg.bev.vqvae else Dataset(root).vqvae_checkpoint()
        vqvae = load_frozen_vqvae(vqvae_path, device)
        cfg = replace(cfg, bev=replace(cfg.bev, vqvae=str(vqvae_path.resolve())))
        train_ds.encode_bev(vqvae)
        val_ds.encode_bev(vqvae)
    mcfg = model_config(cfg, train_ds, vqvae, duplicate_gap)
    tokenizers = train_ds.tokenizers.to_json()
    params = {**cfg.params(), "model": mcfg.to_dict(), "tokenizers": tokenizers["fitted_on"],
              **({"dagger_rounds": Dataset(root).dagger_inputs(cfg.dagger)} if cfg.dagger else {}),
              # a run started from a checkpoint is another run when that checkpoint changes
              **({"init_sha": sha} if cfg.init and (sha := init_sha(Path(cfg.init))) else {})}
    torch.manual_seed(cfg.seed)
    model = CarFormer(mcfg).to(device)
    if cfg.init:  # before the run is recorded: an --init that does not fit is refused, nothing written
        init_model(model, mcfg, tokenizers, Path(cfg.init), log)
    last = out / "last.pt"
    # read once, before the run is recorded: a damaged one is refused with nothing written
    resume = load_checkpoint(last, needs=RESUME_KEYS)[1] if not force and last.exists() else None
    if main_proc:
        prepare_stage(root, train_record(name), params, force, lambda: remove_inside(root, out))
        out.mkdir(parents=True, exist_ok=True)
    if world > 1:
        torch.distributed.barrier()
    decay = [p for n, p in model.named_parameters() if p.dim() >= 2]  # no decay on biases, norms, gains
    no_decay = [p for n, p in model.named_parameters() if p.dim() < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.95),
                            fused=device.type == "cuda")
    scaler = torch.amp.GradScaler("cuda", enabled=device.type == "cuda" and not torch.cuda.is_bf16_supported())
    epoch, step, best = 0, 0, float("inf")
    if resume is not None:  # resume at the epoch boundary the last checkpoint recorded
        ck = resume
        check_compatible(ck, mcfg, tokenizers, last)
        model.load_state_dict(ck["state_dict"])
        opt.load_state_dict(ck["optimizer"])
        epoch, step, best = int(ck["epoch"]), int(ck["step"]), float(ck["best_val"])
        torch.set_rng_state(ck["torch_rng"])
    trainable = model.num_parameters()
    if main_proc:
        log(f"CarFormer {cfg.preset} ({cfg.representation}, K={mcfg.num_objects}, context {cfg.context}): "
            f"{trainable:,} trainable parameters, {mcfg.seq_len} tokens; {len(train_ds)} training / "
            f"{len(val_ds)} validation samples; device {device}, {world} process(es), "
            f"{accum} accumulation step(s), effective batch {cfg.effective_batch}"
            + (f"; resuming after epoch {epoch}" if epoch else ""))
    heads, weights = cfg.weights().heads(), cfg.weights()
    net = model
    if world > 1:  # heads switched off leave parameters without gradients: DDP must be told
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda"
                                                        else None, find_unused_parameters=len(heads) < 3)
    loader, sampler = train_loader(train_ds, cfg, True, rank, world)
    micro = len(loader)
    per_epoch = math.ceil(micro / accum)
    total, warmup = cfg.epochs * per_epoch, round(cfg.warmup_epochs * per_epoch)
    baseline = constant_velocity_baseline(val_ds) if main_proc else {}
    bev_params = recorded_bev_params(root, cfg) if main_proc else {}
    bar = progress_bar(total=total, initial=step, desc=f"train {name}", unit="step", enabled=progress and main_proc)
    if main_proc:  # rows of epochs after the checkpoint's: a kill before last.pt was saved
        trim_log(out / "metrics.jsonl", "epoch", epoch)
    logf = MetricsLog(out / METRICS, out / TENSORBOARD if tensorboard else None, resume_step=step) \
        if main_proc else None
    t0 = time.perf_counter()
    step_seconds = 0.0  # [s] in the epochs' batch loops: loading and optimizer steps, no validation or saving
    try:
        while epoch < cfg.epochs:
            model.train()
            sampler.set_epoch(epoch)
            sums: dict[str, float] = {}
            t_epoch = time.perf_counter()
            for i, batch in enumerate(loader):
                group = min(accum, micro - (i // accum) * accum)  # the last group of an epoch may be short
                if i % accum == 0:
                    for g in opt.param_groups:
                        g["lr"] = lr_at(step, total, warmup, cfg)
                b = to_device(batch, device, vqvae)
                sync = (i % accum == accum - 1) or i == micro - 1
                with (net.no_sync() if world > 1 and not sync else nullcontext()), autocast(device, cfg.bf16):
                    loss, parts = compute_loss(net(b, heads), b, weights, cfg.representation, fscale, decoded)
                    scaler.scale(loss / group).backward()
                parts["loss"] = float(loss.detach())
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + v
                if sync:
                    scaler.unscale_(opt)
                    gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                    scaler.step(opt)
                    scaler.update()
                    opt.zero_grad(set_to_none=True)
                    step += 1
                    bar.update(1)
                    bar.set_postfix(epoch=epoch + 1, **{k: f"{v:.3f}" for k, v in parts.items()})
            if device.type == "cuda":  # the last optimizer step's kernels may still be queued
                torch.cuda.synchronize(device)
            step_seconds += time.perf_counter() - t_epoch
            epoch += 1
            train_means = {k: v / micro for k, v in sums.items()}
            if main_proc:
                val = evaluate(model, val_ds, cfg, device, vqvae, forecast_scale=fscale, decoded=decoded)
                rec = {"epoch": epoch, "step": step, "lr": lr_at(step - 1, total, warmup, cfg),
                       "grad_norm": float(gnorm), "train": train_means, "val": val,
                       "time": time.perf_counter() - t0}
                logf.write(rec)
                logf.flush()
                extra = {"train_config": cfg.params(), "sample_config": asdict(sample), "tokenizers": tokenizers,
                         "version": code_version(), "epoch": epoch, "step": step, "val": val, **bev_params}
                if val["loss"] < best:
                    best = val["loss"]
                    save_checkpoint(Dataset(root).carformer_checkpoint(name), model, {**extra, "best_val": best})
                save_checkpoint(last, model, {**extra, "best_val": best, "optimizer": opt.state_dict(),
                                              "torch_rng": torch.get_rng_state()})
                bar.write(f"epoch {epoch}/{cfg.epochs}: train loss {train_means['loss']:.4f}, val loss "
                          f"{val['loss']:.4f}, val waypoint L1 {val.get('waypoint_l1', float('nan')):.3f} m"
                          + (" (best)" if val["loss"] == best else ""))
            if world > 1:
                torch.distributed.barrier()
    finally:
        bar.close()
        if logf:
            logf.close()
    if not main_proc:
        return {}
    _, ck = load_checkpoint(Dataset(root).carformer_checkpoint(name), needs=("epoch", "val"))
    result = {"name": name, "epochs": epoch, "steps": step, "trainable_parameters": trainable,
              "best_epoch": ck["epoch"], "val": ck["val"], "constant_velocity": baseline,
              "train_seconds_this_run": time.perf_counter() - t0, "step_seconds_this_run": step_seconds}
    if "waypoint_l1" in ck["val"]:
        result["l1_vs_constant_velocity"] = 1 - ck["val"]["waypoint_l1"] / baseline["waypoint_l1"]
    atomic_write_json(out / "result.json", result)
    loss_curves(out / METRICS, out / CURVES)
    # reload: other stages (e.g. SAVi training) may have written the manifest since we began
    m = Manifest.load(root)
    if m.stage(train_record(name)) is None:
        m.begin(train_record(name), params)
    m.complete(train_record(name), counts={"epochs": epoch, "steps": step, "parameters": trainable,
                                         "best_val_loss": ck["best_val"]})
    return result


def recorded_bev_params(root: Path, cfg: TrainConfig) -> dict:
    """slots / bev: the raster parameters of the BEV store the scene came from, so the
    closed-loop agent can check it rasterises the same way; {} where there is none."""
    if cfg.representation == "attributes":
        return {}
    try:
        return {"bev_params": recorded_raster_config(root, cfg.bev.store).params()}
    except (SchemaError, FileNotFoundError):
        return {}


def ego_on_slot_grid(root: Path, slots_name: str) -> tuple[float, float]:
    """The ego's (y, x) on the SAVi grid of slots/NAME, from its BEV store's geometry."""
    return ego_on_grid(*slot_geometry(root, slots_name))


def slot_grid(root: Path, slots_name: str) -> tuple[float, float, float]:
    """SampleConfig.slot_grid of slots/NAME: the ego's (y, x) on SAVi's grid and its metres per unit."""
    bev, res = slot_geometry(root, slots_name)
    return (*ego_on_grid(bev, res), metres_per_unit(bev, res))


def check_slot_positions(root: Path, slots_name: str) -> None:
    """The options that read each slot's centroid or spread (slots.nearest_first, .velocity,
    .features "place", .blank, .forecast_place_only; attributes.object_slots) need a SAVi that
    ends its slots with them."""
    if not savi_for(root, slots_name).config.slot_position:
        raise SchemaError(f"the slot-place options (slots.nearest_first, .velocity, .features 'place', .blank, "
                          f".forecast_place_only; attributes.object_slots) need slots "
                          f"that carry their place: the SAVi of slots/{slots_name} was trained without slot_position "
                          f"(use a preset such as cpu-colour)")


def _sample_rows(ds: CarFormerDataset, max_rows: int) -> np.ndarray:
    """At most max_rows of ds's sample rows, evenly spread."""
    return ds.index[np.linspace(0, len(ds.index) - 1, min(max_rows, len(ds.index))).astype(np.int64)]


def forecast_scale(ds: CarFormerDataset, residual: bool, max_rows: int = 20000) -> torch.Tensor:
    """(D,) the spread of each slot dimension's forecast target over ds's samples: of the slot
    at t + f, or of its change from t with `residual`; at least 1e-3."""
    rows = _sample_rows(ds, max_rows)
    target = ds.scene[rows + ds.cfg.forecast].astype(np.float64)  # (n, K, D)
    if residual:
        target = target - ds.scene[rows].astype(np.float64)
    return torch.from_numpy(np.maximum(target.reshape(-1, target.shape[-1]).std(axis=0), 1e-3).astype(np.float32))


@torch.inference_mode()
def evaluate(model: CarFormer, ds: CarFormerDataset, cfg: TrainConfig, device: torch.device, vqvae=None,
             batch_size: int = 256, forecast_scale: torch.Tensor | None = None, decoded=None) -> dict:
    """Validation loss (same weights as training) and waypoint errors of the GRU head at the
    last context step, over the whole split."""
    model.eval()
    weights, heads = cfg.weights(), cfg.weights().heads()
    sums: dict[str, float] = {}
    preds, targets, n = [], [], 0
    for s in range(0, len(ds), batch_size):
        b = to_device(ds.__getitems__(np.arange(s, min(s + batch_size, len(ds)))), device, vqvae)
        with autocast(device, cfg.bf16):
            o = model(b, heads)
            loss, parts = compute_loss(o, b, weights, cfg.representation, forecast_scale, decoded)
        m = b["target_point"].shape[0]
        for k, v in {**parts, "loss": float(loss)}.items():
            sums[k] = sums.get(k, 0.0) + v * m
        n += m
        if "waypoints" in o:
            preds.append(o["waypoints"][:, -1].float().cpu().numpy())
            targets.append(b["waypoints"][:, -1].float().cpu().numpy())
    out = {k: v / n for k, v in sums.items()}
    if preds:
        p, t = np.concatenate(preds), np.concatenate(targets)
        out.update(waypoint_l1=waypoint_l1(p, t), waypoint_ade=waypoint_ade(p, t))
    return out


def constant_velocity_baseline(ds: CarFormerDataset) -> dict:
    """The constant-velocity extrapolation's errors on the same samples (last context step)."""
    t = ds.index  # the last context step of every sample is the sample's own frame
    cv = constant_velocity(ds.speed_value[t], ds.waypoints.shape[1])
    return {"waypoint_l1": waypoint_l1(cv, ds.waypoints[t]), "waypoint_ade": waypoint_ade(cv, ds.waypoints[t])}
