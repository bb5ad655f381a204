"""A GPT-2 / distilgpt2 state dict, or a Hugging Face GPT-2 folder, as the CarFormer backbone's
initial weights (`bevkit train --init`)."""
from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import Tensor

from bevkit.carformer.model import CarFormer
from bevkit.stores.read import decoding, load_torch

_CONV1D = ("attn.c_attn.weight", "attn.c_proj.weight", "mlp.c_fc.weight", "mlp.c_proj.weight")
# the weight files of a folder that `save_pretrained` wrote (or a hub snapshot), in the order read
HF_WEIGHTS = ("model.safetensors", "pytorch_model.bin")
# transformers' GPT2Config defaults, for the keys a config.json may leave out
HF_DEFAULTS = {"n_layer": 12, "n_head": 12, "n_embd": 768, "n_inner": None, "n_positions": 1024,
               "activation_function": "gelu_new", "layer_norm_epsilon": 1e-5, "scale_attn_weights": True,
               "scale_attn_by_inverse_layer_idx": False}
# what a bevkit block computes where a GPT-2 config could choose otherwise
SAME_BLOCK = {"activation_function": ("gelu_new", "gelu_pytorch_tanh"), "layer_norm_epsilon": (1e-5,),
              "scale_attn_weights": (True,), "scale_attn_by_inverse_layer_idx": (False,)}
SIZES = ("n_layer", "n_head", "n_embd", "n_inner")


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
        with decoding(path, ".safetensors file"):
            return load_file(str(path))
    return state_dict_of(load_torch(path), path)


def weight_file(folder: Path) -> Path | None:
    """The first of HF_WEIGHTS that `folder` holds (None where it has neither)."""
    return next((folder / n for n in HF_WEIGHTS if (folder / n).is_file()), None)


def read_folder(path: str | Path) -> tuple[dict, Path]:
    """A Hugging Face GPT-2 folder (config.json + model.safetensors or pytorch_model.bin)
    -> (its config, the weight file to read)."""
    path = Path(path)
    config_file = path / "config.json"
    if not config_file.is_file():
        raise ValueError(f"{path}: a GPT-2 folder holds config.json beside its weights (as save_pretrained writes "
                         f"them); this one has none")
    try:
        config = json.loads(config_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{config_file}: not a readable JSON file ({e})") from None
    if not isinstance(config, dict):
        raise ValueError(f"{config_file}: not a model config (a JSON object)")
    weights = weight_file(path)
    if weights is not None:
        return config, weights
    if any(path.glob("*.index.json")):
        raise ValueError(f"{path}: the weights are sharded (an .index.json); bevkit reads one weight file: save them "
                         f"with a larger max_shard_size")
    raise ValueError(f"{path}: neither {' nor '.join(HF_WEIGHTS)} beside config.json")


def check_folder_config(config: dict, cfg, path: str | Path) -> None:
    """Refuse, in one line naming each mismatch, a GPT-2 config.json whose sizes are not the
    model's (n_layer, n_head, n_embd, n_inner), whose n_positions are fewer than the sequence's,
    or whose blocks compute something else."""
    kind = config.get("model_type", "gpt2")
    if kind != "gpt2":
        raise ValueError(f"{path}: a {kind} model, not GPT-2")
    c = {**HF_DEFAULTS, **{k: v for k, v in config.items() if k in HF_DEFAULTS}}
    if c["n_inner"] is None:  # GPT-2's MLP is 4 x n_embd wide unless set
        c["n_inner"] = 4 * c["n_embd"]
    wrong, sets = [], []
    for k in SIZES:
        if c[k] != getattr(cfg, k):
            wrong.append(f"{k} {c[k]} (this model {getattr(cfg, k)})")
            sets.append(f"--set {k}={c[k]}")
    if c["n_positions"] < cfg.seq_len:
        wrong.append(f"n_positions {c['n_positions']} (the sequence has {cfg.seq_len}: use a shorter context)")
    for k, ours in SAME_BLOCK.items():
        if c[k] not in ours:
            wrong.append(f"{k} {c[k]} (bevkit's blocks use {ours[0]})")
    if wrong:
        fix = f"; train with {' '.join(sets)}" if sets else ""
        raise ValueError(f"{Path(path) / 'config.json'} does not fit this model: {', '.join(wrong)}{fix}")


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
