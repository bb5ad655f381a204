"""Rasterisation speed, size on disk and read speed of the BEV store, on one core, with
highway-env's own renderer of a comparable frame as a reference point (same run).

Targets on one core: >= 1,500 frames/s without enlargement, >= 800 with, <= 6 KB of BEV per
frame on disk, >= 20,000 frames/s read.

    python bench/rasterize_speed.py [--dataset DS]   # default: collects a small SUMO dataset
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from bevkit.raster.bev import MapRaster  # noqa: E402
from bevkit.raster.render import EpisodeRasterizer, RasterConfig, map_from_tables  # noqa: E402
from bevkit.raster.store import BEVStore, unpack_bev, write_episode  # noqa: E402
from bevkit.stores import layout  # noqa: E402
from bevkit.stores.io import read_json, read_parquet  # noqa: E402


def raster_fps(root: Path, cfg: RasterConfig, episodes: list[str], repeats: int = 2) -> tuple[float, list]:
    maps: dict[str, MapRaster] = {}
    outs, best = [], float("inf")
    for _ in range(repeats):
        total, frames, outs = 0.0, 0, []
        for ep in episodes:
            town = read_json(layout.episode_dir(root, ep) / "episode.json")["route"]["town"]
            if town not in maps:
                maps[town] = MapRaster(map_from_tables(town, read_parquet(layout.map_path(root, town), "map_lanes")),
                                       cfg.bev)
            tables = [read_parquet(layout.episode_dir(root, ep) / f"{n}.parquet", n)
                      for n in ("frames", "actors", "lights", "route")]
            t0 = time.perf_counter()
            out = EpisodeRasterizer(cfg, maps[town]).run(*tables, episode_seed=1)
            total += time.perf_counter() - t0
            frames += len(out.bev)
            outs.append(out)
        best = min(best, total)
    return frames / best, outs


def highway_env_fps(n: int = 200) -> float:
    """highway-env drawing its own top view at 192 x 192 (pygame, offscreen)."""
    import gymnasium as gym
    import highway_env  # noqa: F401

    env = gym.make("highway-fast-v0", render_mode="rgb_array",
                   config={"screen_width": 192, "screen_height": 192, "scaling": 5.0, "offscreen_rendering": True})
    env.reset(seed=0)
    env.render()
    t0 = time.perf_counter()
    for _ in range(n):
        env.unwrapped.viewer.display()
        env.unwrapped.viewer.get_image()
    fps = n / (time.perf_counter() - t0)
    env.close()
    return fps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path)
    ap.add_argument("--episodes", type=int, default=4)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    root = args.dataset
    if root is None:
        from bevkit.stages.collect import CollectConfig, collect
        root = Path(tempfile.mkdtemp(prefix="bevkit-bench-")) / "ds"
        collect(root, CollectConfig(routes=args.episodes, density=12.0), progress=False)
    episodes = layout.kept_episodes(root)[: args.episodes]

    plain, outs = raster_fps(root, RasterConfig(enlarge=False), episodes)
    grown, _ = raster_fps(root, RasterConfig(enlarge=True), episodes)
    boxes, _ = raster_fps(root, RasterConfig(enlarge=True, enlarge_method="boxes"), episodes)
    frames = sum(len(o.bev) for o in outs)
    print(f"frames {frames} from {len(episodes)} episodes ({root})")
    print(f"rasterise, one core: plain {plain:.0f} frames/s (target >= 1500), enlarged (components) "
          f"{grown:.0f} frames/s (target >= 800), enlarged (boxes) {boxes:.0f} frames/s")

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        sizes = {"bev": 0, "savi": 0, "instances": 0}
        for ep, out in zip(episodes, outs):
            write_episode(Path(tmp) / "bev" / f"{ep}.zarr", out, {})
        write_s = time.perf_counter() - t0
        for name in sizes:
            sizes[name] = sum(f.stat().st_size for f in Path(tmp).glob(f"bev/*.zarr/{name}/**/*") if f.is_file())
        print(f"write {frames / write_s:.0f} frames/s; on disk per frame: BEV {sizes['bev'] / frames:.0f} B "
              f"(target <= 6000), SAVi image {sizes['savi'] / frames:.0f} B, instances {sizes['instances'] / frames:.0f} B")
        store = BEVStore(Path(tmp))
        best_packed, best_unpacked = 0.0, 0.0
        for _ in range(3):
            t0 = time.perf_counter()
            packed = [store.group(ep)["bev"][:] for ep in store.episodes]
            t1 = time.perf_counter()
            for p in packed:
                unpack_bev(p, 192, 192)
            t2 = time.perf_counter()
            best_packed = max(best_packed, frames / (t1 - t0))
            best_unpacked = max(best_unpacked, frames / (t2 - t0))
        print(f"read BEV: {best_packed:.0f} frames/s decompressed, still bit-packed (target >= 20000); "
              f"{best_unpacked:.0f} frames/s unpacked to uint8")
    ref = highway_env_fps()
    print(f"reference: highway-env renders its own 192 x 192 top view at {ref:.0f} frames/s; "
          f"bevkit rasterises {plain / ref:.1f}x that (plain), {grown / ref:.1f}x (enlarged)")


if __name__ == "__main__":
    main()
