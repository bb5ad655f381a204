"""What every driving policy shares: the frame it sees at a policy step, the episode it is
told about, and the interface it implements (the registry is bevkit.agent.policies)."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from bevkit.backends.base import Backend, Observation
from bevkit.records import Route, SimState

N_WAYPOINTS = 4
WAYPOINT_DT = 0.5  # [s] between predicted waypoints


@dataclass
class EpisodeInfo:
    episode: str  # unique id of this rollout (route id and run), seeds the raster colours
    town: str
    route: Route
    backend: Backend
    sim_dt: float  # [s] simulation step


@dataclass
class AgentFrame:
    """What a policy sees at one policy step."""

    index: int  # policy step within the episode, from 0
    state: SimState
    obs: Observation
    progress: float  # [m] along the route, as the scorer measures it
    route: Route
    sim_dt: float  # [s]


class DrivingPolicy(ABC):
    name: ClassVar[str] = ""
    expert: ClassVar[bool] = False  # True: the backend's expert drives; `act` is never called

    def reset(self, episode: EpisodeInfo) -> None:
        """A new episode begins (clear any memory)."""

    @abstractmethod
    def act(self, frame: AgentFrame) -> np.ndarray:
        """-> waypoints (W, 2) [m] in the ego frame at this step, WAYPOINT_DT apart."""

    def describe(self) -> dict:
        """What identifies this policy in a result file."""
        return {"policy": self.name}


__all__ = ["AgentFrame", "DrivingPolicy", "EpisodeInfo", "N_WAYPOINTS", "WAYPOINT_DT"]
