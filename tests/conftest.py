import pytest
import torch


@pytest.fixture(autouse=True)
def _float64_default():
    """Tests compare against exact truths: float64 unless a test says otherwise."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)
