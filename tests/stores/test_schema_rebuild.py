"""A file of another schema version (or with the columns of another) is refused with the command
that writes it anew, naming its dataset folder and store; that command exists and does so."""
import json
import re
import shlex
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bevkit.stores.io import read_parquet
from bevkit.stores.schema import SCHEMA_DIR, SchemaError, load_schema

MANIFEST = json.dumps({"format": "bevkit-dataset", "version": 1, "stages": {}})
STORES = {"bev": "--bev", "slots": "--name"}  # the option naming the store in each rebuild command


def command_of(text: str) -> list[str]:
    """The command a message ends with, in backticks, as argv."""
    m = re.search(r"; rebuild it, with the options it was made with: `([^`]+)`$", text)
    assert m, text
    return shlex.split(m.group(1))


def test_every_file_schema_names_a_command_that_exists_with_force():
    from bevkit.cli import cli

    names = sorted(p.stem for p in SCHEMA_DIR.glob("*.json") if p.stem != "manifest")
    assert len(names) == 12
    for name in names:
        argv = load_schema(name)["rebuild"].format(dataset="DS", store="S").split()
        assert argv[0] == "bevkit" and argv[-1] == "--force" and "DS" in argv, name
        cmd, args = cli, argv[1:]
        while hasattr(cmd, "commands"):  # groups: `slots extract`
            cmd, args = cmd.commands[args[0]], args[1:]
        options = {o for p in cmd.params for o in getattr(p, "opts", [])}
        assert {a for a in args if a.startswith("--")} <= options, (name, args)
        if name in STORES:
            assert args[args.index(STORES[name]) + 1] == "S", name


def frames_table(tag: str, drop: str | None = None) -> pa.Table:
    columns = {c: pa.array([0] if kind == "int" else [0.0] if kind == "float" else [True] if kind == "bool"
                           else ["x"] if kind == "string" else [["x"]] if kind == "list<string>" else [[0.0]])
               for c, kind in load_schema("frames")["columns"].items() if c != drop}
    return pa.table(columns).replace_schema_metadata({b"bevkit.schema": tag.encode()})


def test_a_table_of_another_version_or_columns_names_the_dataset_to_recollect(tmp_path):
    root = tmp_path / "my data"
    path = root / "episodes" / "e0" / "frames.parquet"
    path.parent.mkdir(parents=True)
    (root / "manifest.json").write_text(MANIFEST)
    pq.write_table(frames_table("frames/v1"), path)
    assert read_parquet(path, "frames").num_rows == 1  # as this bevkit writes it
    pq.write_table(frames_table("frames/v0"), path)
    with pytest.raises(SchemaError) as e:
        read_parquet(path, "frames")
    assert str(e.value).startswith(f"{path}: schema 'frames/v0', this bevkit reads 'frames/v1'")
    assert command_of(str(e.value)) == ["bevkit", "collect", str(root), "--force"]
    pq.write_table(frames_table("frames/v1", drop="ego_speed"), path)
    with pytest.raises(SchemaError, match="missing column 'ego_speed'") as e:
        read_parquet(path, "frames")
    assert command_of(str(e.value)) == ["bevkit", "collect", str(root), "--force"]
    (tmp_path / "manifest.json").write_text('{"stages": {}}')  # not a dataset's
    outside = tmp_path / "frames.parquet"
    pq.write_table(frames_table("frames/v0"), outside)
    with pytest.raises(SchemaError) as e:
        read_parquet(outside, "frames")
    assert command_of(str(e.value)) == ["bevkit", "collect", "DATASET", "--force"]


def test_stores_of_another_version_name_their_store(tmp_path):
    import zarr

    from bevkit.raster.store import open_episode
    from bevkit.slots.store import SlotStore, write_slots
    from bevkit.stores.dataset import Dataset

    root = tmp_path / "ds"
    root.mkdir()
    (root / "manifest.json").write_text(MANIFEST)
    episode = Dataset(root).slots_episode("col", "e0")
    write_slots(episode, np.zeros((2, 3, 4)), "ckpt")
    zarr.open_group(episode, mode="r+").attrs["schema"] = "slots/v0"
    with pytest.raises(SchemaError, match="slots schema 'slots/v0'") as e:
        SlotStore(root, "col").read("e0")
    assert command_of(str(e.value)) == ["bevkit", "slots", "extract", str(root), "--name", "col", "--force"]
    g = zarr.open_group(root / "raster2" / "e0.zarr", mode="w")
    g.attrs["schema"] = "bev/v1"
    with pytest.raises(SchemaError, match="BEV store lacks arrays") as e:
        open_episode(root / "raster2" / "e0.zarr")
    assert command_of(str(e.value)) == ["bevkit", "rasterize", str(root), "--bev", "raster2", "--force"]
    g.attrs["schema"] = "bev/v0"
    with pytest.raises(SchemaError, match="BEV store schema 'bev/v0'") as e:
        open_episode(root / "raster2" / "e0.zarr")
    assert command_of(str(e.value))[-3:] == ["--bev", "raster2", "--force"]


def test_a_manifest_of_another_version_says_to_collect_anew(tmp_path):
    from bevkit.stores.manifest import Manifest, StageConflict

    (tmp_path / "manifest.json").write_text(json.dumps({"format": "bevkit-dataset", "version": 0, "stages": {}}))
    with pytest.raises(StageConflict, match=r"another bevkit made it\); collect the data anew into another "
                                            r"folder: `bevkit collect NEW_FOLDER \.\.\.`$"):
        Manifest.load(tmp_path)


def test_the_command_in_the_message_rebuilds_the_split_and_tokenizers(small_dataset, tmp_path):
    from bevkit.cli import main
    from bevkit.stores.dataset import Dataset
    from bevkit.tokenize.kmeans import TokenizerSet
    from bevkit.tokenize.split import load_split

    root = tmp_path / "ds"
    shutil.copytree(small_dataset[0], root)
    small = ["--split", "50/50/0", "--speed-bins", "4", "--waypoint-bins", "4", "--target-bins", "4"]
    assert main(["fit-tokenizers", str(root), *small]) == 0
    split_path, tokenizers_path = Dataset(root).split_path, Dataset(root).tokenizers_path

    def outdate(path):
        d = json.loads(path.read_text())
        path.write_text(json.dumps({**d, "schema": d["schema"].replace("/v1", "/v0")}))

    outdate(tokenizers_path)
    with pytest.raises(SchemaError, match="tokenizer schema 'tokenizers/v0'") as e:
        TokenizerSet.load(tokenizers_path)
    assert command_of(str(e.value)) == ["bevkit", "fit-tokenizers", str(root), "--force"]
    outdate(split_path)
    with pytest.raises(SchemaError, match="split schema 'split/v0'") as e:
        load_split(split_path)
    argv = command_of(str(e.value))
    assert argv == ["bevkit", "fit-tokenizers", str(root), "--force"]
    assert main([*argv[1:], *small]) == 0
    load_split(split_path)  # rebuilt: this bevkit reads them
    TokenizerSet.load(tokenizers_path)
