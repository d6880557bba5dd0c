"""GP-SSM (paper 2 eqs. (7)-(11), Lemma 1) against a numpy closed form; validation; round trips."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from rehyb_torch.stable.data import lasa_names, load_lasa_shape, make_pairs, single_pattern_names, thin_trajectories
from rehyb_torch.stable.gpssm import GPSSM


def _np_kernel(a, b, ls, sf2):
    d = (a[:, None, :] - b[None, :, :]) / ls
    return sf2 * np.exp(-0.5 * (d**2).sum(-1))


def test_lasa_data_layout():
    names = lasa_names()
    assert len(names) == 30 and len(single_pattern_names()) == 26
    s = load_lasa_shape("Sshape")
    assert s.demos.shape == (7, 100, 2) and s.full.shape == (7, 1000, 2)
    assert torch.equal(s.demos[:, -1], torch.zeros(7, 2, dtype=torch.float64))  # anchored at the end
    assert torch.equal(s.demos[:, 0], s.full[:, 9])
    with pytest.raises(ValueError, match="name"):
        load_lasa_shape("NoSuchShape")


def test_thinning_keeps_chains_ending_at_origin(sshape):
    demos, thinned, x_k, _ = sshape
    for t in thinned:
        assert torch.equal(t[-1], torch.zeros(2, dtype=t.dtype))
    inputs = torch.cat([torch.zeros(1, 2, dtype=x_k.dtype), x_k])
    D = torch.cdist(inputs, inputs) + torch.eye(inputs.shape[0], dtype=x_k.dtype) * 1e9
    assert float(D.min()) >= 0.02  # initial states: start_separation * min_separation
    is_start = torch.zeros(inputs.shape[0], dtype=torch.bool)
    for t in thinned:
        is_start |= (inputs == t[0]).all(-1)
    rest = inputs[~is_start]
    Dr = torch.cdist(rest, rest) + torch.eye(rest.shape[0], dtype=x_k.dtype) * 1e9
    assert float(Dr.min()) >= 1.0
    for i, t in enumerate(thinned):  # every demonstration starts on its own training chain here
        assert torch.equal(t[0], demos[i, 0])
    assert len(thin_trajectories(demos, 0.0)[0]) == demos.shape[1]


def test_exact_reproduction_and_origin_equilibrium(sshape, fitted):
    """Lemma 1: the nominal model reproduces every training pair and mu(0) = 0."""
    _, _, x_k, x_k1 = sshape
    nominal, _ = fitted
    with torch.no_grad():
        err = (nominal(x_k) - x_k1).abs().max().item()
        mu0 = nominal(torch.zeros(2, dtype=torch.float64)).abs().max().item()
    assert err < 1e-8, err
    assert mu0 < 1e-10
    assert torch.all(nominal.jitter <= 1e-12)  # the paper's 1e-14 regulariser (no big escalation)


def test_mean_matches_numpy_closed_form(sshape, fitted):
    """eq. (9) with the identity prior mean against numpy's dense solve."""
    _, _, x_k, x_k1 = sshape
    nominal, _ = fitted
    X = nominal.X.numpy()
    Y = nominal.Y.numpy()
    rng = np.random.default_rng(0)
    xs = X[rng.choice(len(X), 25)] + rng.normal(scale=0.7, size=(25, 2))
    with torch.no_grad():
        got = nominal(torch.as_tensor(xs)).numpy()
    ls = nominal.lengthscale.detach().numpy()
    sf2 = nominal.signal_var.detach().numpy()
    for i in range(2):
        K = _np_kernel(X, X, ls[i], sf2[i]) + float(nominal.jitter[i]) * np.eye(len(X))
        alpha = np.linalg.solve(K, Y[:, i] - X[:, i])
        ref = xs[:, i] + _np_kernel(xs, X, ls[i], sf2[i]) @ alpha
        np.testing.assert_allclose(got[:, i], ref, rtol=1e-6, atol=1e-6)


def test_log_marginal_likelihood_matches_numpy():
    """eq. (10) against numpy slogdet / solve."""
    g = torch.Generator().manual_seed(1)
    X = torch.randn(30, 2, generator=g, dtype=torch.float64) * 3
    Y = torch.sin(X) + 0.1 * torch.randn(30, 2, generator=g, dtype=torch.float64)
    m = GPSSM(2, lengthscale=1.3, lengthscale_bounds=(0.5, 2.5), prior_mean="zero")
    lml = m.log_marginal_likelihood(X, Y, noise_var=0.01).detach().numpy()
    ls = m.lengthscale.detach().numpy()
    sf2 = m.signal_var.detach().numpy()
    for i in range(2):
        K = _np_kernel(X.numpy(), X.numpy(), ls[i], sf2[i]) + 0.01 * np.eye(30)
        y = Y[:, i].numpy()
        ref = -0.5 * y @ np.linalg.solve(K, y) - 0.5 * np.linalg.slogdet(K)[1] - 15 * math.log(2 * math.pi)
        assert lml[i] == pytest.approx(ref, rel=1e-10)


def test_bad_input_rejected_and_model_unchanged(fitted):
    nominal, _ = fitted
    before = {k: v.clone() for k, v in nominal.state_dict().items()}
    x = torch.zeros(5, 2, dtype=torch.float64)
    bad = x.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="x_k1"):
        nominal.fit(x, bad)
    with pytest.raises(ValueError, match=r"x_k must have shape \[n, 2\]"):
        nominal.fit(torch.zeros(5, 3, dtype=torch.float64), x)
    with pytest.raises(ValueError, match="same shape"):
        nominal.fit(x, x[:4])
    with pytest.raises(ValueError, match="x must have shape"):
        nominal(torch.zeros(3, dtype=torch.float64))
    after = nominal.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    with pytest.raises(ValueError, match="prior_mean"):
        GPSSM(2, prior_mean="linear")


def test_state_dict_round_trip_weights_only(fitted):
    nominal, _ = fitted
    buf = io.BytesIO()
    torch.save(nominal.state_dict(), buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)
    fresh = GPSSM(2, lengthscale_bounds=nominal.lengthscale_bounds)
    fresh.load_state_dict(sd)
    x = torch.randn(7, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 20
    with torch.no_grad():
        assert torch.equal(fresh(x), nominal(x))


def test_float32_model_runs():
    X, Y = make_pairs(load_lasa_shape("Line").demos[:1, ::3])
    m = GPSSM(2, dtype=torch.float32, regulariser=1e-6).fit(X.float(), Y.float(), optimise=False)
    with torch.no_grad():
        out = m(X.float())
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
