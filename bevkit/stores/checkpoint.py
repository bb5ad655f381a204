"""Model checkpoints, one format for every model (SAVi, CarFormer, VQ-VAE): a torch file
{"config": model.config.to_dict(), "state_dict": ..., **extra}, written atomically, so a
crash mid-save never leaves a half-written checkpoint where a resume would read it."""
from __future__ import annotations

import os
from pathlib import Path

import torch

from bevkit.stores.io import atomic_file, file_hash  # noqa: F401 (file_hash: where model code looks for it)


def save_model_checkpoint(path: str | Path, model: torch.nn.Module, extra: dict | None = None) -> None:
    """extra should hold tensors and plain Python values: loading uses weights_only=True."""
    extra = dict(extra or {})
    if {"config", "state_dict"} & set(extra):
        raise ValueError("extra must not override 'config' or 'state_dict'")
    for wrapper in ("module", "_orig_mod"):  # DDP / torch.compile wrap the module
        model = getattr(model, wrapper, model)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    with atomic_file(Path(path)) as tmp, open(tmp, "wb") as f:
        torch.save({"config": model.config.to_dict(), "state_dict": state, **extra}, f)
        f.flush()
        os.fsync(f.fileno())


def load_model_checkpoint(path: str | Path, from_config, map_location="cpu") -> tuple[torch.nn.Module, dict]:
    """-> (from_config(checkpoint["config"]) with the saved weights, on map_location; the dict)."""
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    model = from_config(ckpt["config"])
    model.load_state_dict(ckpt["state_dict"])
    if isinstance(map_location, (str, torch.device)):
        model = model.to(map_location)
    return model, ckpt
