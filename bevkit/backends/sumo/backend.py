"""SUMO through libsumo: towns, background traffic, the SUMO-driven expert, and an
externally driven ego for closed-loop evaluation."""
from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from bevkit.backends.base import (Backend, LaneGeometry, MapGeometry, Observation, RouteSpec,
                                  SimulationError)
from bevkit.backends.sumo.towns import TOWN_KINDS, build_town, parse_town
from bevkit.backends.sumo.fork import ExpertFork
from bevkit.backends.sumo.network import edges_by_class, lane_km, lines_by_tls, read_net, stop_lines
from bevkit.backends.sumo.routes import RouteGeometry, RouteLanes, RouteLights, route_geometry
from bevkit.backends.sumo.traffic import EGO_VTYPE, VCLASS_TO_CLASS, TrafficConfig, TripSampler, write_traffic
from bevkit.backends.sumo.yielding import EgoYielding
from bevkit.control import Control, KinematicBicycle, VehicleConfig
from bevkit.records import CLASS_ID, EgoState, Route, SimState, StopLine

os.environ.setdefault("LIBSUMO_AS_TRACI", "quiet")  # silence libsumo's pyarrow banner
import libsumo  # noqa: E402
from libsumo import constants as tc  # noqa: E402

EGO = "ego"
_POS, _ANG, _SPD = tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED
_STATE = {"r": "r", "R": "r", "u": "r", "y": "y", "Y": "y"}  # anything else lets the ego go
_GO = {"r": 0, "y": 1, "g": 2}
_DEG = math.pi / 180.0  # [rad / degree] what math.radians multiplies by
# The SUMO expert's lane changes (TraCI lane change mode bits): strategic ones only (1), so it
# changes lane where its route needs it and never for speed, to cooperate or to keep right,
# which would take it off the route polyline (`route_connections`); TraCI requests respect
# others' gaps (2 << 8) and the sublane default (1 << 10) is kept. SUMO's default is 1621.
EXPERT_LANE_CHANGE_MODE = 1 | 2 << 8 | 1 << 10
SUMO_DEFAULT_SPEED_MODE = 31  # every safety check on (an external ego has 0: none)
RECOVER_DISTANCE = 10.0  # [m] from its planned lanes, the expert's fork puts the ego back on them
CENTRED = 0.05  # [m] off its lane's centre line, the fork's ego is not centred first
NEAR_LINE = 20.0  # [m] per axis from a route line's midpoint the ego may cross it (a step never moves that far)


class SumoBackend(Backend):
    name = "sumo"

    def __init__(self, step_length: float = 0.1, radius: float = 50.0, density: float | None = None,
                 traffic: TrafficConfig | None = None, light_distance: float = 30.0,
                 vehicle: VehicleConfig | None = None, town_dir: Path | None = None):
        self.dt = step_length  # [s]
        self.radius = radius  # [m] actors and lights within this distance of the ego are seen
        self.traffic = traffic or TrafficConfig()
        if density is not None:
            self.traffic = replace(self.traffic, density=density)
        self.light_distance = light_distance  # [m] light hazard flag range
        self.vehicle_model = KinematicBicycle(vehicle or VehicleConfig())
        self.town_dir = town_dir
        self._running = False
        self._fork: ExpertFork | None = None  # the expert's look-ahead process, started on first use
        self._tmp: tempfile.TemporaryDirectory | None = None  # traffic and fork files, made on first use

    # ---- towns and routes -------------------------------------------------------------
    def towns(self) -> list[str]:
        return list(TOWN_KINDS)

    def check_town(self, town: str) -> None:
        parse_town(town)

    def _net_path(self, town: str) -> str:
        return str(build_town(parse_town(town), self.town_dir))

    def map_geometry(self, town: str) -> MapGeometry:
        net = read_net(self._net_path(town))
        lanes = [LaneGeometry(id=lane.getID(), edge=e.getID(), in_junction=e.getFunction() == "internal",
                              width=lane.getWidth(), shape=np.asarray(lane.getShape(), dtype=np.float64))
                 for e in net.getEdges(withInternal=True) for lane in e.getLanes()]
        lines = {s.id: s for s in stop_lines(self._net_path(town)).values()}  # one per incoming lane
        return MapGeometry(town=town, lanes=lanes, stop_lines=list(lines.values()))

    def plan_route(self, town: str, route_id: str, length: float, seed: int) -> RouteSpec:
        net = read_net(self._net_path(town))
        rng = np.random.default_rng([seed, 15485863])
        edges = sorted((e for e in net.getEdges(withInternal=False) if e.allows("passenger")),
                       key=lambda e: e.getID())
        best: tuple[float, list] | None = None
        for _ in range(60):  # sample (start, goal) pairs, keep the one closest to the length asked for
            a, b = rng.choice(len(edges), size=2, replace=False)
            path, _cost = net.getShortestPath(edges[a], edges[b], vClass="passenger")
            if not path or len(path) < 2:
                continue
            if sum(e.getLength() for e in path) > 3 * length:  # cheap reject before the dense route
                continue
            total = self._dense_route(town, tuple(e.getID() for e in path)).length
            score = abs(total - length) + (0 if total >= 0.6 * length else 1e4)
            if best is None or score < best[0]:
                best = (score, path)
        if best is None:
            raise SimulationError(f"no drivable route found in town {town}")
        ids = tuple(e.getID() for e in best[1])
        route = self._dense_route(town, ids)
        return RouteSpec(route_id=route_id, town=town, edges=ids, length=round(route.length, 3))

    def _route_geometry(self, town: str, edge_ids: tuple[str, ...]) -> RouteGeometry:
        # End before the edge end: SUMO removes the ego when its front reaches it, and the
        # metrics must see the ego's centre pass the last route point first.
        return route_geometry(read_net(self._net_path(town)), edge_ids, end_margin=EGO_VTYPE["length"] / 2 + 1.5)

    def _dense_route(self, town: str, edge_ids: tuple[str, ...]) -> Route:
        return self._route_geometry(town, edge_ids).route

    # ---- episodes ---------------------------------------------------------------------
    def start(self, route: RouteSpec, seed: int, expert: bool = True) -> Route:
        self.close()
        net_path = self._net_path(route.town)
        geometry = self._route_geometry(route.town, route.edges)
        dense, self._route_lights, start_lane = geometry.route, geometry.lights, geometry.start_lane
        self._lights_ahead = RouteLights(geometry)
        self._light_mids = [(mx, my) for *_, mx, my in self._route_lights]  # [m] each route line's midpoint
        self._route_lanes = RouteLanes(geometry)
        self._plan = list(route.edges)
        self._plan_index = {e: i for i, e in enumerate(self._plan)}
        horizon = self.traffic.warmup + 0.8 * dense.length + 5.0 + 60.0
        traffic_file = self._tmp_dir() / "traffic.rou.xml"
        self._sampler = TripSampler(edges_by_class(net_path), self.traffic, seed)
        self._target = int(round(self.traffic.density * lane_km(net_path)))
        self._top_up_steps = max(int(round(self.traffic.top_up_every / self.dt)), 1)
        self._jam_steps = max(int(round(5.0 / self.dt)), 1)  # check for stuck vehicles every 5 s
        self._n_added, self._n_steps = 0, 0
        write_traffic(traffic_file, self._sampler, self._target, spread=min(self.traffic.warmup, 10.0) + 1.0)
        self._sumo_args = ["sumo", "-n", net_path, "-r", str(traffic_file),
                           "--step-length", str(self.dt), "--seed", str(seed % (2**31)),
                           "--no-step-log", "--no-warnings", "--ignore-route-errors",
                           "--collision.action", "warn", "--collision.check-junctions", "true",
                           "--collision.mingap-factor", "0",
                           # SUMO's teleport would move the ego too: stuck background vehicles
                           # are removed by _clear_jams instead
                           "--time-to-teleport", "-1", "--end", str(horizon + 600),
                           # the expert's fork (expert_waypoints) replays the whole state: with
                           # the random generators, and positions to the micrometre
                           "--save-state.rng", "true", "--save-state.precision", "6"]
        libsumo.start(self._sumo_args)
        self._running = True
        self._randomise_lights(seed)
        for _ in range(int(round(self.traffic.warmup / self.dt))):
            self._advance()
        libsumo.route.add("ego_route", list(route.edges))
        libsumo.vehicle.add(EGO, "ego_route", typeID="ego", depart="now", departLane=str(start_lane),
                            departPos="base", departSpeed="0")
        for _ in range(int(60 / self.dt)):  # insertion waits while the start lane is occupied
            self._advance()
            if EGO in libsumo.simulation.getDepartedIDList():
                break
        else:
            raise SimulationError("the ego could not be inserted within 60 s")
        self._expert = expert
        self._hand_ego(expert)
        self._step0 = self._n_steps  # the ego's clock starts here
        self._static: dict[str, tuple[int, float, float, float]] = {}
        self._yielding = EgoYielding(EGO)  # background traffic braking for an external ego
        self._stop_lines = stop_lines(net_path)
        tls_lines, tls_reach = lines_by_tls(self._stop_lines)
        # per junction: centre x, y [m], the squared distance [m^2] beyond which none of its
        # lines is within the radius, and (link, line, its first end x, y) per link
        self._tls_near = [(tls, tx, ty, (self.radius + tls_reach[tls]) ** 2, [(k, s, s.x1, s.y1) for k, s in lines])
                          for tls, (tx, ty, lines) in tls_lines.items()]
        self._state = self._read_state()
        return dense

    def _hand_ego(self, expert: bool) -> None:
        """Give the ego to SUMO's expert or take it under external control, and subscribe to
        its surroundings (a loaded state has no subscriptions)."""
        if expert:
            libsumo.vehicle.setSpeed(EGO, -1.0)
            libsumo.vehicle.setSpeedMode(EGO, SUMO_DEFAULT_SPEED_MODE)
            libsumo.vehicle.setLaneChangeMode(EGO, EXPERT_LANE_CHANGE_MODE)
        else:
            libsumo.vehicle.setSpeedMode(EGO, 0)
            libsumo.vehicle.setLaneChangeMode(EGO, 0)
        libsumo.vehicle.subscribeContext(EGO, tc.CMD_GET_VEHICLE_VARIABLE, self.radius,
                                         [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED])

    def expert_waypoints(self, count: int, every: int) -> np.ndarray:
        """What the expert would do from here (DAgger's oracle): the ego's box centres [m,
        world] after every `every`, 2 `every`, ... `count` x `every` steps if SUMO's expert
        drove it from the current state; fewer rows where the ego arrives first. The state is
        saved and played forward in a second SUMO process (`bevkit.backends.sumo.fork`: loading
        it back here corrupted the episode), so the episode goes on untouched."""
        if self._expert:
            raise RuntimeError("expert_waypoints needs an externally driven ego")
        path = str(self._tmp_dir() / "fork.xml")
        libsumo.simulation.saveState(path)
        _trim_lane_change_states(path)
        if self._fork is None:
            self._fork = ExpertFork(self._sumo_args)

        return self._fork.look_ahead(path, EGO, count, every, self._expert_in_fork, EGO_VTYPE["length"])

    def _expert_in_fork(self, conn) -> int:
        """Hand the fork's ego to SUMO's expert, from the centre of a planned lane: where it
        drives on from is what the expert's waypoints (DAgger's labels) answer. -> the
        simulation steps this took.

        - SUMO's expert keeps the lateral offset it starts with (there is no sublane model), so
          an ego a metre beside its lane centre got waypoints a metre beside it for good, and
          each tracking error added to the next: the ego is centred on its lane first.
        - An ego that SUMO mapped off the plan (onto the lane of the other direction after a
          swerve to the left, as in `tests/test_dagger.py`; off the network,
          where the loaded ego is not inserted) turned back or stood still: it is put on the
          nearest point of its planned lanes instead."""
        v = conn.vehicle
        start = self._fork_start(conn)
        if start is not None:
            return self._place_in_fork(conn, *start)
        if EGO in v.getIDList():
            self._expert_mode(v)
        return 0

    def _fork_start(self, conn) -> tuple[str, int, float, float, float] | None:
        """Where the fork's ego should start from, (edge, lane index, front bumper x, y [m],
        yaw [rad]), or None to leave it where the loaded state has it."""
        v, ego = conn.vehicle, self._state.ego
        if EGO in v.getIDList() and v.getLaneID(EGO) and self.ego_route_follows_plan(v):
            if abs(v.getLateralLanePosition(EGO)) <= CENTRED:
                return None
            road, lane = v.getRoadID(EGO), v.getLaneIndex(EGO)
            try:
                x, y = conn.simulation.convert2D(road, v.getLanePosition(EGO), lane)  # on the centre line
            except self._fork.error:
                return None
            return road, lane, x, y, ego.yaw
        fx, fy = ego.x + 0.5 * ego.length * math.cos(ego.yaw), ego.y + 0.5 * ego.length * math.sin(ego.yaw)
        k = self._route_lanes.nearest_off_junction(fx, fy, RECOVER_DISTANCE)
        if k is None:  # far from the plan: SUMO's own routing from where it is
            return None
        pts = self._route_lanes.points
        d = pts[min(k + 1, len(pts) - 1)] - pts[max(k - 1, 0)]
        # (an ego loaded off the network is known but waits to be inserted: moveToXY inserts it)
        return (*self._route_lanes.lanes[k], float(pts[k, 0]), float(pts[k, 1]), math.atan2(d[1], d[0]))

    def _place_in_fork(self, conn, edge: str, lane: int, x: float, y: float, yaw: float) -> int:
        """Put the fork's ego's front bumper at (x, y) [m] on `lane` of `edge`, at its speed,
        for one simulation step; then its route on along the plan and the expert driving."""
        v = conn.vehicle
        v.moveToXY(EGO, edge, lane, x, y, angle=90.0 - math.degrees(yaw), keepRoute=2)
        v.setSpeed(EGO, self._state.ego.speed)  # SUMO would take the jump for the speed
        conn.simulationStep()
        if EGO not in v.getIDList():  # gone in that step (it arrived, or SUMO removed it): no waypoints
            return 1
        self._keep_destination(v, self._fork.error)
        self._expert_mode(v)
        return 1

    @staticmethod
    def _expert_mode(vehicle) -> None:
        vehicle.setSpeed(EGO, -1.0)
        vehicle.setSpeedMode(EGO, SUMO_DEFAULT_SPEED_MODE)
        vehicle.setLaneChangeMode(EGO, EXPERT_LANE_CHANGE_MODE)

    def _randomise_lights(self, seed: int) -> None:
        """Per-episode phase offsets, so lights are not all in step across the town."""
        rng = np.random.default_rng([seed, 32452843])
        for tls in sorted(libsumo.trafficlight.getIDList()):
            logic = libsumo.trafficlight.getAllProgramLogics(tls)[0]
            phase = int(rng.integers(len(logic.phases)))
            libsumo.trafficlight.setPhase(tls, phase)
            libsumo.trafficlight.setPhaseDuration(tls, float(rng.uniform(1.0, logic.phases[phase].duration)))

    def step(self, control: Control | None = None) -> SimState | None:
        if control is not None:
            self._yielding.brake_for(self._state, *self._apply_control(control))
        self._advance()
        if control is not None:
            self._keep_destination()
        self._state = self._read_state()
        return self._state

    def _keep_destination(self, vehicle=libsumo.vehicle, error=libsumo.TraCIException) -> None:
        """Keep SUMO's route for the external ego on the plan: from a plan edge, the rest of the
        plan. An ego placed (moveToXY) on an edge off the plan gets that edge as its whole
        route, and SUMO would remove it on "arriving" at the edge's end: route it on to the
        planned destination instead (the metrics judge the deviation, not SUMO). `vehicle`:
        the episode's (libsumo) or the expert's fork's vehicle domain, and what it raises."""
        try:
            i = self._plan_index.get(vehicle.getRoadID(EGO))
            if i is not None:  # on the plan (again, after a deviation): its rest
                if self._sumo_route_ahead(vehicle) != self._plan[i:]:
                    vehicle.setRoute(EGO, self._plan[i:])
                return
            edges = vehicle.getRoute(EGO)
            if edges and edges[-1] != self._plan[-1]:
                vehicle.changeTarget(EGO, self._plan[-1])
        except error:
            pass  # no path from where it is (or the ego is gone): SUMO's own handling applies

    @staticmethod
    def _sumo_route_ahead(vehicle=libsumo.vehicle) -> list[str]:
        """The edges of SUMO's route for the ego from the one it is on (`vehicle`: the episode's
        or the expert's fork's vehicle domain)."""
        return list(vehicle.getRoute(EGO)[vehicle.getRouteIndex(EGO):])

    def ego_route_follows_plan(self, vehicle=libsumo.vehicle) -> bool:
        """Is SUMO's route for the ego the rest of the planned route? Background traffic and
        the expert's fork go by SUMO's route (a diagnostic, see bevkit.backends.sumo.routes)."""
        ahead = self._sumo_route_ahead(vehicle)
        return bool(ahead) and ahead == self._plan[len(self._plan) - len(ahead):]

    def _advance(self) -> None:
        libsumo.simulationStep()
        self._n_steps += 1
        if self._n_steps % self._top_up_steps == 0:
            self._top_up()
        if self._n_steps % self._jam_steps == 0:
            self._clear_jams()

    def _clear_jams(self) -> None:
        """Remove background vehicles stuck for longer than `jam_timeout` (never the ego)."""
        for vid in libsumo.vehicle.getIDList():
            if vid != EGO and libsumo.vehicle.getWaitingTime(vid) > self.traffic.jam_timeout:
                libsumo.vehicle.remove(vid)

    def _top_up(self) -> None:
        """Replace arrived background vehicles, so the density stays what was asked."""
        if not self._sampler.classes:
            return
        missing = self._target - libsumo.vehicle.getIDCount() - libsumo.simulation.getPendingVehicles().__len__()
        for _ in range(min(max(missing, 0), self.traffic.top_up_max)):
            cls, a, b = self._sampler.sample()
            edges = libsumo.simulation.findRoute(a, b, vType=cls).edges
            if len(edges) < 1:
                continue
            vid = f"bt{self._n_added}"
            self._n_added += 1
            libsumo.route.add(f"r_{vid}", edges)
            libsumo.vehicle.add(vid, f"r_{vid}", typeID=cls, depart="now", departLane="best", departSpeed="max")

    def _apply_control(self, control: Control) -> tuple[float, float, float, float]:
        """External ego: the vehicle model moves the ego and SUMO is told where it is.
        -> the ego's new box centre x, y [m], yaw [rad] and speed [m/s]."""
        ego = self._state.ego
        x, y, yaw, speed = self.vehicle_model.step(ego.x, ego.y, ego.yaw, ego.speed, control, self.dt)
        fx, fy = x + 0.5 * ego.length * math.cos(yaw), y + 0.5 * ego.length * math.sin(yaw)
        # the route's own lane as the placement hint (see bevkit.backends.sumo.routes)
        edge, lane = self._route_lanes.hint(fx, fy)
        libsumo.vehicle.moveToXY(EGO, edge, lane, fx, fy, angle=90.0 - math.degrees(yaw), keepRoute=2)
        libsumo.vehicle.setSpeed(EGO, speed)
        return x, y, yaw, speed

    def _read_state(self) -> SimState | None:
        """The ego and its neighbours from this step's subscriptions (plain Python: it runs
        every step over a handful of actors, where numpy's per-call overhead would dominate)."""
        ctx = libsumo.vehicle.getContextSubscriptionResults(EGO)  # holds the ego itself too
        sub = ctx.get(EGO)
        if not sub:
            if self._expert or EGO not in libsumo.vehicle.getIDList():
                return None  # arrived (or removed): the episode is over
            # An external ego placed off the lanes is still there, but its context
            # subscription gives nothing until it is back on a lane: read the area directly.
            ctx = self._context_by_hand()
            sub = ctx[EGO]
        cos, sin = math.cos, math.sin
        length, width = EGO_VTYPE["length"], EGO_VTYPE["width"]
        yaw = (90.0 - sub[_ANG]) * _DEG
        fx, fy = sub[_POS]
        ego = EgoState(fx - 0.5 * length * cos(yaw), fy - 0.5 * length * sin(yaw), yaw, sub[_SPD], length, width)
        static, ids, flat, cls = self._static, [], [], []  # flat: 6 numbers per actor, a row of `actors`
        for vid, r in ctx.items():
            st = static.get(vid) or (None if vid == EGO else self._static_of(vid))
            if st is None:
                continue
            (px, py), a = r[_POS], (90.0 - r[_ANG]) * _DEG
            half = st[3]
            ids.append(vid)
            flat.extend((px - half * cos(a), py - half * sin(a), a, st[1], st[2], r[_SPD]))
            cls.append(st[0])
        return SimState(time=(self._n_steps - self._step0) * self.dt, ego=ego, actor_ids=ids,
                        actor_classes=np.array(cls, dtype=np.int8),
                        actors=np.fromiter(flat, dtype=np.float64, count=len(flat)).reshape(-1, 6),
                        stop_lines=self._next_stop_lines(ego))

    def _static_of(self, vid: str) -> tuple[int, float, float, float] | None:
        """A background vehicle's class id, length, width and half length [m], asked of SUMO
        once per vehicle (they never change); None for one SUMO does not know."""
        try:
            length = libsumo.vehicle.getLength(vid)
            st = (CLASS_ID[VCLASS_TO_CLASS.get(libsumo.vehicle.getVehicleClass(vid), "car")],
                  length, libsumo.vehicle.getWidth(vid), 0.5 * length)
        except libsumo.TraCIException:
            # in the context results yet unknown to SUMO (seen once, on longest-random2, which
            # ended that episode as an error): not in the simulation, so no actor
            return None
        self._static[vid] = st
        return st

    def _context_by_hand(self) -> dict[str, dict]:
        """What the ego's context subscription holds (position, angle, speed of the ego and of
        every vehicle within the radius), from direct queries: the slow path, for off-lane moments."""
        v = libsumo.vehicle
        ex, ey = v.getPosition(EGO)
        out = {}
        for vid in v.getIDList():
            x, y = v.getPosition(vid)
            if vid == EGO or (x - ex) ** 2 + (y - ey) ** 2 <= self.radius ** 2:
                out[vid] = {_POS: (x, y), _ANG: v.getAngle(vid), _SPD: v.getSpeed(vid)}
        return out

    def _next_stop_lines(self, ego: EgoState) -> list[StopLine]:
        """The route's signalised stop lines the ego may be crossing: the next along the route
        and the one it has just passed (`RouteLights.scored`), if near.

        Taken from the route, not from SUMO's next-TLS query: that one forgets a light as
        soon as the front bumper passes it (before the centre crosses), and knows nothing
        once an externally driven ego has been moved off SUMO's idea of its route. Not every
        route line near the ego: where the route comes back through a junction, a left turn
        on the second pass can cross the end of the first pass's line, which is not the light
        of the ego's lane (closed-loop behaviour 5).
        """
        lights, x, y = self._lights_ahead, ego.x, ego.y
        lights.track.hint(x, y)  # followed every step: where it looks next depends on it
        near = [i for i, (mx, my) in enumerate(self._light_mids)
                if abs(mx - x) < NEAR_LINE and abs(my - y) < NEAR_LINE]
        if not near:  # the common case: no route line close enough to be crossed this step
            return []
        out = []
        for i in lights.scored_at(lights.foot(x, y)):
            if i in near:
                _s, tls, link, line, _mx, _my = self._route_lights[i]
                state = _STATE.get(libsumo.trafficlight.getRedYellowGreenState(tls)[link], "g")
                out.append(StopLine(line.id, line.x1, line.y1, line.x2, line.y2, state))
        return out

    def observe(self) -> Observation:
        ego = self._state.ego
        states: dict[str, str] = {}
        by_lane: dict[str, StopLine] = {}  # one line per incoming lane, though a lane has several links
        r2, ex, ey = self.radius * self.radius, ego.x, ego.y
        for tls, tx, ty, reach2, lines in self._tls_near:
            if (tx - ex) ** 2 + (ty - ey) ** 2 > reach2:
                continue  # no stop line of this junction can be within the radius
            state_str = states[tls] = libsumo.trafficlight.getRedYellowGreenState(tls)
            for link, s, x1, y1 in lines:
                if (x1 - ex) ** 2 + (y1 - ey) ** 2 > r2:
                    continue
                state = _STATE.get(state_str[link], "g")
                seen = by_lane.get(s.id)
                if seen is None or _GO[state] > _GO[seen.state]:  # a lane shows its most permissive link
                    by_lane[s.id] = StopLine(s.id, s.x1, s.y1, s.x2, s.y2, state)
        lines = list(by_lane.values())
        hazard = False
        i = self._lights_ahead.next(ego.x, ego.y, ego.length, self.light_distance)
        if i is not None:
            _s, tls, link, *_ = self._route_lights[i]
            state_str = states.get(tls) or libsumo.trafficlight.getRedYellowGreenState(tls)
            hazard = _STATE.get(state_str[link], "g") in ("r", "y")
        return Observation(stop_lines=lines, light_hazard=hazard)

    def close(self) -> None:
        if self._fork is not None:
            self._fork.close()
            self._fork = None
        if self._running:
            libsumo.close()
            self._running = False

    def shutdown(self) -> None:
        """Close the episode and remove the backend's temporary folder (traffic and fork
        files); a later episode makes a new one."""
        self.close()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def _tmp_dir(self) -> Path:
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="bevkit-sumo-")
        return Path(self._tmp.name)


_LC_STATE = re.compile(r'lcStateBase="([^" ]+)(?: [^"]*)"')


def _trim_lane_change_states(path: str) -> None:
    """Work around a SUMO 1.28 state-file bug: a vehicle's lane-change state (`lcStateBase`,
    one number) sometimes carries a list that every save / load round trip doubles, so that
    within one episode a bus holds millions of numbers and each fork takes seconds. The list
    is cut back to the state number: that vehicle may forget one pending lane-change advice."""
    text = Path(path).read_text()
    trimmed, n = _LC_STATE.subn(r'lcStateBase="\1"', text)
    if n:
        Path(path).write_text(trimmed)
