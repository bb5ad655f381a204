"""Collection speed against raw libsumo stepping of the same towns, traffic and episodes.

Per step, for each town (grid, spider, random by default, at density 10) and each (route,
seed), the same episode runs in this process, collection and raw interleaved --repeats times:
  raw      SumoBackend.start (same net, traffic, warm-up, ego) with the ego's
           subscriptions removed, then bare simulation steps (plus the traffic top-up
           both share) for as many steps as the collected episode took;
  collect  bevkit.episode.run_episode: read the state every step, score it with the
           driving metrics, record frames at 2 fps, build the tables.
Start-up (net load, warm-up, ego insertion) is timed separately and left out of both. The
town's overhead is its collect time over its raw time, less 1, from each episode's fastest
run of each; the median over the back-to-back (collect, raw) pairs is printed beside it.
Target: overhead <= +10% in every town.

Whole command: `bevkit collect` on --cli-routes routes per town (--cli-workers processes),
start-up included (imports, route planning, net loading, warm-up, writing the dataset),
against raw stepping of every attempt it ran (SumoBackend.start and the same number of bare
steps, in this process, where each net is already loaded). Target: ratio <= 1.2.

Times are CPU time (this process's, or the command's and its workers'), so load from other
processes on a shared machine does not skew the ratios.

    python bench/collect_speed.py [--town grid --town spider --town random] [--episodes 3]
        [--repeats 3] [--cli-routes 8] [--cli-workers 2] [--no-cli]
"""
from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import libsumo
import pyarrow.parquet as pq

from bevkit.backends.base import RouteSpec
from bevkit.backends.sumo.backend import EGO, SumoBackend
from bevkit.episode import run_episode

STEP_TARGET = 0.10  # collect time over raw time, less 1, per town
CLI_TARGET = 1.2  # the whole command's CPU time over raw stepping's


class TimedBackend(SumoBackend):
    """Times its own start-up, so the benchmark can leave it out of the collect timing."""

    def start(self, *args, **kwargs):
        t0 = time.process_time()
        route = super().start(*args, **kwargs)
        self.start_seconds = time.process_time() - t0
        return route


def raw_steps(backend: TimedBackend, spec: RouteSpec, seed: int, steps: int) -> float:
    """[s] CPU time of `steps` bare simulation steps after the episode's start-up."""
    backend.start(spec, seed)
    libsumo.vehicle.unsubscribeContext(EGO, libsumo.constants.CMD_GET_VEHICLE_VARIABLE, backend.radius)
    t0 = time.process_time()
    for _ in range(steps):
        backend._advance()
    seconds = time.process_time() - t0
    backend.close()
    return seconds


def town_overhead(backend: TimedBackend, town: str, args) -> tuple[float, float]:
    """-> (overhead from the fastest runs, median back-to-back pair overhead) in one town."""
    raw_total = col_total = 0.0
    pairs = []
    for i in range(args.episodes):
        spec = backend.plan_route(town, f"bench{i}", args.route_length, seed=i)
        seed = 1000 + i
        t_raw, t_col = [], []
        for _ in range(args.repeats):
            t0 = time.process_time()
            ep = run_episode(backend, spec, seed)
            t_col.append(time.process_time() - t0 - backend.start_seconds)
            t_raw.append(raw_steps(backend, spec, seed, ep.steps))
        raw, col = min(t_raw), min(t_col)
        raw_total, col_total = raw_total + raw, col_total + col
        pairs.extend(c / r - 1 for c, r in zip(t_col, t_raw))
        print(f"  {town} episode {i}: {ep.steps} steps, {ep.frames.num_rows} frames | raw {ep.steps / raw:6.0f} "
              f"steps/s | collect {ep.steps / col:6.0f} steps/s | overhead {col / raw - 1:+.1%}", flush=True)
    return col_total / raw_total - 1, statistics.median(pairs)


def cli_ratio(backend: TimedBackend, args) -> tuple[float, float, int]:
    """-> (the command's CPU time [s], raw stepping's [s], attempts) for one `bevkit collect`."""
    with tempfile.TemporaryDirectory(prefix="bench-collect-") as tmp:
        root = Path(tmp) / "ds"
        cmd = [sys.executable, "-m", "bevkit", "collect", str(root), "--density", str(args.density),
               "--routes", str(args.cli_routes), "--route-length", str(args.route_length),
               "--workers", str(args.cli_workers)]
        for town in args.towns:
            cmd += ["--town", town]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            sys.exit(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cli = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        routes = {r["route_id"]: r for r in pq.read_table(root / "routes.parquet").to_pylist()}
        attempts = pq.read_table(root / "attempts.parquet").to_pylist()
    raw = 0.0
    for a in attempts:
        spec = RouteSpec(**{**routes[a["route_id"]], "edges": tuple(routes[a["route_id"]]["edges"])})
        raw += raw_steps(backend, spec, a["seed"], a["steps"]) + backend.start_seconds
    return cli, raw, len(attempts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--town", dest="towns", action="append", help="repeat for several (default: grid, spider, random)")
    ap.add_argument("--episodes", type=int, default=3, help="routes per town, one seed each")
    ap.add_argument("--route-length", type=float, default=400.0)
    ap.add_argument("--density", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3, help="interleaved (collect, raw) runs per episode")
    ap.add_argument("--cli-routes", type=int, default=8, help="routes per town for the whole command")
    ap.add_argument("--cli-workers", type=int, default=2)
    ap.add_argument("--no-cli", action="store_true", help="leave the whole command out")
    args = ap.parse_args()
    args.towns = args.towns or ["grid", "spider", "random"]

    backend = TimedBackend(density=args.density)
    print(f"per step, density {args.density:g}, {args.episodes} episodes per town, best of {args.repeats}:")
    results = {town: town_overhead(backend, town, args) for town in args.towns}
    for town, (overhead, pair) in results.items():
        ok = "ok" if overhead <= STEP_TARGET else "OVER"
        print(f"{town:>8}: overhead {overhead:+.1%} (median back-to-back pair {pair:+.1%}); "
              f"target <= {STEP_TARGET:+.0%} [{ok}]")
    if args.no_cli:
        return
    cli, raw, n = cli_ratio(backend, args)
    ok = "ok" if cli / raw <= CLI_TARGET else "OVER"
    print(f"bevkit collect ({len(args.towns)} towns x {args.cli_routes} routes, {n} attempts, "
          f"{args.cli_workers} workers): {cli:.1f} s CPU, start-up included; raw stepping of the same "
          f"attempts {raw:.1f} s; ratio {cli / raw:.2f} (target <= {CLI_TARGET}) [{ok}]")


if __name__ == "__main__":
    main()
