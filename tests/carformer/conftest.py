"""One intra-op thread for the CarFormer tests: the models are tiny, and on a shared 2-core
machine a second OpenMP thread that spins waiting for a busy core costs far more than it gives."""
import pytest
import torch


@pytest.fixture(autouse=True)
def one_torch_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
