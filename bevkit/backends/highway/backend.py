"""highway-env (1.12): the highway, merge, roundabout and intersection scenarios as a bevkit
backend, with an IDM/MOBIL expert ego and an externally driven ego for closed loop.

How it drives highway-env:
- One env per scenario, made once and reset per episode. policy_frequency equals
  simulation_frequency = round(1 / step_length), so one `env.step(None)` is one simulation
  step (None: the env applies no action; the ego drives itself or follows bevkit's Control).
- The observation is an AttributesObservation of the env time: the state is read straight
  from `env.unwrapped.road.vehicles`, and the default pandas Kinematics observation would
  cost most of a step.
- The env's own action space stays its default (DiscreteMetaAction): with ContinuousAction,
  roundabout-v0 and merge-v0 fail in reset (`action in [0, 2]` on an array). External
  control instead swaps in an `ExternalEgo` moved by bevkit's KinematicBicycle.
- Terminations and truncations of the env are ignored: the driving metrics end the episode.
  An expert ego that crashed and has stopped for `crash_linger` seconds ends it (step
  returns None), since highway-env's crashed cars never move again.
"""
from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")  # before pygame is imported
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402

from bevkit.backends.base import (Backend, LaneGeometry, MapGeometry, Observation, RouteSpec,  # noqa: E402
                                  SimulationError)
from bevkit.backends.highway.scenarios import (IDM_DEFAULTS, SCENARIOS, choose_lanes, env_class,  # noqa: E402
                                               is_junction, lane_key, parse_lane_key, route_polyline,
                                               sample_lane, to_bevkit, traffic_config)
from bevkit.backends.highway.planner import SpeedPlanner  # noqa: E402
from bevkit.backends.highway.vehicles import ContactTracker, ExpertEgo, ExternalEgo, replace_ego  # noqa: E402
from bevkit.control import Control  # noqa: E402
from bevkit.records import CLASS_ID, EgoState, Route, SimState, wrap_angle  # noqa: E402

TRUCK_LENGTH = 7.5  # [m] highway-env vehicles this long or longer are reported as trucks
PLANNED = ("roundabout", "intersection")  # scenarios where the expert plans its speed against
# crossing and merging traffic (bevkit.backends.highway.planner); on the highway and the merge
# IDM/MOBIL alone drives them at DS 100
END_MARGIN = 4.0  # [m] the route stops this short of its last lane's end (where the env
# would pick a next lane on its own, e.g. a U-turn into the intersection's approach)


# the env's own observation reduced to its clock: the state is read off the road's vehicles, and
# the default pandas Kinematics observation would cost more than the simulation step
OBSERVATION = {"type": "AttributesObservation", "attributes": ["time"]}

class HighwayBackend(Backend):
    name = "highway"

    def __init__(self, step_length: float = 0.1, radius: float = 50.0, density: float | None = None,
                 highway_lane_band: int | None = 1, crash_linger: float | None = 1.0, **_ignored):
        """`density`: background traffic in vehicles per km of lane (None: each scenario's
        own default; see `scenarios.traffic_config`; merge and roundabout have fixed traffic).
        The simulation runs at round(1 / step_length) Hz, so `dt` may differ slightly from
        `step_length`. `highway_lane_band`: the highway expert changes lanes within this many
        lanes of the route's lane (None: freely). `crash_linger` [s]: how long a crashed,
        stopped expert is still reported before the episode ends (None: never ends it)."""
        freq = int(round(1.0 / step_length))
        if freq < 2:  # intersection-v0's RegulatedRoad divides by int(freq / 2)
            raise ValueError(f"step_length {step_length} s is too long for highway-env: at most 0.5 s")
        self.freq = freq
        self.dt = 1.0 / freq
        self.radius = radius
        self.density = density
        self.highway_lane_band = highway_lane_band
        self.crash_linger = crash_linger
        self._envs: dict = {}  # scenario -> env for episodes
        self._plan_envs: dict = {}  # scenario -> env for plan_route, so planning never ends an episode
        self._env = None
        self._ego = None

    # ---- scenarios and routes ----------------------------------------------------------
    def towns(self) -> list[str]:
        return list(SCENARIOS)

    def check_town(self, town: str) -> None:
        if town not in SCENARIOS:
            raise ValueError(f"unknown highway-env scenario {town!r}: use one of {', '.join(SCENARIOS)}")

    def _base_config(self) -> dict:
        return {"simulation_frequency": self.freq, "policy_frequency": self.freq,
                "observation": dict(OBSERVATION),
                "duration": 10_000, "offscreen_rendering": True}

    def _get_env(self, town: str, plan: bool = False):
        self.check_town(town)
        envs = self._plan_envs if plan else self._envs
        if town not in envs:
            _restore_idm()
            envs[town] = env_class(SCENARIOS[town].env_id)(config=self._base_config())
        return envs[town]

    def _reset(self, town: str, seed: int, extra: dict, plan: bool = False):
        env = self._get_env(town, plan)
        env.configure({**self._base_config(), **extra})
        _restore_idm()
        env.reset(seed=int(seed))
        return env

    def map_geometry(self, town: str) -> MapGeometry:
        network = self._get_env(town, plan=True).road.network  # static: the same for every seed
        sc = SCENARIOS[town]
        lanes = []
        for a, tos in network.graph.items():
            for b, group in tos.items():
                for i, lane in enumerate(group):
                    shape = to_bevkit(sample_lane(lane, 0.0, lane.length, 1.0))
                    lanes.append(LaneGeometry(id=lane_key((a, b, i)), edge=f"{a}:{b}",
                                              in_junction=is_junction(sc, a, b),
                                              width=float(lane.width_at(0.0)), shape=shape))
        return MapGeometry(town=town, lanes=lanes, stop_lines=[])

    def plan_route(self, town: str, route_id: str, length: float, seed: int) -> RouteSpec:
        """The ego's route when the scenario is reset with `seed`: its start lane, and
        the scenario's destination (highway: `length` metres along the start lane)."""
        env = self._reset(town, seed, self._traffic(town, length), plan=True)
        lanes = self._ego_lanes(town, env, env.vehicle)
        route = self._dense_route(town, env, lanes, env.vehicle, length)
        return RouteSpec(route_id=route_id, town=town, edges=tuple(lane_key(x) for x in lanes),
                         length=round(route.length, 3))

    def _traffic(self, town: str, length: float, lanes: list | None = None) -> dict:
        """Per-episode env config: traffic, and what pins the ego to the planned route."""
        n_lanes = int(self._get_env(town, plan=True).config.get("lanes_count", 4))
        cfg = traffic_config(town, self.density, self.dt, length, n_lanes)
        if town == "highway":
            cfg["initial_lane_id"] = None if lanes is None else lanes[0][2]
        if town == "intersection":
            cfg["destination"] = None if lanes is None else lanes[-1][1]
        return cfg

    def _ego_lanes(self, town: str, env, vehicle) -> list:
        """The lanes of the route the scenario gives its ego (as highway-env follows them)."""
        sc = SCENARIOS[town]
        net = env.road.network
        start = vehicle.lane_index
        dest = sc.destination or (vehicle.route[-1][1] if getattr(vehicle, "route", None) else None)
        if dest is None:
            raise SimulationError(f"{town}: the ego has no destination")
        path = net.shortest_path(start[1], dest) if start[1] != dest else [dest]
        roads = [start[:2]] + [(path[k], path[k + 1]) for k in range(len(path) - 1)]
        return choose_lanes(net, roads, start[2])

    def _dense_route(self, town: str, env, lanes: list, vehicle, length: float) -> Route:
        net = env.road.network
        first = net.get_lane(lanes[0])
        s0 = float(first.local_coordinates(vehicle.position)[0])
        last = net.get_lane(lanes[-1])
        if town == "highway":
            s_end = min(s0 + length, last.length)
        else:
            s_end = last.length - END_MARGIN
        pts, left, right, junction = route_polyline(net, SCENARIOS[town], lanes, s0, s_end)
        return Route(pts, left, right, junction)

    # ---- episodes ----------------------------------------------------------------------
    def start(self, route: RouteSpec, seed: int, expert: bool = True) -> Route:
        self.close()
        town = route.town
        lanes = [parse_lane_key(e) for e in route.edges]
        env = self._reset(town, seed, self._traffic(town, route.length, lanes=lanes))
        old = env.vehicle
        if old.lane_index[:2] != lanes[0][:2]:
            raise SimulationError(f"{town}: the ego starts on {lane_key(old.lane_index)}, "
                                  f"the route on {route.edges[0]}")
        if expert:
            ego = ExpertEgo.create_from(old)
            ego.plan_route_to(lanes[-1][1])
            planned = [r[:2] for r in (ego.route or [])]
            if town != "highway" and planned != [x[:2] for x in lanes]:
                raise SimulationError(f"{town}: the expert plans {planned}, the route is {route.edges}")
            if town == "highway":
                # a lane-specific route would pin MOBIL to that lane; road-level lets it overtake
                ego.route = [(lanes[0][0], lanes[0][1], None)]
                if self.highway_lane_band is not None:
                    ego.lane_band, ego.route_lane = self.highway_lane_band, lanes[0][2]
            ego.dt = self.dt
            if town in PLANNED:
                # one lane per direction along the route (the circle's lanes: the planned
                # one), so the planner's prediction of the ego's path holds
                ego.enable_lane_change = False
                ego.planner = SpeedPlanner(env.road.network)
                ego.route_path = ego.planner.paths.route(lanes)
                starts = [a for a, (x, y, _) in ego.route_path.lanes if is_junction(SCENARIOS[town], x, y)]
                ego.stop_line = starts[0] if starts else None
                if town == "intersection":  # its junction is open ground (the circle's middle is not)
                    ego.wide_roads = frozenset((a, b) for a, tos in env.road.network.graph.items()
                                               for b in tos if is_junction(SCENARIOS[town], a, b))
                ego._arc = ego.route_path.project(np.asarray(ego.position, dtype=np.float64)[None], 0.0,
                                                  float(ego.route_path.arc[-1]))
                ego.cruise_speed = float(ego.target_speed)
        else:
            ego = ExternalEgo(env.road, old.position, old.heading, old.speed)
        replace_ego(env, ego)
        self._env, self._ego, self._expert = env, ego, expert
        self._contact = ContactTracker(ego)
        self._route = self._dense_route(town, env, lanes, ego, route.length)
        self._ids: dict = {}
        self._steps = 0
        self._still = 0.0
        self._state = self._read_state()
        return self._route

    def step(self, control: Control | None = None) -> SimState | None:
        if self._env is None:
            raise RuntimeError("step() before start()")
        if control is not None and not self._expert:
            self._ego.control = control
        self._env.step(None)
        self._steps += 1
        self._state = self._read_state()
        ego = self._ego
        if self._expert and ego.crashed and self.crash_linger is not None:
            self._still = self._still + self.dt if abs(ego.speed) < 0.1 else 0.0
            if self._still >= self.crash_linger - 1e-9:
                return None  # a wreck: highway-env would have ended the episode at the crash
        return self._state

    def _read_state(self) -> SimState:
        ego = self._ego
        others = [v for v in self._env.road.vehicles if v is not ego]
        for v in others:  # ids in order of appearance: stable for a seed
            if v not in self._ids:
                self._ids[v] = f"veh{len(self._ids)}"
        if others:
            env_boxes = np.array([(v.position[0], v.position[1], v.heading, v.LENGTH, v.WIDTH) for v in others])
            speeds = np.array([v.speed for v in others], dtype=np.float64)
        else:
            env_boxes, speeds = np.zeros((0, 5)), np.zeros(0)
        self._contact.update(others, env_boxes)
        ex, ey = float(ego.position[0]), float(ego.position[1])
        near = np.flatnonzero(np.hypot(env_boxes[:, 0] - ex, env_boxes[:, 1] - ey) < self.radius)
        rows = np.empty((len(near), 6))
        rows[:, 0] = env_boxes[near, 0]
        rows[:, 1] = -env_boxes[near, 1]
        rows[:, 2] = wrap_angle(-env_boxes[near, 2])
        rows[:, 3] = env_boxes[near, 3]
        rows[:, 4] = env_boxes[near, 4]
        rows[:, 5] = np.maximum(speeds[near], 0.0)  # IDM may creep backwards when stopped
        classes = np.where(rows[:, 3] >= TRUCK_LENGTH, CLASS_ID["truck"], CLASS_ID["car"]).astype(np.int8)
        state = EgoState(ex, -ey, float(wrap_angle(-ego.heading)), max(float(ego.speed), 0.0),
                         float(ego.LENGTH), float(ego.WIDTH))
        return SimState(time=self._steps * self.dt, ego=state, actor_ids=[self._ids[others[i]] for i in near],
                        actor_classes=classes, actors=rows, stop_lines=[])

    def observe(self) -> Observation:
        return Observation(stop_lines=[], light_hazard=False)

    def close(self) -> None:
        self._env = None
        self._ego = None

    def shutdown(self) -> None:
        """Close the cached envs too (they are kept across episodes)."""
        self.close()
        for envs in (self._envs, self._plan_envs):
            for env in envs.values():
                env.close()
            envs.clear()


def _restore_idm() -> None:
    for name, value in IDM_DEFAULTS.items():
        setattr(IDMVehicle, name, value)
