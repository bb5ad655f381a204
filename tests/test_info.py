"""`bevkit info` tells finished, running, interrupted and failed stages apart."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

from bevkit.cli import main
from bevkit.stores import layout
from bevkit.stores.io import TMP_PREFIX
from bevkit.stores.manifest import Manifest

CLI = [sys.executable, "-c", "from bevkit.cli import entry; entry()"]


def _indexed(root) -> int:
    return len([p for p in (root / "index").glob("*.json") if not p.name.startswith(TMP_PREFIX)]) \
        if (root / "index").is_dir() else 0


def test_a_killed_collect_is_interrupted_with_its_progress(tmp_path, capsys):
    root = tmp_path / "ds"
    proc = subprocess.Popen(CLI + ["collect", str(root), "--routes", "3", "--route-length", "100", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    while _indexed(root) == 0 and proc.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    done = _indexed(root)
    assert 1 <= done < 3, "the run finished before it could be killed; the test proves nothing"
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert f"stage collect: interrupted, {done} of 3 episodes done; rerun the same command" in out, out
    assert f"episodes {done}: kept {done}" in out and "no finished episodes yet" not in out, out


def test_a_stage_whose_items_failed_is_failed_and_a_live_one_running(small_dataset, tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(small_dataset[0], root)
    lanes = layout.map_path(root, "grid")
    lanes.write_bytes(lanes.read_bytes()[:100])
    assert main(["rasterize", str(root), "--quiet"]) == 1
    Manifest.load(root).begin("fit-tokenizers-test", {})  # begun by this (live) process
    capsys.readouterr()
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "stage collect: complete, finished" in out
    assert "stage rasterize:bev: failed, 0 of 2 episodes done; the same command retries" in out, out
    assert f"stage fit-tokenizers-test: running (process {os.getpid()})" in out, out
    assert json.loads((root / "manifest.json").read_text())["stages"]["rasterize:bev"]["status"] == "partial"
