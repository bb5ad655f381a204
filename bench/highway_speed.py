"""Simulation speed of the highway backend against a plain highway-env loop.

    python bench/highway_speed.py [--scenario NAME|all] [--episodes N] [--density D]

For each scenario: expert episodes through bevkit's own loop (`run_episode`: the backend
steps, the driving metrics score every step, frames are recorded at 2 fps), then the same
number of simulation steps of a plain `env.step` loop on the same env id with the same cheap
observation the backend configures (the env's clock: `OBSERVATION`; highway-env's default pandas
Kinematics observation would cost the plain loop more than the simulation) and its default ego
(DiscreteMetaAction, IDLE), one env.step
per simulation step (policy_frequency = simulation_frequency) so both loops advance the same
simulated time per step, with the backend's traffic settings (the intersection's spawn
probability per env.step scaled to the same rate per second). Both in the same process, one after the
other, timed in this process's CPU time (load on a shared machine does not skew the ratio).
Prints steps per CPU-second of each and their ratio (bevkit / plain: 1.0 means bevkit's loop,
its scoring and its 2 fps recording cost nothing beyond the simulation).

The backend runs with the scenarios' default traffic (density None) unless --density is
given (vehicles per km of lane), so the two loops simulate the same number of cars.
"""
from __future__ import annotations

import argparse
import os
import time
import warnings

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from bevkit.backends import make_backend  # noqa: E402
from bevkit.backends.highway.backend import OBSERVATION  # noqa: E402
from bevkit.backends.highway.scenarios import SCENARIOS, env_class, traffic_config  # noqa: E402
from bevkit.episode import run_episode  # noqa: E402


def bench_backend(scenario: str, episodes: int, density, step_length: float, route_length: float):
    backend = make_backend("highway", step_length=step_length, density=density)
    spec = backend.plan_route(scenario, "bench", route_length, seed=0)
    steps = frames = 0
    t0 = time.process_time()
    for seed in range(episodes):
        ep = run_episode(backend, spec, seed)
        steps += ep.steps
        frames += ep.frames.num_rows
    return steps, frames, time.process_time() - t0


def bench_plain(scenario: str, steps: int, density, step_length: float, route_length: float):
    freq = int(round(1.0 / step_length))
    config = {"simulation_frequency": freq, "policy_frequency": freq, "observation": dict(OBSERVATION),
              # the same traffic as the backend's (intersection: spawn rate per step)
              **traffic_config(scenario, density, 1.0 / freq, route_length, lanes=4)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = env_class(SCENARIOS[scenario].env_id)(config=config)
    seed = 0
    env.reset(seed=seed)
    idle = 1  # DiscreteMetaAction IDLE in every one of these scenarios
    t0 = time.process_time()
    for _ in range(steps):
        _obs, _r, terminated, truncated, _info = env.step(idle)
        if terminated or truncated:
            seed += 1
            env.reset(seed=seed)
    return time.process_time() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="all", choices=["all", *SCENARIOS])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--density", type=float, default=None)
    ap.add_argument("--step-length", type=float, default=0.1)
    ap.add_argument("--route-length", type=float, default=400.0)
    args = ap.parse_args()
    names = list(SCENARIOS) if args.scenario == "all" else [args.scenario]
    print(f"{'scenario':<13}{'steps':>7}{'bevkit steps/CPU-s':>20}{'frames/CPU-s':>14}{'plain steps/CPU-s':>19}{'ratio':>7}")
    for name in names:
        steps, frames, wall = bench_backend(name, args.episodes, args.density, args.step_length, args.route_length)
        plain = bench_plain(name, steps, args.density, args.step_length, args.route_length)
        ours, theirs = steps / wall, steps / plain
        print(f"{name:<13}{steps:>7}{ours:>20.0f}{frames / wall:>14.0f}{theirs:>19.0f}{ours / theirs:>7.2f}")


if __name__ == "__main__":
    main()
