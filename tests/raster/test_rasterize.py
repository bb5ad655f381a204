"""The rasterize stage on a real collected dataset: store contents, resume, bad input, viz."""
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from bevkit.cli import main
from bevkit.raster.render import RasterConfig
from bevkit.raster.store import BEVDataset, BEVStore, open_episode
from bevkit.stages.rasterize import rasterize
from bevkit.stores import layout
from bevkit.stores.manifest import StageConflict
from bevkit.stores.schema import SchemaError


@pytest.fixture(scope="module")
def rastered(small_dataset, tmp_path_factory):
    src, _cfg, _summary = small_dataset
    root = tmp_path_factory.mktemp("raster") / "ds"
    shutil.copytree(src, root)
    summary = rasterize(root, RasterConfig(enlarge=True), progress=False)
    return root, summary


def test_every_kept_frame_is_rasterised(rastered):
    root, summary = rastered
    store = BEVStore(root)
    assert store.episodes == layout.kept_episodes(root)
    total = 0
    for ep in store.episodes:
        n = pq.ParquetFile(layout.episode_dir(root, ep) / "frames.parquet").metadata.num_rows
        d = store.read(ep)
        assert d["bev"].shape == (n, 8, 192, 192) and d["savi"].shape == d["instances"].shape == (n, 192, 192)
        assert set(np.unique(d["bev"])) <= {0, 1}
        assert d["savi"].max() <= 14
        assert np.array_equal(d["savi"] > 0, d["instances"] > 0)  # the same components
        assert d["bev"][:, 0].mean() > 0.1  # road is visible
        assert d["bev"][:, 2, 140:160, 90:102].mean() > 0.5  # the route runs under the ego
        total += n
    assert summary.counts["frames"] == total and not summary.errors


def test_rerun_skips_other_parameters_refuse_force_redoes(rastered):
    root, _ = rastered
    again = rasterize(root, RasterConfig(enlarge=True), progress=False)
    assert again.counts["episodes"] == 2 and "(2 already done)" in again.lines[0]
    with pytest.raises(StageConflict):
        rasterize(root, RasterConfig(enlarge=False), progress=False)
    assert main(["rasterize", str(root), "--no-enlarge", "--bev", "plain", "--quiet"]) == 0
    plain_store = BEVStore(root, "plain")
    assert plain_store.group(plain_store.episodes[0]).attrs["params"]["enlarge"] is False
    assert main(["rasterize", str(root), "--bev", "plain"]) == 2  # the default enlarges: another store
    assert main(["rasterize", str(root), "--quiet"]) == 0  # ... the one made with RasterConfig(enlarge=True)
    # enlargement only adds instance pixels
    a, b = BEVStore(root), BEVStore(root, "plain")
    ep = a.episodes[0]
    grown, plain = a.read(ep, arrays=("instances",))["instances"], b.read(ep, arrays=("instances",))["instances"]
    assert (grown > 0).sum() > (plain > 0).sum() and np.all(grown[plain > 0] > 0)


def test_resume_after_a_lost_episode_and_a_dead_writer(rastered):
    root, _ = rastered
    store = BEVStore(root)
    victim = root / "bev" / f"{store.episodes[0]}.zarr"
    before = BEVStore(root).read(store.episodes[0])["savi"]
    shutil.rmtree(victim)
    (root / "bev" / ".tmp-half-written.zarr").mkdir()
    s = rasterize(root, RasterConfig(enlarge=True), progress=False)
    assert f"({s.counts['episodes'] - 1} already done)" in s.lines[0]
    assert not list((root / "bev").glob(".tmp-*"))
    assert np.array_equal(BEVStore(root).read(store.episodes[0])["savi"], before)  # deterministic


def test_schema_is_checked_on_open(rastered, tmp_path):
    root, _ = rastered
    ep = BEVStore(root).episodes[0]
    bad = tmp_path / "bad.zarr"
    shutil.copytree(root / "bev" / f"{ep}.zarr", bad)
    import zarr
    zarr.open_group(bad, mode="r+").attrs["schema"] = "bev/v999"
    with pytest.raises(SchemaError, match="v999"):
        open_episode(bad)
    with pytest.raises(SchemaError):
        BEVStore(tmp_path, "nothing")


def test_torch_dataset_items(rastered):
    root, _ = rastered
    ds = BEVDataset(BEVStore(root))
    item = ds[len(ds) - 1]
    assert tuple(item["bev"].shape) == (8, 192, 192) and tuple(item["savi"].shape) == (3, 192, 192)
    assert float(item["savi"].max()) <= 1.0 and item["instances"].dtype.is_floating_point is False
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_cli_viz_and_bad_input(rastered, tmp_path, capsys):
    root, _ = rastered
    assert main(["viz", str(root), "--frames", "4", "--video", "--out", str(tmp_path / "v")]) == 0
    assert len(list((tmp_path / "v").glob("*.png"))) == 1 and len(list((tmp_path / "v").glob("*.mp4"))) == 1
    assert main(["viz", str(root), "--episode", "nope"]) == 2
    assert main(["rasterize", str(tmp_path / "empty")]) == 2
    assert main(["rasterize", str(root), "--enlarge-method", "blobs"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "no episode 'nope'" in err


def _damage(path) -> bytes:
    """Cut the file in half, as a full disk or a killed copy leaves it; returns what it held."""
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])
    return good


@pytest.mark.parametrize("table", ["frames", "actors", "lanes"])
def test_a_damaged_table_fails_its_episodes_names_them_and_the_rerun_redoes_them(small_dataset, tmp_path, capsys,
                                                                                  table):
    import json

    root = tmp_path / "ds"
    shutil.copytree(small_dataset[0], root)
    first, second = layout.kept_episodes(root)
    damaged = (layout.map_path(root, "grid") if table == "lanes"
               else layout.episode_dir(root, first) / f"{table}.parquet")
    good = _damage(damaged)
    assert main(["rasterize", str(root), "--quiet"]) == 1
    err = capsys.readouterr().err
    causes = [line for line in err.splitlines() if line.startswith("  ")]
    assert len(causes) == 1 and str(damaged) in causes[0] and first in causes[0], err
    assert (second in causes[0]) == (table == "lanes") and "Traceback" not in err
    stage = json.loads((root / "manifest.json").read_text())["stages"]["rasterize:bev"]
    assert stage["status"] == "partial"
    damaged.write_bytes(good)
    assert main(["rasterize", str(root), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"({0 if table == 'lanes' else 1} already done)" in out, out
    assert BEVStore(root).episodes == [first, second]
