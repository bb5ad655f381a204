"""The frozen SAVi in closed loop: each policy step's SAVi image -> slots (K, D), encoded
with the same 2-frame context as `bevkit slots extract` (the clip (t-1, t), the first frame
paired with itself), through extraction's own `frame_features`, `clip_slots` and
`FrameBank.rgb`. The previous frame's features are kept from its own step, so a step runs the
encoder (most of SAVi's cost) on one frame, not two."""
from __future__ import annotations

import numpy as np
import torch

from bevkit.slots.data import FrameBank
from bevkit.slots.extract import clip_slots, frame_features
from bevkit.slots.grid import downsample
from bevkit.stores.schema import SchemaError


class _ClipBank:
    """The current frame in `FrameBank`'s layout, so that the palette -> RGB conversion is
    FrameBank's very own (`rgb` below is borrowed, not rewritten)."""

    def __init__(self, palette) -> None:
        self.palette = palette  # (15, 3) float32 torch tensor in [0, 1]
        self.images: np.ndarray | None = None  # (1, h, w) uint8 palette indices

    def rgb(self, idx: np.ndarray):
        return FrameBank.rgb(self, idx)  # type: ignore[arg-type]  # duck-typed: images + palette


class LiveSlotEncoder:
    """Carries the previous frame's encoder features from one policy step to the next."""

    def __init__(self, model, palette: np.ndarray, bev_size: int, bf16: bool = False):
        self.model = model.eval()
        res = model.config.resolution
        if bev_size % res:
            raise SchemaError(f"SAVi resolution {res} does not divide the BEV size {bev_size}")
        self.stride = bev_size // res
        self.bf16 = bf16
        self._bank = _ClipBank(torch.from_numpy(np.asarray(palette, np.uint8).astype(np.float32) / 255.0))
        self._prev: torch.Tensor | None = None  # (1, N, E) the previous frame's features

    def reset(self) -> None:
        self._prev = None

    def encode(self, savi: np.ndarray) -> np.ndarray:
        """SAVi image (H, W) uint8 palette indices -> slots (K, D) float16 (the store's dtype)."""
        self._bank.images = np.ascontiguousarray(downsample(savi, self.stride))[None]
        feats = frame_features(self.model, self._bank.rgb(np.array([0])), self.bf16)  # (1, N, E)
        prev = feats if self._prev is None else self._prev  # the first frame pairs with itself, as in extraction
        slots = clip_slots(self.model, torch.stack([prev, feats], 1), self.bf16)  # (1, K, D)
        self._prev = feats
        return slots[0].astype(np.float16)
