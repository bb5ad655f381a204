"""The last 4 s before each vehicle collision of one route: ego speed, the speed the policy
asked for (the controller's desired speed from its waypoints) and where the other vehicle was.

    python bench/collision_timeline.py data/cpu-ref data/cpu-ref/carformer/attributes-aug/best.pt longest-random1

Run 0's traffic seed of `sumo-longest6`; the first 4 collisions.
"""
import sys
from pathlib import Path

import numpy as np

from bevkit.agent.policies import make_policy
from bevkit.backends import make_backend
from bevkit.control import desired_speed
from bevkit.eval.benchmarks import get_benchmark
from bevkit.episode import run_episode
from bevkit.records import to_ego_frame

sys.path.insert(0, str(Path(__file__).parent))
from collision_anatomy import WatchingDriver  # noqa: E402


class AskingDriver(WatchingDriver):
    """... and the desired speed of each prediction, by sim time."""

    def begin(self, backend, route) -> None:
        super().begin(backend, route)
        self.asked: dict[float, float] = {}

    def frame(self, state, obs, progress) -> None:
        super().frame(state, obs, progress)
        e = state.ego
        self.asked[round(state.time, 3)] = float(desired_speed(to_ego_frame(self._world_path[1:], e.x, e.y, e.yaw)))


def main() -> None:
    root, checkpoint, route_id = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
    bench = get_benchmark("sumo-longest6")
    backend = make_backend(bench.backend, **bench.backend_options())
    policy = make_policy("carformer", dataset=root, checkpoint=checkpoint)
    spec = next(s for s in bench.plan(backend) if s.route_id == route_id)
    d = AskingDriver(policy, f"{spec.route_id}-run0", spec.town)
    ep = run_episode(backend, spec, bench.traffic_seed(spec.route_id, 0), fps=bench.fps, driver=d)
    times, asked_at = np.array(sorted(d.steps)), np.array(sorted(d.asked))
    for inf in [i for i in ep.result.infractions if i.kind == "collision_vehicle"][:4]:
        print(f"collision at t = {inf.time:.1f} s with {inf.actor_id}")
        for dt in np.arange(-4.0, 0.01, 0.5):
            t = times[np.abs(times - (inf.time + dt)).argmin()]
            _offset, v, rel = d.steps[t]
            o = rel.get(inf.actor_id)
            before = asked_at[asked_at <= t + 1e-6]
            asked = d.asked[before.max()] if len(before) else float("nan")
            where = f"other at x {o[0]:6.2f} y {o[1]:5.2f} m, {o[3]:5.2f} m/s" if o else "other not in range"
            print(f"  t {dt:+.1f} s  ego {v:5.2f} m/s  asked {asked:5.2f} m/s  {where}")


if __name__ == "__main__":
    main()
