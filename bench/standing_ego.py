"""Do SUMO's drivers see a standing ego that `moveToXY` holds in place? A paired test.

    python bench/standing_ego.py [--routes longest-random1,...] [--run 0] [--at 60,120,180] [--hold 60]
    python bench/standing_ego.py ... [--offset 1.0] [--creep 0.3] [--place=-293_0:125]

Each trial drives a route with SUMO's expert until `--at` seconds, goes on to the first step at
which the ego moves (> 2 m/s) on an edge of two lanes or more (with `--place`: the first step it
is on that lane's edge, and puts it there), and then stops the ego dead for `--hold` seconds
(or lets it creep on along its lane at `--creep` m/s), in two ways, from the same simulation
state (the two drives are the same up to that step: same seed, same traffic):

- `sumo`: the ego stays SUMO's own vehicle, told to stand (speed mode 0, speed 0);
- `external`: the ego is taken under external control as every learned policy drives it
  (`bevkit.backends.sumo.SumoBackend._apply_control`: `moveToXY` to the same pose each step,
  speed 0, the background yielding of `bevkit.backends.sumo.yielding` in force);
- `offset` (with `--offset M`): as `external`, but the ego stands M metres left of where the
  expert was (negative: right), as a learned policy's ego may stand off its lane centre.

A standing vehicle in a lane is what SUMO's drivers queue behind and overtake; what they
must not do is change lanes into it or drive into it. Per arm: vehicle collisions with the
ego while it stands (the metrics' own check) and close cut-ins (another vehicle changing, on
the same edge, into the ego's lane within CLOSE_GAP of its bumpers; `replay_expert.py`'s
count). If the `external` arm shows them and the `sumo` arm does not, SUMO's drivers do not
see the held ego as they see their own.
"""
import argparse
import math
import sys
from pathlib import Path

import libsumo

from bevkit.backends.sumo.backend import EGO
from bevkit.control import Control
from bevkit.metrics import DrivingScorer, MetricsConfig

sys.path.insert(0, str(Path(__file__).parent))
from collision_anatomy import planned_routes, route_arguments  # noqa: E402
from replay_expert import Watch  # noqa: E402

MOVING = 2.0  # [m/s] the ego must move when it is stopped: a stand where SUMO's expert would not stand


class Hold(Watch):
    """Drives by SUMO's expert until the hold begins, then keeps the ego standing or creeping
    along its lane at `creep` [m/s] to a metre before the lane's end (`external`: placed each
    step by the backend, as a policy's ego; else SUMO's own, told its speed)."""

    def __init__(self, external: bool, at: float, offset: float = 0.0, creep: float = 0.0,
                 place: tuple[str, float] | None = None):
        super().__init__(None)
        self.place = place  # (lane, front bumper's place along it [m]): stand there, not where the ego is
        self.external = external
        self.at = at
        self.offset = offset  # [m] left of the expert's place
        self.creep = creep  # [m/s]
        self.since: float | None = None  # [s] when the hold began
        self.held = 0  # simulation steps held so far

    def begin(self, backend) -> None:
        self.backend = backend
        self.sumo = libsumo
        self._lanes = {}

    def step(self, x, y, yaw, speed, control, dt):  # the vehicle model of the held external ego
        self.held += 1
        s = min(self.s0 + self.creep * self.held * dt, self.s_end)  # [m] front bumper along the lane
        fx, fy = libsumo.simulation.convert2D(self.road, s, self.lane)
        bx, by = libsumo.simulation.convert2D(self.road, s - self.length, self.lane)
        yaw = math.atan2(fy - by, fx - bx)
        cx, cy = 0.5 * (fx + bx), 0.5 * (fy + by)
        return (cx - self.offset * math.sin(yaw), cy + self.offset * math.cos(yaw), yaw,
                self.creep if s < self.s_end else 0.0)

    def control(self, state) -> Control | None:
        self.note(state)
        if self.since is None and self._starts_here(state):
            self.since = state.time
            v = libsumo.vehicle
            if self.place is not None:  # SUMO moves its own ego there; the external one is placed there below
                v.moveTo(EGO, *self.place)
                self.road, self.lane, self.s0 = self.place[0].rsplit("_", 1)[0], int(self.place[0].rsplit("_", 1)[1]), self.place[1]
            else:
                self.road, self.lane, self.s0 = v.getRoadID(EGO), v.getLaneIndex(EGO), v.getLanePosition(EGO)
            self.length = state.ego.length
            self.s_end = max(self.s0, libsumo.lane.getLength(f"{self.road}_{self.lane}") - 1.0)
            if self.external:
                self.backend.vehicle_model = self
                self.backend._expert = False
                self.backend._hand_ego(False)
            else:
                v.setSpeedMode(EGO, 0)
        if self.since is None:
            return None
        if self.external:
            return Control(0.0, 0.0, 1.0)
        on = libsumo.vehicle.getRoadID(EGO) == self.road and libsumo.vehicle.getLanePosition(EGO) < self.s_end
        libsumo.vehicle.setSpeed(EGO, self.creep if on else 0.0)
        return None

    def _starts_here(self, state) -> bool:
        road = libsumo.vehicle.getRoadID(EGO)
        if self.place is not None:  # as soon as the ego is on the place's edge
            return state.time >= self.at and road == self.place[0].rsplit("_", 1)[0]
        return (state.time >= self.at and state.ego.speed > MOVING and bool(road)
                and not road.startswith(":") and libsumo.edge.getLaneNumber(road) >= 2)


def trial(backend, spec, seed: int, external: bool, at: float, hold: float, offset: float = 0.0,
          creep: float = 0.0, place: tuple[str, float] | None = None) -> dict:
    """One arm of one trial -> {since, edge, collisions, cut-ins, moved [m]}, or {} where the
    route gave no stand before its end."""
    route = backend.start(spec, seed, expert=True)
    # no blocked or timeout ending: the hold, not the scorer, ends the drive
    scorer = DrivingScorer(route, MetricsConfig(blocked_time=1e6, timeout_base=1e6))
    driver = Hold(external, at, offset, creep, place)
    driver.begin(backend)
    control, start = None, None
    try:
        while True:
            state = backend.step(control)
            if state is None:
                return {}
            scorer.update(state)
            control = driver.control(state)
            if driver.since is not None and start is None:
                start = (state.ego.x, state.ego.y, libsumo.vehicle.getLaneID(EGO))
            if driver.since is not None and state.time - driver.since >= hold:
                break
            if scorer.done:
                return {}
    finally:
        backend.close()
    late = [i for i in scorer.result().infractions
            if i.kind == "collision_vehicle" and i.time >= driver.since]
    cut_ins = [c for c in driver.cut_ins if c[0] >= driver.since]
    return {"since": driver.since, "lane": start[2], "collisions": late, "cut_ins": cut_ins,
            "moved": math.hypot(state.ego.x - start[0], state.ego.y - start[1])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    route_arguments(ap)
    ap.add_argument("--at", default="60,150,240", help="comma-separated times [s] to stop after")
    ap.add_argument("--hold", type=float, default=60.0, help="how long the ego stands [s]")
    ap.add_argument("--offset", type=float, help="also an arm standing this far left of the expert's place [m]")
    ap.add_argument("--creep", type=float, default=0.0, help="the ego creeps on along its lane at this speed [m/s]")
    ap.add_argument("--place", help="LANE:POS: stand on this lane with the front bumper POS [m] along it, as soon "
                    "as the ego is on its edge (SUMO's ego is moved there by moveTo)")
    ap.add_argument("--verbose", action="store_true", help="list each collision and cut-in")
    args = ap.parse_args()
    bench, backend, specs = planned_routes(args)
    place = (args.place.rsplit(":", 1)[0], float(args.place.rsplit(":", 1)[1])) if args.place else None
    arms = ["sumo", "external"] + (["offset"] if args.offset is not None else [])
    totals = {arm: [0, 0, 0] for arm in arms}
    for spec in specs:
        seed = bench.traffic_seed(spec.route_id, args.run)
        for at in (float(a) for a in args.at.split(",")):
            for arm in arms:
                r = trial(backend, spec, seed, arm != "sumo", at, args.hold, args.offset if arm == "offset" else 0.0, args.creep, place)
                if not r:
                    print(f"{spec.route_id:<18} at {at:5.0f} s {arm:<8} no stand before the route ended")
                    continue
                t = totals[arm]
                t[0] += 1
                t[1] += len(r["collisions"])
                t[2] += len(r["cut_ins"])
                print(f"{spec.route_id:<18} at {at:5.0f} s {arm:<8} stands from {r['since']:6.1f} s on {r['lane']:<10} "
                      f"collisions {len(r['collisions'])}  cut-ins {len(r['cut_ins'])}  moved {r['moved']:.2f} m")
                if args.verbose:
                    for inf in r["collisions"]:
                        print(f"    collision t {inf.time:7.1f} s  {inf.actor_id}")
                    for time, vid, gap in r["cut_ins"]:
                        print(f"    cut-in    t {time:7.1f} s  {vid:<10} gap {gap:5.1f} m")
    for arm, (n, c, ci) in totals.items():
        print(f"all {arm:<8} stands {n}  collisions {c}  cut-ins {ci}")


if __name__ == "__main__":
    main()
