"""SAVi (Kipf et al., ICLR 2022) in one file: CNN encoder -> slot attention -> transformer
predictor -> spatial-broadcast decoder, as configured in the CarFormer supplement
(Table "Hyper-parameters of SAVi", after SlotFormer's PyTorch SAVi).

    video (B, T, 3, H, W) in [0, 1]
      encoder: convs + soft position embedding + LayerNorm + MLP  -> inputs (B*T, N, E)
      frame 0: learned initial slots; frame t > 0: predictor(slots of t-1)
      slot attention (iterations rounds)                          -> slots (B, T, K, D)
      decoder: each slot broadcast to a grid, transposed convs    -> rgb + alpha per slot
      alphas softmaxed over slots, recon = sum_k alpha_k * rgb_k; loss = MSE(recon, video)

The encoder MLP's output (the slot-attention input width E) is `enc_mlp` wide, hidden and
output alike, as in the original SAVi's "LayerNorm + MLP(hidden=output)" position-embedding
block; the paper's "Enc. MLP dim." (128 light, 256 base) is that width.

The initial slots are a learned (K, D) parameter by default, or (`slot_init="gaussian"`, the
cpu preset) draws from a learned Gaussian with one fixed seeded draw in eval: either way
extraction is deterministic (the same episode always gives the same slots).
"""
from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevkit.slots.config import LATER_KEYS, POSITION_DIM, PRESETS, SAViConfig, preset  # noqa: F401 (re-exported)
from bevkit.stores.checkpoint import file_hash, load_model_checkpoint, save_model_checkpoint
from bevkit.stores.dataset import Dataset


MIN_SPREAD, MAX_SPREAD = 0.02, 0.5  # keeps the relative grid finite for a slot on one cell
MIN_SHARE = 1e-4  # a slot that won nothing still has a finite alpha logit
COLOUR_SEED = 0  # the colour features' fixed frequencies are rebuilt from the config with this seed


def _grid(size: int) -> Tensor:
    """(size*size, 4): (y, x, 1-y, 1-x) of every cell centre-aligned on [0, 1], row-major."""
    lin = torch.linspace(0.0, 1.0, size)
    y, x = torch.meshgrid(lin, lin, indexing="ij")
    g = torch.stack([y, x], dim=-1).reshape(-1, 2)
    return torch.cat([g, 1.0 - g], dim=-1)


class SoftPositionEmbed(nn.Module):
    """Adds a learned linear map of the 4-d grid to channels-last features (..., N, C)."""

    def __init__(self, channels: int, size: int):
        super().__init__()
        self.proj = nn.Linear(4, channels)
        self.register_buffer("grid", _grid(size), persistent=False)  # (N, 4); rebuilt from the config

    def forward(self, x: Tensor) -> Tensor:
        return x + self.proj(self.grid).to(x.dtype)


class SlotAttention(nn.Module):
    """Locatello et al. 2020: slots compete for inputs (softmax over slots), then each slot
    takes the weighted mean of what it won and updates through a GRU and a residual MLP."""

    def __init__(self, cfg: SAViConfig):
        super().__init__()
        d, e = cfg.slot_size, cfg.enc_mlp
        self.iterations = cfg.iterations
        self.bilevel = cfg.bilevel
        self.scale = d ** -0.5 / cfg.attention_temperature
        self.eps = 1e-8
        self.norm_inputs = nn.LayerNorm(e)
        self.norm_slots = nn.LayerNorm(d)
        self.norm_mlp = nn.LayerNorm(d)
        self.q = nn.Linear(d, d, bias=False)
        self.k = nn.Linear(e, d, bias=False)
        self.v = nn.Linear(e, d, bias=False)
        self.empty = nn.Parameter(torch.randn(cfg.empty_inputs, e)) if cfg.empty_inputs else None  # (M, E)
        self.value_pos = SoftPositionEmbed(d, cfg.feature_size) if cfg.value_position else None
        self.gru = nn.GRUCell(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, cfg.slot_mlp), nn.ReLU(), nn.Linear(cfg.slot_mlp, d))

    def forward(self, inputs: Tensor, slots: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        # inputs (B, N, E), slots (B, K, D), mask (B, N) of the inputs to read, or None: all
        # -> slots (B, K, D), last round's attention (B, N + M, K) (each slot's weights over the
        # inputs and then the M empty inputs, summing to 1), and the share (B, K) of the read
        # inputs each slot won in it
        B, K, D = slots.shape
        N = inputs.shape[1]
        if self.empty is not None:
            inputs = torch.cat([inputs, self.empty.to(inputs.dtype).expand(B, -1, -1)], 1)  # (B, N + M, E)
            if mask is not None:
                mask = torch.cat([mask, mask.new_ones(B, self.empty.shape[0])], 1)
        mask = None if mask is None else mask[:, :, None].float()  # (B, N, 1)
        inputs = self.norm_inputs(inputs)
        k, v = self.k(inputs), self.v(inputs)  # (B, N (+ M), D); computed once, shared by the rounds
        if self.value_pos is not None:  # the cells' places; the empty inputs have none
            v = torch.cat([self.value_pos(v[:, :N]), v[:, N:]], 1)
        start = slots
        for i in range(self.iterations):
            if self.bilevel and i < self.iterations - 1:
                with torch.no_grad():
                    slots, _, _ = self._round(k, v, slots, mask)
                continue
            if self.bilevel and i > 0:
                # value of the refined slots, gradient of the initial ones (straight-through)
                slots = slots.detach() + start - start.detach()
            slots, attn, share = self._round(k, v, slots, mask)
        return slots, attn, share

    def _round(self, k: Tensor, v: Tensor, slots: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        B, K, D = slots.shape
        q = self.q(self.norm_slots(slots))  # (B, K, D)
        logits = torch.bmm(k, q.transpose(1, 2)) * self.scale  # (B, N, K)
        # softmax and renormalisation in fp32: bf16 sums over thousands of inputs drift
        attn = logits.float().softmax(dim=-1) + self.eps  # over slots: slots compete for each input
        if mask is not None:
            attn = attn * mask
        won = attn.sum(dim=1)  # (B, K)
        share = won / won.sum(dim=1, keepdim=True)
        attn = attn / won[:, None]  # over inputs: a weighted mean per slot
        updates = torch.bmm(attn.transpose(1, 2).to(v.dtype), v)  # (B, K, D)
        slots = self.gru(updates.reshape(B * K, D), slots.reshape(B * K, D).to(updates.dtype)).reshape(B, K, D)
        return slots + self.mlp(self.norm_mlp(slots)), attn, share


class Encoder(nn.Module):
    """Frames (B, 3, H, W) -> slot-attention inputs (B, N, E)."""

    def __init__(self, cfg: SAViConfig):
        super().__init__()
        layers, c_in = [], 3 + 2 * cfg.colour_features
        freqs = None
        if cfg.colour_features:
            freqs = torch.randn(cfg.colour_features, 3, generator=torch.Generator().manual_seed(COLOUR_SEED))
            freqs = freqs * cfg.colour_scale  # (F, 3)
        self.register_buffer("freqs", freqs, persistent=False)  # rebuilt from the config
        for i, (c, s) in enumerate(zip(cfg.enc_channels, cfg.enc_strides)):
            layers.append(nn.Conv2d(c_in, c, cfg.enc_kernel, stride=s, padding=cfg.enc_kernel // 2))
            if i < len(cfg.enc_channels) - 1:  # ReLU between convs; the MLP below follows the last
                layers.append(nn.ReLU())
            c_in = c
        self.cnn = nn.Sequential(*layers)
        self.pos = SoftPositionEmbed(c_in, cfg.feature_size) if cfg.encoder_position else nn.Identity()
        self.norm = nn.LayerNorm(c_in)
        self.mlp = nn.Sequential(nn.Linear(c_in, cfg.enc_mlp), nn.ReLU(), nn.Linear(cfg.enc_mlp, cfg.enc_mlp))

    def pixel_features(self, x: Tensor) -> Tensor:
        """Frames (B, 3, H, W) in [0, 1] -> what the first conv reads (B, 3 + 2F, H, W): the RGB
        in [-1, 1] (zero-centred for the first conv), then the colour features."""
        rgb = (x - 0.5) * 2.0
        if self.freqs is None:
            return rgb
        # phases of tens of radians: in bf16 (autocast) they would be off by a tenth of a cycle
        with torch.autocast(x.device.type, enabled=False):
            phase = 2.0 * math.pi * torch.einsum("fc,bchw->bfhw", self.freqs, x.float())  # (B, F, H, W)
        return torch.cat([rgb, phase.sin().to(x.dtype), phase.cos().to(x.dtype)], 1)

    def forward(self, x: Tensor) -> Tensor:
        x = self.pixel_features(x)
        # channels-last runs the convs ~25% faster on CPU (oneDNN) and is what cuDNN prefers too
        x = self.cnn(x.contiguous(memory_format=torch.channels_last))  # (B, C, h, w)
        x = x.permute(0, 2, 3, 1).flatten(1, 2)  # (B, N, C), row-major like the grid
        return self.mlp(self.norm(self.pos(x)))  # (B, N, E)


class Decoder(nn.Module):
    """Slots (M, slot_dim) -> rgb (M, 3, H, W) and alpha logits (M, 1, H, W), each slot on its own."""

    def __init__(self, cfg: SAViConfig):
        super().__init__()
        self.size = cfg.dec_broadcast
        self.slot_size = cfg.slot_size
        self.relative = cfg.slot_position
        self.share = cfg.slot_share
        if self.relative:  # position relative to the slot's centroid, in units of its spread
            self.rel = nn.Sequential(nn.Linear(2, cfg.slot_size), nn.ReLU(), nn.Linear(cfg.slot_size, cfg.slot_size))
            self.register_buffer("grid", _grid(cfg.dec_broadcast)[:, :2], persistent=False)  # (n, 2) y, x
        else:
            self.pos = SoftPositionEmbed(cfg.slot_size, cfg.dec_broadcast)
        layers, c_in, k = [], cfg.slot_size, cfg.dec_kernel
        for c, s in zip(cfg.dec_channels, cfg.dec_strides):
            # output_padding s-1 with 'same' padding makes every layer exactly s times larger
            layers += [nn.ConvTranspose2d(c_in, c, k, stride=s, padding=k // 2, output_padding=s - 1), nn.ReLU()]
            c_in = c
        layers.append(nn.Conv2d(c_in, 4, 1))  # per-pixel readout: RGB + alpha logit
        self.cnn = nn.Sequential(*layers)

    def forward(self, slots: Tensor) -> tuple[Tensor, Tensor]:
        M, D = slots.shape[0], self.slot_size
        z = slots[:, :D]
        if self.relative:
            # clamped again: forecast slots (CarFormer's predictions) come from a regression
            centre, spread = slots[:, D:D + 2], slots[:, D + 2:D + 4].clamp(MIN_SPREAD, MAX_SPREAD)  # (M, 2) each
            rel = (self.grid[None].to(z.dtype) - centre[:, None]) / (2.0 * spread[:, None])  # (M, n, 2)
            x = z[:, None, :] + self.rel(rel)  # (M, n, D)
        else:
            x = self.pos(z[:, None, :].expand(M, self.size * self.size, D))  # (M, n, D)
        x = x.transpose(1, 2).reshape(M, D, self.size, self.size)  # (M, D, s, s)
        x = self.cnn(x.contiguous(memory_format=torch.channels_last))  # (M, 4, H, W)
        alpha = x[:, 3:]
        if self.share:  # clamped: forecast shares are regressed too
            alpha = alpha + slots[:, D + POSITION_DIM].clamp(MIN_SHARE, 1.0).log()[:, None, None, None].to(alpha.dtype)
        return x[:, :3], alpha


class SAVi(nn.Module):
    def __init__(self, config: SAViConfig):
        super().__init__()
        self.config = cfg = config
        self.encoder = Encoder(cfg)
        # small init: slots start distinct (they break the symmetry) but near the GRU's range
        if cfg.slot_init == "learned":
            self.init_slots = nn.Parameter(torch.randn(cfg.num_slots, cfg.slot_size) * cfg.slot_size ** -0.5)
        else:
            self.slots_mu = nn.Parameter(torch.randn(cfg.slot_size) * cfg.slot_size ** -0.5)
            self.slots_log_sigma = nn.Parameter(torch.full((cfg.slot_size,), math.log(cfg.slot_size ** -0.5)))
            eval_noise = torch.randn(cfg.num_slots, cfg.slot_size, generator=torch.Generator().manual_seed(0))
            self.register_buffer("eval_noise", eval_noise, persistent=False)  # (K, D), rebuilt from the config
        self.slot_attention = SlotAttention(cfg)
        self.register_buffer("input_grid", _grid(cfg.feature_size)[:, :2], persistent=False)  # (N, 2) y, x
        layer = nn.TransformerEncoderLayer(cfg.slot_size, cfg.predictor_heads, cfg.predictor_mlp, dropout=0.0,
                                           batch_first=True, norm_first=True)
        # pre-norm and no final norm: the residual stream is the slot itself, so an untrained
        # predictor starts near the identity (the object stays where it was)
        self.predictor = nn.TransformerEncoder(layer, cfg.predictor_layers, enable_nested_tensor=False)
        self.decoder = Decoder(cfg)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def _check(self, video: Tensor) -> None:
        r = self.config.resolution
        if video.ndim != 5 or tuple(video.shape[2:]) != (3, r, r):
            raise ValueError(f"expected video (B, T, 3, {r}, {r}), got {tuple(video.shape)}")

    def features(self, frames: Tensor) -> Tensor:
        """Frames (B, 3, H, W) in [0, 1] -> slot-attention inputs (B, N, E). Per frame: a clip
        that shares frames with another (extraction's overlapping windows) reuses them."""
        r = self.config.resolution
        if frames.ndim != 4 or tuple(frames.shape[1:]) != (3, r, r):
            raise ValueError(f"expected frames (B, 3, {r}, {r}), got {tuple(frames.shape)}")
        inputs = self.encoder(frames)  # (B, N, E)
        if not self.config.attend_foreground:
            return inputs
        # the mask travels as a last channel, so features of shared frames are reused as one tensor
        return torch.cat([inputs, self._foreground(frames)[..., None].to(inputs.dtype)], -1)  # (B, N, E + 1)

    def _foreground(self, frames: Tensor) -> Tensor:
        """(B, 3, H, W) -> (B, N) bool: the feature cells whose input patch has a non-black pixel;
        a frame without one reads all its cells (slots then take the background, as without)."""
        stride = self.config.resolution // self.config.feature_size
        fg = F.max_pool2d((frames.amax(dim=1, keepdim=True) > 0).float(), stride).flatten(1) > 0  # (B, N)
        return fg | ~fg.any(dim=1, keepdim=True)

    def initial_slots(self, batch: int) -> Tensor:
        """(B, K, D): the slots frame 0 starts from."""
        cfg = self.config
        if cfg.slot_init == "learned":
            return self.init_slots.expand(batch, -1, -1)
        if self.training:
            noise = torch.randn(batch, cfg.num_slots, cfg.slot_size, device=self.slots_mu.device)
        else:
            noise = self.eval_noise.expand(batch, -1, -1)
        return self.slots_mu + self.slots_log_sigma.exp() * noise

    def attend(self, inputs: Tensor, prev_slots: Tensor | None = None) -> Tensor:
        """Encoder features (B, T, N, E) -> slots (B, T, K, slot_dim): frame 0 starts from the
        learned slots (or the prediction from prev_slots (B, K, slot_dim), the frame before),
        frame t > 0 from the predictor's forecast of frame t - 1. With slot_position each slot
        ends in its attention's centroid and spread; the predictor carries only the slot."""
        B, T = inputs.shape[:2]
        D = self.config.slot_size
        mask = None
        if self.config.attend_foreground:
            inputs, mask = inputs[..., :-1], inputs[..., -1] > 0.5  # (B, T, N, E), (B, T, N)
        if prev_slots is None:
            slots = self.initial_slots(B)  # (B, K, D)
        else:
            slots = self.predictor(prev_slots[..., :D])
        out = []
        for t in range(T):
            if t > 0:
                slots = self.predictor(slots)  # slots of t-1 -> initial slots of t
            slots, attn, share = self.slot_attention(inputs[:, t], slots, None if mask is None else mask[:, t])
            if self.config.slot_position:
                extra = [self._position(attn)] + ([share[..., None]] if self.config.slot_share else [])
                out.append(torch.cat([slots] + [e.to(slots.dtype) for e in extra], -1))
            else:
                out.append(slots)
        return torch.stack(out, dim=1)  # (B, T, K, slot_dim)

    def _position(self, attn: Tensor) -> Tensor:
        """Attention (B, N (+ M empty inputs), K), summing to 1 over its rows -> centroid and
        spread (B, K, 4) of the weights on the N cells."""
        g = self.input_grid  # (N, 2)
        if attn.shape[1] > g.shape[0]:  # the empty inputs have no position
            attn = attn[:, :g.shape[0]]
            attn = attn / attn.sum(dim=1, keepdim=True).clamp_min(1e-12)
        centre = torch.einsum("bnk,nc->bkc", attn, g)  # (B, K, 2)
        var = torch.einsum("bnk,bknc->bkc", attn, (g[None, None] - centre[:, :, None]) ** 2)
        spread = var.clamp_min(MIN_SPREAD ** 2).sqrt().clamp_max(MAX_SPREAD)
        return torch.cat([centre, spread], -1)

    def encode(self, video: Tensor, prev_slots: Tensor | None = None) -> Tensor:
        """Video (B, T, 3, H, W) in [0, 1] -> slots (B, T, K, slot_dim), without decoding.

        prev_slots (B, K, slot_dim): the slots of the frame before video[:, 0], to continue an episode
        past a window; frame 0 then starts from their prediction, not from the learned slots."""
        self._check(video)
        B, T = video.shape[:2]
        inputs = self.features(video.flatten(0, 1))  # (B*T, N, E): all frames in one batch
        return self.attend(inputs.unflatten(0, (B, T)), prev_slots)

    def decode(self, slots: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Slots (..., K, slot_dim) -> recon (..., 3, H, W), rgb (..., K, 3, H, W), masks (..., K, 1, H, W)."""
        lead, (K, D) = slots.shape[:-2], slots.shape[-2:]
        rgb, alpha = self.decoder(slots.reshape(-1, D))  # (M, 3, H, W), (M, 1, H, W)
        rgb = rgb.reshape(*lead, K, *rgb.shape[1:])
        masks = alpha.reshape(*lead, K, *alpha.shape[1:]).softmax(dim=-4)  # over slots
        recon = (masks * rgb).sum(dim=-4)  # (..., 3, H, W)
        return recon, rgb, masks

    def forward(self, video: Tensor, prev_slots: Tensor | None = None) -> dict[str, Tensor]:
        """Video (B, T, 3, H, W) in [0, 1] -> recon (B, T, 3, H, W), rgb (B, T, K, 3, H, W),
        masks (B, T, K, 1, H, W) (alphas softmaxed over slots), slots (B, T, K, slot_dim)."""
        slots = self.encode(video, prev_slots)
        recon, rgb, masks = self.decode(slots)
        return {"recon": recon, "rgb": rgb, "masks": masks, "slots": slots}

    def loss(self, video: Tensor, fg_weight: float = 1.0) -> tuple[Tensor, dict[str, Tensor]]:
        """Reconstruction MSE; fg_weight > 1 weighs the pixels that are not black (the vehicles,
        ~4% of a frame) that many times more than the background, so what tells two touching
        vehicles apart (their colours) is not drowned by the black pixels."""
        out = self(video)
        err = (out["recon"].float() - video.float()) ** 2  # (B, T, 3, H, W)
        if fg_weight == 1.0:
            return err.mean(), out
        w = 1.0 + (fg_weight - 1.0) * (video.amax(dim=-3, keepdim=True) > 0).float()  # (B, T, 1, H, W)
        return (w * err).mean() / w.mean(), out


def save_checkpoint(path: str | Path, model: SAVi, extra: dict | None = None) -> None:
    """{"config", "state_dict", **extra}, atomically (see bevkit.stores.checkpoint)."""
    save_model_checkpoint(path, model, extra)


def load_checkpoint(path: str | Path, map_location="cpu", needs: tuple[str, ...] = ()) -> tuple[SAVi, dict]:
    """-> (model rebuilt from the checkpoint's own config, on map_location, the checkpoint dict);
    `needs`: keys the caller reads besides the weights (a resume's optimizer state)."""
    return load_model_checkpoint(path, lambda c: SAVi(SAViConfig.from_dict(c)), map_location, "SAVi", needs)


checkpoint_hash = file_hash  # names the slots extracted with a checkpoint


def savi_for(root: Path, slots_name: str, savi: Path | None = None) -> SAVi:
    """The frozen SAVi the slots store was extracted with (found by hash, or checked if given)."""
    ds = Dataset(root)
    if savi is None:
        path, _ = ds.savi_of_slots(slots_name)
    else:
        path = Path(savi)
        ds.check_savi_of_slots(path, slots_name)
    return load_checkpoint(path)[0].eval()


if __name__ == "__main__":
    for name in PRESETS:
        for k in ((7, 14, 30) if name == "light" else (PRESETS[name].num_slots,)):
            m = SAVi(preset(name, num_slots=k))
            enc = sum(p.numel() for p in m.encoder.parameters())
            dec = sum(p.numel() for p in m.decoder.parameters())
            print(f"{name:6s} K={k:2d} {m.config.resolution} px: {m.num_parameters():>9,} parameters "
                  f"(encoder {enc:,}, decoder {dec:,})")
