import pytest
import torch


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny matrices: intra-op threads only add synchronisation (badly so on a loaded CI box)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
