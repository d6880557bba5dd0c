"""Lyapunov functions: V_NP (eqs. (12)-(18), Lemma 2) against closed forms and numpy; WSAQF / SOS
(eqs. (20)-(23)); analytic gradients against finite differences."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from rehyb_torch.gp import psd_cholesky
from rehyb_torch.stable.gpssm import MAX_JITTER_TRIES
from rehyb_torch.stable.lyapunov import LyapunovFunction, NonparametricLyapunov, PDMatrix, SOSLyapunov, WSAQFLyapunov


def _np_k(a, b, ls, sf2):
    d = (a[:, None, :] - b[None, :, :]) / ls
    return sf2 * np.exp(-0.5 * (d**2).sum(-1))


def test_vnp_zero_at_origin_positive_and_decreasing(sshape, fitted):
    """Lemma 2: V(0) = 0, V > 0 elsewhere, V(x_k) > V(x_{k+1}) on every training pair."""
    _, _, x_k, x_k1 = sshape
    _, V = fitted
    with torch.no_grad():
        assert V(torch.zeros(2, dtype=torch.float64)).item() == 0.0
        dec = V(x_k) - V(x_k1)
        assert bool((dec > 0).all()), float(dec.min())
        # the decrease equals the stage cost l(x_k) (max{0, .} inactive on the chains)
        torch.testing.assert_close(dec, V.stage_cost(x_k), rtol=1e-6, atol=1e-12)
        g = torch.Generator().manual_seed(0)
        pts = torch.randn(500, 2, generator=g, dtype=torch.float64) * 40
        assert bool((V(pts) > 0).all())


def test_bellman_identity_on_training_pairs(sshape, fitted):
    """eq. (12)/(14): V_inf(x_k) - V_inf(x_{k+1}) = l(x_{k+1}) for every pair."""
    _, _, x_k, x_k1 = sshape
    _, V = fitted
    with torch.no_grad():
        lhs = V.v_inf(x_k) - V.v_inf(x_k1)
        rhs = V.stage_cost(x_k1)
    assert float((lhs - rhs).abs().max()) < 1e-6 * float(rhs.abs().max())


def test_kappa_matches_eq15_numpy(sshape, fitted):
    _, _, x_k, x_k1 = sshape
    _, V = fitted
    a, b = x_k[:40].numpy(), x_k1[:40].numpy()
    ls = V.lengthscale.detach().numpy()
    sf2 = float(V.signal_var.detach())
    ref = _np_k(a, a, ls, sf2) - _np_k(b, a, ls, sf2) - _np_k(a, b, ls, sf2) + _np_k(b, b, ls, sf2)
    got = V.kappa(x_k[:40], x_k1[:40]).detach().numpy()
    np.testing.assert_allclose(got, ref, atol=1e-12)
    assert np.linalg.eigvalsh(ref).min() > -1e-10  # kappa is PSD (feature-difference Gram matrix)


def test_nll_matches_eq18_numpy(sshape, fitted):
    _, _, x_k, x_k1 = sshape
    _, V = fitted
    xa, xb = x_k[:30], x_k1[:30]
    kap = V.kappa(xa, xb).detach().numpy()
    lv = V.stage_cost(xb).detach().numpy()
    got = float(V.negative_log_likelihood(xa, xb).detach())
    _, jit = psd_cholesky(torch.as_tensor(kap), regulariser=V.regulariser, max_tries=MAX_JITTER_TRIES)  # same bounded jitter as the model
    kj = kap + float(jit) * np.eye(30)
    ref = 0.5 * lv @ np.linalg.solve(kj, lv) + 0.5 * np.linalg.slogdet(kj)[1] + 15 * math.log(2 * math.pi)
    assert got == pytest.approx(ref, rel=1e-6)


@pytest.mark.parametrize("kind", ["np", "wsaqf", "sos"])
def test_analytic_gradient_matches_finite_differences(sshape, fitted, kind):
    _, _, x_k, x_k1 = sshape
    if kind == "np":
        V = fitted[1]
    elif kind == "wsaqf":
        V = WSAQFLyapunov().fit(x_k, x_k1, steps=20, restarts=1)
    else:
        V = SOSLyapunov().fit(x_k, x_k1, steps=20, restarts=1)
    g = torch.Generator().manual_seed(4)
    x = x_k[torch.randint(0, x_k.shape[0], (20,), generator=g)] + torch.randn(20, 2, generator=g, dtype=torch.float64)
    v, grad = V.value_and_grad(x)
    v_ag, grad_ag = LyapunovFunction.value_and_grad(V, x)  # autograd reference
    torch.testing.assert_close(v, v_ag, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(grad, grad_ag, rtol=1e-7, atol=1e-12)
    h = 1e-6
    for j in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[j] = h
        with torch.no_grad():
            fd = (V(x + e) - V(x - e)) / (2 * h)
        torch.testing.assert_close(grad[:, j], fd, rtol=1e-4, atol=1e-8)


def test_pd_matrix_floor_and_parameter_counts(sshape):
    _, _, x_k, x_k1 = sshape
    P = PDMatrix(3, floor=0.01)
    with torch.no_grad():
        P.raw.copy_(torch.tensor([[-30.0, 0, 0], [5.0, -30.0, 0], [1.0, 2.0, -30.0]], dtype=torch.float64))
    assert np.linalg.eigvalsh(P().detach().numpy()).min() >= 0.01 - 1e-12
    W = WSAQFLyapunov()
    S = SOSLyapunov()
    # free parameters as in the paper: 4 symmetric 2x2 (12) + 3 centres (6) = 18; one 5x5 = 15
    n_w = sum(p.numel() - p.shape[0] * (p.shape[0] - 1) // 2 for p in (m.raw for m in W.P)) + W.eps.numel()
    n_s = S.P.raw.numel() - 10
    assert (n_w, n_s) == (18, 15)
    for V in (W.fit(x_k, x_k1, steps=30, restarts=1), S.fit(x_k, x_k1, steps=30, restarts=1)):
        for m in V.modules():
            if isinstance(m, PDMatrix):
                assert np.linalg.eigvalsh(m().detach().numpy()).min() >= 0.01 - 1e-12
        with torch.no_grad():
            assert V(torch.zeros(1, 2, dtype=torch.float64)).item() == 0.0


def test_eq23_fit_lowers_the_violation(sshape):
    _, _, x_k, x_k1 = sshape
    rot = torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=torch.float64)
    # a rotating data set where |x| grows along pairs: the identity start violates eq. (23)
    xa = x_k
    xb = 0.98 * x_k @ rot.T * 0.2 + 0.8 * x_k1
    for cls in (WSAQFLyapunov, SOSLyapunov):
        V = cls()
        with torch.no_grad():
            V.scale.fill_(float(xa.norm(dim=-1).max()))
            start = float(V.decrease_violation(xa, xb))
        V.fit(xa, xb, steps=150, restarts=2, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            assert float(V.decrease_violation(xa, xb)) <= start
        assert V.final_loss <= start


def test_vnp_bad_input_and_round_trip(sshape, fitted):
    _, _, x_k, x_k1 = sshape
    _, V = fitted
    before = {k: v.clone() for k, v in V.state_dict().items()}
    with pytest.raises(ValueError, match="x_k and x_k1 must differ"):
        V.fit(x_k[:5], x_k[:5])
    bad = x_k1.clone()
    bad[0, 0] = float("inf")
    with pytest.raises(ValueError, match="x_k1"):
        V.fit(x_k, bad)
    assert all(torch.equal(before[k], v) for k, v in V.state_dict().items())
    buf = io.BytesIO()
    torch.save(V.state_dict(), buf)
    buf.seek(0)
    fresh = NonparametricLyapunov(2, lengthscale_bounds=V.lengthscale_bounds)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    x = torch.randn(9, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 10
    with torch.no_grad():
        assert torch.equal(fresh(x), V(x))
