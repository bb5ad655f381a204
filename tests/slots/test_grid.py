import numpy as np

from bevkit.raster.bev import BEVConfig
from bevkit.slots.grid import downsample, ego_on_grid, grid_to_pixel, pixel_to_grid, slot_ego_positions


def test_downsample_keeps_the_pixel_at_each_cells_centre():
    img = np.arange(2 * 8 * 8).reshape(2, 8, 8)
    small = downsample(img, 4)
    assert small.shape == (2, 2, 2)
    assert small[1, 1, 0] == img[1, 6, 2]


def test_a_slot_centred_on_the_ego_is_at_the_ego_and_one_cell_ahead_is_a_stride_ahead():
    bev, res = BEVConfig(), 32
    stride = bev.size // res
    y, x = ego_on_grid(bev, res)
    assert np.isclose(grid_to_pixel(pixel_to_grid(17.0, stride, res), stride, res), 17.0)
    slots = np.zeros((2, 68), np.float32)
    slots[0, -4:-2] = y, x
    slots[1, -4:-2] = y - 1 / (res - 1), x + 1 / (res - 1)  # one cell up (ahead) and one right
    pos = slot_ego_positions(slots, bev, res)  # (2, 2) [m]
    assert np.allclose(pos[0], 0, atol=1e-4)
    assert np.allclose(pos[1], [stride / bev.pixels_per_metre, -stride / bev.pixels_per_metre], atol=1e-4)
