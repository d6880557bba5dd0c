"""The zero-copy BLAS binding is safe to call from several threads at once.

Each call's integer arguments (sizes, leading dimensions, LAPACK's info) are passed by
reference; they live in per-thread scratch, so two threads solving systems of different sizes
never read each other's.  Oracle: numpy/scipy on the same blocks.
"""

from __future__ import annotations

import sys
import threading

import numpy as np
import pytest
import scipy.linalg

from rehyb_torch.loggp import _blas

pytestmark = pytest.mark.skipif(not _blas.AVAILABLE, reason="needs scipy's BLAS/LAPACK capsules")


def _spd(n: int, seed: int) -> np.ndarray:
    a = np.random.default_rng(seed).standard_normal((n, n))
    return a @ a.T + n * np.eye(n)


def _worker(n: int, lda: int, seed: int, reps: int, errors: list[str], barrier: threading.Barrier) -> None:
    A = _spd(n, seed)
    L_ref = np.linalg.cholesky(A)
    b = np.random.default_rng(seed + 1).standard_normal(n)
    v_ref = scipy.linalg.solve_triangular(L_ref, b, lower=True)
    vt_ref = scipy.linalg.solve_triangular(L_ref, b, lower=True, trans="T")
    B = np.random.default_rng(seed + 2).standard_normal((3, n))
    V_ref = scipy.linalg.solve_triangular(L_ref, B.T, lower=True).T
    inv_ref = np.linalg.inv(A)
    barrier.wait()
    for _ in range(reps):
        S = np.zeros((lda, lda))  # a [lda, lda] slot; the factor lives in its leading n x n block
        S[:n, :n] = A
        if _blas.potrf_lower(S.ctypes.data, lda, n) != 0:
            errors.append(f"potrf failed (n={n})")
            return
        L = np.tril(S[:n, :n])
        if not np.allclose(L, L_ref, rtol=1e-12, atol=1e-12):
            errors.append(f"potrf n={n}: wrong factor")
            return
        v = b.copy()
        _blas.trsv_lower(S.ctypes.data, lda, n, v)
        vt = b.copy()
        _blas.trsv_lower_t(S.ctypes.data, lda, n, vt)
        V = B.copy()
        _blas.trsm_lower(S.ctypes.data, lda, n, V)
        if not (np.allclose(v, v_ref, rtol=1e-10) and np.allclose(vt, vt_ref, rtol=1e-10) and np.allclose(V, V_ref, rtol=1e-10)):
            errors.append(f"triangular solve n={n}: wrong result")
            return
        T = np.array(L, order="C")
        if _blas.potri_lower(T.ctypes.data, n, n) != 0:
            errors.append(f"potri failed (n={n})")
            return
        if not np.allclose(np.tril(T), np.tril(inv_ref), rtol=1e-9, atol=1e-12):
            errors.append(f"potri n={n}: wrong inverse")
            return


def test_concurrent_calls_of_different_sizes_are_correct() -> None:
    """Four threads, four sizes, every routine of the binding, thread switches as often as the
    interpreter allows: every result equals the single-threaded oracle."""
    sizes = [(7, 9), (40, 64), (13, 13), (90, 100)]
    errors: list[str] = []
    barrier = threading.Barrier(len(sizes))
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=_worker, args=(n, lda, 10 * k, 300, errors, barrier)) for k, (n, lda) in enumerate(sizes)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    assert not errors, errors[:4]
