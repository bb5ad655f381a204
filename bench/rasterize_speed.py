"""Rasterisation speed per SUMO town in frames per CPU-second, bytes per frame of every
stored array, and read speed of the BEV store, on one core; highway-env's own renderer of a
comparable frame as a reference point (same run).

Targets: >= 3,000 frames per CPU-second without enlargement and >= 1,500 with (components)
on each of the towns grid, spider and random; <= 6,000 B of BEV per frame on disk;
>= 20,000 frames/s read.

    python bench/rasterize_speed.py [--dataset DS] [--routes 2] [--rounds 5] [--reference CHECKOUT]

Without --dataset it collects a small dataset (--routes routes of 300 m in each town) into a
temporary folder. Times are this process's CPU time (time.process_time) of
EpisodeRasterizer.run alone: the tables are read and the town rasters drawn beforehand. The
configs take turns round by round, after one untimed round (a worker process that has
rasterised episodes before), and each figure is the median of the rounds.

--reference CHECKOUT times another bevkit (a checkout of it, e.g. `git worktree add /tmp/ref
main`) on the same episodes in a child process, its rounds interleaved with this one's, and
prints the median of the per-round ratios and whether both wrote the same arrays, bit for bit.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

import bevkit  # noqa: E402
from bevkit.raster.bev import MapRaster  # noqa: E402
from bevkit.raster.render import EpisodeRasterizer, RasterConfig, colour_seed, map_from_tables  # noqa: E402
from bevkit.raster.store import BEVStore, unpack_bev, write_episode  # noqa: E402
from bevkit.stores import layout  # noqa: E402
from bevkit.stores.io import read_json, read_parquet  # noqa: E402

TOWNS = ("grid", "spider", "random")
CONFIGS = {"plain": RasterConfig(enlarge=False), "enlarged (components)": RasterConfig(enlarge=True),
           "enlarged (boxes)": RasterConfig(enlarge=True, enlarge_method="boxes")}
TARGETS = {"plain": 3000, "enlarged (components)": 1500}  # [frames per CPU-second], each town
ARRAYS = ("bev", "savi", "instances")


def load(root: Path, episodes: list[str]) -> tuple[list[tuple[str, str, list]], dict[str, MapRaster]]:
    """(episode, town, tables) of each episode and each town's static raster."""
    work, maps = [], {}
    for ep in episodes:
        town = read_json(layout.episode_dir(root, ep) / "episode.json")["route"]["town"]
        if town not in maps:
            lanes = read_parquet(layout.map_path(root, town), "map_lanes")
            maps[town] = MapRaster(map_from_tables(town, lanes), RasterConfig().bev)
        work.append((ep, town, [read_parquet(layout.episode_dir(root, ep) / f"{n}.parquet", n)
                                for n in ("frames", "actors", "lights", "route")]))
    return work, maps


def one_round(work: list, maps: dict[str, MapRaster]) -> dict:
    """{config: {"towns": {town: [frames, CPU seconds]}, "sha256": of every array written}}."""
    result = {}
    for name, cfg in CONFIGS.items():
        towns: dict[str, list] = {}
        digest = hashlib.sha256()
        for ep, town, tables in work:
            t0 = time.process_time()
            out = EpisodeRasterizer(cfg, maps[town]).run(*tables, episode_seed=colour_seed(cfg, ep))
            seconds = time.process_time() - t0
            frames_seconds = towns.setdefault(town, [0, 0.0])
            frames_seconds[0] += len(out.bev)
            frames_seconds[1] += seconds
            for data in (bev_packed(out), out.savi, out.instances):
                digest.update(data.tobytes())
        result[name] = {"towns": towns, "sha256": digest.hexdigest()}
    return result


def bev_packed(out) -> np.ndarray:
    """The BEV of an EpisodeRaster bit-packed, as stored (a bevkit that holds it unpacked packs it here)."""
    packed = getattr(out, "packed", None)
    return packed if packed is not None else np.packbits(out.bev.reshape(len(out.bev), 8, -1), axis=-1)


def reference_round(checkout: Path, root: Path, episodes: list[str]) -> dict:
    """One round of the bevkit at `checkout`, in a child process."""
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    cmd = [sys.executable, __file__, "--dataset", str(root), "--round-json", *episodes]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(run.stdout.splitlines()[-1])


def fps(town_figures: dict, towns: list[str]) -> float:
    frames = sum(town_figures[t][0] for t in towns)
    return frames / max(sum(town_figures[t][1] for t in towns), 1e-9)


def medians(rounds: list[dict], towns: list[str]) -> dict[str, dict[str, float]]:
    """{config: {town or "all": median frames per CPU-second over the rounds}}."""
    return {name: {col: statistics.median(fps(r[name]["towns"], [col] if col != "all" else towns) for r in rounds)
                   for col in [*towns, "all"]} for name in CONFIGS}


def print_speed(own: list[dict], ref: list[dict], towns: list[str]) -> None:
    cols = [*towns, "all"]
    print(f"rasterise, frames per CPU-second on one core, median of {len(own)} rounds:")
    print(f"  {'config':24s}" + "".join(f"{c:>9s}" for c in cols) + "   target (each town)")
    mine = medians(own, towns)
    theirs = medians(ref, towns) if ref else {}
    for name in CONFIGS:
        target = f"   >= {TARGETS[name]}" if name in TARGETS else ""
        print(f"  {name:24s}" + "".join(f"{mine[name][c]:9.0f}" for c in cols) + target)
        if ref:
            print(f"  {'  reference':24s}" + "".join(f"{theirs[name][c]:9.0f}" for c in cols))
            ratio = {c: statistics.median(fps(a[name]["towns"], [c] if c != "all" else towns) /
                                          fps(b[name]["towns"], [c] if c != "all" else towns)
                                          for a, b in zip(own, ref)) for c in cols}
            same = all(a[name]["sha256"] == b[name]["sha256"] for a, b in zip(own, ref))
            print(f"  {'  ratio (per round)':24s}" + "".join(f"{ratio[c]:8.2f}x" for c in cols)
                  + f"   arrays {'identical' if same else 'DIFFER'} to the reference's")
    for name, target in TARGETS.items():
        low = [t for t in towns if mine[name][t] < target]
        print(f"  {name}: " + (f"below target in {', '.join(low)}" if low else "target met in every town"))


def stored_sizes(work: list, maps: dict[str, MapRaster], tmp: Path) -> None:
    """Every array of the default (enlarged) store as written, in bytes per frame."""
    cfg = RasterConfig()
    frames, write_s = 0, 0.0
    for ep, town, tables in work:
        out = EpisodeRasterizer(cfg, maps[town]).run(*tables, episode_seed=colour_seed(cfg, ep))
        t0 = time.process_time()
        write_episode(tmp / "bev" / f"{ep}.zarr", out, cfg.params())
        write_s += time.process_time() - t0
        frames += len(out.bev)
    files = [f for f in (tmp / "bev").rglob("*") if f.is_file()]
    per_array = {a: sum(f.stat().st_size for f in files if f.relative_to(tmp / "bev").parts[1] == a) for a in ARRAYS}
    total = sum(f.stat().st_size for f in files)
    print(f"write {frames / write_s:.0f} frames per CPU-second; on disk per frame: "
          + ", ".join(f"{a} {b / frames:.0f} B" for a, b in per_array.items())
          + f" (BEV target <= 6000), group metadata {(total - sum(per_array.values())) / frames:.0f} B, "
          f"all {total / frames:.0f} B")
    store = BEVStore(tmp)
    packed_fps, unpacked_fps = [], []
    for _ in range(3):
        t0 = time.process_time()
        packed = [store.packed(ep) for ep in store.episodes]
        t1 = time.process_time()
        for p in packed:
            unpack_bev(p, cfg.bev.size, cfg.bev.size)
        t2 = time.process_time()
        packed_fps.append(frames / (t1 - t0))
        unpacked_fps.append(frames / (t2 - t0))
    print(f"read BEV, per CPU-second: {statistics.median(packed_fps):.0f} frames decompressed, still bit-packed "
          f"(target >= 20000); {statistics.median(unpacked_fps):.0f} frames unpacked to uint8")


def highway_env_fps(n: int = 200) -> float:
    """highway-env drawing its own top view at 192 x 192 (pygame, offscreen), per CPU-second."""
    import gymnasium as gym
    import highway_env  # noqa: F401

    env = gym.make("highway-fast-v0", render_mode="rgb_array",
                   config={"screen_width": 192, "screen_height": 192, "scaling": 5.0, "offscreen_rendering": True})
    env.reset(seed=0)
    env.render()
    t0 = time.process_time()
    for _ in range(n):
        env.unwrapped.viewer.display()
        env.unwrapped.viewer.get_image()
    frames_per_s = n / (time.process_time() - t0)
    env.close()
    return frames_per_s


def collect_small(routes: int) -> Path:
    from bevkit.stages.collect import CollectConfig, collect

    root = Path(tempfile.mkdtemp(prefix="bevkit-bench-")) / "ds"
    collect(root, CollectConfig(towns=TOWNS, routes=routes, route_length=300.0, density=12.0), progress=False)
    return root


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, help="a collected dataset (default: collect a small one)")
    ap.add_argument("--routes", type=int, default=2, help="routes per town of the dataset collected")
    ap.add_argument("--episodes", type=int, help="at most this many episodes per town")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reference", type=Path, help="a checkout of the bevkit to compare with")
    ap.add_argument("--round-json", nargs="+", metavar="EPISODE", help=argparse.SUPPRESS)  # --reference's child
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if args.round_json:
        work, maps = load(args.dataset, args.round_json)
        one_round(work, maps)  # untimed: a worker that has rasterised episodes before
        print(json.dumps(one_round(work, maps)))
        return
    root = args.dataset or collect_small(args.routes)
    kept = layout.kept_episodes(root)
    work, maps = load(root, kept)
    by_town = {t: [w for w in work if w[1] == t][: args.episodes] for t in sorted({w[1] for w in work})}
    work = [w for t in by_town.values() for w in t]
    towns = [t for t in TOWNS if t in by_town] + [t for t in by_town if t not in TOWNS]
    frames = sum(w[2][0].num_rows for w in work)
    print(f"bevkit from {Path(bevkit.__file__).parent}; {frames} frames from {len(work)} episodes ("
          + ", ".join(f"{t} {len(by_town[t])}" for t in towns) + f") of {root}")
    own, ref = [], []
    one_round(work, maps)  # untimed: a worker that has rasterised episodes before
    for _ in range(args.rounds):
        if args.reference:
            ref.append(reference_round(args.reference, root, [w[0] for w in work]))
        own.append(one_round(work, maps))
    if args.reference:
        print(f"reference: bevkit from {args.reference}, in a child process, rounds interleaved")
    print_speed(own, ref, towns)
    with tempfile.TemporaryDirectory() as tmp:
        stored_sizes(work, maps, Path(tmp))
    plain = medians(own, towns)
    ref_fps = highway_env_fps()
    print(f"reference point: highway-env renders its own 192 x 192 top view at {ref_fps:.0f} frames per CPU-second; "
          f"bevkit rasterises {plain['plain']['all'] / ref_fps:.1f}x that (plain), "
          f"{plain['enlarged (components)']['all'] / ref_fps:.1f}x (enlarged)")


if __name__ == "__main__":
    main()
