"""Theorem 3 (eqs. (20)-(22)), Lemma 2, Theorem 2, eq. (14) ball sampling, the channel and the store."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rehyb_torch.loggp.leaf import LeafGP
from rehyb_torch.networked import (
    LocalStore,
    MemoryBudgetError,
    Message,
    SampleBuffer,
    SimulatedLink,
    TrackingErrorBound,
    error_dynamics_matrices,
    interval_for_period,
    lemma2_min_interval,
    sample_ball,
    theorem2_threshold,
)


def test_lyapunov_solution_closed_form_and_block_structure():
    a = b = 400.0  # lambda k_c, k_c of Sec. V
    one = TrackingErrorBound.for_joints(1, k_c=400.0, lam=1.0)
    A, P, Q = one.A, one.P, one.Q
    np.testing.assert_allclose(A.T @ P + P @ A, -Q, atol=1e-12)
    # closed form of A^T P + P A = -I for A = [[0, 1], [-a, -b]]
    p12 = 1 / (2 * a)
    p22 = (1 + 2 * p12) / (2 * b)
    p11 = b * p12 + a * p22
    np.testing.assert_allclose(P, [[p11, p12], [p12, p22]], rtol=1e-10)
    assert abs(one.pd_norm - math.hypot(p12, p22)) < 1e-12
    four = TrackingErrorBound.for_joints(4, k_c=400.0, lam=1.0)
    np.testing.assert_allclose(four.A.T @ four.P + four.P @ four.A, -np.eye(8), atol=1e-12)
    assert abs(four.pd_norm - one.pd_norm) < 1e-12  # P = P_1 (x) I
    A4, B4 = error_dynamics_matrices(4, 400.0, 1.0)
    assert A4.shape == (8, 8) and B4.shape == (8, 4) and np.max(np.linalg.eigvals(A4).real) < 0


def test_condition_21_and_factor_22():
    bd = TrackingErrorBound.for_joints(2, k_c=400.0, lam=1.0, L_f=10.0, L_mu=5.0)
    pd = bd.pd_norm
    assert bd.condition_rhs == pytest.approx(1.0 / 30.0)
    assert bd.condition_21 == (pd < 1 / 30)
    ev = np.linalg.eigvalsh(bd.P)
    expect = 2 * pd * math.sqrt(ev.max()) / ((1 - 2 * pd * 15.0) * math.sqrt(ev.min()))
    assert bd.factor == pytest.approx(expect, rel=1e-12)
    assert bd.theta(2.0) == pytest.approx(2 * expect)
    bad = TrackingErrorBound.for_joints(2, k_c=400.0, lam=1.0, L_f=1e4)
    assert not bad.condition_21 and bad.factor == math.inf
    # Remark 1: a larger gain restores (21)
    assert TrackingErrorBound.for_joints(2, k_c=4e4, lam=1.0, L_f=1e3).condition_21
    with pytest.raises(ValueError, match="k_c"):
        error_dynamics_matrices(2, -1.0)
    with pytest.raises(ValueError, match="Q"):
        TrackingErrorBound.for_joints(2, 400.0, Q=-np.eye(4))


def test_theorem3_bound_holds_for_worst_case_disturbance():
    """e' = A e + B d with ||d|| <= eta (L_f = L_mu = 0): the ultimate ||e|| stays below theta (22)."""
    k_c, lam, eta = 50.0, 2.0, 3.0
    bd = TrackingErrorBound.for_joints(2, k_c=k_c, lam=lam)
    theta = bd.theta(eta)
    rng = np.random.default_rng(0)
    A, B, P = bd.A, bd.B, bd.P
    dt, worst = 5e-4, 0.0
    import scipy.linalg

    Phi = scipy.linalg.expm(A * dt)  # exact zero-order-hold discretisation
    Gam = np.linalg.solve(A, (Phi - np.eye(4))) @ B
    for trial in range(3):
        e = rng.normal(size=4) * 0.1
        for k in range(int(12.0 / dt)):
            # adversarial disturbance: maximise dV/dt = 2 e^T P B d subject to ||d|| <= eta
            gdir = B.T @ P @ e
            d = eta * gdir / max(np.linalg.norm(gdir), 1e-300)
            e = Phi @ e + Gam @ d
            if k * dt > 8.0:
                worst = max(worst, float(np.linalg.norm(e)))
    assert worst <= theta
    assert worst > 0.05 * theta  # the bound is not vacuous by orders of magnitude


def test_lemma2_interval_and_theorem2_threshold_for_table_i():
    assert lemma2_min_interval(4000, 1500, 0.1) == pytest.approx(4000 / 1500 + 0.2)
    # Theorem 2 needs T_p = q Delta_T; T_p = 6 s
    assert interval_for_period(lemma2_min_interval(4000, 1500, 0.1), 6.0) == pytest.approx((3.0, 2))
    assert interval_for_period(lemma2_min_interval(4000, 3000, 0.1), 6.0) == pytest.approx((2.0, 3))
    assert interval_for_period(lemma2_min_interval(4000, 10000, 0.1), 6.0) == pytest.approx((0.6, 10))
    assert interval_for_period(lemma2_min_interval(4000, 10000, 1.0), 6.0) == pytest.approx((3.0, 2))
    assert interval_for_period(7.0, 6.0) == pytest.approx((12.0, 1))
    assert theorem2_threshold(4000, 600) == 1400
    with pytest.raises(ValueError, match="bandwidth"):
        lemma2_min_interval(4000, 0.0, 0.1)


def test_sample_ball_uniform():
    g = torch.Generator().manual_seed(0)
    c = torch.tensor([[1.0, 2.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    r = torch.tensor([0.5, 2.0], dtype=torch.float64)
    s = sample_ball(c, r, 20000, g)
    dist = (s - c.unsqueeze(1)).norm(dim=-1)
    assert bool((dist <= r.unsqueeze(1) + 1e-12).all())
    # uniform in volume: P(||x - c|| <= r/2) = 2^-d
    frac = (dist <= r.unsqueeze(1) / 2).double().mean(1)
    np.testing.assert_allclose(frac.numpy(), 1 / 16, atol=0.006)
    np.testing.assert_allclose(s.mean(1).numpy(), c.numpy(), atol=0.03)


def _msg(n: int) -> Message:
    leaf = LeafGP.empty(n, 1, 1)
    leaf.n = n
    leaf.ids[:n] = torch.arange(n)
    return Message("upload", {0: leaf}, SampleBuffer())


def test_simulated_link_timing_fifo_and_seeded_jitter():
    link = SimulatedLink(bandwidth=1000.0, delay=0.1)
    assert link.send(_msg(500), now=1.0) == pytest.approx(1.0 + 0.5 + 0.1)  # |D|/B + T_d, eq. (5)
    # a second transfer queues behind the first (the link is busy until t = 1.5)
    assert link.send(_msg(100), now=1.2) == pytest.approx(1.5 + 0.1 + 0.1)
    assert link.poll(1.59) == [] and len(link.in_transit()) == 2
    got = link.poll(1.6 + 1e-9)
    assert len(got) == 1 and got[0].num_samples == 500
    assert [m.num_samples for m in link.poll(10.0)] == [100] and link.poll(11.0) == []
    arr = [[SimulatedLink(1000.0, 0.1, jitter_std=0.05, seed=s).send(_msg(10), 0.0) for s in (7, 7, 8)] for _ in range(2)]
    assert arr[0][0] == arr[0][1] == arr[1][0] and arr[0][0] != arr[0][2] and arr[0][0] >= 0.11
    with pytest.raises(ValueError, match="bandwidth"):
        SimulatedLink(0.0, 0.1)
    with pytest.raises(ValueError, match="delay"):
        SimulatedLink(10.0, -1.0)


def test_local_store_hard_budget():
    from rehyb_torch.networked import Message, SampleBuffer

    st = LocalStore(10)
    buf = SampleBuffer()
    for i in range(4):
        buf.append(torch.zeros(2), torch.zeros(1), i, 0)
    st.outbox[0] = Message("upload", {}, buf, msg_id=0)  # unacknowledged upload: still in local memory
    st.reserved_by[3] = 5
    assert st.outgoing == 4 and st.reserved == 5
    st.require(1)
    with pytest.raises(MemoryBudgetError):
        st.require(2)
    assert st.used == 9
    with pytest.raises(ValueError, match="capacity"):
        LocalStore(0)


def test_algorithm1_covers_the_tube():
    """Theorem 1's core: every leaf active at a state within theta of x_ref(t), t in the window, is in A-hat."""
    import math as _m

    from rehyb_torch.networked import (
        GPHyper,
        NetworkConfig,
        NetworkedLoGGP,
        active_models,
    )

    hyp = GPHyper((1.0, 1.0), 1.0, 0.05)
    m = NetworkedLoGGP(hyp, 1, NetworkConfig(m_bar=_m.inf, n_bar=10, overlap_ratio=0.05, seed=0))
    g = torch.Generator().manual_seed(0)

    def ref(ts):
        return torch.stack([torch.cos(ts), 0.5 * torch.sin(ts)], -1)

    ts = torch.rand(400, generator=g, dtype=torch.float64) * 2 * _m.pi
    X = ref(ts) + 0.05 * torch.randn(400, 2, generator=g, dtype=torch.float64)
    for i in range(400):
        m.observe(X[i], X[i, :1], 0.0)
    assert len(m.tree.leaf_ids()) >= 40
    theta, zeta, dt, L_ref = 0.08, 0.01, 0.05, 1.0
    a_hat, xi = active_models(m.tree, ref, 1.0, 2.0, dt, 400, lambda t, x: torch.full_like(t, theta), zeta, L_ref,
                              torch.Generator().manual_seed(1))
    assert torch.allclose(xi, torch.full_like(xi, 2 * zeta + L_ref * dt / 2 + theta))
    # states in the tube: |x - x_ref(t)| <= theta for t in [1, 2]
    tt = 1.0 + torch.rand(3000, generator=g, dtype=torch.float64)
    d = torch.randn(3000, 2, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True) * theta * torch.rand(3000, 1, generator=g, dtype=torch.float64).sqrt()
    visited = m.tree.active_leaves_batch(ref(tt) + d)
    assert visited <= a_hat
    assert len(a_hat) < len(m.tree.leaf_ids())  # the window does not need the whole tree
    # the whole tree with an infinite radius
    all_, _ = active_models(m.tree, ref, 1.0, 2.0, dt, 10, lambda t, x: torch.full_like(t, math.inf), zeta, L_ref,
                            torch.Generator().manual_seed(1))
    assert all_ == set(m.tree.leaf_ids())


def test_certified_lipschitz_of_aggregated_mean_bounds_observed_slopes():
    """The certified constant of eq. (8) (ramps included) bounds difference quotients of the aggregated
    mean, also across the gating ramps; the per-leaf RKHS bound bounds each leaf's gradient (autograd)."""
    from rehyb_torch.networked import (
        GPHyper,
        NetworkConfig,
        NetworkedLoGGP,
        certified_mean_lipschitz,
        reference_box_width,
    )

    hyp = GPHyper((0.4, 0.6), 1.0, 0.1)
    m = NetworkedLoGGP(hyp, 2, NetworkConfig(m_bar=math.inf, n_bar=10, overlap_ratio=0.2, seed=0))
    g = torch.Generator().manual_seed(0)
    for _ in range(120):
        x = torch.rand(2, generator=g, dtype=torch.float64) * 2 - 1
        m.observe(x, torch.stack([torch.sin(3 * x[0]), x[1] ** 2]) + 0.1 * torch.randn(2, generator=g, dtype=torch.float64), 0.0)
    leaves = m.all_leaves()
    assert len(leaves) >= 6
    c = certified_mean_lipschitz(m.tree, leaves, hyp)
    assert c["L_mu_certified"] >= c["leaf_rkhs"] > 0 and c["ramp_term"] > 0
    # difference quotients of eq. (8), many pairs straddling split values (inside the ramps)
    worst = 0.0
    for i in range(m.tree.num_nodes):
        if m.tree.is_leaf(i):
            continue
        for _ in range(20):
            x = torch.rand(2, generator=g, dtype=torch.float64) * 2 - 1
            x[m.tree.dim[i]] = m.tree.val[i] + (torch.rand((), generator=g, dtype=torch.float64) - 0.5) * m.tree.ovl[i]
            h = 1e-5 * torch.randn(2, generator=g, dtype=torch.float64)
            d = (m.predict_full(x + h)[0] - m.predict_full(x)[0]).norm() / h.norm()
            worst = max(worst, float(d))
    assert 0 < worst <= c["L_mu_certified"]
    # per leaf: the RKHS bound dominates the gradient norm of every output
    for leaf in leaves.values():
        X = (torch.rand(50, 2, generator=g, dtype=torch.float64) * 2 - 1).requires_grad_(True)
        mu, _ = leaf.predict(X, hyp)
        a = leaf.alpha()
        K = hyp.kernel(leaf.X[: leaf.n], leaf.X[: leaf.n])
        rk = (a * (K @ a)).sum(0).sqrt() * hyp.signal_std / min(hyp.lengthscale)
        for o in range(2):
            (gr,) = torch.autograd.grad(mu[:, o].sum(), X, retain_graph=True)
            assert float(gr.norm(dim=1).max()) <= float(rk[o]) + 1e-12
    assert reference_box_width(torch.tensor([[0.0, 1.0], [2.0, 1.5]])) == 2.0
