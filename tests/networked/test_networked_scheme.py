"""Closed-loop invariants of the networked LoG-GP (paper 3 Algorithms 1-3, Lemma 2, Theorems 1-2).

Plant: the planar two-link arm MJCF of the envs area (fast in MuJoCo), joint-space ellipse with
period 3 s, control law (19) with k_c = 400, lambda = 1, data at 100 Hz with noise 0.05.
"""

from __future__ import annotations

import io
import math
import os

import numpy as np
import pytest
import torch

from rehyb_torch.networked import GPHyper, NetworkConfig, NetworkedLoGGP, SimulatedLink, TrackingErrorBound
from rehyb_torch.networked.experiment import (
    MujocoPlant,
    estimate_lipschitz_f,
    make_model,
    reference_lipschitz,
    run_closed_loop,
)

XML = os.path.join(os.path.dirname(__file__), "..", "..", "envs", "assets", "two_link_arm.xml")
PERIOD = 3.0
LS = (1.0, 1.0, 3.0, 3.0)


class JointEllipse:
    """q_ref = c + a * sin(w t + phi) per joint (closed curve in joint space), exact derivatives."""

    def __init__(self) -> None:
        self.c = np.array([0.4, 0.9])
        self.a = np.array([0.25, 0.2])
        self.phi = np.array([0.0, math.pi / 2])
        self.w = 2 * math.pi / PERIOD

    def __call__(self, t: float):
        s, c = np.sin(self.w * t + self.phi), np.cos(self.w * t + self.phi)
        return self.c + self.a * s, self.a * self.w * c, -self.a * self.w**2 * s

    def sample(self, times):
        out = [self(float(t)) for t in np.asarray(times).ravel()]
        return tuple(np.stack([o[i] for o in out]) for i in range(3))


REF = JointEllipse()


def _plant() -> MujocoPlant:
    q0, qd0, _ = REF(0.0)
    return MujocoPlant(XML, q0, qd0)


@pytest.fixture(scope="module")
def consts():
    L_f = estimate_lipschitz_f(_plant(), REF, 0.0, PERIOD, n_points=10)
    return L_f, reference_lipschitz(REF, 0.0, PERIOD)


class CountingLink(SimulatedLink):
    """A user-supplied Transport (here: a SimulatedLink that logs), plugged in without touching the learner."""

    def __init__(self, *a, **k) -> None:
        super().__init__(*a, **k)
        self.log: list[tuple[float, float, int]] = []

    def send(self, msg, now):
        arr = super().send(msg, now)
        self.log.append((now, arr, msg.num_samples))
        return arr


def test_memory_budget_and_no_sample_lost_or_duplicated(consts):
    L_f, L_ref = consts
    cfg = NetworkConfig(m_bar=600, bandwidth=2000, delay=0.05, n_bar=25, period=PERIOD, n_s=200, m_growth=100, seed=1)
    up, down = CountingLink(2000, 0.05), CountingLink(2000, 0.05)
    from rehyb_torch.networked import GPHyper, NetworkedLoGGP

    def xref(ts):
        q, qd, _ = REF.sample(ts.numpy())
        return torch.as_tensor(np.concatenate([q, qd], 1))

    model = NetworkedLoGGP(GPHyper(LS, 1.0, 0.05), 2, cfg, reference=xref, bound=None, theta_const=0.03,
                           L_ref=L_ref, links=(up, down))
    res = run_closed_loop("t", _plant(), REF, model, horizon=6.0, check_invariants=True)  # asserts every 1 ms step
    s = res.summary
    assert s["lost_samples"] == 0 and s["duplicated_samples"] == 0
    assert s["max_local_samples"] <= 600
    # the scheme really moved data both ways, and the cloud holds data at the end
    assert model.stats.uploaded_samples > 300 and model.stats.downloaded_samples > 100
    assert model.remote.num_samples > 0 and model.n_samples > 500
    # every transfer obeys eq. (5): delivery >= |D| / B + T_d after sending
    for now, arr, n in up.log + down.log:
        assert arr - now >= n / 2000 + 0.05 - 1e-12
    assert s["late_downloads"] == 0  # Lemma 2 interval => downloads arrive before their interval


def test_theorem1_agreement_and_negative_control(consts):
    L_f, L_ref = consts
    bound = TrackingErrorBound.for_joints(2, 400.0, 1.0, L_f=L_f)
    cfg = NetworkConfig(m_bar=1500, bandwidth=5000, delay=0.05, n_bar=25, period=PERIOD, n_s=200, m_growth=100, seed=2)
    model = make_model(2, cfg, REF, LS, bound, L_ref)
    res = run_closed_loop("agree", _plant(), REF, model, horizon=6.0, check_agreement_every=10)
    s = res.summary
    assert model.stats.uploaded_samples > 0  # leaves were really out of local memory
    assert s["agree_numeric"] >= 0.99 and s["agree_fraction"] >= 0.99
    assert all(d["condition_21"] for d in model.stats.theorem3)
    # negative control: one zero-radius ball per 0.3 s misses leaves visited in between
    cfg0 = NetworkConfig(m_bar=1500, bandwidth=5000, delay=0.05, n_bar=25, period=PERIOD, n_s=1, zeta=0.0, dt=0.3,
                         m_growth=100, seed=2)
    from rehyb_torch.networked import GPHyper, NetworkedLoGGP

    model0 = NetworkedLoGGP(GPHyper(LS, 1.0, 0.05), 2, cfg0, reference=model.reference, bound=None, theta_const=0.0, L_ref=0.0)
    res0 = run_closed_loop("miss", _plant(), REF, model0, horizon=4.0, check_agreement_every=10)
    assert res0.summary["agree_numeric"] < 0.97 and res0.summary["agree_fraction"] < 0.97


def test_high_bandwidth_matches_unconstrained(consts):
    L_f, L_ref = consts
    bound = TrackingErrorBound.for_joints(2, 400.0, 1.0, L_f=L_f)
    net = make_model(2, NetworkConfig(m_bar=4000, bandwidth=10000, delay=0.1, n_bar=25, period=PERIOD, n_s=200, seed=3),
                     REF, LS, bound, L_ref)
    unc = make_model(2, NetworkConfig(m_bar=math.inf, n_bar=25, period=PERIOD, seed=3), REF, LS, bound, L_ref)
    rn = run_closed_loop("net", _plant(), REF, net, horizon=6.0)
    ru = run_closed_loop("unc", _plant(), REF, unc, horizon=6.0)
    nl = run_closed_loop("none", _plant(), REF, None, horizon=6.0)
    assert net.stats.uploaded_samples > 0 and rn.summary["T_s"] is None
    assert rn.summary["agree_fraction"] == 1.0
    np.testing.assert_allclose(rn.err, ru.err, rtol=1e-6, atol=1e-12)
    assert ru.summary["err_last_period_mean"] < 0.2 * nl.summary["err_last_period_mean"]


def test_theorem2_stopping_rule_and_forced_stop(consts):
    _, L_ref = consts
    from rehyb_torch.networked import GPHyper, NetworkedLoGGP

    def xref(ts):
        q, qd, _ = REF.sample(ts.numpy())
        return torch.as_tensor(np.concatenate([q, qd], 1))

    cfg = NetworkConfig(m_bar=800, bandwidth=4000, delay=0.05, n_bar=25, period=PERIOD, n_s=100, m_growth=350, seed=4)
    m = NetworkedLoGGP(GPHyper(LS, 1.0, 0.05), 2, cfg, reference=xref, theta_const=0.03, L_ref=L_ref)
    res = run_closed_loop("stop", _plant(), REF, m, horizon=5.0)
    thr = (800 - 2 * 350) / 2
    first = next(d for d in m.stats.intervals if d["size"] > thr)
    assert m.stop_reason == "theorem2"
    assert res.summary["T_s"] == pytest.approx(first["t_end"] + m.q * m.interval)
    assert m.n_samples == pytest.approx(res.summary["T_s"] / 0.01, abs=2)
    assert m.n_refused > 0 and res.summary["max_local_samples"] <= 800
    # without the rule the hard budget stops learning instead, and is never exceeded
    cfg2 = NetworkConfig(m_bar=300, bandwidth=4000, delay=0.05, n_bar=25, period=PERIOD, n_s=100, stop_rule="none", seed=4)
    m2 = NetworkedLoGGP(GPHyper(LS, 1.0, 0.05), 2, cfg2, reference=xref, theta_const=math.inf, L_ref=L_ref)
    r2 = run_closed_loop("forced", _plant(), REF, m2, horizon=3.5, check_invariants=True)
    assert m2.stop_reason.startswith("forced") and r2.summary["max_local_samples"] == 300
    # Lemma 2 is enforced on a user-given interval
    with pytest.raises(ValueError, match="Lemma 2"):
        NetworkConfig(m_bar=4000, bandwidth=1500, delay=0.1, interval=1.0)
    with pytest.raises(ValueError, match="m_growth"):  # M_bar <= 2 m-bar: Theorem 2 cannot hold
        NetworkedLoGGP(GPHyper(LS, 1.0, 0.05), 2, NetworkConfig(m_bar=500, period=PERIOD), reference=xref)


def test_state_dict_round_trip_and_bad_input():
    hyp = GPHyper((1.0, 2.0), 1.0, 0.05)
    cfg = NetworkConfig(m_bar=math.inf, n_bar=15, seed=0)
    m = NetworkedLoGGP(hyp, 2, cfg)
    g = torch.Generator().manual_seed(4)
    X = torch.rand(60, 2, generator=g, dtype=torch.float64)
    for i in range(60):
        m.observe(X[i], torch.stack([X[i, 0] ** 2, X[i, 1]]), 0.01 * i)
    buf = io.BytesIO()
    torch.save(m.state_dict(), buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)
    m2 = NetworkedLoGGP(hyp, 2, cfg)
    m2.load_state_dict(sd)
    xq = torch.tensor([0.3, 0.6], dtype=torch.float64)
    a, va = m.predict(xq)
    b, vb = m2.predict(xq)
    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(va, vb, rtol=1e-10, atol=1e-12)
    assert m2.n_samples == 60
    # bad input: ValueError naming the argument, nothing learned is lost
    for bad_x, bad_y, name in [
        (torch.tensor([float("nan"), 0.0], dtype=torch.float64), torch.zeros(2, dtype=torch.float64), "x"),
        (xq, torch.tensor([0.0, float("inf")], dtype=torch.float64), "y"),
        (torch.zeros(3, dtype=torch.float64), torch.zeros(2, dtype=torch.float64), "x"),
        (xq, torch.zeros(1, dtype=torch.float64), "y"),
    ]:
        with pytest.raises(ValueError, match=name):
            m.observe(bad_x, bad_y, 1.0)
    assert m.n_samples == 60
    torch.testing.assert_close(m.predict(xq)[0], a, rtol=0, atol=0)
    with pytest.raises(ValueError, match="t must"):
        m.observe(xq, torch.zeros(2, dtype=torch.float64), float("nan"))
    # no data yet: the prior, with the right output shape
    m0, v0 = NetworkedLoGGP(hyp, 2, cfg).predict(xq)
    assert m0.shape == (2,) and float(m0.abs().max()) == 0.0 and float(v0) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="lengthscale"):
        GPHyper((1.0, -1.0))
    with pytest.raises(ValueError, match="m_bar"):
        NetworkConfig(m_bar=50, n_bar=100)


def test_float32_and_dtype_agnostic_predict():
    hyp = GPHyper((1.0,), 1.0, 0.1)
    m = NetworkedLoGGP(hyp, 1, NetworkConfig(m_bar=math.inf, n_bar=10), dtype=torch.float32)
    for i in range(25):
        x = torch.tensor([i / 25.0])
        m.observe(x, torch.sin(x), 0.01 * i)
    mean, var = m.predict(torch.tensor([0.5]))
    assert mean.dtype == torch.float32 and abs(float(mean[0]) - math.sin(0.5)) < 0.05
