"""Participant model and reference trajectories."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import rehyb_envs  # noqa: F401
from rehyb_envs.patients import (
    Participant,
    make_joint_participants,
    make_participants,
    no_participant,
    surrogate_participant,
)
from rehyb_envs.references import SineReference, rounded_rectangle, rounded_rectangle_path


def _fd_check(ref, times, h=1e-5, tol=1e-6):
    for t in times:
        q1, qd1, _ = ref(t + h)
        q0, qd0, _ = ref(t - h)
        _, qd, qdd = ref(t)
        np.testing.assert_allclose((q1 - q0) / (2 * h), qd, atol=tol)
        np.testing.assert_allclose((qd1 - qd0) / (2 * h), qdd, atol=tol)


def test_rounded_rectangle_geometry_and_derivatives():
    ref = rounded_rectangle()
    assert ref.fit_error < 1.5e-3  # Fourier curve within 1.5 mm of the exact rounded rectangle
    assert ref.repetitions == 5 and math.isclose(ref.duration, 5 * 10.0 + 1.0)
    _fd_check(ref, [0.3, 1.0, 1.9, 2.5, 7.3, 33.3])
    q, qd, qdd = ref(0.0)
    np.testing.assert_allclose(q, [0.15, 0.0], atol=1e-3)
    np.testing.assert_allclose(qd, 0.0, atol=1e-15)
    # after the ramp: periodic with the lap time, inside the workspace, constant speed ~ perimeter / lap
    np.testing.assert_allclose(ref(13.0)[0], ref(23.0)[0], atol=1e-12)
    qs, qds, _ = ref.sample(np.linspace(2.0, 12.0, 500))
    assert np.abs(qs).max() < 0.20
    perimeter = 2 * 0.2 + 2 * 0.1 + 2 * math.pi * 0.05
    np.testing.assert_allclose(np.linalg.norm(qds, axis=1).mean(), perimeter / 10.0, rtol=0.02)
    # vectorised sampling equals pointwise evaluation
    np.testing.assert_allclose(qs[17], ref(float(np.linspace(2.0, 12.0, 500)[17]))[0], atol=1e-14)
    with pytest.raises(ValueError, match="corner_radius"):
        rounded_rectangle_path(0.1, 0.1, 0.2)


def test_sine_reference():
    ref = SineReference(2, math.pi / 2, 1.0)
    q, qd, qdd = ref(0.7)
    np.testing.assert_allclose(q, math.pi / 2 * math.sin(0.7))
    np.testing.assert_allclose(qdd, -q)
    _fd_check(ref, [0.1, 2.0])


def test_exo_ellipse_reference_tracks_the_hand_ellipse():
    env = gym.make("rehyb/ExoArm4-v0", repetitions=1)
    u = env.unwrapped
    ref = u.reference
    assert ref.hand_error < 1e-6  # IK reached the ellipse
    hands = np.array([u.hand_position(ref(t)[0]) for t in np.linspace(2.0, 8.0, 60)])
    c = hands.mean(0)
    # an ellipse of semi-axes 0.10 (y) and 0.06 (z) in a plane of constant x, period 6 s
    np.testing.assert_allclose(hands[:, 0], hands[0, 0], atol=2e-3)
    np.testing.assert_allclose(((hands[:, 1] - c[1]) / 0.10) ** 2 + ((hands[:, 2] - c[2]) / 0.06) ** 2, 1.0, atol=0.05)
    np.testing.assert_allclose(ref(3.0)[0], ref(9.0)[0], atol=1e-12)
    _fd_check(ref, [0.5, 4.0], tol=1e-5)


def test_participant_factory_seeded_diverse_printable():
    a = make_participants(9, seed=0)
    b = make_participants(9, seed=0)
    c = make_participants(9, seed=1)
    assert a == b and a != c
    assert len({p.participant_id for p in a}) == 9
    ks = [p.stiffness for p in a]
    assert np.std(ks) > 50.0  # diverse arms
    assert np.std([p.vol_stiffness for p in make_participants(9, seed=0, model="legacy")]) > 10.0
    text = a[0].describe()
    assert "radial_gain" in text and "P01" in text and "intermittent" in text
    s = surrogate_participant()
    assert s.participant_id == "surrogate" and s.radial_gain == 1.0
    for model in ("intermittent", "legacy"):
        imp = make_participants(3, seed=0, population="impaired", model=model)
        assert min(p.spasticity_gain for p in imp) >= 10.0
    with pytest.raises(ValueError, match="radial_gain"):
        Participant("x", radial_gain=-1.0)
    with pytest.raises(ValueError, match="n must be"):
        make_participants(0)


def test_angle_only_feedback_biases_the_radius():
    p = Participant("x", radial_gain=0.8, proprio_weight=1.0)
    q, q_ref = np.array([0.1, 0.1]), np.array([0.0, 0.15])
    ph = p.perceived_position(q, q_ref)
    assert math.isclose(math.atan2(ph[1], ph[0]), math.atan2(q[1], q[0]))  # the angle is seen exactly
    assert math.isclose(np.linalg.norm(ph), 0.8 * np.linalg.norm(q))  # the radius is biased
    w0 = Participant("y", proprio_weight=0.0)
    assert math.isclose(np.linalg.norm(w0.perceived_position(q, q_ref)), 0.15)  # "I am at the target's radius"


def test_fatigue_and_spasticity_terms():
    p = Participant("x", fatigue_min=0.6, fatigue_time=100.0)
    assert p.fatigue(0.0) == 1.0 and math.isclose(p.fatigue(100.0), 0.6 + 0.4 * math.exp(-1))
    # passive + spastic only: f_i = K_p (q - rest) + B_p qd + k_s (qd - clip(qd, +-v_th))
    s = Participant("s", vol_stiffness=0.0, vol_damping=0.0, passive_stiffness=10.0, passive_damping=2.0,
                    spasticity_gain=30.0, spasticity_threshold=0.05, noise_std=0.0, delay=0.0, compensation=0.0,
                    feedback="full")
    st = s.initial_state()
    rng = np.random.default_rng(0)
    f = s.interaction(np.array([0.1, 0.0]), np.array([0.2, -0.01]), np.zeros(2), np.zeros(2), 0.0, 0.005, st, rng)
    np.testing.assert_allclose(f, [10 * 0.1 + 2 * 0.2 + 30 * 0.15, 2 * -0.01])
    assert np.all(no_participant().interaction(np.ones(2), np.ones(2), np.zeros(2), np.zeros(2), 0.0, 0.005,
                                               st, rng) == 0)


def test_learning_label_equals_true_human_force():
    """On the manipulandum (constant H, ZOH) u - H qdd = f_i + m_arm qdd exactly (paper 1 eq. (10))."""
    p = make_participants(1, seed=3)[0]
    env = gym.make("rehyb/Manipulandum-v0", participant=p)
    u = env.unwrapped
    H = np.diag([8.0, 2.0])
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.uniform(-5, 5, 2)
        obs, _, term, _, info = env.step(a)
        label = info["u"] - H @ info["qdd"]
        np.testing.assert_allclose(label, info["human_force"] + p.arm_mass * info["qdd"], rtol=1e-9, atol=1e-9)
        assert not term
    assert u.model.body_mass[u.model.body("human_arm").id] == p.arm_mass


def test_low_gain_can_fail_high_gain_does_not():
    """Workspace limit = failure: a participant who underestimates their radius by 35 % pushes
    outward to r_ref / 0.65 > 0.20 m under low gains, and the run ends as a failure; with Table I
    high gains the device holds the same participant on the reference."""
    from rehyb_torch.control import CTCPD, GAINS_TABLE_I

    p = Participant("outward", radial_gain=0.65, proprio_weight=1.0, passive_stiffness=5.0, drift_std=0.0)
    outcomes = {}
    for name in ("low", "high"):
        env = gym.make("rehyb/Manipulandum-v0", participant=p)
        u = env.unwrapped
        g = GAINS_TABLE_I[name]
        ctrl = CTCPD(u.dynamics, g.kp, g.kd, u_max=150.0)
        obs, _ = env.reset(seed=0)
        done, steps = False, 0
        while not done and steps < 3000:
            obs, r, term, trunc, info = env.step(ctrl.act(obs))
            done, steps = term or trunc, steps + 1
        outcomes[name] = (info["failure"], float(np.abs(obs[:2]).max()))
    assert outcomes["high"][0] is False and outcomes["high"][1] < 0.2
    assert outcomes["low"][0] is True and outcomes["low"][1] >= 0.2


def test_joint_space_participants_on_the_exo_arm():
    """Joint-space participants perturb the exo arm; feedback linearisation without a model of
    the human then tracks worse than without a human, impaired (spastic, stiffer) worse still."""
    from rehyb_torch.control import FeedbackLinearization

    ps = make_joint_participants(3, dof=4, seed=0)
    assert len({p.vol_stiffness for p in ps}) == 3 and all(p.feedback == "full" and p.arm_mass == 0 for p in ps)
    imp = make_joint_participants(3, dof=4, seed=0, population="impaired")
    assert min(p.passive_stiffness for p in imp) >= 2.0 > max(p.passive_stiffness for p in ps)

    def err(p):
        env = gym.make("rehyb/ExoArm4-v0", participant=p, repetitions=1, control_rate=500.0)
        u = env.unwrapped
        ctrl = FeedbackLinearization(u.dynamics, 100.0, 1.0, u_max=u.u_max)
        obs, _ = env.reset(seed=0)
        e, done = [], False
        while not done:
            obs, _, term, trunc, info = env.step(ctrl.act(obs))
            e.append(info["tracking_error"])
            done = term or trunc
        assert not info["failure"]
        return float(np.mean(e[1000:]))

    base, healthy, impaired = err(None), err(ps[0]), err(imp[0])
    assert base < healthy < impaired
