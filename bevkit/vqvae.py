"""Scene-level representation: a VQ-VAE that turns the 8-channel binary BEV (192 x 192) into a
12 x 12 grid of discrete codes (CarFormer Sec. 4, following VideoGPT / van den Oord et al.).

    bev (B, 8, 192, 192) -> conv encoder (4 stride-2 convs) -> (B, D, 12, 12)
      -> nearest codebook entry (straight-through) -> conv decoder -> logits (B, 8, 192, 192)

Loss: BCE-with-logits over the 8 binary channels + beta * commitment. The codebook is learnt
by exponential moving averages of the encoder outputs assigned to each code (VQ-VAE-2 /
VideoGPT) rather than by a codebook loss: EMA needs no extra learning rate, does not depend on
Adam's scale for the codebook, and is markedly more stable on small CPU runs. Codes that fall
out of use (EMA count below `dead_threshold` assignments per step, as in Jukebox) are restarted
at random encoder outputs of the current batch, and the codebook starts from encoder outputs of the first batch,
so that (nearly) the whole codebook is used.

`train_vqvae` trains on a dataset's training split: DATASET/vqvae/NAME/{best.pt (the final step),
last.pt, metrics.jsonl, result.json}, the names of every trained run (`bevkit.stores.runs`).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevkit.progress import progress_bar
from bevkit.raster.bev import CHANNELS
from bevkit.raster.store import BEVStore, unpack_bev
from bevkit.slots.data import split_episodes
from bevkit.stores.checkpoint import load_model_checkpoint, save_model_checkpoint
from bevkit.stores.dataset import Dataset, vqvae_train_record
from bevkit.stores.io import atomic_write_json
from bevkit.stores.jsonlog import MetricsLog, trim_log
from bevkit.stores.manifest import prepare_stage
from bevkit.stores.names import remove_inside
from bevkit.stores.runs import BEST, CURVES, LAST, METRICS, RESULT, TENSORBOARD, adopt, existing
from bevkit.stores.schema import SchemaError
from bevkit.viz import loss_curves


@dataclass(frozen=True)
class VQVAEConfig:
    in_channels: int = 8
    resolution: int = 192  # [px] square input
    grid: int = 12  # codes per side; resolution / grid must be 2 ** len(hidden)
    codebook_size: int = 256
    code_dim: int = 32
    hidden: tuple[int, ...] = (16, 32, 64, 64)  # widths after each stride-2 conv (encoder order)
    res_blocks: int = 1  # residual blocks at the grid resolution, in encoder and decoder
    beta: float = 0.25  # commitment weight (van den Oord et al.)
    ema_decay: float = 0.99
    dead_threshold: float = 1.0  # restart a code with < this many assignments per step (EMA); 0: never

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        for name in ("in_channels", "resolution", "grid", "code_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.codebook_size < 2:
            raise ValueError("codebook_size must be >= 2")
        if self.resolution % self.grid:
            raise ValueError(f"grid {self.grid} does not divide resolution {self.resolution}")
        factor = self.resolution // self.grid
        n_down = int(round(math.log2(factor)))
        if 2 ** n_down != factor or n_down < 1:
            raise ValueError(f"resolution / grid = {factor} must be a power of two >= 2")
        if len(self.hidden) != n_down or min(self.hidden) < 1:
            raise ValueError(f"hidden needs {n_down} positive widths (one per stride-2 conv), got {self.hidden}")
        if self.res_blocks < 0 or self.beta < 0 or not 0 < self.ema_decay < 1 or self.dead_threshold < 0:
            raise ValueError("need res_blocks >= 0, beta >= 0, 0 < ema_decay < 1, dead_threshold >= 0")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "VQVAEConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


# "paper": the paper gives no VQ-VAE sizes; these are VideoGPT-like widths for a GPU.
PRESETS: dict[str, VQVAEConfig] = {
    "cpu": VQVAEConfig(),
    "paper": VQVAEConfig(codebook_size=1024, code_dim=256, hidden=(64, 128, 256, 256), res_blocks=2),
}


def preset(name: str, **changes) -> VQVAEConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown VQ-VAE preset {name!r}: use one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], **{k: v for k, v in changes.items() if v is not None})


class ResBlock(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.net = nn.Sequential(nn.ReLU(), nn.Conv2d(ch, ch, 3, padding=1), nn.ReLU(), nn.Conv2d(ch, ch, 1))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.net(x)


class Quantizer(nn.Module):
    """Nearest-neighbour codebook with EMA updates and dead-code restart."""

    def __init__(self, size: int, dim: int, decay: float, dead_threshold: float):
        super().__init__()
        self.size, self.dim, self.decay, self.dead_threshold = size, dim, decay, dead_threshold
        self.register_buffer("codebook", torch.randn(size, dim) * 0.1)  # (K, D)
        self.register_buffer("ema_count", torch.ones(size))  # (K,) assignments per step, smoothed
        self.register_buffer("ema_sum", self.codebook.clone())  # (K, D) sum of assigned vectors
        self.register_buffer("initialised", torch.zeros((), dtype=torch.bool))

    def nearest(self, z: Tensor) -> Tensor:
        """(N, D) -> (N,) index of the closest code (squared Euclidean)."""
        d = z.pow(2).sum(1, keepdim=True) - 2 * z @ self.codebook.t() + self.codebook.pow(2).sum(1)[None]
        return d.argmin(1)

    @torch.no_grad()
    def update(self, z: Tensor, idx: Tensor) -> None:
        """EMA step on the encoder outputs z (N, D) assigned to idx (N,)."""
        if not bool(self.initialised):  # data-dependent init: codes start where the data is
            self.codebook.copy_(z[torch.randint(len(z), (self.size,), device=z.device)])
            # unit mass (Jukebox): a code that wins nothing drops below the threshold at once
            self.ema_count.fill_(1.0)
            self.ema_sum.copy_(self.codebook)
            self.initialised.fill_(True)
            idx = self.nearest(z)
        onehot = F.one_hot(idx, self.size).type_as(z)  # (N, K)
        self.ema_count.mul_(self.decay).add_(onehot.sum(0), alpha=1 - self.decay)
        self.ema_sum.mul_(self.decay).add_(onehot.t() @ z, alpha=1 - self.decay)
        n = self.ema_count.sum()
        count = (self.ema_count + 1e-5) / (n + self.size * 1e-5) * n  # Laplace smoothing: no division by 0
        self.codebook.copy_(self.ema_sum / count[:, None])
        dead = self.ema_count < self.dead_threshold
        if dead.any():  # restart at random current encoder outputs, with a little mass to survive
            fresh = z[torch.randint(len(z), (int(dead.sum()),), device=z.device)]
            self.codebook[dead] = fresh
            self.ema_count[dead] = self.dead_threshold
            self.ema_sum[dead] = fresh * self.dead_threshold


class VQVAE(nn.Module):
    def __init__(self, config: VQVAEConfig):
        super().__init__()
        self.config = c = config
        enc: list[nn.Module] = []
        ch = c.in_channels
        for i, h in enumerate(c.hidden):
            enc += [nn.Conv2d(ch, h, 4, stride=2, padding=1)] + ([nn.ReLU()] if i < len(c.hidden) - 1 else [])
            ch = h
        enc += [ResBlock(ch) for _ in range(c.res_blocks)] + [nn.ReLU(), nn.Conv2d(ch, c.code_dim, 1)]
        self.encoder = nn.Sequential(*enc)
        self.quantizer = Quantizer(c.codebook_size, c.code_dim, c.ema_decay, c.dead_threshold)
        widths = list(reversed(c.hidden))  # decoder order, e.g. 64, 64, 32, 16
        dec: list[nn.Module] = [nn.Conv2d(c.code_dim, widths[0], 3, padding=1)]
        dec += [ResBlock(widths[0]) for _ in range(c.res_blocks)]
        for i, h in enumerate(widths):
            out = widths[i + 1] if i + 1 < len(widths) else c.in_channels
            dec += [nn.ReLU(), nn.ConvTranspose2d(h, out, 4, stride=2, padding=1)]
        self.decoder = nn.Sequential(*dec)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def _prepare(self, bev: Tensor) -> Tensor:
        """uint8 / bool / float 0-1 (B, 8, H, W) -> float in {-1, 1}, on the model's device."""
        c = self.config
        if bev.dim() != 4 or bev.shape[1] != c.in_channels or bev.shape[-2:] != (c.resolution, c.resolution):
            raise ValueError(f"expected BEV (B, {c.in_channels}, {c.resolution}, {c.resolution}), "
                             f"got {tuple(bev.shape)}")
        x = bev.to(self.quantizer.codebook.device, torch.float32)
        return x * 2 - 1  # zero-centred input trains faster than 0/1

    def _encode(self, bev: Tensor) -> tuple[Tensor, Tensor]:
        """-> z (B, D, g, g) continuous, idx (B, g, g) codes."""
        z = self.encoder(self._prepare(bev))  # (B, D, g, g)
        flat = z.permute(0, 2, 3, 1).reshape(-1, z.shape[1])  # (B*g*g, D)
        idx = self.quantizer.nearest(flat.detach().float()).view(z.shape[0], *z.shape[2:])
        return z, idx

    def lookup(self, codes: Tensor) -> Tensor:
        """(B, g, g) long -> (B, D, g, g) code vectors."""
        return self.quantizer.codebook[codes.to(self.quantizer.codebook.device)].permute(0, 3, 1, 2)

    def forward(self, bev: Tensor) -> dict[str, Tensor]:
        """-> logits (B, 8, H, W), codes (B, g, g), commitment loss; EMA codebook update in training."""
        z, idx = self._encode(bev)
        if self.training:  # move the codebook first, then quantise against the updated one
            flat = z.detach().float().permute(0, 2, 3, 1).reshape(-1, z.shape[1])  # (B*g*g, D)
            self.quantizer.update(flat, idx.flatten())
            idx = self.quantizer.nearest(flat).view_as(idx)
        q = self.lookup(idx).to(z.dtype)  # (B, D, g, g)
        commit = F.mse_loss(z, q.detach())
        zq = z + (q - z).detach()  # straight-through: the decoder's gradient flows to the encoder
        return {"logits": self.decoder(zq), "codes": idx, "commitment": commit}

    def loss(self, bev: Tensor) -> tuple[Tensor, dict[str, float]]:
        out = self(bev)
        target = bev.to(out["logits"].device, out["logits"].dtype)
        rec = F.binary_cross_entropy_with_logits(out["logits"], target)
        loss = rec + self.config.beta * out["commitment"]
        return loss, {"loss": loss.item(), "bce": rec.item(), "commitment": out["commitment"].item(),
                      "perplexity": perplexity(code_histogram(out["codes"], self.config.codebook_size))}

    @torch.no_grad()
    def encode_codes(self, bev: Tensor) -> Tensor:
        """(B, 8, H, W) uint8 / bool / float -> (B, g, g) long codes in [0, codebook_size)."""
        return self._encode(bev)[1]

    @torch.no_grad()
    def decode_codes(self, codes: Tensor) -> Tensor:
        """(B, g, g) long -> (B, 8, H, W) logits (sigmoid > 0.5 gives the binary BEV)."""
        return self.decoder(self.lookup(codes.long()))


def code_histogram(codes: Tensor, size: int) -> np.ndarray:
    return torch.bincount(codes.flatten().cpu(), minlength=size).numpy()


def perplexity(hist: np.ndarray) -> float:
    """exp(entropy) of the code frequencies: the effective number of codes in use."""
    p = hist / max(hist.sum(), 1)
    p = p[p > 0]
    return float(np.exp(-(p * np.log(p)).sum()))


def save_vqvae(path: str | Path, model: VQVAE, extra: dict | None = None) -> None:
    """{"config", "state_dict", **extra}, atomically (see bevkit.stores.checkpoint)."""
    save_model_checkpoint(path, model, extra)


def load_vqvae(path: str | Path, map_location="cpu", needs: tuple[str, ...] = ()) -> tuple[VQVAE, dict]:
    """-> (model rebuilt from the checkpoint's own config, in eval mode, the checkpoint dict)."""
    model, ckpt = load_model_checkpoint(path, lambda c: VQVAE(VQVAEConfig.from_dict(c)), map_location, "VQ-VAE",
                                        needs)
    return model.eval(), ckpt


# ---------------------------------------------------------------------------------------- training

EVAL_BATCH = 32
RESUME_KEYS = ("optimizer", "step", "rng", "torch_rng")  # what last.pt holds beside the weights


class PackedFrames:
    """The bit-packed BEV frames (N, 8, H*W/8) of one split, in memory (~37 KB a frame);
    unpacked per batch, which keeps 10k frames at ~0.4 GB instead of 3 GB."""

    def __init__(self, root: Path, split: str, bev_name: str = "bev"):
        store = BEVStore(root, bev_name)
        self.episodes = split_episodes(root, split, store)
        if not self.episodes:
            raise SchemaError(f"no rasterised episodes in the {split} split of {root}")
        g = store.group(self.episodes[0])
        self.height, self.width = int(g.attrs["height"]), int(g.attrs["width"])
        self.packed = np.concatenate([store.packed(e) for e in self.episodes])  # (N, 8, H*W/8)
        if not len(self.packed):
            raise SchemaError(f"the {split} split of {root} holds no BEV frames")

    def __len__(self) -> int:
        return len(self.packed)

    def batch(self, idx: np.ndarray) -> Tensor:
        """(B,) frame indices -> (B, 8, H, W) uint8 0/1."""
        return torch.from_numpy(unpack_bev(self.packed[idx], self.height, self.width))


def lr_at(step: int, steps: int, lr: float, warmup: int) -> float:
    """Linear warm-up, then cosine decay to 0."""
    if step < warmup:
        return lr * (step + 1) / warmup
    t = (step - warmup) / max(steps - warmup, 1)
    return lr * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def train_vqvae(root: Path, cfg: VQVAEConfig, steps: int = 2000, batch_size: int = 16, lr: float = 1e-3,
                name: str = "default", force: bool = False, progress: bool = True, seed: int = 0,
                bev_name: str = "bev", eval_frames: int = 512, log=print, tensorboard: bool = False) -> dict:
    """Train (or resume from last.pt) on the training split; returns the held-out evaluation.
    `tensorboard`: also log to TensorBoard (RUN/tensorboard/)."""
    if steps < 1 or batch_size < 1 or lr <= 0 or eval_frames < 1:
        raise ValueError("steps, batch_size and eval_frames must be >= 1, lr > 0")
    root = Path(root)
    out = Dataset(root).vqvae_dir(name)
    train_params = {"steps": steps, "batch_size": batch_size, "lr": lr, "seed": seed, "bev": bev_name}
    params = {**train_params, "model": cfg.to_dict()}
    frames = PackedFrames(root, "train", bev_name)  # before the manifest: a missing store fails cleanly
    if not force and (out / LAST).exists():  # so is a damaged last.pt
        load_vqvae(out / LAST, needs=RESUME_KEYS)
    manifest = prepare_stage(root, vqvae_train_record(name), params, force, lambda: remove_inside(root, out))
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = VQVAE(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    step, last = 0, out / LAST
    if last.exists():  # resume exactly where the last checkpoint left off
        model, ck = load_vqvae(last, map_location=device, needs=RESUME_KEYS)
        opt = torch.optim.Adam(model.parameters(), lr=lr)
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
    warmup = min(100, steps // 10)
    log(f"VQ-VAE: {model.num_parameters():,} parameters, {cfg.codebook_size} codes x {cfg.code_dim}, "
        f"{cfg.grid}x{cfg.grid} grid; {len(frames)} training frames; device {device}")
    bar = progress_bar(total=steps, initial=step, desc="vqvae train", unit="step", enabled=progress)
    trim_log(adopt(out, METRICS), "step", step)  # rows past last.pt's step: a kill before it was saved
    logf = MetricsLog(out / METRICS, out / TENSORBOARD if tensorboard else None, resume_step=step)
    t0, every = time.perf_counter(), max(steps // 20, 50)
    try:
        model.train()
        while step < steps:
            for g in opt.param_groups:
                g["lr"] = lr_at(step, steps, lr, warmup)
            bev = frames.batch(np.sort(rng.integers(0, len(frames), batch_size))).to(device)  # (B, 8, H, W)
            loss, stats = model.loss(bev)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            bar.update(1)
            bar.set_postfix(bce=f"{stats['bce']:.4f}", ppl=f"{stats['perplexity']:.0f}")
            if step % 10 == 0:
                logf.write({"step": step, **stats, "lr": lr_at(step, steps, lr, warmup), "time": time.perf_counter() - t0})
            if step % every == 0 or step == steps:
                logf.flush()
                save_vqvae(last, model, {"optimizer": opt.state_dict(), "step": step, "rng": rng.bit_generator.state,
                                         "torch_rng": torch.get_rng_state(), "train": train_params})
    finally:
        bar.close()
        logf.close()
    save_vqvae(out / BEST, model, {"step": step, "train": train_params})
    result = evaluate_vqvae(root, out / BEST, bev_name=bev_name, frames=eval_frames)
    result["train_seconds_this_run"] = time.perf_counter() - t0
    atomic_write_json(out / RESULT, result)
    loss_curves(out / METRICS, out / CURVES)
    manifest.complete(vqvae_train_record(name), counts={"steps": step, "parameters": model.num_parameters(),
                                                "miou": result["miou"], "perplexity": result["perplexity"]})
    return result


@torch.inference_mode()
def evaluate_vqvae(root: Path, checkpoint: Path, split: str = "test", bev_name: str = "bev",
                   frames: int = 512) -> dict:
    """Per-channel IoU (pooled over the frames) of the thresholded reconstruction decoded from
    the codes, and codebook usage, on `frames` evenly spread frames of `split` (tiny datasets
    without test routes fall back to val, then train; `split` in the result says which)."""
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    model, _ = load_vqvae(checkpoint, map_location=device)
    data = None
    for s in dict.fromkeys([split, "val", "train"]):
        try:
            data, split = PackedFrames(root, s, bev_name), s
            break
        except SchemaError:
            continue
    if data is None:
        raise SchemaError(f"no rasterised frames to evaluate on in {root}")
    idx = np.unique(np.linspace(0, len(data) - 1, frames).round().astype(int))
    c = model.config.in_channels
    inter, union, hist = np.zeros(c), np.zeros(c), np.zeros(model.config.codebook_size, np.int64)
    bce = 0.0
    for i in range(0, len(idx), EVAL_BATCH):
        bev = data.batch(idx[i:i + EVAL_BATCH]).to(device)  # (B, 8, H, W)
        codes = model.encode_codes(bev)  # (B, g, g)
        logits = model.decode_codes(codes)  # (B, 8, H, W)
        bce += F.binary_cross_entropy_with_logits(logits, bev.float(), reduction="sum").item()
        pred, gt = logits > 0, bev.bool()
        inter += (pred & gt).sum((0, 2, 3)).cpu().numpy()
        union += (pred | gt).sum((0, 2, 3)).cpu().numpy()
        hist += code_histogram(codes, model.config.codebook_size)
    names = list(CHANNELS) if c == len(CHANNELS) else [f"channel_{k}" for k in range(c)]
    # a channel empty in both prediction and truth (e.g. no pedestrians in SUMO) has no IoU
    iou = {n: (float(inter[k] / union[k]) if union[k] else None) for k, n in enumerate(names)}
    defined = [v for v in iou.values() if v is not None]
    return {"split": split, "frames": int(len(idx)), "iou": iou, "miou": float(np.mean(defined)) if defined else None,
            "bce": bce / (len(idx) * c * data.height * data.width), "perplexity": perplexity(hist),
            "codes_used": int((hist > 0).sum()), "codebook_size": model.config.codebook_size,
            "parameters": model.num_parameters(), "config": model.config.to_dict()}


def load_frozen_vqvae(path: str | Path, device: torch.device):
    """The frozen VQ-VAE of the bev representation (bevkit.vqvae interface: load_vqvae, encode_codes)."""
    path = existing(path)  # a run made before the common file names holds checkpoint.pt
    if not path.exists():
        raise SchemaError(f"{path}: no VQ-VAE checkpoint (train one with `bevkit vqvae train` or set bev.vqvae)")
    vq, _ = load_vqvae(path, map_location=device)
    for p in vq.parameters():
        p.requires_grad_(False)
    return vq.eval()
