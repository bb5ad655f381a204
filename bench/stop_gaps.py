"""How close the ego stops behind the vehicle ahead: the bumper-to-bumper gap [m] each time it
comes to a stand (below the controller's `stand_speed`) with a vehicle ahead in its lane, for each policy on the
same routes and traffic seeds.

    python bench/stop_gaps.py data/cpu-ref --routes longest-random2 --run 1 \
        --policy expert --checkpoint data/cpu-ref/carformer/NAME/best.pt

SUMO's drivers, the expert among them, stop minGap (2.5 m for a car) behind their leader. A
learner that stands a few decimetres behind it collides as soon as it creeps forward a little
or the leader rolls back in the data's noise. The same harness as `bevkit eval drive` (the
traffic seeds of run `--run`), one process and one torch thread.
"""
import argparse
import sys
from pathlib import Path

import numpy as np

from bevkit.agent.loop import AgentDriver
from bevkit.agent.policies import make_policy
from bevkit.episode import run_episode
from bevkit.records import to_ego_frame, wrap_angle

sys.path.insert(0, str(Path(__file__).parent))
from collision_anatomy import one_thread, planned_routes, route_arguments  # noqa: E402

SAME_LANE = 1.6  # [m] ego-frame |y| of a leader's centre: half a lane
SAME_WAY = np.radians(30)  # [rad] heading off the ego's
NEAR = 15.0  # [m] a stand with the nearest leader farther than this is not behind anyone


def leader_gap(state) -> float:
    """Bumper-to-bumper gap [m] to the nearest same-way vehicle ahead in the ego's lane; inf if none."""
    e, a = state.ego, state.actors
    if not len(a):
        return np.inf
    rel = to_ego_frame(a[:, :2], e.x, e.y, e.yaw)
    ahead = (rel[:, 0] > 0) & (np.abs(rel[:, 1]) < SAME_LANE) & (np.abs(wrap_angle(a[:, 2] - e.yaw)) < SAME_WAY)
    gaps = rel[ahead, 0] - 0.5 * e.length - 0.5 * a[ahead, 3]
    return float(gaps.min()) if len(gaps) else np.inf


class GapDriver(AgentDriver):
    """The evaluation's driver, noting the leader gap at each stand the ego comes to."""

    def begin(self, backend, route) -> None:
        super().begin(backend, route)
        self.stops: list[float] = []  # [m] the gap as each stand begins (behind a leader)
        self._standing = False

    def control(self, state):
        standing = state.ego.speed < self.config.stand_speed  # the creeper's own threshold
        if standing and not self._standing:
            gap = leader_gap(state)
            if gap < NEAR:
                self.stops.append(gap)
        self._standing = standing
        return super().control(state)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--policy", action="append", help="expert, constant-velocity ... (repeatable)")
    ap.add_argument("--checkpoint", action="append", help="a CarFormer checkpoint (repeatable)")
    route_arguments(ap)
    args = ap.parse_args()
    bench, backend, specs = planned_routes(args)
    drivers = [(name, lambda name=name: make_policy(name)) for name in args.policy or []]
    drivers += [(Path(c).parent.name, lambda c=c: make_policy("carformer", dataset=args.dataset, checkpoint=c))
                for c in args.checkpoint or []]
    print(f"{'policy':<34} {'stops':>5} {'gap median':>10} {'< 0.5 m':>7} {'< 1 m':>6} {'< 2 m':>6}  collisions")
    for name, make in drivers:
        policy = make()
        one_thread()
        gaps, collisions = [], 0
        for spec in specs:
            driver = GapDriver(policy, f"{spec.route_id}-run{args.run}", spec.town)
            ep = run_episode(backend, spec, bench.traffic_seed(spec.route_id, args.run), fps=bench.fps, driver=driver)
            gaps += driver.stops
            collisions += ep.result.counts()["collision_vehicle"]
        g = np.array(gaps)
        share = lambda limit: f"{100 * (g < limit).mean():.0f}%" if len(g) else "-"  # noqa: E731
        print(f"{name:<34} {len(g):5d} {np.median(g) if len(g) else np.nan:9.2f}m {share(0.5):>7} {share(1.0):>6} "
              f"{share(2.0):>6}  {collisions}")


if __name__ == "__main__":
    main()
