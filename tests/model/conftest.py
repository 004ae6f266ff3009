import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """The model tests are many small ops: on a loaded 2-core machine (and under ``pytest -n 2``) two intra-op
    threads per process make them ~10x slower, so each model test runs single-threaded (restored afterwards)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
