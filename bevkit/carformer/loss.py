"""CarFormer's training loss: L1 of the GRU waypoints, cross-entropy of the waypoint tokens and
the forecast's error (MSE on slots and attribute vectors, cross-entropy on VQ-VAE codes, and
for slots optionally the decoded mask loss of bevkit.carformer.decoded), weighted as the paper's
L = L_wp + L_lm + alpha L_forecast."""
from __future__ import annotations

from dataclasses import dataclass

import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class LossWeights:
    gru: float = 1.0  # 0 switches a term off
    lm: float = 1.0
    forecast: float = 40.0  # alpha (paper)
    forecast_decoded: float = 0.0  # slots: the forecast's decoded masks (bevkit.carformer.decoded)

    def heads(self) -> tuple[str, ...]:
        return tuple(n for n in ("gru", "lm", "forecast") if getattr(self, n) > 0)


def compute_loss(out: dict[str, Tensor], batch: dict[str, Tensor], w: LossWeights, representation: str,
                 forecast_scale: Tensor | None = None, decoded=None) -> tuple[Tensor, dict[str, float]]:
    """Total = gru * L1(waypoints) + lm * CE(waypoint tokens) + forecast * L_forecast, each a mean
    over the context steps (and waypoints, dimensions or objects); parts are returned detached.
    forecast_scale (D,): slots' forecast errors are divided by it per dimension first.
    decoded: slots, a `DecodedForecastLoss`, adding forecast_decoded * its value."""
    parts: dict[str, Tensor] = {}
    if "waypoints" in out:
        parts["gru"] = F.l1_loss(out["waypoints"].float(), batch["waypoints"].float())
    if "lm_x" in out:
        q = batch["waypoint_tokens"]
        parts["lm"] = 0.5 * (F.cross_entropy(out["lm_x"].flatten(0, 2).float(), q[..., 0::2].reshape(-1))
                             + F.cross_entropy(out["lm_y"].flatten(0, 2).float(), q[..., 1::2].reshape(-1)))
    if "forecast" in out:
        # forecast_place_only: the head's whole change, of which the forecast keeps the place
        pred, target = out.get("forecast_trained", out["forecast"]).float(), batch["scene_future"]
        if representation == "bev":
            parts["forecast"] = F.cross_entropy(pred.flatten(0, 2), target.reshape(-1).long())
        elif representation == "attributes" and "scene_future_mask" in batch:
            m = batch["scene_future_mask"][..., None].float()  # only vehicles present at t + f
            parts["forecast"] = ((pred - target.float()) ** 2 * m).sum() / (m.sum() * pred.shape[-1]).clamp(min=1)
        elif forecast_scale is not None:  # (D,) float32 on pred's device (the caller moves it once)
            parts["forecast"] = F.mse_loss(pred / forecast_scale, target.float() / forecast_scale)
        else:
            parts["forecast"] = F.mse_loss(pred, target.float())
        if decoded is not None and w.forecast_decoded > 0:
            parts["forecast_decoded"] = decoded(pred, target)
    if not parts:
        raise ValueError("every loss term is switched off")
    total = sum(getattr(w, k) * v for k, v in parts.items())
    return total, {k: float(v.detach()) for k, v in parts.items()}
