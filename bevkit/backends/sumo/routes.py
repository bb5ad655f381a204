"""The planned route through a SUMO network: its polyline along the lanes it uses, the
signalised stop lines it crosses, and which lane each polyline point lies on.

The lanes matter for an externally driven ego: SUMO's `moveToXY` maps the ego to the lane
that scores best on distance (5 points per lane width at a 0.1 s step), heading (0.35) and a
placement hint (1 point for the lane named); inside a junction, where the internal lanes of
every direction overlap, or where an edge meets the junction, it otherwise picks a lane of
another direction, and SUMO then re-plans the ego's route from there. Over the six
`sumo-longest6` routes driven along the polyline without traffic, SUMO's route for the ego was
not the rest of the plan in 193 of the 13,939 steps with the ego on the polyline (166 on
longest-grid1), and in 5 of 13,957 with the hint and the re-routing onto the plan (`python
bench/ego_lanes.py`). A vehicle on the wrong lane is
seen by the wrong vehicles. `RouteLanes` names the route's own lane as the hint wherever the
ego is on the polyline, which breaks those near-ties without overriding a clear lane change.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from bevkit.backends.base import SimulationError, resample_polyline
from bevkit.records import Route, StopLine, distinct_points

# [m] farther than this from the polyline the ego gets no lane hint; a hint only breaks
# near-ties, so one given to an ego a lane beside the route does not pull it back
HINT_DISTANCE = 5.0
SEARCH_BACK, SEARCH_AHEAD = 10, 40  # [points, about 1 m apart] searched around the last match
NEAR_BACK, NEAR_AHEAD = 3, 6  # [points] of that window looked at first
CLEARANCE_MARGIN = 1e-6  # [m] far above the rounding of the distances compared
JUST_PASSED = 10.0  # [m] behind the centre a passed stop line is still scored (RouteLights.scored)


class RouteGeometry(NamedTuple):
    route: Route
    # signalised stop lines on the route: (arc length [m], tls, link, line across the whole
    # approach, its midpoint x, y [m])
    lights: list[tuple]
    start_lane: int  # the lane index the route starts on
    lanes: list[tuple[str, int]]  # per route point: (SUMO edge id, lane index) it lies on


@lru_cache(maxsize=8192)
def dense_lane(lane) -> tuple[np.ndarray, float]:
    """A sumolib lane's centre line resampled about 1 m apart (M, 2) [m], and its length along
    those points [m]: route planning builds dozens of candidate routes over the same lanes."""
    dense = resample_polyline(np.asarray(lane.getShape()), 1.0)
    dense.flags.writeable = False  # shared by every route through the lane
    return dense, float(np.sum(np.linalg.norm(np.diff(dense, axis=0), axis=1)))


def route_geometry(net, edge_ids: tuple[str, ...], end_margin: float) -> RouteGeometry:
    """The route along `edge_ids` of sumolib network `net`, through the junctions by the
    lanes `route_connections` picks, ending `end_margin` [m] before the last edge's end."""
    edges = [net.getEdge(i) for i in edge_ids]
    pts, left, right, junction, lanes = [], [], [], [], []
    lights: list[tuple] = []
    length = 0.0

    def add(lane, l_ext, r_ext, in_j):
        nonlocal length
        dense, inner = dense_lane(lane)
        if pts:
            length += float(np.linalg.norm(dense[0] - pts[-1][-1]))
        length += inner
        pts.append(dense)
        left.append(np.full(len(dense), l_ext))
        right.append(np.full(len(dense), r_ext))
        junction.append(np.full(len(dense), in_j))
        lanes.extend([(lane.getEdge().getID(), lane.getIndex())] * len(dense))

    conns = route_connections(edges)
    for k, edge in enumerate(edges):
        edge_lanes = edge.getLanes()
        conn = conns[k] if k < len(conns) else None
        idx = route_lane_index(conns, k)
        widths = [lane.getWidth() for lane in edge_lanes]
        r_ext = sum(widths[:idx]) + widths[idx] / 2
        l_ext = sum(widths[idx + 1:]) + widths[idx] / 2
        add(edge_lanes[idx], l_ext, r_ext, False)
        if conn and conn.getTLSID():
            line = approach_line(edge, f"{conn.getTLSID()}:{conn.getTLLinkIndex()}")
            lights.append((length, conn.getTLSID(), conn.getTLLinkIndex(), line,
                           (line.x1 + line.x2) / 2, (line.y1 + line.y2) / 2))
        if conn and conn.getViaLaneID():
            via = net.getLane(conn.getViaLaneID())
            add(via, via.getWidth() / 2, via.getWidth() / 2, True)
    points = np.concatenate(pts)
    keep = distinct_points(points)  # what Route would drop, dropped here too to keep `lanes` aligned
    lanes = [lane for lane, k in zip(lanes, keep) if k]
    route = Route(points[keep], np.concatenate(left)[keep], np.concatenate(right)[keep], np.concatenate(junction)[keep])
    n = int(np.count_nonzero(route.s <= route.length - end_margin))  # s grows: a prefix is kept
    route = Route(route.points[:n], route.left[:n], route.right[:n], route.in_junction[:n])
    return RouteGeometry(route, [x for x in lights if x[0] <= route.length], route_lane_index(conns, 0), lanes[:n])


class RouteLanes:
    """Which route lane a point (the ego's front bumper, where SUMO places a vehicle) lies on,
    tracked along the route as the ego drives: `hint(x, y)` -> (edge id, lane index) for
    `moveToXY`, or ("", -1) (no hint) when the point is off the polyline.

    `hint` runs every simulation step: plain Python floats, where numpy's per-call overhead
    would cost more than the arithmetic, and first over the few points around the last match
    only, when they alone can hold the window's nearest (`clearance`)."""

    def __init__(self, geometry: RouteGeometry):
        self.points = geometry.route.points  # (N, 2) [m]
        self.xy = [tuple(p) for p in self.points.tolist()]  # the same points as Python floats
        self.lanes = geometry.lanes
        self.off_junction = np.flatnonzero([not edge.startswith(":") for edge, _ in self.lanes])  # route point indices
        self.at = 0  # the index matched last
        self.clearance = clearance(self.points)

    def hint(self, x: float, y: float) -> tuple[str, int]:
        at, n = self.at, len(self.xy)
        k, d2 = self._nearest(x, y, max(at - NEAR_BACK, 0), min(at + NEAR_AHEAD, n))
        # any other window point j is at least |P_j - P_k| - d_k >= clearance - d_k from (x, y)
        if self.clearance[at][k - at + NEAR_BACK] <= 2.0 * math.sqrt(d2) + CLEARANCE_MARGIN:
            k, d2 = self._nearest(x, y, max(at - SEARCH_BACK, 0), min(at + SEARCH_AHEAD, n))
        if d2 > HINT_DISTANCE ** 2:  # lost (off the route, or far along it): search it all
            k, d2 = self._nearest(x, y, 0, len(self.xy))
            if d2 > HINT_DISTANCE ** 2:
                return "", -1
        self.at = k
        return self.lanes[k]

    def _nearest(self, x: float, y: float, lo: int, hi: int) -> tuple[int, float]:
        """The first of the points [lo, hi) nearest (x, y), and its squared distance [m^2]."""
        best, k = float("inf"), lo
        xy = self.xy
        for j in range(lo, hi):
            px, py = xy[j]
            dx, dy = px - x, py - y
            d2 = dx * dx + dy * dy
            if d2 < best:
                best, k = d2, j
        return k, best

    def nearest_off_junction(self, x: float, y: float, max_distance: float) -> int | None:
        """The index of the route point nearest (x, y) on one of the route's own edges (not on a
        lane inside a junction), or None if none is within `max_distance` [m]."""
        d2 = np.sum((self.points[self.off_junction] - (x, y)) ** 2, axis=1)
        if not len(d2) or d2.min() > max_distance ** 2:
            return None
        return int(self.off_junction[np.argmin(d2)])


def clearance(points: np.ndarray) -> list[list[float]]:
    """Per tracked index i and each point k of i's near points [i - NEAR_BACK, i + NEAR_AHEAD)
    (by offset k - i + NEAR_BACK): the distance [m] from point k to the nearest point of i's
    search window outside the near points (inf where there is none, or k is past the route's
    ends). A point (x, y) nearer k than half that has none of those nearer than k."""
    n = len(points)
    i = np.arange(n)[:, None]
    k = i + np.arange(-NEAR_BACK, NEAR_AHEAD)  # (N, near) near point indices
    j = i + np.arange(-SEARCH_BACK, SEARCH_AHEAD)  # (N, window) window point indices
    outside = (j >= 0) & (j < n) & ((j < i - NEAR_BACK) | (j >= i + NEAR_AHEAD))  # (N, window)
    pk, pj = points[np.clip(k, 0, n - 1)], points[np.clip(j, 0, n - 1)]  # (N, near, 2), (N, window, 2)
    d = np.sqrt(((pk[:, :, None, :] - pj[:, None, :, :]) ** 2).sum(axis=-1))  # (N, near, window)
    d = np.where(outside[:, None, :], d, np.inf).min(axis=-1)  # (N, near)
    return np.where((k >= 0) & (k < n), d, np.inf).tolist()


class RouteLights:
    """The light hazard's light: the next signalised stop line along the route, found by how
    far along the route the ego's centre is, tracked as it drives (`RouteLanes`).

    By the route, not by where the lines lie around the ego: a route that comes back through a
    junction passes stop lines of the same junction twice, and the line of the other pass can
    lie ahead of the ego and near it (sumo closed-loop behaviour 5: the hazard showed that
    line's light, and every learned policy drove through the red of the one it was at).

    The centre, not the bumper, decides which light is the next: the scorer's red light is
    the centre crossing the line, and a learner that stops with its bumper just past the line
    would otherwise see the light vanish and drive through the red (sumo behaviour 4)."""

    def __init__(self, geometry: RouteGeometry):
        self.track = RouteLanes(geometry)
        self.xy, self.s = self.track.xy, geometry.route.s.tolist()  # N points (x, y), (N,) [m]
        self.light_s = [light[0] for light in geometry.lights]  # [m] along the route, in order
        self._foot: tuple[float, float, int, float] | None = None  # (x, y, tracked index, progress)

    def progress(self, x: float, y: float) -> float:
        """[m] along the route of the ego's centre: its foot on the polyline near the point
        tracked last."""
        self.track.hint(x, y)
        return self.foot(x, y)

    def foot(self, x: float, y: float) -> float:
        """[m] along the route of the foot of (x, y) on the two segments around the point the
        tracker holds (`progress` without moving the tracker). The last answer is kept: the
        scorer's lights and the light hazard ask it at the same point within a step."""
        k = self.track.at
        last = self._foot
        if last is not None and last[0] == x and last[1] == y and last[2] == k:
            return last[3]
        xy, s = self.xy, self.s
        best_d, best_s = math.inf, s[k]
        for a in (k - 1, k):
            if 0 <= a < len(xy) - 1:
                (ax, ay), (bx, by) = xy[a], xy[a + 1]
                ex, ey = bx - ax, by - ay
                t = min(max(((x - ax) * ex + (y - ay) * ey) / max(ex * ex + ey * ey, 1e-12), 0.0), 1.0)
                # np.hypot, not math.hypot: the two round differently in the last bit, and
                # the comparison picks between two segments that meet at a point
                d = float(np.hypot(ax + t * ex - x, ay + t * ey - y))
                if d < best_d:
                    best_d, best_s = d, s[a] + t * (s[a + 1] - s[a])
        self._foot = (x, y, k, best_s)
        return best_s

    def scored(self, x: float, y: float) -> list[int]:
        """The lights whose line the ego at (x, y) [m] may be crossing, for the scorer: the
        next along the route, and the one before it if the centre passed it within the last
        `JUST_PASSED` [m] (a step moves the ego past a line before the scorer sees it)."""
        return self.scored_at(self.progress(x, y))

    def scored_at(self, s: float) -> list[int]:
        """`scored` for the ego `s` [m] along the route."""
        i = bisect_right(self.light_s, s)  # the first light beyond s
        return [j for j in (i - 1, i) if 0 <= j < len(self.light_s) and (j == i or s - self.light_s[j] <= JUST_PASSED)]

    def next(self, x: float, y: float, length: float, distance: float) -> int | None:
        """The index (into the route's lights) of the first stop line beyond the centre at
        (x, y) [m], if it is within `distance` [m] of the front bumper (`length` [m])."""
        s = self.progress(x, y)
        i = bisect_right(self.light_s, s)
        if i < len(self.light_s):
            return i if self.light_s[i] - s - length / 2 <= distance else None
        return None


def route_connections(edges: list) -> list:
    """The connection the route leaves each edge by (one fewer than the edges), chosen so the
    route changes lane as seldom as possible, and then keeps as far right as it can.

    The SUMO expert changes lanes only where its route needs it (see `EXPERT_LANE_CHANGE_MODE`),
    so with these connections it drives along the polyline the policies are given: lane
    changes for speed, which no route input could explain, would teach a policy that a lane
    beside the route is as good as the route's own.
    """
    options = []
    for a, b in zip(edges, edges[1:]):
        found = a.getOutgoing().get(b, [])
        if not found:
            raise SimulationError(f"route edges {a.getID()} -> {b.getID()} are not connected")
        options.append(found)
    if not options:
        return []
    # best[k][j]: (lane changes, lanes right of the rightmost) of the cheapest way to leave
    # edge k by options[k][j]; back[k][j]: the previous edge's connection on that way
    best = [[(0, c.getFromLane().getIndex() + c.getToLane().getIndex()) for c in options[0]]]
    back: list[list[int]] = [[]]
    for k in range(1, len(options)):
        row, links = [], []
        for c in options[k]:
            cost = [(best[k - 1][i][0] + abs(p.getToLane().getIndex() - c.getFromLane().getIndex()),
                     best[k - 1][i][1] + c.getFromLane().getIndex() + c.getToLane().getIndex(), i)
                    for i, p in enumerate(options[k - 1])]
            changes, right, i = min(cost)
            row.append((changes, right))
            links.append(i)
        best.append(row)
        back.append(links)
    j = min(range(len(best[-1])), key=lambda i: best[-1][i])
    chosen = [j]
    for k in range(len(options) - 1, 0, -1):
        j = back[k][j]
        chosen.append(j)
    return [options[k][j] for k, j in enumerate(reversed(chosen))]


def route_lane_index(conns: list, k: int) -> int:
    """The lane of route edge k the polyline runs along: the one its connection leaves from;
    on the last edge, the one the route enters it by."""
    if k < len(conns):
        return conns[k].getFromLane().getIndex()
    return conns[-1].getToLane().getIndex() if conns else 0


def approach_line(edge, line_id: str) -> StopLine:
    """A stop line across all lanes of `edge` at its end."""
    lanes = edge.getLanes()
    ends = []
    for lane in (lanes[0], lanes[-1]):
        shape = np.asarray(lane.getShape())
        d = (shape[-1] - shape[-2]) / max(np.linalg.norm(shape[-1] - shape[-2]), 1e-9)
        n = np.array([-d[1], d[0]]) * lane.getWidth() / 2  # to the lane's left
        ends.append((shape[-1] - n) if lane is lanes[0] else (shape[-1] + n))
    (x1, y1), (x2, y2) = ends
    return StopLine(line_id, float(x1), float(y1), float(x2), float(y2), state="g")


