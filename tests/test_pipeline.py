"""`bevkit run`: quickstart-sized pipelines run twice (the second run skips everything),
a touched parameter reruns that stage and the later ones only, up-front validation."""
import json
import re
import shutil
from pathlib import Path

import pytest

from bevkit import pipeline
from bevkit.cli import main
from bevkit.stores.checkpoint import file_hash

COLLECT = """
[collect]
towns = ["grid"]
routes = 2
route_length = 150.0
"""
REST = """
[rasterize]
enlarge = true
seed = {seed}

[tokenize]
split = "50/50/0"
speed_bins = 6
waypoint_bins = 8
target_bins = 6

[slots]
[slots.train]
num_slots = 3
resolution = 32
steps = 4
batch_size = 2
warmup = 1
eval_clips = 4
"""


def write(tmp_path: Path, text: str, name: str = "p.toml") -> Path:
    path = tmp_path / name
    path.write_text('name = "test"\ndataset = "ds"\n' + text)
    return path


def statuses(out: str) -> dict[str, str]:
    """stage -> status, from the final table."""
    lines = out.splitlines()
    i = max(k for k, line in enumerate(lines) if line.startswith("stage ") and "status" in line)
    return {line.split()[0]: line.split()[1] for line in lines[i + 2:] if line.strip()}


def manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())["stages"]


def test_second_run_skips_every_stage_and_a_touched_parameter_reruns_it_and_later_ones(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the dataset is relative to the current directory
    toml = write(tmp_path, COLLECT + REST.format(seed=0))
    assert main(["run", str(toml), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert statuses(out) == {"collect": "done", "rasterize": "done", "tokenize": "done", "slots": "done"}
    assert "expert mean DS" in out and "KiB/frame" in out and "bins speed 6 / waypoints 8 / target 6" in out
    assert "FG-ARI" in out
    first = manifest(tmp_path / "ds")
    assert set(first) == {"collect", "rasterize:bev", "tokenize", "slots:default", "slots-train:default",
                          "slots-extract:default"}
    assert all(st["status"] == "complete" for st in first.values())

    assert main(["run", str(toml), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out) == {"collect": "skipped", "rasterize": "skipped", "tokenize": "skipped",
                                                 "slots": "skipped"}
    assert manifest(tmp_path / "ds") == first  # nothing touched

    toml = write(tmp_path, COLLECT + REST.format(seed=7))  # one rasterize parameter
    assert main(["run", str(toml), "--dry-run"]) == 0
    plan = capsys.readouterr().out
    assert "rasterize  redo" in plan and "parameters changed (seed)" in plan and "tokenize   redo" in plan
    assert main(["run", str(toml), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out) == {"collect": "skipped", "rasterize": "done", "tokenize": "done",
                                                 "slots": "done"}
    third = manifest(tmp_path / "ds")
    assert third["collect"] == first["collect"]  # collect was not rerun
    assert third["rasterize:bev"]["params"]["seed"] == 7
    assert third["tokenize"]["finished"] >= first["tokenize"]["finished"]

    assert main(["run", str(toml), "--quiet"]) == 0  # and settles again
    assert set(statuses(capsys.readouterr().out).values()) == {"skipped"}

    # --force redoes the stage and those after it; --to stops early
    assert main(["run", str(toml), "--quiet", "--force", "tokenize", "--from", "tokenize"]) == 0
    assert statuses(capsys.readouterr().out) == {"tokenize": "done", "slots": "done"}
    assert main(["run", str(toml), "--dry-run", "--force", "collect", "--to", "rasterize"]) == 0
    plan = capsys.readouterr().out
    assert "collect    redo" in plan and "rasterize  redo" in plan and "tokenize" not in plan.split("why")[1]


@pytest.mark.parametrize("text, args, message", [
    (COLLECT + REST.format(seed=0) + '[eval]\nbenchmark = "moon"\n', [], "[eval] benchmark: unknown benchmark"),
    (COLLECT + REST.format(seed=0) + '[eval]\nbaselines = ["carformer"]\n', [], "[eval] baselines:"),
    (COLLECT + REST.format(seed=0).replace("steps = 4", "stepz = 4"), [], "[slots] train.stepz: unknown key"),
    (COLLECT + REST.format(seed=0).replace("num_slots = 3", "num_slots = 0"), [], "[slots] train.num_slots:"),
    (COLLECT + "[rasterise]\n", [], "unknown stage [rasterise]"),
    (COLLECT + "rutes = 3\n", [], "[collect] rutes: unknown key"),
    (COLLECT.replace("routes = 2", 'routes = "two"'), [], "[collect] routes: expected an integer, got a string"),
    (COLLECT.replace("routes = 2", "routes = 0"), [], "[collect] routes: must be a positive count, got 0"),
    (COLLECT.replace('["grid"]', '["atlantis"]'), [], "[collect] towns: unknown town 'atlantis'"),
    (COLLECT + REST.format(seed=0).replace("enlarge = true", 'enlarge = "yes"'), [],
     "[rasterize] enlarge: expected true or false"),
    (COLLECT + REST.format(seed=0).replace('"50/50/0"', '"1/2"'), [], "[tokenize] split:"),
    ("[tokenize]\n" + COLLECT, [], "[collect] comes after [tokenize]"),
    ("[rasterize]\n", [], "[rasterize] needs [collect]"),
    ("wokers = 2\n" + COLLECT, [], "unknown key 'wokers'"),
    (COLLECT + "[collect\n", [], "not valid TOML"),
    (COLLECT + REST.format(seed=0) + '[dagger]\npolicy = "attributes-quickstart"\n', [], "[dagger] needs [train]"),
    (COLLECT + REST.format(seed=0) + '[train]\nrepresentations = ["attributes"]\n[dagger]\npolicy = "slots-x"\n', [],
     "[dagger] policy: 'slots-x' is not a run of [train] (attributes-quickstart)"),
    (COLLECT + REST.format(seed=0) + '[train]\n[dagger]\npolicy = "slots-quickstart"\nrepresentations = ["x"]\n',
     [], "[dagger] representations: 'x' runs are not retrained by a round (use attributes, slots or bev)"),
    (COLLECT + REST.format(seed=0) + '[train]\n[dagger]\npolicy = "slots-quickstart"\nlater_policy = "x"\n'
     'representations = ["slots"]\n', [],
     "[dagger] later_policy: 'x' is not a run of [train]"),
    (COLLECT + REST.format(seed=0) + '[train]\nrepresentations = ["attributes", "slots"]\n[dagger]\n'
     'policy = "slots-quickstart"\nlater_policy = "attributes-quickstart"\nrounds = 2\nrepresentations = ["slots"]\n',
     [], "[dagger] rounds: round 2 is driven by attributes-quickstart retrained after round 1"),
    (COLLECT + REST.format(seed=0) + '[train]\n[dagger]\npolicy = "slots-quickstart"\nrounds = 0\n', [],
     "[dagger] rounds: must be >= 1, got 0"),
    (COLLECT + REST.format(seed=0) + '[train]\nrepresentations = ["attributes", "slots"]\n[dagger]\npolicy = "slots-quickstart"\nrounds = 2\n', [],
     "[dagger] rounds: round 2 is driven by slots-quickstart retrained after round 1"),
    (COLLECT + REST.format(seed=0) + '[train]\n[train.forecast_tune]\nhorizn = 1\n', [],
     "[train] forecast_tune.horizn: unknown key"),
    (COLLECT + REST.format(seed=0) + '[train]\n[train.forecast_tune]\ndecoded = 0\n', [],
     "[train] forecast_tune.decoded: must be > 0"),
    (COLLECT + REST.format(seed=0) + '[train]\n[train.config.slots]\nvelocty = true\n', [],
     "[train] config.slots.velocty: unknown key (did you mean config.slots.velocity?)"),
    (COLLECT + REST.format(seed=0) + '[train]\n[train.variants.x]\nrepresentation = "attributes"\n'
     '[train.variants.x.attributes]\nvelocity_match = true\n', [],
     "[train] variants.x: attributes.velocity_match acts on slot velocities"),
    (COLLECT + REST.format(seed=0) + '[train]\n[train.variants.x]\nepochs = 1\n', [],
     "[train] variants.x: name its representation"),
    (COLLECT + REST.format(seed=0) + '[train]\n[train.variants.slots-quickstart]\nrepresentation = "slots"\n', [],
     "[train] variants: 'slots-quickstart' is the name of another run"),
    (COLLECT + REST.format(seed=0) + '[train]\n[train.variants.x]\nepochz = 1\n', [],
     "[train] variants.x.epochz: unknown key"),
    (COLLECT + REST.format(seed=0) + '[train]\n[train.variants.x]\nrepresentation = "lidar"\n', [],
     "[train] variants.x: unknown representation 'lidar'"),
    (COLLECT + REST.format(seed=0) + '[train]\n[eval]\ncheckpoints = ["slots-x"]\n', [],
     "[eval] checkpoints: slots-x not among the runs this pipeline makes (slots-quickstart"),
    (COLLECT, ["--from", "tokenize"], "--from tokenize: not in this pipeline"),
    (COLLECT + REST.format(seed=0), ["--from", "rasterize"], "stage collect in ds is missing"),
    (COLLECT + REST.format(seed=0), ["--to", "collect", "--force", "tokenize"], "--force tokenize: outside"),
])
def test_validation_errors_exit_2_with_one_line_and_write_nothing(tmp_path, monkeypatch, capsys, text, args, message):
    monkeypatch.chdir(tmp_path)
    toml = write(tmp_path, text)
    assert main(["run", str(toml), "--quiet", *args]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1, err
    assert message in err and (args or str(toml) in err), err  # file errors name the file
    assert not (tmp_path / "ds").exists()


def test_dry_run_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(write(tmp_path, COLLECT + REST.format(seed=0))), "--dry-run"]) == 0
    assert "collect    run" in capsys.readouterr().out
    assert not (tmp_path / "ds").exists()


def test_a_failing_stage_stops_the_run_with_exit_1_and_the_next_run_resumes(small_dataset, tmp_path, monkeypatch,
                                                                            capsys):
    """Also: a dataset collected outside a pipeline, with the same parameters, is adopted."""
    root = tmp_path / "ds"
    shutil.copytree(small_dataset[0], root)
    monkeypatch.chdir(tmp_path)
    toml = write(tmp_path, COLLECT + REST.format(seed=0))

    def boom(self, root, ctx):
        raise RuntimeError("disk on fire")

    with monkeypatch.context() as patch:
        patch.setattr(pipeline.STAGES["rasterize"], "run", boom)
        assert main(["run", str(toml), "--quiet"]) == 1
    out, err = capsys.readouterr()
    assert statuses(out) == {"collect": "skipped", "rasterize": "failed"}  # tokenize never started
    assert "RuntimeError: disk on fire" in out and "stage rasterize failed" in err

    assert main(["run", str(toml), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out) == {"collect": "skipped", "rasterize": "done", "tokenize": "done",
                                                 "slots": "done"}


def test_a_stage_redone_by_hand_or_an_output_deleted_makes_the_later_stages_run_again(small_dataset, tmp_path,
                                                                                      monkeypatch, capsys):
    """The manifest alone does not keep a stage current: rasterize redone outside `bevkit run`
    reruns the stages after it, and a deleted output reruns its stage and the later ones."""
    from bevkit.stages.rasterize import rasterize

    shutil.copytree(small_dataset[0], tmp_path / "ds")
    monkeypatch.chdir(tmp_path)
    toml = write(tmp_path, COLLECT + REST.format(seed=0).split("[slots]")[0])  # collect, rasterize, tokenize
    assert main(["run", str(toml), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["run", str(toml), "--quiet"]) == 0
    assert set(statuses(capsys.readouterr().out).values()) == {"skipped"}

    rasterize(tmp_path / "ds", pipeline.load_pipeline(toml).stage("rasterize").config.raster, force=True,
              progress=False)  # the same parameters, redone by hand
    assert main(["run", str(toml), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert statuses(out) == {"collect": "skipped", "rasterize": "skipped", "tokenize": "done"}, out
    assert "tokenize: redo (its inputs changed)" in out

    shutil.rmtree(tmp_path / "ds" / "bev")
    assert main(["run", str(toml), "--quiet", "--dry-run"]) == 0
    assert "its output bev is gone" in capsys.readouterr().out
    assert main(["run", str(toml), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out) == {"collect": "skipped", "rasterize": "done", "tokenize": "done"}
    assert (tmp_path / "ds" / "bev").is_dir()
    (tmp_path / "ds" / "tokenizers.json").unlink()
    assert main(["run", str(toml), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out) == {"collect": "skipped", "rasterize": "skipped", "tokenize": "done"}
    assert (tmp_path / "ds" / "tokenizers.json").is_file()


def test_a_changed_train_run_is_redone_alone(small_dataset, tmp_path, monkeypatch, capsys):
    """Renaming the slots store changes the slots run's parameters only: the attributes run,
    whose record still matches, keeps its checkpoint."""
    shutil.copytree(small_dataset[0], tmp_path / "ds")  # adopted: the same [collect] parameters
    monkeypatch.chdir(tmp_path)
    train = ('[train]\nrepresentations = ["slots", "attributes"]\n[train.config]\npreset = "quickstart"\n'
             'epochs = 1\n[train.config.slots]\nstore = "{name}"\n')
    first = COLLECT + REST.format(seed=0).replace("[slots]\n", '[slots]\nname = "a"\n') + train.format(name="a")
    assert main(["run", str(write(tmp_path, first)), "--quiet"]) == 0
    capsys.readouterr()
    runs = tmp_path / "ds" / "carformer"
    before = {d.name: (d / "best.pt").read_bytes() for d in runs.iterdir()}
    assert len(before) == 2

    second = first.replace('name = "a"', 'name = "b"').replace('store = "a"', 'store = "b"')
    assert main(["run", str(write(tmp_path, second)), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out)["train"] == "done"
    after = {d.name: (d / "best.pt").read_bytes() for d in runs.iterdir()}
    attributes = next(n for n in before if n.startswith("attributes"))
    slots = next(n for n in before if n.startswith("slots"))
    assert after[attributes] == before[attributes]  # kept
    assert after[slots] != before[slots]  # retrained on the new store
    assert manifest(tmp_path / "ds")[f"train:{slots}"]["params"]["slots_name"] == "b"


def test_only_a_stage_named_in_force_is_requested():
    """Stages redone because an earlier one was get force but not `requested`: the eval stage
    then keeps its still-valid drive results."""
    step = pipeline.decide("eval", None, {}, "u", forced=True, upstream_forced=False, upstream_ran=False)
    assert step.force and step.requested
    step = pipeline.decide("eval", None, {}, "u", forced=False, upstream_forced=True, upstream_ran=True)
    assert step.force and not step.requested


def test_a_new_closed_loop_version_makes_the_dagger_and_eval_stages_stale(tmp_path, monkeypatch):
    """A round and a drive record how the backend simulated the learner's ego; the stages'
    parameters hold it too, so a pipeline redoes them when it changes."""
    from bevkit import backends

    text = (COLLECT + REST.format(seed=0) + '[train]\nrepresentations = ["attributes"]\n[dagger]\n'
            'policy = "attributes-quickstart"\n[eval]\nbenchmark = "sumo-smoke"\n')
    p = pipeline.load_pipeline(write(tmp_path, text))
    before = {name: p.params_hash(name) for name in ("train", "dagger", "eval")}
    monkeypatch.setitem(backends.CLOSED_LOOP, "sumo", backends.CLOSED_LOOP["sumo"] + 1)
    p = pipeline.load_pipeline(write(tmp_path, text))
    after = {name: p.params_hash(name) for name in ("train", "dagger", "eval")}
    assert after["train"] == before["train"]
    assert after["dagger"] != before["dagger"] and after["eval"] != before["eval"]
    step = pipeline.decide("dagger", {"params": p.params("dagger") | {"closed_loop": 1}, "params_hash": "x",
                                      "status": "complete"}, p.params("dagger"), "u", False, False, False)
    assert step.action == "redo" and step.changed == ("closed_loop",)


def test_a_dagger_round_retrains_its_runs_and_eval_drives_them(small_dataset, tmp_path, monkeypatch, capsys):
    """[dagger]: the [train] run drives a round, the attributes run is retrained on it under
    its own name; a slots run added later reuses the round (rasterised and encoded for it,
    the expert stages' entries untouched) and keeps the attributes run; [eval] picks them up;
    a run of the pipeline with nothing changed skips it all."""
    shutil.copytree(small_dataset[0], tmp_path / "ds")
    monkeypatch.chdir(tmp_path)
    text = (COLLECT + REST.format(seed=0) + '[train]\nrepresentations = ["attributes", "slots"]\n[train.config]\n'
            'preset = "quickstart"\nepochs = 1\n[dagger]\npolicy = "attributes-quickstart"\nbeta = 0.5\n')
    assert main(["run", str(write(tmp_path, text)), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert statuses(out)["dagger"] == "done" and "mixed driver DS" in out
    before = manifest(tmp_path / "ds")
    assert before["dagger"]["status"] == before["dagger:d1"]["status"] == "complete"
    assert before["train:attributes-quickstart-d1"]["params"]["dagger"] == ["d1"]
    assert "train:slots-quickstart-d1" not in before

    text += 'representations = ["attributes", "slots"]\n'
    toml = write(tmp_path, text)
    assert main(["run", str(toml), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out)["dagger"] == "done"
    m = manifest(tmp_path / "ds")
    for entry in ("rasterize:bev", "slots:default", "slots-extract:default"):
        assert m[entry] == before[entry], entry
    for kept in ("dagger:d1", "train:attributes-quickstart-d1"):  # reloaded, not driven or trained again
        assert m[kept]["started"] == before[kept]["started"] and m[kept]["counts"] == before[kept]["counts"], kept
    assert m["train:slots-quickstart-d1"]["params"]["dagger"] == ["d1"]
    assert (tmp_path / "ds" / "carformer" / "slots-quickstart-d1" / "best.pt").exists()
    from bevkit.stages.dagger_round import dagger_episodes
    episodes = dagger_episodes(tmp_path / "ds", "d1")
    assert episodes and all((tmp_path / "ds" / "bev" / f"{e}.zarr").is_dir() and
                            (tmp_path / "ds" / "slots" / "default" / f"{e}.zarr").is_dir() for e in episodes)
    assert main(["run", str(toml), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out)["dagger"] == "skipped"
    p = pipeline.load_pipeline(write(tmp_path, text + '[eval]\nbenchmark = "sumo-smoke"\n', "e.toml"))
    assert set(p.stage("eval").config.checkpoints) == {"attributes-quickstart", "slots-quickstart",
                                                         "attributes-quickstart-d1", "slots-quickstart-d1"}

    # a second round: driven by the policy retrained after d1, in the next traffic seed; its
    # runs learn from both rounds; d1 and the runs trained on it alone are kept
    text += "rounds = 2\n"
    assert main(["run", str(write(tmp_path, text)), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out)["dagger"] == "done"
    after = manifest(tmp_path / "ds")
    for kept in ("dagger:d1", "train:attributes-quickstart-d1", "train:slots-quickstart-d1"):
        assert after[kept]["started"] == m[kept]["started"], kept
    d2 = after["dagger:d2"]["params"]
    assert d2["seed"] == 1 and d2["checkpoint_hash"] == file_hash(
        tmp_path / "ds" / "carformer" / "attributes-quickstart-d1" / "best.pt")
    for run in ("attributes-quickstart-d2", "slots-quickstart-d2"):
        assert after[f"train:{run}"]["params"]["dagger"] == ["d1", "d2"], run
    assert set(after["dagger"]["counts"]["rounds"]) == {"d1", "d2"}

    # a [train] change for the slots run only: [dagger] is redone because [train] was, yet both
    # rounds, still driven by the same attributes runs, are kept, and so are the attributes runs
    # retrained on them (their records match); the slots runs are retrained
    text = text.replace("epochs = 1\n", "epochs = 1\n[train.config.slots]\nforecast_residual = true\n", 1)
    assert main(["run", str(write(tmp_path, text)), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out)["dagger"] == "done"
    last = manifest(tmp_path / "ds")
    for kept in ("train:attributes-quickstart", "dagger:d1", "dagger:d2", "train:attributes-quickstart-d1",
                 "train:attributes-quickstart-d2"):
        assert last[kept]["started"] == after[kept]["started"], kept
    for redone in ("train:slots-quickstart-d1", "train:slots-quickstart-d2"):
        assert last[redone]["started"] != after[redone]["started"], redone
        assert last[redone]["params"]["forecast_residual"] is True, redone

    # [train] redone as a whole (--force train): every run the rounds retrained is trained again
    assert main(["run", str(write(tmp_path, text)), "--quiet", "--force", "train"]) == 0
    forced = manifest(tmp_path / "ds")
    assert forced["train:attributes-quickstart-d1"]["started"] != last["train:attributes-quickstart-d1"]["started"]


def test_a_forecast_tune_fine_tunes_each_slots_run_and_follows_it_when_it_is_retrained(small_dataset, tmp_path,
                                                                                       monkeypatch, capsys):
    """[train.forecast_tune]: RUN-f1 starts from the slots run's best checkpoint (its hash
    recorded), forecasts t+1 with the decoded loss, is forecast by [eval] but not driven; a
    retrained slots run redoes it, a touched tune redoes it alone."""
    shutil.copytree(small_dataset[0], tmp_path / "ds")
    monkeypatch.chdir(tmp_path)
    text = (COLLECT + REST.format(seed=0) + '[train]\nrepresentations = ["slots", "attributes"]\n'
            '[train.config]\npreset = "quickstart"\nepochs = 1\n[train.forecast_tune]\nepochs = 1\ndecoded = 1.0\n')
    assert main(["run", str(write(tmp_path, text)), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out)["train"] == "done"
    runs = tmp_path / "ds" / "carformer"
    assert sorted(d.name for d in runs.iterdir()) == ["attributes-quickstart", "slots-quickstart",
                                                      "slots-quickstart-f1"]
    m = manifest(tmp_path / "ds")
    tune = m["train:slots-quickstart-f1"]["params"]
    assert tune["forecast"] == 1 and tune["forecast_decoded"] == 1.0 and tune["epochs"] == 1
    assert tune["init_sha"] == file_hash(runs / "slots-quickstart" / "best.pt")
    assert set(m["train"]["counts"]) == {"attributes-quickstart", "slots-quickstart", "slots-quickstart-f1"}
    p = pipeline.load_pipeline(write(tmp_path, text + '[eval]\nbenchmark = "sumo-smoke"\n', "e.toml"))
    assert p.stage("eval").config.checkpoints == ("slots-quickstart", "attributes-quickstart")
    assert p.stage("eval").config.forecast_checkpoints == ("slots-quickstart-f1",)

    def started() -> dict:
        return {k: v["started"] for k, v in manifest(tmp_path / "ds").items() if k.startswith("train:")}

    before = started()
    assert main(["run", str(write(tmp_path, text.replace("decoded = 1.0", "decoded = 2.0"))), "--quiet"]) == 0
    after = started()
    assert after["train:slots-quickstart"] == before["train:slots-quickstart"]  # the tune alone is redone
    assert after["train:slots-quickstart-f1"] != before["train:slots-quickstart-f1"]
    capsys.readouterr()

    text = text.replace("decoded = 1.0", "decoded = 2.0").replace("epochs = 1\n[train.forecast_tune]",
                                                                  "epochs = 2\n[train.forecast_tune]")
    assert main(["run", str(write(tmp_path, text)), "--quiet"]) == 0
    again = started()
    assert again["train:slots-quickstart-f1"] != after["train:slots-quickstart-f1"]  # its start was retrained
    assert manifest(tmp_path / "ds")["train:slots-quickstart-f1"]["params"]["init_sha"] == \
        file_hash(runs / "slots-quickstart" / "best.pt")
    assert main(["run", str(write(tmp_path, text)), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out)["train"] == "skipped"


def test_a_train_variant_is_a_run_of_its_own_settings_that_dagger_retrains_and_eval_drives(small_dataset, tmp_path,
                                                                                          monkeypatch, capsys):
    """[train.variants.NAME]: a run named NAME with its keys over [train.config]; touching it
    redoes it alone; [dagger] retrains it when its representation is named, and its round's
    scenes are made for the object slots it reads; [eval] drives it."""
    from bevkit.stages.dagger import scene_stores

    shutil.copytree(small_dataset[0], tmp_path / "ds")
    monkeypatch.chdir(tmp_path)
    text = (COLLECT + REST.format(seed=0) + '[train]\nrepresentations = ["attributes"]\n[train.config]\n'
            'preset = "quickstart"\nepochs = 1\nkeep_standing = 0.5\n[train.variants.attributes-fw1]\n'
            'representation = "attributes"\nforecast_weight = 1.0\n')
    assert main(["run", str(write(tmp_path, text)), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out)["train"] == "done"
    m = manifest(tmp_path / "ds")
    plain, variant = m["train:attributes-quickstart"]["params"], m["train:attributes-fw1"]["params"]
    assert variant["forecast_weight"] == 1.0 != plain["forecast_weight"]
    assert variant["keep_standing"] == plain["keep_standing"] == 0.5  # [train.config] under it
    assert set(m["train"]["counts"]) == {"attributes-quickstart", "attributes-fw1"}

    runs = tmp_path / "ds" / "carformer"
    before = {n: file_hash(runs / n / "best.pt") for n in ("attributes-quickstart", "attributes-fw1")}
    text = text.replace("forecast_weight = 1.0", "forecast_weight = 2.0")
    assert main(["run", str(write(tmp_path, text)), "--quiet"]) == 0
    after = manifest(tmp_path / "ds")
    # (the runs take under a second: the manifest's stamps would not tell them apart)
    assert after["train:attributes-quickstart"]["started"] == m["train:attributes-quickstart"]["started"]
    assert file_hash(runs / "attributes-quickstart" / "best.pt") == before["attributes-quickstart"]
    assert file_hash(runs / "attributes-fw1" / "best.pt") != before["attributes-fw1"]
    assert after["train:attributes-fw1"]["params"]["forecast_weight"] == 2.0
    assert main(["run", str(write(tmp_path, text)), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out)["train"] == "skipped"

    text += ('[train.variants.attributes-fw1.attributes]\nobject_slots = "default"\n[dagger]\npolicy = "attributes-quickstart"\n'
             'later_policy = "attributes-fw1"\nrounds = 2\n[eval]\nbenchmark = "sumo-smoke"\n')
    p = pipeline.load_pipeline(write(tmp_path, text, "d.toml"))
    dagger = p.stage("dagger").config
    assert [n for n, _ in dagger.runs(1)] == ["attributes-quickstart-d1", "attributes-fw1-d1"]
    root = tmp_path / "ds"
    assert Path(dagger.round(root, 1).checkpoint) == root / "carformer" / "attributes-quickstart" / "best.pt"
    assert Path(dagger.round(root, 2).checkpoint) == root / "carformer" / "attributes-fw1-d1" / "best.pt"
    assert scene_stores(dagger) == [("bev", "default")]  # the variant reads object slots
    assert p.stage("eval").config.checkpoints == ("attributes-quickstart", "attributes-fw1",
                                                  "attributes-quickstart-d1", "attributes-fw1-d1",
                                                  "attributes-quickstart-d2", "attributes-fw1-d2")


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[1] / "pipelines").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_pipeline_validates(path):
    """A pipeline the README tells users to run is checked as `bevkit run` checks it, before any work."""
    p = pipeline.load_pipeline(path)
    assert [s.name for s in p.stages][:2] == ["collect", "rasterize"]


SEVERAL_STORES = """
[[rasterize]]
enlarge = true

[[rasterize]]
bev = "plain"
enlarge = false

[tokenize]
split = "50/50/0"
speed_bins = 6
waypoint_bins = 8
target_bins = 6
{slots}"""
SAVI = """
[[slots]]
name = "{name}"
bev = "{bev}"
[slots.train]
num_slots = {k}
resolution = 32
steps = 4
batch_size = 2
warmup = 1
eval_clips = 4
"""


def test_a_pipeline_makes_several_bev_and_savi_stores_each_a_stage_of_its_own(small_dataset, tmp_path, monkeypatch,
                                                                              capsys):
    from bevkit.stores.dataset import Dataset

    shutil.copytree(small_dataset[0], tmp_path / "ds")
    monkeypatch.chdir(tmp_path)
    slots = SAVI.format(name="k3", bev="bev", k=3) + SAVI.format(name="k2-plain", bev="plain", k=2)
    toml = write(tmp_path, COLLECT + SEVERAL_STORES.format(slots=slots))
    steps = ["collect", "rasterize:bev", "rasterize:plain", "tokenize", "slots:k3", "slots:k2-plain"]
    assert pipeline.load_pipeline(toml).names() == steps
    assert main(["run", str(toml), "--quiet"]) == 0
    assert statuses(capsys.readouterr().out) == dict.fromkeys(steps, "done") | {"collect": "skipped"}
    ds = Dataset(tmp_path / "ds")
    assert ds.raster_params("bev")["enlarge"] and not ds.raster_params("plain")["enlarge"]
    assert ds.slots_extraction("k2-plain")["bev"] == "plain" and ds.slots_extraction("k3")["bev"] == "bev"
    assert main(["run", str(toml), "--quiet"]) == 0
    assert set(statuses(capsys.readouterr().out).values()) == {"skipped"}
    assert main(["run", str(toml), "--quiet", "--dry-run", "--force", "slots:k3"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"slots:k3 +redo +--force", out), out
    assert re.search(r"slots:k2-plain +redo +an earlier stage was redone", out), out  # the chain: stages after it too


@pytest.mark.parametrize("text,message", [
    (SEVERAL_STORES.format(slots=SAVI.format(name="a", bev="bev", k=2) * 2),
     "two [[slots]] tables make the same store (slots:a): give each its own name"),
    ("[[tokenize]]\nsplit = \"50/50/0\"\n[[tokenize]]\nsplit = \"80/10/10\"\n",
     "[[tokenize]]: a pipeline holds one [tokenize] (several tables are for the stages that make a store each: "
     "rasterize, slots, vqvae)"),
])
def test_several_tables_of_a_stage_are_refused_where_they_would_make_one_thing(tmp_path, text, message):
    with pytest.raises(pipeline.PipelineError, match=re.escape(message)):
        pipeline.load_pipeline(write(tmp_path, COLLECT + text))


def test_a_dagger_round_retrains_a_bev_run_on_its_episodes_rasterised(small_dataset, tmp_path, monkeypatch, capsys):
    """VQ-VAE-code runs follow the same recipe as the others: the round's episodes go into
    their BEV store and the run is retrained on the expert's episodes and the round's."""
    from bevkit.stages.dagger_round import dagger_episodes

    shutil.copytree(small_dataset[0], tmp_path / "ds")
    monkeypatch.chdir(tmp_path)
    text = (COLLECT + REST.format(seed=0).split("[slots]")[0] +
            "[vqvae]\nsteps = 2\nbatch_size = 2\ncodebook_size = 16\n"
            '[train]\nrepresentations = ["attributes", "bev"]\n[train.config]\npreset = "quickstart"\nepochs = 1\n'
            '[dagger]\npolicy = "attributes-quickstart"\nbeta = 0.5\nrepresentations = ["attributes", "bev"]\n')
    assert main(["run", str(write(tmp_path, text)), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert statuses(out)["dagger"] == "done", out
    m = manifest(tmp_path / "ds")
    assert m["train:bev-quickstart-d1"]["params"]["dagger"] == ["d1"]
    assert (tmp_path / "ds" / "carformer" / "bev-quickstart-d1" / "best.pt").is_file()
    episodes = dagger_episodes(tmp_path / "ds", "d1")
    assert episodes and all((tmp_path / "ds" / "bev" / f"{e}.zarr").is_dir() for e in episodes)
    assert not (tmp_path / "ds" / "slots").exists()  # no slots store to encode them into
