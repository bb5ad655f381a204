"""Collection speed against raw libsumo stepping of the same towns, traffic and episodes.

Per step, for each town (grid, spider, random by default, at density 10) and each (route,
seed), the same episode runs in this process, collection, raw and read interleaved --repeats times:
  raw      SumoBackend.start (same net, traffic, warm-up, ego) with the ego's
           subscriptions removed, then bare simulation steps (plus the traffic top-up
           both share) for as many steps as the collected episode took;
  collect  bevkit.episode.run_episode: read the state every step, score it with the
           driving metrics, record frames at 2 fps, build the tables.
  read     raw, with the ego's context subscription kept and its results fetched every
           step: what any state read costs inside SUMO and libsumo, the floor of collect.
Start-up (net load, warm-up, ego insertion) is timed separately and left out of all. The
town's overhead is its collect time over its raw time, less 1, from each episode's fastest
run of each; the median over the back-to-back (collect, raw) pairs is printed beside it, and
the share of collect's and raw's time spent outside libsumo.simulationStep (Python, the
traffic top-up both share), which load bursts skew less: it is timed within each run.
Target: overhead <= +10% in every town.

Whole command: `bevkit collect` on --cli-routes routes per town (--cli-workers processes),
start-up included (imports, route planning, net loading, warm-up, writing the dataset),
against raw stepping of every attempt it ran (SumoBackend.start and the same number of bare
steps, in this process, where each net is already loaded), alternated --cli-repeats times,
the fastest of each kept. Beside it, with one worker, the ratio of each one's time over its
time inside simulationStep, timed within each run. Target: ratio <= 1.2.

Times are CPU time (this process's, or the command's and its workers'): load from other
processes skews it less than wall time, but still does (shared caches, a virtual machine's
cores), so that ratios of separate runs vary by tens of percent on a busy machine; the
splits timed within each run vary far less.

    python bench/collect_speed.py [--town grid --town spider --town random] [--episodes 3]
        [--repeats 3] [--cli-routes 8] [--cli-repeats 2] [--cli-workers 1] [--no-cli]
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


class StepTimer:
    """Within `with`, the CPU time spent inside libsumo.simulationStep from the latest
    `reset()` on (`seconds`)."""

    def __init__(self):
        self.seconds, self._step = 0.0, libsumo.simulationStep

    def reset(self) -> None:
        self.seconds = 0.0

    def _timed(self, *args, **kwargs):
        t0 = time.process_time()
        out = self._step(*args, **kwargs)
        self.seconds += time.process_time() - t0
        return out

    def __enter__(self) -> "StepTimer":
        libsumo.simulationStep = self._timed
        return self

    def __exit__(self, *exc) -> None:
        libsumo.simulationStep = self._step


def raw_steps(backend: TimedBackend, spec: RouteSpec, seed: int, steps: int, read: bool = False) -> tuple[float, float]:
    """-> CPU time [s] of `steps` bare simulation steps after the episode's start-up, and of
    it inside libsumo.simulationStep; `read`: with the ego's context subscription kept and its
    results fetched every step."""
    backend.start(spec, seed)
    if not read:
        libsumo.vehicle.unsubscribeContext(EGO, libsumo.constants.CMD_GET_VEHICLE_VARIABLE, backend.radius)
    results = libsumo.vehicle.getContextSubscriptionResults
    with StepTimer() as timer:
        t0 = time.process_time()
        for _ in range(steps):
            backend._advance()
            if read:
                results(EGO)
        seconds = time.process_time() - t0
    backend.close()
    return seconds, timer.seconds


def collect_run(backend: TimedBackend, spec: RouteSpec, seed: int) -> tuple[float, float, int, int]:
    """-> (CPU time [s] of the episode less its start-up, of it inside libsumo.simulationStep
    [s], steps, frames) of one collected episode."""
    with StepTimer() as timer:
        start = backend.start

        def timed_start(*args, **kwargs):  # the episode's own steps only, not the warm-up's
            route = start(*args, **kwargs)
            timer.reset()
            return route
        backend.start = timed_start
        t0 = time.process_time()
        try:
            ep = run_episode(backend, spec, seed)
        finally:
            del backend.start
    return time.process_time() - t0 - backend.start_seconds, timer.seconds, ep.steps, ep.frames.num_rows


def town_overhead(backend: TimedBackend, town: str, args) -> dict[str, float]:
    """One town's overheads: `collect` (from each episode's fastest runs), `pair` (median
    back-to-back pair), `read` (the read reference's), and the time outside simulationStep over
    the time inside it, within the same runs, of collect (`col_out`) and of raw (`raw_out`)."""
    tot = dict.fromkeys(("col", "col_in", "raw", "raw_in", "read"), 0.0)
    pairs = []
    for i in range(args.episodes):
        spec = backend.plan_route(town, f"bench{i}", args.route_length, seed=i)
        seed = 1000 + i
        runs: dict[str, list[tuple[float, float]]] = {"col": [], "raw": [], "read": []}
        for _ in range(args.repeats):
            col, col_in, steps, frames = collect_run(backend, spec, seed)
            runs["col"].append((col, col_in))
            runs["raw"].append(raw_steps(backend, spec, seed, steps))
            runs["read"].append(raw_steps(backend, spec, seed, steps, read=True))
        (col, col_in), (raw, raw_in), (read, _) = (min(runs[k]) for k in ("col", "raw", "read"))
        for key, value in zip(tot, (col, col_in, raw, raw_in, read)):
            tot[key] += value
        pairs.extend(c / r - 1 for (c, _), (r, _) in zip(runs["col"], runs["raw"]))
        print(f"  {town} episode {i}: {steps} steps, {frames} frames | raw {steps / raw:6.0f} steps/s | "
              f"collect {steps / col:6.0f} steps/s | overhead {col / raw - 1:+.1%} (read alone {read / raw - 1:+.1%}; "
              f"outside simulationStep: collect {col / col_in - 1:+.1%}, raw {raw / raw_in - 1:+.1%})", flush=True)
    return dict(collect=tot["col"] / tot["raw"] - 1, pair=statistics.median(pairs), read=tot["read"] / tot["raw"] - 1,
                col_out=tot["col"] / tot["col_in"] - 1, raw_out=tot["raw"] / tot["raw_in"] - 1)


# Runs `bevkit collect` with libsumo.simulationStep timed (this process's CPU time inside it),
# written to the file named by the first argument at exit; the rest are the command's arguments.
CLI_HOOK = """
import atexit, runpy, sys, time
import libsumo
out, sys.argv = sys.argv[1], ["bevkit", *sys.argv[2:]]
step, inside = libsumo.simulationStep, [0.0]
def timed(*args, **kwargs):
    t0 = time.process_time()
    try:
        return step(*args, **kwargs)
    finally:
        inside[0] += time.process_time() - t0
libsumo.simulationStep = timed
atexit.register(lambda: open(out, "w").write(repr(inside[0])))
runpy.run_module("bevkit", run_name="__main__", alter_sys=True)
"""


def run_command(args) -> tuple[float, float, list[dict], dict[str, dict]]:
    """One `bevkit collect` -> its CPU time [s], the part inside simulationStep [s] (this
    process only: with --cli-workers 1 that is all of it), its attempts and routes."""
    with tempfile.TemporaryDirectory(prefix="bench-collect-") as tmp:
        root, inside = Path(tmp) / "ds", Path(tmp) / "inside.txt"
        cmd = [sys.executable, "-c", CLI_HOOK, str(inside), "collect", str(root), "--density", str(args.density),
               "--routes", str(args.cli_routes), "--route-length", str(args.route_length),
               "--workers", str(args.cli_workers), "--quiet"]
        for town in args.towns:
            cmd += ["--town", town]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        # run from the temporary folder: `-c` puts the working directory first on sys.path
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp)
        if done.returncode:
            sys.exit(f"bevkit collect failed:\n{done.stderr[-3000:]}")
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        routes = {r["route_id"]: r for r in pq.read_table(root / "routes.parquet").to_pylist()}
        return ((after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), float(inside.read_text()),
                pq.read_table(root / "attempts.parquet").to_pylist(), routes)


def raw_attempts(backend: TimedBackend, attempts: list[dict], routes: dict[str, dict]) -> tuple[float, float]:
    """Raw stepping of `attempts` -> its CPU time [s], start-up included, and the part inside
    simulationStep [s]."""
    raw = raw_in = 0.0
    for a in attempts:
        spec = RouteSpec(**{**routes[a["route_id"]], "edges": tuple(routes[a["route_id"]]["edges"])})
        with StepTimer() as timer:  # the start-up's warm-up steps too
            seconds, _ = raw_steps(backend, spec, a["seed"], a["steps"])
        raw += seconds + backend.start_seconds
        raw_in += timer.seconds
    return raw, raw_in


def cli_ratio(backend: TimedBackend, args) -> dict[str, float]:
    """`bevkit collect` and raw stepping of the same attempts, alternated --cli-repeats times ->
    the fastest command's CPU time `cli` [s] and its part inside simulationStep `cli_in`, the
    fastest raw stepping's `raw` [s] and `raw_in`, and the number of `attempts`."""
    cli_runs, raw_runs = [], []
    for _ in range(args.cli_repeats):
        cli, cli_in, attempts, routes = run_command(args)
        cli_runs.append((cli, cli_in))
        raw_runs.append(raw_attempts(backend, attempts, routes))
    (cli, cli_in), (raw, raw_in) = min(cli_runs), min(raw_runs)
    return dict(cli=cli, cli_in=cli_in, raw=raw, raw_in=raw_in, attempts=len(attempts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--town", dest="towns", action="append", help="repeat for several (default: grid, spider, random)")
    ap.add_argument("--episodes", type=int, default=3, help="routes per town, one seed each (0: the whole command only)")
    ap.add_argument("--route-length", type=float, default=400.0)
    ap.add_argument("--density", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3, help="interleaved (collect, raw, read) runs per episode")
    ap.add_argument("--cli-routes", type=int, default=8, help="routes per town for the whole command")
    ap.add_argument("--cli-repeats", type=int, default=2, help="(command, raw) runs, alternated; the fastest of each is kept")
    ap.add_argument("--cli-workers", type=int, default=1,
                    help="more share the machine's cores, which makes CPU time grow with the load")
    ap.add_argument("--no-cli", action="store_true", help="leave the whole command out")
    args = ap.parse_args()
    args.towns = args.towns or ["grid", "spider", "random"]

    backend = TimedBackend(density=args.density)
    if args.episodes > 0:
        per_step(backend, args)
    if not args.no_cli:
        whole_command(backend, args)


def per_step(backend: TimedBackend, args) -> None:
    print(f"per step, density {args.density:g}, {args.episodes} episodes per town, best of {args.repeats}:")
    results = {town: town_overhead(backend, town, args) for town in args.towns}
    for town, r in results.items():
        ok = "ok" if r["collect"] <= STEP_TARGET else "OVER"
        print(f"{town:>8}: overhead {r['collect']:+.1%} (median back-to-back pair {r['pair']:+.1%}); "
              f"target <= {STEP_TARGET:+.0%} [{ok}] | the ego's context subscription and its read alone "
              f"{r['read']:+.1%}; time outside simulationStep over the time inside it: collect "
              f"{r['col_out']:+.1%}, raw {r['raw_out']:+.1%}")


def whole_command(backend: TimedBackend, args) -> None:
    r = cli_ratio(backend, args)
    ratio = r["cli"] / r["raw"]
    ok = "ok" if ratio <= CLI_TARGET else "OVER"
    print(f"bevkit collect ({len(args.towns)} towns x {args.cli_routes} routes, {r['attempts']} attempts, "
          f"{args.cli_workers} workers): {r['cli']:.1f} s CPU, start-up included; raw stepping of the same "
          f"attempts {r['raw']:.1f} s; ratio {ratio:.2f} (target <= {CLI_TARGET}) [{ok}]")
    if args.cli_workers == 1:  # the hook sees the whole command only when it runs in one process
        # the same simulation inside simulationStep: the ratio of time outside it, timed within
        # each run, which load on the machine skews less than two runs a minute apart
        split = (r["cli"] / r["cli_in"]) / (r["raw"] / r["raw_in"])
        print(f"  time over the time inside simulationStep: command {r['cli'] / r['cli_in']:.3f}, raw "
              f"{r['raw'] / r['raw_in']:.3f}; their ratio {split:.2f} (the ego's context subscription, "
              f"inside simulationStep, is left out of it)")


if __name__ == "__main__":
    main()
