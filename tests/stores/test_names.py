"""A name a user gives becomes one folder inside the dataset: a name that would leave it is
refused with exit 2 before any work, and nothing outside the dataset folder is ever deleted."""
import json
from pathlib import Path

import pytest

from bevkit import pipeline
from bevkit.carformer.config import TrainConfig
from bevkit.stages.train import TrainStageConfig
from bevkit.cli import main
from bevkit.stores.dataset import Dataset
from bevkit.stores.names import BadName, bev_store_name, plain_name, remove_inside

ESCAPES = ["../..", "..", ".", "../x", "a/b", "/tmp/elsewhere", "", ".hidden", "-x", "a\\b", "x" * 129]


@pytest.mark.parametrize("name", ESCAPES)
def test_a_name_that_is_not_one_plain_folder_is_refused(name):
    with pytest.raises(BadName, match="not a plain folder name"):
        plain_name(name, "run name")


@pytest.mark.parametrize("name", ["default", "slots-cpu-reference-d2", "attributes_v1.2", "grid@3", "RUN-f1"])
def test_plain_names_pass(name):
    assert plain_name(name) == name


def test_path_builders_refuse_escaping_names(tmp_path):
    with pytest.raises(BadName):
        Dataset(tmp_path).carformer_dir("../..")
    with pytest.raises(BadName):
        Dataset(tmp_path).slots_dir("/abs")
    with pytest.raises(BadName, match="uses for something else"):
        bev_store_name("episodes")


def test_remove_inside_never_deletes_the_dataset_or_outside_it(tmp_path):
    root = tmp_path / "ds"
    (root / "carformer" / "run").mkdir(parents=True)
    (tmp_path / "keep.txt").write_text("x")
    for bad in (root, root / "carformer" / ".." / "..", tmp_path / "keep.txt", Path("/")):
        with pytest.raises(BadName, match="not inside the dataset"):
            remove_inside(root, bad)
    assert (tmp_path / "keep.txt").exists() and root.is_dir()
    remove_inside(root, root / "carformer" / "run")
    assert not (root / "carformer" / "run").exists() and (root / "carformer").is_dir()


def _fake_dataset(tmp_path: Path) -> Path:
    """A dataset folder with a manifest and one episode, and a file beside it."""
    root = tmp_path / "outer" / "ds"
    (root / "episodes" / "e0").mkdir(parents=True)
    (root / "episodes" / "e0" / "frames.parquet").write_bytes(b"x")
    (root / "manifest.json").write_text(json.dumps({"version": 1, "stages": {}}))
    (tmp_path / "outer" / "sentinel.txt").write_text("keep me")
    return root


def _snapshot(tmp_path: Path) -> dict:
    return {str(p.relative_to(tmp_path)): p.read_bytes() if p.is_file() else None for p in sorted(tmp_path.rglob("*"))}


COMMANDS = [
    ["train", "{ds}", "--name", "../..", "--force"],
    ["train", "{ds}", "--name", "{abs}"],
    ["train", "{ds}", "--slots-name", "../x"],
    ["train", "{ds}", "--dagger", "d1", "--dagger", "../d2"],
    ["slots", "train", "{ds}", "--name", "../../x", "--force"],
    ["slots", "train", "{ds}", "--bev", "../bev"],
    ["slots", "extract", "{ds}", "--name", "../../x"],
    ["vqvae", "train", "{ds}", "--name", "../x", "--force"],
    ["rasterize", "{ds}", "--bev", "..", "--force"],
    ["viz", "{ds}", "--bev", "../.."],
    ["dagger", "{ds}", "--checkpoint", "{ck}", "--name", "../x", "--force"],
    ["eval", "drive", "{ds}", "--policy", "expert", "--name", "../x"],
]


@pytest.mark.parametrize("argv", COMMANDS, ids=[" ".join(c[:2]) + " " + c[-2 if c[-1] == "--force" else -1][:8]
                                                 for c in COMMANDS])
def test_every_command_refuses_an_escaping_name_and_changes_nothing(tmp_path, capsys, argv):
    root = _fake_dataset(tmp_path)
    ck = tmp_path / "outer" / "ck.pt"
    ck.write_bytes(b"not used")
    before = _snapshot(tmp_path)
    args = [a.format(ds=root, abs=tmp_path / "abs", ck=ck) for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "plain folder name" in err, err
    assert _snapshot(tmp_path) == before


def test_pipeline_names_are_checked_before_any_work(tmp_path):
    base = 'dataset = "ds"\n[collect]\ntowns = ["grid"]\nroutes = 1\n'
    bad = {
        "rasterize bev": base + '[rasterize]\nbev = "../bev"\n',
        "slots name": base + '[rasterize]\n[tokenize]\n[slots]\nname = "../../s"\n',
        "variant": base + '[rasterize]\n[tokenize]\n[train]\nrepresentations = ["attributes"]\n'
                          '[train.variants."../v"]\nrepresentation = "attributes"\n',
    }
    for what, text in bad.items():
        path = tmp_path / "p.toml"
        path.write_text(text)
        with pytest.raises(pipeline.PipelineError, match="plain folder name|is a folder"):
            pipeline.load_pipeline(path)
    with pytest.raises(ValueError, match="plain folder name"):
        TrainStageConfig(variants=(("a/b", TrainConfig()),))
    with pytest.raises(ValueError, match="plain folder name"):
        TrainConfig.from_values({"slots": {"store": "../s"}})
