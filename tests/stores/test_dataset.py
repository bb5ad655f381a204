"""The dataset store: the folder layout its docstring draws, the manifest record names, and the
facts later stages read back from the manifest."""
from pathlib import Path

import pytest

from bevkit.stores import dataset as dsmod
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import TMP_PREFIX, file_hash
from bevkit.stores.manifest import Manifest
from bevkit.stores.names import BadName
from bevkit.stores.schema import SchemaError


def test_paths_follow_the_documented_layout(tmp_path):
    ds = Dataset(tmp_path)
    rel = lambda p: p.relative_to(tmp_path).as_posix()  # noqa: E731
    assert rel(ds.manifest_path) == "manifest.json"
    assert rel(ds.episode_dir("e1")) == "episodes/e1" and rel(ds.index_entry("e1")) == "index/e1.json"
    assert rel(ds.map_path("grid")) == "maps/grid.lanes.parquet"
    assert (rel(ds.split_path), rel(ds.tokenizers_path)) == ("split.json", "tokenizers.json")
    assert rel(ds.bev_episode("bev64", "e1")) == "bev64/e1.zarr"
    assert rel(ds.savi_checkpoint("s")) == "savi/s/best.pt"
    assert rel(ds.slots_episode("s", "e1")) == "slots/s/e1.zarr"
    assert rel(ds.carformer_checkpoint("r")) == "carformer/r/best.pt"
    assert rel(ds.vqvae_checkpoint()) == "vqvae/default/best.pt"
    assert rel(ds.drive_result("sumo-smoke", "expert", ".md")) == "results/drive-sumo-smoke-expert.md"
    assert rel(ds.forecast_result("r.1", 4)) == "results/forecast-r.1-t4.json"  # a dot in the name stays
    for name, layout_line in (("savi", "savi/NAME/best.pt"), ("slots", "slots/NAME/EPISODE.zarr"),
                              ("carformer", "carformer/NAME/best.pt"), ("results", "results/")):
        assert layout_line in dsmod.__doc__, name


def test_record_names_and_paths_refuse_a_name_that_leaves_the_folder(tmp_path):
    assert dsmod.slots_extract_record("k18") == "slots-extract:k18"
    assert dsmod.train_record("r") == "train:r" and dsmod.dagger_record("d1") == "dagger:d1"
    for build in (dsmod.rasterize_record, dsmod.slots_train_record, dsmod.vqvae_train_record,
                  Dataset(tmp_path).savi_dir, Dataset(tmp_path).bev_dir):
        with pytest.raises(BadName):
            build("../x")


def test_the_manifest_facts_are_read_back(tmp_path):
    ds = Dataset(tmp_path)
    assert not ds.exists()
    with pytest.raises(SchemaError, match="no collected episodes"):
        ds.collect_entry()
    with pytest.raises(SchemaError, match="no BEV store"):
        ds.raster_params("bev")
    ds.bev_dir("bev").mkdir()
    m = Manifest.load(tmp_path)
    m.begin(dsmod.rasterize_record("bev"), {"bev": {"size": 64}, "collect": "c0"})
    m.begin(dsmod.dagger_record("d1"), {"beta": 0.5})
    assert ds.exists() and ds.raster_params() == {"bev": {"size": 64}, "collect": "c0"}
    with pytest.raises(SchemaError, match="no complete DAgger round 'd1'"):
        ds.dagger_inputs(["d1"])  # begun, not complete
    Manifest.load(tmp_path).complete(dsmod.dagger_record("d1"), counts={})
    assert ds.dagger_inputs(["d1"]) == {"d1": Manifest.load(tmp_path).stage("dagger:d1")["params_hash"]}


def test_kept_episodes_skip_unfinished_writes_and_made_from_finds_every_store(tmp_path):
    ds = Dataset(tmp_path)
    for p in (ds.episode_dir("e1"), ds.episode_dir(f"{TMP_PREFIX}e2"), ds.bev_episode("bev", "e1"),
              ds.slots_episode("k7", "e1"), ds.slots_episode("k7", "e3")):
        Path(p).mkdir(parents=True)
    assert ds.kept_episodes() == ["e1"]
    assert ds.made_from("e1") == sorted([ds.bev_episode("bev", "e1"), ds.slots_episode("k7", "e1")])


def test_the_savi_of_a_slots_store_is_found_by_the_hash_its_extraction_recorded(tmp_path):
    ds = Dataset(tmp_path)
    for name, content in (("a", b"one"), ("b", b"two")):
        ds.savi_dir(name).mkdir(parents=True)
        ds.savi_checkpoint(name).write_bytes(content)
    with pytest.raises(SchemaError, match="no slots store"):
        ds.savi_of_slots("k7")
    ds.slots_dir("k7").mkdir(parents=True)
    Manifest.load(tmp_path).begin(dsmod.slots_extract_record("k7"),
                                  {"checkpoint": file_hash(ds.savi_checkpoint("b")), "bev": "bev", "bf16": True})
    assert ds.savi_of_slots("k7") == (ds.savi_checkpoint("b"), True)
    assert ds.check_savi_of_slots(ds.savi_checkpoint("b"), "k7") is True
    with pytest.raises(SchemaError, match="is not the one the slots store"):
        ds.check_savi_of_slots(ds.savi_checkpoint("a"), "k7")
    ds.savi_checkpoint("b").write_bytes(b"retrained")
    with pytest.raises(SchemaError, match="no SAVi checkpoint under"):
        ds.savi_of_slots("k7")
    ds.savi_dir("c").mkdir()
    (ds.savi_dir("c") / "checkpoint.pt").write_bytes(b"two")  # a run made before best.pt, under its old name
    assert ds.savi_checkpoint("c").name == "checkpoint.pt" and ds.savi_of_slots("k7")[0] == ds.savi_checkpoint("c")
