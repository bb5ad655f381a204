"""`bevkit train`'s keys: nested per representation, set by --config / --set as a pipeline's
[train.config] sets them, listed by --list-keys; the same keys give the same manifest record."""
import json
import shutil
import tomllib

import pytest

from bevkit.carformer.config import TrainConfig
from bevkit.cli import main
from bevkit.pipeline_config import coerce
from bevkit.stages.registry import STAGES

# the pipeline's [train.config] and the command line below name the same run
PIPELINE_CONFIG = """
[train.config]
preset = "quickstart"
epochs = 1
batch_size = 16
forecast_weight = 4.0
keep_standing = 0.5
[train.config.slots]
forecast_standardise = true
forecast_residual = true
[train.config.attributes]
object_radius = 50.0
augment_shift = 1.0
"""
# the slots run's keys on the command line (an attribute run's table would be refused there)
CLI_KEYS = ["--epochs", "1", "--batch-size", "16", "--set", "forecast_weight=4", "--set", "keep_standing=0.5",
            "--set", "slots.forecast_standardise=true", "--set", "slots.forecast_residual=true"]


def test_list_keys_prints_every_key_with_its_type_default_and_help(capsys):
    assert main(["train", "--list-keys"]) == 0
    rows = {line.split()[0]: line.split(None, 3)[1:] for line in capsys.readouterr().out.splitlines()}
    assert rows["slots.velocity"][:2] == ["bool", "false"] and "velocity" in rows["slots.velocity"][2]
    assert rows["attributes.object_radius"][:2] == ["float", "30.0"] and "[m]" in rows["attributes.object_radius"][2]
    assert rows["epochs"][:2] == ["int", "3"]
    assert rows["bev.vqvae"][1] == "(none)"
    assert "slots" not in rows  # the tables themselves are not keys
    assert all(len(r) == 3 and r[2] for r in rows.values())  # every key has its line of help


def test_train_help_shows_at_most_20_options(capsys):
    assert main(["train", "--help"]) == 0
    options = [line for line in capsys.readouterr().out.splitlines() if line.lstrip().startswith("--")]
    assert 10 <= len(options) <= 20, options


@pytest.mark.parametrize("args, message", [
    (["--set", "slots.velocty=true"], "slots.velocty: unknown key (did you mean slots.velocity?)"),
    (["--set", "epochz=3"], "epochz: unknown key (did you mean epochs?)"),
    (["--set", "epochs=three"], "epochs: expected an integer, got a string ('three')"),
    (["--set", "slots.velocity=1"], "slots.velocity: expected true or false"),
    (["--set", "epochs"], "expected KEY=VALUE"),
    (["--set", "slots=3"], "slots: expected a table"),
    (["--set", "context=9"], "context"),
    (["--representation", "attributes", "--set", "slots.velocity=true"],
     "slots.velocity acts on slots runs; this run's representation is attributes"),
])
def test_bad_keys_and_values_exit_2_with_one_line(tmp_path, capsys, args, message):
    (tmp_path / "manifest.json").write_text('{"stages": {}}')
    assert main(["train", str(tmp_path), "--quiet", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "carformer").exists()


def test_a_config_file_is_read_as_a_pipelines_train_config(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[slots]\nvelocityy = true\n")
    (tmp_path / "manifest.json").write_text('{"stages": {}}')
    assert main(["train", str(tmp_path), "--config", str(bad)]) == 2
    assert "slots.velocityy: unknown key (did you mean slots.velocity?)" in capsys.readouterr().err
    bad.write_text("[slots\n")
    assert main(["train", str(tmp_path), "--config", str(bad)]) == 2
    assert f"{bad}: not valid TOML" in capsys.readouterr().err


def test_presets_give_the_sizes_and_keys_override_them():
    cfg = TrainConfig.from_values({"preset": "cpu-reference", "epochs": 2, "slots": {"velocity": True}})
    assert (cfg.n_layer, cfg.n_embd, cfg.epochs, cfg.slots.velocity, cfg.slots.store) == (4, 128, 2, True, "default")
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        TrainConfig.from_values({"preset": "huge"})


def _records(root) -> dict:
    stages = json.loads((root / "manifest.json").read_text())["stages"]
    return {k: v["params"] for k, v in stages.items() if k.startswith("train:")}


def test_a_pipelines_train_config_and_the_cli_give_the_same_record(fitted, tmp_path, capsys):
    """Trained once from the command line, the run's manifest record holds exactly the
    parameters the pipeline's [train.config] gives the same run (what `bevkit run` compares)."""
    root = tmp_path / "ds"
    shutil.copytree(fitted, root)
    table = tomllib.loads('[train]\nrepresentations = ["attributes", "slots"]\n' + PIPELINE_CONFIG)["train"]
    kind = STAGES["train"]  # as `bevkit run` reads the table
    runs = dict(kind.from_values(coerce(table, kind.keys(), "")).config.runs())
    config_file = tmp_path / "run.toml"  # the attribute run's keys from a file, as --config reads it
    config_file.write_text(PIPELINE_CONFIG.replace("[train.config]", "").replace("[train.config.", "["))
    for rep, keys in (("attributes", ["--config", str(config_file)]), ("slots", CLI_KEYS)):
        assert main(["train", str(root), "--representation", rep, "--quiet", *keys]) == 0
        record = _records(root)[f"train:{rep}-quickstart"]
        want = runs[f"{rep}-quickstart"].params()
        assert {k: v for k, v in record.items() if k not in ("model", "tokenizers")} == json.loads(json.dumps(want))
    capsys.readouterr()
