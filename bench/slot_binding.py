"""How often does a vehicle of the SAVi image get no object of its own, by how crowded the frame is?

    python bench/slot_binding.py data/cpu-ref --savi data/cpu-ref/savi/col32/checkpoint.pt
    python bench/slot_binding.py data/dense-diag --savi data/cpu-ref/savi/col32/checkpoint.pt --bev bev-nearest

Offline, on a dataset's BEV store: every `--every`-th frame is encoded by the frozen SAVi
with the frame before as its context (as extraction and the closed-loop agent do), the
objects a slot-read model gets are read off its slots (`slot_object_vectors`: object slots,
one per vehicle), and each vehicle of the SAVi image (an instance id on SAVi's grid) with no
object within MATCH of its centroid counts as missed. Misses are split by whether the
vehicle's colour is its own in that frame or shared with another vehicle (frames with more
vehicles than the 14 colours), and counted for all vehicles and for those within NEAR of the
ego. A missed vehicle with a slot centred on it that `holds_vehicle` turns down (its
attention spread too wide: it holds more than the vehicle) counts as *loose*. A second table finds the colours SAVi confuses: for each pair of palette
colours, how often a vehicle of either is missed in the frames holding both, against the
frames holding one of them only; a third, which slot sits on (within MATCH of) the vehicles of
each colour; a fourth, the colour pairs whose slot-attention keys (SAVi's encoder on a frame of
one colour) point the most alike, where slots cannot tell the two apart. The BEV store's
SAVi model need not be the dataset's own: a SAVi trained on one dataset reads another's frames (same BEV parameters and palette).
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from bevkit.agent.raster import recorded_raster_config
from bevkit.data.slot_features import slot_object_vectors
from bevkit.raster.instances import PALETTE
from bevkit.raster.store import BEVStore
from bevkit.slots.data import FrameBank
from bevkit.slots.extract import encode_windows
from bevkit.slots.grid import centroids_in_metres, ego_on_grid, holds_vehicle, metres_per_unit
from bevkit.slots.model import load_checkpoint

MATCH = 2.5  # [m] an object this near a vehicle's centroid is that vehicle's
NEAR = 15.0  # [m] the vehicles that matter most to the ego
BUCKETS = ((0, 6), (7, 10), (11, 12), (13, 14), (15, 255))  # vehicles in the frame


def instance_centroids(inst: np.ndarray, savi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame on SAVi's grid (h, w) -> instance ids (N,), their centroids (N, 2) in grid
    units (y, x) and their colours (N,) (the commonest palette index under each)."""
    ids = np.unique(inst)
    ids = ids[ids > 0]
    h, w = inst.shape
    cents, cols = [], []
    for i in ids:
        ys, xs = np.nonzero(inst == i)
        cents.append((ys.mean() / (h - 1), xs.mean() / (w - 1)))
        cols.append(np.bincount(savi[ys, xs]).argmax())
    return ids, np.asarray(cents, np.float64).reshape(-1, 2), np.asarray(cols, np.int64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--savi", type=Path, required=True, help="SAVi checkpoint.pt")
    ap.add_argument("--bev", default="bev", help="BEV store name inside DATASET")
    ap.add_argument("--every", type=int, default=4, help="every n-th frame of each episode")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_checkpoint(args.savi)
    model.eval()
    res = model.config.resolution
    bev = recorded_raster_config(args.dataset, args.bev).bev
    grid = (*ego_on_grid(bev, res), metres_per_unit(bev, res))
    store = BEVStore(args.dataset, args.bev)
    bank = FrameBank(args.dataset, None, res, bev_name=args.bev, with_instances=True, episodes=store.episodes)
    cur = np.concatenate([np.arange(a, b, args.every) for a, b in zip(bank.offsets[:-1], bank.offsets[1:])])
    starts = set(bank.offsets[:-1].tolist())
    prev = np.array([c if c in starts else c - 1 for c in cur])
    with torch.no_grad():
        slots = encode_windows(model, bank, prev, cur, batch=64)  # (F, K, D)
    v, counts = slot_object_vectors(slots, np.zeros((*slots.shape[:2], 3), np.float32), grid, 64, 50.0)
    every_xy = centroids_in_metres(slots, grid)  # (F, K, 2) [m]
    loose_slot = ~holds_vehicle(slots)  # (F, K)
    # per bucket: [vehicles, missed, shared-colour vehicles, of them missed, near, near missed, frames, objects,
    #              missed with a loose slot on them]
    table = {b: np.zeros(9, np.int64) for b in BUCKETS}
    n_col = len(PALETTE) + 1
    with_tot, with_mis = np.zeros((n_col, n_col), np.int64), np.zeros((n_col, n_col), np.int64)  # [colour, other there]
    col_tot, col_mis = np.zeros(n_col, np.int64), np.zeros(n_col, np.int64)
    on_slot = np.zeros((n_col, slots.shape[1]), np.int64)  # [colour, slot]: vehicles that slot sits on
    for f, idx in enumerate(cur):
        ids, cents, cols = instance_centroids(bank.instances[idx], bank.images[idx])
        if not len(ids):
            continue
        xy = centroids_in_metres(np.concatenate([cents, np.zeros_like(cents)], -1), grid)  # (N, 2) [m]
        obj = v[f, :counts[f], :2]
        d = np.hypot(xy[:, None, 0] - obj[None, :, 0], xy[:, None, 1] - obj[None, :, 1]).min(1) if len(obj) \
            else np.full(len(ids), np.inf)
        missed = d > MATCH
        ds = np.hypot(xy[:, None, 0] - every_xy[f][None, :, 0], xy[:, None, 1] - every_xy[f][None, :, 1])  # (N, K)
        np.add.at(on_slot, (cols[ds.min(1) <= MATCH], ds.argmin(1)[ds.min(1) <= MATCH]), 1)
        lxy = every_xy[f][loose_slot[f]]
        loose = missed & (np.hypot(xy[:, None, 0] - lxy[None, :, 0], xy[:, None, 1] - lxy[None, :, 1]).min(1) <= MATCH
                          if len(lxy) else np.zeros(len(ids), bool))
        shared = np.bincount(cols, minlength=256)[cols] > 1
        near = np.hypot(xy[:, 0], xy[:, 1]) < NEAR
        there = np.bincount(cols, minlength=n_col)[:n_col] > 0  # (n_col,) colours in the frame
        np.add.at(col_tot, cols, 1)
        np.add.at(col_mis, cols, missed)
        np.add.at(with_tot, cols, there)
        np.add.at(with_mis, cols, there & missed[:, None])
        row = table[next(b for b in BUCKETS if b[0] <= len(ids) <= b[1])]
        row += [len(ids), missed.sum(), shared.sum(), (missed & shared).sum(), near.sum(), (missed & near).sum(),
                1, counts[f], loose.sum()]
    print(f"{args.dataset} ({args.bev}): {len(cur)} frames (every {args.every}th), SAVi {args.savi}")
    print(f"{'vehicles in frame':>17} {'frames':>6} {'vehicles':>8} {'objects':>7} {'missed':>7} "
          f"{'shared colour':>13} {'of them missed':>14} {'near (<15 m)':>12} {'near missed':>11} "
          f"{'missed, loose slot':>18}")
    total = np.zeros(9, np.int64)
    for (lo, hi), r in table.items():
        total += r
        name = f"{lo}-{hi}" if hi < 255 else f"{lo}+"
        print(f"{name:>17} {r[6]:6d} {r[0]:8d} {r[7]:7d} {_pct(r[1], r[0]):>7} {r[2]:13d} {_pct(r[3], r[2]):>14} "
              f"{r[4]:12d} {_pct(r[5], r[4]):>11} {_pct(r[8], r[1]):>18}")
    r = total
    print(f"{'all':>17} {r[6]:6d} {r[0]:8d} {r[7]:7d} {_pct(r[1], r[0]):>7} {r[2]:13d} {_pct(r[3], r[2]):>14} "
          f"{r[4]:12d} {_pct(r[5], r[4]):>11} {_pct(r[8], r[1]):>18}")
    print_confused_pairs(with_tot, with_mis, col_tot, col_mis)
    print("vehicles of each colour (rows) with each slot (columns) sitting on them:")
    print("colour " + "".join(f"{k:>6}" for k in range(on_slot.shape[1])))
    for c in range(1, n_col):
        print(f"{c:>6} " + "".join(f"{n:>6}" for n in on_slot[c]))
    print_key_similarity(model)


def print_key_similarity(model, top: int = 5) -> None:
    """The palette colour pairs whose slot-attention keys have the highest cosine similarity."""
    r = model.config.resolution
    frames = torch.as_tensor(PALETTE / 255.0, dtype=torch.float32)[:, :, None, None].expand(-1, -1, r, r)  # (14, 3, r, r)
    with torch.no_grad():
        sa = model.slot_attention
        keys = torch.nn.functional.normalize(sa.k(sa.norm_inputs(model.encoder(frames).mean(1))), dim=-1)  # (14, D)
        sim = keys @ keys.T
    a, b = np.triu_indices(len(PALETTE), 1)
    order = np.argsort(-sim.numpy()[a, b])[:top]
    print("colour pairs whose slot-attention keys point the most alike (cosine):",
          ", ".join(f"{a[i] + 1}+{b[i] + 1} {sim[a[i], b[i]]:.3f}" for i in order))


def print_confused_pairs(with_tot: np.ndarray, with_mis: np.ndarray, col_tot: np.ndarray, col_mis: np.ndarray,
                         top: int = 5) -> None:
    """The colour pairs whose vehicles are missed most often when both are in the frame."""
    pairs = []
    for a in range(1, len(col_tot)):
        for b in range(a + 1, len(col_tot)):
            both_t, both_m = with_tot[a, b] + with_tot[b, a], with_mis[a, b] + with_mis[b, a]
            one_t = col_tot[a] + col_tot[b] - both_t
            one_m = col_mis[a] + col_mis[b] - both_m
            if both_t:
                pairs.append((both_m / both_t, a, b, both_t, both_m, one_t, one_m))
    pairs.sort(reverse=True)
    print("colour pairs (palette index) whose vehicles are missed most when both are in the frame:")
    print(f"{'pair':>7} {'vehicles, both there':>20} {'missed':>7} {'vehicles, one there':>19} {'missed':>7}")
    for _, a, b, both_t, both_m, one_t, one_m in pairs[:top]:
        print(f"{a:>3}+{b:<3} {both_t:20d} {_pct(both_m, both_t):>7} {one_t:19d} {_pct(one_m, one_t):>7}")


def _pct(a: int, b: int) -> str:
    return f"{100 * a / b:.1f}%" if b else "-"


if __name__ == "__main__":
    sys.exit(main())
