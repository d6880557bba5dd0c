"""FES controllers: safety layer, CTC + PD law, fallback, sensor faults and a seeded therapy session."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from rehyb_envs.fes_elbow import FESElbowEnv
from rehyb_envs.fes_muscle import MuscleParams
from rehyb_torch.fes import (
    ElbowDynamics,
    MapController,
    OnlineStimulationMap,
    PIDStimController,
    RecruitmentCurveMap,
    StimulationSafety,
    run_session,
    session_metrics,
)

T64 = torch.float64


def _cal() -> RecruitmentCurveMap:
    I = torch.linspace(15.0, 45.0, 11, dtype=T64)
    q = torch.linspace(0.05, 1.3, 11, dtype=T64)
    return RecruitmentCurveMap().fit(I, q, 0.08 * torch.relu(I - 22.0) + 0.1 + 0.5 * q)


def test_safety_layer_bounds_and_rate_limit() -> None:
    g = torch.Generator().manual_seed(0)
    s = StimulationSafety(stim_max=50.0, rate_limit=100.0, dt=0.02)
    prev = 0.0
    cmds = torch.cat([torch.randn(400, generator=g, dtype=T64) * 80.0,
                      torch.tensor([float("nan"), float("inf"), -float("inf"), 1e9, -1e9], dtype=T64)])
    for c in cmds:
        out = float(s(c))
        assert 0.0 <= out <= 50.0
        assert abs(out - prev) <= 100.0 * 0.02 + 1e-12
        prev = out
    assert float(s(torch.tensor(49.0, dtype=T64), cap=10.0)) <= 10.0
    with pytest.raises(ValueError, match="rate_limit"):
        StimulationSafety(50.0, -1.0, 0.02)


def test_ctc_pd_desired_torque_and_fixed_map_command() -> None:
    dyn = ElbowDynamics()
    cal = _cal()
    ctrl = MapController(dyn, cal, cal, kp=6.0, kd=0.8, dt=0.02, rate_limit=1e6, T_a=0.26, T_c=0.08)
    q, qd, q_ref, qd_ref, qdd_ref = 0.8, 0.2, 0.85, 0.3, -0.5
    H = 0.022 + 1.54 * 0.174**2
    tau_d = H * qdd_ref + 1.54 * 9.81 * 0.174 * math.sin(q) - 6.0 * (q - q_ref) - 0.8 * (qd - qd_ref)  # eqs. (14)-(15)
    I_star = float(cal.threshold) + max(tau_d - float(cal.c0) - float(cal.c1) * q, 0.0) / float(cal.gain)
    f0 = I_star - 2.0
    ctrl.reset_filter(stim_filt=f0, stim_prev=f0)
    stim, info = ctrl.step([q, qd, q_ref, qd_ref, qdd_ref, 1.0, f0], 0.0)
    assert info["tau_des"] == pytest.approx(tau_d, rel=1e-12)
    assert info["stim_eff"] == pytest.approx(I_star, rel=1e-12)
    lead = (1 - math.exp(-0.02 / 0.08)) / (1 - math.exp(-0.02 / 0.26))
    assert stim == pytest.approx(f0 + 2.0 * lead, rel=1e-12)  # the filter holding f0 stays at f0
    assert stim < 55.0
    assert not info["fallback"]


def test_controller_with_the_mjcf_fast_path_matches_the_closed_form() -> None:
    """The env's model (MJCF through load_dynamics, Pinocchio) and the closed-form ElbowDynamics give
    the same desired torque, learned samples and stimulation, tick by tick, to 1e-10."""
    from rehyb_torch.dynamics import load_dynamics

    cal = _cal()
    fast = FESElbowEnv().dynamics
    ctrls = [MapController(d, OnlineStimulationMap(cal), cal, dt=0.02) for d in (fast, ElbowDynamics())]
    for c in ctrls:
        c.reset_filter(30.0, 30.0)
    for k in range(80):
        t = 0.02 * k
        obs = [0.6 + 0.3 * math.sin(t), 0.3 * math.cos(t), 0.7, 0.1, -0.2, t, 30.0 + 0.1 * k]
        (s0, i0), (s1, i1) = (c.step(obs, -0.3 * math.sin(t)) for c in ctrls)
        assert i0["tau_des"] == pytest.approx(i1["tau_des"], rel=1e-10, abs=1e-12)
        assert s0 == pytest.approx(s1, rel=1e-10, abs=1e-10)
    y0, y1 = (c.stim_map.state_dict() for c in ctrls)
    for key in y0:
        if y0[key].is_floating_point():
            assert torch.allclose(y0[key], y1[key], rtol=1e-10, atol=1e-12), key
    # a model that is not 1-DoF is refused
    from rehyb_envs.base import ASSETS

    with pytest.raises(ValueError, match="dynamics must be a 1-DoF"):
        MapController(load_dynamics(f"{ASSETS}/two_link_arm.xml"), cal, cal)
    with pytest.raises(ValueError, match="dynamics must provide inverse_dynamics"):
        MapController(object(), cal, cal)


def test_fallback_when_map_is_uncertain_and_sensor_faults() -> None:
    dyn = ElbowDynamics()
    cal = _cal()
    omap = OnlineStimulationMap(cal)
    ctrl = MapController(dyn, omap, cal, dt=0.02, learn=False, eta_max=1.0, fallback_cap=35.0)
    ctrl.reset_filter(30.0, 30.0)
    obs = [0.8, 0.0, 1.2, 0.5, 0.0, 1.0, 30.0]
    stim, info = ctrl.step(obs, 0.0)
    assert info["fallback"] and info["eta"] > 1.0  # no data: the bound says "uncertain"
    assert stim <= 35.0
    # sensor faults: rejected, stimulation held/decayed within bounds, map untouched
    ctrl2 = MapController(dyn, OnlineStimulationMap(cal), cal, dt=0.02)
    ctrl2.reset_filter(30.0, 30.0)
    ctrl2.step([0.5, 0.0, 0.5, 0.0, 0.0, 0.0, 30.0], 0.0)
    n = ctrl2.stim_map.num_samples
    sd = {k: v.clone() for k, v in ctrl2.stim_map.state_dict().items()}
    for bad_obs, bad_qdd in (([float("nan"), 0, 0.5, 0, 0, 0.02, 30.0], 0.0), ([0.5, 0, 0.5, 0, 0, 0.04, 30.0], float("inf"))):
        s, inf = ctrl2.step(bad_obs, bad_qdd)
        assert inf["measurement_rejected"] and inf["fallback"] and math.isfinite(s) and 0.0 <= s <= 30.0
    assert ctrl2.stim_map.num_samples == n
    for k, v in ctrl2.stim_map.state_dict().items():
        assert torch.equal(v, sd[k]), k
    with pytest.raises(ValueError, match="obs must have shape"):
        ctrl2.step([0.5, 0.0], 0.0)


def test_controller_state_dict_round_trip() -> None:
    dyn = ElbowDynamics()
    cal = _cal()
    ctrl = MapController(dyn, OnlineStimulationMap(cal), cal, dt=0.02)
    ctrl.reset_filter(30.0, 30.0)
    for k in range(60):
        t = 0.02 * k
        ctrl.step([0.6 + 0.1 * math.sin(t), 0.1, 0.6, 0.0, 0.0, t, 30.0 + k * 0.1], 0.3)
    buf = io.BytesIO()
    torch.save(ctrl.state_dict(), buf)
    buf.seek(0)
    fresh = MapController(ElbowDynamics(), OnlineStimulationMap(RecruitmentCurveMap()), RecruitmentCurveMap(), dt=0.02)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    obs = [0.7, 0.1, 0.8, 0.2, 0.0, 1.3, 36.0]
    assert ctrl.step(obs, 0.2)[0] == fresh.step(obs, 0.2)[0]


@pytest.fixture(scope="module")
def sessions() -> dict[str, dict]:
    # nominal patient, a 54 s session (15 s calibration staircase + 39 s therapy): fitness 0.94 -> ~0.76
    muscle = MuscleParams()
    corrupt_ticks = {97, 300, 301, 777, 1200}

    def corrupt(k: int, obs: np.ndarray, qdd: float) -> tuple[np.ndarray, float]:
        if k in corrupt_ticks:
            if k % 2:
                obs[0] = np.nan
            else:
                qdd = np.inf
        return obs, qdd

    out = {}
    cal_kw = {"hold_s": 1.5}
    env = FESElbowEnv(muscle=muscle, session_duration=54.0)
    out["online"] = run_session(env, lambda cal: MapController(env.dynamics, OnlineStimulationMap(cal, upper=(2.6, 5, 60, 54)), cal,
                                                               dt=env.dt), seed=1, calibration_kwargs=cal_kw, eval_every=6,
                                corrupt=corrupt)
    out["fixed"] = run_session(env, lambda cal: MapController(env.dynamics, cal, cal, dt=env.dt), seed=1,
                               calibration_kwargs=cal_kw, eval_every=6)
    out["pid"] = run_session(env, lambda cal: PIDStimController(dt=env.dt), seed=1, calibration_kwargs=cal_kw)
    out["n_corrupt"] = len(corrupt_ticks)  # type: ignore[assignment]
    return out


def test_online_beats_fixed_calibration_late_in_the_session(sessions: dict) -> None:
    m_on = session_metrics(sessions["online"])
    m_fx = session_metrics(sessions["fixed"])
    m_pid = session_metrics(sessions["pid"])
    assert sessions["online"]["mu"][-1] < 0.8  # fatigue happened
    # fatigue makes the fixed map wrong: its error grows over the session, the online one does not
    assert m_fx["rmse_late"] > 1.2 * m_fx["rmse_early"], m_fx
    assert m_fx["map_rel_error_late"] > m_fx["map_rel_error_early"], m_fx
    assert m_on["rmse_late"] < 0.5 * m_fx["rmse_late"], (m_on, m_fx)
    assert m_on["rmse_late"] < 0.02 and m_pid["rmse_late"] < 0.05, (m_on, m_pid)
    # the learned map is within 10 % of the hidden truth late in the session; the fixed one is not
    assert m_on["map_rel_error_late"] < 0.10
    assert m_fx["map_rel_error_late"] > 2 * m_on["map_rel_error_late"]
    assert m_on["fallback_fraction"] < 0.2


def test_stimulation_within_bounds_and_rate_limit(sessions: dict) -> None:
    for name in ("online", "fixed", "pid"):
        log = sessions[name]
        stim = log["stim"]
        ctrl = log["controller"]
        smax = float(ctrl.safety.stim_max)
        step = float(ctrl.safety.rate_limit * ctrl.safety.dt)
        assert np.all(np.isfinite(stim)) and stim.min() >= 0.0 and stim.max() <= smax + 1e-12, name
        assert np.all(np.abs(np.diff(stim)) <= step + 1e-9), name


def test_sensor_faults_rejected_in_session(sessions: dict) -> None:
    log = sessions["online"]
    n_bad = sessions["n_corrupt"]
    assert int(log["rejected"].sum()) == n_bad
    ctrl = log["controller"]
    assert ctrl.stim_map.num_samples == len(log["t"]) - n_bad  # every healthy tick learned, no faulty one
    assert int(ctrl.stim_map.n_rejected) == 0  # the controller never passed a bad sample to the map
    assert np.all(np.isfinite(log["map_model"]))
