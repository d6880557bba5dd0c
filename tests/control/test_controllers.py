"""Controllers: CTC + PD + feedforward (paper 1 eqs. (13)-(15)), feedback linearisation (paper 3
eq. (19)), saturation and Table I; checked against closed forms and closed-loop error dynamics."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg
import torch

import rehyb_envs  # noqa: F401
from rehyb_envs.patients import no_participant
from rehyb_envs.references import Reference
from rehyb_envs.two_link_arm import TWO_LINK_PARAMS
from rehyb_torch.control import CTCPD, GAINS_TABLE_I, FeedbackLinearization, PDGains, saturate
from rehyb_torch.dynamics import PlanarTwoLink

F64 = torch.float64


class ConstantReference(Reference):
    def __init__(self, q: np.ndarray, duration: float = 2.0) -> None:
        self.dof, self.duration, self._q = len(q), duration, np.asarray(q, dtype=np.float64)

    def __call__(self, t: float):
        z = np.zeros(self.dof)
        return self._q.copy(), z, z.copy()


class Linear:
    """A stand-in learned model: predict(x) -> (x @ W, var)."""

    def __init__(self, W: torch.Tensor) -> None:
        self.W = W

    def predict(self, x: torch.Tensor):
        m = x @ self.W
        return m, torch.ones_like(m)


def test_table_I():
    assert GAINS_TABLE_I["low"] == PDGains(1.0, 0.1)
    assert GAINS_TABLE_I["high"] == PDGains(600.0, 60.0)
    assert GAINS_TABLE_I["gp"] == PDGains(1.0, 0.1)
    assert GAINS_TABLE_I["tuned"] == PDGains(35.0, 3.5)
    with pytest.raises(ValueError):
        PDGains(-1.0, 0.0)


def test_ctcpd_formula_against_closed_form():
    dyn = PlanarTwoLink(TWO_LINK_PARAMS)
    g = torch.Generator().manual_seed(0)
    q, qd, qr, qdr, qddr = (torch.randn(7, 2, generator=g, dtype=F64) for _ in range(5))
    Kp = torch.tensor([[30.0, 2.0], [1.0, 20.0]], dtype=F64)
    ctrl = CTCPD(dyn, Kp, [3.0, 4.0], dof=2)
    u = ctrl(q, qd, qr, qdr, qddr)
    H, C, gq = dyn.inertia(q), dyn.coriolis(q, qd), dyn.gravity(q)
    expect = (H @ qddr[..., None] + C @ qdr[..., None]).squeeze(-1) + gq
    expect = expect - (Kp @ (q - qr)[..., None]).squeeze(-1) - torch.tensor([3.0, 4.0], dtype=F64) * (qd - qdr)
    torch.testing.assert_close(u, expect)
    # learned feedforward, eq. (13): adds mu(x) with x = [q, qd, qdd_ref]
    W = torch.randn(6, 2, generator=g, dtype=F64)
    ff = CTCPD(dyn, Kp, [3.0, 4.0], feedforward=Linear(W), dof=2)
    torch.testing.assert_close(ff(q, qd, qr, qdr, qddr), expect + torch.cat([q, qd, qddr], -1) @ W)
    # saturation
    sat = CTCPD(dyn, Kp, [3.0, 4.0], u_max=[1.0, 2.0], dof=2)(q, qd, qr, qdr, qddr)
    assert bool((sat.abs() <= torch.tensor([1.0, 2.0], dtype=F64) + 1e-15).all())
    torch.testing.assert_close(sat, saturate(expect, torch.tensor([1.0, 2.0], dtype=F64)))


@pytest.mark.parametrize("env_id,kw", [("rehyb/TwoLinkArm-v0", {}), ("rehyb/ExoArm4-v0", {})])
def test_numpy_fast_path_equals_torch(env_id, kw):
    env = gym.make(env_id, **kw)
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(3):
        obs, *_ = env.step(env.action_space.sample() * 0.1)
    d = u.dof
    W = torch.randn(3 * d, d, generator=torch.Generator().manual_seed(1), dtype=F64)
    for ctrl in (CTCPD(u.dynamics, 35.0, 3.5, u_max=u.u_max), CTCPD(u.dynamics, 35.0, 3.5, feedforward=Linear(W)),
                 FeedbackLinearization(u.dynamics, 400.0, 1.0), FeedbackLinearization(u.dynamics, 50.0, 2.0,
                                                                                      model=Linear(W[: 2 * d]))):
        fast = ctrl.act(obs)
        split = [torch.from_numpy(np.ascontiguousarray(obs[i * d:(i + 1) * d])) for i in range(5)]
        with torch.no_grad():
            slow = ctrl(*split).numpy()
        np.testing.assert_allclose(fast, slow, rtol=1e-10, atol=1e-10)
        a, _ = ctrl.predict(obs)
        assert a.dtype == np.float32 and a.shape == (d,)


def _propagate(A: np.ndarray, x0: np.ndarray, dt: float, n: int) -> np.ndarray:
    """Exact solution of x' = A x on the grid k dt (matrix exponential), first component [n]."""
    Phi = scipy.linalg.expm(A * dt)
    out, x = [], np.asarray(x0, dtype=np.float64)
    for _ in range(n):
        out.append(x[0])
        x = Phi @ x
    return np.array(out)


def _linear_error_solution(M: float, kp: float, kd: float, e0: float, ed0: float, t: np.ndarray) -> np.ndarray:
    A = np.array([[0.0, 1.0], [-kp / M, -kd / M]])
    return _propagate(A, np.array([e0, ed0]), float(t[1] - t[0]), len(t))


@pytest.mark.parametrize("gains", ["tuned", "high"])
def test_manipulandum_closed_loop_matches_linear_error_dynamics(gains):
    """No human, H = diag(8, 2), C = g = 0: CTC + PD gives M e'' + k_d e' + k_p e = 0 per axis."""
    target = np.array([0.05, -0.03])
    env = gym.make("rehyb/Manipulandum-v0", participant=no_participant(), reference=ConstantReference(target))
    u = env.unwrapped
    gk = GAINS_TABLE_I[gains]
    ctrl = CTCPD(u.dynamics, gk.kp, gk.kd, u_max=150.0)
    obs, _ = env.reset(seed=0, options={"q0": np.zeros(2)})
    qs, ts = [obs[:2]], [0.0]
    for _ in range(300):  # 1.5 s
        obs, _, term, trunc, _ = env.step(ctrl.act(obs))
        qs.append(obs[:2])
        ts.append(obs[-1])
    qs, ts = np.array(qs), np.array(ts)
    for axis, M in ((0, 8.0), (1, 2.0)):
        e = qs[:, axis] - target[axis]
        oracle = _linear_error_solution(M, gk.kp, gk.kd, -target[axis], 0.0, ts)
        assert np.max(np.abs(e - oracle)) < 0.03 * abs(target[axis]), axis


def test_feedback_linearization_error_dynamics_on_two_link():
    """Exact model: u = H (nu + qdd_ref) + C qd + g gives e'' + k_c e' + k_c lambda e = 0."""
    env = gym.make("rehyb/TwoLinkArm-v0", duration=2.0)
    u = env.unwrapped
    kc, lam = 50.0, 2.0
    ctrl = FeedbackLinearization(u.dynamics, kc, lam, u_max=u.u_max)
    e0 = np.array([0.05, -0.08])  # start off the reference, at the reference velocity (no saturation)
    obs, _ = env.reset(seed=0, options={"q0": e0, "qd0": np.full(2, math.pi / 2)})
    es, ts = [obs[:2] - obs[4:6]], [0.0]
    done = False
    while not done:
        obs, _, term, trunc, _ = env.step(ctrl.act(obs))
        done = term or trunc
        es.append(obs[:2] - obs[4:6])
        ts.append(obs[-1])
    es, ts = np.array(es), np.array(ts)
    A = np.array([[0.0, 1.0], [-kc * lam, -kc]])
    for j in range(2):
        oracle = _propagate(A, np.array([e0[j], 0.0]), u.dt, len(ts))
        assert np.max(np.abs(es[:, j] - oracle)) < 0.03 * abs(e0[j]), j
        assert abs(es[-1, j]) < 0.1 * abs(e0[j])  # and it did converge


def test_feedforward_compensates_a_known_disturbance():
    """A feedforward equal to the true extra torque restores the nominal tracking (eq. (13))."""
    from rehyb_envs.patients import Participant

    # a purely passive joint-space 'participant': f_i = K_p q + B_p qd (no noise, no volition)
    p = Participant("passive", vol_stiffness=0.0, vol_damping=0.0, passive_stiffness=20.0, passive_damping=3.0,
                    rest_position=(0.0, 0.0), spasticity_gain=0.0, noise_std=0.0, delay=0.0, compensation=0.0,
                    feedback="full")
    W = torch.zeros(6, 2, dtype=F64)
    W[0, 0] = W[1, 1] = 20.0
    W[2, 0] = W[3, 1] = 3.0

    def run(ff):
        env = gym.make("rehyb/TwoLinkArm-v0", participant=p, duration=3.0)
        u = env.unwrapped
        ctrl = CTCPD(u.dynamics, 10.0, 10.0, feedforward=ff, u_max=u.u_max)
        obs, _ = env.reset(seed=0)
        err, done = [], False
        while not done:
            obs, _, term, trunc, info = env.step(ctrl.act(obs))
            err.append(info["tracking_error"])
            done = term or trunc
        return float(np.mean(err))

    base = gym.make("rehyb/TwoLinkArm-v0", duration=3.0)
    ctrl = CTCPD(base.unwrapped.dynamics, 10.0, 10.0, u_max=100.0)
    obs, _ = base.reset(seed=0)
    nominal, done = [], False
    while not done:
        obs, _, term, trunc, info = base.step(ctrl.act(obs))
        nominal.append(info["tracking_error"])
        done = term or trunc
    with_ff, without = run(Linear(W)), run(None)
    assert without > 1.3 * float(np.mean(nominal))
    assert abs(with_ff - float(np.mean(nominal))) < 0.02 * float(np.mean(nominal))


def test_float32_controller_on_float64_model():
    from rehyb_envs.base import ASSETS
    from rehyb_torch.dynamics import ChainDynamics

    dyn = ChainDynamics.from_xml_path(f"{ASSETS}/two_link_arm.xml")
    g = torch.Generator().manual_seed(3)
    x = [torch.randn(4, 2, generator=g, dtype=F64) for _ in range(5)]
    u64 = CTCPD(dyn, 35.0, 3.5)(*x)
    u32 = CTCPD(dyn, 35.0, 3.5).float()(*(v.float() for v in x))
    assert u32.dtype == torch.float32
    torch.testing.assert_close(u32.double(), u64, rtol=1e-5, atol=1e-4)


def test_state_dict_and_bad_input():
    dyn = PlanarTwoLink(TWO_LINK_PARAMS)
    a = CTCPD(dyn, 35.0, 3.5, u_max=10.0, dof=2)
    b = CTCPD(dyn, 1.0, 0.1, u_max=10.0, dof=2)
    import io

    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b.load_state_dict(torch.load(buf, weights_only=True))
    torch.testing.assert_close(b.Kp, a.Kp)
    torch.testing.assert_close(b.Kd, a.Kd)
    x = [torch.full((2,), 0.1 * i, dtype=F64) for i in range(5)]
    torch.testing.assert_close(b(*x), a(*x))
    with pytest.raises(ValueError, match="kp"):
        CTCPD(dyn, torch.ones(3), 1.0, dof=2)
    with pytest.raises(ValueError, match="feedforward"):
        CTCPD(dyn, 1.0, 1.0, feedforward=object(), dof=2)
    with pytest.raises(ValueError, match="q must have shape"):
        a(torch.zeros(3, dtype=F64), *(torch.zeros(2, dtype=F64) for _ in range(4)))
    with pytest.raises(ValueError, match="kc"):
        FeedbackLinearization(dyn, kc=0.0, dof=2)
    with pytest.raises(ValueError, match="obs"):
        a.act(np.zeros(5))
