"""Batches gathered into one shared block equal plain fancy indexing, in the process and across
DataLoader workers; a block is reused only after every tensor viewing it is gone."""
import gc
import io
import os
import pickle
from multiprocessing.reduction import ForkingPickler
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import torch.multiprocessing  # noqa: F401  registers torch's reducers with ForkingPickler
from torch.utils.data import default_collate

from bevkit.data import batch as B
from bevkit.data.batch import BlockPool, Gather, assemble

pytestmark = pytest.mark.skipif(not B.SHARED, reason="shared blocks need memfd_create (Linux)")


def fields(rng, n=40, b=6):
    rows = rng.integers(0, n, (b, 3))
    return {
        "f16": Gather(rng.standard_normal((n, 5, 7)).astype(np.float16), rows),
        "long": Gather(rng.integers(-9, 9, (n, 2)), rows),
        "flag": Gather(rng.random((n, 4)) < 0.5, rows + 0),
        "scalar": Gather(rng.standard_normal(n).astype(np.float32), rows),
        "empty": Gather(np.zeros((n, 0), np.float32), rows),
        "computed": rng.standard_normal((b, 3, 2)),  # an array already made (e.g. unpacked BEV)
        "odd": Gather(rng.integers(0, 255, (n, 3), dtype=np.uint8), rows[:, :1]),  # 3 bytes a row: padding
    }


def plain(f):
    return {k: torch.from_numpy(v.source[v.rows] if isinstance(v, Gather) else v) for k, v in f.items()}


def send(batch):
    """What a worker's queue does with a batch: pickled with torch's pickler, unpickled."""
    buf = io.BytesIO()
    ForkingPickler(buf, pickle.HIGHEST_PROTOCOL).dump(batch)
    return pickle.loads(buf.getvalue())


def assert_same(got: dict, want: dict):
    assert list(got) == list(want)
    for k in want:
        assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape, k
        assert torch.equal(got[k], want[k]), k


@pytest.fixture(autouse=True)
def fresh_pools(monkeypatch):
    monkeypatch.setattr(B, "_pools", {})


def test_shared_block_equals_fancy_indexing_and_survives_pickling():
    f = fields(np.random.default_rng(0))
    shared = assemble(f, shared=True)
    assert isinstance(shared, B.SharedBatch)
    assert_same(shared, plain(f))
    received = send(shared)
    assert type(received) is dict
    assert_same(received, plain(f))


def test_block_is_reused_only_after_every_view_is_freed():
    rng = np.random.default_rng(1)
    first = send(assemble(fields(rng), shared=True))
    (pool,) = B._pools.values()
    (block,) = pool.blocks
    kept = first["f16"][2:, 1]  # a view made by the reader outlives the batch dict
    del first
    gc.collect()
    assert block.header[0] == 1
    f = fields(rng)
    second = send(assemble(f, shared=True))
    assert len(pool.blocks) == 2  # the first block was busy: a second one
    del kept
    gc.collect()
    assert block.header[0] == 0
    third = send(assemble(f, shared=True))
    assert len(pool.blocks) == 2 and block.header[0] == 1  # the first block again
    assert_same(third, second)


def test_a_batch_dropped_unsent_frees_its_block_and_a_sent_one_waits_for_the_reader():
    rng = np.random.default_rng(3)
    kept = assemble(fields(rng), shared=True)["f16"][0]  # used in the worker itself, never sent
    (block,) = B._pools[os.getpid()].blocks
    assert block.header[0] == 1
    del kept
    gc.collect()
    assert block.header[0] == 0
    batch = assemble(fields(rng), shared=True)
    received = send(batch)
    del batch
    gc.collect()
    assert block.header[0] == 1  # the reader still holds the batch
    del received
    gc.collect()
    assert block.header[0] == 0


def test_pool_is_bounded_and_batches_beyond_it_still_arrive():
    pool = BlockPool(blocks=2)
    held = [pool.take(100) for _ in range(4)]
    assert len(pool.blocks) == 2 and all(b.header[0] == 1 for b in held)
    rng = np.random.default_rng(2)
    B._pools[os.getpid()] = BlockPool(blocks=1)
    batches = [(f, send(assemble(f, shared=True))) for f in (fields(rng) for _ in range(3))]
    for f, got in batches:
        assert_same(got, plain(f))


def test_rows_outside_the_source_fail():
    f = {"x": Gather(np.arange(5.0), np.array([[0, 5]]))}
    with pytest.raises(IndexError):
        assemble(f, shared=True)
    with pytest.raises(IndexError):
        assemble(f, shared=False)


# ---- the CarFormer dataset -------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset(rastered_dataset, tmp_path_factory):
    """The rastered dataset with random slots (K = 5, D = 12)."""
    from bevkit.slots.store import write_slots
    from bevkit.stores import layout
    from bevkit.stores.dataset import Dataset
    root = tmp_path_factory.mktemp("batch") / "ds"
    shutil.copytree(rastered_dataset, root)
    for e in layout.kept_episodes(root):
        n = pq.ParquetFile(layout.episode_dir(root, e) / "frames.parquet").metadata.num_rows
        write_slots(Dataset(root).slots_episode("default", e), np.random.default_rng(0).standard_normal((n, 5, 12)),
                    "ckpt")
    return root


CONFIGS = [dict(representation="slots", context=2), dict(representation="slots", slot_ego=(20.0, 16.0)),
           dict(representation="attributes", context=3), dict(representation="bev", forecast=0)]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: "-".join(map(str, c.values())))
def test_batches_equal_per_sample_items_collated(dataset, config):
    from bevkit.data.carformer import CarFormerDataset, SampleConfig
    ds = CarFormerDataset(dataset, "train", SampleConfig(**config))
    idx = np.random.default_rng(0).permutation(len(ds))[:12]
    assert_same(ds.__getitems__(idx), default_collate([ds[int(i)] for i in idx]))


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: "-".join(map(str, c.values())))
def test_worker_batches_equal_the_trainers_own_process(dataset, config):
    """The trainer's loader with 2 workers (shared blocks) gives the batches, in the order, that
    it gives with none, for a seed and over epochs."""
    from bevkit.carformer.config import TrainConfig
    from bevkit.carformer.train import train_loader
    from bevkit.data.carformer import CarFormerDataset, SampleConfig
    ds = CarFormerDataset(dataset, "train", SampleConfig(**config))
    runs = {}
    for workers in (0, 2):
        cfg = TrainConfig.from_values({"representation": config["representation"], "batch_size": 16,
                                       "effective_batch": 16, "loader_workers": workers, "seed": 5})
        loader, sampler = train_loader(ds, cfg)
        runs[workers] = []
        for epoch in range(2):
            sampler.set_epoch(epoch)
            runs[workers] += list(loader)
    assert len(runs[0]) == len(runs[2]) > 2
    for a, b in zip(runs[2], runs[0]):
        assert_same(a, b)
