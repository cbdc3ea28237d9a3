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


@pytest.fixture(scope="session")
def floor_data_dir(tmp_path_factory):
    """256 random-policy FloorPositioning transitions on disk, collected once per test run
    (tests read them, none writes them)."""
    from torchrl_voila.data import collect_transitions

    folder = tmp_path_factory.mktemp("data") / "floor"
    collect_transitions("floor_positioning", 256, folder, envs_per_worker=8, frames_per_batch=128,
                        progress=False, verbose=False)
    return folder
