"""The intermittent-control participant (default model) against closed forms and the literature.

Acceptance experiments (a)-(d) run on the surrogate and DEVELOPMENT participants
(``make_participants(n, seed=100)``); the study's participants (seed 0) are not used here.
"""

from __future__ import annotations

import copy
import math
import pickle
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import rehyb_envs  # noqa: F401
from rehyb_envs import participant_checks as pc
from rehyb_envs.patients import (
    IntermittentParticipant,
    IntermittentState,
    Participant,
    make_participants,
    quintic,
    surrogate_participant,
    with_change,
)
from rehyb_envs.references import rounded_rectangle

DEV_SEED = 100
ZERO = np.zeros(2)


def _quiet(p: IntermittentParticipant, **kw) -> IntermittentParticipant:
    """No noise, drift, co-contraction, fatigue or submovements: only the mechanical terms remain."""
    base = {"noise_base": 0.0, "noise_cv": 0.0, "drift_std": 0.0, "cocontraction_max": 0.0, "fatigue_min": 1.0,
                "deadzone": 10.0, "yield_rate": 0.0}
    base.update(kw)
    return replace(p, **base)


# ---------------------------------------------------------------- building blocks against closed forms
def test_quintic_meets_boundary_conditions_and_flash_hogan_profile():
    rng = np.random.default_rng(0)
    for _ in range(5):
        x0, v0, a0, x1, v1, a1 = rng.normal(size=6)
        T = float(rng.uniform(0.2, 1.0))
        c = np.array(quintic(x0, v0, a0, x1, v1, a1, T))
        P = np.polynomial.Polynomial(c)
        for deriv, (lo, hi) in enumerate([(x0, x1), (v0, v1), (a0, a1)]):
            d = P.deriv(deriv) if deriv else P
            np.testing.assert_allclose([d(0.0), d(T)], [lo, hi], atol=1e-10)
    # rest-to-rest: x0 + h (10 s^3 - 15 s^4 + 6 s^5), s = tau / T (Flash & Hogan 1985)
    c = np.array(quintic(0.1, 0.0, 0.0, 0.13, 0.0, 0.0, 0.4))
    s = np.linspace(0, 1, 11)
    np.testing.assert_allclose(np.polynomial.Polynomial(c)(0.4 * s), 0.1 + 0.03 * (10 * s**3 - 15 * s**4 + 6 * s**5),
                               atol=1e-12)


def test_impedance_acts_at_once_with_the_documented_stiffness_matrix():
    """Without co-contraction, noise or a visual reaction (delay 0.2 s > 0.15 s), the force change
    per displacement 150 ms after a stiff-device step is d^T K d + K_p exactly."""
    p = _quiet(surrogate_participant(), visual_delay=0.2, stiffness=600.0, stiffness_ratio=3.0,
               stiffness_angle=math.radians(70.0))
    K = p.stiffness_matrix
    c, s = math.cos(math.radians(70.0)), math.sin(math.radians(70.0))
    R = np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(K, R @ np.diag([600.0, 200.0]) @ R.T, atol=1e-9)
    r = pc.stiffness_at_150ms(p, n_directions=6)
    for ang, k in zip(r["directions_deg"], r["k_per_direction"]):
        d = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
        assert k == pytest.approx(d @ K @ d + p.passive_stiffness, rel=1e-9)
    # the first tick already pushes back: no activation lag on the impedance (the feedforward,
    # which goes through activation dynamics, is switched off here)
    p = replace(p, compensation=0.0)
    st = p.initial_state()
    rng = np.random.default_rng(0)
    q0 = np.array([0.1, 0.0])
    p.interaction(q0, ZERO, q0, ZERO, 0.0, 0.005, st, rng)
    f = p.interaction(q0 + [0.01, 0.0], ZERO, q0, ZERO, 0.005, 0.005, st, rng)
    f0 = p.interaction(q0, ZERO, q0, ZERO, 0.01, 0.005, st, rng)
    np.testing.assert_allclose(f - f0, (K + p.passive_stiffness * np.eye(2)) @ [0.01, 0.0], rtol=1e-9)


def test_yield_relaxes_only_the_unseen_radial_direction():
    lam, dt, n = 1.5, 0.005, 200
    p = _quiet(surrogate_participant(), yield_rate=lam)
    st = p.initial_state()
    rng = np.random.default_rng(0)
    q_start = np.array([0.12, 0.0])
    p.interaction(q_start, ZERO, q_start, ZERO, 0.0, dt, st, rng)  # plan starts at 0.12, 0
    th = 0.1  # device holds the hand at a point 0.02 m inward and slightly rotated
    q = 0.10 * np.array([math.cos(th), math.sin(th)])
    for k in range(n):
        p.interaction(q, ZERO, q_start, ZERO, (k + 1) * dt, dt, st, rng)
    e_r = q / np.linalg.norm(q)
    e_t = np.array([-e_r[1], e_r[0]])
    d0 = q_start - q
    # the plan used for tick k is relaxed after its force; `intended` lags one relaxation step
    d = np.array(st.intended) - q
    assert d @ e_r == pytest.approx((d0 @ e_r) * (1 - lam * dt) ** (n - 1), rel=1e-9)
    assert d @ e_t == pytest.approx(d0 @ e_t, abs=1e-12)


def test_motor_noise_grows_with_the_command():
    """Filtered signal-dependent noise: std = (sigma_0 + cv |F|) sqrt(alpha / (2 - alpha))."""
    p = _quiet(surrogate_participant(), feedback="full", noise_base=0.2, noise_cv=0.05, passive_stiffness=0.0,
               compensation=0.0)
    dt = 0.005
    alpha = 1 - math.exp(-dt / p.activation_time)
    stds, means = [], []
    for disp in (0.0, 0.04):
        st = p.initial_state()
        rng = np.random.default_rng(1)
        q0 = np.array([0.05, 0.05])
        p.interaction(q0, ZERO, q0, ZERO, 0.0, dt, st, rng)
        fs = np.array([p.interaction(q0 + [disp, 0.0], ZERO, q0, ZERO, (k + 1) * dt, dt, st, rng)
                       for k in range(6000)])[500:]
        stds.append(fs.std(axis=0).mean())
        means.append(np.linalg.norm(fs.mean(axis=0)))
    for sd, m in zip(stds, means):
        assert sd == pytest.approx((0.2 + 0.05 * m) * math.sqrt(alpha / (2 - alpha)), rel=0.1)
    assert means[1] > 5.0 and stds[1] > 1.5 * stds[0]


# ---------------------------------------------------------------- acceptance (a)-(d) on development participants
@pytest.fixture(scope="module")
def dev():
    return make_participants(9, seed=DEV_SEED)


def test_a_stiffness_at_150ms_in_the_documented_range(dev):
    lo, hi = pc.STIFFNESS_RANGE
    for p in [surrogate_participant(), *dev]:
        r = pc.stiffness_at_150ms(p)
        assert lo <= r["min"] and r["max"] <= hi, (p.participant_id, r["min"], r["max"])
        assert r["max"] > 1.3 * r["min"]  # anisotropic


def test_b_free_tracking_error_peaks_in_the_intermittent_band(dev):
    f_lo, f_hi = pc.INTERMITTENT_BAND_HZ
    for p in [surrogate_participant(), *dev[:2]]:
        r = pc.tracking_error_peak_hz(p, laps=3)
        assert not r["failure"], p.participant_id
        assert f_lo <= r["peak_hz"] <= f_hi, (p.participant_id, r["peak_hz"])


def test_c_low_gain_with_200ms_visual_delay_completes(dev):
    r = pc.low_gain_completion(dev[:4], laps=2)
    assert r["completed_fraction"] == 1.0, r["failed"]
    assert max(r["max_abs_position_m"]) < 0.2


def test_d_high_gain_force_rises_with_cocontraction(dev):
    for p in (surrogate_participant(), dev[0]):
        r = pc.force_vs_cocontraction(p, scales=(0.0, 1.0, 2.0), laps=1)
        assert r["mean_force_N"][0] < r["mean_force_N"][1] < r["mean_force_N"][2], (p.participant_id, r)
        assert r["max_force_N"][0] < r["max_force_N"][2], (p.participant_id, r)


# ---------------------------------------------------------------- mid-run change
def test_fatigue_step_and_spasticity_onset_change_at_their_time():
    p = surrogate_participant()
    f = with_change(p, "fatigue_step", 5.0, 0.4)
    assert f.participant_id == "surrogate+fatigue_step" and f.change_time == 5.0
    assert f.fatigue(4.99) == p.fatigue(4.99)
    assert f.fatigue(5.0) == pytest.approx(0.6 * p.fatigue(5.0))
    s = with_change(p, "spasticity_onset", 3.0, 20.0)
    assert s.spasticity(2.9) == (p.spasticity_gain, p.spasticity_threshold)
    assert s.spasticity(3.0) == (p.spasticity_gain + 20.0, 0.05)
    # same inputs and noise: identical before t_c, and the spastic term adds exactly at t_c
    dt, v = 0.005, np.array([0.12, -0.02])
    outs = []
    for part in (p, s):
        st, rng = part.initial_state(), np.random.default_rng(3)
        q = np.array([0.1, 0.0])
        outs.append([part.interaction(q + k * dt * v, v, q, ZERO, k * dt, dt, st, rng) for k in range(601)])
    a, b = np.array(outs[0]), np.array(outs[1])
    np.testing.assert_array_equal(a[:600], b[:600])
    spa_old = v - np.clip(v, -p.spasticity_threshold, p.spasticity_threshold)
    spa_new = v - np.clip(v, -0.05, 0.05)
    np.testing.assert_allclose(b[600] - a[600], (p.spasticity_gain + 20.0) * spa_new - p.spasticity_gain * spa_old,
                               atol=1e-12)
    with pytest.raises(ValueError, match="change_kind"):
        with_change(p, "stroke", 1.0, 0.5)
    with pytest.raises(ValueError, match="change_magnitude"):
        with_change(p, "fatigue_step", 1.0, 0.95)
    with pytest.raises(ValueError, match="change_time"):
        with_change(p, "fatigue_step", -1.0, 0.3)
    with pytest.raises(ValueError, match="already has a change"):
        with_change(f, "spasticity_onset", 1.0, 10.0)
    with pytest.raises(ValueError, match="IntermittentParticipant"):
        with_change(Participant("x"), "fatigue_step", 1.0, 0.3)


def test_fatigue_step_in_a_run_lowers_the_force_under_high_gain():
    from rehyb_torch.control import CTCPD, GAINS_TABLE_I

    p = make_participants(1, seed=DEV_SEED)[0]
    res = {}
    for name, part in (("base", p), ("step", with_change(p, "fatigue_step", 6.0, 0.5))):
        env = gym.make("rehyb/Manipulandum-v0", participant=part, reference=rounded_rectangle(repetitions=1))
        g = GAINS_TABLE_I["high"]
        ctrl = CTCPD(env.unwrapped.dynamics, g.kp, g.kd, u_max=150.0)
        obs, _ = env.reset(seed=0)
        fs, done = [], False
        while not done:
            obs, _, term, trunc, info = env.step(ctrl.act(obs))
            fs.append(np.linalg.norm(info["human_force"] + part.passive_stiffness * (obs[:2] - part._rest)))
            done = term or trunc
        res[name] = np.array(fs)
    k = int(6.0 / 0.005)
    np.testing.assert_array_equal(res["base"][:k], res["step"][:k])
    assert res["step"][k + 200:].mean() < 0.95 * res["base"][k + 200:].mean()
    # the impedance itself scales with the capacity at once: stiffness probe after the step
    q = _quiet(surrogate_participant(), visual_delay=0.2, compensation=0.0)
    r0 = pc.stiffness_at_150ms(q, n_directions=4)
    r1 = pc.stiffness_at_150ms(with_change(q, "fatigue_step", 1.0, 0.5), n_directions=4)
    for k0, k1 in zip(r0["k_per_direction"], r1["k_per_direction"]):
        assert k1 - q.passive_stiffness == pytest.approx(0.5 * (k0 - q.passive_stiffness), rel=1e-9)


# ---------------------------------------------------------------- determinism, copy, pickling, validation
def _rollout_forces(p, seed, n=400):
    env = gym.make("rehyb/Manipulandum-v0", participant=p, reference=rounded_rectangle(repetitions=1))
    env.reset(seed=seed)
    return np.array([env.step(np.zeros(2))[4]["human_force"] for _ in range(n)]), env


def test_seeded_rollouts_are_deterministic_and_envs_pickle_mid_run():
    p = make_participants(2, seed=DEV_SEED)[1]
    a, env = _rollout_forces(p, 5)
    b, _ = _rollout_forces(p, 5)
    c, _ = _rollout_forces(p, 6)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-6
    assert make_participants(3, seed=DEV_SEED) == make_participants(3, seed=DEV_SEED)
    assert make_participants(3, seed=DEV_SEED) != make_participants(3, seed=DEV_SEED + 1)
    clone = pickle.loads(pickle.dumps(env.unwrapped))
    for _ in range(50):
        f1 = env.step(np.zeros(2))[4]["human_force"]
        f2 = clone.step(np.zeros(2))[4]["human_force"]
        np.testing.assert_array_equal(f1, f2)


def test_state_copy_is_independent_and_picklable():
    p = surrogate_participant()
    st = p.initial_state()
    rng = np.random.default_rng(0)
    q = np.array([0.15, 0.0])
    for k in range(100):
        p.interaction(q + [0.0, 0.001 * k], ZERO, q + [0.0, 0.002 * k], [0.0, 0.4], k * 0.005, 0.005, st, rng)
    assert isinstance(st, IntermittentState) and st.n_submovements > 0
    for other in (st.copy(), copy.deepcopy(st), pickle.loads(pickle.dumps(st))):
        r1 = np.random.default_rng(9)
        r2 = np.random.default_rng(9)
        s_a = st.copy()
        for k in range(100, 150):
            args = (q + [0.0, 0.001 * k], ZERO, q + [0.0, 0.002 * k], np.array([0.0, 0.4]), k * 0.005, 0.005)
            np.testing.assert_array_equal(p.interaction(*args, s_a, r1), p.interaction(*args, other, r2))
    assert st.copy().buffer is not st.buffer and st.copy().plan is not st.plan
    assert pickle.loads(pickle.dumps(p)) == p


def test_parameter_validation_names_the_parameter():
    for name, bad in [("stiffness", -1.0), ("visual_delay", float("nan")), ("stiffness_ratio", 0.5),
                      ("refractory", -0.1), ("deadzone", -0.01), ("noise_cv", 2.0), ("yield_rate", -1.0),
                      ("cocontraction_error", 0.0), ("max_force", 0.0), ("proprio_weight", 1.5)]:
        with pytest.raises(ValueError, match=name):
            IntermittentParticipant("x", **{name: bad})
    with pytest.raises(ValueError, match="rest_position"):
        IntermittentParticipant("x", rest_position=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="feedback"):
        IntermittentParticipant("x", feedback="none")
    with pytest.raises(ValueError, match="dof"):
        make_participants(2, dof=3)
    with pytest.raises(ValueError, match="dof"):
        surrogate_participant(dof=4)
    with pytest.raises(ValueError, match="model"):
        make_participants(2, model="newest")
    # NaN never enters the state: the call is rejected and the state is unchanged
    p = surrogate_participant()
    st = p.initial_state()
    rng = np.random.default_rng(0)
    q = np.array([0.1, 0.0])
    p.interaction(q, ZERO, q, ZERO, 0.0, 0.005, st, rng)
    before = pickle.dumps(st)
    with pytest.raises(ValueError, match="finite"):
        p.interaction(np.array([np.nan, 0.0]), ZERO, q, ZERO, 0.005, 0.005, st, rng)
    with pytest.raises(ValueError, match="finite"):
        p.interaction(q, ZERO, q, np.array([0.0, np.inf]), 0.005, 0.005, st, rng)
    assert pickle.dumps(st) == before
    with pytest.raises(ValueError, match="dt"):
        p.interaction(q, ZERO, q, ZERO, 0.0, 0.0, p.initial_state(), rng)


def test_defaults_and_legacy_variant_unchanged():
    """The default is the intermittent model; ``model="legacy"`` reproduces the previous draws
    (values recorded from the previous version of this module) and the previous class."""
    assert isinstance(make_participants(1)[0], IntermittentParticipant)
    assert isinstance(surrogate_participant(), IntermittentParticipant)
    assert surrogate_participant(model="legacy") == Participant("surrogate")
    leg = make_participants(9, seed=0, model="legacy")
    assert all(type(p) is Participant and p.model == "legacy" for p in leg)
    assert leg[0].vol_stiffness == pytest.approx(156.40636021678637, rel=1e-12)
    assert leg[0].radial_gain == pytest.approx(0.8373216486363969, rel=1e-12)
    assert leg[0].delay == pytest.approx(0.0644368944618665, rel=1e-12)
    assert leg[0].arm_mass == pytest.approx(2.1773108506826766, rel=1e-12)
    np.testing.assert_allclose(leg[0].rest_position, [-0.027971907907417534, -0.0052262842992227875], rtol=1e-12)
    imp = make_participants(3, seed=5, population="impaired", model="legacy")
    assert imp[1].vol_stiffness == pytest.approx(87.70732963070395, rel=1e-12)
    assert imp[1].spasticity_gain == pytest.approx(11.100694084592366, rel=1e-12)
    # every intermittent parameter of the factory lies in its documented range
    for p in make_participants(20, seed=DEV_SEED):
        assert 0.12 <= p.visual_delay <= 0.20 and 300 <= p.stiffness <= 700 and 1.5 <= p.stiffness_ratio <= 3.0
        assert 0.17 <= p.refractory <= 0.55 and 0.005 <= p.deadzone <= 0.009 and 0.03 <= p.damping_ratio <= 0.08


def test_interaction_is_cheap_enough_to_run_every_tick():
    """Not a timing assertion (benchmarks prove speed): the per-call cost helper returns a number."""
    us = pc.interaction_cost_us(surrogate_participant(), n=2000)
    assert math.isfinite(us) and us > 0
