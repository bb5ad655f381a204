"""The Ray executor on a local Ray cluster: the same datasets as the local pool, a killed worker's
task retried once (none lost or duplicated), and the missing extra refused in one line."""
from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest

from bevkit.cli import main
from bevkit.stores.digest import content

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def local_ray():
    # a Ray of the test's own, whatever cluster this machine runs
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    # the tasks below live in this test module, which Ray's workers cannot import: ship them by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.shutdown()


def die_once_then_square(arg: tuple[int, str]) -> int:
    x, folder = arg
    marker = Path(folder) / f"{x}.tried"
    if x == 2 and not marker.exists():  # the first attempt's process dies mid-task
        marker.touch()
        os._exit(1)
    (Path(folder) / f"{x}.done").write_text(str(x * x))
    return x * x


def always_die(arg: int) -> int:
    if arg == 1:
        os._exit(1)
    return arg


def test_a_killed_worker_is_retried_once_and_no_task_is_lost_or_repeated(local_ray, tmp_path):
    from bevkit.executor import RayExecutor

    out = list(RayExecutor(2).map_unordered(die_once_then_square, [(i, str(tmp_path)) for i in range(6)]))
    assert sorted(task[0] for task, _ in out) == list(range(6))  # each task's result exactly once
    assert {task[0]: r for task, r in out} == {i: i * i for i in range(6)}
    assert (tmp_path / "2.tried").exists() and len(list(tmp_path.glob("*.done"))) == 6


def test_a_worker_that_dies_every_time_fails_its_task_only(local_ray):
    from bevkit.executor import RayExecutor

    out = dict(RayExecutor(2).map_unordered(always_die, [0, 1, 2]))
    assert out[0] == 0 and out[2] == 2
    assert isinstance(out[1], RuntimeError) and "Worker" in str(out[1])


def test_collect_and_rasterize_through_ray_equal_the_local_pool(local_ray, small_dataset, tmp_path, capsys):
    src, cfg, _ = small_dataset  # collected in this process
    local, remote = tmp_path / "local", tmp_path / "ray"
    shutil.copytree(src, local)
    assert main(["rasterize", str(local), "--workers", "2", "--quiet"]) == 0  # the local pool
    options = ["--town", *cfg.towns, "--routes", str(cfg.routes), "--route-length", str(cfg.route_length)]
    assert main(["collect", str(remote), *options, "--executor", "ray", "--workers", "2", "--quiet"]) == 0
    assert main(["rasterize", str(remote), "--executor", "ray", "--workers", "2", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "episodes 2: kept 2" in out and "frames" in out  # the same summary as with the local pool
    a, b = content(local), content(remote)
    assert a.keys() == b.keys() and any(k.startswith("bev/") for k in a)
    assert [k for k in a if a[k] != b[k]] == []


def test_without_ray_the_executor_is_refused_with_the_install_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    assert main(["collect", str(tmp_path / "ds"), "--executor", "ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'bevkit[ray]'" in err, err
    assert not (tmp_path / "ds").exists()
    toml = tmp_path / "p.toml"
    toml.write_text('dataset = "ds"\n[executor]\nkind = "ray"\n[collect]\n')
    assert main(["run", str(toml)]) == 2
    assert "pip install 'bevkit[ray]'" in capsys.readouterr().err


def test_slots_extract_as_tasks_equals_the_batched_extraction(local_ray, rastered_dataset, tmp_path):
    import numpy as np
    from bevkit.slots.model import SAVi, preset, save_checkpoint
    from bevkit.slots.store import SlotStore

    root = tmp_path / "ds"
    shutil.copytree(rastered_dataset, root)
    ckpt = tmp_path / "savi.pt"  # an untrained SAVi: its slots are as deterministic as a trained one's
    save_checkpoint(ckpt, SAVi(preset("cpu")))
    base = ["slots", "extract", str(root), "--checkpoint", str(ckpt), "--quiet"]
    assert main([*base, "--name", "inline"]) == 0
    assert main([*base, "--name", "pool", "--workers", "2"]) == 0
    assert main([*base, "--name", "ray", "--workers", "2", "--executor", "ray"]) == 0
    inline = SlotStore(root, "inline")
    for name in ("pool", "ray"):
        other = SlotStore(root, name)
        assert other.episodes == inline.episodes
        for ep in inline.episodes:
            assert np.array_equal(other.read(ep), inline.read(ep)), (name, ep)
