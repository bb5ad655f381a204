"""What the eval tests share: a copy of the small dataset per test module, to drive and write
results into."""
from __future__ import annotations

import shutil

import pytest


@pytest.fixture(scope="module")
def dataset(small_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("eval") / "ds"
    shutil.copytree(small_dataset[0], root)
    return root
