"""The per-tick shortcuts of the LoG-GP give exactly the results of the plain computations they
replace: the batched kernel matrices of a split's two children, the cheap overflow test of the
expanded square, the ufunc reductions, the list-based routing and the tensor-input fast path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rehyb_torch.loggp import LoGGP

F64 = torch.float64


def _model(d: int, p: int, dtype: torch.dtype = F64) -> LoGGP:
    g = torch.Generator().manual_seed(d * 10 + p)
    ls = 0.3 + torch.rand(p, d, generator=g, dtype=F64)
    return LoGGP(d, p, n_bar=20, lengthscale=ls, signal_std=torch.linspace(0.5, 1.5, p, dtype=F64), dtype=dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_children_kmat_blocks_equal_their_own_evaluation_bit_for_bit(dtype: torch.dtype) -> None:
    rng = np.random.default_rng(0)
    npd = np.float64 if dtype == torch.float64 else np.float32
    for d, p in ((1, 1), (2, 3), (7, 2), (8, 4)):
        m = _model(d, p, dtype)
        for m1, m2 in ((1, 1), (1, 17), (30, 29), (64, 3), (5, 90)):
            A = (rng.standard_normal((m1, d)) * 2).astype(npd)
            B = (rng.standard_normal((m2, d)) + 1).astype(npd)
            got = m._children_kmat(0, [A, B])
            for X, G in zip((A, B), got):
                want = m._kmat_batch(X - m._be.colmean(X), m._a["inv_ls"][0], m._a["sf2"][0])
                assert G.shape == want.shape == (p, X.shape[0], X.shape[0])
                assert G.flags["C_CONTIGUOUS"] and G.dtype == npd
                assert np.array_equal(G, want)


def test_children_kmat_defers_overflow_and_empty_children_to_the_caller() -> None:
    m = _model(2, 2)
    A = np.array([[0.0, 0.0], [1e200, 0.0], [2.0, 1.0]])
    assert m._children_kmat(0, [A, A[:2]]) == [None, None]  # the expanded square overflows
    assert m._children_kmat(0, [A[:0], A]) == [None, None]  # an empty child
    # and the caller's own evaluation of such a child is the exact elementwise one
    K = m._kmat_batch(A - m._be.colmean(A), m._a["inv_ls"][0], m._a["sf2"][0])
    assert np.isfinite(K).all() and K[0, 0, 1] == 0.0 and K[0, 0, 2] > 0.0


def test_overflow_test_agrees_with_a_full_scan() -> None:
    rng = np.random.default_rng(1)
    m = _model(3, 1)
    cases = [rng.standard_normal((40, 3)) * s for s in (1e-3, 1.0, 1e100, 1e152, 1e155, 1e160, 1e200)]
    cases.append(np.vstack([rng.standard_normal((5, 3)), [[1e300, 0.0, 0.0]]]))
    seen = set()
    for U in cases:
        hsq = 0.5 * (U * U).sum(1)
        with np.errstate(over="ignore", invalid="ignore"):
            G = U @ U.T
            G -= hsq[:, None]
            G -= hsq[None, :]
        nan = bool(np.isnan(G).any())
        seen.add(nan)
        assert m._sq_overflow(hsq, G) == nan
    assert seen == {True, False}  # both outcomes were exercised


def test_ufunc_reductions_equal_the_numpy_methods() -> None:
    rng = np.random.default_rng(2)
    be = _model(2, 1)._be
    for shape in ((1, 3), (2, 7), (100, 7), (37, 1)):
        for dt in (np.float64, np.float32):
            a = (rng.standard_normal(shape) * 10 ** rng.uniform(-5, 5)).astype(dt)
            assert np.array_equal(be.colmax(a), a.max(0)) and np.array_equal(be.colmin(a), a.min(0))
            assert np.array_equal(be.colmean(a), a.mean(0)) and be.colmean(a).dtype == a.mean(0).dtype
            assert be.colmean(a[:, 0]) == a[:, 0].mean()


def test_routing_reads_lists_and_arrays_alike() -> None:
    g = torch.Generator().manual_seed(3)
    X = torch.rand(400, 3, generator=g, dtype=F64)
    Y = torch.sin(X.sum(1, keepdim=True))
    m = LoGGP(3, 1, n_bar=15, overlap_ratio=0.3, seed=4)
    m.update(X, Y)
    assert m.num_leaves > 10
    for x in X[:50]:
        xa = x.numpy()
        w_arr = m._pred_weights(xa)
        assert w_arr == m._pred_weights(xa.tolist()) == m._pred_weights(list(map(float, xa)))
        assert m._leaf_weights(xa) == m._leaf_weights(xa.tolist())
        snap = m._rng_snapshot()
        leaf = m._route_from(0, xa)
        m._rng_restore(snap)  # the same draws again (also across a refill of the pool)
        assert m._route_from(0, xa.tolist()) == leaf


def test_tensor_inputs_of_any_dtype_and_grad_flag_predict_alike() -> None:
    g = torch.Generator().manual_seed(5)
    X = torch.rand(120, 2, generator=g, dtype=F64)
    Y = torch.cos(3 * X[:, :1])
    m = LoGGP(2, 1, n_bar=20)
    m.update(X, Y)
    q = torch.rand(2, generator=g, dtype=F64)
    mu, var = m.predict(q)
    for variant in (q.clone().requires_grad_(True), q[None][0], q.numpy(), q.tolist()):
        mu2, var2 = m.predict(variant)
        assert torch.equal(mu2, mu) and torch.equal(var2, var)
    q32 = q.float()
    assert torch.equal(m.predict(q32)[0], m.predict(q32.double())[0])  # converted, as before
    # the fast path returns a view of the caller's tensor: the model never writes into it
    x = torch.rand(2, generator=g, dtype=F64)
    keep = x.clone()
    m.update(x, torch.tensor([0.3], dtype=F64))
    m.predict(x)
    assert torch.equal(x, keep)

