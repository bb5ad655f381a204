"""Malformed input of every kind, through the command line: each case exits with its code,
prints one line on stderr naming the file or option at fault (and no traceback), and leaves
every file of the dataset as it was.

One module-wide dataset holds every stage's output (tiny SAVi and CarFormer checkpoints
included); a case damages a file of it, runs the command, then puts the file back.
"""
from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest

from bevkit.cli import main

SAVI = "savi/default/best.pt"
CF = "carformer/slots-quickstart"
EP = "grid-r000-s00"
BEV_CHUNK = f"bev/{EP}.zarr/savi/c/0/0/0"
SLOT_CHUNK = f"slots/default/{EP}.zarr/slots/c/0/0/0"
COLLECT = ["collect", "{ds}", "--routes", "2", "--route-length", "150", "--quiet"]
EXTRACT = ["slots", "extract", "{ds}", "--quiet"]
TRAIN = ["train", "{ds}", "--representation", "slots", "--epochs", "1", "--batch-size", "16", "--quiet"]
FIT = ["fit-tokenizers", "{ds}", "--split", "50/50/0", "--speed-bins", "6", "--waypoint-bins", "8",
       "--target-bins", "6"]
BOOKKEEPING = (".locks", ".manifest.lock")  # lock files: taken and dropped, never content

# (case id, damage: [(file, how)], argv, exit code, what the line must name)
CASES = [
    # manifest.json: garbage, empty, wrong shape
    ("info-manifest-garbage", [("manifest.json", "garbage")], ["info", "{ds}"], 2, "manifest.json"),
    ("info-manifest-empty", [("manifest.json", "empty")], ["info", "{ds}"], 2, "manifest.json"),
    ("info-manifest-list", [("manifest.json", "json:[1, 2]")], ["info", "{ds}"], 2, "manifest.json"),
    ("info-manifest-no-stages", [("manifest.json", 'json:{"format": "bevkit-dataset", "version": 1}')],
     ["info", "{ds}"], 2, "manifest.json"),
    ("info-manifest-bad-stage", [("manifest.json", 'json:{"format": "bevkit-dataset", "version": 1, '
                                                   '"stages": {"collect": {"params": 3}}}')],
     ["info", "{ds}"], 2, "manifest.json"),
    ("info-manifest-other-format", [("manifest.json", 'json:{"format": "x", "version": 1, "stages": {}}')],
     ["info", "{ds}"], 2, "manifest.json"),
    ("info-no-dataset", [], ["info", "{tmp}/nowhere"], 2, "nowhere"),
    ("rasterize-manifest-garbage", [("manifest.json", "garbage")], ["rasterize", "{ds}", "--enlarge", "--quiet"],
     2, "manifest.json"),
    # the episode index
    ("info-attempts-truncated", [("index", "delete"), ("attempts.parquet", "truncate")], ["info", "{ds}"], 2,
     "attempts.parquet"),
    ("info-attempts-garbage", [("index", "delete"), ("attempts.parquet", "garbage")], ["info", "{ds}"], 2,
     "attempts.parquet"),
    ("info-index-garbage", [(f"index/{EP}.json", "garbage")], ["info", "{ds}"], 2, f"{EP}.json"),
    ("collect-index-garbage", [(f"index/{EP}.json", "garbage")], COLLECT, 2, f"index/{EP}.json"),
    ("collect-index-truncated", [(f"index/{EP}.json", "truncate")], COLLECT, 2, f"index/{EP}.json"),
    ("collect-index-list", [(f"index/{EP}.json", "json:[]")], COLLECT, 2, f"index/{EP}.json"),
    ("collect-index-no-attempts", [(f"index/{EP}.json", 'json:{"episode_id": "x"}')], COLLECT, 2, "attempts"),
    # collect's options and output folder
    ("collect-other-params", [], ["collect", "{ds}", "--routes", "3", "--route-length", "150", "--quiet"], 2,
     "routes"),
    ("collect-routes-zero", [], ["collect", "{ds}", "--routes", "0"], 2, "--routes"),
    ("collect-bad-density", [], ["collect", "{ds}", "--density", "-1"], 2, "--density"),
    ("collect-bad-town", [], ["collect", "{ds}", "--town", "nosuchkind"], 2, "nosuchkind"),
    ("collect-into-a-file", [], ["collect", "{ds}/manifest.json", "--routes", "1"], 2, "manifest.json"),
    ("collect-into-a-foreign-folder", [], ["collect", "{ds}/maps", "--routes", "1"], 2, "maps"),
    # rasterize / fit-tokenizers
    ("rasterize-other-params", [], ["rasterize", "{ds}", "--no-enlarge", "--quiet"], 2, "enlarge"),
    ("rasterize-workers-zero", [], ["rasterize", "{ds}", "--workers", "0"], 2, "--workers"),
    ("rasterize-no-dataset", [], ["rasterize", "{tmp}/nowhere"], 2, "nowhere"),
    ("rasterize-bad-store-name", [], ["rasterize", "{ds}", "--output", "../up"], 2, "--output"),
    ("fit-episode-json-garbage", [(f"episodes/{EP}/episode.json", "garbage")], FIT + ["--force"], 2,
     "episode.json"),
    ("fit-episode-json-no-route", [(f"episodes/{EP}/episode.json", "json:{}")], FIT + ["--force"], 2,
     "episode.json"),
    ("fit-frames-truncated", [(f"episodes/{EP}/frames.parquet", "truncate")], FIT + ["--force"], 2,
     "frames.parquet"),
    ("fit-bad-split", [], ["fit-tokenizers", "{ds}", "--split", "abc"], 2, "split: 'abc'"),
    # slots extract: --checkpoint of every wrong kind, a damaged BEV store
    ("extract-checkpoint-json", [], EXTRACT + ["--checkpoint", "{ds}/split.json"], 2, "split.json"),
    ("extract-checkpoint-carformer", [], EXTRACT + ["--checkpoint", f"{{ds}}/{CF}/best.pt"], 2, "best.pt"),
    ("extract-checkpoint-truncated", [(SAVI, "truncate")], EXTRACT + ["--force"], 2, "savi/default/best.pt"),
    ("extract-checkpoint-garbage", [(SAVI, "garbage")], EXTRACT + ["--force"], 2, "savi/default/best.pt"),
    ("extract-checkpoint-missing", [], EXTRACT + ["--checkpoint", "{ds}/none.pt"], 2, "none.pt"),
    ("extract-checkpoint-folder", [], EXTRACT + ["--checkpoint", "{ds}/savi"], 2, "savi"),
    ("extract-checkpoint-no-weights", [("savi/other.pt", "torch:config")],
     EXTRACT + ["--checkpoint", "{ds}/savi/other.pt"], 2, "other.pt"),
    ("extract-bev-chunk-truncated", [(BEV_CHUNK, "truncate")], EXTRACT + ["--force"], 2, f"{EP}.zarr"),
    ("extract-bev-zarr-json-garbage", [(f"bev/{EP}.zarr/zarr.json", "garbage")], EXTRACT + ["--force"], 2,
     f"{EP}.zarr"),
    ("extract-batch-zero", [], EXTRACT + ["--batch-size", "0"], 2, "--batch-size"),
    # train: --init of every wrong kind, damaged checkpoints and slots, bad options and configs
    ("train-init-json", [], TRAIN + ["--name", "x", "--init", "{ds}/split.json"], 2, "split.json"),
    ("train-init-savi", [], TRAIN + ["--name", "x", "--init", f"{{ds}}/{SAVI}"], 2, "savi/default/best.pt"),
    ("train-init-truncated", [(f"{CF}/best.pt", "truncate")], TRAIN + ["--name", "x", "--init",
                                                                      f"{{ds}}/{CF}/best.pt"], 2, "best.pt"),
    ("train-last-truncated", [(f"{CF}/last.pt", "truncate")], TRAIN, 2, "last.pt"),
    ("train-last-not-carformer", [(f"{CF}/last.pt", f"copy:{SAVI}")], TRAIN, 2, "last.pt"),
    ("train-slots-chunk-truncated", [(SLOT_CHUNK, "truncate")], TRAIN + ["--name", "x"], 2, f"{EP}.zarr"),
    ("train-tokenizers-garbage", [("tokenizers.json", "garbage")], TRAIN + ["--name", "x"], 2, "tokenizers.json"),
    ("train-tokenizers-no-bins", [("tokenizers.json", 'json:{"schema": "tokenizers/v1", "attributes": {"a": 1}}')],
     TRAIN + ["--name", "x"], 2, "tokenizers.json"),
    ("train-split-garbage", [("split.json", "garbage")], TRAIN + ["--name", "x"], 2, "split.json"),
    ("train-epochs-zero", [], TRAIN + ["--epochs", "0"], 2, "--epochs"),
    ("train-unknown-key", [], TRAIN + ["--set", "nosuchkey=1"], 2, "nosuchkey"),
    ("train-config-bad-toml", [("cfg.toml", "text:epochs = = 3")], TRAIN + ["--config", "{ds}/cfg.toml"], 2,
     "cfg.toml"),
    ("train-config-missing", [], TRAIN + ["--config", "{ds}/none.toml"], 2, "none.toml"),
    # eval and viz: --checkpoint of the wrong kind or damaged
    ("forecast-checkpoint-truncated", [(f"{CF}/best.pt", "truncate")],
     ["eval", "forecast", "{ds}", "--checkpoint", f"{{ds}}/{CF}/best.pt"], 2, "best.pt"),
    ("forecast-checkpoint-savi", [], ["eval", "forecast", "{ds}", "--checkpoint", f"{{ds}}/{SAVI}"], 2,
     "savi/default/best.pt"),
    ("timing-checkpoint-json", [], ["eval", "timing", "{ds}", "--checkpoint", "{ds}/split.json"], 2, "split.json"),
    ("timing-checkpoint-truncated", [(f"{CF}/best.pt", "truncate")],
     ["eval", "timing", "{ds}", "--checkpoint", f"{{ds}}/{CF}/best.pt"], 2, "best.pt"),
    ("viz-checkpoint-json", [], ["viz", "{ds}", "--checkpoint", "{ds}/split.json", "--out", "{tmp}/viz"], 2,
     "split.json"),
    ("viz-checkpoint-truncated", [(SAVI, "truncate")], ["viz", "{ds}", "--checkpoint", f"{{ds}}/{SAVI}",
                                                        "--out", "{tmp}/viz"], 2, "savi/default/best.pt"),
    ("viz-checkpoint-carformer", [], ["viz", "{ds}", "--checkpoint", f"{{ds}}/{CF}/best.pt", "--out", "{tmp}/viz"],
     2, "best.pt"),
    # pipelines
    ("run-bad-toml", [("p.toml", "text:name = [")], ["run", "{ds}/p.toml"], 2, "p.toml"),
    ("run-missing", [], ["run", "{ds}/none.toml"], 2, "none.toml"),
    ("run-unknown-stage", [("p.toml", "text:name = \"p\"\ndataset = \"d\"\n[nosuchstage]\n")],
     ["run", "{ds}/p.toml"], 2, "nosuchstage"),
]


def folder_hash(root: Path) -> dict[str, str]:
    """Every file's sha256, by path (lock files aside)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not set(p.relative_to(root).parts) & set(BOOKKEEPING)}


@pytest.fixture(scope="module")
def built(rastered_dataset, tmp_path_factory):
    """Every stage's output: the rastered dataset, a tiny SAVi, its slots, a 1-epoch CarFormer."""
    import torch

    from bevkit.slots.extract import extract
    from bevkit.slots.train import SlotTrainConfig, train

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("bad") / "ds"
    shutil.copytree(rastered_dataset, root)
    train(root, SlotTrainConfig(preset="cpu", num_slots=4, resolution=32, steps=3, batch_size=2, warmup=1,
                                eval_clips=4, checkpoint_every=3), progress=False, log=lambda *_: None)
    extract(root, root / SAVI, progress=False)
    assert main([a.replace("{ds}", str(root)) for a in TRAIN]) == 0
    return root


def damage(root: Path, rel: str, how: str) -> None:
    path = root / rel
    if how == "delete":
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    elif how == "garbage":
        path.write_bytes(b"\x00garbage\xff" * 8)
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif how.startswith(("json:", "text:")):
        path.write_text(how[5:])
    elif how.startswith("copy:"):
        shutil.copyfile(root / how[5:], path)
    elif how == "torch:config":  # a checkpoint dict without its weights
        import torch
        ck = torch.load(root / SAVI, weights_only=True)
        torch.save({"config": ck["config"]}, path)
    else:
        raise ValueError(how)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_changes_nothing(built, tmp_path, capsys, case):
    _, damages, argv, code, needle = case
    saved = tmp_path / "saved"
    for i, (rel, _) in enumerate(damages):  # kept to be put back: the dataset serves every case
        src = built / rel
        if src.is_dir():
            shutil.copytree(src, saved / str(i))
        elif src.exists():
            saved.mkdir(exist_ok=True)
            shutil.copyfile(src, saved / str(i))
    try:
        for rel, how in damages:
            damage(built, rel, how)
        before = folder_hash(built)
        capsys.readouterr()
        rc = main([a.replace("{ds}", str(built)).replace("{tmp}", str(tmp_path)) for a in argv])
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        assert rc == code, err
        assert len(lines) == 1 and needle in lines[0], err
        assert "Traceback" not in err
        assert folder_hash(built) == before
    finally:
        for i, (rel, _) in enumerate(damages):
            dst = built / rel
            if dst.is_dir():
                shutil.rmtree(dst)
            elif dst.exists() or dst.is_symlink():
                dst.unlink()
            if (saved / str(i)).is_dir():
                shutil.copytree(saved / str(i), dst)
            elif (saved / str(i)).exists():
                shutil.copyfile(saved / str(i), dst)


def test_the_table_covers_enough_cases():
    assert len(CASES) >= 40 and len({c[0] for c in CASES}) == len(CASES)
