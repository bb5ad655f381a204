"""Ego vehicles for highway-env: the IDM/MOBIL expert and an externally driven ego.

Both are made non-solid until they touch something (see `ContactTracker`): upstream
resolves a contact it predicts one step ahead by pushing the two boxes apart before they
overlap, so the box-overlap collision check of the driving metrics would miss many
crashes (measured: 4 of 13 expert crashes in 60 roundabout/intersection episodes).
"""
from __future__ import annotations

import math

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from bevkit.backends.highway.bypass import offset_at, plan_passes
from bevkit.control import Control, KinematicBicycle
from bevkit.metrics.geometry import boxes_overlap


class ExpertEgo(IDMVehicle):
    """IDM (longitudinal) + MOBIL (lane changes) along a planned route; with a `planner`
    (the roundabout and the intersection) also speed planning against crossing and merging
    traffic (planner.py) and passing wrecks (bypass.py), along `route_path` without lane
    changes.

    `lane_band`: lane changes stay within this many lanes of the route's lane index on the
    same road (None: MOBIL decides freely). On the 4-lane highway a free expert can drift
    three lanes (12 m) away from the route polyline, where route progress stops counting.
    """

    lane_band: int | None = None
    route_lane: int = 0
    planner = None  # a planner.SpeedPlanner: yields and accepts gaps (None: IDM alone)
    cruise_speed: float | None = None  # [m/s] the speed it wants (None: whatever target_speed holds)
    dt: float = 0.1  # [s] simulation step, for not reversing
    route_path = None  # planner.Path of the planned route's lanes (with the planner)
    wide_roads: frozenset = frozenset()  # roads (from, to) where wrecks may be passed wider
    stop_line: float | None = None  # [m] arc of route_path where the junction begins
    _arc: float = 0.0  # [m] the ego's arc position on route_path
    _passes: list = []  # bypass.Pass around wrecks this step
    _passing: set = set()  # ids of the wrecks passed

    def act(self, action=None) -> None:
        if self.crashed:
            return
        if self.cruise_speed is not None:
            # intersection-v0's priority rules set a yielding car's target speed to 0 for
            # half a second at a time; the planner yields for the ego instead
            self.target_speed = self.cruise_speed
        others = [v for v in self.road.vehicles if v is not self]
        if self.planner is not None:
            self._path = self.route_path
            # the ego's progress along its route: it only moves on, less than 20 m a step
            self._arc = self._path.project(np.asarray(self.position, dtype=np.float64)[None],
                                           self._arc - 2.0, self._arc + 20.0)
            self._passes, _ = plan_passes(self.road.network, self._path, self._arc, self, others,
                                          self.wide_roads, self._passes)
            self._passing = {id(v) for p in self._passes for v in p.ids}
        super().act()  # IDM and MOBIL, through acceleration() and steering_control() below
        acc = float(self.action["acceleration"])
        if self.planner is not None:
            acc = self.planner.acceleration(self, acc, others, self._path, self._arc, self._passes,
                                            self.stop_line)
        # IDM asks for braking even at a standstill when a car stands close ahead, and
        # highway-env then drives backwards: stop at 0 instead
        self.action["acceleration"] = max(acc, -max(float(self.speed), 0.0) / self.dt)

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        if ego_vehicle is self and front_vehicle is not None and id(front_vehicle) in self._passing:
            front_vehicle = None  # a wreck the ego drives around: the planner keeps it clear
        return super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)

    def steering_control(self, target_lane_index) -> float:
        if not self._passes:
            return super().steering_control(target_lane_index)
        return self._steer_along_offset()

    def _steer_along_offset(self) -> float:
        """Follow the path shifted by the passes' offset: a lateral P controller gives a
        heading, a heading P controller a yaw rate, the bicycle model the wheel angle."""
        path, a, passes = self._path, self._arc, self._passes
        speed = max(float(self.speed), 0.01)  # [m/s]
        ahead = a + speed * self.TAU_PURSUIT  # [m]
        lat = float(np.dot(self.position - path.at(np.array([a]))[0], path.normal(np.array([a]))[0]))
        want = float(offset_at(passes, np.array([a]))[0])
        d = path.at(np.array([ahead + 0.5]))[0] - path.at(np.array([ahead - 0.5]))[0]
        slope = float(np.diff(offset_at(passes, np.array([ahead - 0.5, ahead + 0.5])))[0])  # [m/m]
        heading_path = math.atan2(d[1], d[0]) + math.atan(slope)
        lat_speed = -self.KP_LATERAL * (lat - want)  # [m/s]
        heading_ref = heading_path + float(np.clip(math.asin(float(np.clip(lat_speed / speed, -1, 1))),
                                                   -math.pi / 4, math.pi / 4))
        yaw_rate = self.KP_HEADING * ((heading_ref - self.heading + math.pi) % (2 * math.pi) - math.pi)
        slip = math.asin(float(np.clip(self.LENGTH / 2 / speed * yaw_rate, -1, 1)))
        wheel = math.atan(2 * math.tan(slip))
        return float(np.clip(wheel, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))

    def change_lane_policy(self) -> None:
        before = self.target_lane_index
        super().change_lane_policy()
        if (self.lane_band is not None and self.target_lane_index != before
                and abs(self.target_lane_index[2] - self.route_lane) > self.lane_band):
            self.target_lane_index = before


class ExternalEgo(Vehicle):
    """An ego moved by bevkit's KinematicBicycle from a Control (as the SUMO backend does),
    so a closed-loop agent meets the same vehicle model in every backend."""

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0):
        super().__init__(road, position, heading, speed)
        self.model = KinematicBicycle()
        self.control = Control(steer=0.0, throttle=0.0, brake=0.0)

    def act(self, action=None) -> None:  # road.act(): the control is set from outside
        pass

    def step(self, dt: float) -> None:
        # bevkit frame: y up, yaw ccw (highway-env: y down, heading clockwise)
        x, y, yaw, speed = self.model.step(float(self.position[0]), -float(self.position[1]),
                                           -float(self.heading), max(float(self.speed), 0.0),
                                           self.control, dt)
        self.action = {"steering": -float(self.control.steer) * self.model.config.max_steer,
                       "acceleration": (speed - self.speed) / dt}
        self.position = np.array([x, -y])
        self.heading = -yaw
        self.speed = speed
        if self.impact is not None:  # upstream contact resolution (once solid again)
            self.position += self.impact
            self.crashed = True
            self.impact = None
        self.on_state_update()

    def predict_trajectory_constant_speed(self, times: np.ndarray):
        """Straight ahead at the current speed. Upstream's version deep-copies the vehicle,
        and with it the whole road, for every pair the intersection's priority rules check."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        positions = [self.position + self.speed * float(t) * np.array([c, s]) for t in times]
        return positions, [self.heading] * len(positions)


def replace_ego(env, new) -> None:
    """Swap `new` in for the env's controlled vehicle and rebind the env's spaces."""
    old = env.vehicle
    vehicles = env.road.vehicles
    vehicles[vehicles.index(old)] = new
    env.vehicle = new
    env.define_spaces()


class ContactTracker:
    """Makes ego crashes visible as box overlap.

    While `solid` is False the ego is never pushed: a contact overlaps for real and sets
    `hit`. Then the ego and whatever it overlaps are marked crashed (upstream's crash
    semantics: crashed cars brake to a stop) and the ego turns solid, so upstream separates
    the pair from the next step on. Once the ego is clear of every box it turns non-solid
    again, ready for the next contact.
    """

    def __init__(self, ego: Vehicle):
        self.ego = ego
        ego.solid = False

    def update(self, others: list, boxes_env: np.ndarray) -> None:
        """`others`: the other vehicles; `boxes_env`: their (N, 5) boxes, env frame."""
        ego = self.ego
        if not ego.hit and not ego.solid:
            return
        box = np.array([ego.position[0], ego.position[1], ego.heading, ego.LENGTH, ego.WIDTH])
        touching = boxes_overlap(box, boxes_env) if len(boxes_env) else np.zeros(0, dtype=bool)
        if ego.hit:
            ego.hit = False
            ego.crashed = True
            for i in np.flatnonzero(touching):
                others[i].crashed = True
            ego.solid = True
        elif not touching.any():
            ego.solid = False
