"""`bevkit export`: the LeRobot v3.0 layout and the Hugging Face shards hold every frame of the
expert's episodes, the BEV bit for bit, and load with `datasets` as LeRobot loads them."""
from __future__ import annotations

import json
import re
import shutil
import sys

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from bevkit.cli import main
from bevkit.export import export_dataset
from bevkit.export.source import BEV_KEY, SAVI_KEY, bits_bev
from bevkit.export.stats import QUANTILE_KEYS
from bevkit.raster.store import BEVStore
from bevkit.stores.io import TMP_PREFIX
from bevkit.tokenize.split import load_split

INDEX = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
         "task_index": "int64"}  # the bookkeeping columns every LeRobot dataset has


@pytest.fixture(scope="module")
def lerobot_export(rastered_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "lerobot"
    assert main(["export", str(rastered_dataset), str(out), "--format", "lerobot", "--quiet"]) == 0
    return out


def _info_counts(root, capsys) -> tuple[int, int]:
    capsys.readouterr()
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    return int(re.search(r"kept (\d+)", out).group(1)), int(re.search(r"frames (\d+)", out).group(1))


def _decode(cell: dict) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(cell["bytes"], np.uint8), cv2.IMREAD_UNCHANGED)
    return img if img.ndim == 2 else img[..., ::-1]


def _data(out):
    return pq.read_table(sorted((out / "data").rglob("*.parquet"))).to_pylist()


def test_lerobot_counts_are_those_of_bevkit_info(rastered_dataset, lerobot_export, capsys):
    episodes, frames = _info_counts(rastered_dataset, capsys)
    info = json.loads((lerobot_export / "meta" / "info.json").read_text())
    eps = pq.read_table(lerobot_export / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert (info["total_episodes"], info["total_frames"]) == (episodes, frames) and episodes >= 2
    assert len(eps) == episodes and sum(e["length"] for e in eps) == frames
    assert len(_data(lerobot_export)) == frames


def test_lerobot_bev_and_savi_read_back_bit_for_bit(rastered_dataset, lerobot_export):
    store = BEVStore(rastered_dataset)
    eps = pq.read_table(lerobot_export / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    rows = _data(lerobot_export)
    for ep in eps:
        mine = rows[ep["dataset_from_index"]:ep["dataset_to_index"]]
        assert [r["episode_index"] for r in mine] == [ep["episode_index"]] * ep["length"]
        bev = bits_bev(np.stack([_decode(r[BEV_KEY]) for r in mine]))
        stored = store.read(ep["episode_id"], arrays=("bev", "savi"))
        assert bev.dtype == np.uint8 and np.array_equal(bev, stored["bev"])
        assert np.array_equal(np.packbits(bev.reshape(len(mine), 8, -1), axis=-1), store.packed(ep["episode_id"]))
        savi = np.stack([_decode(r[SAVI_KEY]) for r in mine])
        assert np.array_equal(savi, store.palette[stored["savi"]])


def test_lerobot_layout_is_the_published_v3_format(rastered_dataset, lerobot_export):
    out = lerobot_export
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 2 and info["video_path"] is None
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["chunks_size"] == 1000 and info["total_tasks"] == 1
    feats = info["features"]
    assert {k: feats[k]["dtype"] for k in INDEX} == INDEX and all(feats[k]["shape"] == [1] for k in INDEX)
    assert feats[BEV_KEY]["shape"] == [192, 192, 1] and feats[SAVI_KEY]["shape"] == [192, 192, 3]
    assert feats[BEV_KEY]["names"] == ["height", "width", "channels"]
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == list(range(len(eps)))
    assert [e["dataset_from_index"] for e in eps] == [0] + [e["dataset_to_index"] for e in eps[:-1]]
    for e in eps:
        path = out / info["data_path"].format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])
        assert path.is_file() and e["tasks"] == ["drive along the route to its target point"]
    # splits are episode ranges; the dataset's route split decides them
    routes = load_split(rastered_dataset / "split.json")["routes"]
    for split, span in info["splits"].items():
        a, b = map(int, span.split(":"))
        assert {routes[e["route_id"]] for e in eps[a:b]} == {split}
    assert sum(int(s.split(":")[1]) - int(s.split(":")[0]) for s in info["splits"].values()) == len(eps)
    # the data files carry exactly the features, in LeRobot's column names
    assert pq.read_schema(path).names == list(feats)
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert set(stats) == set(feats)
    for key, s in stats.items():
        assert set(s) == {"min", "max", "mean", "std", "count", *QUANTILE_KEYS}
    assert np.array(stats[SAVI_KEY]["mean"]).shape == (3, 1, 1) and np.array(stats["action"]["mean"]).shape == (8,)
    assert stats["index"]["count"] == [info["total_frames"]] and stats["index"]["max"] == [info["total_frames"] - 1]
    assert f"stats/{BEV_KEY}/mean" in eps[0] and f"stats/action/q50" in eps[0]


def test_lerobot_tasks_read_as_lerobot_reads_them(lerobot_export):
    pandas = pytest.importorskip("pandas")
    tasks = pandas.read_parquet(lerobot_export / "meta" / "tasks.parquet")
    assert tasks.iloc[0].name == "drive along the route to its target point" and tasks.iloc[0]["task_index"] == 0


def test_lerobot_data_loads_with_datasets_as_lerobot_loads_it(rastered_dataset, lerobot_export, tmp_path):
    """LeRobotDataset reads the data files with `datasets.Dataset.from_parquet` and features
    built from info.json (image -> Image, (1,) -> Value, (n,) -> a list of n)."""
    datasets = pytest.importorskip("datasets")
    info = json.loads((lerobot_export / "meta" / "info.json").read_text())

    def feature(ft):
        if ft["dtype"] == "image":
            return datasets.Image()
        value = datasets.Value(ft["dtype"])
        return value if ft["shape"] == [1] else datasets.List(value, length=ft["shape"][0])

    features = datasets.Features({k: feature(ft) for k, ft in info["features"].items()})
    files = sorted(str(p) for p in (lerobot_export / "data").glob("*/*.parquet"))
    ds = datasets.Dataset.from_parquet(files, features=features, cache_dir=str(tmp_path))
    assert len(ds) == info["total_frames"]
    row = ds[len(ds) - 1]
    eps = pq.read_table(lerobot_export / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    episode = eps[row["episode_index"]]["episode_id"]
    stored = BEVStore(rastered_dataset).read(episode, slice(row["frame_index"], row["frame_index"] + 1))
    assert np.array_equal(bits_bev(np.asarray(row[BEV_KEY]))[None], stored["bev"])
    assert row["timestamp"] == pytest.approx(row["frame_index"] / info["fps"])
    # without being told the features, `datasets` reads them from the files' metadata
    plain = datasets.load_dataset("parquet", data_files=files, split="train", cache_dir=str(tmp_path))
    assert plain.features[SAVI_KEY] == datasets.Image() and len(plain) == len(ds)


def test_hf_export_loads_with_load_dataset(rastered_dataset, tmp_path, capsys):
    datasets = pytest.importorskip("datasets")
    out = tmp_path / "hf"
    assert main(["export", str(rastered_dataset), str(out), "--format", "hf", "--quiet"]) == 0
    episodes, frames = _info_counts(rastered_dataset, capsys)
    dd = datasets.load_dataset(str(out), cache_dir=str(tmp_path / "cache"))
    assert sum(len(s) for s in dd.values()) == frames
    assert len({e for s in dd.values() for e in s["episode_id"]}) == episodes
    routes = load_split(rastered_dataset / "split.json")["routes"]
    for split, rows in dd.items():
        assert {routes[r] for r in rows["route_id"]} == {split}
    row = dd["train"][3]
    stored = BEVStore(rastered_dataset).read(row["episode_id"], slice(row["frame_index"], row["frame_index"] + 1))
    assert np.array_equal(bits_bev(np.asarray(row[BEV_KEY]))[None], stored["bev"])
    assert len(row["action"]) == 8 and len(row["observation.state"]) == 16


def test_small_data_files_start_a_new_file_per_episode(rastered_dataset, tmp_path):
    out = tmp_path / "lr"
    summary = export_dataset(rastered_dataset, out, "lerobot", file_size_mb=0.01, progress=False)
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in eps] == [(0, i) for i in range(len(eps))]
    assert sum(pq.read_metadata(p).num_rows for p in (out / "data").rglob("*.parquet")) == summary.frames


def test_small_hf_shards_are_named_as_datasets_expects(rastered_dataset, tmp_path):
    datasets = pytest.importorskip("datasets")
    out = tmp_path / "hf"
    summary = export_dataset(rastered_dataset, out, "hf", file_size_mb=0.01, progress=False)
    names = sorted(p.name for p in (out / "data").iterdir())
    expected = [f"{s}-{k:05d}-of-{n:05d}.parquet" for s, n in sorted(summary.splits.items()) for k in range(n)]
    assert names == expected  # one episode a shard here, each split's shards numbered of their count
    dd = datasets.load_dataset(str(out), cache_dir=str(tmp_path / "cache"))
    assert {s: len(set(d["episode_id"])) for s, d in dd.items()} == summary.splits
    assert sum(len(d) for d in dd.values()) == summary.frames


@pytest.mark.parametrize("args, message", [
    (["export", "{tmp}/missing", "{tmp}/out", "--format", "lerobot"], "holds no bevkit dataset"),
    (["export", "{ds}", "{tmp}/out", "--format", "zarr"], "Invalid value for '--format'"),
    (["export", "{ds}", "{tmp}/out"], "missing option '--format': lerobot or hf"),
    (["export", "{ds}", "{ds}", "--format", "lerobot", "--force"], "holds the dataset"),
    (["export", "{ds}", "{tmp}/old", "--format", "lerobot"], "exists; pass --force"),
    (["export", "{ds}", "{tmp}/out", "--format", "lerobot", "--bev", "nobev"], "no BEV store"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(rastered_dataset, tmp_path, capsys, args, message):
    (tmp_path / "old").mkdir()
    argv = [a.format(tmp=tmp_path, ds=rastered_dataset) for a in args]
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]


def test_hf_without_datasets_names_the_install_line(rastered_dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "datasets", None)  # import datasets -> ImportError
    assert main(["export", str(rastered_dataset), str(tmp_path / "out"), "--format", "hf"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'bevkit[hf]'" in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_an_interrupted_export_leaves_the_old_one_and_no_temporary(rastered_dataset, lerobot_export, tmp_path,
                                                                   monkeypatch):
    import bevkit.export.lerobot as writer

    out = tmp_path / "lr"
    shutil.copytree(lerobot_export, out)
    real, calls = writer.episode_table, []

    def interrupted(*args, **kw):
        calls.append(1)
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(writer, "episode_table", interrupted)
    with pytest.raises(KeyboardInterrupt):
        export_dataset(rastered_dataset, out, "lerobot", force=True, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == ["lr"]
    assert not [p for p in tmp_path.rglob(f"{TMP_PREFIX}*")]
    assert (out / "meta" / "info.json").read_text() == (lerobot_export / "meta" / "info.json").read_text()
    monkeypatch.setattr(writer, "episode_table", real)
    export_dataset(rastered_dataset, out, "lerobot", force=True, progress=False)  # --force replaces it once whole
    assert json.loads((out / "meta" / "info.json").read_text())["total_frames"] == len(_data(lerobot_export))
