"""Where a policy's vehicle collisions come from, on one run of a benchmark's routes.

    python bench/collision_anatomy.py data/cpu-ref --policy carformer \
        --checkpoint data/cpu-ref/carformer/attributes-cpu-reference/best.pt

For every collision: how far the ego was from the route polyline (beyond half a lane, 1.6 m,
it is in another lane), whether the other vehicle was ahead of, beside or behind the ego,
the ego's speed, and whether the other came to the ego: it appeared within the last second
(inserted: SUMO's top-up departed one at full speed at an edge's start, right in front of an
ego leaving the junction before it) or changed lanes into it in the last 2 s (`moved_in`).
Also the share of the drive spent off the route's lane. The same harness as `bevkit eval
drive` (the traffic seeds of run `--run`, 0 by default), one process.
"""
import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from bevkit.agent.loop import AgentDriver
from bevkit.agent.policies import make_policy
from bevkit.backends import make_backend
from bevkit.eval.benchmarks import get_benchmark
from bevkit.episode import run_episode
from bevkit.raster.render import CROWDED_COLOURS
from bevkit.records import to_ego_frame, wrap_angle

OFF_LANE = 1.6  # [m] from the polyline: half a lane (3.2 m), so the ego's centre is in another lane
LANE_JUMP = 1.5  # [m] a lateral step no vehicle drives in one simulation step: a lane change


SUMO_DEFAULT_LANE_CHANGE_MODE = 1621
BESIDE = (1.6, 5.0)  # [m] |lateral| of a vehicle on a neighbouring lane, ego frame
BESIDE_AHEAD = 9.0  # [m] |longitudinal|, centre to centre: the two overlap or nearly


class WatchingDriver(AgentDriver):
    """The evaluation's driver, noting at each simulation step where the ego and others are.
    `hold_neighbours`: an experiment, not the closed loop: vehicles driving the same way on a
    neighbouring lane beside the ego may not change lanes on their own (SUMO lane change mode
    0) until they are past it."""

    def __init__(self, *args, hold_neighbours: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.hold_neighbours = hold_neighbours

    def begin(self, backend, route) -> None:
        super().begin(backend, route)
        # sim time -> (offset [m], speed [m/s], {actor: (ego-frame x, y [m], heading off the ego's [deg], speed)})
        self.steps: dict[float, tuple] = {}
        self.held: set[str] = set()
        self.holds = 0  # vehicles held, counted each time one is

    def _hold(self, ids, rows) -> None:
        import libsumo
        now = {i for i, (x, y, heading, _v) in zip(ids, rows)
               if BESIDE[0] < abs(y) < BESIDE[1] and abs(x) < BESIDE_AHEAD and heading < 30}
        for vid, mode in [(v, 0) for v in now - self.held] + [(v, SUMO_DEFAULT_LANE_CHANGE_MODE) for v in self.held - now]:
            try:
                libsumo.vehicle.setLaneChangeMode(vid, mode)
            except libsumo.TraCIException:
                pass  # a person, or gone
        self.holds += len(now - self.held)
        self.held = now

    def control(self, state):
        e = state.ego
        offset = float(np.min(np.hypot(self.route.points[:, 0] - e.x, self.route.points[:, 1] - e.y)))
        rel = to_ego_frame(state.actors[:, :2], e.x, e.y, e.yaw) if len(state.actors) else np.zeros((0, 2))
        heading = np.degrees(np.abs(wrap_angle(state.actors[:, 2] - e.yaw))) if len(state.actors) else np.zeros(0)
        rows = np.column_stack([rel, heading, state.actors[:, 5]]) if len(state.actors) else np.zeros((0, 4))
        self.steps[round(state.time, 3)] = (offset, e.speed, dict(zip(state.actor_ids, map(tuple, rows))))
        if self.hold_neighbours:
            self._hold(state.actor_ids, rows)
        return super().control(state)


def side(x: float, ego_length: float) -> str:
    """ahead / beside / behind, by the other vehicle's centre along the ego's axis."""
    if x > 0.5 * ego_length:
        return "ahead"
    return "behind" if x < -0.5 * ego_length else "beside"


def course(heading: float) -> str:
    """same way / crossing / oncoming, by the other vehicle's heading off the ego's [deg]."""
    return "same way" if heading < 30 else ("oncoming" if heading > 150 else "crossing")


def moved_in(steps: dict, times: np.ndarray, t: float, actor: str, window: float = 2.0) -> str:
    """How the other vehicle came to the ego, by its ego-frame track over the last `window` [s]
    of simulation steps: 'appeared' (not near the ego 1 s before: inserted), 'changed lane' (its lateral place jumped by more than LANE_JUMP in
    one step: SUMO changes lanes in one step) or '' (neither: it was where it was). The jump is
    read in the ego's frame, so an ego that itself jumps a lane (SUMO's expert, or its poses
    replayed) reads as the other changing lanes; a policy's ego moves
    continuously and does not."""
    past = times[(times >= t - window) & (times <= t + 1e-6)]
    before = times[np.abs(times - (t - 1.0)).argmin()]
    if actor not in steps[before][2]:
        return "appeared"
    ys = [steps[k][2][actor][1] for k in past if actor in steps[k][2]]
    return "changed lane" if len(ys) > 1 and np.max(np.abs(np.diff(ys))) > LANE_JUMP else ""


def route_arguments(ap: argparse.ArgumentParser) -> None:
    """The options that pick a benchmark's routes and traffic, shared by the benches that drive them."""
    ap.add_argument("--benchmark", default="sumo-longest6-lite")
    ap.add_argument("--routes", help="comma-separated route ids [default: all]")
    ap.add_argument("--run", type=int, default=0, help="which run's traffic seeds (as `bevkit eval drive`'s runs)")


def planned_routes(args: argparse.Namespace) -> tuple:
    """(benchmark, backend, the route specs asked for) from route_arguments' options."""
    bench = get_benchmark(args.benchmark)
    backend = make_backend(bench.backend, **bench.backend_options())
    wanted = set(args.routes.split(",")) if args.routes else None
    return bench, backend, [s for s in bench.plan(backend) if not wanted or s.route_id in wanted]


def one_thread() -> None:
    """One torch thread, as each of `bevkit eval drive`'s episode processes: the same floats, the same episodes."""
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def avoid_colours(avoid: list[int]) -> None:
    """Make every rasteriser built from now on draw the `avoid` colours only when no other is free."""
    import bevkit.raster.render as render

    class AvoidingTracker(render.ColourTracker):
        def draw(self, free: list[int]) -> int:
            return super().draw([k for k in free if k not in avoid] or free)

    render.ColourTracker = AvoidingTracker


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--policy", default="carformer")
    ap.add_argument("--checkpoint")
    route_arguments(ap)
    ap.add_argument("--hold-neighbours", action="store_true",
                    help="an experiment: vehicles beside the ego on a neighbouring lane may not change lanes on their own")
    ap.add_argument("--crowded-colours", choices=CROWDED_COLOURS,
                    help="an experiment: rasterise the live frames with this rule for frames holding more vehicles "
                         "than colours, whatever the BEV store was written with (RasterConfig.crowded_colours)")
    ap.add_argument("--avoid-colours", type=lambda t: [int(k) for k in t.split(",")], default=[],
                    help="an experiment: palette indices (1..14, comma-separated) the live colouring draws only when "
                         "no other colour is free")
    args = ap.parse_args()
    if args.avoid_colours:
        avoid_colours(args.avoid_colours)
    bench, backend, specs = planned_routes(args)
    opts = {"dataset": args.dataset, "checkpoint": args.checkpoint} if args.checkpoint else {}
    policy = make_policy(args.policy, **opts)
    if args.crowded_colours:
        if getattr(policy, "raster_config", None) is None:
            sys.exit("error: --crowded-colours needs a policy that rasterises (carformer)")
        policy.raster_config = replace(policy.raster_config, crowded_colours=args.crowded_colours)
    one_thread()
    rows, steps_off, steps_all = [], 0, 0
    print(f"{'route':<18} {'DS':>5} {'RC':>5} {'km':>5} {'coll.':>5} {'off lane':>8} {'ahead':>5} {'beside':>6} "
          f"{'behind':>6} {'appeared':>8} {'lane chg':>8}  time off lane")
    for spec in specs:
        driver = WatchingDriver(policy, f"{spec.route_id}-run{args.run}", spec.town, hold_neighbours=args.hold_neighbours)
        ep = run_episode(backend, spec, bench.traffic_seed(spec.route_id, args.run), fps=bench.fps, driver=driver)
        r = ep.result
        times = np.array(sorted(driver.steps))
        mine = []
        for inf in (i for i in r.infractions if i.kind == "collision_vehicle"):
            at = times[np.abs(times - inf.time).argmin()]
            offset, speed, rel = driver.steps[at]
            other = rel.get(inf.actor_id)
            mine.append(dict(offset=offset, speed=speed, side=side(other[0], 4.9) if other else "unknown",
                             course=course(other[2]) if other else "unknown", other_speed=other[3] if other else 0.0,
                             moved_in=moved_in(driver.steps, times, at, inf.actor_id)))
        offsets = np.array([v[0] for v in driver.steps.values()])
        steps_off, steps_all = steps_off + int((offsets > OFF_LANE).sum()), steps_all + len(offsets)
        count = lambda key, value: sum(m[key] == value for m in mine)  # noqa: E731
        print(f"{spec.route_id:<18} {r.driving_score:5.1f} {r.route_completion:5.1f} "
              f"{r.distance_driven / 1000:5.2f} {len(mine):5d} {sum(m['offset'] > OFF_LANE for m in mine):8d} "
              f"{count('side', 'ahead'):5d} {count('side', 'beside'):6d} {count('side', 'behind'):6d} "
              f"{count('moved_in', 'appeared'):8d} {count('moved_in', 'changed lane'):8d}  "
              f"{100 * (offsets > OFF_LANE).mean():.1f}%")
        rows += mine
    n = max(len(rows), 1)
    print(f"all: {len(rows)} collisions; {100 * sum(m['offset'] > OFF_LANE for m in rows) / n:.0f}% with the ego "
          f"more than {OFF_LANE} m from the route polyline (it was there {100 * steps_off / max(steps_all, 1):.1f}% "
          f"of the time); other vehicle ahead {100 * sum(m['side'] == 'ahead' for m in rows) / n:.0f}%, "
          f"beside {100 * sum(m['side'] == 'beside' for m in rows) / n:.0f}%, "
          f"behind {100 * sum(m['side'] == 'behind' for m in rows) / n:.0f}%; "
          f"the other appeared in the last second {100 * sum(m['moved_in'] == 'appeared' for m in rows) / n:.0f}%, "
          f"changed lanes in the last 2 s {100 * sum(m['moved_in'] == 'changed lane' for m in rows) / n:.0f}%; "
          f"median ego speed {np.median([m['speed'] for m in rows]) if rows else 0:.1f} m/s")
    for c in ("same way", "crossing", "oncoming"):
        mine = [m for m in rows if m["course"] == c]
        if mine:
            print(f"  {c}: {len(mine)} collisions, other vehicle standing (< 0.5 m/s) in "
                  f"{sum(m['other_speed'] < 0.5 for m in mine)}, median ego speed "
                  f"{np.median([m['speed'] for m in mine]):.1f} m/s")


if __name__ == "__main__":
    main()
