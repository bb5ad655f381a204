"""`bevkit slots extract`: the frozen SAVi over every rasterised episode -> the slots store.

Each frame's slots come from the 2-frame context the model was trained on: the clip
(t - 1, t) (frame 0 pairs with itself), and the slots of its second frame are kept. Clips are
independent, so a whole episode is encoded in large batches.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from bevkit.progress import progress_bar
from bevkit.slots.config import SAViConfig
from bevkit.slots.data import FrameBank
from bevkit.slots.model import SAVi, checkpoint_hash, load_checkpoint
from bevkit.slots.store import SlotStore, write_slots
from bevkit.stores.dataset import Dataset, slots_extract_record
from bevkit.stores.manifest import prepare_stage
from bevkit.stores.names import remove_inside
from bevkit.stores.read import build_model, read_checkpoint
from bevkit.stores.schema import SchemaError


@dataclass
class ExtractSummary:
    episodes: int = 0
    skipped: int = 0
    frames: int = 0  # encoded by this run
    stored: int = 0  # frames of the episodes' slots in the store, those of earlier runs too
    seconds: float = 0.0
    errors: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        fps = self.frames / self.seconds if self.seconds else float("nan")
        return [f"episodes {self.episodes} ({self.skipped} already done), {self.stored} frames in the store; "
                f"{self.frames} encoded by this run at {fps:.1f} frames/s"]


@torch.inference_mode()
def encode_windows(model, bank: FrameBank, prev: np.ndarray, cur: np.ndarray, batch: int = 64,
                   bf16: bool = False) -> np.ndarray:
    """Slots (F, K, D) of frames `cur`, each from the clip (prev, cur).

    Consecutive windows share a frame, so the encoder (most of the cost) runs once per
    distinct frame of a chunk and the slot attention gathers its features per window."""
    device = next(model.parameters()).device
    out = []
    for i in range(0, len(cur), batch):
        p, c = prev[i:i + batch], cur[i:i + batch]
        frames, inverse = np.unique(np.concatenate([p, c]), return_inverse=True)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16 or device.type == "cuda"):
            feats = model.features(bank.rgb(frames).to(device))  # (U, N, E), U <= batch + 1
            idx = torch.from_numpy(inverse.reshape(2, -1).T.copy()).to(device)  # (B, 2)
            slots = model.attend(feats[idx])  # (B, 2, K, D)
        out.append(slots[:, 1].float().cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, model.config.num_slots, model.config.slot_dim), np.float32)


def extract_episodes(root: Path, checkpoint: Path, name: str = "default", bev_name: str = "bev",
                     episodes: list[str] | None = None, batch: int = 64, bf16: bool = False,
                     progress: bool = True, bank: FrameBank | None = None) -> ExtractSummary:
    """Encode those of `episodes` (None: every rasterised one) that DATASET/slots/NAME lacks;
    touches no manifest entry (the caller's stage records the work: `slots extract`, or a
    DAgger round's own episodes). SchemaError if the store holds another checkpoint's slots.
    `bank`: those episodes' frames, where the caller read them already."""
    root, checkpoint = Path(root), Path(checkpoint)
    if not checkpoint.exists():
        raise SchemaError(f"{checkpoint}: no such SAVi checkpoint")
    digest = checkpoint_hash(checkpoint)
    out = Dataset(root).slots_dir(name)
    if out.exists() and SlotStore(root, name).checkpoints() - {digest}:
        raise SchemaError(f"{out} holds slots of another SAVi checkpoint; re-extract it with --force")
    model, _ = load_checkpoint(checkpoint, map_location="cuda" if torch.cuda.is_available() else "cpu")
    model.eval()
    if bank is None:
        bank = FrameBank(root, None, model.config.resolution, bev_name, episodes=episodes)
    summary = ExtractSummary(episodes=len(bank.episodes))
    bar = progress_bar(total=len(bank.episodes), desc="slots extract", unit="episode", enabled=progress)
    try:
        for i, ep in enumerate(bank.episodes):
            path = Dataset(root).slots_episode(name, ep)
            if path.exists():
                summary.skipped += 1
                summary.stored += int(SlotStore(root, name).group(ep).attrs["frames"])
                bar.update(1)
                continue
            prev, cur = bank.windows(i)
            t0 = time.perf_counter()
            slots = encode_windows(model, bank, prev, cur, batch, bf16)
            summary.seconds += time.perf_counter() - t0
            summary.frames += len(cur)
            summary.stored += len(cur)
            write_slots(path, slots, digest, {"bev": bev_name, "resolution": model.config.resolution})
            bar.update(1)
    finally:
        bar.close()
    return summary


def extract(root: Path, checkpoint: Path, name: str = "default", bev_name: str = "bev", batch: int = 64,
            bf16: bool = False, force: bool = False, progress: bool = True) -> ExtractSummary:
    root, checkpoint = Path(root), Path(checkpoint)
    if not checkpoint.exists():
        raise SchemaError(f"{checkpoint}: no such SAVi checkpoint")
    # what it reads, read before the stage is recorded (or --force clears the store): a file
    # that is not a SAVi checkpoint, a missing or damaged BEV store is refused with nothing written
    ck = read_checkpoint(checkpoint, "SAVi")
    digest = checkpoint_hash(checkpoint)
    params = {"checkpoint": digest, "bev": bev_name, "bf16": bf16}
    out = Dataset(root).slots_dir(name)
    model = build_model(checkpoint, ck, "SAVi", lambda c: SAVi(SAViConfig.from_dict(c)))
    bank = FrameBank(root, None, model.config.resolution, bev_name)
    manifest = prepare_stage(root, slots_extract_record(name), params, force, lambda: remove_inside(root, out),
                             inputs={"checkpoint": digest})
    summary = extract_episodes(root, checkpoint, name, bev_name, None, batch, bf16, progress, bank)
    manifest.complete(slots_extract_record(name), counts={"episodes": summary.episodes, "frames_encoded": summary.stored,
                                                "frames_per_second": summary.frames / summary.seconds
                                                if summary.seconds else None})
    return summary
