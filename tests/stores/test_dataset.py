"""The dataset store: the folder layout its docstring draws, the manifest record names, and the
facts later stages read back from the manifest."""
from pathlib import Path

import pytest

from bevkit.stores import dataset as dsmod
from bevkit.stores.dataset import Dataset
from bevkit.stores.io import TMP_PREFIX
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
    assert rel(ds.savi_checkpoint("s")) == "savi/s/checkpoint.pt"
    assert rel(ds.slots_episode("s", "e1")) == "slots/s/e1.zarr"
    assert rel(ds.carformer_checkpoint("r")) == "carformer/r/best.pt"
    assert rel(ds.vqvae_checkpoint()) == "vqvae/default/checkpoint.pt"
    assert rel(ds.drive_stem("sumo-smoke", "expert")) == "results/drive-sumo-smoke-expert"
    for name, layout_line in (("savi", "savi/NAME/checkpoint.pt"), ("slots", "slots/NAME/EPISODE.zarr"),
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
    m = Manifest.load(tmp_path)
    m.begin(dsmod.slots_extract_record("fast"), {"bf16": True})
    m.begin(dsmod.dagger_record("d1"), {"beta": 0.5})
    assert ds.exists() and ds.slots_extraction_bf16("fast") and not ds.slots_extraction_bf16("default")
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
