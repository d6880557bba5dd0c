"""Exact GP core vs independent oracles: numpy closed form, GPyTorch ExactGP, autograd."""

from __future__ import annotations

import io
import math

import gpytorch  # dev extra: oracle only
import numpy as np
import pytest
import torch

from rehyb_torch.gp import ExactGP, SEARDKernel, psd_cholesky

D64 = torch.float64


def _data(n=40, d=3, p=2, m=25, seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, d, generator=g, dtype=D64) * 2 - 1
    Y = torch.sin(3 * X[:, :1]) * torch.cos(2 * X[:, 1:2]) + 0.1 * torch.randn(n, p, generator=g, dtype=D64)
    Xs = torch.rand(m, d, generator=g, dtype=D64) * 2.4 - 1.2
    return X, Y, Xs


def _make_gp(d, p, ls, sf, sn):
    gp = ExactGP(d, p, noise_std=torch.tensor(sn, dtype=D64))
    gp.kernel.lengthscale = torch.tensor(ls, dtype=D64)
    gp.kernel.signal_std = torch.tensor(sf, dtype=D64)
    return gp


def _numpy_gp(X, y, Xs, ls, sf, sn):
    """Plain closed form with explicit solves (eqs. (2)-(5))."""
    X, y, Xs, ls = (np.asarray(a, dtype=np.float64) for a in (X, y, Xs, ls))

    def k(A, B):
        diff = (A[:, None, :] - B[None, :, :]) / ls
        return sf**2 * np.exp(-0.5 * (diff**2).sum(-1))

    Kt = k(X, X) + sn**2 * np.eye(len(X))
    ks = k(Xs, X)
    alpha = np.linalg.solve(Kt, y)
    mean = ks @ alpha
    var = sf**2 - np.einsum("mn,nm->m", ks, np.linalg.solve(Kt, ks.T))
    sign, logdet = np.linalg.slogdet(Kt)
    lml = -0.5 * y @ alpha - 0.5 * logdet - 0.5 * len(X) * math.log(2 * math.pi)
    return mean, var, lml


LS = [[0.4, 0.9, 1.7], [1.1, 0.5, 0.8]]
SF = [1.3, 0.7]
SN = [0.15, 0.3]


def test_kernel_matches_closed_form_and_is_batched():
    X, _, Xs = _data()
    k = SEARDKernel(3, lengthscale=torch.tensor(LS, dtype=D64), signal_std=torch.tensor(SF, dtype=D64), batch_shape=(2,))
    K = k(Xs, X)
    assert K.shape == (2, 25, 40)
    for j in range(2):
        diff = (Xs.numpy()[:, None] - X.numpy()[None]) / np.array(LS[j])
        ref = SF[j] ** 2 * np.exp(-0.5 * (diff**2).sum(-1))
        np.testing.assert_allclose(K[j].detach().numpy(), ref, rtol=0, atol=1e-13)
    assert torch.allclose(k.diag(Xs), torch.tensor(SF, dtype=D64)[:, None].pow(2).expand(2, 25))
    # positive by construction
    assert (k.lengthscale > 0).all() and (k.signal_std > 0).all()


@pytest.mark.parametrize("p", [1, 2])
def test_posterior_and_lml_match_numpy(p):
    X, Y, Xs = _data(p=p)
    gp = _make_gp(3, p, LS[:p], SF[:p], SN[:p])
    gp.set_data(X, Y)
    mean, var = gp.predict(Xs)
    lml = gp.log_marginal_likelihood()
    assert mean.shape == (25, p) and var.shape == (25, p) and lml.shape == (p,)
    for j in range(p):
        m_ref, v_ref, l_ref = _numpy_gp(X, Y[:, j], Xs, LS[j], SF[j], SN[j])
        np.testing.assert_allclose(mean[:, j].detach().numpy(), m_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(var[:, j].detach().numpy(), v_ref, rtol=0, atol=1e-10)
        assert abs(lml[j].item() - l_ref) < 1e-8


def _gpytorch_model(X, y, ls, sf, sn):
    class M(gpytorch.models.ExactGP):
        def __init__(self, x, t, lik):
            super().__init__(x, t, lik)
            self.mean_module = gpytorch.means.ZeroMean()
            self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[1]))

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    model = M(X, y, lik).double()
    model.covar_module.base_kernel.lengthscale = torch.tensor(ls, dtype=D64)
    model.covar_module.outputscale = torch.tensor(sf**2, dtype=D64)  # a variance in GPyTorch
    lik.noise = torch.tensor(sn**2, dtype=D64)  # a variance in GPyTorch
    return model, lik


@pytest.mark.parametrize("p", [1, 2])
def test_posterior_and_lml_match_gpytorch(p):
    X, Y, Xs = _data(p=p, seed=3)
    gp = _make_gp(3, p, LS[:p], SF[:p], SN[:p])
    gp.set_data(X, Y)
    mean, var = gp.predict(Xs)
    lml = gp.log_marginal_likelihood()
    with gpytorch.settings.max_cholesky_size(10**9), gpytorch.settings.fast_pred_var(False):
        for j in range(p):
            model, lik = _gpytorch_model(X, Y[:, j], LS[j], SF[j], SN[j])
            model.train(), lik.train()
            mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
            l_ref = (mll(model(X), Y[:, j]) * X.shape[0]).item()
            model.eval(), lik.eval()
            with torch.no_grad():
                f = model(Xs)
            np.testing.assert_allclose(mean[:, j].detach().numpy(), f.mean.numpy(), rtol=0, atol=1e-8)
            np.testing.assert_allclose(var[:, j].detach().numpy(), f.variance.numpy(), rtol=0, atol=1e-8)
            assert abs(lml[j].item() - l_ref) < 1e-8


def test_analytic_lml_gradient_matches_autograd_and_finite_differences():
    X, Y, _ = _data(p=2)
    gp = _make_gp(3, 2, LS, SF, SN)
    gp.set_data(X, Y)
    lml, grads = gp.lml_and_grad()
    total = gp.log_marginal_likelihood().sum()
    names = [n for n, _ in gp.named_parameters()]
    auto = torch.autograd.grad(total, list(gp.parameters()))
    assert set(grads) == set(names)
    for n, a in zip(names, auto):
        torch.testing.assert_close(grads[n], a, rtol=1e-9, atol=1e-9)
    # central finite difference on one length scale (log parameter)
    h = 1e-5
    p = gp.kernel.raw_log_lengthscale
    with torch.no_grad():
        p[1, 2] += h
        lp = gp.log_marginal_likelihood().sum().item()
        p[1, 2] -= 2 * h
        lm = gp.log_marginal_likelihood().sum().item()
        p[1, 2] += h
    assert abs((lp - lm) / (2 * h) - grads["kernel.raw_log_lengthscale"][1, 2].item()) < 1e-6


def test_shared_kernel_batch_shape_empty():
    X, Y, Xs = _data(p=2)
    k = SEARDKernel(3, lengthscale=torch.tensor(LS[0], dtype=D64), signal_std=SF[0])
    gp = ExactGP(3, 2, kernel=k, noise_std=SN[0]).set_data(X, Y)
    mean, var = gp.predict(Xs)
    for j in range(2):
        m_ref, v_ref, _ = _numpy_gp(X, Y[:, j], Xs, LS[0], SF[0], SN[0])
        np.testing.assert_allclose(mean[:, j].detach().numpy(), m_ref, atol=1e-10)
        np.testing.assert_allclose(var[:, j].detach().numpy(), v_ref, atol=1e-10)
    lml, grads = gp.lml_and_grad()
    auto = torch.autograd.grad(gp.log_marginal_likelihood().sum(), list(gp.parameters()))
    for (n, _), a in zip(gp.named_parameters(), auto):
        torch.testing.assert_close(grads[n], a, rtol=1e-9, atol=1e-9)


def test_prior_mean_function_parametric():
    X, Y, Xs = _data(p=1)
    lin = torch.nn.Linear(3, 1).double()
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[0.5, -1.0, 2.0]]))
        lin.bias.fill_(0.3)
    gp = _make_gp(3, 1, LS[:1], SF[:1], SN[:1])
    gp.mean = lin
    gp.set_data(X, Y)
    mean, var = gp.predict(Xs)
    mX = lin(X).detach()
    m_ref, v_ref, l_ref = _numpy_gp(X, (Y - mX)[:, 0], Xs, LS[0], SF[0], SN[0])
    np.testing.assert_allclose(mean[:, 0].detach().numpy(), m_ref + lin(Xs).detach()[:, 0].numpy(), atol=1e-10)
    np.testing.assert_allclose(var[:, 0].detach().numpy(), v_ref, atol=1e-10)
    assert abs(gp.log_marginal_likelihood().item() - l_ref) < 1e-8
    # analytic gradient w.r.t. the mean's parameters vs autograd
    _, grads = gp.lml_and_grad()
    auto = torch.autograd.grad(gp.log_marginal_likelihood().sum(), [lin.weight, lin.bias])
    torch.testing.assert_close(grads["mean.weight"], auto[0], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(grads["mean.bias"], auto[1], rtol=1e-9, atol=1e-9)
    # plain callable prior mean: far from data the posterior mean reverts to it
    gp2 = ExactGP(3, 1, noise_std=0.1, mean=lambda x: 2.0 * x[:, :1]).set_data(X, Y)
    far = torch.full((1, 3), 50.0, dtype=D64)
    assert abs(gp2.predict(far)[0].item() - 100.0) < 1e-9


def test_cache_refreshes_when_hyperparameters_change():
    X, Y, Xs = _data(p=1)
    gp = _make_gp(3, 1, LS[:1], SF[:1], SN[:1]).set_data(X, Y)
    m1, _ = gp.predict(Xs)
    gp.kernel.lengthscale = torch.tensor([[2.0, 2.0, 2.0]])
    m2, _ = gp.predict(Xs)
    m_ref, _, _ = _numpy_gp(X, Y[:, 0], Xs, [2.0, 2.0, 2.0], SF[0], SN[0])
    np.testing.assert_allclose(m2[:, 0].detach().numpy(), m_ref, atol=1e-10)
    assert (m1 - m2).abs().max() > 1e-3


def test_state_dict_round_trip_identical_predictions():
    X, Y, Xs = _data(p=2)
    gp = _make_gp(3, 2, LS, SF, SN).set_data(X, Y)
    buf = io.BytesIO()
    torch.save(gp.state_dict(), buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)
    gp2 = ExactGP(3, 2)  # empty, default hyperparameters
    gp2.load_state_dict(sd)
    m1, v1 = gp.predict(Xs)
    m2, v2 = gp2.predict(Xs)
    assert torch.equal(m1, m2) and torch.equal(v1, v2)
    assert gp2.num_data == 40


def test_float32_works():
    X, Y, Xs = _data(p=2)
    gp = ExactGP(3, 2, noise_std=torch.tensor(SN, dtype=D64), dtype=torch.float32)
    gp.kernel.lengthscale = torch.tensor(LS, dtype=D64)
    gp.kernel.signal_std = torch.tensor(SF, dtype=D64)
    gp.set_data(X.float(), Y.float())
    mean, var = gp.predict(Xs.float())
    assert mean.dtype == torch.float32 and var.dtype == torch.float32
    ref = _make_gp(3, 2, LS, SF, SN).set_data(X, Y)
    m64, v64 = ref.predict(Xs)
    assert (mean.double() - m64).abs().max() < 1e-3
    assert (var.double() - v64).abs().max() < 1e-3
    assert ExactGP(3).raw_log_noise_std.dtype == torch.float64  # fitting precision by default


def test_psd_cholesky_jitter_and_error():
    g = torch.Generator().manual_seed(1)
    A = torch.randn(6, 3, generator=g, dtype=D64)
    S = A @ A.T  # rank 3: singular
    L, added = psd_cholesky(S)
    assert added.item() > 0
    torch.testing.assert_close(L @ L.T, S + added * torch.eye(6, dtype=D64))
    B = -torch.eye(5, dtype=D64)
    with pytest.raises(ValueError, match=r"5x5.*smallest eigenvalue estimate -1\.0"):
        psd_cholesky(B)
    # batched: only failing members get jitter
    batch = torch.stack([torch.eye(6, dtype=D64), S])
    L, added = psd_cholesky(batch)
    assert added[0].item() == 0 and added[1].item() > 0
    assert torch.equal(L[0], torch.eye(6, dtype=D64))


def test_psd_cholesky_regulariser_warning_and_counter():
    import warnings

    from rehyb_torch.gp import numerics

    ones = torch.diag(torch.tensor([1.0, -1e-10], dtype=D64))  # the 1e-14 regulariser alone does not factorise it
    before = numerics.jitter_events
    with pytest.warns(numerics.NumericalWarning, match="rank-one"):
        L, added = psd_cholesky(ones, regulariser=1e-14, name="rank-one", warn=True)
    assert numerics.jitter_events == before + 1
    assert added.item() > 1e-14
    torch.testing.assert_close(L @ L.T, ones + added * torch.eye(2, dtype=D64))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a regulariser that suffices is no jitter event
        L, added = psd_cholesky(torch.eye(3, dtype=D64), regulariser=1e-14, warn=True)
    assert added.item() == 1e-14 and numerics.jitter_events == before + 1
    torch.testing.assert_close(L, (1.0 + 1e-14) ** 0.5 * torch.eye(3, dtype=D64))
    with pytest.raises(ValueError, match="positive definite"):
        psd_cholesky(-torch.eye(3, dtype=D64), regulariser=1e-14, max_tries=2)
    with pytest.raises(ValueError, match="regulariser"):
        psd_cholesky(torch.eye(2, dtype=D64), regulariser=-1.0)


def test_swapping_the_mean_callable_refreshes_the_cache():
    X, Y, Xs = _data(p=1)
    gp = _make_gp(3, 1, LS[:1], SF[:1], SN[:1]).set_data(X, Y)
    m0, _ = gp.predict(Xs)
    gp.mean = lambda x: torch.full((x.shape[0], 1), 5.0, dtype=x.dtype)
    m1, _ = gp.predict(Xs)
    m_ref, _, _ = _numpy_gp(X, Y[:, 0] - 5.0, Xs, LS[0], SF[0], SN[0])
    np.testing.assert_allclose(m1[:, 0].numpy(), m_ref + 5.0, atol=1e-10)
    assert (m1 - m0).abs().max() > 1e-3


def test_predict_is_differentiable_in_inputs():
    X, Y, Xs = _data(p=2)
    gp = _make_gp(3, 2, LS, SF, SN).set_data(X, Y)
    x = Xs[:4].clone().requires_grad_()
    mean, var = gp.predict(x)
    (g,) = torch.autograd.grad(mean[:, 1].sum() + var[:, 0].sum(), x)
    h = 1e-6
    for i in range(3):
        e = torch.zeros(3, dtype=D64)
        e[i] = h
        mp, vp = gp.predict(Xs[:4] + e)
        mm, vm = gp.predict(Xs[:4] - e)
        fd = ((mp[:, 1] + vp[:, 0]) - (mm[:, 1] + vm[:, 0])) / (2 * h)
        torch.testing.assert_close(g[:, i], fd, rtol=1e-5, atol=1e-7)


def test_duplicate_inputs_tiny_noise_uses_bounded_jitter():
    X, Y, Xs = _data(n=20, p=1)
    X2 = torch.cat([X, X])  # exact duplicates: K is singular
    Y2 = torch.cat([Y, Y])
    gp = ExactGP(3, 1, noise_std=1e-9)
    gp.set_data(X2, Y2)
    assert gp.jitter_added.item() > 0
    mean, _ = gp.predict(X)
    assert (mean - Y).abs().max() < 1e-3  # interpolates (duplicates agree)


def test_dtype_conversion_refreshes_cache():
    X, Y, Xs = _data(p=2)
    gp = _make_gp(3, 2, LS, SF, SN).set_data(X, Y)
    m64, _ = gp.predict(Xs)
    gp = gp.to(torch.float32)
    m32, v32 = gp.predict(Xs.float())
    assert m32.dtype == torch.float32 and (m32.double() - m64).abs().max() < 1e-3


@pytest.mark.parametrize(
    "s1,s2", [((4, 10, 3), (4, 7, 3)), ((10, 3), (4, 7, 3)), ((2, 4, 10, 3), (2, 4, 7, 3)), ((4, 10, 3), (7, 3))]
)
def test_kernel_leading_batch_dims_inference_path_matches_autograd_path(s1, s2):
    g = torch.Generator().manual_seed(2)
    k = SEARDKernel(3, lengthscale=[0.5, 1.0, 2.0], signal_std=1.5)
    x1 = torch.randn(*s1, generator=g, dtype=D64)
    x2 = torch.randn(*s2, generator=g, dtype=D64)
    with torch.no_grad():
        fast = k(x1, x2)  # fused in-place path
    ref = k(x1, x2).detach()  # autograd path
    diff = (x1.unsqueeze(-2) - x2.unsqueeze(-3)) / torch.tensor([0.5, 1.0, 2.0], dtype=D64)
    closed = 1.5**2 * torch.exp(-0.5 * (diff**2).sum(-1))
    assert fast.shape == closed.shape
    torch.testing.assert_close(fast, closed, rtol=0, atol=1e-13)
    torch.testing.assert_close(ref, closed, rtol=0, atol=1e-13)


def test_full_covariance_and_noisy_predictive_variance():
    X, Y, Xs = _data(p=2)
    gp = _make_gp(3, 2, LS, SF, SN).set_data(X, Y)
    _, cov = gp.predict(Xs, full_cov=True)
    _, var_n = gp.predict(Xs, include_noise=True)
    assert cov.shape == (2, 25, 25)
    for j in range(2):
        ls = np.array(LS[j])

        def k(A, B):
            diff = (A.numpy()[:, None] - B.numpy()[None]) / ls
            return SF[j] ** 2 * np.exp(-0.5 * (diff**2).sum(-1))

        Kt = k(X, X) + SN[j] ** 2 * np.eye(40)
        ref = k(Xs, Xs) - k(Xs, X) @ np.linalg.solve(Kt, k(X, Xs))
        np.testing.assert_allclose(cov[j].numpy(), ref, atol=1e-10)
        np.testing.assert_allclose(var_n[:, j].numpy(), np.diag(ref) + SN[j] ** 2, atol=1e-10)


def test_add_data_block_update_matches_refactorisation():
    X, Y, Xs = _data(n=40, p=2)
    gp = _make_gp(3, 2, LS, SF, SN).set_data(X[:10], Y[:10])
    gp.add_data(X[10], Y[10])  # one point ([d], [p])
    gp.add_data(X[11:20], Y[11:20])  # a block
    gp.kernel.lengthscale = torch.tensor(LS, dtype=D64) * 1.1  # hyperparameters change in between
    gp.add_data(X[20:40], Y[20:40])
    ref = ExactGP(3, 2, noise_std=torch.tensor(SN, dtype=D64))
    ref.kernel.lengthscale = torch.tensor(LS, dtype=D64) * 1.1
    ref.kernel.signal_std = torch.tensor(SF, dtype=D64)
    ref.set_data(X, Y)
    m1, v1 = gp.predict(Xs)
    m2, v2 = ref.predict(Xs)
    torch.testing.assert_close(m1, m2, rtol=0, atol=1e-10)
    torch.testing.assert_close(v1, v2, rtol=0, atol=1e-10)
    assert gp.num_data == 40
    torch.testing.assert_close(gp.log_marginal_likelihood(), ref.log_marginal_likelihood(), rtol=0, atol=1e-8)
    # bad input leaves the model unchanged
    before = gp.predict(Xs)
    with pytest.raises(ValueError, match="Yn contains NaN or inf"):
        gp.add_data(X[:2], torch.full((2, 2), float("nan"), dtype=D64))
    with pytest.raises(ValueError, match=r"Xn must have shape \[n, 3\]"):
        gp.add_data(X[:2, :2], Y[:2])
    assert gp.num_data == 40 and torch.equal(gp.predict(Xs)[0], before[0])
    # empty model: add_data acts as set_data
    e = _make_gp(3, 2, LS, SF, SN).add_data(X, Y)
    torch.testing.assert_close(e.predict(Xs)[0], _make_gp(3, 2, LS, SF, SN).set_data(X, Y).predict(Xs)[0])


def test_add_data_duplicate_with_tiny_noise_falls_back_to_jitter():
    X, Y, Xs = _data(n=20, p=1)
    gp = ExactGP(3, 1, noise_std=1e-9).set_data(X, Y)
    assert gp.jitter_added.item() == 0
    gp.add_data(X[:5], Y[:5])  # exact duplicates: Schur complement ~ 0 -> full refactorisation
    assert gp.num_data == 25 and gp.jitter_added.item() > 0
    ref = ExactGP(3, 1, noise_std=1e-9).set_data(torch.cat([X, X[:5]]), torch.cat([Y, Y[:5]]))
    torch.testing.assert_close(gp.predict(Xs)[0], ref.predict(Xs)[0], rtol=0, atol=1e-12)


def test_predict_mean_matches_predict():
    X, Y, Xs = _data(p=2)
    gp = _make_gp(3, 2, LS, SF, SN).set_data(X, Y)
    gp.mean = lambda x: 0.5 * x[:, :2]
    torch.testing.assert_close(gp.predict_mean(Xs), gp.predict(Xs)[0], rtol=0, atol=1e-12)
    x = Xs.clone().requires_grad_()
    (g,) = torch.autograd.grad(gp.predict_mean(x).sum(), x)
    (g2,) = torch.autograd.grad(gp.predict(x)[0].sum(), x)
    torch.testing.assert_close(g, g2)
