"""Shipped models (`pretrained:NAME`): packaged from a run, they drive on any dataset folder as
the run drives on its own, and refuse to load where their files or this code no longer match."""
from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace

import pytest
import torch

from bevkit.cli import main

pytest.importorskip("bevkit.carformer.infer")


@pytest.fixture
def tiny_benchmark(monkeypatch):
    from bevkit.eval import benchmarks

    smoke = benchmarks.get_benchmark("sumo-smoke")
    tiny = replace(smoke, name="tiny", routes=(replace(smoke.routes[0], length=60.0),))  # [m]
    monkeypatch.setitem(benchmarks.BENCHMARKS, "tiny", tiny)
    return "tiny"


@pytest.fixture
def shipped(pipeline_dataset, tmp_path, monkeypatch, untrained_carformer):
    """A tiny slots run of the agent's dataset packaged as pretrained:tiny-slots in a folder of
    $BEVKIT_MODELS; -> (dataset copy holding the run, the run's checkpoint, the models folder)."""
    root = tmp_path / "ds"
    shutil.copytree(pipeline_dataset, root)
    torch.manual_seed(0)
    ckpt = untrained_carformer(root, root / "carformer" / "tiny-slots" / "best.pt", "slots", 2, None, 4, 32)
    models = tmp_path / "models"
    monkeypatch.setenv("BEVKIT_MODELS", str(models))
    assert main(["models", "package", str(root), "tiny-slots", "--name", "tiny-slots", "--out", str(models)]) == 0
    return root, ckpt, models


def test_a_shipped_model_drives_on_another_dataset_as_its_run_drives_on_its_own(shipped, small_dataset, tmp_path,
                                                                              tiny_benchmark):
    from bevkit.eval.drive import DriveConfig, checkpoint_sha, evaluate

    root, ckpt, models = shipped
    assert sorted(p.name for p in (models / "tiny-slots").iterdir()) == \
        ["carformer.pt", "model.json", "probe.pt", "savi.pt"]
    other = tmp_path / "other"  # collected only: no BEV store, tokenizers, SAVi or slots of its own
    shutil.copytree(small_dataset[0], other)
    own = evaluate(root, DriveConfig(checkpoint=str(ckpt), benchmark=tiny_benchmark, runs=1), progress=False)
    cfg = DriveConfig(checkpoint="pretrained:tiny-slots", benchmark=tiny_benchmark, runs=1)
    res = evaluate(other, cfg, progress=False)
    assert res.summary["errors"] == 0, [e.get("error") for e in res.episodes]
    assert res.variant == "carformer-pretrained-tiny-slots"
    assert checkpoint_sha(cfg) == checkpoint_sha(DriveConfig(checkpoint=str(ckpt)))  # the run's very file
    keys = ("driving_score", "route_completion", "policy_steps", "distance_driven")
    assert [{k: e[k] for k in keys} for e in res.episodes] == [{k: e[k] for k in keys} for e in own.episodes]


def _rewrite_probe(folder, change) -> None:
    """Change the probe's stored answers and record the new file's hash, as a model packaged by
    code computing otherwise would have them."""
    from bevkit.stores.checkpoint import file_hash

    probe = torch.load(folder / "probe.pt", weights_only=True)
    change(probe)
    torch.save(probe, folder / "probe.pt")
    record = json.loads((folder / "model.json").read_text())
    record["files"]["probe.pt"] = file_hash(folder / "probe.pt")
    (folder / "model.json").write_text(json.dumps(record))


@pytest.mark.parametrize("case,expected", [
    ("waypoints", "its probe's waypoints differ"),
    ("slots", "its SAVi gives other slots"),
    ("damaged", "missing or damaged"),
    ("format", "in format 0"),
    ("unknown", "no shipped model 'nope': there are .*tiny-slots"),  # $BEVKIT_MODELS' models beside bevkit's
])
def test_a_shipped_model_that_does_not_match_this_code_is_refused_in_one_line(shipped, tiny_benchmark, capsys,
                                                                            case, expected):
    root, _ckpt, models = shipped
    folder = models / "tiny-slots"
    if case == "waypoints":
        _rewrite_probe(folder, lambda p: p["waypoints"].add_(0.01))
    elif case == "slots":
        _rewrite_probe(folder, lambda p: p["slots"].mul_(1.5).add_(0.5))
    elif case == "damaged":
        (folder / "carformer.pt").write_bytes((folder / "carformer.pt").read_bytes()[:-10])
    elif case == "format":
        record = json.loads((folder / "model.json").read_text())
        (folder / "model.json").write_text(json.dumps({**record, "format": 0}))
    name = "nope" if case == "unknown" else "tiny-slots"
    capsys.readouterr()
    code = main(["eval", "drive", str(root), "--checkpoint", f"pretrained:{name}", "--benchmark", tiny_benchmark,
                 "--runs", "1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and re.search(expected, err), err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_models_list_says_what_a_shipped_model_is(shipped, capsys):
    capsys.readouterr()
    assert main(["models", "list"]) == 0
    out = capsys.readouterr().out
    assert "pretrained:tiny-slots  slots, run tiny-slots of dataset ds" in out
    assert str(shipped[2] / "tiny-slots") in out


def test_the_models_shipped_with_bevkit_load_and_answer_their_probes(monkeypatch):
    from bevkit.agent.pretrained import PACKAGED, available, resolve

    monkeypatch.delenv("BEVKIT_MODELS", raising=False)
    names = available()
    assert names == sorted(p.parent.name for p in PACKAGED.glob("*/model.json"))
    for name in names:
        model = resolve(name)
        policy = model.load_policy()  # raises where this code answers its probe otherwise
        assert policy.config.to_dict() == torch.load(model.carformer, weights_only=True)["config"]
        if model.savi is not None:
            model.slot_encoder()
