"""Driving policies behind one small interface, chosen by name.

A policy sees one `AgentFrame` per policy step (2 Hz) and answers ego-frame waypoints
(W, 2) [m], 0.5 s apart; the control loop (bevkit.agent.loop) turns them into controls.
An `expert` policy instead lets the backend's own expert drive (the same harness, scorer and
recorder), which is how the expert is benchmarked beside the learned policies.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from bevkit.agent.frames import N_WAYPOINTS, WAYPOINT_DT, AgentFrame, DrivingPolicy, EpisodeInfo
from bevkit.records import to_ego_frame


class ExpertPolicy(DrivingPolicy):
    """SUMO's car-following / highway-env's IDM expert, as collected."""

    name = "expert"
    expert = True

    def act(self, frame: AgentFrame) -> np.ndarray:
        raise RuntimeError("the expert drives inside the simulator; it predicts no waypoints")


class ConstantVelocityPolicy(DrivingPolicy):
    """Keeps its current speed along the route, blind to traffic and lights: the floor any
    learned policy must clear.

    The ego starts at rest, where a pure constant-velocity extrapolation would never move, so
    the speed used is at least `min_speed` [m/s]."""

    name = "constant-velocity"

    def __init__(self, min_speed: float = 5.0, along_route: bool = True):
        if min_speed < 0:
            raise ValueError(f"min_speed must be >= 0, got {min_speed}")
        self.min_speed, self.along_route = float(min_speed), along_route

    def act(self, frame: AgentFrame) -> np.ndarray:
        e = frame.state.ego
        ahead = max(e.speed, self.min_speed) * WAYPOINT_DT * np.arange(1, N_WAYPOINTS + 1)  # [m]
        if not self.along_route:
            return np.stack([ahead, np.zeros(N_WAYPOINTS)], axis=-1)
        # along the route from the ego's place on it; clamped at the route end (-> brake)
        world = frame.route.point_at(frame.progress + ahead)
        return to_ego_frame(world, e.x, e.y, e.yaw)

    def describe(self) -> dict:
        return {"policy": self.name, "min_speed": self.min_speed, "along_route": self.along_route}


class ExpertWaypointsPolicy(DrivingPolicy):
    """The expert's own next waypoints, driven through the agent's controller: at each policy
    step the simulation is forked and the backend's expert drives the ego on for W x 0.5 s
    (`Backend.expert_waypoints`, DAgger's oracle). A perfect waypoint predictor would drive
    like this, so its score is the ceiling the controller and vehicle model leave to any
    learned policy (it sees the future: a diagnostic, not a baseline to beat)."""

    name = "expert-waypoints"

    def reset(self, episode: EpisodeInfo) -> None:
        self.backend = episode.backend
        self.every = max(int(round(WAYPOINT_DT / episode.sim_dt)), 1)  # simulation steps per waypoint

    def act(self, frame: AgentFrame) -> np.ndarray:
        e = frame.state.ego
        world = self.backend.expert_waypoints(N_WAYPOINTS, self.every)  # (n <= W, 2) world [m]
        if len(world) == 0:  # the expert arrives within one step: stand where it is
            world = np.array([[e.x, e.y]])
        # fewer rows where the expert arrives first: hold the last (the controller brakes)
        world = np.concatenate([world, np.repeat(world[-1:], N_WAYPOINTS - len(world), axis=0)])
        return to_ego_frame(world, e.x, e.y, e.yaw)


def _carformer(**options) -> DrivingPolicy:
    # lazy: the CarFormer policy brings torch and the models; the other policies drive without them
    from bevkit.agent.carformer import CarFormerPolicy

    return CarFormerPolicy(**options)


POLICIES: dict[str, Callable[..., DrivingPolicy]] = {
    "expert": ExpertPolicy,
    "constant-velocity": ConstantVelocityPolicy,
    "expert-waypoints": ExpertWaypointsPolicy,
    "carformer": _carformer,
}
NEEDS_CHECKPOINT = {"carformer"}


def make_policy(name: str, **options) -> DrivingPolicy:
    """A policy by its registry name; ValueError naming the known ones otherwise."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}: use one of {', '.join(POLICIES)}")
    return POLICIES[name](**options)


def register_policy(name: str, factory: Callable[..., DrivingPolicy], needs_checkpoint: bool = False) -> None:
    """Add a policy (e.g. a new baseline) to the registry."""
    POLICIES[name] = factory
    if needs_checkpoint:
        NEEDS_CHECKPOINT.add(name)


__all__ = ["AgentFrame", "EpisodeInfo", "DrivingPolicy", "N_WAYPOINTS", "WAYPOINT_DT", "ExpertPolicy",
           "ConstantVelocityPolicy", "ExpertWaypointsPolicy",
           "POLICIES", "make_policy", "register_policy"]
