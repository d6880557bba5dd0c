"""One finite outlier never makes the FES map (or its controller) raise or explode: samples outside
the documented plausible range are refused; property-based (hypothesis) streams of outliers between
normal samples leave the predictions at normal states exactly those of the clean stream."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rehyb_torch.fes import (
    ElbowDynamics,
    MapController,
    OnlineStimulationMap,
    RecruitmentCurveMap,
)
from rehyb_torch.threads import num_threads

T64 = torch.float64
N = 40


def _cal() -> RecruitmentCurveMap:
    I = torch.linspace(15.0, 48.0, 12, dtype=T64)
    q = torch.linspace(0.1, 1.3, 12, dtype=T64)
    return RecruitmentCurveMap().fit(I, q, 0.08 * torch.relu(I - 22.0) + 0.1, grid=331)


def _stream(n: int = N) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0.0, 20.0, n, dtype=T64)
    q = 0.95 - 0.6 * torch.cos(2 * torch.pi * t / 6.0)
    qd = 0.6 * (2 * torch.pi / 6.0) * torch.sin(2 * torch.pi * t / 6.0)
    I = 30.0 + 12.0 * torch.rand(n, generator=g, dtype=T64)
    tau = 0.08 * torch.exp(-t / 60.0) * torch.relu(I - 22.0) + 0.1 + 0.5 * q + 0.01 * torch.randn(n, generator=g, dtype=T64)
    return q, qd, I, t, tau


huge = st.floats(min_value=1e3, max_value=1e300, allow_nan=False, allow_infinity=False)
outlier = st.tuples(st.integers(0, N - 1), st.integers(0, 4), huge, st.sampled_from([-1.0, 1.0]))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(outlier, min_size=1, max_size=6))
def test_map_refuses_outliers_and_normal_predictions_are_unchanged(outs: list) -> None:
    cal = _cal()
    q, qd, I, t, tau = _stream()
    upper = (2.6, 5.0, 60.0, 30.0)
    clean, dirty = OnlineStimulationMap(cal, upper=upper), OnlineStimulationMap(cal, upper=upper)
    at: dict[int, list] = {}
    for k, j, mag, sign in outs:
        at.setdefault(k, []).append((j, mag * sign))
    for k in range(N):
        x = [q[k], qd[k], I[k], t[k], tau[k]]
        for j, v in at.get(k, []):  # outliers between the normal samples: one coordinate wild
            bad = [float(c) for c in x]
            bad[j] = v
            assert dirty.update(*bad) is False
        assert clean.update(*x) is True and dirty.update(*x) is True
    assert int(dirty.n_outliers) == len(outs) and dirty.num_samples == clean.num_samples == N
    pc, sc = clean.predict(q, qd, I, t)
    pd, sd = dirty.predict(q, qd, I, t)
    assert torch.equal(pc, pd) and torch.equal(sc, sd)
    assert bool(torch.isfinite(pd).all()) and float((pd - tau).abs().max()) < 0.1  # the bound at normal states


def _tick(k: int) -> tuple[list[float], float]:
    t = 0.02 * k
    q = 0.95 - 0.6 * math.cos(2 * math.pi * t / 6.0)
    qd = 0.6 * (2 * math.pi / 6.0) * math.sin(2 * math.pi * t / 6.0)
    return [q, qd, q + 0.01, qd, 0.0, t, 30.0 + 5.0 * math.sin(t)], 0.2 * math.sin(3 * t)


def _controller() -> MapController:
    cal = _cal()
    return MapController(ElbowDynamics(), OnlineStimulationMap(cal, upper=(2.6, 5.0, 60.0, 30.0)), cal, dt=0.02)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 59), huge, st.sampled_from([-1.0, 1.0])), min_size=1, max_size=5, unique_by=lambda o: o[0]))
def test_controller_survives_acceleration_outliers(outs: list) -> None:
    """A huge measured acceleration (an IMU spike) is not learned and the controller keeps working;
    the outcome equals a clean run that simply does not learn on those ticks."""
    spikes = {k: mag * sign for k, mag, sign in outs}
    dirty, clean = _controller(), _controller()
    # one thread count for both runs: the automatic choice of rehyb_torch.threads follows the
    # machine's load, and another count rounds differently.  Even so, in about 2 % of runs (also
    # with torch's own pool at one thread) the stimulation of one early tick differs in the last
    # bits (~1.5e-13 mA of 30 mA; cause not found), so the runs are compared to 1e-12: a learned
    # outlier (|qdd| >= 1e5 rad/s^2) would move them by many orders of magnitude more.
    with num_threads(1):
        for k in range(60):
            obs, a = _tick(k)
            s_d, info = dirty.step(obs, spikes.get(k, a))
            clean.learn = k not in spikes
            s_c, _ = clean.step(obs, a)
            assert math.isfinite(s_d) and 0.0 <= s_d <= 60.0 and math.isclose(s_d, s_c, rel_tol=1e-12, abs_tol=1e-12)
            assert info["outlier_rejected"] == (k in spikes) and not info["measurement_rejected"]
        assert int(dirty.n_outliers) == len(spikes)
        qs = torch.linspace(0.4, 1.5, 7, dtype=T64)
        for a, b in zip(dirty.stim_map.predict(qs, 0.0, 35.0, 1.0), clean.stim_map.predict(qs, 0.0, 35.0, 1.0)):
            assert torch.allclose(a, b, rtol=1e-12, atol=1e-12)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 59), st.integers(0, 1), huge, st.sampled_from([-1.0, 1.0])), min_size=1, max_size=5))
def test_controller_survives_angle_velocity_outliers(outs: list) -> None:
    """A wild finite angle or velocity is handled like a sensor fault: finite, bounded stimulation;
    the map stays within a bound of the truth at normal states."""
    ctrl = _controller()
    bad = {(k, j): mag * sign for k, j, mag, sign in outs}
    for k in range(60):
        obs, a = _tick(k)
        for j in (0, 1):
            if (k, j) in bad:
                obs[j] = bad[(k, j)]
        s, info = ctrl.step(obs, a)
        assert math.isfinite(s) and 0.0 <= s <= 60.0
        if any((k, j) in bad for j in (0, 1)):
            assert info["measurement_rejected"] and info["outlier_rejected"] and not info["learned"]
    qs = torch.linspace(0.4, 1.5, 7, dtype=T64)
    p, _ = ctrl.stim_map.predict(qs, 0.0, 35.0, 1.0)
    assert bool(torch.isfinite(p).all()) and float(p.abs().max()) <= float(ctrl.stim_map.tau_limit)


def test_plausible_range_is_configurable_and_validated() -> None:
    cal = _cal()
    m = OnlineStimulationMap(cal, tau_limit=5.0)
    assert m.update(0.5, 0.0, 30.0, 1.0, 4.9) is True
    assert m.update(0.5, 0.0, 30.0, 1.0, 5.1) is False and int(m.n_outliers) == 1
    assert m.update(0.5, 0.0, 30.0, 700.0, 1.0) is True  # inside upper t = 600 widened by 20 %
    assert m.update(0.5, 0.0, 30.0, 800.0, 1.0) is False
    with pytest.raises(ValueError, match="tau_limit"):
        OnlineStimulationMap(cal, tau_limit=-1.0)
    with pytest.raises(ValueError, match="plausible_margin"):
        OnlineStimulationMap(cal, plausible_margin=float("nan"))
    with pytest.raises(ValueError, match="qdd_limit"):
        MapController(ElbowDynamics(), cal, cal, qdd_limit=0.0)
    with pytest.raises(ValueError, match="q_range"):
        MapController(ElbowDynamics(), cal, cal, q_range=(1.0, 0.0))
