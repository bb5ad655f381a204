"""A tiny dataset carried through the whole data pipeline once: rasterised with enlargement,
tokenizers fitted, a (random, untrained) SAVi checkpoint and the slots extracted with it."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from bevkit.cli import main

SAVI = dict(resolution=48, num_slots=4, slot_size=32, slot_mlp=64, enc_channels=(16, 16), enc_strides=(2, 1),
            enc_mlp=32, dec_broadcast=6, dec_channels=(16, 16, 16, 16), dec_strides=(2, 2, 2, 1),
            predictor_layers=1, predictor_heads=2, predictor_mlp=64)


@pytest.fixture(scope="session")
def pipeline_dataset(small_dataset, tmp_path_factory):
    import torch

    from bevkit.raster.render import RasterConfig
    from bevkit.stages.rasterize import rasterize
    from bevkit.slots.extract import extract
    from bevkit.slots.model import SAVi, SAViConfig, save_checkpoint

    root = tmp_path_factory.mktemp("agent") / "ds"
    shutil.copytree(small_dataset[0], root)
    rasterize(root, RasterConfig(enlarge=True, seed=3), progress=False)
    assert main(["fit-tokenizers", str(root), "--split", "50/50/0", "--speed-bins", "6",
                 "--waypoint-bins", "8", "--target-bins", "6"]) == 0
    torch.manual_seed(0)
    ckpt = root / "savi" / "default" / "checkpoint.pt"  # a SAVi run's name before best.pt: still found by hash
    save_checkpoint(ckpt, SAVi(SAViConfig(**SAVI)))
    extract(root, ckpt, progress=False)
    return root


class FakePolicy:
    """Stands in for bevkit.carformer.infer.Policy: records every batch it is given and
    answers the waypoints it is told to (default: 1 m/s straight ahead)."""

    def __init__(self, sample_config, tokenizers, answers=None):
        self.sample_config, self.tokenizers = sample_config, tokenizers
        self.representation = sample_config.representation
        self.batches: list[dict] = []
        self.answers = list(answers) if answers is not None else None

    def predict(self, batch):
        self.batches.append({k: v.clone() for k, v in batch.items()})
        if self.answers:
            return np.asarray(self.answers.pop(0))[None]
        return np.stack([np.arange(1, 5) * 0.5, np.zeros(4)], axis=-1)[None]


@pytest.fixture
def fake_policy():
    """The FakePolicy class (test modules cannot import from conftest)."""
    return FakePolicy
