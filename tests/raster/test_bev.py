"""BEV geometry, enlargement, colour consistency, store round trip."""
import numpy as np
import pytest

from bevkit.backends.base import LaneGeometry, MapGeometry
from bevkit.raster.bev import (GREEN, PEDESTRIANS, RED, ROAD, ROUTE, VEHICLES, BEVConfig, FrameObjects, MapRaster,
                               render_bev)
from bevkit.raster.instances import MIN_AREA, ColourTracker, components, enlarge_components

CFG = BEVConfig()
CX, CY = map(int, CFG.centre)  # (96, 152): the pixel holding the ego's box centre


def straight_map() -> MapGeometry:
    """One 3.2 m lane along the x axis from -100 to 100 m."""
    lane = LaneGeometry("l0", "e0", False, 3.2, np.array([[-100.0, 0.0], [100.0, 0.0]]))
    return MapGeometry("t", [lane], [])


def frame(ego=(0.0, 0.0, 0.0), boxes=(), peds=None, route=None, lights=()) -> FrameObjects:
    boxes = np.array(boxes, dtype=np.float64).reshape(-1, 5)
    return FrameObjects(ego=ego, boxes=boxes,
                        is_pedestrian=np.zeros(len(boxes), bool) if peds is None else np.array(peds),
                        route=np.zeros((0, 2)) if route is None else np.asarray(route, float), stop_lines=list(lights))


@pytest.fixture(scope="module")
def raster():
    return MapRaster(straight_map(), CFG)


def pixels(mask):
    rows, cols = np.nonzero(mask)
    return rows, cols


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.0, np.pi])
def test_actor_ahead_lands_above_the_ego_whatever_the_heading(raster, yaw):
    # a 2 m x 2 m box 10 m ahead of the ego, whatever way the ego faces in the world
    c, s = np.cos(yaw), np.sin(yaw)
    bev = render_bev(CFG, raster, frame(ego=(5.0, -3.0, yaw), boxes=[(5 + 10 * c, -3 + 10 * s, yaw, 2.0, 2.0)]))
    rows, cols = pixels(bev[VEHICLES])
    assert rows.mean() == pytest.approx(CY - 50, abs=0.6)  # 10 m * 5 px/m up
    assert cols.mean() == pytest.approx(CX, abs=0.6)
    assert 90 <= len(rows) <= 121  # 10 x 10 px


def test_left_is_left_and_sizes_are_to_scale(raster):
    # 4 m long (along x) x 1 m wide box 6 m to the ego's left, ego facing east
    bev = render_bev(CFG, raster, frame(boxes=[(0.0, 6.0, 0.0, 4.0, 1.0)]))
    rows, cols = pixels(bev[VEHICLES])
    assert cols.mean() == pytest.approx(CX - 30, abs=0.6)  # left of the ego
    assert rows.mean() == pytest.approx(CY, abs=0.6)
    assert rows.max() - rows.min() + 1 == pytest.approx(20, abs=1)  # its length runs up the image
    assert cols.max() - cols.min() + 1 == pytest.approx(5, abs=1)


def test_road_route_lights_and_pedestrians_channels(raster):
    route = [[0.0, 0.0], [30.0, 0.0]]
    bev = render_bev(CFG, raster, frame(route=route, boxes=[(3.0, -2.0, 0.0, 0.5, 0.5)], peds=[True],
                                        lights=[(20.0, -1.6, 20.0, 1.6, "r"), (-5.0, -1.6, -5.0, 1.6, "g")]))
    # the lane (3.2 m wide along the ego's heading) is a vertical band 16 px wide
    cols = np.nonzero(bev[ROAD].any(axis=0))[0]
    assert cols.min() == pytest.approx(CX - 8, abs=1) and cols.max() == pytest.approx(CX + 8, abs=1)
    assert bev[ROAD][:, 0].sum() == 0
    r_rows, _ = pixels(bev[ROUTE])
    assert r_rows.min() == pytest.approx(CY - 150, abs=8) and r_rows.max() >= CY - 2
    red_rows, _ = pixels(bev[RED])
    assert red_rows.mean() == pytest.approx(CY - 100, abs=1)
    green_rows, _ = pixels(bev[GREEN])
    assert green_rows.mean() == pytest.approx(CY + 25, abs=1)
    p_rows, p_cols = pixels(bev[PEDESTRIANS])
    assert p_cols.mean() == pytest.approx(CX + 10, abs=1) and p_rows.mean() == pytest.approx(CY - 15, abs=1)
    assert bev[VEHICLES].sum() == 0  # a pedestrian is not a vehicle


def test_bicycle_grows_past_the_minimum_area_and_a_car_stays(raster):
    bike = (8.0, 3.0, 0.0, 1.7, 0.65)
    car = (8.0, -4.0, 0.0, 4.6, 1.9)
    bev = render_bev(CFG, raster, frame(boxes=[bike, car]))
    k, labels = components(bev[VEHICLES])
    assert k == 2
    before = np.bincount(labels.ravel(), minlength=3)
    grown = enlarge_components(labels, k)
    after = np.bincount(grown.ravel(), minlength=3)
    bike_id = labels[CY - 40, CX - 15]
    car_id = 3 - bike_id
    assert before[bike_id] < 40 < MIN_AREA < after[bike_id]
    assert after[car_id] == before[car_id] > MIN_AREA
    assert np.all(grown[labels > 0] == labels[labels > 0])  # nobody loses pixels


def test_growth_never_takes_another_vehicles_pixels():
    labels = np.zeros((40, 40), np.uint16)
    labels[18:21, 18:21] = 1  # a tiny component boxed in by a big one
    labels[10:30, 22:30] = 2
    out = enlarge_components(labels, 2, min_area=200)
    assert np.all(out[labels == 2] == 2)
    assert (out == 1).sum() > 200


def test_colours_follow_a_moving_vehicle_and_a_new_vehicle_gets_a_new_colour(raster):
    tracker = ColourTracker(seed=0)
    seen = []
    for t in range(6):  # a car moving 1 m per frame relative to the ego: big overlap each time
        boxes = [(5.0 + t, 0.0, 0.0, 4.6, 1.9)] + ([(-5.0, 4.0, 0.0, 4.6, 1.9)] if t >= 3 else [])
        bev = render_bev(CFG, raster, frame(boxes=boxes))
        k, labels = components(bev[VEHICLES])
        colours = tracker.assign(labels, k)
        first = colours[labels[CY - 5 * (5 + t), CX]]
        seen.append(first)
        if t >= 3:
            assert colours[labels[CY + 25, CX - 20]] not in (0, first)
    assert len(set(seen)) == 1 and seen[0] != 0


def test_a_jump_without_overlap_gets_a_fresh_draw():
    tracker = ColourTracker(seed=3)
    a = np.zeros((50, 50), np.uint8)
    a[5:10, 5:10] = 1
    b = np.zeros((50, 50), np.uint8)
    b[30:35, 30:35] = 1
    c1 = tracker.assign(a, 1)[1]
    draws = {int(ColourTracker(seed=s).assign(b, 1)[1]) for s in range(20)}
    assert len(draws) > 3  # seeded random palette choice
    c2 = tracker.assign(b, 1)[1]
    assert 1 <= c1 <= 14 and 1 <= c2 <= 14


def _row_of_blocks(count: int, shift: int = 0) -> np.ndarray:
    """`count` 4 x 4 px components in a row along the top, label i at column 10 i (+ shift)."""
    labels = np.zeros((20, 10 * count + 10), np.uint8)
    for i in range(1, count + 1):
        labels[2:6, 10 * i + shift:10 * i + 4 + shift] = i
    return labels


def test_a_crowded_frame_gives_the_vehicles_nearest_the_ego_their_own_colours_and_leaves_out_the_rest():
    centre = (162.0, 4.0)  # (col, row) [px]: at label 16's block, the last in label order
    for seed in range(5):
        tracker = ColourTracker(seed=seed, centre=centre)
        for t in range(3):  # colours kept over time too: the blocks move 1 px a frame
            colours = tracker.assign(_row_of_blocks(16, shift=t), 16)
            near = colours[3:]
            assert len(set(near.tolist())) == 14, (seed, t, colours)  # the 14 nearest: each its own
            assert not colours[1:3].any()  # the two farthest are left out
            if t:
                assert np.array_equal(near, before)
            before = near


def test_without_a_centre_a_crowded_frame_shares_colours_anywhere():
    shared_near = 0
    for seed in range(20):
        colours = ColourTracker(seed=seed).assign(_row_of_blocks(16), 16)
        shared_near += len(set(colours[3:].tolist())) < 14  # labels 15, 16 draw last, whatever their place
    assert shared_near > 10  # the old rule: the vehicles nearest the ego may share (why "nearest" exists)


def test_frames_rasterised_with_crowded_colours_nearest_hold_the_14_nearest_vehicles(raster):
    from bevkit.raster.render import FrameRasterizer, RasterConfig

    # 16 cars ahead of the ego, 4 abreast 3.5 m apart, 4 deep 6 m apart: the farthest two are the
    # outer ones of the last row (22 m ahead, 5.25 m to either side)
    boxes = [(4.0 + 6.0 * (i // 4), 3.5 * (i % 4) - 5.25, 0.0, 4.6, 1.9) for i in range(16)]
    boxes = boxes[1:3] + boxes[:1] + boxes[3:]  # not in distance order: the rule must rank them
    obj = frame(boxes=boxes)
    bev, savi, inst = FrameRasterizer(RasterConfig(enlarge=True, crowded_colours="nearest"), raster, 0).render(obj)
    assert len(np.unique(savi[savi > 0])) == 14 == len(np.unique(inst[inst > 0]))
    assert np.array_equal(savi > 0, inst > 0)
    far = [(CY - int(5 * x), CX - int(5 * y)) for x, y, *_ in (boxes[12], boxes[15])]  # (row, col) of the farthest
    assert all(bev[VEHICLES][r, c] and not savi[r, c] for r, c in far)  # in the BEV, not in SAVi's image
    _, savi_random, _ = FrameRasterizer(RasterConfig(enlarge=True), raster, 0).render(obj)
    assert (savi_random > 0).sum() > (savi > 0).sum()  # the old rule draws all 16 (sharing colours)


def test_crowded_colours_random_is_left_out_of_the_recorded_parameters():
    from bevkit.raster.render import RasterConfig

    assert "crowded_colours" not in RasterConfig().params()  # stores written before the option stay equal
    cfg = RasterConfig(enlarge=True, crowded_colours="nearest")
    assert cfg.params()["crowded_colours"] == "nearest"
    assert RasterConfig.from_params(cfg.params()) == cfg
    with pytest.raises(ValueError, match="crowded_colours"):
        RasterConfig(crowded_colours="nearst")


def test_enlargement_is_the_default_and_stores_of_either_kind_keep_their_meaning():
    from bevkit.raster.render import RasterConfig

    assert RasterConfig().enlarge
    enlarged = RasterConfig(enlarge=True).params()
    assert RasterConfig().params() == enlarged and enlarged["enlarge"] is True  # an enlarged store stays current
    plain = RasterConfig(enlarge=False).params()
    assert plain["enlarge"] is False and not RasterConfig.from_params(plain).enlarge  # a plain one reads as plain
    del plain["enlarge"]
    assert not RasterConfig.from_params(plain).enlarge  # a record without the key: the old default, off


def test_a_town_wider_than_opencv_can_remap_still_renders():
    lane = LaneGeometry("l0", "e0", False, 4.0, np.array([[0.0, 0.0], [8000.0, 0.0]]))  # 40,000 px long
    big = MapRaster(MapGeometry("long", [lane], []), CFG)
    assert big.layers.shape[1] > 32767
    bev = render_bev(CFG, big, frame(ego=(7000.0, 0.0, 0.0)))
    cols = np.nonzero(bev[ROAD].any(axis=0))[0]
    assert cols.min() == pytest.approx(CX - 10, abs=1) and cols.max() == pytest.approx(CX + 10, abs=1)
    far = render_bev(CFG, big, frame(ego=(20000.0, 500.0, 0.0)))  # off the map entirely
    assert far[ROAD].sum() == 0


def test_the_view_is_what_the_default_bev_shows_around_the_ego():
    from bevkit.raster.bev import BEVConfig
    assert BEVConfig().view == pytest.approx((30.4, 8.0, 19.2))  # [m] ahead, behind, to either side
