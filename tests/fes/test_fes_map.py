"""Recruitment-curve calibration and the online LoG-GP stimulation map."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from rehyb_torch.fes import OnlineStimulationMap, RecruitmentCurveMap

T64 = torch.float64


def _cal(gain: float = 0.08, th: float = 22.0, c0: float = 0.1, c1: float = 0.5) -> RecruitmentCurveMap:
    g = torch.Generator().manual_seed(0)
    I = torch.linspace(15.0, 48.0, 12, dtype=T64)
    q = torch.rand(12, generator=g, dtype=T64) * 1.4
    tau = gain * torch.relu(I - th) + c0 + c1 * q
    return RecruitmentCurveMap().fit(I, q, tau, grid=331, posture_term=True)


def test_calibration_recovers_closed_form_parameters() -> None:
    cal = _cal()
    assert float(cal.gain) == pytest.approx(0.08, rel=1e-6)
    assert float(cal.threshold) == pytest.approx(22.0, abs=1e-9)  # 22 lies on the grid
    assert float(cal.c0) == pytest.approx(0.1, abs=1e-8) and float(cal.c1) == pytest.approx(0.5, abs=1e-8)
    q = torch.tensor([0.3, 1.0], dtype=T64)
    I = torch.tensor([30.0, 45.0], dtype=T64)
    torch.testing.assert_close(cal.inverse(q, q, cal(q, q, I)), I)


def test_default_calibration_is_the_classical_recruitment_curve() -> None:
    I = torch.linspace(15.0, 48.0, 12, dtype=T64)
    q = torch.linspace(0.1, 1.3, 12, dtype=T64)
    cal = RecruitmentCurveMap().fit(I, q, 0.12 * torch.relu(I - 25.0) + 0.2, grid=331)
    assert float(cal.c1) == 0.0
    assert float(cal.gain) == pytest.approx(0.12, rel=1e-8) and float(cal.threshold) == pytest.approx(25.0, abs=1e-9)
    assert float(cal.c0) == pytest.approx(0.2, abs=1e-9)


def test_calibration_bad_input_leaves_map_unchanged() -> None:
    cal = _cal()
    before = {k: v.clone() for k, v in cal.state_dict().items()}
    x = torch.linspace(20, 40, 8, dtype=T64)
    with pytest.raises(ValueError, match="finite"):
        cal.fit(x, x, torch.full((8,), float("nan"), dtype=T64))
    with pytest.raises(ValueError, match="same length"):
        cal.fit(x, x[:5], x)
    with pytest.raises(ValueError, match="at least 4"):
        cal.fit(x[:3], x[:3], x[:3])
    for k, v in cal.state_dict().items():
        torch.testing.assert_close(v, before[k])


def _true_tau(q: torch.Tensor, qd: torch.Tensor, I: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    # a fatiguing flexor: the slope of the recruitment decays with time, plus a weak q, qd effect
    return 0.08 * torch.exp(-t / 60.0) * torch.relu(I - 22.0) * (1.0 + 0.2 * torch.sin(q)) - 0.1 * qd + 0.1 + 0.5 * q


def _stream(n: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0.0, 40.0, n, dtype=T64)
    q = 0.95 - 0.6 * torch.cos(2 * torch.pi * t / 6.0)
    qd = 0.6 * (2 * torch.pi / 6.0) * torch.sin(2 * torch.pi * t / 6.0)
    I = 30.0 + 12.0 * torch.rand(n, generator=g, dtype=T64)
    tau = _true_tau(q, qd, I, t) + 0.01 * torch.randn(n, generator=g, dtype=T64)
    return q, qd, I, t, tau


def test_online_map_equals_exact_gp_oracle_in_one_leaf() -> None:
    cal = _cal()
    m = OnlineStimulationMap(cal, n_bar=300, noise_std=0.05, signal_std=0.5)
    q, qd, I, t, tau = _stream(120)
    for k in range(120):
        m.update(q[k], qd[k], I[k], t[k], tau[k])
    assert m.gp.num_leaves == 1 and m.num_samples == 120
    # numpy exact GP on the residual with the same scaled inputs and hyperparameters (paper eqs. (4)-(5))
    scale = np.array([0.5, 5.0, 40.0, 20.0])
    ls = np.array([1.0, 0.6, 0.375, 1.5])
    X = torch.stack([q, qd, I, t], -1).numpy() / scale
    r = (tau - cal(q, qd, I)).numpy()
    qs, qds, Is, ts = (torch.tensor(v, dtype=T64) for v in ([0.5, 1.2], [0.2, -0.3], [33.0, 40.0], [20.0, 39.0]))
    Xs = torch.stack([qs, qds, Is, ts], -1).numpy() / scale

    def k(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = (a[:, None, :] - b[None, :, :]) / ls
        return 0.25 * np.exp(-0.5 * (d * d).sum(-1))

    Kn = k(X, X) + 0.05**2 * np.eye(len(X))
    ks = k(Xs, X)
    mean = cal(qs, qds, Is).numpy() + ks @ np.linalg.solve(Kn, r)
    var = 0.25 - np.einsum("ij,ji->i", ks, np.linalg.solve(Kn, ks.T))
    pm, ps = m.predict(qs, qds, Is, ts)
    np.testing.assert_allclose(pm.numpy(), mean, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(ps.numpy() ** 2, var, rtol=1e-6, atol=1e-10)


def test_empty_map_is_calibration_and_uncertain() -> None:
    cal = _cal()
    m = OnlineStimulationMap(cal)
    q = torch.tensor([0.4, 1.3], dtype=T64)
    I = torch.tensor([30.0, 44.0], dtype=T64)
    mean, std = m.predict(q, q * 0, I, q * 0)
    torch.testing.assert_close(mean, cal(q, q, I))
    eta = m.error_bound(q, q * 0, I, q * 0)
    assert bool((eta > 1.0).all())  # prior-level uncertainty: the controller must not trust it


def test_learned_map_tracks_drift_and_inverse_is_consistent() -> None:
    cal = _cal()
    m = OnlineStimulationMap(cal)
    q, qd, I, t, tau = _stream(900)
    for k in range(900):
        m.update(q[k], qd[k], I[k], t[k], tau[k])
    # at the end of the stream the learned map follows the drifted truth, the calibration does not
    sel = slice(700, 900)
    pred, _ = m.predict(q[sel], qd[sel], I[sel], t[sel])
    truth = _true_tau(q[sel], qd[sel], I[sel], t[sel])
    rel = float((pred - truth).norm() / truth.norm())
    rel_cal = float((cal(q[sel], qd[sel], I[sel]) - truth).norm() / truth.norm())
    assert rel < 0.03 and rel_cal > 0.2
    # inverse: grid search and warm-started secant iterations agree, and reach the target torque
    qq, qqd, tt = q[850], qd[850], t[850]
    target = _true_tau(qq, qqd, torch.tensor(36.0, dtype=T64), tt)
    s_grid, _ = m.invert(qq, qqd, tt, target, method="grid")
    s = None
    for _ in range(6):
        s_new, eta = m.invert(qq, qqd, tt, target, warm_start=None if s is None else float(s))
        s = s_new
    assert float(s) == pytest.approx(float(s_grid), abs=0.3)
    f, _ = m.predict(qq, qqd, s, tt)
    assert float(f) == pytest.approx(float(target), abs=0.01)
    assert abs(float(s) - 36.0) < 1.5
    assert float(eta) < 1.0  # near data the bound is small


def test_nan_inf_rejected_without_corrupting_the_map() -> None:
    cal = _cal()
    m = OnlineStimulationMap(cal)
    q, qd, I, t, tau = _stream(50)
    for k in range(50):
        m.update(q[k], qd[k], I[k], t[k], tau[k])
    before = {k: v.clone() for k, v in m.gp.state_dict().items()}
    probe = m.predict(q, qd, I, t)
    bad = float("nan")
    for args in ((bad, 0.0, 30.0, 1.0, 0.5), (0.5, 0.0, 30.0, 1.0, float("inf")),
                 (0.5, float("-inf"), 30.0, 1.0, 0.5), (0.5, 0.0, bad, 1.0, 0.5), (0.5, 0.0, 30.0, bad, 0.5)):
        with pytest.raises(ValueError, match="finite"):
            m.update(*args)
    with pytest.raises(ValueError, match="scalar"):
        m.update(torch.zeros(2), 0.0, 30.0, 1.0, 0.5)
    after = m.gp.state_dict()
    for k, v in before.items():
        assert torch.equal(v, after[k]), k
    for a, b in zip(probe, m.predict(q, qd, I, t)):
        assert torch.equal(a, b)
    assert m.num_samples == 50 and int(m.n_rejected) == 5


def test_state_dict_round_trip_weights_only() -> None:
    cal = _cal()
    m = OnlineStimulationMap(cal)
    q, qd, I, t, tau = _stream(400)
    for k in range(400):
        m.update(q[k], qd[k], I[k], t[k], tau[k])
    buf = io.BytesIO()
    torch.save(m.state_dict(), buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)
    fresh = OnlineStimulationMap(RecruitmentCurveMap())
    fresh.load_state_dict(sd)
    for a, b in zip(m.predict(q, qd, I, t), fresh.predict(q, qd, I, t)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert float(fresh.calibration.gain) == float(cal.gain)


def test_constructor_validation() -> None:
    cal = _cal()
    with pytest.raises(ValueError, match="input_scale"):
        OnlineStimulationMap(cal, input_scale=(1.0, 1.0, 1.0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="upper"):
        OnlineStimulationMap(cal, lower=(0, 0, 0, 0), upper=(1, 1, 1, 0))
    with pytest.raises(ValueError, match="delta"):
        OnlineStimulationMap(cal, delta=1.5)
