"""One writer per stage of a dataset, and clean-up that spares live writers' temporary files."""
import json
import os
import subprocess
import sys

import pytest

from bevkit.stores.io import TMP_PREFIX, atomic_dir, atomic_file, atomic_write_bytes
from bevkit.stores.jsonlog import trim_log
from bevkit.stores.lock import StageBusy, acquire, release, remove_dead_tmp

HOLD = "import sys, time; from bevkit.stores.lock import acquire; acquire(sys.argv[1], sys.argv[2]); " \
       "print('held', flush=True); time.sleep(60)"


@pytest.fixture
def holder(tmp_path):
    """Another process holding the 'collect' lock of tmp_path/ds."""
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path / "ds"), "collect"], stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "held"
    yield p
    p.kill()
    p.wait()


def test_a_second_writer_of_a_stage_is_refused_with_the_holders_pid(tmp_path, holder):
    with pytest.raises(StageBusy, match=f"process {holder.pid}"):
        acquire(tmp_path / "ds", "collect")
    acquire(tmp_path / "ds", "rasterize:bev")  # another stage of the same dataset may run beside it
    release(tmp_path / "ds", "rasterize:bev")
    holder.kill()
    holder.wait()
    acquire(tmp_path / "ds", "collect")  # a killed holder leaves no stale lock
    release(tmp_path / "ds", "collect")


def test_a_second_collect_is_refused_before_any_work(small_dataset, tmp_path, holder, capsys):
    import shutil

    from bevkit.cli import main

    shutil.copytree(small_dataset[0], tmp_path / "ds", dirs_exist_ok=True, ignore=shutil.ignore_patterns(".locks"))
    before = (tmp_path / "ds" / "manifest.json").read_bytes()
    assert main(["collect", str(tmp_path / "ds"), "--routes", "2", "--route-length", "150", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"process {holder.pid}" in err[0]
    assert (tmp_path / "ds" / "manifest.json").read_bytes() == before


def test_stage_start_removes_only_the_temporary_files_of_dead_writers(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    try:
        names = {"live": f"{TMP_PREFIX}a.json.{live.pid}-0123abcd", "dead": f"{TMP_PREFIX}b.json.{dead.pid}-0123abcd",
                 "old": f"{TMP_PREFIX}c.json.0123abcd", "mine": f"{TMP_PREFIX}d.pt.{os.getpid()}-0123abcd",
                 "dead_dir": f"{TMP_PREFIX}e.zarr.{dead.pid}-0123abcd"}
        for key, name in names.items():
            (tmp_path / "x").mkdir(exist_ok=True)
            if key.endswith("dir"):
                (tmp_path / "x" / name).mkdir()
                (tmp_path / "x" / name / "zarr.json").write_text("{}")
            else:
                (tmp_path / "x" / name).write_text("")
        assert remove_dead_tmp(tmp_path, TMP_PREFIX) == 3
        assert sorted(p.name for p in (tmp_path / "x").iterdir()) == sorted([names["live"], names["mine"]])
    finally:
        live.kill()
        live.wait()


def test_a_temporary_file_removed_under_a_writer_fails_loudly(tmp_path):
    path = tmp_path / "t.json"
    with pytest.raises(OSError, match="vanished"):
        with atomic_file(path, required=True) as tmp:
            tmp.write_text("x")
            tmp.unlink()  # what another process's clean-up did before pids were in the names
    assert not path.exists()
    with pytest.raises(OSError, match="vanished"):
        with atomic_dir(tmp_path / "d") as tmp:
            tmp.rmdir()
    atomic_write_bytes(path, b"ok")
    assert path.read_bytes() == b"ok" and str(os.getpid()) not in path.name


def test_trim_log_drops_rows_past_the_checkpoint_and_a_cut_last_line(tmp_path):
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps({"step": s, "loss": 1.0}) + "\n" for s in (10, 20, 30)) + '{"step": 4')
    assert trim_log(log, "step", 20) == 2
    assert [json.loads(x)["step"] for x in log.read_text().splitlines()] == [10, 20]
    assert trim_log(log, "step", 20) == 0
    assert trim_log(log, "step", 0) == 2 and log.read_text() == ""
    assert trim_log(tmp_path / "none.jsonl", "step", 5) == 0
