"""Do SAVi's slots bind to vehicles, or does its decoder draw them out of regions? Compares
the segmentation of the decoded alphas (what FG-ARI scores) with that of slot attention's
own assignment, and counts how vehicles fail.

    python bench/savi_binding.py data/cpu-ref --checkpoint data/cpu-ref/savi/col32-k18/best.pt

On evenly spread 2-frame clips of the test split, both frames:
- `decoder`: FG-ARI of the argmax over slots of the decoded alphas (as `bevkit slots eval`);
- `attention`: FG-ARI of the argmax over slots of the last slot-attention round's share of
  each feature cell (nearest-upsampled to the input size);
- `components`: no model, the colour-connected components of the input itself (each
  connected region of one palette colour a segment): what the input resolution allows;
- split: vehicles whose most frequent segment holds under 80% of their pixels; merges:
  segments holding over half of each of two or more vehicles.
"""
import argparse

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from bevkit.metrics.objects import fg_ari_batch, masks_to_ids, summarise
from bevkit.slots.data import FrameBank
from bevkit.slots.model import load_checkpoint
from bevkit.stores.runs import existing


@torch.inference_mode()
def segmentations(model, video: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Video (B, T, 3, H, W) -> slot ids of the decoded alphas and of the attention, (B*T, H, W) each."""
    rounds = []  # (slots, attn, share) of every slot-attention call: one per frame, in order
    hook = model.slot_attention.register_forward_hook(lambda mod, args, out: rounds.append(out))
    try:
        out = model(video)
    finally:
        hook.remove()
    B, T = video.shape[:2]
    size, cells = model.config.resolution, model.config.feature_size
    # each frame's attention normalised over inputs, times the slot's share: proportional to the
    # softmax over slots, i.e. how much of each cell each slot took
    took = torch.stack([attn[:, :cells * cells] * share[:, None] for _, attn, share in rounds], 1)  # (B, T, N, K)
    took = took.reshape(B * T, cells, cells, -1).permute(0, 3, 1, 2)  # (B*T, K, f, f)
    attention = F.interpolate(took, size=size, mode="nearest").argmax(1).numpy() + 1
    decoder = np.asarray(masks_to_ids(out["masks"])).reshape(B * T, size, size)
    return decoder, attention


def colour_components(images: np.ndarray) -> np.ndarray:
    """Palette images (F, H, W) -> segment ids (F, H, W): one per 4-connected region of one colour."""
    out = np.zeros(images.shape, np.int32)
    for f, img in enumerate(images):
        n = 0
        for colour in np.unique(img):
            count, labels = cv2.connectedComponents((img == colour).astype(np.uint8), connectivity=4)
            out[f][labels > 0] = labels[labels > 0] + n
            n += count
    return out


def failures(gt: np.ndarray, pred: np.ndarray) -> tuple[int, int, int]:
    """(vehicles, split vehicles, merging slots) over frames of instance ids and slot ids."""
    vehicles = split = merges = 0
    for g, p in zip(gt, pred):
        ids = np.unique(g[g > 0])
        vehicles += len(ids)
        for i in ids:
            _, counts = np.unique(p[g == i], return_counts=True)
            split += counts.max() < 0.8 * counts.sum()
        for s in np.unique(p[g > 0]):
            merges += sum((p[g == i] == s).mean() > 0.5 for i in ids) > 1
    return vehicles, split, merges


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--clips", type=int, default=128)
    ap.add_argument("--split", default="test")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_checkpoint(existing(args.checkpoint))  # a run made before best.pt: checkpoint.pt
    model.eval()
    bank = FrameBank(args.dataset, args.split, model.config.resolution, with_instances=True)
    starts = bank.clip_starts[np.unique(np.linspace(0, len(bank.clip_starts) - 1, args.clips).round().astype(int))]
    decoder, attention = segmentations(model, bank.clips(starts))
    frames = (starts[:, None] + np.arange(2)[None, :]).reshape(-1)
    gt = bank.instances[frames]
    counts = np.array([len(np.unique(g[g > 0])) for g in gt])
    print(f"{len(gt)} frames: {counts.mean():.1f} vehicles per frame on average, at most {counts.max()}, "
          f"{(gt > 0).sum() / counts.sum():.1f} px each at {model.config.resolution} px; {model.config.num_slots} slots")
    for name, pred in (("decoder", decoder), ("attention", attention), ("components", colour_components(bank.images[frames]))):
        ari = summarise(fg_ari_batch(gt, pred))
        vehicles, split, merges = failures(gt, pred)
        print(f"{name:10s} FG-ARI {ari['mean']:.3f} ± {ari['std']:.3f} ({ari['n']} frames with vehicles); "
              f"{split} of {vehicles} vehicles split, {merges} merging slots")


if __name__ == "__main__":
    main()
