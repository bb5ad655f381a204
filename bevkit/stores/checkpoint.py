"""Model checkpoints, one format for every model (SAVi, CarFormer, VQ-VAE): a torch file
{"config": model.config.to_dict(), "state_dict": ..., **extra}, written atomically, so a
crash mid-save never leaves a half-written checkpoint where a resume would read it."""
from __future__ import annotations

import os
from pathlib import Path

import torch

from bevkit.stores.io import atomic_file, file_hash  # noqa: F401 (file_hash: where model code looks for it)
from bevkit.stores.read import build_model, read_checkpoint


def save_model_checkpoint(path: str | Path, model: torch.nn.Module, extra: dict | None = None) -> None:
    """extra should hold tensors and plain Python values: loading uses weights_only=True."""
    extra = dict(extra or {})
    if {"config", "state_dict"} & set(extra):
        raise ValueError("extra must not override 'config' or 'state_dict'")
    for wrapper in ("module", "_orig_mod"):  # DDP / torch.compile wrap the module
        model = getattr(model, wrapper, model)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    with atomic_file(Path(path), required=True) as tmp, open(tmp, "wb") as f:
        torch.save({"config": model.config.to_dict(), "state_dict": state, **extra}, f)
        f.flush()
        os.fsync(f.fileno())


def load_model_checkpoint(path: str | Path, from_config, map_location="cpu", kind: str = "SAVi",
                          needs: tuple[str, ...] = ()) -> tuple[torch.nn.Module, dict]:
    """-> (from_config(checkpoint["config"]) with the saved weights, on map_location; the dict).
    A file that is not a whole checkpoint of `kind` (with the keys `needs`) is refused in one
    line naming it (`bevkit.stores.read.Unreadable`)."""
    ckpt = read_checkpoint(Path(path), kind, needs)
    model = build_model(Path(path), ckpt, kind, from_config)
    if isinstance(map_location, (str, torch.device)):
        model = model.to(map_location)
    return model, ckpt
