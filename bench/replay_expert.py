"""Does SUMO's traffic see an externally placed ego? The expert's own drive, replayed.

    python bench/replay_expert.py [--routes longest-random1,...] [--run 0]

Each route is driven twice on the same traffic seed: once by SUMO's expert, then with the ego
under external control (`moveToXY`, as every learned policy drives it) put at each step exactly
where the expert was. The ego does the same in both; where the other drivers do something
else (a lane change into the ego's lane right beside it or just in front of it, a vehicle
inserted in front of it, a collision), they did not see the placed ego as they saw SUMO's own.

Per route and drive: vehicle collisions (with whether the other vehicle `appeared` or `changed
lane` into the ego, as `collision_anatomy.py` says), close cut-ins (a vehicle changing into the
lane SUMO has the ego on with less than CLOSE_GAP between the bumpers, or overlapping it), and
close insertions (a vehicle departing on the ego's lane within CLOSE_GAP ahead of it).
"""
import argparse
import sys
from pathlib import Path

import numpy as np

from bevkit.episode import run_episode
from bevkit.records import to_ego_frame

sys.path.insert(0, str(Path(__file__).parent))
from collision_anatomy import moved_in, planned_routes, route_arguments, side  # noqa: E402

CLOSE_GAP = 3.0  # [m] bumper to bumper, along the ego's axis


class Watch:
    """A driver for `run_episode` that notes, after every simulation step, the ego's pose and
    what the other drivers did around it. `poses`: None drives by SUMO's expert and records
    the poses; otherwise the ego is placed at poses[k] on step k."""

    def __init__(self, poses: list | None = None):
        self.expert = poses is None
        self.poses = poses
        self.recorded: list[tuple] = []
        self.steps: dict[float, tuple] = {}  # as collision_anatomy's WatchingDriver, for moved_in
        self.cut_ins: list[tuple] = []  # (time, vehicle, gap [m])
        self.inserted: list[tuple] = []  # (time, vehicle, gap [m])
        self.lanes: dict[float, tuple] = {}  # time -> (the ego's SUMO lane, {vehicle: its lane})

    # the vehicle model the backend moves an external ego by: here, the expert's poses
    def step(self, x, y, yaw, speed, control, dt):
        k = min(len(self.recorded), len(self.poses) - 1)
        return self.poses[k]

    def begin(self, backend, route) -> None:
        import libsumo
        self.sumo = libsumo
        if not self.expert:
            backend.vehicle_model = self
        self._lanes: dict[str, str] = {}

    def frame(self, state, obs, progress) -> None:
        pass

    def control(self, state):
        from bevkit.control import Control
        self.note(state)
        return None if self.expert else Control(0.0, 0.0, 0.0)

    def note(self, state) -> None:
        """Record the ego's pose and the lane changes and insertions near it after this step."""
        from bevkit.backends.sumo.backend import EGO
        e = state.ego
        self.recorded.append((e.x, e.y, e.yaw, e.speed))
        n = len(state.actors)
        rel = to_ego_frame(state.actors[:, :2], e.x, e.y, e.yaw) if n else np.zeros((0, 2))
        self.steps[round(state.time, 3)] = (0.0, e.speed, {i: (float(r[0]), float(r[1]), 0.0, 0.0)
                                                           for i, r in zip(state.actor_ids, rel)})
        v = self.sumo.vehicle
        ego_lane = v.getLaneID(EGO)
        departed = set(self.sumo.simulation.getDepartedIDList())
        lanes = {}
        for i, vid in enumerate(state.actor_ids):
            try:
                lane = v.getLaneID(vid)
            except self.sumo.TraCIException:
                continue  # a person
            lanes[vid] = lane
            if lane != ego_lane or not lane:
                continue
            # bumper gap along the ego's axis (negative: overlapping)
            gap = abs(rel[i, 0]) - 0.5 * (e.length + state.actors[i, 3])
            if gap > CLOSE_GAP:
                continue
            if vid in departed:
                self.inserted.append((state.time, vid, gap))
            else:
                before = self._lanes.get(vid)
                # a change of lane on the same edge (not a move on along the lanes)
                if before and before != lane and before.rsplit("_", 1)[0] == lane.rsplit("_", 1)[0]:
                    self.cut_ins.append((state.time, vid, gap))
        self._lanes = lanes
        self.lanes[round(state.time, 3)] = (ego_lane, lanes)


def drive(backend, bench, spec, seed: int, poses: list | None) -> tuple:
    watch = Watch(poses)
    ep = run_episode(backend, spec, seed, fps=bench.fps, driver=watch)
    return ep.result, watch


def describe(result, watch: Watch) -> str:
    times = np.array(sorted(watch.steps))
    kinds = []
    for inf in (i for i in result.infractions if i.kind == "collision_vehicle"):
        at = times[np.abs(times - inf.time).argmin()]
        other = watch.steps[at][2].get(inf.actor_id)
        where = side(other[0], 4.9) if other else "unknown"
        kinds.append(" ".join(filter(None, (where, moved_in(watch.steps, times, at, inf.actor_id)))))
    return (f"DS {result.driving_score:5.1f} RC {result.route_completion:5.1f}  "
            f"collisions {len(kinds)} ({', '.join(kinds) or 'none'})  "
            f"cut-ins {len(watch.cut_ins)}  inserted {len(watch.inserted)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    route_arguments(ap)
    ap.add_argument("--verbose", action="store_true", help="list each cut-in and insertion")
    args = ap.parse_args()
    bench, backend, specs = planned_routes(args)
    totals = {"expert": [0, 0, 0], "replay": [0, 0, 0]}
    for spec in specs:
        seed = bench.traffic_seed(spec.route_id, args.run)
        res_e, w_e = drive(backend, bench, spec, seed, None)
        res_r, w_r = drive(backend, bench, spec, seed, w_e.recorded)
        for name, res, w in (("expert", res_e, w_e), ("replay", res_r, w_r)):
            print(f"{spec.route_id:<18} {name:<7} {describe(res, w)}")
            t = totals[name]
            t[0] += sum(i.kind == "collision_vehicle" for i in res.infractions)
            t[1] += len(w.cut_ins)
            t[2] += len(w.inserted)
            if args.verbose:
                for what, rows in (("cut-in", w.cut_ins), ("inserted", w.inserted)):
                    for time, vid, gap in rows:
                        print(f"    {what:<8} t {time:7.1f} s  {vid:<10} gap {gap:5.1f} m")
                times = np.array(sorted(w.lanes))
                for inf in (i for i in res.infractions if i.kind == "collision_vehicle"):
                    print(f"    collision t {inf.time:7.1f} s  {inf.actor_id}")
                    for t in np.arange(inf.time - 2.0, inf.time + 0.05, 0.5):
                        t = times[np.abs(times - t).argmin()]
                        ego_lane, lanes = w.lanes[t]
                        x, y = w.steps[t][2].get(inf.actor_id, (np.nan, np.nan))[:2]
                        print(f"      t {t:7.1f}  ego {ego_lane:<12} other {lanes.get(inf.actor_id, '-'):<12} "
                              f"at x {x:6.1f} y {y:5.1f} m")
    for name, (c, ci, ins) in totals.items():
        print(f"all                {name:<7} collisions {c}  cut-ins {ci}  inserted {ins}")


if __name__ == "__main__":
    main()
