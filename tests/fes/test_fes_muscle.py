"""Hidden FES muscle model (envs/fes_muscle.py) against closed forms and a scipy ODE oracle."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rehyb_envs.fes_muscle import (
    FESMuscle,
    MuscleParams,
    force_length,
    force_velocity,
    recruitment,
    sample_muscle_params,
)


def test_recruitment_veltink_closed_form() -> None:
    p = MuscleParams()
    qf = (0.1 * p.freq) ** 2 / (1 + (0.1 * p.freq) ** 2)
    I = np.array([0.0, p.I_thr, 0.5 * (p.I_thr + p.I_sat), p.I_sat, 100.0])
    np.testing.assert_allclose(recruitment(I, p), np.array([0.0, 0.0, 0.5, 1.0, 1.0]) * qf, rtol=0, atol=1e-15)


def test_de_groote_multipliers() -> None:
    # both multipliers are ~1 at the optimum (De Groote 2016 normalisation)
    assert abs(float(force_length(1.0)) - 1.0) < 2e-3
    assert abs(float(force_velocity(0.0)) - 1.0) < 3e-3
    l = np.linspace(0.4, 1.6, 1201)
    assert 0.95 < l[np.argmax(force_length(l))] < 1.1
    v = np.linspace(-1.0, 1.0, 201)
    fv = force_velocity(v)
    assert np.all(np.diff(fv) > 0)  # shortening (v < 0) weakens, lengthening strengthens
    assert float(force_velocity(-1.0)) < 0.05


def test_activation_and_fatigue_match_ode_oracle() -> None:
    p = MuscleParams()
    m = FESMuscle(p)
    dt = 1e-3
    T = 20.0

    def stim(t: float) -> float:  # a staircase above threshold, changing every 2 s
        return 25.0 + 5.0 * (int(t // 2.0) % 4)

    for k in range(int(T / dt)):
        m.step(stim(k * dt), dt)

    def rhs(t: float, s: np.ndarray) -> list[float]:
        a, mu = s
        u = float(recruitment(stim(t), p))
        lam = p.fatigue_lambda
        return [(u - a) / p.T_a, (p.mu_min - mu) * a * lam / p.T_fat + (1 - mu) * (1 - a * lam) / p.T_rec]

    sol = solve_ivp(rhs, (0.0, T), [0.0, 1.0], method="LSODA", rtol=1e-10, atol=1e-12, max_step=1e-3)
    a_ref, mu_ref = sol.y[:, -1]
    assert abs(m.a - a_ref) < 1e-6
    assert abs(m.mu - mu_ref) < 1e-6
    assert m.mu < 0.97  # it fatigues


def test_activation_step_response_exact() -> None:
    p = MuscleParams()
    m = FESMuscle(p)
    for _ in range(500):
        m.step(40.0, 1e-3)
    u = float(recruitment(40.0, p))
    assert abs(m.a - u * (1 - math.exp(-0.5 / p.T_a))) < 1e-12


def test_static_map_is_steady_state_torque() -> None:
    m = FESMuscle()
    for _ in range(5000):  # hold 35 mA for 5 s (activation converged)
        m.step(35.0, 1e-3)
    q, qd = 0.9, 0.3
    assert abs(m.torque(q, qd) - float(m.static_map(q, qd, 35.0))) < 1e-6
    # scalar fast path equals the vectorised formula
    assert abs(m.torque(q, qd) - float(m.a * m.mu * m.active_multiplier(q, qd) + m.passive_torque(q, qd))) < 1e-12
    # fatigue scales the active part only
    full = m.static_map(q, qd, 35.0, mu=1.0) - m.passive_torque(q, qd)
    half = m.static_map(q, qd, 35.0, mu=0.5) - m.passive_torque(q, qd)
    assert abs(float(half) - 0.5 * float(full)) < 1e-12


def test_params_validation_and_sampling() -> None:
    with pytest.raises(ValueError, match="I_thr"):
        FESMuscle(replace(MuscleParams(), I_thr=70.0))
    with pytest.raises(ValueError, match="mu_min"):
        FESMuscle(replace(MuscleParams(), mu_min=1.5))
    with pytest.raises(ValueError, match="T_fat"):
        FESMuscle(replace(MuscleParams(), T_fat=float("nan")))
    a, b = sample_muscle_params(3), sample_muscle_params(3)
    assert a == b and a != sample_muscle_params(4)
    a.validate()
