"""CarFormer checkpoints (atomic, self-describing) and moving a dataset batch onto the model.

A checkpoint holds the model config and weights plus what inference needs to rebuild the
exact inputs: the sample config, the tokenizer set (JSON), the VQ-VAE path (bev), the training
config and the code version. Loading uses weights_only=True, so everything else is plain data.
"""
from __future__ import annotations

import hashlib
import subprocess
from dataclasses import replace
from pathlib import Path

import torch
from torch import Tensor

from bevkit import __version__
from bevkit.carformer.gpt2 import (check_folder_config, load_gpt2, read_folder, read_state_dict, state_dict_of,
                                   weight_file)
from bevkit.carformer.model import CarFormer, CarFormerConfig
from bevkit.stores.checkpoint import file_hash, save_model_checkpoint
from bevkit.stores.read import Unreadable, build_model, check_checkpoint, checkpoint_kind, load_torch, read_checkpoint
from bevkit.stores.schema import SchemaError

SCENE_FLOAT = ("scene", "scene_future")


def code_version() -> str:
    """bevkit's version plus `git describe` of the source tree when it is a checkout."""
    here = Path(__file__).resolve().parent
    try:
        desc = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=here, capture_output=True,
                              text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        desc = ""
    return f"{__version__}+{desc}" if desc else __version__


def save_checkpoint(path: str | Path, model: CarFormer, extra: dict | None = None) -> None:
    """{"config", "state_dict", **extra} written to a temp file and renamed into place."""
    save_model_checkpoint(path, model, extra)


def load_checkpoint(path: str | Path, map_location="cpu", needs: tuple[str, ...] = ()) -> tuple[CarFormer, dict]:
    """-> (model rebuilt from the checkpoint's own config, on map_location, eval mode; the dict).
    A file that is not a whole CarFormer checkpoint (with the keys `needs`) is refused in one
    line naming it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such CarFormer checkpoint")
    ckpt = read_checkpoint(path, "CarFormer", ("tokenizers", *needs))  # what driving needs; a resume asks more
    model = build_model(path, ckpt, "CarFormer", lambda c: CarFormer(CarFormerConfig.from_dict(c)))
    return model.to(map_location).eval(), ckpt


def to_device(batch: dict[str, Tensor], device: torch.device, vqvae=None) -> dict[str, Tensor]:
    """Dataset batch -> model inputs on `device`: scenes as float32 (slots are stored fp16),
    BEV frames (B, T, 8, H, W) uint8 turned into VQ-VAE codes (B, T, g*g) long (codes that a
    dataset encoded beforehand, `CarFormerDataset.encode_bev`, pass as they are)."""
    out = {}
    for k, v in batch.items():
        v = v.to(device, non_blocking=True)
        if k in SCENE_FLOAT:
            if vqvae is not None and v.dim() == 5:
                B, T = v.shape[:2]
                codes = vqvae.encode_codes(v.flatten(0, 1))  # (B*T, g, g)
                v = codes.reshape(B, T, -1).to(device)
            elif v.is_floating_point():
                v = v.float()
        out[k] = v
    return out


# what a fine-tune may change of the model it starts from: how outputs are used, not the weights
FINE_TUNE_MAY_CHANGE = ("forecast_place_only",)


def check_compatible(ck: dict, mcfg: CarFormerConfig, tokenizers: dict, path: Path,
                     may_change: tuple[str, ...] = ()) -> None:
    """Refuse to resume a checkpoint of another representation, model or tokenizer set (but for
    the config keys in `may_change`)."""
    theirs = ck["config"].get("representation")
    if theirs != mcfg.representation:
        raise ValueError(f"{path} is a {theirs} checkpoint, this run trains {mcfg.representation}; "
                         f"use another --name or --force")
    if ck.get("tokenizers", {}).get("fitted_on") != tokenizers["fitted_on"]:
        raise SchemaError(f"{path} was trained with another tokenizer set (refitted since?); use --force to start over")
    if replace(CarFormerConfig.from_dict(ck["config"]), **{k: getattr(mcfg, k) for k in may_change}) != mcfg:
        raise ValueError(f"{path} holds a model of another configuration; use another --name or --force")


def init_sha(path: Path) -> str | None:
    """What names an --init: the file's hash; a GPT-2 folder's, of its config.json and the
    weight file read from it (None where the folder has neither)."""
    if path.is_file():
        return file_hash(path)
    weights = weight_file(path)
    if not (path / "config.json").is_file() or weights is None:
        return None
    both = f"{file_hash(path / 'config.json')} {file_hash(weights)}"
    return hashlib.sha256(both.encode()).hexdigest()[:16]


def init_model(model: CarFormer, mcfg: CarFormerConfig, tokenizers: dict, path: Path, log) -> None:
    """Start from a CarFormer checkpoint of the same model and tokenizers (fine-tuning: every
    weight), from a GPT-2 / distilgpt2 state dict, or from a Hugging Face GPT-2 folder whose
    config.json has the model's sizes (the backbone only)."""
    if path.is_dir():
        config, weights = read_folder(path)
        check_folder_config(config, mcfg, path)  # before reading the weights
        state = read_state_dict(weights)
    elif path.suffix == ".safetensors" or not path.exists():
        state = read_state_dict(path)  # says what is wrong with a missing file
    else:
        ck = load_torch(path, "CarFormer")
        kind = checkpoint_kind(ck)
        if kind in ("SAVi", "VQ-VAE"):
            raise Unreadable(f"{path}: a {kind} checkpoint, where a CarFormer checkpoint or a "
                             f"GPT-2 state dict is needed - pass one of those")
        if kind == "CarFormer":
            check_checkpoint(path, ck, "CarFormer", ("epoch", "tokenizers"))
            check_compatible(ck, mcfg, tokenizers, path, may_change=FINE_TUNE_MAY_CHANGE)
            model.load_state_dict(ck["state_dict"])
            log(f"initialised every weight from CarFormer checkpoint {path} (epoch {ck.get('epoch')})")
            return
        state = state_dict_of(ck, path)
    try:
        report = load_gpt2(model, state)
    except ValueError as e:  # what is wrong with the weights, said of this file
        raise Unreadable(f"{path}: {e} - pass a CarFormer checkpoint or a GPT-2 / distilgpt2 state dict") from None
    log(f"initialised {len(report['loaded'])} backbone tensors from {path} "
        f"(not from it: {', '.join(report['skipped']) or 'none'})")
