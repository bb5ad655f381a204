import cv2
import numpy as np
import pytest

from bevkit.stores.io import TMP_PREFIX, atomic_write_png
from bevkit.viz import episode_video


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
