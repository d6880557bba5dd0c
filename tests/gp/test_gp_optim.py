"""Hyperparameter fitting and the online RPROP step."""

from __future__ import annotations

import math

import gpytorch  # dev extra: oracle only
import pytest
import torch

from rehyb_torch.gp import ExactGP, RPROPState, fit_hyperparameters, rprop_step

D64 = torch.float64


def _data(n=120, seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 3, generator=g, dtype=D64) * 4 - 2
    # output 0 ignores x2; output 1 depends on x2 only
    f = torch.stack([torch.sin(2 * X[:, 0]) + 0.5 * X[:, 1], torch.cos(1.5 * X[:, 2])], -1)
    Y = f + 0.05 * torch.randn(n, 2, generator=g, dtype=D64)
    return X, Y


@pytest.mark.parametrize("method", ["lbfgs", "adam", "rprop"])
def test_fit_increases_lml_and_finds_relevance(method):
    X, Y = _data()
    gp = ExactGP(3, 2, noise_std=0.5).set_data(X, Y)
    res = fit_hyperparameters(gp, method=method, steps=60)
    assert res.best_lml > res.initial_lml + 100
    assert abs(gp.log_marginal_likelihood().sum().item() - res.best_lml) < 1e-8
    ls = gp.kernel.lengthscale.detach()
    assert ls[0, 2] > 5 * ls[0, 0]  # x2 irrelevant for output 0
    assert ls[1, 0] > 5 * ls[1, 2]  # x0 irrelevant for output 1
    assert 0.02 < gp.noise_std[0].item() < 0.12  # true noise std 0.05
    assert gp.noise_std.dtype == D64


def test_lbfgs_reaches_a_stationary_point_matching_gpytorch_optimum():
    """Our L-BFGS optimum is a stationary point of GPyTorch's own marginal likelihood."""
    X, Y = _data(n=80, seed=2)
    gp = ExactGP(3, 1, noise_std=0.3).set_data(X, Y[:, :1])
    fit_hyperparameters(gp, method="lbfgs", steps=200)
    grads = gp.lml_grad()
    assert max(g.abs().max().item() for g in grads.values()) < 1e-3
    ls = gp.kernel.lengthscale.detach()[0]
    sf = gp.kernel.signal_std.detach()[0].item()
    sn = gp.noise_std.detach()[0].item()

    class M(gpytorch.models.ExactGP):
        def __init__(self, x, t, lik):
            super().__init__(x, t, lik)
            self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=3))

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(torch.zeros_like(x[:, 0]), self.covar_module(x))

    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    model = M(X, Y[:, 0], lik).double()
    model.covar_module.base_kernel.lengthscale = ls
    model.covar_module.outputscale = sf**2
    lik.noise = sn**2
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
    with gpytorch.settings.max_cholesky_size(10**9):
        loss = mll(model(X), Y[:, 0]) * X.shape[0]
        params = [model.covar_module.base_kernel.raw_lengthscale, model.covar_module.raw_outputscale, lik.raw_noise]
        g = torch.autograd.grad(loss, params)
    assert abs(loss.item() - gp.log_marginal_likelihood().item()) < 1e-8
    assert max(t.abs().max().item() for t in g) < 1e-2


def test_fit_restores_best_and_rejects_bad_steps():
    X, Y = _data(n=60)
    gp = ExactGP(3, 2, noise_std=0.3).set_data(X, Y)
    before = gp.log_marginal_likelihood().sum().item()
    # absurd learning rate: Adam will wander; the best state must still be restored
    res = fit_hyperparameters(gp, method="adam", steps=15, lr=20.0)
    after = gp.log_marginal_likelihood().sum().item()
    assert after >= before - 1e-9
    assert abs(after - res.best_lml) < 1e-8
    assert all(torch.isfinite(p).all() for p in gp.parameters())
    with pytest.raises(ValueError, match="method must be"):
        fit_hyperparameters(gp, method="sgd")
    with pytest.raises(ValueError, match="needs data"):
        fit_hyperparameters(ExactGP(3))
    with pytest.raises(ValueError, match="lr must be"):
        fit_hyperparameters(gp, lr=-1.0)


def test_fit_with_parametric_prior_mean():
    g = torch.Generator().manual_seed(4)
    X = torch.rand(80, 2, generator=g, dtype=D64) * 2 - 1
    Y = (3.0 * X[:, :1] - 2.0 * X[:, 1:]) + 0.2 * torch.sin(4 * X[:, :1]) + 0.02 * torch.randn(80, 1, generator=g, dtype=D64)
    lin = torch.nn.Linear(2, 1).double()
    with torch.no_grad():
        lin.weight.zero_()
        lin.bias.zero_()
    gp = ExactGP(2, 1, mean=lin, noise_std=0.1).set_data(X, Y)
    fit_hyperparameters(gp, method="lbfgs", steps=100)
    w = lin.weight.detach()[0]
    assert abs(w[0].item() - 3.0) < 0.5 and abs(w[1].item() + 2.0) < 0.5


def test_rprop_step_matches_torch_optim_rprop():
    """Minimisation mode reproduces torch.optim.Rprop (same Rprop- rule) step for step."""
    g = torch.Generator().manual_seed(0)
    th = torch.randn(6, generator=g, dtype=D64)
    A = torch.diag(torch.tensor([1.0, 3.0, 0.1, 10.0, 0.5, 2.0], dtype=D64))

    def loss_fn(t):
        return 0.5 * t @ A @ t + torch.sin(3 * t).sum()

    p = torch.nn.Parameter(th.clone())
    opt = torch.optim.Rprop([p], lr=0.1, etas=(0.5, 1.2), step_sizes=(1e-6, 50))
    state = RPROPState((6,))
    t = th.clone()
    for _ in range(60):
        opt.zero_grad()
        loss_fn(p).backward()
        opt.step()
        tt = t.clone().requires_grad_()
        (gr,) = torch.autograd.grad(loss_fn(tt), tt)
        t = state.step(t, gr, maximize=False)
        torch.testing.assert_close(t, p.detach(), rtol=0, atol=1e-12)


def test_rprop_rules_and_batching():
    theta = torch.zeros(2, 3, dtype=D64)
    prev = torch.tensor([[1.0, -1.0, 0.0], [2.0, 2.0, 2.0]], dtype=D64)
    grad = torch.tensor([[1.0, 1.0, 1.0], [-3.0, 0.5, 1e-9]], dtype=D64)
    step = torch.full((2, 3), 0.1, dtype=D64)
    new, g, s = rprop_step(theta, grad, prev, step)
    torch.testing.assert_close(s, torch.tensor([[0.12, 0.05, 0.1], [0.05, 0.12, 0.12]], dtype=D64))
    torch.testing.assert_close(new, torch.tensor([[0.12, 0.0, 0.1], [0.0, 0.12, 0.12]], dtype=D64))
    assert g[0, 1] == 0 and g[1, 0] == 0
    # step bounds
    _, _, s = rprop_step(theta, grad, prev, torch.full((2, 3), 49.0, dtype=D64))
    assert s.max() == 50.0
    _, _, s = rprop_step(theta, -prev, prev, torch.full((2, 3), 1e-6, dtype=D64))
    assert s.min() == 1e-6
    with pytest.raises(ValueError, match="grad contains NaN"):
        rprop_step(theta, torch.full_like(grad, float("nan")), prev, step)
    st = RPROPState((2, 3))
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        st.step(torch.zeros(3, dtype=D64), torch.zeros(3, dtype=D64))
    sd = st.state_dict()
    assert set(sd) == {"prev_grad", "step_size"}


def test_online_rprop_on_lml_improves_likelihood():
    """One RPROP ascent step per new sample (paper 1 eq. (8)) improves the LML along a stream."""
    X, Y = _data(n=100, seed=7)
    gp = ExactGP(3, 2, noise_std=0.5)
    names = [n for n, _ in gp.named_parameters()]
    states = {n: RPROPState(p.shape) for n, p in gp.named_parameters()}
    gp.set_data(X[:10], Y[:10])
    lml_fixed = ExactGP(3, 2, noise_std=0.5).set_data(X, Y).log_marginal_likelihood().sum().item()
    for i in range(10, 100):
        gp.set_data(X[: i + 1], Y[: i + 1])
        grads = gp.lml_grad()
        with torch.no_grad():
            for n, p in gp.named_parameters():
                p.copy_(states[n].step(p.detach(), grads[n]))
    assert set(names) == set(states)
    assert gp.log_marginal_likelihood().sum().item() > lml_fixed + 50
    assert math.isfinite(gp.log_marginal_likelihood().sum().item())


def test_local_adam_matches_torch_optim_adam():
    from rehyb_torch.gp.optim import _Adam

    g = torch.Generator().manual_seed(1)
    th = torch.randn(4, 3, generator=g, dtype=D64)
    p1 = torch.nn.Parameter(th.clone())
    p2 = torch.nn.Parameter(th.clone())
    ref = torch.optim.Adam([p1], lr=0.03)
    ours = _Adam([p2], lr=0.03)
    for _ in range(25):
        for p in (p1, p2):
            p.grad = torch.cos(3 * p.detach()) + p.detach() ** 3
        ref.step()
        ours.step()
    torch.testing.assert_close(p2.detach(), p1.detach(), rtol=0, atol=1e-12)


def test_float32_fit_works():
    X, Y = _data(n=80)
    gp = ExactGP(3, 2, noise_std=0.5, dtype=torch.float32).set_data(X.float(), Y.float())
    res = fit_hyperparameters(gp, method="adam", steps=40)
    assert gp.raw_log_noise_std.dtype == torch.float32
    assert res.best_lml > res.initial_lml + 50
