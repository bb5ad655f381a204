"""A slots forecast judged by what the frozen SAVi decoder makes of it.

The forecast's MSE in slot space and its FG-ARI disagree: on data/cpu-big's test split a
residual t+1 forecast has 56% less MSE than Input-Copy but a lower FG-ARI (0.556 against
0.691), and moving each slot only part of the way from frame t to the forecast loses FG-ARI
at every step. The MSE-optimal forecast is the conditional mean of the next slot, and the mean
of two slot vectors does not decode to either mask: it blurs, and the blurred slots take
pixels from the others (reports/cpu-reference.md).

`DecodedForecastLoss` scores the forecast in mask space instead: the frozen decoder turns the
forecast slots into per-pixel slot logits, the true t+f slots into per-pixel slot
probabilities, and the loss is their cross-entropy over the pixels the true slots draw as a
vehicle (FG-ARI, too, looks only at vehicle pixels), or over every pixel. On vehicle pixels
alone a forecast that draws each slot wider, over where its vehicle may go, is not charged for
the background it takes: on col32-k18 it drew 65% more pixels than Input-Copy and lost to it on
mIoU by 0.040; over every pixel it drew 45% to 53% more (three seeds), for the same FG-ARI and
0.009 to 0.012 of mIoU (reports/cpu-reference.md). Slots keep their identity from
frame to frame (the store's slot k at t and at t+f come from the same SAVi), so "which slot
owns this pixel at t+f" is a well-posed target.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from bevkit.slots.model import savi_for


VEHICLE_BRIGHTNESS = 0.1  # a pixel whose true reconstruction is brighter than this shows a vehicle


class DecodedForecastLoss(nn.Module):
    """Cross-entropy of the decoded forecast's slot masks against the decoded true slots'."""

    def __init__(self, savi, foreground: float | None = VEHICLE_BRIGHTNESS, samples: int | None = 16):
        super().__init__()
        # decoding K slots per sample costs several times CarFormer's own step on a CPU: the
        # first `samples` of each (shuffled) batch are scored, an unbiased estimate (None: all)
        self.samples = samples
        self.decoder = savi.decoder.eval()
        for p in self.decoder.parameters():
            p.requires_grad_(False)
        # the brightness above which a pixel is scored; None: every pixel is
        self.foreground = foreground

    def train(self, mode: bool = True) -> "DecodedForecastLoss":
        return super().train(False)  # frozen: dropout / norms stay in eval mode

    def _logits(self, slots: Tensor) -> tuple[Tensor, Tensor]:
        """(..., K, D) -> per-pixel slot logits (..., K, H, W) and RGB (..., K, 3, H, W)."""
        lead, (K, D) = slots.shape[:-2], slots.shape[-2:]
        rgb, alpha = self.decoder(slots.reshape(-1, D).float())  # (M, 3, H, W), (M, 1, H, W)
        return alpha.reshape(*lead, K, *alpha.shape[-2:]), rgb.reshape(*lead, K, *rgb.shape[-3:])

    def forward(self, pred: Tensor, target: Tensor) -> Tensor:
        """pred, target: (B, ..., K, D) forecast and true slots at t + f -> scalar loss."""
        if self.samples is not None:
            pred, target = pred[:self.samples], target[:self.samples]
        with torch.no_grad():
            logits, rgb = self._logits(target)
            p = logits.softmax(dim=-3)  # (..., K, H, W) over slots
            recon = (p.unsqueeze(-3) * rgb).sum(dim=-4)  # (..., 3, H, W)
            bright = recon.amax(dim=-3)  # (..., H, W)
            fg = torch.ones_like(bright) if self.foreground is None else (bright > self.foreground).float()
        logp = self._logits(pred)[0].log_softmax(dim=-3)
        ce = -(p * logp).sum(dim=-3)  # (..., H, W)
        return (ce * fg).sum() / fg.sum().clamp(min=1.0)


def decoded_loss(root: Path, cfg, device: torch.device) -> DecodedForecastLoss | None:
    """The frozen SAVi decoder's loss on the forecast, where asked for (slots), else None."""
    if cfg.weights().forecast_decoded <= 0 or cfg.forecast_weight <= 0:
        return None
    foreground = None if cfg.slots.forecast_decoded_pixels == "all" else VEHICLE_BRIGHTNESS
    return DecodedForecastLoss(savi_for(root, cfg.slots.store), foreground=foreground).to(device)
