"""One intra-op thread for the CarFormer tests: the models are tiny, and on a shared 2-core
machine a second OpenMP thread that spins waiting for a busy core costs far more than it gives."""
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from bevkit.cli import main


@pytest.fixture(autouse=True)
def one_torch_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def fitted(small_dataset, tmp_path_factory):
    """The tiny dataset with random slots (K=5, D=12) and tokenizers, split 50/50/0 by route."""
    from bevkit.slots.store import write_slots
    from bevkit.stores.dataset import Dataset
    from bevkit.stores import layout

    root = tmp_path_factory.mktemp("cf") / "ds"
    shutil.copytree(small_dataset[0], root)
    for e in layout.kept_episodes(root):
        n = pq.ParquetFile(layout.episode_dir(root, e) / "frames.parquet").metadata.num_rows
        write_slots(Dataset(root).slots_episode("default", e), np.random.default_rng(0).standard_normal((n, 5, 12)), "ckpt")
    assert main(["fit-tokenizers", str(root), "--split", "50/50/0", "--speed-bins", "6",
                 "--waypoint-bins", "8", "--target-bins", "6"]) == 0
    return root
