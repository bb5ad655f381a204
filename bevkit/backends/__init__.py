"""Backend registry: a backend is chosen by name; its module is imported only when used."""
from __future__ import annotations

import importlib
import json

from bevkit.backends.base import Backend, SimulationError  # noqa: F401

BACKENDS: dict[str, str] = {
    "sumo": "bevkit.backends.sumo.backend:SumoBackend",
    "highway": "bevkit.backends.highway.backend:HighwayBackend",
}

# What each backend records, as a version: bump it when a change to the backend makes it drive
# or record episodes differently (expert, routes, traffic), so that datasets and drive results
# made before are seen as stale. Version 1 adds nothing to the stages' parameters, which keeps
# datasets from before this table up to date.
#   sumo 2: lane-true route polylines and an expert that changes lane only where its route needs it
#   sumo 3: no duplicate route points where lanes meet (the recorded progress stalled on them)
#   sumo 4: the light hazard holds until the ego's centre crosses the stop line, not its front
#   bumper (now bevkit.backends.sumo.routes.RouteLights)
#   highway 2: the expert plans its speed against crossing and merging traffic (yields at the
#   roundabout's entry, accepts gaps at the intersection) and drives around wrecks, in the
#   roundabout and intersection scenarios (bevkit.backends.highway.planner, .bypass); it no
#   longer drives backwards when IDM brakes at a standstill (every scenario)
#   (closed-loop behaviour 5's light hazard is recorded too; it names another light only where
#   a route comes back through a junction, which none of cpu-ref's routes do (the two rules
#   differ there only at the ends of a light's reach, on 0.3% of the route points), so
#   datasets made before stay current; see CLOSED_LOOP below)
BEHAVIOUR: dict[str, int] = {"sumo": 4, "highway": 2}
# How the backend simulates an externally driven ego (closed-loop evaluation, DAgger's
# rounds), as a version: bump it when that changes, so that drive results made before are
# seen as stale; the expert's episodes, and so collected datasets, are not touched.
#   sumo 2: SUMO keeps the ego on its planned lanes (bevkit.backends.sumo.routes)
#   sumo 3, highway 2: between policy steps the controller gets the predicted path sampled
#   from now on (bevkit.agent.loop.path_ahead), not the stale waypoints, and the kinematic
#   bicycle's wheels reach 70 deg at steer 1 (bevkit.control.VehicleConfig), not 0.7 rad
#   sumo 4: the expert's fork (DAgger's labels, `expert-waypoints`) drives on from the centre
#   of the ego's lane, and from the plan where SUMO mapped the ego off it
#   (SumoBackend._expert_in_fork), instead of keeping the ego's lateral offset, turning back
#   or standing still
#   sumo 5: the light hazard's light is the next one along the route (RouteLights), not the
#   first route light ahead of the ego and near it, which on a route back through a junction
#   was the other pass's (on four of the six sumo-longest6 routes, 0.6 to 4.9% of their
#   points; on none of cpu-ref's routes, where the rules differ only at the ends of a light's
#   reach, 0.3% of the points); and the scorer
#   sees only the next route line and the one just passed (RouteLights.scored), not every
#   route line near the ego: a left turn on a second pass crossed the end of the first pass's
#   line and counted a red light (no expert episode of cpu-ref has a red light to lose)
CLOSED_LOOP: dict[str, int] = {"sumo": 5, "highway": 2}


def make_backend(name: str, **options) -> Backend:
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}: use one of {', '.join(BACKENDS)}")
    module, cls = BACKENDS[name].split(":")
    return getattr(importlib.import_module(module), cls)(**options)


_WORKER_BACKEND: tuple[tuple, Backend] | None = None


def worker_backend(name: str, **options) -> Backend:
    """The backend of this worker process, made once and reused across its tasks (a new one
    only when the name or options change): stages that run one episode per task share it."""
    global _WORKER_BACKEND
    key = (name, json.dumps(options, sort_keys=True, default=str))
    if _WORKER_BACKEND is None or _WORKER_BACKEND[0] != key:
        _WORKER_BACKEND = (key, make_backend(name, **options))
    return _WORKER_BACKEND[1]
