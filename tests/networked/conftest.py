"""Shared fixtures of the networked tests."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread: None) -> None:
    """Every networked test module runs on one torch thread (tests/conftest.py)."""
