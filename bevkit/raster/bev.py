"""The BEV: 8 binary channels, 192 x 192 px at 5 px/m, ego heading up.

Pixel convention: row 0 is the far front, column 0 the far left. The ego's box centre sits
at pixel centre (row, col) = (H - 40, W / 2) (Roach: 40 px above the bottom edge), so the view
reaches 30.4 m ahead, 8 m behind and 19.2 m to either side. Drawing uses pixel-centre
coordinates with 2 bits of sub-pixel precision.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from bevkit.backends.base import MapGeometry

CHANNELS: tuple[str, ...] = ("road", "lane_markings", "route", "vehicles", "pedestrians",
                             "light_green", "light_yellow", "light_red")
ROAD, MARKINGS, ROUTE, VEHICLES, PEDESTRIANS, GREEN, YELLOW, RED = range(8)
LIGHT_CHANNEL = {"g": GREEN, "y": YELLOW, "r": RED}
_SHIFT = 2  # sub-pixel bits for cv2 drawing
_ONE = 1 << _SHIFT


@dataclass(frozen=True)
class BEVConfig:
    size: int = 192  # [px] square
    pixels_per_metre: float = 5.0  # [px/m]
    ego_from_bottom: int = 40  # [px]
    route_width: float = 3.0  # [m] drawn width of the route line
    stop_line_width: float = 1.2  # [m]
    marking_width: int = 1  # [px]

    def __post_init__(self) -> None:
        if self.size < 16 or self.pixels_per_metre <= 0 or not 0 <= self.ego_from_bottom < self.size:
            raise ValueError(f"bad BEV geometry: {self}")

    @property
    def centre(self) -> tuple[float, float]:
        """(col, row) of the ego's box centre, pixel-centre coordinates."""
        return self.size / 2.0, float(self.size - self.ego_from_bottom)

    @property
    def view(self) -> tuple[float, float, float]:
        """[m] how far the BEV shows ahead of the ego's centre, behind it and to either side."""
        k = self.pixels_per_metre
        return (self.size - self.ego_from_bottom) / k, self.ego_from_bottom / k, self.size / 2 / k

    @property
    def reach(self) -> float:
        """[m] distance from the ego to the farthest BEV corner: what must be drawn."""
        cx, cy = self.centre
        return float(np.hypot(max(cx, self.size - cx), max(cy, self.size - cy))) / self.pixels_per_metre

    def to_dict(self) -> dict:
        return asdict(self)


def pack_bev(bev: np.ndarray) -> np.ndarray:
    """(..., 8, H, W) uint8 0/1 -> (..., 8, ceil(H*W/8)) bit-packed per channel."""
    return np.packbits(bev.reshape(*bev.shape[:-2], -1), axis=-1)


def unpack_bev(packed: np.ndarray, height: int, width: int) -> np.ndarray:
    """(..., 8, ceil(H*W/8)) packed -> (..., 8, H, W) uint8 0/1."""
    return np.unpackbits(packed, axis=-1, count=height * width).reshape(*packed.shape[:-1], height, width)


def world_to_pixel_matrix(cfg: BEVConfig, ego_x: float, ego_y: float, ego_yaw: float) -> np.ndarray:
    """2 x 3 affine map: world (x, y) [m] -> BEV pixel (col, row) for this ego pose."""
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    k = cfg.pixels_per_metre
    cx, cy = cfg.centre
    # ego frame: xe = c dx + s dy (forward), ye = -s dx + c dy (left); col = cx - k ye, row = cy - k xe
    return np.array([[k * s, -k * c, cx - k * (s * ego_x - c * ego_y)],
                     [-k * c, -k * s, cy + k * (c * ego_x + s * ego_y)]])


def apply(m: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Affine map (2, 3) applied to points (..., 2)."""
    return xy @ m[:, :2].T + m[:, 2]


def _fixed(px: np.ndarray) -> np.ndarray:
    return np.round(px * _ONE).astype(np.int32)


_SIGNS_L = np.array([1.0, 1.0, -1.0, -1.0])  # the corners' offsets along the box, in half lengths
_SIGNS_W = np.array([1.0, -1.0, -1.0, 1.0])  # and across it, in half widths


def box_corners_xy(boxes: np.ndarray) -> np.ndarray:
    """Boxes (N, >=5) x, y, yaw, length, width -> corners (N, 4, 2)."""
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    lx = boxes[:, 3:4] / 2 * _SIGNS_L  # (N, 4) [m] along the box
    ly = boxes[:, 4:5] / 2 * _SIGNS_W  # across it
    corners = np.empty((len(boxes), 4, 2))
    corners[..., 0] = boxes[:, :1] + lx * c[:, None] - ly * s[:, None]
    corners[..., 1] = boxes[:, 1:2] + lx * s[:, None] + ly * c[:, None]
    return corners


def fill_polys(img: np.ndarray, polys: np.ndarray, value: int = 1) -> None:
    """One fillConvexPoly per fixed-point polygon of `polys` (N, P, 2) (one call with many
    would fill even-odd, leaving holes)."""
    for poly in polys:
        cv2.fillConvexPoly(img, poly, value, lineType=cv2.LINE_8, shift=_SHIFT)


class MapRaster:
    """The static layers of one town (road, lane markings) drawn once at BEV resolution in
    world coordinates; each frame crops and rotates them with one warpAffine."""

    def __init__(self, geometry: MapGeometry, cfg: BEVConfig, margin: float = 50.0):
        self.cfg = cfg
        k = cfg.pixels_per_metre
        pts = np.concatenate([lane.shape for lane in geometry.lanes]) if geometry.lanes else np.zeros((1, 2))
        self.x0, self.y0 = pts.min(axis=0) - margin  # [m] world coordinates of the image's left / bottom
        x1, y1 = pts.max(axis=0) + margin
        w, h = int(np.ceil((x1 - self.x0) * k)), int(np.ceil((y1 - self.y0) * k))
        self.height = h
        layers = np.zeros((h, w, 2), dtype=np.uint8)
        road, marks = np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8)
        for lane in geometry.lanes:
            left, right = _lane_borders(lane.shape, lane.width)
            poly = _fixed(self._to_img(np.concatenate([left, right[::-1]])))
            cv2.fillPoly(road, [poly], 1, lineType=cv2.LINE_8, shift=_SHIFT)
            if not lane.in_junction:
                for border in (left, right):
                    cv2.polylines(marks, [_fixed(self._to_img(border))], False, 1, cfg.marking_width,
                                  lineType=cv2.LINE_8, shift=_SHIFT)
        layers[..., 0], layers[..., 1] = road, marks & road
        self.layers = layers  # (H, W, 2) road, markings
        self._both = (road | (layers[..., 1] << 1)).view(np.int8)  # (H, W) road + 2 markings
        n = cfg.size
        self._view_corners = np.array([[0, 0], [n, 0], [0, n], [n, n]], dtype=np.float64)  # (col, row) [px]
        self._origin = float(self.x0), float(self.y0), h, w  # [m], [m], [px], [px]

    def _to_img(self, xy: np.ndarray) -> np.ndarray:
        k = self.cfg.pixels_per_metre
        return np.stack([(xy[:, 0] - self.x0) * k, self.height - (xy[:, 1] - self.y0) * k], axis=1)

    def crop_into(self, m_world: np.ndarray, road: np.ndarray, markings: np.ndarray) -> None:
        """Road and markings (size, size) uint8 of the BEV whose world->pixel map is m_world,
        written into `road` and `markings`.

        Only the window of the town image around the view is handed to warpAffine: faster,
        and OpenCV cannot remap from images wider than 32767 px (a long highway is)."""
        both = self._crop_both(m_world).view(np.uint8)
        np.bitwise_and(both, 1, out=road)
        np.right_shift(both, 1, out=markings)

    def _crop_both(self, m_world: np.ndarray) -> np.ndarray:
        """(size, size) int8 road + 2 markings."""
        k, n = self.cfg.pixels_per_metre, self.cfg.size
        # the view's corners back in town-image pixels -> a bounding window
        inv = cv2.invertAffineTransform(m_world)
        xs, ys = apply(inv, self._view_corners).T.tolist()  # [m]
        # u = (x - x0) k rises with x, v = height - (y - y0) k falls with y: the extreme corners
        # bound the window
        x0, y0, h_img, w_img = self._origin
        u0, u1 = max(math.floor((min(xs) - x0) * k) - 2, 0), min(math.ceil((max(xs) - x0) * k) + 2, w_img)
        v0 = max(math.floor(h_img - (max(ys) - y0) * k) - 2, 0)
        v1 = min(math.ceil(h_img - (min(ys) - y0) * k) + 2, h_img)
        if u1 <= u0 or v1 <= v0:
            return np.zeros((n, n), np.int8)  # the view lies off the map
        # window pixel (a, b) -> world: x = x0 + (a + u0) / k, y = y0 + (height - b - v0) / k
        to_world = np.array([[1 / k, 0, self.x0 + u0 / k], [0, -1 / k, self.y0 + (self.height - v0) / k]])
        m = m_world[:, :2] @ to_world[:, :2]
        t = m_world[:, :2] @ to_world[:, 2] + m_world[:, 2]
        full = np.concatenate([m, t[:, None]], axis=1)
        # both layers in one byte, one warp: OpenCV samples signed 8-bit images with the
        # fixed-point coordinates of its 2-channel path, at less than half its cost (its
        # unsigned 1-channel path computes them in floating point and rounds otherwise)
        return cv2.warpAffine(self._both[v0:v1, u0:u1], full, (n, n), flags=cv2.INTER_NEAREST,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _lane_borders(shape: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right border polylines of a lane centreline (M, 2)."""
    shape = np.asarray(shape, dtype=np.float64)
    if len(shape) < 2:
        shape = np.vstack([shape, shape + 1e-3])
    d = np.gradient(shape, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) * (width / 2)
    return shape + n, shape - n


@dataclass
class FrameObjects:
    """What is drawn per frame, in world coordinates."""

    ego: tuple[float, float, float]  # x, y, yaw
    boxes: np.ndarray  # (N, 5) other actors: x, y, yaw, length, width
    is_pedestrian: np.ndarray  # (N,) bool
    route: np.ndarray  # (M, 2) route polyline near the ego
    stop_lines: list[tuple[float, float, float, float, str]]  # x1, y1, x2, y2, state


def draw_static(cfg: BEVConfig, map_raster: MapRaster, m: np.ndarray, route: np.ndarray, out: np.ndarray) -> None:
    """Road, markings and route (`route` (M, 2) world) through the world->pixel map `m` into
    channels 0..2 of `out` (>= 3, H, W) uint8, the route channel zeroed by the caller."""
    map_raster.crop_into(m, out[ROAD], out[MARKINGS])
    if len(route) >= 2:
        thick = max(int(round(cfg.route_width * cfg.pixels_per_metre)), 1)
        cv2.polylines(out[ROUTE], [_fixed(apply(m, route))], False, 1, thick, lineType=cv2.LINE_8, shift=_SHIFT)


def draw_actors(cfg: BEVConfig, m: np.ndarray, obj: FrameObjects, out: np.ndarray) -> None:
    """Vehicles, pedestrians and stop lines of `obj` through the world->pixel map `m` into
    `out` (8, H, W) uint8, those channels zeroed by the caller."""
    if len(obj.boxes):
        polys = _fixed(apply(m, box_corners_xy(obj.boxes)))  # (N, 4, 2)
        fill_polys(out[VEHICLES], polys[~obj.is_pedestrian])
        fill_polys(out[PEDESTRIANS], polys[obj.is_pedestrian])
    if obj.stop_lines:
        thick = max(int(round(cfg.stop_line_width * cfg.pixels_per_metre)), 1)
        ends = _fixed(apply(m, np.array([sl[:4] for sl in obj.stop_lines], dtype=np.float64).reshape(-1, 2, 2)))
        by_channel: dict[int, list[np.ndarray]] = {}
        for end, sl in zip(ends, obj.stop_lines):
            by_channel.setdefault(LIGHT_CHANNEL.get(sl[4], -1), []).append(end)
        by_channel.pop(-1, None)  # a state without a light channel is not drawn
        for ch, segments in by_channel.items():  # a 2-point polyline is drawn as cv2.line draws it
            cv2.polylines(out[ch], segments, False, 1, thick, lineType=cv2.LINE_8, shift=_SHIFT)


class StaticLayers:
    """The road, markings and route last drawn, kept for the next frame: while the ego stands
    still (about two frames in five of collected SUMO episodes: waiting at lights and in
    queues) they are copied, not drawn again. Keyed on the bytes of the world->pixel map and
    of the route."""

    def __init__(self, cfg: BEVConfig, map_raster: MapRaster):
        self.cfg, self.map_raster = cfg, map_raster
        self.layers = np.zeros((3, cfg.size, cfg.size), np.uint8)  # road, markings, route
        self._key: tuple | None = None

    def draw(self, m: np.ndarray, route: np.ndarray, out: np.ndarray) -> None:
        """As `draw_static`."""
        key = (m.tobytes(), route.shape, route.tobytes())
        if key != self._key:
            self.layers[ROUTE] = 0
            draw_static(self.cfg, self.map_raster, m, route, self.layers)
            self._key = key
        out[:ROUTE + 1] = self.layers


def render_bev(cfg: BEVConfig, map_raster: MapRaster, obj: FrameObjects, out: np.ndarray | None = None,
               static: StaticLayers | None = None) -> np.ndarray:
    """Draw the 8 channels into `out` (8, H, W) uint8 (zeroed by the caller) and return it;
    through `static` (of this `map_raster`) when given, to reuse the frame before's."""
    m = world_to_pixel_matrix(cfg, *obj.ego)
    bev = np.zeros((8, cfg.size, cfg.size), dtype=np.uint8) if out is None else out
    if static is None:
        draw_static(cfg, map_raster, m, obj.route, bev)
    else:
        static.draw(m, obj.route, bev)
    draw_actors(cfg, m, obj, bev)
    return bev
