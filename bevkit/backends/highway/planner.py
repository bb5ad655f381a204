"""Speed planning for the highway-env expert: gap acceptance and yielding by space-time
conflict checks.

Why: highway-env's IDM vehicles (the background traffic, and the expert built on them) see
only vehicles geometrically on their own lane. Nothing yields at a roundabout's entry, at
a merge into the circle or where two paths cross inside the intersection (intersection-v0's
priority rules stop a car for half a second at a time, which is too late at 9 m/s), so the
IDM expert drives into the side of cars it could see coming.

How: every step the ego tries a few constant-acceleration speed profiles along its planned
route over HORIZON seconds, against every other vehicle's prediction along its own planned
route at its current speed (read from the simulation, never changed), and keeps IDM's
acceleration where that profile is free of conflicts, else the free profile nearest below it
(yield), else the nearest free one above it (clear the conflict zone first), else the one
whose first conflict comes last. Each vehicle is a row of circles along its path; other
vehicles' rows are lengthened by speed x TIME_BUFFER ahead and behind, so a gap must also
be that much wider in time.

The ego's path is its planned route's lanes, the same for the whole episode, shifted
sideways where it drives around a wreck (bypass.py); other vehicles' paths follow their
routes as highway-env's next_lane picks lanes.

Vehicles behind the ego on its own lane are left out: they follow the ego with IDM, and
counting them would have the ego run away from every follower. Gap acceptance is decided
before the ego joins a lane, while the car that would follow it is still on another lane.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bevkit.backends.highway.bypass import offset_at
from bevkit.backends.highway.scenarios import sample_lane

HORIZON = 5.0  # [s] how far ahead conflicts are looked for
STEP = 0.25  # [s] time resolution of the check
TIME_BUFFER = 0.5  # [s] other vehicles are lengthened by speed x this, ahead and behind
MARGIN = 0.6  # [m] clearance wanted between two vehicles' circles
CANDIDATES = (2.0, 1.0, 0.0, -1.0, -2.0, -3.0, -4.5, -6.0)  # [m/s2] profiles tried besides IDM's
MAX_PATH = 160.0  # [m] how far ahead paths are built (16 m/s x 5 s plus a vehicle's buffers)
YIELDING_DECEL = 3.0  # [m/s2] a car the intersection's rules hold is taken to brake at this
LINE_DECEL = 4.5  # [m/s2] the hardest braking that still yields at the junction's entry
LINE_REACHED = 0.5  # [m] a front bumper this near the entry stands at it
RESIDUAL_RUN = 2.0  # [m/m] distance driven to steer back onto the path, per metre off it
FOLLOWER_RANGE = 40.0  # [m] a vehicle this far behind the ego on its lane counts as a follower
FOLLOWER_HEADING = math.pi / 4  # [rad] ... and heading within this of the ego's


@dataclass
class Path:
    """A vehicle's way ahead along its route: points (N, 2) env frame at arc positions (N,)
    [m] from the start of its first lane, that lane's own coordinate s against arc (for
    sine lanes the two differ), and where each lane starts (arc [m], lane index)."""

    pts: np.ndarray
    arc: np.ndarray
    s_first: np.ndarray
    arc_first: np.ndarray
    lanes: list

    def at(self, q) -> np.ndarray:
        return along(self.pts, self.arc, q)

    def normal(self, q) -> np.ndarray:
        """Unit vectors (..., 2) to the path's right (highway-env's positive lateral)."""
        q = np.asarray(q, dtype=np.float64)
        d = self.at(q + 0.5) - self.at(q - 0.5)
        d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        return np.stack([-d[..., 1], d[..., 0]], axis=-1)

    def project(self, xy, lo: float, hi: float) -> float:
        """Arc position [m] of the path point nearest `xy` between arc lo and hi."""
        i0, i1 = np.searchsorted(self.arc, [lo, hi])
        i0, i1 = max(int(i0) - 1, 0), min(int(i1) + 1, len(self.arc))
        seg = self.pts[i0:i1]
        if len(seg) < 2:
            return float(np.clip(lo, self.arc[0], self.arc[-1]))
        a, b = seg[:-1], seg[1:]
        ab = b - a
        u = np.clip(np.einsum("ij,ij->i", xy - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        k = int(np.argmin(np.linalg.norm(a + u[:, None] * ab - xy, axis=1)))
        return float(self.arc[i0 + k] + u[k] * (self.arc[i0 + k + 1] - self.arc[i0 + k]))

    def lane_at(self, q: float):
        starts = [a for a, _ in self.lanes]
        return self.lanes[max(int(np.searchsorted(starts, q, side="right")) - 1, 0)][1]


class LanePaths:
    """Sampled lanes and the paths vehicles take along their routes, env frame, cached:
    the road network is static within an episode."""

    def __init__(self, network, spacing: float = 1.0):
        self.network = network
        self.spacing = spacing  # [m]
        self._lanes: dict = {}  # lane index -> (s, arc, points) of the lane
        self._paths: dict = {}  # (lane index, route) -> Path

    def lane(self, index):
        if index not in self._lanes:
            lane = self.network.get_lane(index)
            n = max(int(math.ceil(lane.length / self.spacing)), 1) + 1
            s = np.linspace(0.0, lane.length, n)
            pts = sample_lane(lane, 0.0, lane.length, self.spacing)
            if len(pts) != n:  # straight lanes come as their two ends
                pts = np.array([lane.position(float(v), 0.0) for v in s])
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            self._lanes[index] = (s, arc, pts)
        return self._lanes[index]

    def path(self, index, route) -> Path:
        """The lanes a vehicle on `index` follows along `route` (as highway-env's next_lane
        picks them), joined from the start of `index` up to MAX_PATH metres."""
        key = (index, tuple(route or ()))
        if key not in self._paths:
            route = list(route or ())  # next_lane pops the route it is given
            s0, arc0, pts0 = self.lane(index)
            parts, arcs, total, cur, lanes = [pts0], [arc0], arc0[-1], index, [(0.0, index)]
            while total < MAX_PATH:
                end = self.network.get_lane(cur).position(self.network.get_lane(cur).length, 0.0)
                nxt = self.network.next_lane(cur, route=route, position=end)
                if nxt == cur or nxt[:2] == cur[:2]:
                    break  # a dead end: the path stops there
                _, arc, pts = self.lane(nxt)
                parts.append(pts[1:])
                arcs.append(total + arc[1:])
                lanes.append((float(total), nxt))
                total += arc[-1]
                cur = nxt
            self._paths[key] = Path(np.concatenate(parts), np.concatenate(arcs), s0, arc0, lanes)
        return self._paths[key]

    def route(self, lanes: list) -> Path:
        """The path along exactly these lanes (the ego's planned route)."""
        parts, arcs, total, starts = [], [], 0.0, []
        for k, index in enumerate(lanes):
            _, arc, pts = self.lane(index)
            parts.append(pts if k == 0 else pts[1:])
            arcs.append(arc if k == 0 else total + arc[1:])
            starts.append((float(total), index))
            total += arc[-1]
        s0, arc0, _ = self.lane(lanes[0])
        return Path(np.concatenate(parts), np.concatenate(arcs), s0, arc0, starts)

    def locate(self, vehicle, index=None):
        """(path, arc position of the vehicle on it [m], its offset (2,) from the path [m])."""
        index = index or vehicle.target_lane_index
        path = self.path(index, getattr(vehicle, "route", None))
        s, _ = self.network.get_lane(index).local_coordinates(vehicle.position)
        a = float(np.interp(s, path.s_first, path.arc_first)) + min(s, 0.0) + max(s - path.s_first[-1], 0.0)
        offset = np.asarray(vehicle.position, dtype=np.float64) - path.at(np.array([a]))[0]
        return path, a, offset


def along(pts: np.ndarray, arc: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Points (..., 2) at arc positions `q` on the polyline, extended straight past its ends."""
    q = np.asarray(q, dtype=np.float64)
    x = np.interp(q, arc, pts[:, 0])
    y = np.interp(q, arc, pts[:, 1])
    out = np.stack([x, y], axis=-1)
    if len(arc) >= 2:
        for lo, i, j in ((q < arc[0], 0, 1), (q > arc[-1], -1, -2)):
            if lo.any():
                d = pts[i] - pts[j]
                d = d / max(np.linalg.norm(d), 1e-9)
                out[lo] = pts[i] + np.multiply.outer(np.abs(q[lo] - arc[i]), d)
    return out


def profile_arcs(v0: float, accels: np.ndarray, v_cap: float, times: np.ndarray) -> np.ndarray:
    """Distance [m] driven by each constant-acceleration profile (P,) at `times` (T,),
    speed kept within 0..max(v_cap, v0)."""
    v_cap = max(v_cap, v0)
    a = accels[:, None]
    t = times[None, :]
    t_lim = np.where(a > 0, (v_cap - v0) / np.where(a > 0, a, 1.0), np.where(a < 0, v0 / np.where(a < 0, -a, 1.0), np.inf))
    tc = np.minimum(t, t_lim)
    d = v0 * tc + 0.5 * a * tc ** 2
    v_end = np.clip(v0 + a * tc, 0.0, v_cap)
    return d + v_end * (t - tc)


def _circle_offsets(length: float, width: float, extra: float = 0.0) -> np.ndarray:
    """Arc offsets [m] of circles of radius width / 2 covering a box `length` long, lengthened
    by `extra` metres at both ends, about one radius apart."""
    half = max(length / 2 - width / 2, 0.0) + extra
    n = max(int(math.ceil(2 * half / (width / 2))), 1) + 1
    return np.linspace(-half, half, n)


class SpeedPlanner:
    """Picks the ego's acceleration each step (see the module's docstring)."""

    def __init__(self, network):
        self.paths = LanePaths(network)
        self.times = np.arange(STEP, HORIZON + 1e-9, STEP)  # [s]

    def acceleration(self, ego, a_idm: float, others, path: Path, a0: float, passes=(),
                     stop_line: float | None = None) -> float:
        """`path`, `a0`: the ego's route and its arc position on it [m]; `passes`: the wrecks
        it drives around (bypass.Pass), which shift its path sideways; `stop_line`: the arc
        position [m] where the route enters its junction (None: no junction)."""
        accels = np.array((a_idm,) + CANDIDATES)
        first = self.first_conflicts(ego, accels, others, path, a0, passes)
        free = np.isinf(first)
        if free[0]:
            return a_idm
        lower = accels[1:][free[1:] & (accels[1:] < a_idm)]
        at_line = self.stop_at_line(ego, a0, stop_line)
        if at_line is not None:
            # yield at the junction's entry, not wherever braking just keeps clear: creeping
            # into the junction, the ego ended up beside the crossing path, where a car held
            # for it by the priority rules crept on into it
            return min(at_line, float(lower.max())) if len(lower) else at_line
        if len(lower):
            return float(lower.max())  # yield: the least braking that keeps clear
        higher = accels[1:][free[1:] & (accels[1:] > a_idm)]
        if len(higher):
            return float(higher.min())  # clear the conflict zone before the other arrives
        latest = first.max()
        return float(accels[first >= latest - 1e-9].min())

    @staticmethod
    def stop_at_line(ego, a0: float, stop_line: float | None) -> float | None:
        """The deceleration [m/s2] (<= 0) that stops the ego's front at `stop_line`, while it
        is short of it and can stop there braking at up to LINE_DECEL; else None."""
        if stop_line is None:
            return None
        gap = stop_line - (a0 + ego.LENGTH / 2)  # [m] front bumper to the line
        v = max(float(ego.speed), 0.0)
        if gap <= LINE_REACHED:
            return 0.0 if gap > -LINE_REACHED and v < 0.5 else None  # standing at the line: hold
        need = -v * v / (2 * gap)
        return need if need >= -LINE_DECEL else None

    def first_conflicts(self, ego, accels: np.ndarray, others, path: Path, a0: float, passes=()) -> np.ndarray:
        """First conflict time [s] per profile (inf: none within HORIZON)."""
        t = self.times
        ds = profile_arcs(float(max(ego.speed, 0.0)), accels, float(ego.target_speed), t)  # (P, T) [m]
        q = a0 + ds[:, :, None] + _circle_offsets(ego.LENGTH, ego.WIDTH)
        ego_xy = path.at(q)  # (P, T, C, 2)
        here = np.array([a0])
        residual = np.asarray(ego.position, dtype=np.float64) - path.at(here)[0]  # [m] off the path now
        if passes:
            ego_xy = ego_xy + path.normal(q) * offset_at(passes, q)[..., None]
            residual = residual - path.normal(here)[0] * offset_at(passes, here)[0]
        # the ego steers onto its (shifted) path over about RESIDUAL_RUN metres per metre
        # off it: a car moves sideways only as it moves on
        run = max(RESIDUAL_RUN * float(np.linalg.norm(residual)), 1.0)  # [m]
        ego_xy = ego_xy + residual * np.clip(1.0 - ds / run, 0.0, 1.0)[:, :, None, None]
        first = np.full(len(accels), np.inf)
        for v in others:
            if self.is_follower(ego, v):
                continue
            xy = self.predict(v, ego)  # (T, K, 2)
            gap = np.linalg.norm(ego_xy[:, :, :, None, :] - xy[None, :, None, :, :], axis=-1).min(axis=(2, 3))
            hit = gap < (ego.WIDTH + v.WIDTH) / 2 + MARGIN  # (P, T)
            when = np.where(hit.any(axis=1), t[np.argmax(hit, axis=1)], np.inf)
            first = np.minimum(first, when)
        return first

    def predict(self, v, ego) -> np.ndarray:
        """Circles (T, K, 2) of another vehicle along its route at its current speed (one
        the priority rules hold for the ego brakes; a crashed one slides to a stop)."""
        t = self.times
        if v.crashed or getattr(v, "route", None) is None:
            # straight ahead; a crashed car brakes at -speed [m/s2] (upstream), so it slides
            # speed x (1 - e^-t) metres
            speed = max(float(v.speed), 0.0)
            c, s_ = math.cos(v.heading), math.sin(v.heading)
            dist = speed * (1.0 - np.exp(-t)) if v.crashed else speed * t
            d = np.outer(dist, [c, s_])[:, None, :]
            circ = _circle_offsets(v.LENGTH, v.WIDTH, speed * TIME_BUFFER)
            return v.position + d + np.multiply.outer(circ, [c, s_])[None]
        speed = max(float(v.speed), 0.0)
        path, a0, offset = self.paths.locate(v)
        circ = _circle_offsets(v.LENGTH, v.WIDTH, speed * TIME_BUFFER)
        decay = np.clip(1.0 - t / 1.0, 0.0, 1.0)[:, None, None]
        if getattr(v, "is_yielding", False) and v.lane.priority < ego.lane.priority:
            # intersection-v0's priority rules hold this car for the ego (its lane ranks
            # lower): it brakes to a stop (target speed 0, IDM at up to 6 m/s2). Taking it
            # to keep its speed had both creep into the junction until they touched.
            dist = profile_arcs(speed, np.array([-YIELDING_DECEL]), 0.0, t)[0]
        else:
            dist = speed * t
        return path.at((a0 + dist)[:, None] + circ) + offset * decay

    @staticmethod
    def is_follower(ego, v) -> bool:
        """On the ego's lane, behind it, heading its way: it follows the ego with IDM."""
        s_e, _ = ego.lane.local_coordinates(ego.position)
        s_v, lat = ego.lane.local_coordinates(v.position)
        d_heading = abs((v.heading - ego.heading + math.pi) % (2 * math.pi) - math.pi)
        return (s_v < s_e and s_e - s_v < FOLLOWER_RANGE and abs(lat) < ego.lane.width_at(s_v) / 2 + 0.5
                and d_heading < FOLLOWER_HEADING)
