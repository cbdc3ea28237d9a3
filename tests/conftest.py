"""Shared test settings."""
import pytest
import torch


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op torch thread for the module: the tensors in these tests are small, and a
    second thread only adds contention on a shared 2-core CPU (10x slower under load)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
