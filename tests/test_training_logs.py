"""Every training run ends with RUN/loss.png, drawn from its metrics.jsonl; with --log
tensorboard the same rows also go to TensorBoard events in RUN/tensorboard/."""
from __future__ import annotations

import json
import shutil
import sys

import cv2
import numpy as np
import pytest

from bevkit.cli import main
from bevkit.stores.jsonlog import MetricsLog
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


def _scalars(folder) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_metrics_log_writes_the_rows_and_their_numbers_to_tensorboard(tmp_path):
    pytest.importorskip("tensorboard")
    log = MetricsLog(tmp_path / "metrics.jsonl", tmp_path / "tb")
    for row in CARFORMER_ROWS:
        log.write(row)
    log.close()
    assert [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()] == CARFORMER_ROWS
    tb = _scalars(tmp_path / "tb")
    assert sorted(tb) == ["grad_norm", "lr", "train/gru", "train/loss", "val/loss", "val/waypoint_l1"]
    assert [s for s, _ in tb["val/loss"]] == [4, 8, 12] and tb["train/loss"][0][1] == pytest.approx(2.0)


def test_a_carformer_run_ends_with_its_loss_curve_and_logs_to_tensorboard(ds, capsys):
    pytest.importorskip("tensorboard")
    assert main(["train", str(ds), "--representation", "attributes", "--epochs", "2", "--batch-size", "16",
                 "--quiet", "--name", "curve", "--log", "tensorboard"]) == 0
    run = ds / "carformer" / "curve"
    img = cv2.imread(str(run / "loss.png"))
    assert img is not None and np.ptp(img) > 100
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    tb = _scalars(run / "tensorboard")
    assert [v for _, v in tb["val/loss"]] == pytest.approx([r["val"]["loss"] for r in rows])


def test_log_tensorboard_without_the_package_is_one_line_exit_2(ds, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # its import -> ImportError
    assert main(["slots", "train", str(ds), "--steps", "2", "--quiet", "--log", "tensorboard"]) == 2
    err = capsys.readouterr().err.strip()
    assert "pip install 'bevkit[tensorboard]'" in err and len(err.splitlines()) == 1
    assert not (ds / "savi").exists()
