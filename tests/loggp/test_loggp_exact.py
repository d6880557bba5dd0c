"""LoG-GP vs independent oracles: closed-form numpy GP, rehyb_torch.gp.ExactGP, GPyTorch,
fresh Cholesky factorisations and finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rehyb_torch.loggp import HyperAdaptation, LoGGP

D, P = 3, 2
LS = np.array([[0.5, 0.7, 0.9], [0.4, 0.6, 1.1]])
SF = np.array([1.2, 0.8])
SN = np.array([0.1, 0.05])


def _data(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, D))
    Y = np.stack([np.sin(3 * X[:, 0]) + X[:, 1], np.cos(2 * X[:, 2])], 1) + 0.05 * rng.standard_normal((n, 2))
    return X, Y


def _k(A: np.ndarray, B: np.ndarray, ls: np.ndarray, sf: float) -> np.ndarray:
    return sf**2 * np.exp(-0.5 * (((A[:, None, :] - B[None]) / ls) ** 2).sum(-1))


def _np_gp(X: np.ndarray, Y: np.ndarray, Xq: np.ndarray, ls: np.ndarray, sf: float, sn: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form eqs. (4)-(5) with numpy.linalg.solve (no Cholesky)."""
    K = _k(X, X, ls, sf) + sn**2 * np.eye(len(X))
    ks = _k(Xq, X, ls, sf)
    mu = ks @ np.linalg.solve(K, Y)
    var = sf**2 - np.einsum("ij,ji->i", ks, np.linalg.solve(K, ks.T))
    return mu, var


def _model(n_bar: int, **kw: object) -> LoGGP:
    return LoGGP(D, P, n_bar=n_bar, lengthscale=torch.tensor(LS), signal_std=torch.tensor(SF), noise_std=torch.tensor(SN), **kw)


@pytest.mark.parametrize("aggregation", ["moe", "gpoe"])
def test_single_leaf_equals_exact_gp(aggregation: str) -> None:
    """N_bar >= N: one leaf, predictions equal the exact GP to 1e-8 (numpy, ExactGP, GPyTorch)."""
    X, Y = _data(120)
    Xq = np.random.default_rng(5).uniform(-1.3, 1.3, (40, D))
    m = _model(150, aggregation=aggregation)
    for i in range(0, 120, 7):  # mixed single and batched updates
        m.update(torch.tensor(X[i : i + 7]), torch.tensor(Y[i : i + 7]))
    assert m.num_leaves == 1 and m.num_samples == 120
    mean, var = m.predict(torch.tensor(Xq))
    for i in range(P):
        mu, v = _np_gp(X, Y[:, i], Xq, LS[i], SF[i], SN[i])
        np.testing.assert_allclose(mean[:, i].numpy(), mu, atol=1e-8, rtol=0)
        np.testing.assert_allclose(var[:, i].numpy(), v, atol=1e-8, rtol=0)
    from rehyb_torch.gp import ExactGP

    gp = ExactGP(D, P, noise_std=torch.tensor(SN))
    gp.kernel.set_hyperparameters(torch.tensor(LS), torch.tensor(SF))
    gp.set_data(torch.tensor(X), torch.tensor(Y))
    gm, gv = gp.predict(torch.tensor(Xq))
    assert torch.allclose(mean, gm, atol=1e-8, rtol=0) and torch.allclose(var, gv, atol=1e-8, rtol=0)
    # single-point path equals the batched path
    for r in (0, 17, 39):
        m1, v1 = m.predict(torch.tensor(Xq[r]))
        assert torch.allclose(m1, mean[r], atol=1e-12, rtol=0) and torch.allclose(v1, var[r], atol=1e-12, rtol=0)


def test_single_leaf_equals_gpytorch() -> None:
    import gpytorch  # dev extra: oracle only
    X, Y = _data(80, seed=3)
    Xq = np.random.default_rng(6).uniform(-1, 1, (25, D))
    m = LoGGP(D, 1, n_bar=100, lengthscale=torch.tensor(LS[0]), signal_std=SF[0], noise_std=SN[0])
    m.update(torch.tensor(X), torch.tensor(Y[:, :1]))
    mean, var = m.predict(torch.tensor(Xq))

    class Model(gpytorch.models.ExactGP):
        def __init__(self, x: torch.Tensor, y: torch.Tensor, lik: object) -> None:
            super().__init__(x, y, lik)
            self.mean_module = gpytorch.means.ZeroMean()
            self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=D))

        def forward(self, x: torch.Tensor) -> object:
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    lik = gpytorch.likelihoods.GaussianLikelihood()
    gm = Model(torch.tensor(X), torch.tensor(Y[:, 0]), lik).double()
    gm.covar_module.base_kernel.lengthscale = torch.tensor(LS[0])
    gm.covar_module.outputscale = torch.tensor(SF[0] ** 2)  # a variance in GPyTorch
    lik.noise = torch.tensor(SN[0] ** 2)
    gm.eval()
    lik.eval()
    with torch.no_grad(), gpytorch.settings.fast_computations(False, False, False), gpytorch.settings.max_cholesky_size(10**9):
        f = gm(torch.tensor(Xq))
        assert torch.allclose(mean[:, 0], f.mean, atol=1e-8, rtol=0)
        assert torch.allclose(var[:, 0], f.variance, atol=1e-8, rtol=0)


def test_rank_one_growth_equals_fresh_cholesky() -> None:
    """After every rank-one extension the stored factor equals numpy's Cholesky of K + sn^2 I."""
    X, Y = _data(90, seed=1)
    m = _model(100)
    for n in range(1, 91):
        m.update(torch.tensor(X[n - 1]), torch.tensor(Y[n - 1]))
        if n in (1, 2, 10, 47, 90):
            for i in range(P):
                K = _k(X[:n], X[:n], LS[i], SF[i]) + SN[i] ** 2 * np.eye(n)
                Lf = np.linalg.cholesky(K)
                Lm = np.tril(m.L[0, i, :n, :n].numpy())
                assert np.abs(Lm - Lf).max() < 1e-10
                z = np.linalg.solve(Lf, Y[:n, i])
                assert np.abs(m.z[0, i, :n].numpy() - z).max() < 1e-10


def _np_lml(X: np.ndarray, y: np.ndarray, theta: np.ndarray) -> float:
    d = X.shape[1]
    ls, sf, sn = np.exp(theta[:d]), math.exp(theta[d]), math.exp(theta[d + 1])
    K = _k(X, X, ls, sf) + sn**2 * np.eye(len(X))
    sign, logdet = np.linalg.slogdet(K)
    return float(-0.5 * y @ np.linalg.solve(K, y) - 0.5 * logdet - 0.5 * len(X) * math.log(2 * math.pi))


def test_lml_gradient_matches_finite_differences_and_exact_gp() -> None:
    """Eq. (7) gradient w.r.t. log hyperparameters vs central differences of eq. (3)."""
    X, Y = _data(40, seed=2)
    m = _model(50)
    m.update(torch.tensor(X), torch.tensor(Y))
    for i in range(P):
        g = m._lml_grad(0, i)
        theta = np.concatenate([np.log(LS[i]), [math.log(SF[i]), math.log(SN[i])]])
        fd = np.zeros_like(theta)
        for j in range(len(theta)):
            e = np.zeros_like(theta)
            e[j] = 1e-5
            fd[j] = (_np_lml(X, Y[:, i], theta + e) - _np_lml(X, Y[:, i], theta - e)) / 2e-5
        np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5, atol=1e-6)
    from rehyb_torch.gp import ExactGP

    gp = ExactGP(D, P, noise_std=torch.tensor(SN))
    gp.kernel.set_hyperparameters(torch.tensor(LS), torch.tensor(SF))
    gp.set_data(torch.tensor(X), torch.tensor(Y))
    gr = gp.lml_grad()
    for i in range(P):
        g = m._lml_grad(0, i)
        g = np.asarray(g)
        np.testing.assert_allclose(g[:D], gr["kernel.raw_log_lengthscale"][i].numpy(), rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(g[D], gr["kernel.raw_log_signal_std"][i].item(), rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(g[D + 1], gr["raw_log_noise_std"][i].item(), rtol=1e-8, atol=1e-9)


def test_rprop_step_follows_irprop_rule_and_refactorises() -> None:
    """One update with hyper_update='rprop': theta moves by +-step0 in the sign of eq. (7), the
    factor equals a fresh Cholesky at the new hyperparameters, and repeated steps raise the LML."""
    X, Y = _data(60, seed=4)
    m = _model(100, hyper_update="rprop", adaptation=HyperAdaptation(init_step=0.05))
    m.hyper_update = None
    m.update(torch.tensor(X[:59]), torch.tensor(Y[:59]))
    m.hyper_update = "rprop"
    m.update(torch.tensor(X[59]), torch.tensor(Y[59]))  # rank-one add, then one RPROP step
    m2 = _model(100)
    m2.update(torch.tensor(X), torch.tensor(Y))
    for i in range(P):
        g = np.asarray(m2._lml_grad(0, i))
        theta0 = np.concatenate([np.log(LS[i]), [math.log(SF[i]), math.log(SN[i])]])
        theta1 = np.concatenate([m.log_ls[0, i].numpy(), [m.log_sf[0, i].item(), m.log_sn[0, i].item()]])
        np.testing.assert_allclose(theta1 - theta0, 0.05 * np.sign(g), atol=1e-12)
        ls1, sf1, sn1 = np.exp(theta1[:D]), math.exp(theta1[D]), math.exp(theta1[D + 1])
        Lf = np.linalg.cholesky(_k(X, X, ls1, sf1) + sn1**2 * np.eye(60))
        assert np.abs(np.tril(m.L[0, i, :60, :60].numpy()) - Lf).max() < 1e-10
        assert _np_lml(X, Y[:, i], theta1) > _np_lml(X, Y[:, i], theta0)
    # many steps (re-adding the last sample repeatedly is not needed: step on the leaf directly)
    lml0 = [_np_lml(X, Y[:, i], np.concatenate([m.log_ls[0, i].numpy(), [m.log_sf[0, i].item(), m.log_sn[0, i].item()]])) for i in range(P)]
    for _ in range(30):
        m._hyper_step(0)
    for i in range(P):
        th = np.concatenate([m.log_ls[0, i].numpy(), [m.log_sf[0, i].item(), m.log_sn[0, i].item()]])
        assert _np_lml(X, Y[:, i], th) > lml0[i]


def test_sgd_step_is_steepest_ascent() -> None:
    X, Y = _data(30, seed=8)
    m = _model(100, hyper_update=None, adaptation=HyperAdaptation(lr=1e-3))
    m.update(torch.tensor(X), torch.tensor(Y))
    g = [np.asarray(m._lml_grad(0, i)) for i in range(P)]
    m.hyper_update = "sgd"
    m._hyper_step(0)
    for i in range(P):
        theta0 = np.concatenate([np.log(LS[i]), [math.log(SF[i]), math.log(SN[i])]])
        theta1 = np.concatenate([m.log_ls[0, i].numpy(), [m.log_sf[0, i].item(), m.log_sn[0, i].item()]])
        np.testing.assert_allclose(theta1 - theta0, 1e-3 * g[i], atol=1e-12)


def test_cached_kernel_matrix_path_equals_recomputation() -> None:
    """The hyperparameter step reuses the previous step's K_f extended by the rank-one row; the
    result equals recomputing K_f from scratch at every step."""
    X, Y = _data(80, seed=9)
    a = _model(100, hyper_update="rprop")
    b = _model(100, hyper_update="rprop")
    for j in range(80):
        a.update(torch.tensor(X[j]), torch.tensor(Y[j]))
        b._kf[0] = -1  # invalidate: b recomputes K_f every time
        b.update(torch.tensor(X[j]), torch.tensor(Y[j]))
    assert a._kf == [0, 80]
    for k in ("log_ls", "log_sf", "log_sn", "L", "z", "rp_step"):
        assert torch.allclose(getattr(a, k), getattr(b, k), atol=1e-10, rtol=0), k


def test_hyper_step_is_the_floor_rprop_step() -> None:
    """``LoGGP._hyper_step`` (in-place numpy RPROP of eq. (8)) equals ``rehyb_torch.gp.rprop_step``
    on the same gradient, followed by the model's hyperparameter box."""
    from rehyb_torch.gp import rprop_step

    X, Y = _data(30, seed=4)
    m = LoGGP(D, P, n_bar=60, lengthscale=torch.tensor(LS), signal_std=torch.tensor(SF), noise_std=torch.tensor(SN),
              hyper_update="rprop", backend="numpy")
    m.update(torch.tensor(X), torch.tensor(Y))  # one leaf, 30 RPROP steps already taken
    a, s = m._a, 0
    theta = np.concatenate([a["log_ls"][s], a["log_sf"][s][:, None], a["log_sn"][s][:, None]], 1).copy()
    prev, step = a["rp_prev"][s].copy(), a["rp_step"][s].copy()
    G = np.stack([m._lml_grad(s, i) for i in range(P)])
    assert m._hyper_step(s)
    new, g_eff, new_step = rprop_step(torch.tensor(theta), torch.tensor(G), torch.tensor(prev), torch.tensor(step),
                                      step_min=m.adaptation.step_bounds[0], step_max=m.adaptation.step_bounds[1])
    new = torch.minimum(torch.maximum(new, m.theta_lo), m.theta_hi).numpy()
    got = np.concatenate([a["log_ls"][s], a["log_sf"][s][:, None], a["log_sn"][s][:, None]], 1)
    np.testing.assert_allclose(got, new, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a["rp_step"][s], new_step.numpy(), rtol=1e-14)
    np.testing.assert_allclose(a["rp_prev"][s], g_eff.numpy(), rtol=1e-8, atol=1e-10)
    assert (np.sign(prev * G) < 0).any() or (np.sign(prev * G) > 0).any()  # the step rule was exercised
