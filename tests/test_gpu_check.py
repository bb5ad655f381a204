"""scripts/gpu-check.sh: --cpu runs every step at tiny sizes and tables a figure for each; a
failing step is named and fails the run; without CUDA (and without --cpu) it refuses in one line."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "gpu-check.sh"
STEPS = ("device", "dataset", "savi", "carformer", "ddp", "latency")


def run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    # this interpreter's environment first on PATH: the script runs `python`
    env = {**os.environ, "PATH": str(Path(sys.executable).parent) + os.pathsep + os.environ["PATH"]}
    return subprocess.run(["bash", str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=timeout)


def rows(stdout: str) -> dict[str, list[str]]:
    """The table's rows by step: [device, figure, reference, status]."""
    out = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0] in STEPS:
            out[cells[0]] = cells[1:]
    return out


def test_cpu_run_tables_every_step_with_its_figure_and_leaves_the_dataset_alone(rastered_dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(rastered_dataset, ds)
    before = sorted(p.relative_to(ds) for p in ds.rglob("*"))
    p = run("--cpu", "--dataset", str(ds))
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    table = rows(p.stdout)
    assert set(table) == set(STEPS) and all(r[3] == "ok" for r in table.values()), p.stdout
    assert re.search(r"\d+ cores, torch .*, matmul \d+ GFLOP/s", table["device"][1])
    assert re.search(r"\d+ frames, 2 episodes", table["dataset"][1])
    assert re.search(r"cpu \(14 slots, 32 px\): \d+ frames/s", table["savi"][1])
    m = re.search(r"quickstart, (\d+) steps of batch 16: ([\d.]+) ms/step \(([\d.]+) s in all: 1 epoch\(s\) "
                  r"with validation and checkpoints\)", table["carformer"][1])
    assert m and int(m[1]) * float(m[2]) / 1000 <= float(m[3]) + 0.05  # the steps are a part of the run
    assert re.search(r"\d+ steps of 2 processes x batch 16", table["ddp"][1]) and "gloo" in table["ddp"][0]
    m = re.search(r"raster ([\d.]+) \+ SAVi ([\d.]+) \+ CarFormer ([\d.]+) = ([\d.]+) ms", table["latency"][1])
    assert m and abs(sum(map(float, m.groups()[:3])) - float(m[4])) < 0.02
    assert "14.02 ms" in table["latency"][2]
    assert sorted(p.relative_to(ds) for p in ds.rglob("*")) == before  # it worked on a copy


def test_a_failing_step_is_named_and_the_steps_needing_it_are_not_run(rastered_dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(rastered_dataset, ds)
    for episode in (ds / "bev").iterdir():  # a BEV store without its episodes: SAVi has nothing to train on
        if episode.is_dir():
            shutil.rmtree(episode)
    p = run("--cpu", "--dataset", str(ds))
    assert p.returncode == 1
    table = rows(p.stdout)
    assert table["device"][3] == table["dataset"][3] == "ok" and table["savi"][3] == "FAIL"
    assert [table[s][3] for s in ("carformer", "ddp", "latency")] == ["not run"] * 3
    err = p.stderr.splitlines()
    assert err[0].startswith("savi: FAIL: exit 2: ") and "needs slots" in err[1]


def test_a_step_still_running_when_the_budget_ends_fails(rastered_dataset, tmp_path):
    # a budget no step can finish in, however fast the machine: the first step's child is stopped
    p = run("--cpu", "--dataset", str(rastered_dataset), "--budget", "0.5")
    assert p.returncode == 1 and "--budget" in p.stderr
    assert all(r[3] != "ok" for s, r in rows(p.stdout).items() if s != "dataset")


def test_without_cuda_and_without_cpu_it_refuses_in_one_line(tmp_path):
    import torch
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    p = run("--dataset", str(tmp_path), timeout=120)
    assert p.returncode == 2 and p.stdout == ""
    assert len(p.stderr.splitlines()) == 1 and "no CUDA device" in p.stderr and "--cpu" in p.stderr
