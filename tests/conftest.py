"""Shared fixtures: an isolated town cache and one tiny real-SUMO dataset per session."""
from __future__ import annotations

import os
import shutil
from dataclasses import asdict, replace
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


def _untrained_carformer(root, path, representation="slots", context=2, tokenizers=None, num_objects=4,
                         scene_dim=32, extra=None):
    from bevkit.carformer.checkpoint import save_checkpoint
    from bevkit.carformer.model import CarFormer, CarFormerConfig
    from bevkit.data.carformer import SampleConfig
    from bevkit.stores.dataset import Dataset
    from bevkit.tokenize.kmeans import TokenizerSet

    tk = TokenizerSet.load(Dataset(root).tokenizers_path)
    cfg = CarFormerConfig(representation=representation, context=context, num_objects=num_objects,
                          scene_dim=scene_dim, target_bins=tuple(tk["target_point"].bins),
                          light_bins=tk["light"].bins[0], speed_bins=tk["speed"].bins[0],
                          waypoint_bins=tuple(tk["waypoints"].bins), n_layer=1, n_head=2, n_embd=32, n_inner=64,
                          dropout=0.0)
    sample = SampleConfig(representation=representation, context=context)
    save_checkpoint(path, CarFormer(cfg), {"sample_config": asdict(sample), "tokenizers": tokenizers or tk.to_json(),
                                           "train_config": {}, **(extra or {})})
    return path


@pytest.fixture
def untrained_carformer():
    """untrained_carformer(root, path, representation, ...): a tiny random CarFormer checkpoint
    at `path` built on the dataset's tokenizers (test modules cannot import from conftest)."""
    return _untrained_carformer
