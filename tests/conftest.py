"""Shared fixtures: an isolated town cache and one tiny real-SUMO dataset per session."""
from __future__ import annotations

import os
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

# Small enough to collect in a couple of seconds, big enough to have lights and traffic.
TINY = dict(towns=("grid",), routes=2, route_length=150.0)


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread_per_worker():
    """Under pytest-xdist each worker gets one core: torch's default of a thread per core
    would have the workers fight over them."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch
        torch.set_num_threads(1)


@pytest.fixture(scope="session", autouse=True)
def town_cache(tmp_path_factory) -> Path:
    """Town nets are generated into a per-session folder, never into ~/.cache.

    Set in os.environ (not monkeypatch: that is function-scoped) so subprocesses inherit it.
    """
    path = tmp_path_factory.mktemp("bevkit-cache")
    old = os.environ.get("BEVKIT_CACHE")
    os.environ["BEVKIT_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("BEVKIT_CACHE", None)
    else:
        os.environ["BEVKIT_CACHE"] = old


@pytest.fixture(scope="session")
def tiny_config():
    from bevkit.stages.collect import CollectConfig

    return CollectConfig(**TINY)


@pytest.fixture(scope="session")
def small_dataset(town_cache, tmp_path_factory, tiny_config):
    """A two-episode dataset collected once, through the Python API.

    Returns (root, config, summary). Tests must treat the folder as read-only.
    """
    from bevkit.stages.collect import collect

    root = tmp_path_factory.mktemp("small") / "ds"
    summary = collect(root, tiny_config, workers=1, progress=False)
    assert summary.counts["episodes"] == 2 and summary.counts["kept"] == 2, summary.lines
    return root, tiny_config, summary


@pytest.fixture
def sabotage(monkeypatch):
    """sabotage(n): the first n attempts of every episode collected in this process stand
    still under full brake, so that the expert's driving score is too low to keep them."""
    import bevkit.stages.collect
    from bevkit.episode import run_episode

    def arm(n: int) -> None:
        def attempt(backend, spec, seed, fps, attempt):
            return run_episode(backend, spec, seed, fps=fps, sabotage=attempt < n)
        monkeypatch.setattr(bevkit.stages.collect, "run_attempt", attempt)
    return arm


@pytest.fixture
def make_config(tiny_config):
    """tiny_config with some fields changed."""
    return lambda **changes: replace(tiny_config, **changes)


@pytest.fixture(scope="session")
def rastered_dataset(small_dataset, tmp_path_factory) -> Path:
    """small_dataset rasterised with --enlarge and tokenised (split 50/50/0 by route), once per
    session. Read-only: tests that write copy it first."""
    from bevkit.cli import main
    from bevkit.raster.render import RasterConfig
    from bevkit.stages.rasterize import rasterize

    root = tmp_path_factory.mktemp("rastered") / "ds"
    shutil.copytree(small_dataset[0], root)
    rasterize(root, RasterConfig(enlarge=True), progress=False)
    assert main(["fit-tokenizers", str(root), "--split", "50/50/0", "--speed-bins", "6",
                 "--waypoint-bins", "8", "--target-bins", "6"]) == 0
    return root
