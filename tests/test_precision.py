"""bfloat16 on the CPU only where the CPU has it natively; CUDA's rule untouched."""
from __future__ import annotations

import pytest
import torch

from bevkit import precision


@pytest.fixture
def cpu_without_bf16(monkeypatch):
    for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        monkeypatch.setattr(torch.cpu, name, lambda: False, raising=False)


def test_bf16_on_a_cpu_without_it_is_refused_with_the_fix(cpu_without_bf16):
    assert not precision.cpu_bf16_native()
    with pytest.raises(ValueError, match="no native bfloat16.*leave out --bf16"):
        precision.autocast(torch.device("cpu"), bf16=True)
    with precision.autocast(torch.device("cpu"), bf16=False):  # float32 as asked
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32


def test_the_slot_extractor_refuses_it_too(cpu_without_bf16):
    from bevkit.slots.config import preset
    from bevkit.slots.extract import frame_features
    from bevkit.slots.model import SAVi

    model = SAVi(preset("cpu-colour", num_slots=4)).eval()
    size = model.config.resolution
    with pytest.raises(ValueError, match="leave out --bf16"):
        frame_features(model, torch.rand(1, 3, size, size), bf16=True)
    assert frame_features(model, torch.rand(1, 3, size, size)).dtype == torch.float32


def test_bf16_runs_where_the_cpu_has_it(monkeypatch):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True, raising=False)
    assert precision.cpu_bf16_native()
    with precision.autocast(torch.device("cpu"), bf16=True):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16
