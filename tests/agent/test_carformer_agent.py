"""A real (tiny, untrained) CarFormer checkpoint through `load_policy` driving in closed loop,
and checkpoints that do not fit the dataset refused with exit code 2."""
from __future__ import annotations

import copy
import json

import pytest

from bevkit.cli import main

pytest.importorskip("bevkit.carformer.infer")


@pytest.mark.parametrize("representation,shape", [("slots", (4, 32)), ("attributes", (16, 6))])
def test_an_untrained_carformer_drives_through_the_harness(pipeline_dataset, tmp_path, monkeypatch, representation,
                                                           shape, untrained_carformer):
    from dataclasses import replace

    from bevkit.eval import benchmarks
    from bevkit.eval.drive import DriveConfig, checkpoint_sha, evaluate
    from bevkit.eval.report import markdown
    from bevkit.stages.eval import stored_result
    from bevkit.stores.io import atomic_write_json

    # one short route: an untrained model mostly stands, so the episode lasts until the timeout
    smoke = benchmarks.get_benchmark("sumo-smoke")
    tiny = replace(smoke, name="tiny", routes=(replace(smoke.routes[0], length=60.0),))
    monkeypatch.setitem(benchmarks.BENCHMARKS, "tiny", tiny)
    ckpt = untrained_carformer(pipeline_dataset, tmp_path / representation / "best.pt", representation, 2, None, *shape)
    res = evaluate(pipeline_dataset, DriveConfig(policy="carformer", checkpoint=str(ckpt), benchmark="tiny", runs=1),
                   progress=False)
    assert res.summary["errors"] == 0, [e.get("error") for e in res.episodes]
    assert res.variant == f"carformer-{representation}"
    # the paper's row of its setting: the agent's SAVi has 4 slots, its BEV store enlarges
    assert res.paper["key"] == {"slots": "slots-7", "attributes": "attributes"}[representation]
    # the result names the file it drove, so the eval stage keeps a CLI drive of it (and not of a retrained one)
    stored = tmp_path / representation / "drive.json"
    atomic_write_json(stored, res.to_dict())
    cfg = DriveConfig(policy="carformer", checkpoint=str(ckpt), benchmark="tiny", runs=1)
    assert stored_result(stored, cfg, checkpoint_sha(cfg)) is not None
    assert f"sha256 {checkpoint_sha(cfg)}" in markdown(res.to_dict())
    ckpt.write_bytes(ckpt.read_bytes() + b"retrained")
    assert stored_result(stored, cfg, checkpoint_sha(cfg)) is None
    for e in res.episodes:
        assert e["policy_steps"] > 5 and 0 <= e["driving_score"] <= 100


@pytest.mark.parametrize("representation,shape", [("slots", (4, 32)), ("attributes", (16, 6))])
def test_an_untrained_carformer_drives_a_highway_env_benchmark_route(pipeline_dataset, tmp_path, monkeypatch,
                                                                     representation, shape, untrained_carformer):
    """The same agent (live raster -> SAVi -> CarFormer -> controller) in highway-env: a short
    route of highway-4-lite's highway scenario, scored as eval drive scores it."""
    from dataclasses import replace

    from bevkit.eval import benchmarks
    from bevkit.eval.drive import DriveConfig, evaluate

    lite = benchmarks.get_benchmark("highway-4-lite")
    tiny = replace(lite, name="tiny-highway", routes=(replace(lite.routes[0], length=60.0),))  # [m]
    assert tiny.routes[0].town == "highway"
    monkeypatch.setitem(benchmarks.BENCHMARKS, "tiny-highway", tiny)
    ckpt = untrained_carformer(pipeline_dataset, tmp_path / representation / "best.pt", representation, 2, None, *shape)
    res = evaluate(pipeline_dataset, DriveConfig(policy="carformer", checkpoint=str(ckpt), benchmark="tiny-highway",
                                                 runs=1), progress=False)
    assert res.summary["errors"] == 0, [e.get("error") for e in res.episodes]
    (ep,) = res.episodes
    assert ep["town"] == "highway" and ep["policy_steps"] > 5 and ep["policy_ms_per_step"] > 0
    assert 0.0 <= ep["driving_score"] <= 100.0 and ep["distance_driven"] > 0  # the ego starts at speed there


def test_checkpoints_that_do_not_fit_the_dataset_exit_2(pipeline_dataset, tmp_path, capsys, untrained_carformer):
    from bevkit.stores.dataset import Dataset
    from bevkit.tokenize.kmeans import TokenizerSet

    tk = TokenizerSet.load(Dataset(pipeline_dataset).tokenizers_path).to_json()
    other = copy.deepcopy(tk)
    other["fitted_on"]["dataset"] = "0123456789abcdef"
    refitted = copy.deepcopy(tk)
    refitted["attributes"]["speed"]["centroids"][0][0] -= 0.5
    wrong_slots = untrained_carformer(pipeline_dataset, tmp_path / "k" / "best.pt", num_objects=7)
    from bevkit.raster.store import recorded_raster_config
    plain = recorded_raster_config(pipeline_dataset).params()
    plain["enlarge"] = False  # trained on a rasterisation without enlargement
    wrong_bev = untrained_carformer(pipeline_dataset, tmp_path / "e" / "best.pt", extra={"bev_params": plain})
    right_bev = untrained_carformer(pipeline_dataset, tmp_path / "f" / "best.pt",
                            extra={"bev_params": recorded_raster_config(pipeline_dataset).params()})
    stray = tmp_path / "stray.pt"
    stray.write_text(json.dumps({"not": "a checkpoint"}))
    cases = [(untrained_carformer(pipeline_dataset, tmp_path / "a" / "best.pt", tokenizers=other), "fitted on dataset"),
             (untrained_carformer(pipeline_dataset, tmp_path / "b" / "best.pt", tokenizers=refitted), "'speed' tokenizer"),
             (wrong_slots, "expects 7 slots"), (wrong_bev, "trained on BEV parameters"), (stray, "stray.pt")]
    for path, message in cases:
        assert main(["eval", "drive", str(pipeline_dataset), "--checkpoint", str(path), "--benchmark", "sumo-smoke",
                     "--quiet"]) == 2, message
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err

    from bevkit.agent.carformer import CarFormerPolicy
    assert CarFormerPolicy(pipeline_dataset, checkpoint=right_bev).representation == "slots"  # the same params pass


def test_placed_slot_inputs_refuse_slots_that_do_not_carry_their_place(pipeline_dataset):
    from bevkit.carformer.train import check_slot_positions
    from bevkit.stores.schema import SchemaError

    with pytest.raises(SchemaError, match="without slot_position"):  # this SAVi's slots are latents only
        check_slot_positions(pipeline_dataset, "default")


def test_the_ego_sits_on_the_slot_grid_where_the_bev_draws_it(pipeline_dataset):
    from bevkit.carformer.train import ego_on_slot_grid

    y, x = ego_on_slot_grid(pipeline_dataset, "default")  # 192 px BEV, ego 40 px from its bottom
    assert x == pytest.approx(0.5, abs=0.01) and y == pytest.approx(1 - 40 / 192, abs=0.01)
