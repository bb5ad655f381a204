"""What the backend reads off a town's SUMO network file, once per file: stop lines at its
traffic lights, the edges each vehicle class may drive, its lane length."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import sumolib

from bevkit.backends.sumo.traffic import VCLASS_TO_CLASS
from bevkit.records import StopLine


@lru_cache(maxsize=8)
def read_net(path: str) -> sumolib.net.Net:
    return sumolib.net.readNet(path, withInternal=True)


@lru_cache(maxsize=8)
def stop_lines(net_path: str) -> dict[tuple[str, int], StopLine]:
    """(tls, link index) -> the stop line at the end of the link's incoming lane."""
    net = read_net(net_path)
    out = {}
    for tl in net.getTrafficLights():
        for in_lane, _out_lane, link in tl.getConnections():
            shape = np.asarray(in_lane.getShape())
            end, before = shape[-1], shape[-2]
            d = (end - before) / max(np.linalg.norm(end - before), 1e-9)
            n = np.array([-d[1], d[0]]) * in_lane.getWidth() / 2
            out[(tl.getID(), link)] = StopLine(f"{tl.getID()}:{in_lane.getID()}", *(end + n), *(end - n), state="g")
    return out


def lines_by_tls(lines: dict[tuple[str, int], StopLine]) -> tuple[dict, dict]:
    """tls -> (centre x, y, [(link, line)]), and tls -> how far its lines reach from that centre
    [m], so that skipping a junction by its centre never skips one of its lines."""
    groups: dict[str, list] = {}
    for (tls, link), line in lines.items():
        groups.setdefault(tls, []).append((link, line))
    out, reach = {}, {}
    for tls, items in groups.items():
        xy = np.array([[l.x1, l.y1] for _, l in items])
        cx, cy = xy.mean(axis=0)
        spread = float(np.max(np.hypot(xy[:, 0] - cx, xy[:, 1] - cy)))
        out[tls] = (float(cx), float(cy), items)
        reach[tls] = spread
    return out, reach


@lru_cache(maxsize=8)
def edges_by_class(net_path: str) -> dict[str, list[str]]:
    net = read_net(net_path)
    edges = net.getEdges(withInternal=False)
    return {cls: sorted(e.getID() for e in edges if e.allows(vclass))
            for vclass, cls in VCLASS_TO_CLASS.items()}


@lru_cache(maxsize=8)
def lane_km(net_path: str) -> float:
    net = read_net(net_path)
    return sum(e.getLength() * e.getLaneNumber() for e in net.getEdges(withInternal=False)) / 1000.0
