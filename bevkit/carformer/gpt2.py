"""A GPT-2 / distilgpt2 state dict as the CarFormer backbone's initial weights (`bevkit train --init`)."""
from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from bevkit.carformer.model import CarFormer

_CONV1D = ("attn.c_attn.weight", "attn.c_proj.weight", "mlp.c_fc.weight", "mlp.c_proj.weight")


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """A GPT-2-style state dict from a local .bin / .pt / .pth or .safetensors file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file
        except ImportError:
            raise ValueError(f"{path}: reading .safetensors needs the safetensors package; "
                             f"convert it to .bin or install safetensors") from None
        return load_file(str(path))
    return state_dict_of(torch.load(path, map_location="cpu", weights_only=True), path)


def state_dict_of(obj, path: str | Path) -> dict[str, Tensor]:
    """The state dict in what torch.load read from `path` (bare, or under "state_dict")."""
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: not a state dict")
    return obj


def load_gpt2(model: CarFormer, state: dict[str, Tensor]) -> dict:
    """Copy GPT-2 backbone weights (HF naming, Conv1D weights (in, out) transposed) into the
    model. Token embeddings (another vocabulary) are skipped; positions take the first L rows;
    a checkpoint with more layers gives its first n_layer. -> {"loaded": [...], "skipped": [...]}"""
    cfg = model.config
    sd = {(k[len("transformer."):] if k.startswith("transformer.") else k): v for k, v in state.items()}
    if "wpe.weight" not in sd or "h.0.ln_1.weight" not in sd:
        raise ValueError("not a GPT-2 state dict (no wpe.weight / h.0.ln_1.weight)")
    width = sd["wpe.weight"].shape[1]
    if width != cfg.n_embd:
        raise ValueError(f"the GPT-2 checkpoint has hidden size {width}, this model {cfg.n_embd}: "
                         f"use a preset with n_embd {width} (e.g. paper)")
    layers = 1 + max(int(k.split(".")[1]) for k in sd if k.startswith("h."))
    if layers < cfg.n_layer:
        raise ValueError(f"the GPT-2 checkpoint has {layers} layers, this model needs {cfg.n_layer}")
    if sd["wpe.weight"].shape[0] < cfg.seq_len:
        raise ValueError(f"the checkpoint has {sd['wpe.weight'].shape[0]} positions, the sequence is {cfg.seq_len}")
    ours = model.transformer.state_dict()
    new, loaded = {}, []
    for k, v in sd.items():
        if k not in ours or k == "wte.weight":
            continue  # attn.bias / masked_bias buffers, lm_head, wte (another vocabulary)
        if k == "wpe.weight":
            v = v[:cfg.seq_len]
        elif k.endswith(_CONV1D):
            v = v.t()
        if tuple(v.shape) != tuple(ours[k].shape):
            raise ValueError(f"{k}: checkpoint shape {tuple(v.shape)}, model {tuple(ours[k].shape)}")
        new[k] = v.to(ours[k].dtype)
        loaded.append(k)
    # the head count is not in a state dict: the config must match the checkpoint's (12 for distilgpt2)
    model.transformer.load_state_dict(new, strict=False)
    skipped = sorted(set(ours) - set(new))
    return {"loaded": sorted(loaded), "skipped": skipped, "layers_in_checkpoint": layers}
