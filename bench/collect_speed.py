"""Collection speed against raw libsumo stepping of the same town and traffic.

For each (route, seed) the same episode runs twice in this process:
  raw      SumoBackend.start (same net, traffic, warm-up, ego) with the ego's
           subscriptions removed, then bare simulation steps (plus the traffic top-up
           both share) for as many steps as the collected episode took;
  collect  bevkit.episode.run_episode: read the state every step, score it with the
           driving metrics, record frames at 2 fps, build the tables.
Start-up (net load, warm-up, ego insertion) is timed separately and left out of both.
Times are this process's CPU time (both loops are single-threaded CPU work), so load from
other processes on a shared machine does not skew the ratio; the best of --repeats is kept.
Prints steps/s and frames/s of each and the overhead ratio; target overhead <= 30%.

    python bench/collect_speed.py [--town grid] [--episodes 4] [--route-length 400]
"""
from __future__ import annotations

import argparse
import statistics
import time

import libsumo

from bevkit.backends.sumo.backend import EGO, SumoBackend
from bevkit.episode import run_episode


class TimedBackend(SumoBackend):
    """Times its own start-up, so the benchmark can leave it out of the collect timing."""

    def start(self, *args, **kwargs):
        t0 = time.process_time()
        route = super().start(*args, **kwargs)
        self.start_seconds = time.process_time() - t0
        return route


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--town", default="grid")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--route-length", type=float, default=400.0)
    ap.add_argument("--density", type=float, default=8.0)
    ap.add_argument("--repeats", type=int, default=7, help="timings per episode; the best is kept")
    args = ap.parse_args()

    backend = TimedBackend(density=args.density)
    rows, pair_ratios = [], []
    for i in range(args.episodes):
        spec = backend.plan_route(args.town, f"bench{i}", args.route_length, seed=i)
        seed = 1000 + i
        t_raw, t_col = [], []
        for _ in range(args.repeats):
            t0 = time.process_time()
            ep = run_episode(backend, spec, seed)
            t_col.append(time.process_time() - t0 - backend.start_seconds)
            steps, frames = ep.steps, ep.frames.num_rows

            backend.start(spec, seed)
            libsumo.vehicle.unsubscribeContext(EGO, libsumo.constants.CMD_GET_VEHICLE_VARIABLE, backend.radius)
            t0 = time.process_time()
            for _ in range(steps):
                backend._advance()
            t_raw.append(time.process_time() - t0)
            n_veh = libsumo.vehicle.getIDCount()
            backend.close()
        raw, col = min(t_raw), min(t_col)
        # noise on a shared machine comes in bursts: a raw run and the collect run just before
        # it see the same conditions, so the per-pair ratio is the steadier estimate
        pair_ratios.extend(c / r for c, r in zip(t_col, t_raw))
        rows.append((steps, frames, raw, col))
        print(f"episode {i}: {steps} steps, {frames} frames, {n_veh} vehicles | raw {steps / raw:7.0f} steps/s | "
              f"collect {steps / col:7.0f} steps/s {frames / col:6.0f} frames/s | overhead {col / raw - 1:+.0%}")
    steps = sum(r[0] for r in rows)
    frames = sum(r[1] for r in rows)
    raw = sum(r[2] for r in rows)
    col = sum(r[3] for r in rows)
    print(f"total: raw {steps / raw:.0f} steps/s; collect {steps / col:.0f} steps/s, {frames / col:.0f} frames/s "
          f"per worker; ratio collect/raw time {col / raw:.2f} (overhead {col / raw - 1:+.0%}, target <= +30%); "
          f"median per-episode overhead {statistics.median(r[3] / r[2] - 1 for r in rows):+.0%}")
    print(f"median over {len(pair_ratios)} back-to-back (collect, raw) pairs: overhead "
          f"{statistics.median(pair_ratios) - 1:+.0%} (target <= +30%)")


if __name__ == "__main__":
    main()
