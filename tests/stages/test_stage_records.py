"""A stage's command and a pipeline's table of it build the same stage: the same keys, the same
validation, the same manifest record."""
from __future__ import annotations

import shutil

import pytest

from bevkit import pipeline
from bevkit.cli import main
from bevkit.pipeline_config import ConfigError
from bevkit.stages.base import Stage
from bevkit.stages.registry import ORDER, STAGES
from bevkit.stores.manifest import Manifest


def test_commands_and_a_pipeline_record_the_same_stages(small_dataset, tmp_path, monkeypatch, capsys):
    src, cfg, _ = small_dataset
    root = tmp_path / "ds"
    shutil.copytree(src, root)
    assert main(["rasterize", str(root), "--seed", "3", "--crowded-colours", "nearest", "--quiet"]) == 0
    assert main(["fit-tokenizers", str(root), "--split", "50/50/0", "--speed-bins", "6", "--quiet"]) == 0
    assert main(["vqvae", "train", str(root), "--steps", "2", "--batch-size", "2", "--codebook-size", "16",
                 "--quiet"]) == 0
    towns = ", ".join(f'"{t}"' for t in cfg.towns)
    toml = tmp_path / "p.toml"
    toml.write_text(f'dataset = "ds"\n[collect]\ntowns = [{towns}]\nroutes = {cfg.routes}\n'
                    f'route_length = {cfg.route_length}\n'
                    '[rasterize]\nseed = 3\ncrowded_colours = "nearest"\n'
                    '[tokenize]\nsplit = "50/50/0"\nspeed_bins = 6\n'
                    '[vqvae]\nsteps = 2\nbatch_size = 2\ncodebook_size = 16\n')
    pipe = pipeline.load_pipeline(toml)
    manifest = Manifest.load(root)
    for name in ("collect", "rasterize", "tokenize", "vqvae"):
        assert manifest.stage(pipe.record(name))["params_hash"] == pipe.params_hash(name), name
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["run", str(toml), "--dry-run"]) == 0
    plan = capsys.readouterr().out
    for name in ("collect", "rasterize", "tokenize", "vqvae"):  # made by hand, with the same parameters
        assert any(line.split()[:2] == [name, "skip"] for line in plan.splitlines()), plan


@pytest.mark.parametrize("argv, table, message", [
    (["rasterize", "{root}", "--bev", "x/y"], '[rasterize]\nbev = "x/y"\n', "plain folder name"),
    (["fit-tokenizers", "{root}", "--split", "1/2"], '[tokenize]\nsplit = "1/2"\n', "split"),
    (["vqvae", "train", "{root}", "--preset", "huge"], '[vqvae]\npreset = "huge"\n', "unknown VQ-VAE preset"),
])
def test_a_bad_value_is_refused_alike_by_the_command_and_the_pipeline(argv, table, message, small_dataset,
                                                                       tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(small_dataset[0], root)
    assert main([a.format(root=root) for a in argv]) == 2
    command_error = capsys.readouterr().err
    toml = tmp_path / "p.toml"
    toml.write_text('dataset = "ds"\n[collect]\n' + table)
    with pytest.raises(pipeline.PipelineError) as e:
        pipeline.load_pipeline(toml)
    assert message in command_error and message in str(e.value)


def test_every_stage_is_registered_in_order_with_a_validated_config():
    assert ORDER == ("collect", "rasterize", "tokenize", "slots", "vqvae", "train", "dagger", "eval")
    for name, kind in STAGES.items():
        assert issubclass(kind, Stage) and kind.name == name
        assert all(r in ORDER[:ORDER.index(name)] for r in kind.requires), name
        assert hasattr(kind.config_class, "__post_init__"), name  # its rules live in one place
    with pytest.raises(ConfigError):
        STAGES["collect"].from_values({"towns": ("grid", "grid")})
    with pytest.raises(ValueError, match="positive"):
        STAGES["tokenize"].from_values({"speed_bins": 0})
