"""Background vehicles brake for an externally controlled ego where their own path runs into it.

SUMO puts a vehicle on one lane (the one its front bumper maps to, and the lanes behind it
along its SUMO route), without lateral extent. SUMO's own ego stays on its lanes, so that is
all the traffic needs to see it; an externally placed ego that straddles two lanes, or stands
across a junction off the lane it was mapped to, is invisible on the other lanes its body
covers, and traffic there drives into it at full speed (a standing ego rear-ended from the
next lane, crossed through inside junctions). So, before each step, every vehicle in view
whose path along its lanes (within its braking distance) sweeps its front into the ego's box
gets SUMO's own car-following safe speed behind a leader at that distance (a speed cap that
keeps its acceleration and deceleration limits, so a cut-in too close still ends in a
collision); the cap is lifted once its path is clear. Vehicles that already have the ego as
their SUMO leader are left to SUMO. Only under external control: expert episodes
(collection) are unchanged.
"""
from __future__ import annotations

import itertools
import math
import os

import numpy as np

from bevkit.backends.base import resample_polyline
from bevkit.backends.sumo.traffic import EGO_VTYPE
from bevkit.metrics.geometry import boxes_overlap
from bevkit.records import SimState

os.environ.setdefault("LIBSUMO_AS_TRACI", "quiet")  # silence libsumo's pyarrow banner
import libsumo  # noqa: E402

YIELD_SLICE = 1.0  # [m] path sampling step, and the length of the front slice swept along it
YIELD_MARGIN = 0.2  # [m] lateral slack each side of a vehicle's swept front slice
YIELD_HEADWAY = 1.0  # [s] look-ahead beyond the braking distance, at the current speed
YIELD_EXTRA = 5.0  # [m] look-ahead beyond that (and the minimum gap)
YIELD_PREFILTER_DECEL = 3.0  # [m/s^2] the lowest decel of the background types (bicycles), for the coarse reach


class EgoYielding:
    """One episode's yielding to the external ego `ego` (its SUMO vehicle id): the speed caps
    in force and what is cached about vehicles and lanes (the network does not change within
    an episode). Make a new one per episode."""

    def __init__(self, ego: str):
        self.ego = ego
        self._yield_static: dict[str, tuple[float, float]] = {}  # vehicle -> (minGap, decel)
        self._yielding: set[str] = set()  # background vehicles whose speed brake_for caps
        self._lane_paths: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}
        self._through_lanes: dict[str, list[str]] = {}

    def brake_for(self, st: SimState, x: float, y: float, yaw: float, speed: float) -> None:
        """Cap the speed of the vehicles in `st` (the state before this step) whose path runs
        into the ego's new box (centre x, y [m], yaw [rad]) moving at `speed` [m/s], and lift
        the caps of those whose path is clear again (see the module docstring)."""
        hazards: dict[str, float] = {}
        if len(st.actors):
            a = st.actors
            c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
            fx, fy = a[:, 0] + 0.5 * a[:, 3] * c, a[:, 1] + 0.5 * a[:, 3] * s  # front bumpers
            dx, dy = x - fx, y - fy
            v = a[:, 5]
            # coarse reach (the largest decel-based one of any type), refined per vehicle below
            reach = v * v / (2.0 * YIELD_PREFILTER_DECEL) + v * YIELD_HEADWAY + YIELD_EXTRA + 3.0  # [m]
            half = 0.5 * math.hypot(st.ego.length, st.ego.width)
            near = (dx * c + dy * s > -half) & (dx * dx + dy * dy < (reach + half) ** 2)
            ego_box = np.array([x, y, yaw, st.ego.length, st.ego.width])
            for i in np.flatnonzero(near).tolist():
                vid = st.actor_ids[i]
                try:
                    safe = self._yield_speed(vid, ego_box, speed, float(a[i, 4]), float(v[i]))
                except libsumo.TraCIException:
                    continue  # removed since the state was read (_clear_jams)
                if safe is not None:
                    hazards[vid] = safe
        for vid in self._yielding - hazards.keys():
            try:
                libsumo.vehicle.setSpeed(vid, -1.0)  # back to its own driving
            except libsumo.TraCIException:
                pass  # gone meanwhile
        for vid, safe in hazards.items():
            libsumo.vehicle.setSpeed(vid, safe)
        self._yielding = set(hazards)

    def _yield_speed(self, vid: str, ego_box: np.ndarray, ego_speed: float, width: float,
                     speed: float) -> float | None:
        """The speed cap for background vehicle `vid` if its path runs into the ego's box
        (None: it does not, within its look-ahead, or SUMO already has the ego as its leader,
        or the cap would not bind)."""
        v = libsumo.vehicle
        params = self._yield_static.get(vid)
        if params is None:
            params = self._yield_static[vid] = (v.getMinGap(vid), v.getDecel(vid))
        min_gap, decel = params
        ahead = speed * speed / (2.0 * decel) + speed * YIELD_HEADWAY + min_gap + YIELD_EXTRA  # [m]
        path = self._path_ahead(vid, ahead)
        if path is None:
            return None
        pts, s, heading = path
        # the vehicle's front slice, swept along its path: (x, y, yaw, length, width) per point
        c, sn = np.cos(heading), np.sin(heading)
        slices = np.stack([pts[:, 0] - 0.5 * YIELD_SLICE * c, pts[:, 1] - 0.5 * YIELD_SLICE * sn, heading,
                           np.full(len(s), YIELD_SLICE), np.full(len(s), width + 2 * YIELD_MARGIN)], axis=-1)
        hit = np.flatnonzero(boxes_overlap(ego_box, slices))
        if not len(hit):
            return None
        k = int(hit[0])
        leader = v.getLeader(vid, float(s[-1]))
        if leader and leader[0] == self.ego:
            return None  # SUMO sees it: its own car following applies
        along = max(ego_speed * math.cos(float(ego_box[2]) - float(heading[k])), 0.0)  # [m/s] ego's speed on the path
        safe = v.getFollowSpeed(vid, speed, max(float(s[k]) - min_gap, 0.0), along, EGO_VTYPE["decel"], "")
        if safe >= v.getAllowedSpeed(vid):
            return None
        return max(float(safe), 0.0)

    def _path_ahead(self, vid: str, length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Points along `vid`'s lanes from its front bumper on, YIELD_SLICE apart, at least
        `length` metres (or up to where its known links end): (P, 2) points, (P,) distance
        along the path [m], (P,) heading [rad]. None when it is on no lane."""
        v = libsumo.vehicle
        lane = v.getLaneID(vid)
        if not lane:
            return None
        pts, s, lane_len = self._lane_path(lane)
        start = v.getLanePosition(vid) * (s[-1] / lane_len if lane_len > 0 else 1.0)  # lane -> shape length
        keep = s >= start
        chunks = [np.interp([start], s, pts[:, 0]), np.interp([start], s, pts[:, 1])]
        xs, ys = [chunks[0], pts[keep, 0]], [chunks[1], pts[keep, 1]]
        covered = s[-1] - start
        # on through the junction when on an internal lane (SUMO's next links start after it)
        follow = itertools.chain([self._through(lane)] if lane.startswith(":") else [],
                                 ([link[4], *self._through(link[4])] if link[4] else [link[0]]
                                  for link in v.getNextLinks(vid)))  # lazily: asked only if needed
        for lanes in follow:
            if covered >= length:
                break
            for nxt in lanes:
                p, q, _ = self._lane_path(nxt)
                xs.append(p[:, 0])
                ys.append(p[:, 1])
                covered += q[-1]
        pts = np.stack([np.concatenate(xs), np.concatenate(ys)], axis=-1)
        step = np.hypot(*np.diff(pts, axis=0).T)
        keep = np.concatenate([[True], step > 1e-6])  # joints between lanes repeat a point
        pts = pts[keep]
        s = np.concatenate([[0.0], np.cumsum(step[keep[1:]])])
        if len(pts) < 2:
            return None
        d = np.diff(pts, axis=0)
        heading = np.arctan2(d[:, 1], d[:, 0])
        heading = np.append(heading, heading[-1])
        within = s <= length
        return pts[within], s[within], heading[within]

    def _lane_path(self, lane: str) -> tuple[np.ndarray, np.ndarray, float]:
        """A lane's centreline resampled YIELD_SLICE apart, its arc lengths and SUMO's lane
        length (cached: the network does not change within an episode)."""
        got = self._lane_paths.get(lane)
        if got is None:
            pts = resample_polyline(np.asarray(libsumo.lane.getShape(lane), dtype=np.float64), YIELD_SLICE)
            s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
            got = self._lane_paths[lane] = (pts, s, libsumo.lane.getLength(lane))
        return got

    def _through(self, lane: str) -> list[str]:
        """The lanes after internal lane `lane` through its junction (further internal lanes
        where the junction has internal stops), up to and including the next normal lane."""
        chain = self._through_lanes.get(lane)
        if chain is None:
            chain, cur = [], lane
            while cur.startswith(":") and len(chain) < 4:
                links = libsumo.lane.getLinks(cur)
                if not links:
                    break
                cur = links[0][4] or links[0][0]  # the next internal lane, else the lane after the junction
                chain.append(cur)
            self._through_lanes[lane] = chain
        return chain
