"""Do SAVi's object slots sit where the vehicles' colours are? For every colour of the SAVi
input image in a frame (a vehicle, enlarged), the distance from its cells' centroid on SAVi's
grid to the nearest object slot's attention centroid (the slots' last 4 numbers, `slot_position`),
in metres; a colour without an object slot counts as none. Then where the slots that hold no
single vehicle put their centroids.

    python bench/slot_colours.py data/cpu-ref --name col32

bench/slot_positions.py compares the slots with the vehicles' recorded positions, which also
holds what the colour image itself moves (a component's centroid is not the vehicle's centre,
the enlargement grows it); this bench isolates SAVi.
"""
import argparse
from pathlib import Path

import numpy as np

from bevkit.raster.bev import BEVConfig
from bevkit.raster.store import BEVStore
from bevkit.slots.grid import COMPACT_SPREAD, downsample, ego_on_grid, holds_vehicle, metres_per_unit
from bevkit.slots.model import MAX_SPREAD, MIN_SPREAD
from bevkit.slots.store import SlotStore


def colour_places(savi: np.ndarray, stride: int, colours: int) -> np.ndarray:
    """(F, H, W) palette indices -> (F, colours, 4) centroid (y, x) and spread (sy, sx) of colour
    c + 1's cells in grid units (0 to 1 over the downsampled image), as SAVi's slot_position
    measures its attention; absent colours: centre, widest spread."""
    small = downsample(savi, stride)  # (F, h, w)
    f, h, w = small.shape
    ys, xs = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
    out = np.tile(np.array([0.5, 0.5, MAX_SPREAD, MAX_SPREAD]), (f, colours, 1))
    for c in range(colours):
        mask = small == c + 1  # (F, h, w)
        n = mask.sum(axis=(1, 2))
        has = n > 0
        if not has.any():
            continue
        m, cnt = mask[has].astype(np.float64), n[has].astype(np.float64)
        cy, cx = (m * ys).sum((1, 2)) / cnt, (m * xs).sum((1, 2)) / cnt
        sy = np.sqrt((m * (ys - cy[:, None, None]) ** 2).sum((1, 2)) / cnt)
        sx = np.sqrt((m * (xs - cx[:, None, None]) ** 2).sum((1, 2)) / cnt)
        out[has, c] = np.stack([cy, cx, *(np.clip(s, MIN_SPREAD, MAX_SPREAD) for s in (sy, sx))], -1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--name", default="col32", help="slots store")
    args = ap.parse_args()
    store = SlotStore(args.dataset, args.name)
    attrs = store.group(store.episodes[0]).attrs
    res = attrs["resolution"]
    bev = BEVStore(args.dataset, attrs.get("bev", "bev"))
    errors, wide, total = [], [], 0
    for ep in store.episodes:
        savi = bev.read(ep, slice(None), ("savi",))["savi"]  # (F, H, W)
        colours = colour_places(savi, savi.shape[-1] // res, len(bev.palette))  # (F, C, 4)
        slots = store.read(ep)  # (F, K, D)
        place, vehicle = slots[..., -4:-2].astype(np.float64), holds_vehicle(slots)  # (F, K, 2), (F, K)
        gap = np.linalg.norm(colours[:, :, None, :2] - place[:, None], axis=-1)  # (F, C, K)
        gap = np.where(vehicle[:, None, :], gap, np.inf)
        errors.append(gap.min(-1)[colours[..., 2:].mean(-1) < MAX_SPREAD])  # each present colour's nearest
        wide.append(place[~vehicle])
        total += vehicle.size
    m = metres_per_unit(BEVConfig(), res)  # [m] per grid unit
    e = np.concatenate(errors) * m
    seen = e[np.isfinite(e)]
    print(f"{len(store.episodes)} episodes of slots/{args.name}, {len(e)} vehicle-frames (colours present): the "
          f"nearest object slot is {np.median(seen):.2f} m from the colour's centroid (median), "
          f"{np.quantile(seen, 0.9):.2f} m (p90), {np.quantile(seen, 0.99):.2f} m (p99); no object slot for {np.isinf(e).mean():.1%}")
    w = np.concatenate(wide)
    ego_y, ego_x = ego_on_grid(BEVConfig(), res)
    print(f"slots of no single vehicle (mean spread >= {COMPACT_SPREAD}): {len(w) / total:.0%} of all; their centroid "
          f"median (y, x) = ({np.median(w[:, 0]):.2f}, {np.median(w[:, 1]):.2f}) on the grid, the ego at "
          f"({ego_y:.2f}, {ego_x:.2f}): {(ego_y - np.median(w[:, 0])) * m:.1f} m ahead")

if __name__ == "__main__":
    main()
