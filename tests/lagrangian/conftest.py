"""Shared set-up for the Lagrangian-GP tests."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _float64_default():
    """float64 inside these tests only (restored afterwards for other areas)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)
