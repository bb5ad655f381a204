"""Driving score per route, following the CARLA leaderboard 1.0 rules used by PlanT / CarFormer.

DS = RC x IS: route completion RC [%] times the infraction score IS (a product of per-event
penalties and the share of the completed route passed inside the route lanes).
`DrivingScorer.update` is called every simulation step, so its common path (nothing near,
nothing happening) is kept to a handful of small numpy calls.

Which leaderboard 1.0 rule each part follows (scenario_runner's atomic criteria; the
leaderboard's statistics manager for how they enter the score):
  route completion    RouteCompletionTest: route points pass once the ego is past them,
                      however far beside them; completed from 99 % (MetricsConfig.completion_*)
                      with the ego within 10 m of the route's end
  outside route lanes OutsideRouteLanesTest: the route passed while outside the route lanes,
                      as a share of the route passed (not of the whole route); IS x (1 - share)
  collisions          CollisionTest: one penalty per counted collision, with its cool-downs
                      (MetricsConfig.debounce_*)
  route deviation     InRouteTest: 30 m from the route, or more than 30 % of it passed 15 m
                      or more from it
  blocked, timeout    ActorSpeedAboveThresholdTest; the route scenario's timeout
"""
from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from bevkit.metrics.geometry import (overlapping_indices, point_segment_distance, project_to_polyline,
                                     segments_intersect)
from bevkit.records import PEDESTRIAN, Route, SimState, StopLine

PENALTY: dict[str, float] = {
    "collision_pedestrian": 0.50,
    "collision_vehicle": 0.60,
    "collision_static": 0.65,
    "red_light": 0.70,
    "stop_sign": 0.80,
}
STATIC_CLASS = -1  # actor class id a backend uses for static objects / layout
TERMINATIONS: tuple[str, ...] = ("completed", "blocked", "route_deviation", "timeout", "ended")
RED_LIGHT_REPEAT = 10.0  # [s] the same stop line counts at most once per this time
# How episodes are scored, as a version: bump it when a change here scores the same drive
# differently, so that drive results scored before are seen as stale (bevkit.stages.eval) and
# left out of a benchmark's variant table (bevkit.eval.report); records without it are 1.
#   2: a collision within 3 m of an earlier one is ignored whatever the actor, and the same
#   actor again only as the last collision's, within 5 s of it (CollisionTest); progress
#   passes route points however far beside them the ego is, and completion needs the ego
#   within 10 m of the route's end (RouteCompletionTest); outside the route lanes is the route
#   passed while outside them, as a share of the route completed (OutsideRouteLanesTest); a
#   run also deviates once over 30 % of the route is passed 15 m or more from it (InRouteTest)
SCORER_VERSION = 2


@dataclass(frozen=True)
class MetricsConfig:
    blocked_speed: float = 0.1  # [m/s]
    blocked_time: float = 180.0  # [s]
    max_deviation: float = 30.0  # [m] distance from the route polyline
    # InRouteTest's second limit: the run also deviates once more than this share of the
    # route's length has been passed at deviation_far or more from it
    deviation_far: float = 15.0  # [m] half of max_deviation, as InRouteTest's offroad_min
    deviation_far_share: float = 0.30  # MAX_ROUTE_PERCENTAGE
    timeout_per_metre: float = 0.8  # [s/m]
    timeout_base: float = 5.0  # [s]
    # Collision cool-downs, as the leaderboard's CollisionTest has them: a collision is not
    # counted if the ego is within debounce_distance of where it was at an earlier counted one
    # (whichever actor either was) that it has not since left by more than
    # debounce_forget_distance; nor if it is with the actor of the last counted collision
    # within debounce_time of that collision (static objects are exempt from that one: in
    # CARLA the map's layout is one actor, id 0, which the rule leaves out).
    debounce_distance: float = 3.0  # [m] MIN_AREA_OF_COLLISION
    debounce_forget_distance: float = 5.0  # [m] MAX_AREA_OF_COLLISION
    debounce_time: float = 5.0  # [s] MAX_ID_TIME
    progress_window: float = 20.0  # [m] how far ahead of the progress route points may be matched
    stop_sign_speed: float = 0.1  # [m/s] below this counts as having stopped
    stop_sign_distance: float = 5.0  # [m] the stop must happen within this distance of the line
    # The route counts as completed within max(tolerance, (1 - ratio) * length) of its end
    # (the leaderboard's 99 %): an agent that stops at the final waypoint must not be scored
    # as blocked just short of it.
    completion_tolerance: float = 2.0  # [m]
    completion_ratio: float = 0.99
    # ... and with the ego this near the route's end (RouteCompletionTest's DISTANCE_THRESHOLD):
    # the route's points count as passed however far beside them the ego is.
    completion_distance: float = 10.0  # [m]

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"MetricsConfig.{f.name} must be a positive number, got {value!r}")
        if self.debounce_forget_distance < self.debounce_distance:
            raise ValueError("MetricsConfig.debounce_forget_distance must be >= debounce_distance")


@dataclass
class Infraction:
    kind: str  # a key of PENALTY
    time: float  # [s] simulation time
    x: float  # [m] ego position when it happened
    y: float  # [m]
    actor_id: str | None  # the other actor (collisions) or stop line id (lights, signs)
    penalty: float  # factor applied to IS


@dataclass
class DrivingResult:
    route_completion: float  # RC [%] 0..100
    infraction_score: float  # IS 0..1
    driving_score: float  # DS = RC * IS [%] 0..100
    termination: str  # one of TERMINATIONS, or "running" while the scorer is not done
    infractions: list[Infraction] = field(default_factory=list)
    route_length: float = 0.0  # [m]
    distance_driven: float = 0.0  # [m]
    outside_route_distance: float = 0.0  # [m] of route passed while outside the route lanes
    duration: float = 0.0  # [s] from the first update to the last

    def counts(self) -> dict[str, int]:
        """Number of counted infractions per kind (every kind of PENALTY present)."""
        out = dict.fromkeys(PENALTY, 0)
        for inf in self.infractions:
            out[inf.kind] = out.get(inf.kind, 0) + 1
        return out

    def to_dict(self) -> dict:
        d = asdict(self)  # infractions become plain dicts
        d["counts"] = self.counts()
        return d


class DrivingScorer:
    """Scores one route episode from a stream of `SimState`s."""

    def __init__(self, route: Route, config: MetricsConfig = MetricsConfig()) -> None:
        self.route = route
        self.config = config
        self._points = route.points
        self._s = route.s
        self._s_list = route.s.tolist()  # bisect on a list beats np.searchsorted for scalars
        self._nseg = len(route.points) - 1
        self._pts = [tuple(p) for p in route.points.tolist()]
        self._seg = 0  # route segment matched at the last step
        # Lane extent and junction flag per segment; a segment is lenient if either end is
        # inside a junction.
        self._left = route.left[:-1].tolist()
        self._right = route.right[:-1].tolist()
        self._junction = (route.in_junction[:-1] | route.in_junction[1:]).tolist()
        self._complete_at = route.length - max(config.completion_tolerance,
                                               (1.0 - config.completion_ratio) * route.length)  # [m]
        self._time_limit = config.timeout_per_metre * route.length + config.timeout_base  # [s]
        self._end = self._pts[-1]  # [m] the route's last point
        self._far_limit = config.deviation_far_share * route.length  # [m] InRouteTest's share of it

        self._termination: str | None = None
        self._progress = 0.0  # [m] furthest arc length passed, however far beside the route
        self._start_time: float | None = None
        self._last_time: float | None = None
        self._prev_xy: tuple[float, float] | None = None
        self._distance = 0.0  # [m]
        self._outside = 0.0  # [m] of route passed while outside the route lanes
        self._far = 0.0  # [m] of route passed at deviation_far or more from it
        self._still_since: float | None = None  # [s] start of the current standstill
        self._infractions: list[Infraction] = []
        self._overlapping: set[str] = set()  # actors overlapping the ego at the last step
        self._collision_places: list[tuple[float, float]] = []  # ego (x, y) [m] at counted collisions
        self._last_collided: str | None = None  # actor of the last counted collision (not static)
        self._last_collision_time = -math.inf  # [s] of the last counted collision
        self._red_last: dict[str, float] = {}  # stop line id -> time of the last red_light
        self._stop_min_speed: dict[str, float] = {}  # stop sign id -> min speed on approach
        self._stop_cleared: set[str] = set()  # stop signs crossed, until the ego leaves them

    # -- public -------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        return self._termination is not None

    @property
    def termination(self) -> str | None:
        return self._termination

    @property
    def progress(self) -> float:
        """Furthest arc length along the route passed so far [m]."""
        return self._progress

    def update(self, state: SimState) -> None:
        """Account for one simulation step; a no-op once the route has terminated."""
        if self._termination is not None:
            return
        t = float(state.time)
        ego = state.ego
        x, y = float(ego.x), float(ego.y)
        if self._start_time is None:
            self._start_time = t
        self._last_time = t
        prev = self._prev_xy
        step = 0.0 if prev is None else math.hypot(x - prev[0], y - prev[1])  # [m]
        self._distance += step

        if self._collision_places:  # forget the places the ego has left (CollisionTest)
            forget = self.config.debounce_forget_distance
            self._collision_places = [p for p in self._collision_places
                                      if math.hypot(x - p[0], y - p[1]) <= forget]
        if len(state.actors):
            self._check_collisions(state, t, x, y)
        elif self._overlapping:
            self._overlapping = set()
        if prev is not None and state.stop_lines:
            self._check_stop_lines(state.stop_lines, prev, t, x, y, float(ego.speed))
        self._prev_xy = (x, y)

        cfg = self.config
        dist = self._advance(x, y)
        if (self._progress >= self._complete_at
                and math.hypot(x - self._end[0], y - self._end[1]) < cfg.completion_distance):
            self._progress = self.route.length
            self._termination = "completed"
            return
        if self._far > self._far_limit:
            self._termination = "route_deviation"
            return
        if dist > cfg.max_deviation:
            # Far from the local window; only a full check can tell it is far from the route.
            _, _, full_dist, _ = project_to_polyline(self._points, self._s, (x, y), 0, self._nseg)
            if full_dist > cfg.max_deviation:
                self._termination = "route_deviation"
                return
        if ego.speed < cfg.blocked_speed:
            if self._still_since is None:
                self._still_since = t
            elif t - self._still_since >= cfg.blocked_time:
                self._termination = "blocked"
                return
        else:
            self._still_since = None
        if t - self._start_time > self._time_limit:
            self._termination = "timeout"

    def finish(self, reason: str = "ended") -> DrivingResult:
        """End scoring (unless it already ended) and return the result; idempotent."""
        if reason not in TERMINATIONS:
            raise ValueError(f"unknown termination {reason!r}, expected one of {TERMINATIONS}")
        if self._termination is None:
            self._termination = reason
        return self.result()

    def result(self) -> DrivingResult:
        """The result so far (termination "running" while not done)."""
        length = self.route.length
        rc = 100.0 * min(1.0, self._progress / length) if length > 0 else 100.0
        score = 1.0
        for inf in self._infractions:
            score *= inf.penalty
        if self._outside > 0.0:
            # OutsideRouteLanesTest: a share of the route completed (passed; all of it once
            # completed), not of the whole route: an unfinished run is not diluted by the rest
            score *= 1.0 - min(1.0, self._outside / self._progress)
        duration = 0.0 if self._start_time is None else self._last_time - self._start_time
        return DrivingResult(
            route_completion=rc,
            infraction_score=score,
            driving_score=rc * score,
            termination=self._termination or "running",
            infractions=list(self._infractions),
            route_length=length,
            distance_driven=self._distance,
            outside_route_distance=self._outside,
            duration=duration,
        )

    # -- internals ----------------------------------------------------------------------

    def _advance(self, x: float, y: float) -> float:
        """Pass the route up to the ego's projection; returns its distance from the route [m].

        RouteCompletionTest passes a route point once the ego is past it, whatever its distance
        from it (up to InRouteTest's deviation): a projection far beside the route advances
        progress too, so a parallel detour or a cut corner does not leave the window behind the
        ego. A projection clamped to the window's end is such a pass as well: the ego is beyond
        that point along the route, and the next step's window reaches further."""
        s_proj, lateral, dist, seg = self._project_windowed(x, y)
        passed = s_proj - self._progress  # [m]
        if passed > 0.0:
            # OutsideRouteLanesTest: the route distance passed while outside the route lanes
            if not self._junction[seg] and (lateral > self._left[seg] or -lateral > self._right[seg]):
                self._outside += passed
            if dist >= self.config.deviation_far:  # InRouteTest: passed far beside the route
                self._far += passed
            self._progress = s_proj
        return dist

    def _project_windowed(self, x: float, y: float) -> tuple[float, float, float, int]:
        """Project the ego onto the route near the current progress only, so that a route
        passing close to itself later cannot be matched ahead of time.

        This runs every simulation step, so it walks from the last matched segment to the
        neighbouring one that holds the foot point (O(1) per step) instead of scanning the
        window; the walk stays inside the window [progress - 2 m, progress + window]."""
        s_list, pts = self._s_list, self._pts
        lo = max(bisect_right(s_list, self._progress - 2.0) - 1, 0)
        hi = min(bisect_left(s_list, self._progress + self.config.progress_window), self._nseg)
        i = min(max(self._seg, lo), hi - 1) if hi > lo else lo
        t = self._foot(i, x, y)
        moved = False
        while t > 1.0 and i + 1 < hi:
            i += 1
            moved = True
            t = self._foot(i, x, y)
        while not moved and t < 0.0 and i > lo:
            i -= 1
            t = self._foot(i, x, y)
        self._seg = i
        t = min(1.0, max(0.0, t))
        (ax, ay), (bx, by) = pts[i], pts[i + 1]
        ex, ey = bx - ax, by - ay
        fx, fy = x - ax - t * ex, y - ay - t * ey
        dist = math.hypot(fx, fy)
        seg_len = s_list[i + 1] - s_list[i]
        lateral = (ex * (y - ay) - ey * (x - ax)) / seg_len if seg_len > 0.0 else dist
        if dist > max(self._left[i], self._right[i]) + 1.0:
            # Off the route lanes, or the walk stopped at a kink of the polyline: scan the
            # whole window (vectorised) to be sure.
            s_proj, lateral, dist, i = project_to_polyline(self._points, self._s, (x, y), lo, hi)
            self._seg = i
            return s_proj, lateral, dist, i
        return s_list[i] + t * seg_len, lateral, dist, i

    def _foot(self, i: int, x: float, y: float) -> float:
        """Position of the foot point along segment i: 0 at its start, 1 at its end."""
        (ax, ay), (bx, by) = self._pts[i], self._pts[i + 1]
        ex, ey = bx - ax, by - ay
        l2 = ex * ex + ey * ey
        return ((x - ax) * ex + (y - ay) * ey) / l2 if l2 > 0.0 else 0.0

    def _add(self, kind: str, t: float, x: float, y: float, actor_id: str | None) -> None:
        self._infractions.append(Infraction(kind, t, x, y, actor_id, PENALTY[kind]))

    def _check_collisions(self, state: SimState, t: float, x: float, y: float) -> None:
        ego = state.ego
        ego_box = (x, y, float(ego.yaw), float(ego.length), float(ego.width))
        hits = overlapping_indices(ego_box, state.actors)
        if not hits:
            if self._overlapping:
                self._overlapping = set()
            return
        now: set[str] = set()
        cfg = self.config
        if self._last_collided is not None and t - self._last_collision_time > cfg.debounce_time:
            self._last_collided = None
        for i in hits:  # only the overlapping actors; usually none
            actor_id = state.actor_ids[i]
            now.add(actor_id)
            if actor_id in self._overlapping:
                continue  # the same contact as the last step
            # CollisionTest's cool-downs: the last collision's actor, within MAX_ID_TIME of it;
            # any actor, within MIN_AREA_OF_COLLISION of a remembered collision place.
            if actor_id == self._last_collided:
                continue
            if any(math.hypot(x - px, y - py) <= cfg.debounce_distance for px, py in self._collision_places):
                continue
            cls = int(state.actor_classes[i])
            kind = ("collision_pedestrian" if cls == PEDESTRIAN
                    else "collision_static" if cls == STATIC_CLASS else "collision_vehicle")
            self._collision_places.append((x, y))
            self._last_collision_time = t
            if cls != STATIC_CLASS:
                self._last_collided = actor_id
            self._add(kind, t, x, y, actor_id)
        self._overlapping = now

    def _check_stop_lines(self, lines: list[StopLine], prev: tuple[float, float], t: float,
                          x: float, y: float, speed: float) -> None:
        cfg = self.config
        seen_signs: set[str] = set()
        for line in lines:
            a, b = (line.x1, line.y1), (line.x2, line.y2)
            if line.state == "r":
                if segments_intersect(prev, (x, y), a, b):
                    last = self._red_last.get(line.id)
                    if last is None or t - last >= RED_LIGHT_REPEAT:
                        self._red_last[line.id] = t
                        self._add("red_light", t, x, y, line.id)
            elif line.state == "s":
                seen_signs.add(line.id)
                self._check_stop_sign(line, a, b, prev, t, x, y, speed, cfg)
        # Forget signs that are no longer on the ego's way.
        if self._stop_min_speed or self._stop_cleared:
            for sid in [k for k in self._stop_min_speed if k not in seen_signs]:
                del self._stop_min_speed[sid]
            self._stop_cleared &= seen_signs

    def _check_stop_sign(self, line: StopLine, a, b, prev, t: float, x: float, y: float,
                         speed: float, cfg: MetricsConfig) -> None:
        near = point_segment_distance((x, y), a, b) <= cfg.stop_sign_distance
        if line.id in self._stop_cleared:
            if not near:
                self._stop_cleared.discard(line.id)  # left the sign: a later pass counts anew
            return
        if segments_intersect(prev, (x, y), a, b):
            # The samples taken on approach decide; a crossing step at standstill (stopped
            # right on the line) also counts as having stopped.
            if min(speed, self._stop_min_speed.pop(line.id, math.inf)) >= cfg.stop_sign_speed:
                self._add("stop_sign", t, x, y, line.id)
            self._stop_cleared.add(line.id)
        elif near:
            self._stop_min_speed[line.id] = min(speed, self._stop_min_speed.get(line.id, math.inf))
        else:
            self._stop_min_speed.pop(line.id, None)
