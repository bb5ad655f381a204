"""`bevkit eval forecast` on the tiny dataset: a real (tiny) SAVi, its slots, a slots CarFormer."""
import json
import shutil

import numpy as np
import pytest

from bevkit.cli import main


@pytest.fixture(scope="module")
def trained(rastered_dataset, tmp_path_factory):
    from bevkit.stages.slots import SlotsConfig, run
    from bevkit.slots.train import SlotTrainConfig

    root = tmp_path_factory.mktemp("fc") / "ds"
    shutil.copytree(rastered_dataset, root)
    run(root, SlotsConfig(train=SlotTrainConfig(num_slots=3, resolution=32, steps=3, batch_size=2, warmup=1,
                                                     eval_clips=4)), progress=False, log=lambda *_: None)
    assert main(["train", str(root), "--representation", "slots", "--epochs", "1", "--quiet", "--batch-size", "16"]) == 0
    return root, root / "carformer" / "slots-quickstart" / "best.pt"


def test_forecast_table_has_the_three_rows_with_metrics_in_range(trained, capsys):
    from bevkit.eval.forecast import ROWS, evaluate_forecast

    root, ckpt = trained
    r = evaluate_forecast(root, ckpt, samples=8, keep_overlays=2)
    assert r["horizon"] == 4 and r["split"] == "val" and set(r["rows"]) == set(ROWS)
    for row in r["rows"].values():
        m = row["miou"]["mean"]
        assert 0.0 <= m <= 1.0
        assert -1.0 <= row["fg_ari"]["mean"] <= 1.0 or np.isnan(row["fg_ari"]["mean"])
    assert len(r["overlays"]) == 2 and r["overlays"][0].shape == (32, 32, 3)
    has_vehicles = [bool(o[..., 0].any()) for o in r["overlays"]]
    assert has_vehicles == sorted(has_vehicles, reverse=True)  # frames with vehicles are drawn first
    assert r["forecast"] == "the slots predicted whole"  # the quickstart's run forecasts without a residual
    for m in ("fg_ari", "miou"):  # above Input-Copy or not, sample by sample
        d = r["vs_input_copy"][m]
        assert d["n"] == r["rows"]["CarFormer"][m]["n"] == r["rows"]["Input-Copy"][m]["n"]
        assert d["mean"] == pytest.approx(r["rows"]["CarFormer"][m]["mean"] - r["rows"]["Input-Copy"][m]["mean"])
    assert main(["eval", "forecast", str(root), "--checkpoint", str(ckpt), "--samples", "8", "--overlays", "2"]) == 0
    out = capsys.readouterr().out
    assert "Input-Copy" in out and "SAVi (true frame)" in out and "CarFormer - Input-Copy, paired" in out
    saved = json.loads((root / "results" / "forecast-slots-quickstart-t4.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(r["rows"])) and "bevkit eval forecast" in saved["command"]
    md = (root / "results" / "forecast-slots-quickstart-t4.md").read_text()
    assert "The forecast: the slots predicted whole." in md
    assert (root / "results" / "forecast-slots-quickstart-t4.png").exists()
    before = (root / "results" / "forecast-slots-quickstart-t4.json").read_bytes()
    assert main(["eval", "forecast", str(root), "--checkpoint", str(ckpt), "--samples", "4", "--overlays", "0",
                 "--split", "train"]) == 0
    assert json.loads((root / "results" / "forecast-slots-quickstart-t4-train.json").read_text())["split"] == "train"
    assert (root / "results" / "forecast-slots-quickstart-t4.json").read_bytes() == before  # not overwritten
    capsys.readouterr()
    assert main(["eval", "forecast", str(root), "--checkpoint", str(ckpt), "--samples", "4", "--overlays", "1",
                 "--split", "train", "--quiet"]) == 0
    out = capsys.readouterr().out.splitlines()  # the final lines only: the paired difference, the files
    assert len(out) == 2 and out[0].startswith("CarFormer - Input-Copy") and out[1].startswith("results: ")


def test_the_forecast_report_says_what_the_forecast_starts_from_and_changes():
    from bevkit.carformer.model import CarFormerConfig
    from bevkit.eval.forecast import forecast_kind

    assert forecast_kind(CarFormerConfig(forecast_residual=True)) == "each slot as at t plus a learned change"
    assert forecast_kind(CarFormerConfig(forecast_residual=True, forecast_place_only=True)) == \
        "each slot as at t plus a learned change of its place (centroid and spread), its vector kept"


def test_forecast_refuses_a_mismatched_savi_and_non_slots_models(trained, tmp_path, capsys):
    from bevkit.slots.model import SAVi, preset, save_checkpoint

    root, ckpt = trained
    other = tmp_path / "other.pt"
    save_checkpoint(other, SAVi(preset("cpu", num_slots=3, resolution=32)))
    assert main(["eval", "forecast", str(root), "--checkpoint", str(ckpt), "--savi", str(other)]) == 2
    assert "is not the one the slots store" in capsys.readouterr().err
    assert main(["train", str(root), "--representation", "attributes", "--epochs", "1", "--quiet",
                 "--batch-size", "16"]) == 0
    att = root / "carformer" / "attributes-quickstart" / "best.pt"
    assert main(["eval", "forecast", str(root), "--checkpoint", str(att)]) == 2
    assert "slots models" in capsys.readouterr().err


def test_timing_measures_every_part_of_a_slots_agent(trained, capsys):
    root, ckpt = trained
    assert main(["eval", "timing", str(root), "--checkpoint", str(ckpt), "--frames", "5", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "| model | params (M)" in out and f"| {ckpt.parent.name}: slots (3 slots, SAVi 32 px)" in out
    row = json.loads((root / "results" / "timing.json").read_text())["rows"][0]
    for k in ("rasterise_ms", "savi_ms", "carformer_ms"):
        assert row[k] > 0
    assert row["total_ms"] == pytest.approx(row["rasterise_ms"] + row["savi_ms"] + row["carformer_ms"])
    assert row["savi_parameters"] > 0 and row["carformer_parameters"] > 0
    assert main(["eval", "timing", str(root), "--checkpoint", str(ckpt), "--frames", "5", "--quiet"]) == 0
    assert capsys.readouterr().out.splitlines() == [f"results: {root / 'results' / 'timing.json'}, "
                                                    f"{root / 'results' / 'timing.md'}"]
    assert main(["eval", "timing", str(root), "--checkpoint", str(root / "missing.pt")]) == 2


def test_the_eval_stage_reuses_a_drive_result_only_for_the_same_checkpoint_file(tmp_path):
    from dataclasses import asdict

    from bevkit.backends import BEHAVIOUR, CLOSED_LOOP
    from bevkit.eval.benchmarks import get_benchmark
    from bevkit.eval.drive import DriveConfig, checkpoint_sha
    from bevkit.stages.eval import stored_result
    from bevkit.metrics.driving import SCORER_VERSION
    from bevkit.stores.io import atomic_write_json

    ck = tmp_path / "best.pt"
    ck.write_bytes(b"weights v1")
    d = DriveConfig(policy="carformer", checkpoint=str(ck), benchmark="sumo-smoke", runs=1)
    path = tmp_path / "drive.json"
    assert stored_result(path, d, checkpoint_sha(d)) is None
    now, loop = BEHAVIOUR["sumo"], CLOSED_LOOP["sumo"]
    bench = get_benchmark("sumo-smoke").to_dict()
    atomic_write_json(path, {"config": asdict(d), "checkpoint_sha": checkpoint_sha(d), "summary": {}, "benchmark": bench,
                             "backend_behaviour": now, "closed_loop": loop,
                             "scorer": SCORER_VERSION})
    assert stored_result(path, d, checkpoint_sha(d)) is not None
    # driven on the benchmark's name before its routes changed
    atomic_write_json(path, {"config": asdict(d), "checkpoint_sha": checkpoint_sha(d), "summary": {},
                             "benchmark": {**bench, "routes": bench["routes"][:1]},
                             "backend_behaviour": now, "closed_loop": loop,
                             "scorer": SCORER_VERSION})
    assert stored_result(path, d, checkpoint_sha(d)) is None
    # driven before a change to how the backend simulates an external ego
    atomic_write_json(path, {"config": asdict(d), "checkpoint_sha": checkpoint_sha(d), "summary": {}, "benchmark": bench,
                             "backend_behaviour": now, "closed_loop": loop - 1,
                             "scorer": SCORER_VERSION})
    assert stored_result(path, d, checkpoint_sha(d)) is None
    # driven by the backend as it drove before a change to its expert or routes
    atomic_write_json(path, {"config": asdict(d), "checkpoint_sha": checkpoint_sha(d), "summary": {}, "benchmark": bench,
                             "backend_behaviour": now - 1, "closed_loop": loop,
                             "scorer": SCORER_VERSION})
    assert stored_result(path, d, checkpoint_sha(d)) is None
    # scored by an earlier DrivingScorer (a record without the version was scored by the first)
    for old in ({"scorer": SCORER_VERSION - 1}, {}):
        atomic_write_json(path, {"config": asdict(d), "checkpoint_sha": checkpoint_sha(d), "summary": {},
                                 "benchmark": bench, "backend_behaviour": now, "closed_loop": loop, **old})
        assert stored_result(path, d, checkpoint_sha(d)) is None
    ck.write_bytes(b"weights v2")  # retrained at the same path
    assert stored_result(path, d, checkpoint_sha(d)) is None
    atomic_write_json(path, {"config": asdict(d), "summary": {}})  # written before results carried the hash
    assert stored_result(path, d, checkpoint_sha(d)) is None


def test_a_redone_eval_stage_drives_again_only_what_changed(rastered_dataset, tmp_path, monkeypatch):
    """A redo because earlier stages changed keeps the stored baseline result; --force eval
    (redrive) drives it again."""
    from dataclasses import replace

    from bevkit.eval import benchmarks, drive
    from bevkit.stages.eval import EvalStageConfig, run

    smoke = benchmarks.get_benchmark("sumo-smoke")
    monkeypatch.setitem(benchmarks.BENCHMARKS, "tiny", replace(smoke, name="tiny", routes=smoke.routes[:1]))
    root = tmp_path / "ds"
    shutil.copytree(rastered_dataset, root)
    calls = []
    real = drive.evaluate
    monkeypatch.setattr(drive, "evaluate", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    cfg = EvalStageConfig(benchmark="tiny", runs=1, baselines=("constant-velocity",), forecast=False, timing=False)
    first = run(root, cfg, [], progress=False).lines
    assert len(calls) == 1 and "stored" not in first[0]
    again = run(root, cfg, [], force=True, redrive=False, progress=False).lines  # an earlier stage was redone
    assert len(calls) == 1 and again[0] == first[0].replace(" runs)", " runs, stored result)")
    run(root, cfg, [], force=True, redrive=True, progress=False)  # --force eval
    assert len(calls) == 2


def test_the_eval_stage_forecasts_its_forecast_only_runs_without_driving_them(trained, tmp_path, monkeypatch):
    from bevkit.eval import drive
    from bevkit.stages.eval import EvalStageConfig, run

    root = tmp_path / "ds"
    shutil.copytree(trained[0], root)
    monkeypatch.setattr(drive, "evaluate", lambda *a, **kw: pytest.fail("a forecast-only run was driven"))
    cfg = EvalStageConfig(benchmark="sumo-smoke", runs=1, baselines=(), timing=False, forecast_samples=8,
                          forecast_checkpoints=("slots-quickstart",))
    result = run(root, cfg, [], progress=False)
    lines, counts = result.lines, result.counts
    assert counts["drive"] == {} and set(counts["forecast"]) == {"slots-quickstart"}
    saved = json.loads((root / "results" / "forecast-slots-quickstart-t4.json").read_text())
    assert set(saved["vs_input_copy"]) == {"fg_ari", "miou"}
    assert lines == [line for line in lines if "forecast t+4" in line] and len(lines) == 1


def test_a_new_scorer_version_makes_the_eval_stage_stale(monkeypatch):
    """The eval stage's parameters hold the scorer's version, so a pipeline redoes the stage
    (and its drives, `stored_result`) when episodes are scored differently."""
    from bevkit.stages.eval import EvalStageConfig, params
    from bevkit.metrics import driving

    before = params(EvalStageConfig(), [])
    assert before["scorer"] == driving.SCORER_VERSION
    monkeypatch.setattr(driving, "SCORER_VERSION", driving.SCORER_VERSION + 1)
    assert params(EvalStageConfig(), [])["scorer"] == before["scorer"] + 1


def test_the_eval_stage_drives_a_no_creep_run_once_more_with_creeping_off(trained, tmp_path, monkeypatch):
    from dataclasses import replace

    from bevkit.eval import benchmarks, drive
    from bevkit.stages.eval import EvalStageConfig, run

    smoke = benchmarks.get_benchmark("sumo-smoke")
    tiny = replace(smoke, name="tiny", routes=(replace(smoke.routes[0], length=60.0),))  # [m]
    monkeypatch.setitem(benchmarks.BENCHMARKS, "tiny", tiny)
    root = tmp_path / "ds"
    shutil.copytree(trained[0], root)
    creeps = {}
    real = drive.evaluate

    def evaluate(root, d, **kw):
        creeps[d.variant()] = d.creep
        return real(root, d, **kw)

    monkeypatch.setattr(drive, "evaluate", evaluate)
    cfg = EvalStageConfig(benchmark="tiny", runs=1, baselines=(), forecast=False, timing=False,
                          no_creep=("slots-quickstart",))
    result = run(root, cfg, ["slots-quickstart"], progress=False)
    assert creeps == {"carformer-slots-quickstart": True, "carformer-slots-quickstart-nocreep": False}
    assert set(result.counts["drive"]) == set(creeps)
