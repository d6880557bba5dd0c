"""Run the LoG-GP tests with single-threaded BLAS: the numpy oracles factorise small matrices,
which a multithreaded OpenBLAS slows down many times on the shared 2-core machines."""

from collections.abc import Iterator

import pytest


@pytest.fixture(autouse=True)
def _single_thread_blas() -> Iterator[None]:
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield
