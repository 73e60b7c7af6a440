import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    # the module tests run many tiny ops: one intra-op thread is faster than two on a
    # shared 2-core box (thread hand-off dominates) and keeps timings stable
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
