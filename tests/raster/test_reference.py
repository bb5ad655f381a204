"""The rasteriser's output equals, bit for bit, that of a straightforward implementation kept
here: one 2-channel warp per crop, every shape drawn every frame, whole-frame searches for
the components to grow, rng.choice for new colours, the unpacked BEV of a whole episode.
Compared on real episodes of the three SUMO towns and on generated frames."""
import numpy as np
import pytest

from bevkit.backends.base import LaneGeometry, MapGeometry
from bevkit.raster.bev import (_SHIFT, LIGHT_CHANNEL, MARKINGS, PEDESTRIANS, ROAD, ROUTE, VEHICLES, BEVConfig,
                               FrameObjects, MapRaster, _fixed, apply, world_to_pixel_matrix)
from bevkit.raster.instances import MIN_AREA, MIN_BOX, PALETTE, ColourTracker, components, enlarge_components
from bevkit.raster.render import (EpisodeRasterizer, FrameRasterizer, RasterConfig, _by_frame, colour_seed,
                                  episode_tables, map_raster_for, route_window)

cv2 = pytest.importorskip("cv2")
_KERNEL = np.ones((3, 3), np.uint8)


# ---- the reference ------------------------------------------------------------------------
def ref_crop(mr: MapRaster, m_world: np.ndarray) -> np.ndarray:
    k, n = mr.cfg.pixels_per_metre, mr.cfg.size
    inv = cv2.invertAffineTransform(m_world)
    corners = apply(inv, np.array([[0, 0], [n, 0], [0, n], [n, n]], dtype=np.float64))
    u = (corners[:, 0] - mr.x0) * k
    v = mr.height - (corners[:, 1] - mr.y0) * k
    h_img, w_img = mr.layers.shape[:2]
    u0, u1 = int(max(np.floor(u.min()) - 2, 0)), int(min(np.ceil(u.max()) + 2, w_img))
    v0, v1 = int(max(np.floor(v.min()) - 2, 0)), int(min(np.ceil(v.max()) + 2, h_img))
    if u1 <= u0 or v1 <= v0:
        return np.zeros((n, n, 2), np.uint8)
    to_world = np.array([[1 / k, 0, mr.x0 + u0 / k], [0, -1 / k, mr.y0 + (mr.height - v0) / k]])
    m = m_world[:, :2] @ to_world[:, :2]
    t = m_world[:, :2] @ to_world[:, 2] + m_world[:, 2]
    full = np.concatenate([m, t[:, None]], axis=1)
    return cv2.warpAffine(mr.layers[v0:v1, u0:u1], full, (n, n), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def ref_box_corners(boxes: np.ndarray) -> np.ndarray:
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    lx = np.stack([hl, hl, -hl, -hl], axis=1)
    ly = np.stack([hw, -hw, -hw, hw], axis=1)
    return np.stack([boxes[:, :1] + lx * c[:, None] - ly * s[:, None],
                     boxes[:, 1:2] + lx * s[:, None] + ly * c[:, None]], axis=-1)


def ref_fill_boxes(img: np.ndarray, pixel_corners: np.ndarray, value: int = 1) -> None:
    for poly in _fixed(pixel_corners):
        cv2.fillConvexPoly(img, poly, value, lineType=cv2.LINE_8, shift=_SHIFT)


def ref_render_bev(cfg: BEVConfig, mr: MapRaster, obj: FrameObjects) -> np.ndarray:
    m = world_to_pixel_matrix(cfg, *obj.ego)
    bev = np.zeros((8, cfg.size, cfg.size), dtype=np.uint8)
    static = ref_crop(mr, m)
    bev[ROAD], bev[MARKINGS] = static[..., 0], static[..., 1]
    if len(obj.route) >= 2:
        thick = max(int(round(cfg.route_width * cfg.pixels_per_metre)), 1)
        cv2.polylines(bev[ROUTE], [_fixed(apply(m, obj.route))], False, 1, thick, lineType=cv2.LINE_8, shift=_SHIFT)
    if len(obj.boxes):
        corners = apply(m, ref_box_corners(obj.boxes))
        ref_fill_boxes(bev[VEHICLES], corners[~obj.is_pedestrian])
        ref_fill_boxes(bev[PEDESTRIANS], corners[obj.is_pedestrian])
    if obj.stop_lines:
        thick = max(int(round(cfg.stop_line_width * cfg.pixels_per_metre)), 1)
        ends = _fixed(apply(m, np.array([sl[:4] for sl in obj.stop_lines], dtype=np.float64).reshape(-1, 2, 2)))
        for (p, q), sl in zip(ends.tolist(), obj.stop_lines):
            ch = LIGHT_CHANNEL.get(sl[4])
            if ch is not None:
                cv2.line(bev[ch], p, q, 1, thick, lineType=cv2.LINE_8, shift=_SHIFT)
    return bev


def ref_enlarge(labels: np.ndarray, count: int, min_area: int = MIN_AREA, max_iterations: int = 40) -> np.ndarray:
    area = np.bincount(labels.ravel(), minlength=count + 1)
    small = [i for i in range(1, count + 1) if area[i] <= min_area]
    if not small:
        return labels
    out = labels.copy()
    h, w = labels.shape
    pad = max_iterations + 2
    for i in small:
        ys, xs = np.nonzero(labels == i)
        if not len(ys):
            continue
        y0, y1 = max(ys.min() - pad, 0), min(ys.max() + 1 + pad, h)
        x0, x1 = max(xs.min() - pad, 0), min(xs.max() + 1 + pad, w)
        region = out[y0:y1, x0:x1]
        free = ((region == 0) | (region == i)).astype(np.uint8)
        mask = (labels[y0:y1, x0:x1] == i).astype(np.uint8)
        size = int(area[i])
        for _ in range(max_iterations):
            grown = cv2.dilate(mask, _KERNEL) & free
            new = int(cv2.countNonZero(grown))
            if new == size:
                break
            mask, size = grown, new
            if size > min_area:
                break
        region[mask.astype(bool)] = i
    return out


class RefTracker:
    def __init__(self, seed: int, centre=None):
        self.rng = np.random.default_rng([seed, 2654435761])
        self.centre = centre
        self.prev_labels = None
        self.prev_colours = np.zeros(1, np.uint8)

    def assign(self, labels: np.ndarray, count: int) -> np.ndarray:
        colours = np.zeros(count + 1, np.uint8)
        if count == 0:
            self.prev_labels, self.prev_colours = labels, colours
            return colours
        fg = labels > 0
        cur = labels[fg].astype(np.int64)
        area = np.bincount(cur, minlength=count + 1)
        kept = np.zeros(count + 1, np.uint8)
        if self.prev_labels is not None:
            kp = len(self.prev_colours)
            joint = np.bincount(cur * kp + self.prev_labels[fg].astype(np.int64),
                                minlength=(count + 1) * kp).reshape(count + 1, kp)
            joint[:, 0] = 0
            best = joint.argmax(axis=1)
            covers = (best > 0) & (joint[np.arange(count + 1), best] * 2 > area)
            kept = np.where(covers, self.prev_colours[best], 0).astype(np.uint8)
        distinct = np.arange(1, count + 1)
        if count > len(PALETTE) and self.centre is not None:
            rows, cols = np.nonzero(fg)
            n = np.maximum(area, 1)
            dy = np.bincount(cur, rows, minlength=count + 1) / n - self.centre[1]
            dx = np.bincount(cur, cols, minlength=count + 1) / n - self.centre[0]
            distinct = (1 + np.argsort(np.hypot(dx, dy)[1:], kind="stable"))[:len(PALETTE)]
        used: set[int] = set()
        for c in distinct:
            if kept[c] and int(kept[c]) not in used:
                colours[c] = kept[c]
                used.add(int(kept[c]))
        for c in distinct:
            if colours[c] == 0:
                free = [k for k in range(1, len(PALETTE) + 1) if k not in used]
                colours[c] = self.rng.choice(free) if free else self.rng.integers(1, len(PALETTE) + 1)
                used.add(int(colours[c]))
        self.prev_labels, self.prev_colours = labels, colours
        return colours


def ref_instances(cfg: RasterConfig, occupancy: np.ndarray, obj: FrameObjects) -> tuple[np.ndarray, int]:
    if cfg.enlarge and cfg.enlarge_method == "boxes":
        vehicles = obj.boxes[~obj.is_pedestrian]
        labels = np.zeros((cfg.bev.size, cfg.bev.size), np.uint16)
        if len(vehicles):
            grown = vehicles.copy()
            grown[:, 3] = np.maximum(grown[:, 3], MIN_BOX[0])
            grown[:, 4] = np.maximum(grown[:, 4], MIN_BOX[1])
            corners = apply(world_to_pixel_matrix(cfg.bev, *obj.ego), ref_box_corners(grown))
            for i, poly in enumerate(_fixed(corners), start=1):
                cv2.fillConvexPoly(labels, poly, min(i, 65535), lineType=cv2.LINE_8, shift=_SHIFT)
        present = np.unique(labels)
        present = present[present > 0]
        lut = np.zeros(len(vehicles) + 1, np.uint16)
        lut[present] = np.arange(1, len(present) + 1)
        return lut[labels], len(present)
    k, labels = components(occupancy)
    if cfg.enlarge and k:
        labels = ref_enlarge(labels, k, cfg.min_area)
    return labels, k


class RefFrames:
    def __init__(self, cfg: RasterConfig, mr: MapRaster, seed: int):
        self.cfg, self.mr = cfg, mr
        self.tracker = RefTracker(seed, centre=cfg.bev.centre if cfg.crowded_colours == "nearest" else None)

    def render(self, obj: FrameObjects) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        bev = ref_render_bev(self.cfg.bev, self.mr, obj)
        savi, inst = np.zeros_like(bev[0]), np.zeros_like(bev[0])
        labels, k = ref_instances(self.cfg, bev[VEHICLES], obj)
        if k == 0:
            self.tracker.assign(labels, 0)
            return bev, savi, inst
        labels8 = labels.astype(np.uint8) if k < 256 else np.minimum(labels, 255).astype(np.uint8)
        colours = self.tracker.assign(labels8, min(k, 255))
        lut = np.zeros(256, np.uint8)
        lut[:len(colours)] = colours
        savi[:] = lut[labels8]
        inst[:] = labels8
        if not colours[1:].all():
            inst[savi == 0] = 0
        return bev, savi, inst


def ref_episode(cfg: RasterConfig, mr: MapRaster, frames, actors, lights, route, seed: int):
    count = frames.num_rows
    pose = np.column_stack([np.asarray(frames[c]) for c in ("ego_x", "ego_y", "ego_yaw")]).tolist()
    progress = np.asarray(frames["progress"]).tolist()
    a_bounds, boxes_all, ped_all = _by_frame(actors, count)
    l_bounds = np.searchsorted(np.asarray(lights["frame"]) if lights.num_rows else np.zeros(0), np.arange(count + 1))
    l_rows = list(zip(*(lights[c].to_pylist() for c in ("x1", "y1", "x2", "y2", "state")))) if lights.num_rows else []
    r_xy = np.column_stack([np.asarray(route["x"]), np.asarray(route["y"])])
    frame = RefFrames(cfg, mr, seed)
    out = []
    for i in range(count):
        lo, hi = a_bounds[i], a_bounds[i + 1]
        obj = FrameObjects(ego=tuple(pose[i]), boxes=boxes_all[lo:hi], is_pedestrian=ped_all[lo:hi],
                           route=route_window(r_xy, np.asarray(route["s"]), progress[i], cfg.bev.reach),
                           stop_lines=l_rows[l_bounds[i]:l_bounds[i + 1]])
        out.append(frame.render(obj))
    return [np.stack(a) if out else np.zeros((0,)) for a in zip(*out)]


# ---- real episodes ------------------------------------------------------------------------
CONFIGS = {"plain": RasterConfig(enlarge=False), "enlarged": RasterConfig(enlarge=True),
           "boxes": RasterConfig(enlarge=True, enlarge_method="boxes"),
           "nearest, 400 px": RasterConfig(enlarge=True, crowded_colours="nearest", min_area=400)}


@pytest.fixture(scope="module")
def three_towns(tmp_path_factory):
    """One short episode in each SUMO town, dense traffic."""
    from bevkit.stages.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("towns") / "ds"
    summary = collect(root, CollectConfig(towns=("grid", "spider", "random"), routes=1, route_length=200.0,
                                          density=20.0), progress=False)
    assert summary.counts["kept"] == 3, summary.lines
    return root


@pytest.mark.parametrize("name", CONFIGS)
def test_episodes_of_every_town_rasterise_bit_for_bit_as_the_reference(three_towns, name):
    from bevkit.stores.dataset import Dataset

    cfg = CONFIGS[name]
    towns, still = set(), 0
    for ep in Dataset(three_towns).kept_episodes():
        tables, town = episode_tables(three_towns, ep)
        mr = map_raster_for(three_towns, town, cfg)
        got = EpisodeRasterizer(cfg, mr).run(*tables, episode_seed=colour_seed(cfg, ep))
        want = ref_episode(cfg, mr, *tables, seed=colour_seed(cfg, ep))
        for a, b, what in zip((got.bev, got.savi, got.instances), want, ("bev", "savi", "instances")):
            assert a.shape == b.shape and np.array_equal(a, b), (ep, what)
        assert np.array_equal(got.packed, np.packbits(want[0].reshape(len(want[0]), 8, -1), axis=-1))
        assert got.savi.any()  # there was traffic to colour
        pose = np.column_stack([np.asarray(tables[0][c]) for c in ("ego_x", "ego_y", "ego_yaw")])
        still += int((pose[1:] == pose[:-1]).all(axis=1).sum())
        towns.add(town)
    assert towns == {"grid", "spider", "random"}
    assert still > 0  # frames where the ego stands still: the layers kept from the frame before


# ---- generated frames ---------------------------------------------------------------------
def random_map(rng: np.random.Generator) -> MapGeometry:
    lanes = []
    for i in range(12):
        start = rng.uniform(-80, 80, 2)
        steps = np.cumsum(rng.normal(0, 6, (int(rng.integers(2, 8)), 2)) + rng.normal(0, 8, 2), axis=0)
        lanes.append(LaneGeometry(f"l{i}", f"e{i // 2}", bool(rng.random() < 0.3), float(rng.uniform(2.5, 4)),
                                  np.vstack([start, start + steps])))
    return MapGeometry("generated", lanes, [])


def random_frames(rng: np.random.Generator, count: int) -> list[FrameObjects]:
    """A drive over the generated map: moves and stops of the ego, actors that move, stop or
    vanish (bicycles, cars, pedestrians, up to 30 in view), stop lines of every state."""
    frames, ego, route = [], np.array([0.0, 0.0, 0.0]), np.zeros((0, 2))
    actors = np.column_stack([rng.uniform(-40, 40, (30, 2)), rng.uniform(-np.pi, np.pi, 30),
                              rng.choice([0.4, 1.7, 4.6, 12.0], 30), rng.choice([0.4, 0.65, 1.9, 2.5], 30)])
    peds = rng.random(30) < 0.15
    lights = [(float(x), float(y), float(x) + 3, float(y) + 0.5) for x, y in rng.uniform(-30, 30, (8, 2))]
    for t in range(count):
        if rng.random() < 0.6:  # the ego moves, its route window with it; otherwise both stand still
            ego = ego + [rng.normal(0, 2), rng.normal(0, 2), rng.normal(0, 0.2)]
            if t % 7 == 6:
                ego = np.array([rng.uniform(-200, 200), rng.uniform(-200, 200), rng.uniform(-4, 4)])  # off the map, maybe
            steps = rng.normal(0, 1, (int(rng.integers(0, 60)), 2)) + [1, 0]
            route = ego[:2] + np.cumsum(steps, axis=0).reshape(-1, 2)
        if rng.random() < 0.5:  # the actors move; otherwise they stand still as well
            actors[:, :3] += rng.normal(0, [0.8, 0.8, 0.05], (30, 3))
        n = int(rng.integers(0, 31))
        keep = np.sort(rng.choice(30, n, replace=False))
        boxes = actors[keep] + [ego[0], ego[1], 0, 0, 0]
        stops = [(x1 + ego[0], y1 + ego[1], x2 + ego[0], y2 + ego[1], str(rng.choice(["r", "y", "g", "o"])))
                 for x1, y1, x2, y2 in lights[:int(rng.integers(0, 9))]]
        frames.append(FrameObjects(ego=tuple(ego.tolist()), boxes=boxes, is_pedestrian=peds[keep],
                                   route=route, stop_lines=stops))
    return frames


@pytest.mark.parametrize("name", CONFIGS)
@pytest.mark.parametrize("seed", [0, 1])
def test_generated_frames_render_bit_for_bit_as_the_reference(name, seed):
    rng = np.random.default_rng(seed)
    cfg = CONFIGS[name]
    mr = MapRaster(random_map(rng), cfg.bev)
    new, ref = FrameRasterizer(cfg, mr, seed), RefFrames(cfg, mr, seed)
    for i, obj in enumerate(random_frames(rng, 60)):
        for a, b, what in zip(new.render(obj), ref.render(obj), ("bev", "savi", "instances")):
            assert np.array_equal(a, b), (i, what)


def test_growth_on_generated_labels_equals_the_reference():
    rng = np.random.default_rng(5)
    for trial in range(200):
        h, w = rng.integers(20, 120, 2)
        occupancy = (rng.random((h, w)) < rng.uniform(0.002, 0.08)).astype(np.uint8)
        occupancy = cv2.dilate(occupancy, np.ones((int(rng.integers(1, 4)),) * 2, np.uint8))
        k, labels = components(occupancy)
        min_area, iterations = int(rng.integers(1, 400)), int(rng.integers(1, 45))
        assert np.array_equal(enlarge_components(labels, k, min_area, iterations),
                              ref_enlarge(labels, k, min_area, iterations)), trial


def test_colours_of_generated_label_sequences_equal_the_reference():
    rng = np.random.default_rng(7)
    for centre in (None, (48.0, 60.0)):
        new, ref = ColourTracker(3, centre), RefTracker(3, centre)
        for t in range(300):
            occupancy = (rng.random((64, 64)) < rng.uniform(0, 0.03)).astype(np.uint8)
            k, labels = components(cv2.dilate(occupancy, _KERNEL))
            labels8 = np.minimum(labels, 255).astype(np.uint8)
            assert np.array_equal(new.assign(labels8, min(k, 255)), ref.assign(labels8, min(k, 255))), (centre, t)
