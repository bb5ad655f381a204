"""`bevkit slots extract`: the frozen SAVi over every rasterised episode -> the slots store.

Each frame's slots come from the 2-frame context the model was trained on: the clip
(t - 1, t) (frame 0 pairs with itself), and the slots of its second frame are kept. Clips are
independent, so a whole episode is encoded in large batches. With `workers` > 1, or on a Ray
cluster (`bevkit.executor`), every episode is a task of its own, each worker loading the model
once (`_episode_task`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from bevkit.executor import current_executor, run_tasks
from bevkit.precision import autocast
from bevkit.progress import progress_bar
from bevkit.raster.store import BEVStore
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
def frame_features(model, rgb: torch.Tensor, bf16: bool = False) -> torch.Tensor:
    """Frames (U, 3, H, W) in [0, 1] -> the encoder's features (U, N, E): most of a clip's cost."""
    device = next(model.parameters()).device
    with autocast(device, bf16):
        return model.features(rgb.to(device))


@torch.inference_mode()
def clip_slots(model, feats: torch.Tensor, bf16: bool = False) -> np.ndarray:
    """Features of 2-frame clips (B, 2, N, E) -> the slots of each clip's second frame (B, K, D)."""
    device = next(model.parameters()).device
    with autocast(device, bf16):
        slots = model.attend(feats)  # (B, 2, K, D)
    return slots[:, 1].float().cpu().numpy()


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
        feats = frame_features(model, bank.rgb(frames), bf16)  # (U, N, E), U <= batch + 1
        idx = torch.from_numpy(inverse.reshape(2, -1).T.copy()).to(device)  # (B, 2)
        out.append(clip_slots(model, feats[idx], bf16))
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


@dataclass(frozen=True)
class ExtractTask:
    root: str
    checkpoint: str
    name: str
    bev: str
    episode: str
    batch: int
    bf16: bool


def _episode_task(task: ExtractTask) -> dict:
    """One episode's slots, in a worker process (what `extract` runs per task)."""
    torch.set_num_threads(1)  # one core per worker; the workers provide the parallelism
    s = extract_episodes(Path(task.root), Path(task.checkpoint), task.name, task.bev, [task.episode], task.batch,
                         task.bf16, progress=False)
    return {"frames": s.frames}


def extract(root: Path, checkpoint: Path, name: str = "default", bev_name: str = "bev", batch: int = 64,
            bf16: bool = False, force: bool = False, progress: bool = True, workers: int = 1) -> ExtractSummary:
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
    as_tasks = workers > 1 or current_executor().kind != "local"
    # in this process every frame is read up front (a damaged episode refused before any work); as
    # tasks, each worker reads its own episode's, and a damaged one fails that task alone
    bank = None if as_tasks else FrameBank(root, None, model.config.resolution, bev_name)
    episodes = BEVStore(root, bev_name).episodes if as_tasks else bank.episodes
    manifest = prepare_stage(root, slots_extract_record(name), params, force, lambda: remove_inside(root, out),
                             inputs={"checkpoint": digest})
    if as_tasks:
        summary = _extract_as_tasks(root, checkpoint, name, bev_name, episodes, batch, bf16, workers, progress)
    else:
        summary = extract_episodes(root, checkpoint, name, bev_name, None, batch, bf16, progress, bank)
    done = not summary.errors
    manifest.complete(slots_extract_record(name), counts={"episodes": summary.episodes, "frames_encoded": summary.stored,
                                                "frames_per_second": summary.frames / summary.seconds
                                                if summary.seconds else None},
                      status="complete" if done else "partial")
    return summary


def _extract_as_tasks(root: Path, checkpoint: Path, name: str, bev: str, episodes: list[str], batch: int,
                      bf16: bool, workers: int, progress: bool) -> ExtractSummary:
    ds = Dataset(root)
    tasks = [ExtractTask(str(root), str(checkpoint), name, bev, e, batch, bf16) for e in episodes]
    todo = [t for t in tasks if not ds.slots_episode(name, t.episode).exists()]
    summary = ExtractSummary(episodes=len(tasks), skipped=len(tasks) - len(todo))
    t0 = time.perf_counter()
    summary.errors = run_tasks(_episode_task, todo, len(tasks), workers, "slots extract", "episode", progress,
                               name=lambda t: t.episode)
    summary.seconds = time.perf_counter() - t0  # wall time: frames/s over all the workers
    store = SlotStore(root, name) if ds.slots_dir(name).exists() else None
    encoded = {t.episode for t in todo}
    for t in tasks:  # frames as the workers left them on disk
        if ds.slots_episode(name, t.episode).exists():
            frames = int(store.group(t.episode).attrs["frames"])
            summary.stored += frames
            summary.frames += frames if t.episode in encoded else 0
    return summary
