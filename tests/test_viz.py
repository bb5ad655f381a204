import cv2
import numpy as np
import pytest

from bevkit.stores.io import TMP_PREFIX, atomic_write_png
from bevkit.viz import HEADER, episode_video, grid_png


def _tiles(n: int):
    for i in range(n):
        t = np.zeros((48, 64, 3), np.uint8)
        t[:, : 4 * (i + 1)] = (255, 0, 0)  # a red bar growing frame by frame
        yield t


def test_episode_video_is_whole_and_leaves_no_temporary(tmp_path):
    path = episode_video(_tiles(6), tmp_path / "ep.mp4")
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    assert len(frames) == 6 and frames[0].shape == (48, 64, 3)
    assert frames[-1][24, 20, 2] > 200 and frames[0][24, 20, 2] < 50  # RGB in, red where drawn (BGR out)
    assert [p.name for p in tmp_path.iterdir()] == ["ep.mp4"]


def test_an_interrupted_video_leaves_nothing(tmp_path):
    def failing():
        yield from _tiles(3)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        episode_video(failing(), tmp_path / "ep.mp4")
    assert list(tmp_path.iterdir()) == []


def test_atomic_png_round_trips_and_replaces(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    path = tmp_path / "out" / "plot.png"
    atomic_write_png(path, np.zeros_like(img))
    atomic_write_png(path, img)
    assert np.array_equal(cv2.imread(str(path)), img)
    assert not [p for p in path.parent.iterdir() if p.name.startswith(TMP_PREFIX)]


def test_episode_video_is_h264_yuv420p_that_browsers_play(tmp_path):
    av = pytest.importorskip("av")
    path = episode_video(_tiles(6), tmp_path / "ep.mp4", fps=2.0)
    with av.open(str(path)) as f:
        v = f.streams.video[0]
        assert (v.codec_context.name, v.codec_context.pix_fmt) == ("h264", "yuv420p")
        assert (v.width, v.height, v.average_rate) == (64, 48, 2)
        frames = [fr.to_ndarray(format="rgb24") for fr in f.decode(v)]
    assert len(frames) == 6 and frames[-1][24, 20, 0] > 200 and frames[0][24, 20, 0] < 50
    data = path.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")  # faststart: a browser plays it while it loads


def test_an_odd_sized_video_is_padded_to_even(tmp_path):
    av = pytest.importorskip("av")
    tiles = (np.full((47, 63, 3), 200, np.uint8) for _ in range(3))
    with av.open(str(episode_video(tiles, tmp_path / "odd.mp4"))) as f:
        v = f.streams.video[0]
        assert (v.width, v.height, v.codec_context.pix_fmt) == (64, 48, "yuv420p")
        first = next(f.decode(v)).to_ndarray(format="rgb24")
    assert abs(int(first[20, 30, 0]) - 200) < 8 and first[47, 63].max() < 40  # the picture, then black padding


def test_grid_panels_are_named_above_each_column(tmp_path):
    tiles = [np.zeros((40, 200, 3), np.uint8)] * 4
    plain = cv2.imread(str(grid_png(tiles, tmp_path / "plain.png", columns=2)))
    named = cv2.imread(str(grid_png(tiles, tmp_path / "named.png", columns=2, panels=["BEV", "SAVi input"])))
    assert named.shape[0] == plain.shape[0] + HEADER and np.array_equal(named[HEADER:], plain)
    band = named[:HEADER].min(axis=2) < 128  # dark text on white
    for left in (0, 206):  # each grid column: a name over each half of its tiles
        assert band[:, left:left + 100].any() and band[:, left + 100:left + 200].any()
