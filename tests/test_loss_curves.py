"""Every training run ends with RUN/loss.png, drawn from its metrics.jsonl."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from bevkit.cli import main
from bevkit.viz import curve_series, loss_curves

SAVI_ROWS = [{"step": 10, "loss": 0.5, "grad_norm": 1.0, "lr": 1e-4, "time": 1.0},
             {"step": 20, "loss": 0.25, "grad_norm": 0.5, "lr": 1e-4, "time": 2.0},
             {"step": 20, "val_fg_ari": 0.4, "val_miou": 0.3}]
CARFORMER_ROWS = [{"epoch": e, "step": 4 * e, "lr": 5e-5, "grad_norm": 1.0, "time": 1.0,
                   "train": {"loss": 2.0 / e, "gru": 1.0 / e}, "val": {"loss": 2.5 / e, "waypoint_l1": 1.5 / e}}
                  for e in (1, 2, 3)]


def test_the_curves_are_the_logged_numbers_without_bookkeeping():
    savi = curve_series(SAVI_ROWS)
    assert savi == {"loss": ([10.0, 20.0], [0.5, 0.25]), "val_fg_ari": ([20.0], [0.4]), "val_miou": ([20.0], [0.3])}
    carformer = curve_series(CARFORMER_ROWS)
    assert sorted(carformer) == ["train/gru", "train/loss", "val/loss", "val/waypoint_l1"]
    assert carformer["val/loss"] == ([4.0, 8.0, 12.0], [2.5, 1.25, 2.5 / 3])


def test_loss_curves_draws_a_png_and_skips_a_line_cut_short(tmp_path):
    log = tmp_path / "run" / "metrics.jsonl"
    log.parent.mkdir()
    log.write_text("".join(json.dumps(r) + "\n" for r in CARFORMER_ROWS) + '{"epoch": 4, "st')
    png = loss_curves(log, log.parent / "loss.png")
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 400 and img.shape[1] >= 700
    assert (img < 128).any() and (img > 200).any()  # lines on a white page
    assert sorted(p.name for p in log.parent.iterdir()) == ["loss.png", "metrics.jsonl"]  # no temporary left
    assert loss_curves(tmp_path / "none.jsonl", tmp_path / "none.png") is None and not (tmp_path / "none.png").exists()
    (tmp_path / "empty.jsonl").write_text('{"step": 1}\n')
    assert loss_curves(tmp_path / "empty.jsonl", tmp_path / "empty.png") is None


@pytest.fixture
def ds(rastered_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(rastered_dataset, root)
    return root


def test_a_savi_run_ends_with_its_loss_curve(ds):
    from bevkit.slots.train import SlotTrainConfig, train

    cfg = SlotTrainConfig(preset="cpu", num_slots=4, resolution=32, steps=20, batch_size=2, warmup=2, eval_clips=4,
                          checkpoint_every=10)
    train(ds, cfg, name="curve", progress=False, log=lambda *a, **k: None)
    img = cv2.imread(str(ds / "savi" / "curve" / "loss.png"))
    assert img is not None and np.ptp(img) > 100


def test_a_carformer_run_ends_with_its_loss_curve(ds, capsys):
    assert main(["train", str(ds), "--representation", "attributes", "--epochs", "2", "--batch-size", "16",
                 "--quiet", "--name", "curve"]) == 0
    img = cv2.imread(str(ds / "carformer" / "curve" / "loss.png"))
    assert img is not None and np.ptp(img) > 100
