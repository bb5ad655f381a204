"""A refused command writes nothing: its inputs are checked before its stage is recorded."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from bevkit.cli import main


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def savi_checkpoint(tmp_path_factory) -> Path:
    """An untrained SAVi's checkpoint: enough for the commands to get past reading it."""
    from bevkit.slots.model import SAVi, preset, save_checkpoint

    path = tmp_path_factory.mktemp("savi") / "checkpoint.pt"
    save_checkpoint(path, SAVi(preset("cpu")))
    return path


def _refused(root: Path, argv: list[str], capsys) -> str:
    before = _files(root)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert _files(root) == before  # no manifest record, no output folder
    return err


def test_slots_train_before_rasterize_is_refused_and_writes_nothing(small_dataset, tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(small_dataset[0], root)
    assert "no BEV store" in _refused(root, ["slots", "train", str(root), "--steps", "2", "--quiet"], capsys)


def test_slots_extract_from_no_such_bev_store_is_refused_and_writes_nothing(rastered_dataset, savi_checkpoint,
                                                                            tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(rastered_dataset, root)
    err = _refused(root, ["slots", "extract", str(root), "--checkpoint", str(savi_checkpoint), "--bev", "nosuch",
                          "--quiet"], capsys)
    assert "nosuch" in err


def test_train_from_an_init_of_the_wrong_kind_is_refused_and_writes_nothing(rastered_dataset, savi_checkpoint,
                                                                            tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(rastered_dataset, root)
    _refused(root, ["train", str(root), "--representation", "attributes", "--epochs", "1", "--quiet",
                    "--init", str(savi_checkpoint), "--name", "wrong"], capsys)
