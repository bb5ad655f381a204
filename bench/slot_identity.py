"""Does slot k of frame t+1 hold what slot k of frame t held? Over a slots store: the share of
object slots whose nearest slot of the frame before (by attention centroid) has the same index,
and the median change of a slot vector between frames against its distance to the nearest
other slot of the frame before.

    python bench/slot_identity.py data/cpu-ref --name p32

Needs a store extracted with slot positions (the cpu preset): the last 4 numbers of a slot
are its attention centroid (y, x) and spread.
"""
import argparse

import numpy as np

from bevkit.slots.store import SlotStore


def index_kept(s: np.ndarray, max_spread: float = 0.1) -> tuple[int, int]:
    """Slots (F, K, D) of one episode -> (object-slot steps whose nearest slot of the frame
    before, by attention centroid, has their index; all object-slot steps)."""
    centre = s[..., -4:-2]  # (F, K, 2)
    d = np.linalg.norm(centre[1:, :, None] - centre[:-1, None, :], axis=-1)  # (F-1, K next, K now)
    nearest = d.argmin(-1)  # each next-frame slot's nearest slot of the frame before
    # object slots only: a slot spread over the background has a centroid near the middle
    # wherever it is, so its nearest neighbour says nothing
    compact = s[1:, :, -2:].mean(-1) < max_spread  # (F-1, K)
    return int(((nearest == np.arange(s.shape[1])) & compact).sum()), int(compact.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--name", default="default")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--max-spread", type=float, default=0.1, help="object slots: mean spread below this [grid units]")
    args = ap.parse_args()
    store = SlotStore(args.dataset, args.name)
    kept = total = 0
    same, other = [], []
    for ep in store.episodes[:args.episodes]:
        s = store.read(ep)  # (F, K, D)
        k_, t_ = index_kept(s, args.max_spread)
        kept, total = kept + k_, total + t_
        delta = np.linalg.norm(s[1:, :, None, :-4] - s[:-1, None, :, :-4], axis=-1)  # (F-1, K, K)
        k = np.arange(s.shape[1])
        same.append(delta[:, k, k].ravel())
        off = delta.copy()
        off[:, k, k] = np.inf
        other.append(off.min(-1).ravel())
    print(f"{total} object-slot steps (spread < {args.max_spread}) over {min(args.episodes, len(store.episodes))} "
          f"episodes: {kept / total:.1%} keep their index (their nearest slot of the frame before is themselves)")
    print(f"slot vector change, same index: median {np.median(np.concatenate(same)):.3f}; "
          f"to the nearest other slot: median {np.median(np.concatenate(other)):.3f}")


if __name__ == "__main__":
    main()
