"""How crowded a dataset's frames are against SAVi's palette: vehicles per frame (distinct
instance ids of the BEV store) on every fifth frame of about 30 evenly chosen expert episodes,
and the share of frames with more vehicles than the palette has colours (those share a colour).

    python bench/vehicles_per_frame.py data/cpu-big
"""
import argparse
from pathlib import Path

import numpy as np

from bevkit.fit_tokenizers import episode_routes
from bevkit.raster.store import BEVStore


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--bev", default="bev")
    ap.add_argument("--episodes", type=int, default=30)
    args = ap.parse_args()
    store = BEVStore(args.dataset, args.bev)
    colours = len(store.palette) - 1  # entry 0 is the background
    episodes = sorted(episode_routes(args.dataset))  # the expert's (DAgger rounds have no BEV store)
    counts = []
    for e in episodes[::max(len(episodes) // args.episodes, 1)]:
        ins = store.read(e, np.arange(0, store.frames(e), 5), ("instances",))["instances"]
        counts += [len(np.unique(f)) - 1 for f in ins]
    c = np.asarray(counts)
    print(f"{args.dataset}: {len(c)} frames; vehicles per frame mean {c.mean():.2f}, p99 {np.quantile(c, 0.99):.0f}, "
          f"max {c.max()}; more than the palette's {colours} colours: {100 * (c > colours).mean():.1f}%")


if __name__ == "__main__":
    main()
