"""Assembling a batch of tensors from gathers, and passing it out of a DataLoader worker as one
block of shared memory that the worker reuses.

torch sends each tensor a worker returns through a new shared-memory segment of its own: the
kernel zeroes and maps every page of it (about 1 ms per MB measured here), and the trainer
fetches each segment's descriptor over its own connection to the worker; for slots batches
that costs several times what the gathers do. Here, inside a worker, `assemble` gathers every
field straight into one block taken from the worker's pool of blocks (`BlockPool`); the batch
pickles as that block's descriptor plus the layout of its fields, and unpickles in the trainer
as a plain dict of tensors viewing the block. When the last of those tensors (and any view of
them) is freed, the trainer marks the block free in its header and the worker fills it again,
so its pages are neither zeroed nor mapped anew. Outside a worker `assemble` is plain fancy
indexing.
"""
from __future__ import annotations

import mmap
import os
import weakref
from multiprocessing import reduction, resource_sharer
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.data import get_worker_info

ALIGN = 64  # [bytes] each field's offset in a block: whole cache lines, any dtype's alignment
HEADER = ALIGN  # [bytes] a block's header; byte 0: 1 while the trainer may read the block, 0 once free
POOL_BLOCKS = 8  # blocks a worker keeps for reuse; more batches in flight get blocks of their own
POOL_BYTES = 2 ** 30  # [bytes] ... and at most this much memory in them
SHARED = hasattr(os, "memfd_create")  # Linux; elsewhere batches leave workers as torch sends tensors


class Gather(NamedTuple):
    """`source[rows]`, gathered along the first axis; `rows` of any shape (e.g. (B, T))."""
    source: np.ndarray
    rows: np.ndarray


Field = Gather | np.ndarray  # a gather, or an array already computed
Layout = tuple[tuple[str, int, tuple[int, ...], np.dtype], ...]  # (name, offset [bytes], shape, dtype)


def _shape(f: Field) -> tuple[tuple[int, ...], np.dtype]:
    if isinstance(f, Gather):
        return f.rows.shape + f.source.shape[1:], f.source.dtype
    return f.shape, f.dtype


def _nbytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    return int(np.prod(shape, dtype=np.int64)) * dtype.itemsize


class Block:
    """A shared-memory file of `capacity` bytes after its header, mapped into this process."""

    def __init__(self, capacity: int):
        self.capacity, self.fd = capacity, os.memfd_create("bevkit-batch")
        weakref.finalize(self, os.close, self.fd)
        os.ftruncate(self.fd, HEADER + capacity)
        self.map = mmap.mmap(self.fd, HEADER + capacity)
        self.header = np.frombuffer(self.map, np.uint8, HEADER)
        self.data = np.frombuffer(self.map, np.uint8, capacity, HEADER)


class BlockPool:
    """One worker's blocks: a free one large enough is reused, else a new one is made (kept in
    the pool while it has room)."""

    def __init__(self, blocks: int = POOL_BLOCKS, max_bytes: int = POOL_BYTES):
        self.blocks: list[Block] = []
        self.max_blocks, self.max_bytes = blocks, max_bytes

    def take(self, size: int) -> Block:
        for b in self.blocks:
            if b.header[0] == 0 and b.capacity >= size:
                b.header[0] = 1
                return b
        b = Block(size)
        b.header[0] = 1
        if len(self.blocks) < self.max_blocks and sum(x.capacity for x in self.blocks) + size <= self.max_bytes:
            self.blocks.append(b)
        return b


_pools: dict[int, BlockPool] = {}  # by process id: a forked worker starts a pool of its own


def _free(header: mmap.mmap, pid: int) -> None:
    """The trainer no longer reads the block: its worker may fill it again. Only in the process
    that received it (a process forked from it later also runs this when it drops its copy)."""
    if os.getpid() == pid:
        header[0] = 0


def _views(flat: torch.Tensor, layout: Layout) -> dict[str, torch.Tensor]:
    out = {}
    for name, start, shape, dtype in layout:
        torch_dtype = torch.from_numpy(np.zeros(0, dtype)).dtype
        out[name] = flat[start:start + _nbytes(shape, dtype)].view(torch_dtype).view(shape)
    return out


def _receive(fd: resource_sharer.DupFd, capacity: int, layout: Layout) -> dict[str, torch.Tensor]:
    """In the trainer: the batch as a plain dict of views of the block; the block is freed when
    the storage under all of them is (torch.from_numpy keeps `data` alive until then)."""
    handle = fd.detach()
    try:
        block = mmap.mmap(handle, HEADER + capacity)
    finally:
        os.close(handle)
    data = np.frombuffer(block, np.uint8, capacity, HEADER)
    weakref.finalize(data, _free, block, os.getpid()).atexit = False
    return _views(torch.from_numpy(data), layout)


def _unsent(header: np.ndarray, sent: list[bool]) -> None:
    """A batch the worker dropped without sending it (used there, say): its block is free again."""
    if not sent[0]:
        header[0] = 0


class SharedBatch(dict):
    """A worker's batch: its tensors view `block`; pickles as the block's descriptor and layout."""

    def __init__(self, block: Block, layout: Layout):
        data = block.data[:]  # this batch's own view: freed with the last tensor on it
        self.sent = [False]
        weakref.finalize(data, _unsent, block.header, self.sent).atexit = False
        super().__init__(_views(torch.from_numpy(data), layout))
        self.block, self.layout = block, layout

    def __reduce__(self):
        self.sent[0] = True  # the trainer frees the block now
        return _receive, (reduction.DupFd(self.block.fd), self.block.capacity, self.layout)


def _check_rows(f: Gather) -> None:
    """np.take's `clip` mode (the fast one with `out`) would clip a bad row instead of failing."""
    if f.rows.size and (f.rows.min() < 0 or f.rows.max() >= len(f.source)):
        raise IndexError(f"rows {f.rows.min()}..{f.rows.max()} outside 0..{len(f.source) - 1}")


def assemble(fields: dict[str, Field], shared: bool | None = None) -> dict[str, torch.Tensor]:
    """The tensors of `fields`, each `source[rows]` of a Gather or the array given. `shared`:
    into one block of the process's pool (`SharedBatch`); None: so inside a DataLoader worker."""
    if shared is None:
        shared = SHARED and get_worker_info() is not None
    if not shared:
        return {k: torch.from_numpy(f.source[f.rows] if isinstance(f, Gather) else f) for k, f in fields.items()}
    for f in fields.values():  # before a block is taken: a failed batch leaves none busy
        if isinstance(f, Gather):
            _check_rows(f)
    layout, start = [], 0
    for k, f in fields.items():
        shape, dtype = _shape(f)
        layout.append((k, start, shape, dtype))
        start += -(-_nbytes(shape, dtype) // ALIGN) * ALIGN
    block = _pools.setdefault(os.getpid(), BlockPool()).take(max(start, ALIGN))
    for (k, begin, shape, dtype), f in zip(layout, fields.values()):
        out = block.data[begin:begin + _nbytes(shape, dtype)].view(dtype).reshape(shape)
        if isinstance(f, Gather):
            np.take(f.source, f.rows, axis=0, out=out, mode="clip")
        else:
            np.copyto(out, f)
    return SharedBatch(block, tuple(layout))
