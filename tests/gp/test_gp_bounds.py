"""Uniform error bound (paper 3 eqs. (9)-(12)): constants vs oracles, honest coverage."""

from __future__ import annotations

import math

import pytest
import torch

from rehyb_torch.gp import ExactGP, SEARDKernel, UniformErrorBound

D64 = torch.float64


def _grid(d: int, g1: int) -> torch.Tensor:
    axes = [torch.linspace(0, 1, g1, dtype=D64)] * d
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)


def _prior_draws(grid, ls, sf, R, gen):
    """Exact draws of f ~ GP(0, k) on the grid via an eigendecomposition (no jitter)."""
    K = SEARDKernel(grid.shape[1], lengthscale=ls, signal_std=sf)(grid, grid).detach()
    ev, U = torch.linalg.eigh(K)
    return (U * ev.clamp_min(0).sqrt()) @ torch.randn(grid.shape[0], R, generator=gen, dtype=D64)


@pytest.mark.parametrize("d,g1,n,ls,delta", [(1, 300, 15, 0.2, 0.05), (2, 24, 40, 0.3, 0.05)])
def test_coverage_on_dense_grid(d, g1, n, ls, delta):
    """Draw f from the GP prior, condition on noisy samples, check |f - mu| <= eta on the grid."""
    R, sf, sn = 200, 1.0, 0.1
    gen = torch.Generator().manual_seed(10 + d)
    grid = _grid(d, g1)
    F = _prior_draws(grid, ls, sf, R, gen)  # [G, R]
    idx = torch.randperm(grid.shape[0], generator=gen)[:n]
    X = grid[idx]
    Y = F[idx] + sn * torch.randn(n, R, generator=gen, dtype=D64)
    # R independent draws = R outputs sharing the true prior hyperparameters
    gp = ExactGP(d, R, kernel=SEARDKernel(d, lengthscale=ls, signal_std=sf), noise_std=sn).set_data(X, Y)
    bound = UniformErrorBound(gp, torch.zeros(d), torch.ones(d), delta=delta)
    mu, var, eta = bound.predict(grid)
    err = (F - mu).abs()
    failed = (err > eta).any(0).double().mean().item()
    assert failed <= delta  # coverage >= 1 - delta over the draws
    # the test has power: a 1-sigma band (no beta, no gamma) fails for most draws
    assert (err > var.sqrt()).any(0).double().mean().item() > 0.5
    # not absurdly loose: the bound's worst case is within ~an order of magnitude of the error
    ratio_max = (eta.max(0).values / err.max(0).values).median().item()
    ratio_min = (eta.min(0).values / err.max(0).values).median().item()
    assert ratio_max < 20.0 and ratio_min < 2.0
    print(f"d={d}: failed draws {failed:.3f}, median max(eta)/max|err| {ratio_max:.2f}, "
          f"median min(eta)/max|err| {ratio_min:.2f}, beta={bound.beta[0]:.1f}, gamma={bound.gamma[0]:.2e}")


def _bound(n=12, d=2, ls=(0.3, 0.5), sf=1.3, sn=0.1, seed=0, **kw):
    gen = torch.Generator().manual_seed(seed)
    X = torch.rand(n, d, generator=gen, dtype=D64)
    Y = torch.sin(4 * X[:, :1]) + sn * torch.randn(n, 1, generator=gen, dtype=D64)
    gp = ExactGP(d, 1, noise_std=sn)
    gp.kernel.lengthscale = torch.tensor(ls, dtype=D64)
    gp.kernel.signal_std = sf
    gp.set_data(X, Y)
    return gp, UniformErrorBound(gp, torch.zeros(d), torch.ones(d), **kw)


def test_beta_matches_eq_11_closed_form():
    gp, b = _bound(delta=0.01, tau=1e-4, lipschitz_f=2.0)
    d, r_inf, tau, delta = 2, 1.0, 1e-4, 0.01
    ref = 2 * math.log(d ** (d / 2) * r_inf**d) - 2 * math.log(delta * 2**d * tau**d)
    assert abs(b.beta.item() - ref) < 1e-10
    # eq. (12) with |L| = 1 and the Lederer modulus of continuity
    n = gp.num_data
    Kt = gp.kernel(gp.train_X, gp.train_X)[0].detach() + gp.noise_std.item() ** 2 * torch.eye(n, dtype=D64)
    inv_norm = 1 / torch.linalg.eigvalsh(Kt)[0].item()
    L_k = 1.3**2 * math.exp(-0.5) / 0.3
    alpha = torch.linalg.solve(Kt, gp.train_Y[:, 0])
    L_mu = L_k * alpha.abs().sum().item()  # Hoelder form of Lederer Thm 3.1 ...
    assert L_mu <= L_k * math.sqrt(n) * alpha.norm().item()  # ... never above the printed sqrt(N) ||alpha||_2
    omega = math.sqrt(2 * tau * L_k * (1 + n * inv_norm * 1.3**2))
    gamma = (L_mu + 2.0) * tau + math.sqrt(ref) * omega
    assert abs(b.gamma.item() - gamma) < 1e-10 * max(1.0, gamma)
    assert b.delta_beta.item() == 0.01  # L_f given: all of delta goes to beta


def test_kernel_lipschitz_constants_against_autograd_search():
    k = SEARDKernel(3, lengthscale=torch.tensor([0.3, 0.7, 1.5], dtype=D64), signal_std=1.7)
    gen = torch.Generator().manual_seed(3)
    x = (torch.rand(20000, 3, generator=gen, dtype=D64) * 2 - 1).requires_grad_()
    x0 = torch.zeros(1, 3, dtype=D64)
    (gx,) = torch.autograd.grad(k(x, x0).sum(), x)
    emp = gx.norm(dim=-1).max().item()
    Lk = k.lipschitz_constant().item()
    assert emp <= Lk * (1 + 1e-12) and emp > 0.95 * Lk  # upper bound, nearly attained
    # derivative kernel k^{d_i}(x, x0) = d^2 k / dx_i dx0_i: sqrt diag and Lipschitz bounds
    s, lip = k.derivative_kernel_bounds()
    torch.testing.assert_close(s, 1.7 / torch.tensor([0.3, 0.7, 1.5], dtype=D64))
    for i in range(3):
        xi = x.detach().clone().requires_grad_()
        kk = k(xi, x0)[:, 0]
        u = xi - x0
        ls = k.lengthscale.detach()
        kd = kk * (1 / ls[i] ** 2 - u[:, i] ** 2 / ls[i] ** 4)  # closed form of the derivative kernel
        (grad_kd,) = torch.autograd.grad(kd.sum(), xi)
        emp_i = grad_kd.norm(dim=-1).max().item()
        assert emp_i <= lip[i].item()
        # closed form checked against autograd mixed partial at one point
        xa = torch.tensor([[0.1, -0.2, 0.3]], dtype=D64, requires_grad=True)
        xb = torch.tensor([[0.05, 0.1, -0.1]], dtype=D64, requires_grad=True)
        (ga,) = torch.autograd.grad(k(xa, xb).sum(), xa, create_graph=True)
        (gab,) = torch.autograd.grad(ga[0, i], xb)
        ua = (xa - xb).detach()[0]
        ref = k(xa, xb).item() * (1 / ls[i] ** 2 - ua[i] ** 2 / ls[i] ** 4)
        assert abs(gab[0, i].item() - ref) < 1e-10


def test_posterior_lipschitz_and_modulus_hold_empirically():
    gp, b = _bound(tau=1e-3, lipschitz_f=1.0)
    gen = torch.Generator().manual_seed(5)
    x = torch.rand(4000, 2, generator=gen, dtype=D64).requires_grad_()
    mean, var = gp.predict(x)
    (gm,) = torch.autograd.grad(mean.sum(), x)
    assert gm.norm(dim=-1).max().item() <= b.L_mu.item()
    # modulus of continuity of sigma at distance tau
    c = b.constants()
    tau = c["tau"].item()
    dirs = torch.randn(4000, 2, generator=gen, dtype=D64)
    x2 = x.detach() + tau * dirs / dirs.norm(dim=-1, keepdim=True)
    s1 = var.detach().sqrt()
    s2 = gp.predict(x2)[1].sqrt()
    assert (s1 - s2).abs().max().item() <= c["omega_sigma"].item()


def test_sample_lipschitz_bound_holds_for_prior_draws():
    gen = torch.Generator().manual_seed(9)
    grid = _grid(1, 600)
    F = _prior_draws(grid, 0.2, 1.0, 300, gen)
    slopes = (F[1:] - F[:-1]).abs().max(0).values / (grid[1, 0] - grid[0, 0])
    gp = ExactGP(1, 1, noise_std=0.1)
    gp.kernel.lengthscale = 0.2
    gp.set_data(grid[:5], F[:5, :1])
    b = UniformErrorBound(gp, [0.0], [1.0], delta=0.02)  # delta_L = 0.01
    assert (slopes > b.L_f.item()).double().mean().item() <= 0.01
    assert b.delta_beta.item() == pytest.approx(0.01)


def test_automatic_tau_and_refresh_and_validation():
    gp, b = _bound(delta=0.05)
    eta = b(torch.rand(50, 2, dtype=D64))
    assert eta.shape == (50, 1) and (eta > 0).all()
    g_auto = b.gamma.item()
    # a larger fixed tau gives a larger gamma (the auto choice picks the best candidate)
    _, b2 = _bound(delta=0.05, tau=1e-2)
    assert b2.gamma.item() > g_auto
    gp3, b3 = _bound(delta=0.05, tau=1e-4)
    beta_before, lmu_before = b3.beta.item(), b3.L_mu.item()
    gp3.set_data(gp3.train_X[:6], gp3.train_Y[:6])  # constants refresh automatically
    assert b3.L_mu.item() != pytest.approx(lmu_before)
    assert b3.beta.item() == pytest.approx(beta_before)  # beta depends on delta, tau, the box only
    with pytest.raises(ValueError, match="outside the box"):
        b(torch.full((1, 2), 1.5, dtype=D64))
    with pytest.raises(ValueError, match=r"shape \[M, 2\]"):
        b(torch.zeros(3, dtype=D64))
    with pytest.raises(ValueError, match="delta must lie in"):
        UniformErrorBound(gp, [0, 0], [1, 1], delta=1.5)
    with pytest.raises(ValueError, match="lower < upper"):
        UniformErrorBound(gp, [0, 1], [1, 1])
    with pytest.raises(ValueError, match=r"shape \[2\]"):
        UniformErrorBound(gp, [0], [1])
    with pytest.raises(ValueError, match="tau must be"):
        UniformErrorBound(gp, [0, 0], [1, 1], tau=0.0)


def test_union_over_outputs_splits_delta():
    gp, b = _bound(delta=0.02, tau=1e-4, lipschitz_f=1.0)
    gp2 = ExactGP(2, 4, noise_std=0.1).set_data(gp.train_X, gp.train_Y.expand(-1, 4))
    single = UniformErrorBound(gp2, [0, 0], [1, 1], delta=0.02, tau=1e-4, lipschitz_f=1.0)
    joint = UniformErrorBound(gp2, [0, 0], [1, 1], delta=0.02, tau=1e-4, lipschitz_f=1.0, union_over_outputs=True)
    torch.testing.assert_close(joint.beta - single.beta, torch.full((4,), 2 * math.log(4), dtype=D64))


def test_box_covering_number_for_elongated_domain():
    gp, _ = _bound(tau=1e-3, lipschitz_f=1.0)
    lo, hi = torch.zeros(2), torch.tensor([1.0, 0.01])
    cube = UniformErrorBound(gp, lo, hi, delta=0.01, tau=1e-3, lipschitz_f=1.0)
    box = UniformErrorBound(gp, lo, hi, delta=0.01, tau=1e-3, lipschitz_f=1.0, covering="box")
    cells = math.ceil(math.sqrt(2) * 1.0 / 2e-3) * math.ceil(math.sqrt(2) * 0.01 / 2e-3)
    assert abs(box.beta.item() - 2 * math.log(cells / 0.01)) < 1e-10
    assert box.beta.item() < cube.beta.item()
    with pytest.raises(ValueError, match="covering must be"):
        UniformErrorBound(gp, lo, hi, covering="ball")


def test_one_choice_of_constants_in_exact_gp_loggp_and_networked_eta():
    """With one local GP, ``LoGGP.error_bound`` and ``NetworkedLoGGP.eta`` are eqs. (10)-(12) with the
    exact GP's constants (``UniformErrorBound``); only ``||(K + sigma^2 I)^{-1}||`` is replaced by its
    upper bound ``1 / sigma^2`` in the local models, which makes their bound the larger one."""
    from rehyb_torch.gp.bounds import std_modulus
    from rehyb_torch.loggp import LoGGP
    from rehyb_torch.networked import GPHyper, NetworkConfig, NetworkedLoGGP

    ls, sf, sn, n, tau, delta, Lf = (0.3, 0.5), 1.3, 0.1, 12, 1e-4, 0.01, 2.0
    gp, b = _bound(n=n, ls=ls, sf=sf, sn=sn, delta=delta, tau=tau, lipschitz_f=Lf)
    X, Y = gp.train_X, gp.train_Y
    Xq = torch.rand(20, 2, generator=torch.Generator().manual_seed(3), dtype=D64)
    sigma = gp.predict(Xq)[1].sqrt()[:, 0]
    c = b.constants()
    omega_loc = std_modulus(tau, c["L_k"], n, 1.0 / sn**2, sf**2)
    assert bool((omega_loc >= c["omega_sigma"]).all())
    sb = c["beta"].sqrt()
    ref = sb * sigma + c["L_mu"] * tau + Lf * tau + sb * omega_loc  # eqs. (10)-(12), |L| = 1
    m = LoGGP(2, 1, n_bar=50, lengthscale=torch.tensor(ls, dtype=D64), signal_std=sf, noise_std=sn)
    m.update(X, Y)
    assert m.num_leaves == 1
    eta_loggp = m.error_bound(Xq, torch.zeros(2), torch.ones(2), delta=delta, tau=tau, lipschitz_f=Lf)[:, 0]
    torch.testing.assert_close(eta_loggp, ref, rtol=1e-9, atol=0)
    net = NetworkedLoGGP(GPHyper(ls, sf, sn), 1, NetworkConfig(m_bar=math.inf, n_bar=50, delta=delta, rho_grid=(tau,), domain_width=1.0))
    for i in range(n):
        net.observe(X[i], Y[i], 0.0)
    assert len(net.tree.leaf_ids()) == 1
    eta_net = net.eta(Xq, L_f=Lf)[:, 0]
    # the networked leaf bounds the posterior mean by ||alpha||_1 L_k as well
    torch.testing.assert_close(eta_net, ref, rtol=1e-9, atol=0)
    assert bool((eta_loggp >= b(Xq)[:, 0] * (1 - 1e-12)).all())
