"""Fixtures for tests/gp only."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """Run the GP tests single-threaded (restored afterwards).

    On the shared 2-core machines intra-op threading under load makes small linear algebra 10-50x
    slower (spin-waiting threads); one thread is both faster and deterministic here.
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
