"""The same collect through the local process pool and through Ray, interleaved.

Each repeat runs `bevkit collect` (as a subprocess, start-up included: what a user waits for)
into a fresh folder, once with the local pool and once with `--executor ray` on a Ray cluster
started for the benchmark (`ray start --head --num-cpus WORKERS`, so Ray's own start-up is
paid once, as on a cluster that is already up; its workers at niceness 0, as the local pool's
are, where Ray's default of 15 would yield to any other load), alternating which goes first. Prints each
run's wall time, both medians and Ray's overhead (median Ray / median local - 1; target
<= 10%), and checks that both made the same dataset (`bevkit.stores.digest`).

    python bench/executor_speed.py [--routes 16] [--workers 2] [--repeats 2]
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bevkit.stores.digest import content


def collect(folder: Path, args, executor: list[str], env: dict) -> float:
    cmd = [sys.executable, "-m", "bevkit", "collect", str(folder), "--routes", str(args.routes),
           "--route-length", str(args.route_length), "--workers", str(args.workers), "--quiet", *executor]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--routes", type=int, default=16)
    ap.add_argument("--route-length", type=float, default=400.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="bevkit-executor-"))
    env = {**os.environ, "BEVKIT_CACHE": os.environ.get("BEVKIT_CACHE", str(work / "cache"))}
    subprocess.run(["ray", "start", "--head", "--num-cpus", str(args.workers), "--include-dashboard=false",
                    "--disable-usage-stats"], check=True, env={**env, "RAY_worker_niceness": "0"},
                   stdout=subprocess.DEVNULL)
    ray_env = {**env, "RAY_ADDRESS": "auto"}
    try:
        collect(work / "warm", args, [], env)  # the town cache and the page cache, for neither to pay
        times: dict[str, list[float]] = {"local": [], "ray": []}
        for r in range(args.repeats):
            for kind in (("local", "ray") if r % 2 == 0 else ("ray", "local")):
                folder = work / f"{kind}{r}"
                t = collect(folder, args, ["--executor", "ray"] if kind == "ray" else [],
                            ray_env if kind == "ray" else env)
                times[kind].append(t)
                print(f"repeat {r} {kind:5s} {t:7.1f} s", flush=True)
        same = content(work / "local0") == content(work / "ray0")
        local, ray = statistics.median(times["local"]), statistics.median(times["ray"])
        print(f"\n{args.routes} routes, {args.workers} workers: local pool {local:.1f} s, Ray {ray:.1f} s (medians); "
              f"Ray overhead {100 * (ray / local - 1):+.1f}% (target <= +10%); same dataset: {same}")
    finally:
        subprocess.run(["ray", "stop", "--force"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
