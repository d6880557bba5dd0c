"""Property-based checks of the kernel and the posterior (hypothesis)."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rehyb_torch.gp import ExactGP, SEARDKernel

D64 = torch.float64


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    d=st.integers(1, 4),
    log_ls=st.floats(-2.0, 2.0),
    log_sf=st.floats(-2.0, 2.0),
)
def test_kernel_symmetric_psd_and_bounded(seed, d, log_ls, log_sf):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(15, d, generator=g, dtype=D64)
    k = SEARDKernel(d, lengthscale=10**log_ls, signal_std=10**log_sf)
    with torch.no_grad():
        K = k(X, X)
    sf2 = 10 ** (2 * log_sf)
    assert torch.allclose(K, K.T, atol=1e-12 * sf2)
    assert torch.linalg.eigvalsh(K).min() > -1e-9 * sf2
    assert (K <= sf2 * (1 + 1e-12)).all() and (K >= 0).all()
    torch.testing.assert_close(K.diagonal(), torch.full((15,), sf2, dtype=D64))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), log_sn=st.floats(-3.0, 0.0))
def test_posterior_variance_between_zero_and_prior_and_shrinks_with_data(seed, log_sn):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(30, 2, generator=g, dtype=D64)
    Y = torch.randn(30, 1, generator=g, dtype=D64)
    Xs = torch.rand(20, 2, generator=g, dtype=D64)
    gp = ExactGP(2, 1, noise_std=10**log_sn)
    _, v_small = gp.set_data(X[:10], Y[:10]).predict(Xs)
    _, v_big = gp.set_data(X, Y).predict(Xs)
    assert (v_big >= 0).all() and (v_big <= 1.0 + 1e-12).all()
    assert (v_big <= v_small + 1e-10).all()  # conditioning on more data never increases variance
