"""LagrangianGP posterior (paper 4): Lemma 1, Theorem 1, Theorem 2, Corollaries 1-2, Prop. 2, LML,
state_dict, input validation. Oracles: the torch.func reference path, explicit Schur complements,
numpy solves, the closed-form elastic basis matrices of eq. (27) (k = 0), RK4 energy tracking."""

from __future__ import annotations

import copy
import io
import math

import numpy as np
import pytest
import torch
from torch.func import jacrev

from rehyb_torch.control import run_episode
from rehyb_torch.lagrangian import (
    LagrangianGP,
    RK4Env,
    TwoLinkPrior,
    ZeroPrior,
    ZeroTorque,
    make_paper_dataset,
    paper_true_arm,
    state_trajectory,
)
from rehyb_torch.lagrangian.baselines import IndependentJointGP, NominalModel

DT = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _rich_data(n: int, seed: int) -> dict[str, torch.Tensor]:
    g = _gen(seed)
    q = 2 * torch.rand(n, 2, generator=g, dtype=DT) - 1
    qd = torch.randn(n, 2, generator=g, dtype=DT)
    qdd = torch.randn(n, 2, generator=g, dtype=DT)
    tau = paper_true_arm().inverse_dynamics(q, qd, qdd) + 0.1 * torch.randn(n, 2, generator=g, dtype=DT)
    return {"q": q, "qd": qd, "qdd": qdd, "tau": tau}


@pytest.fixture(scope="module")
def paper_model() -> LagrangianGP:
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    d = make_paper_dataset(_gen(0))
    m = LagrangianGP.paper_preset(TwoLinkPrior.paper_nominal())
    m.set_data(d["q"], d["qd"], d["qdd"], d["tau"])
    m.fit(steps=30)
    torch.set_default_dtype(old)
    return m


@pytest.fixture(scope="module")
def small_model() -> LagrangianGP:
    d = _rich_data(16, 1)
    m = LagrangianGP(
        2,
        TwoLinkPrior.paper_nominal(),
        chol_T=torch.tensor([[1.0, 0.3], [0.0, 0.7]], dtype=DT),
        kinetic_lengthscale=[1.3, 1.7],
        gravity_std=3.0,
        gravity_lengthscale=[1.2, 1.5],
    )
    return m.set_data(d["q"], d["qd"], d["qdd"], d["tau"])


def _pts(n: int, seed: int, scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = _gen(seed)
    return tuple(scale * torch.randn(n, 2, generator=g, dtype=DT) for _ in range(3))  # type: ignore[return-value]


@pytest.mark.parametrize("which", ["small", "paper"])
def test_analytic_eqs_26_27_40_match_torch_func(which: str, small_model, paper_model) -> None:
    m = small_model if which == "small" else paper_model
    q, qd, qdd = _pts(5, 11)
    for name, a, b in [
        ("M", m.inertia(q), m.inertia(q, "autograd")),
        ("dM", m.inertia_grad(q), m.inertia_grad(q, "autograd")),
        ("V", m.potential(q), m.potential(q, "autograd")),
        ("g", m.gravity(q), m.gravity(q, "autograd")),
        ("C", m.coriolis(q, qd), m.coriolis(q, qd, "autograd")),
        ("tau", m.predict_torque(q, qd, qdd), m.predict_torque(q, qd, qdd, "autograd")),
    ]:
        scale = float(b.abs().max().clamp_min(1.0))
        assert (a - b).abs().max() < 1e-9 * scale, name


def test_prop2_direct_torque_equals_structured_form(small_model) -> None:
    """E[tau | y, gamma_0] from the joint (19) equals M_hat qdd + C_hat qd + g_hat (eq. (42))."""
    m = small_model
    q, qd, qdd = _pts(4, 12)
    direct = m.predict_torque(q, qd, qdd, method="autograd")
    M, C, g = m.inertia(q, "autograd"), m.coriolis(q, qd, "autograd"), m.gravity(q, "autograd")
    structured = (M @ qdd[..., None] + C @ qd[..., None]).squeeze(-1) + g
    torch.testing.assert_close(direct, structured, rtol=1e-10, atol=1e-10)


def test_lemma1_kinetic_quadratic_form_and_symmetry(small_model) -> None:
    m = small_model
    q, qd, _ = _pts(6, 13)
    T = m.kinetic_energy(q, qd, "autograd")
    for s in (-2.0, 0.5, 3.0):
        torch.testing.assert_close(m.kinetic_energy(q, s * qd, "autograd"), s * s * T, rtol=1e-10, atol=1e-12)
    M = m.inertia(q, "autograd")
    torch.testing.assert_close(T, 0.5 * torch.einsum("bi,bij,bj->b", qd, M, qd), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(M, M.transpose(-1, -2), rtol=0, atol=1e-12)
    assert (m.kinetic_energy(q, torch.zeros_like(qd), "autograd").abs() < 1e-12).all()


def test_lemma1_elastic_quadratic_form_closed_form_k0() -> None:
    """U_hat(q) = 1/2 q^T H_0(q) q with the basis matrices of eq. (27), k = 0:
    N_0i = e_i [S_U o (dx_i q_i^T) - psi_i S_U o (q_i q_i^T)], psi_i = dx_i^T Lambda_U (q_i - q)."""
    d = _rich_data(6, 2)
    m = LagrangianGP(2, ZeroPrior(2), gravity=False, elastic=True, chol_U=torch.tensor([[2.0, 0.5], [0.0, 1.0]]), elastic_lengthscale=[1.1, 0.9])
    m.set_data(d["q"], d["qd"], d["qdd"], d["tau"])
    a = m.alpha.reshape(-1, 2)
    SU, lam = m.S_U.detach(), m.lam_U.detach()
    q, _, _ = _pts(4, 14)
    V = m.potential(q, "autograd").detach()
    for b in range(q.shape[0]):
        dq = m.Q - q[b]
        e = torch.exp(-(dq * dq * lam).sum(-1))
        psi = (a * lam * dq).sum(-1)
        N = e[:, None, None] * (SU * (a[:, :, None] * m.Q[:, None, :]) - psi[:, None, None] * SU * (m.Q[:, :, None] * m.Q[:, None, :]))
        H = 0.5 * (N + N.transpose(-1, -2)).sum(0)
        assert abs(float(0.5 * q[b] @ H @ q[b]) - float(V[b])) < 1e-10 * max(1.0, abs(float(V[b])))
    z = torch.zeros(2)
    assert abs(float(m.potential(z, "autograd"))) < 1e-14
    assert m.gravity(z, "autograd").abs().max() < 1e-14


def test_theorem2_equilibrium_preserved_and_needs_gamma0(paper_model) -> None:
    m = paper_model
    z = torch.zeros(2)
    scale = float(m.potential(torch.tensor([[1.0, 1.0]])).abs())
    for method in ("analytic", "autograd"):
        assert abs(float(m.potential(z, method))) < 1e-8 * scale
        assert m.gravity(z, method).abs().max() < 1e-8 * scale
    # oracle: without conditioning on gamma_0 the same data give V_hat(0) != 0
    K, r = m._joint()
    K, r = K.detach()[3:, 3:], r[3:]
    alpha_y = torch.linalg.solve(K, r)
    kV0 = m._obs_cov_V(m._hyper(), z).detach()[3:]
    assert abs(float(kV0 @ alpha_y)) > 1e-2


def test_corollary1_lagrangian_stationary_at_origin(paper_model) -> None:
    m = paper_model
    L = lambda x: m._T_hat_single(x[:2], x[2:]) - m._V_hat_single(x[:2])  # noqa: E731
    x0 = torch.zeros(4)
    assert abs(float(L(x0))) < 1e-8
    assert jacrev(L)(x0).abs().max() < 1e-7


def test_coriolis_skew_symmetry(paper_model) -> None:
    m = paper_model
    q, qd, _ = _pts(5, 15)
    dM = m.inertia_grad(q)
    Mdot = torch.einsum("bcxy,bc->bxy", dM, qd)
    A = Mdot - 2 * m.coriolis(q, qd)
    torch.testing.assert_close(A, -A.transpose(-1, -2), rtol=0, atol=1e-10)


@pytest.mark.parametrize("which", ["small", "paper"])
def test_passivity_identity_and_energy_conservation(which: str, small_model, paper_model) -> None:
    """Corollary 2: dE_hat/dt = qd^T u along eq. (43) (any invertible M_hat); an unforced RK4 run of
    the PD (rich-data) model conserves E_hat (eq. (44)) to 1e-6 relative."""
    m = small_model if which == "small" else paper_model
    g = _gen(16)
    q = 0.3 * torch.randn(4, 2, generator=g)
    qd = torch.randn(4, 2, generator=g)
    u = torch.randn(4, 2, generator=g)
    qdd = m.forward_dynamics(q, qd, u)
    qv, qdv = q.clone().requires_grad_(True), qd.clone().requires_grad_(True)
    E = m.energy(qv, qdv).sum()
    gq, gqd = torch.autograd.grad(E, (qv, qdv))
    Edot = (gq * qd).sum(-1) + (gqd * qdd).sum(-1)
    torch.testing.assert_close(Edot, (qd * u).sum(-1), rtol=1e-9, atol=1e-9)
    if which == "paper":
        return

    def accel(qq: torch.Tensor, vv: torch.Tensor, uu: torch.Tensor) -> torch.Tensor:
        return m.forward_dynamics(qq[None], vv[None], uu[None])[0]

    x0 = torch.tensor([0.5, 0.5, 0.0, 0.0])
    res = run_episode(RK4Env(accel, x0, 5e-3, 1.5), ZeroTorque(2, x0.dtype), seed=None, keep_trace=True)
    assert res.truncated and not res.terminated and res.length == 300
    _, X = state_trajectory(res, 5e-3)
    E = m.energy(X[:, :2], X[:, 2:])
    drift = float((E - E[0]).abs().max() / E[0].abs())
    assert drift < 1e-6, drift
    assert torch.linalg.eigvalsh(m.inertia(X[:, :2]))[:, 0].min() > 0  # stayed inside Xi (Cor. 2)
    assert float(X[:, :2].abs().max()) > 0.3  # it actually moved


def test_lml_equals_conditional_gaussian_and_fit_improves(paper_model) -> None:
    m = paper_model
    K, r = m._joint()
    K = K.detach()
    K0, Ky0, Ky = K[:3, :3], K[3:, :3], K[3:, 3:]
    KD = Ky - Ky0 @ torch.linalg.solve(K0, Ky0.T)
    dist = torch.distributions.MultivariateNormal(torch.zeros(KD.shape[0]), covariance_matrix=KD)
    torch.testing.assert_close(m.log_marginal_likelihood().detach(), dist.log_prob(r[3:]), rtol=1e-6, atol=1e-6)  # jitter
    # fixed/learned split of Sec. VI-A
    torch.testing.assert_close(m.log_ls_T.detach().exp(), torch.full((2,), 100.0))
    torch.testing.assert_close(m.log_ls_G.detach().exp(), torch.tensor([1.6, 2.7]))
    fresh = copy.deepcopy(m)  # same data and cached Gram basis, preset initial hyperparameters
    init = LagrangianGP.paper_preset(TwoLinkPrior.paper_nominal())
    with torch.no_grad():
        fresh.raw_chol_T.copy_(init.raw_chol_T)
        fresh.log_sigma_G.copy_(init.log_sigma_G)
    fresh.refresh()
    assert float(m.log_marginal_likelihood()) > float(fresh.log_marginal_likelihood()) + 10.0


def test_posterior_and_covariance_match_numpy_solve(small_model) -> None:
    m = small_model
    q, qd, qdd = _pts(1, 17)
    K, r = m._joint()
    K, r = K.detach().numpy(), r.numpy()
    h = m._hyper()
    tau, cov = m.predict_torque(q, qd, qdd, method="autograd", return_cov=True)
    for b in range(1):
        z, w = torch.cat([q[b], qd[b]]), torch.cat([qd[b], qdd[b]])
        ks = m._obs_cov_tau(h, z, w).detach().numpy()  # [N, M]
        m0 = m.prior.inverse_dynamics(q[b], qd[b], qdd[b]).numpy()
        ref = m0 + ks @ np.linalg.solve(K, r)
        np.testing.assert_allclose(tau[b].detach().numpy(), ref, rtol=1e-6, atol=1e-6)  # jitter
        from rehyb_torch.lagrangian import torque_kernel
        from rehyb_torch.lagrangian.kernels import k_L

        kxx = torque_kernel(lambda a, c: k_L(h, a, c), z, w, z, w).detach().numpy()
        ref_cov = kxx - ks @ np.linalg.solve(K, ks.T)
        np.testing.assert_allclose(cov[b].detach().numpy(), ref_cov, rtol=1e-6, atol=1e-8)
        assert np.linalg.eigvalsh(ref_cov).min() > -1e-8


def test_bad_input_raises_and_model_unchanged(small_model) -> None:
    m = small_model
    alpha = m.alpha.clone()
    d = _rich_data(4, 3)
    bad = d["tau"].clone()
    bad[1, 0] = float("nan")
    with pytest.raises(ValueError, match="tau"):
        m.set_data(d["q"], d["qd"], d["qdd"], bad)
    with pytest.raises(ValueError, match="qd"):
        m.set_data(d["q"], d["qd"][:3], d["qdd"], d["tau"])
    with pytest.raises(ValueError, match=r"q must have shape \[\.\.\., 2\]"):
        m.predict_torque(torch.zeros(3), torch.zeros(3), torch.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        m.inertia(torch.tensor([float("inf"), 0.0]))
    with pytest.raises(ValueError, match="learn"):
        m.fit(learn=["bogus"])
    with pytest.raises(ValueError, match="gravity_lengthscale"):
        LagrangianGP(2, gravity_lengthscale=[1.0, -2.0])
    with pytest.raises(ValueError, match="chol_T"):
        LagrangianGP(2, chol_T=torch.tensor([[1.0, -0.5], [0.0, 1.0]]))
    assert torch.equal(m.alpha, alpha) and m.num_data == 16


def test_fit_failure_restores_hyperparameters(small_model) -> None:
    m = small_model
    before = {k: v.clone() for k, v in m.state_dict().items()}
    orig = m.log_marginal_likelihood
    m.log_marginal_likelihood = lambda: torch.tensor(float("nan"))  # type: ignore[method-assign]
    try:
        with pytest.raises(ValueError, match="restored"):
            m.fit(steps=3)
    finally:
        m.log_marginal_likelihood = orig  # type: ignore[method-assign]
    for k, v in m.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_state_dict_roundtrip_weights_only(paper_model) -> None:
    buf = io.BytesIO()
    torch.save(paper_model.state_dict(), buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)
    fresh = LagrangianGP.paper_preset(TwoLinkPrior())  # different prior parameters until loaded
    fresh.load_state_dict(sd)
    q, qd, qdd = _pts(6, 18)
    torch.testing.assert_close(fresh.predict_torque(q, qd, qdd), paper_model.predict_torque(q, qd, qdd), rtol=0, atol=0)
    torch.testing.assert_close(fresh.potential(q), paper_model.potential(q), rtol=0, atol=0)


def test_theorem1_bound_is_a_lower_bound_and_certifies(paper_model) -> None:
    m = paper_model
    ax = torch.linspace(-math.pi / 2, math.pi / 2, 15)
    G = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    lb = m.pd_lower_bound(G)
    lmin = torch.linalg.eigvalsh(m.inertia(G))[:, 0]
    assert (lb <= lmin + 1e-10).all()
    # a weakly corrected model (tiny signal variance) is certified PD everywhere on the grid
    w = copy.deepcopy(m)  # same data (cached Gram basis), tiny kinetic signal variance
    with torch.no_grad():
        w.raw_chol_T.copy_(torch.triu(torch.full((2, 2), math.log(1e-4))))
    w.refresh()
    assert (w.pd_lower_bound(G) > 0).all()
    p = w.pd_violation_probability(G[:20], n_samples=20, generator=_gen(5))
    assert (p == 0).all()
    p1 = m.pd_violation_probability(G[:20], n_samples=20, generator=_gen(5))
    p2 = m.pd_violation_probability(G[:20], n_samples=20, generator=_gen(5))
    assert torch.equal(p1, p2) and ((p1 >= 0) & (p1 <= 1)).all()
    # where the certificate fails somewhere, the probability estimate is positive there
    assert bool((p1[m.pd_lower_bound(G[:20]) <= 0] > 0).any()) or bool((m.pd_lower_bound(G[:20]) > 0).all())


def test_min_eig_on_grid_matches_brute_force(paper_model) -> None:
    val, arg = paper_model.min_eig_on_grid([-1.5, -1.5], [1.5, 1.5], n=21)
    ax = torch.linspace(-1.5, 1.5, 21)
    G = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    ev = torch.linalg.eigvalsh(paper_true_arm().inertia(G))  # sanity of the grid helper's oracle
    assert ev.min() > 0
    brute = torch.linalg.eigvalsh(paper_model.inertia(G))[:, 0]
    assert abs(val - float(brute.min())) < 1e-12
    assert torch.allclose(arg, G[int(brute.argmin())])


def test_lgp_beats_nominal_out_of_box_and_independent_gp_extrapolation(paper_model) -> None:
    """Held-out torque RMSE on a trajectory leaving the training box [-1, 1]^2 (Sec. VI)."""
    t = torch.linspace(0, 2 * math.pi, 200)
    a = math.pi / 2
    q = torch.stack([a * torch.sin(t), a * torch.sin(t)], -1)
    qd = torch.stack([a * torch.cos(t), a * torch.cos(t)], -1)
    qdd = -q
    tau = paper_true_arm().inverse_dynamics(q, qd, qdd)
    rmse = lambda p: float(((p - tau) ** 2).mean().sqrt())  # noqa: E731
    r_lgp = rmse(paper_model.predict_torque(q, qd, qdd))
    r_nom = rmse(NominalModel(TwoLinkPrior.paper_nominal()).predict_torque(q, qd, qdd))
    assert r_lgp < 0.5 * r_nom, (r_lgp, r_nom)
    d = make_paper_dataset(_gen(0))
    ind = IndependentJointGP(TwoLinkPrior.paper_nominal()).set_data(d["q"], d["qd"], d["qdd"], d["tau"], fit_steps=15)
    r_ind = rmse(ind.predict_torque(q, qd, qdd))
    assert r_lgp < r_ind, (r_lgp, r_ind)


def test_float32_model_runs_and_agrees() -> None:
    d = _rich_data(4, 4)
    out = []
    for dt in (torch.float32, torch.float64):
        m = LagrangianGP(2, ZeroPrior(2), kinetic_lengthscale=1.5, gravity_lengthscale=1.5, gravity_std=3.0, jitter=1e-6, dtype=dt)
        m.set_data(*(d[k].to(dt) for k in ("q", "qd", "qdd", "tau")))
        q = torch.tensor([[0.2, -0.3]], dtype=dt)
        tau = m.predict_torque(q, q, q)
        assert tau.dtype == dt
        out.append(tau.double())
    torch.testing.assert_close(out[0], out[1], rtol=2e-3, atol=2e-3)


def test_float32_two_link_prior_moves_every_term() -> None:
    """``.to(float32)`` of an L-GP on the two-link prior: inertia, its q-derivative, Coriolis
    (both methods) and gravity come out in float32 and agree with the float64 model."""
    d = _rich_data(4, 4)
    m64 = LagrangianGP(2, TwoLinkPrior.paper_nominal(), kinetic_lengthscale=1.5, gravity_lengthscale=1.5, jitter=1e-6)
    m64.set_data(d["q"], d["qd"], d["qdd"], d["tau"])
    m32 = copy.deepcopy(m64).to(torch.float32)
    q, qd, _ = _pts(3, 23)
    for name, f64, f32 in (
        ("inertia", m64.inertia(q), m32.inertia(q.float())),
        ("inertia_grad", m64.inertia_grad(q), m32.inertia_grad(q.float())),
        ("prior.inertia_grad", m64.prior.inertia_grad(q), m32.prior.inertia_grad(q.float())),
        ("coriolis", m64.coriolis(q, qd), m32.coriolis(q.float(), qd.float())),
        ("coriolis autograd", m64.coriolis(q, qd, method="autograd").detach(), m32.coriolis(q.float(), qd.float(), method="autograd").detach()),
        ("gravity", m64.gravity(q), m32.gravity(q.float())),
        ("prior.gravity", m64.prior.gravity(q), m32.prior.gravity(q.float())),
    ):
        assert f32.dtype == torch.float32, name
        torch.testing.assert_close(f32.double(), f64, rtol=1e-3, atol=1e-4, msg=name)


def test_delan_baseline_structure() -> None:
    """DeLaN-style baseline: untrained = nominal (+ eps qdd), M PD, V(0) = 0 = grad V(0), fit lowers the loss."""
    from rehyb_torch.lagrangian.baselines import DeLaNBaseline

    prior = TwoLinkPrior.paper_nominal()
    m = DeLaNBaseline(prior, hidden=4, eps=1e-3, generator=_gen(7))
    q, qd, qdd = _pts(3, 19)
    with torch.no_grad():
        torch.testing.assert_close(m.predict_torque(q, qd, qdd), prior.inverse_dynamics(q, qd, qdd) + 1e-3 * qdd, rtol=1e-9, atol=1e-9)
    d = _rich_data(3, 5)
    hist = m.fit(d["q"], d["qd"], d["qdd"], d["tau"], steps=2, lr=1e-2)
    assert hist[-1] < hist[0]
    assert torch.linalg.eigvalsh(m.inertia(3 * q))[:, 0].min() > 0
    z = torch.zeros(2, requires_grad=True)
    V0 = m.potential(z[None])[0]
    (g0,) = torch.autograd.grad(V0, z)
    assert abs(float(V0)) < 1e-12 and g0.abs().max() < 1e-12
    with pytest.raises(ValueError, match="qd"):
        m.fit(d["q"], d["qd"][:2], d["qdd"], d["tau"], steps=1)
