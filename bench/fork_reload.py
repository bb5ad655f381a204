"""Why the expert's fork runs in its own SUMO process and restarts from the saved state
(bevkit.backends.sumo.fork), measured on `sumo-smoke` route smoke-a, run 0's traffic:

    python bench/fork_reload.py

1. Reloading into the episode (the old fork): the background traffic after 240 steps of a
   braking / driving ego, with an in-process save, 20-step look-ahead and `loadState` every 5
   steps, against the same episode without forks: the largest position difference [m].
2. Repeated `loadState` of one state in one process, each followed by the same 20 steps,
   against restarting the simulation from it (`load --load-state`): where one vehicle ends,
   three times each.
3. The cost of one look-ahead of 20 steps, both ways [ms] (mean of the forks in 1.).
4. TraCI speed caps and state files: three moving background vehicles are capped at 0 m/s and
   the state saved; their speeds 2 s later in the episode (capped: braking) and in a fork
   restarted from that state (driving on their own if the cap did not travel).
"""
import os
import time

import numpy as np

os.environ.setdefault("LIBSUMO_AS_TRACI", "quiet")
import libsumo  # noqa: E402

from bevkit.backends import make_backend  # noqa: E402
from bevkit.backends.sumo.fork import ExpertFork  # noqa: E402
from bevkit.control import Control  # noqa: E402
from bevkit.eval.benchmarks import get_benchmark  # noqa: E402

STEPS, EVERY, AHEAD = 240, 5, 20


def start():
    bench = get_benchmark("sumo-smoke")
    b = make_backend(bench.backend, **bench.backend_options())
    spec = bench.plan(b)[0]
    b.start(spec, bench.traffic_seed(spec.route_id, 0), expert=False)
    return b


def control(k: int) -> Control:
    return Control(0.0, 0.5, 0.0) if k % 60 < 30 else Control(0.0, 0.0, 1.0)


def traffic(in_process_forks: bool) -> tuple[dict, list[float]]:
    """Every vehicle's position [m] after STEPS steps, and the cost of each in-process fork [s]."""
    b = start()
    path, cost = os.path.join(b._tmp.name, "fork.xml"), []
    for k in range(STEPS):
        b.step(control(k))
        if in_process_forks and k % EVERY == 0:
            t0 = time.perf_counter()
            libsumo.simulation.saveState(path)
            for _ in range(AHEAD):
                libsumo.simulationStep()
            libsumo.simulation.loadState(path)
            b._hand_ego(False)  # a loaded state has no subscriptions and the ego SUMO's speed mode
            cost.append(time.perf_counter() - t0)
    out = {vid: np.array(libsumo.vehicle.getPosition(vid)) for vid in libsumo.vehicle.getIDList()}
    b.close()
    return out, cost


def main() -> None:
    plain, _ = traffic(False)
    forked, old_cost = traffic(True)
    common = plain.keys() & forked.keys()
    dev = max(float(np.hypot(*(plain[v] - forked[v]))) for v in common)
    print(f"1. reloading into the episode: after {STEPS} steps, {len(common)} vehicles in both runs, "
          f"{len(plain.keys() ^ forked.keys())} in only one; largest position difference {dev:.3f} m")

    b = start()
    for k in range(60):
        b.step(control(k))
    vid = next(v for v in libsumo.vehicle.getIDList() if v != "ego" and libsumo.vehicle.getSpeed(v) > 3)
    path = os.path.join(b._tmp.name, "state.xml")
    libsumo.simulation.saveState(path)
    fork = ExpertFork(b._sumo_args)
    c = fork.conn
    ends, restart_cost = {"loadState": [], "restart": []}, []
    for way in ("loadState", "restart"):
        for _ in range(3):
            t0 = time.perf_counter()
            c.simulation.loadState(path) if way == "loadState" else c.load([*fork.args, "--load-state", path])
            for _ in range(AHEAD):
                c.simulationStep()
            if way == "restart":
                restart_cost.append(time.perf_counter() - t0)
            ends[way].append(c.vehicle.getLanePosition(vid))
    for way, pos in ends.items():
        print(f"2. {way:9s} three times, then {AHEAD} steps: {vid} at " + ", ".join(f"{p:.6f}" for p in pos) + " m along its lane")
    print(f"3. one look-ahead of {AHEAD} steps: in the episode's process {1000 * np.mean(old_cost):.0f} ms "
          f"(save, steps, loadState); in the fork's process {1000 * np.mean(restart_cost):.0f} ms (restart, steps)")

    movers = [v for v in libsumo.vehicle.getIDList() if v != "ego" and libsumo.vehicle.getSpeed(v) > 3][:3]
    for v in movers:
        libsumo.vehicle.setSpeed(v, 0.0)
    libsumo.simulationStep()
    libsumo.simulation.saveState(path)
    c.load([*fork.args, "--load-state", path])
    for _ in range(AHEAD):
        c.simulationStep()
        libsumo.simulationStep()
    print("4. capped at 0 m/s, 2 s later [m/s]: " + "; ".join(
        f"{v} {libsumo.vehicle.getSpeed(v):.2f} in the episode, {c.vehicle.getSpeed(v):.2f} in the fork" for v in movers))
    fork.close()
    b.close()


if __name__ == "__main__":
    main()
