"""The agent's entry point: a trained CarFormer checkpoint -> waypoints for a batch of frames.

    policy = load_policy("DATASET/carformer/NAME/best.pt")
    wp = policy.predict(batch)              # (B, W, 2) [m], ego frame, GRU head
    wp = policy.predict(batch, mode="lm")   # greedy decoding of the 2W waypoint tokens

`batch` has the keys and shapes of a CarFormerDataset batch (target_point, target_point_xy,
light, speed, route, scene[, scene_mask]); waypoint and future keys are not needed. With a
context of more than one step the earlier steps' waypoint tokens are inputs too: pass them as
`waypoint_tokens` (B, T, 2W) (e.g. the agent's own earlier predictions, tokenised), or leave
them out and they are decoded greedily, step by step, as the model would have produced them.
The attention mask, token types and positions live in the model's buffers: built once at load.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from bevkit.carformer.checkpoint import load_checkpoint, to_device
from bevkit.carformer.model import CarFormer
from bevkit.data.carformer import SampleConfig
from bevkit.tokenize.kmeans import AxisBins, Tokenizer, TokenizerSet
from bevkit.vqvae import load_frozen_vqvae

MODES = ("gru", "lm")


class Policy:
    def __init__(self, model: CarFormer, ckpt: dict, device: torch.device, vqvae=None):
        self.model = model.eval()
        self.device = device
        self.sample_config = SampleConfig.from_dict(ckpt["sample_config"])
        self.tokenizers = _tokenizers_from_json(ckpt["tokenizers"])
        self.representation = self.sample_config.representation
        self.vqvae = vqvae
        self.checkpoint = ckpt  # train config, version, validation metrics
        cfg = model.config
        self._W = cfg.waypoints
        # decode tables as tensors once: bin id -> metres, per axis
        wp = self.tokenizers["waypoints"]
        self._centroids = [torch.tensor(a.centroids, dtype=torch.float32, device=device) for a in wp.axes]

    @property
    def config(self):
        return self.model.config

    def _inputs(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        keep = {k: v for k, v in batch.items() if not k.startswith("scene_future") and k != "waypoints"}
        return to_device({k: torch.as_tensor(v) for k, v in keep.items()}, self.device, self.vqvae)

    @torch.inference_mode()
    def decode_tokens(self, batch: dict[str, Tensor], steps: range | None = None) -> Tensor:
        """Greedy decoding of the waypoint tokens of the given context steps (default: all),
        in order; returns waypoint_tokens (B, T, 2W) with them filled in."""
        return self._decode(self._inputs(batch), steps)

    def _decode(self, b: dict[str, Tensor], steps: range | None) -> Tensor:
        cfg = self.model.config
        B = b["target_point"].shape[0]
        q = b.get("waypoint_tokens")
        q = torch.zeros(B, cfg.context, 2 * cfg.waypoints, dtype=torch.long, device=self.device) if q is None \
            else q.clone()
        for t in (steps if steps is not None else range(cfg.context)):
            for j in range(2 * cfg.waypoints):
                # causal: q[:, t, j] and everything after it cannot influence the logits read here
                out = self.model({**b, "waypoint_tokens": q}, heads=("lm",))
                logits = out["lm_x" if j % 2 == 0 else "lm_y"][:, t, j // 2]  # (B, bins)
                q[:, t, j] = logits.argmax(dim=-1)
        return q

    @torch.inference_mode()
    def predict(self, batch: dict[str, Tensor], mode: str = "gru") -> np.ndarray:
        """-> waypoints (B, W, 2) [m] in the ego frame at the last context step."""
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}: use one of {', '.join(MODES)}")
        b = self._inputs(batch)
        cfg = self.model.config
        if cfg.context > 1 and "waypoint_tokens" not in b:
            b["waypoint_tokens"] = self._decode(b, range(cfg.context - 1))
        if mode == "gru":
            return self.model(b, heads=("gru",))["waypoints"][:, -1].float().cpu().numpy()
        q = self._decode(b, range(cfg.context - 1, cfg.context))[:, -1]  # (B, 2W)
        x = self._centroids[0][q[:, 0::2]]
        y = self._centroids[1][q[:, 1::2]]
        return torch.stack([x, y], dim=-1).cpu().numpy()


def _tokenizers_from_json(d: dict) -> TokenizerSet:
    """TokenizerSet from its to_json() dict (the checkpoint embeds the tokenizers)."""
    toks = {n: Tokenizer(n, [AxisBins(c) for c in a["centroids"]], a.get("error", {}))
            for n, a in d["attributes"].items()}
    return TokenizerSet(toks, d["fitted_on"], d.get("normalisation", {}))


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> Policy:
    """A trained checkpoint (best.pt) -> Policy on `device`; a bev model also loads its frozen
    VQ-VAE from the path recorded at training time."""
    device = torch.device(device)
    model, ckpt = load_checkpoint(path, map_location=device)
    vqvae = None
    if model.config.representation == "bev":
        vqvae = load_frozen_vqvae(ckpt["train_config"]["vqvae"], device)
    return Policy(model, ckpt, device, vqvae)
