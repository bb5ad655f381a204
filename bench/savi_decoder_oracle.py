"""Can the `cpu` preset's decoder draw these frames if its slots were right? Trains the
decoder alone on oracle slots, one per vehicle, and reports the FG-ARI of its masks.

    python bench/savi_decoder_oracle.py data/cpu-ref --steps 1000

Each vehicle's slot is a learned embedding of its palette colour, with the centroid and
spread of its true pixels as the position (slot_position's four numbers, in the same units);
the remaining slots are a learned "empty" embedding at the frame's centre with the largest
spread. If FG-ARI gets high here, what keeps SAVi's FG-ARI down is slot attention's binding,
not the decoder (reports/slots.md, session 8).
"""
import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F

from bevkit.metrics.objects import fg_ari_batch, masks_to_ids, summarise
from bevkit.slots.data import FrameBank
from bevkit.slots.model import MAX_SPREAD, MIN_SPREAD, SAVi, preset


def oracle_positions(instances: np.ndarray, images: np.ndarray, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, H, W) instance ids and palette images -> colour index (B, K) (0: empty) and
    position (B, K, 4): centroid (y, x) and spread (sy, sx) in [0, 1] grid units."""
    B, H, W = instances.shape
    lin = np.linspace(0.0, 1.0, H)
    colour = np.zeros((B, k), np.int64)
    pos = np.tile(np.array([0.5, 0.5, MAX_SPREAD, MAX_SPREAD], np.float32), (B, k, 1))
    for b in range(B):
        ids = np.unique(instances[b][instances[b] > 0])[:k]
        for j, i in enumerate(ids):
            ys, xs = np.nonzero(instances[b] == i)
            colour[b, j] = np.bincount(images[b][ys, xs]).argmax()
            cy, cx = lin[ys].mean(), lin[xs].mean()
            sy, sx = [np.clip(np.sqrt(((lin[v] - c) ** 2).mean()), MIN_SPREAD, MAX_SPREAD) for v, c in ((ys, cy), (xs, cx))]
            pos[b, j] = (cy, cx, sy, sx)
    return torch.from_numpy(colour), torch.from_numpy(pos)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--every", type=int, default=250)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = preset("cpu")
    model = SAVi(cfg)
    decoder = model.decoder
    embed = torch.nn.Embedding(16, cfg.slot_size)  # palette index (0: empty slot) -> slot vector
    opt = torch.optim.Adam(list(decoder.parameters()) + list(embed.parameters()), lr=args.lr)
    bank = FrameBank(args.dataset, "train", cfg.resolution, with_instances=True)
    val = FrameBank(args.dataset, "val", cfg.resolution, with_instances=True)
    vidx = np.linspace(0, len(val) - 1, 128).round().astype(int)
    v_colour, v_pos = oracle_positions(val.instances[vidx], val.images[vidx], cfg.num_slots)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()

    def decode(colour: torch.Tensor, pos: torch.Tensor):
        slots = torch.cat([embed(colour), pos], -1)  # (B, K, slot_dim)
        return model.decode(slots)

    for step in range(1, args.steps + 1):
        idx = rng.integers(0, len(bank), args.batch_size)
        colour, pos = oracle_positions(bank.instances[idx], bank.images[idx], cfg.num_slots)
        recon, _, _ = decode(colour, pos)
        loss = F.mse_loss(recon, bank.rgb(idx))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % args.every == 0:
            with torch.inference_mode():
                _, _, masks = decode(v_colour, v_pos)
            ari = summarise(fg_ari_batch(val.instances[vidx], masks_to_ids(masks)))
            print(f"step {step}: loss {loss.item():.5f}, val FG-ARI {ari['mean']:.3f} ± {ari['std']:.3f} "
                  f"({ari['n']} frames), {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
