"""The backend interface: what every simulator must provide to the collection loop,
the metrics, the rasteriser and (later) the closed-loop agent."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass, field

import numpy as np

from bevkit.control import Control, ControllerConfig, WaypointController
from bevkit.records import Route, SimState, StopLine


class SimulationError(RuntimeError):
    """The simulator failed inside one episode: the episode is retried, the run goes on."""


@dataclass
class LaneGeometry:
    id: str
    edge: str
    in_junction: bool
    width: float  # [m]
    shape: np.ndarray  # (M, 2) centreline, world [m]


@dataclass
class MapGeometry:
    """Static map of a town, stored once per town in a dataset."""

    town: str
    lanes: list[LaneGeometry]
    stop_lines: list[StopLine]  # state field unused here ('g')


@dataclass(frozen=True)
class RouteSpec:
    """A reproducible ego route: where it starts and ends, and the road elements between."""

    route_id: str
    town: str
    edges: tuple[str, ...]
    length: float  # [m] along the dense route polyline

    def to_dict(self) -> dict:
        d = asdict(self)
        d["edges"] = list(self.edges)
        return d


@dataclass
class Observation:
    """What is recorded at a frame, beyond the SimState the metrics see every step."""

    stop_lines: list[StopLine]  # every controlled stop line within the radius, with its state
    light_hazard: bool  # the ego's next light is red or yellow and close
    extras: dict = field(default_factory=dict)


class Backend(ABC):
    """One simulator. A worker process owns one backend; `start` begins an episode.

    Constructors accept at least `step_length` [s], `radius` [m] (actors seen around the
    ego) and `density` (background traffic, backend-specific unit), all keywords.
    """

    name: str = ""
    dt: float = 0.1  # [s] simulation step

    @abstractmethod
    def towns(self) -> list[str]:
        """Example town names (the naming rule may allow more; see `check_town`)."""

    @abstractmethod
    def check_town(self, town: str) -> None:
        """Raise ValueError with a one-line reason when `town` is not a valid name."""

    @abstractmethod
    def map_geometry(self, town: str) -> MapGeometry: ...

    @abstractmethod
    def plan_route(self, town: str, route_id: str, length: float, seed: int) -> RouteSpec:
        """A route of about `length` metres, the same for the same arguments."""

    @abstractmethod
    def start(self, route: RouteSpec, seed: int, expert: bool = True) -> Route:
        """Begin an episode (background traffic from `seed`), return the dense route."""

    @abstractmethod
    def step(self, control: Control | None = None) -> SimState | None:
        """Advance one step; `control` None lets the expert drive. None once the ego is gone."""

    @abstractmethod
    def observe(self) -> Observation: ...

    @abstractmethod
    def close(self) -> None: ...

    def shutdown(self) -> None:
        """Close the episode and free what the backend keeps across episodes (its files)."""
        self.close()

    def expert_waypoints(self, count: int, every: int) -> np.ndarray:
        """DAgger's oracle: the ego's box centres (N <= count, 2) [m, world] every `every`
        steps had the expert driven from the current state, the simulation left as it was."""
        raise NotImplementedError(f"the {self.name} backend cannot fork its simulation for an expert label")

    # Closed-loop entry point shared by all backends: waypoints -> controller -> vehicle model.
    def drive_waypoints(self, waypoints: np.ndarray, speed: float,
                        controller: WaypointController | None = None) -> SimState | None:
        """One step driven by ego-frame waypoints (W, 2), 0.5 s apart."""
        if controller is None:
            controller = self.__dict__.setdefault("_controller", WaypointController(ControllerConfig()))
        return self.step(controller.control(np.asarray(waypoints, dtype=np.float64), speed))


def resample_polyline(points: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """Points (N, 2) -> points about `spacing` apart along the same line, ends kept."""
    points = np.asarray(points, dtype=np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    n = max(int(np.ceil(s[-1] / spacing)), 1) + 1
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)
