"""FESElbowEnv: gymnasium/SB3 checkers, seeding, pickling, bad actions, MuJoCo dynamics oracle."""

from __future__ import annotations

import pickle
import warnings

import mujoco
import numpy as np
import pytest
import torch

from rehyb_envs.fes_elbow import FESElbowEnv
from rehyb_torch.fes import ElbowDynamics


def _rollout(env: FESElbowEnv, seed: int, n: int = 150) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for k in range(n):
        obs, r, te, tr, info = env.step(np.array([25.0 + 15.0 * np.sin(0.05 * k)], dtype=np.float32))
        out.append(np.concatenate([obs, [r, info["qdd"]]]))
    return np.concatenate(out)


def test_checkers_pass() -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the [0, stim_max] action box is physical, not [-1, 1]
        check_env(FESElbowEnv(session_duration=2.0, render_mode="rgb_array"), skip_render_check=False)
        sb3_check_env(FESElbowEnv(session_duration=2.0), warn=False)


def test_seeded_rollouts_equal_and_seed_matters() -> None:
    a, b = FESElbowEnv(session_duration=5.0), FESElbowEnv(session_duration=5.0)
    np.testing.assert_array_equal(_rollout(a, 7), _rollout(b, 7))
    assert not np.array_equal(_rollout(a, 7), _rollout(a, 8))


def test_pickle_mid_episode_continues_identically() -> None:
    env = FESElbowEnv(session_duration=5.0)
    env.reset(seed=3)
    for _ in range(20):
        env.step(np.array([35.0]))
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(20):
        o1, r1, *_ = env.step(np.array([38.0]))
        o2, r2, *_ = clone.step(np.array([38.0]))
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2
    assert clone.muscle_state() == env.muscle_state()


def test_bad_actions() -> None:
    env = FESElbowEnv(session_duration=0.1)
    env.reset(seed=0)
    env.step(np.array([30.0]))
    before = (env.data.qpos.copy(), env.data.qvel.copy(), env.time, env.muscle_state())
    for bad, match in ((np.array([np.nan]), "finite"), (np.array([np.inf]), "finite"),
                       (np.array([1.0, 2.0]), "shape"), (np.array(3.0), "shape")):
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    after = (env.data.qpos.copy(), env.data.qvel.copy(), env.time, env.muscle_state())
    np.testing.assert_array_equal(before[0], after[0])
    assert before[2:] == after[2:]
    _, _, _, _, info = env.step(np.array([500.0]))
    assert info["action_clipped"] and info["stimulation"] == env.stim_max
    _, _, _, tr, info = env.step(np.array([-5.0]))
    assert info["action_clipped"] and info["stimulation"] == 0.0
    while not tr:
        _, _, _, tr, _ = env.step(np.array([0.0]))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.0]))
    with pytest.raises(ValueError, match="control_rate"):
        FESElbowEnv(control_rate=300.0)
    with pytest.raises(ValueError, match="joint range"):
        FESElbowEnv(ref_amplitude=2.0)


def test_observation_layout_and_no_hidden_state() -> None:
    env = FESElbowEnv(obs_noise=(0.0, 0.0), qdd_noise=0.0)
    obs, info = env.reset(seed=0)
    assert obs.shape == (7,) and env.observation_space.contains(obs)
    obs, _, _, _, info = env.step(np.array([40.0]))
    q_ref, qd_ref, qdd_ref = env.reference(env.time)
    np.testing.assert_allclose(obs[2:5], [q_ref, qd_ref, qdd_ref])
    assert obs[5] == pytest.approx(env.dt) and obs[6] == 40.0
    assert info["tracking_error"] == pytest.approx(abs(obs[0] - q_ref))
    # fatigue changes the map but is not observed: obs is the same with a different hidden mu
    env2 = FESElbowEnv(obs_noise=(0.0, 0.0), qdd_noise=0.0)
    env2.reset(seed=0)
    env2.muscle.mu = 0.5
    assert env2._observe().shape == obs.shape
    assert env.true_map(1.0, 0.0, 40.0, mu=0.5) < env.true_map(1.0, 0.0, 40.0, mu=1.0)
    img = FESElbowEnv(render_mode="rgb_array")
    img.reset(seed=0)
    frame = img.render()
    assert frame is not None and frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


def test_elbow_dynamics_mjcf_model_matches_mujoco_pinocchio_and_closed_form() -> None:
    """env.dynamics (the MJCF through load_dynamics' Pinocchio fast path), the MuJoCo and torch
    backends, MuJoCo's own mj_inverse / mj_fullM, Pinocchio's own MJCF parser and the closed form
    H = I_com + m lc^2, g = m g0 lc sin q agree to 1e-10."""
    import pinocchio as pin

    from rehyb_torch.dynamics import load_dynamics
    from rehyb_torch.dynamics.fast import PinocchioDynamics
    from rehyb_torch.fes import elbow_inverse_dynamics

    env = FESElbowEnv()
    dyn = env.dynamics
    assert isinstance(dyn, PinocchioDynamics) and dyn.dof == 1
    from rehyb_envs.fes_elbow import _ASSET

    mjb, trb = load_dynamics(_ASSET, "mujoco"), load_dynamics(_ASSET, "torch")
    pm = pin.buildModelFromMJCF(_ASSET)
    pd = pm.createData()
    closed = ElbowDynamics()  # Winter's numbers, written independently of the MJCF
    m, d = env.model, mujoco.MjData(env.model)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, qd, qdd = rng.uniform(0.0, 2.5), rng.uniform(-3, 3), rng.uniform(-20, 20)
        d.qpos[0], d.qvel[0], d.qacc[0] = q, qd, qdd
        mujoco.mj_inverse(m, d)
        M = np.zeros((1, 1))
        mujoco.mj_fullM(m, M, d.qM)
        tq, tqd, tqdd = (torch.tensor(v, dtype=torch.float64) for v in (q, qd, qdd))
        ref_tau = float(d.qfrc_inverse[0])  # the joint limit is not active inside the range
        pin_tau = float(pin.rnea(pm, pd, np.array([q]), np.array([qd]), np.array([qdd]))[0])
        closed_tau = float(closed.inverse_dynamics(tq, tqd, tqdd))
        H_closed = float(closed.inertia(tq))
        for tau in (float(dyn.inverse_dynamics_np([q], [qd], [qdd])[0]), float(mjb.inverse_dynamics_np([q], [qd], [qdd])[0]),
                    float(trb.inverse_dynamics(tq.reshape(1), tqd.reshape(1), tqdd.reshape(1))[0]),
                    float(elbow_inverse_dynamics(dyn, q, qd, qdd)), float(elbow_inverse_dynamics(closed, tq, tqd, tqdd)),
                    pin_tau, closed_tau):
            assert tau == pytest.approx(ref_tau, rel=1e-10, abs=1e-12)
        for H in (float(dyn.inertia_np([q])[0, 0]), float(dyn.inertia(tq.reshape(1))[0, 0]), H_closed):
            assert H == pytest.approx(M[0, 0], rel=1e-10)
        assert float(dyn.gravity_np([q])[0]) == pytest.approx(float(closed.gravity_torque(tq)), rel=1e-10, abs=1e-12)
        assert float(dyn.coriolis_np([q], [qd])[0, 0]) == 0.0  # a single hinge has no velocity product
    # the anthropometric numbers (Winter): I about the elbow = 0.022 + 1.54 * 0.174^2
    assert float(dyn.inertia_np([0.0])[0, 0]) == pytest.approx(0.022 + 1.54 * 0.174**2, rel=1e-12)
    # the closed form is dtype agnostic
    d32 = ElbowDynamics(dtype=torch.float32)
    assert d32.gravity_torque(torch.tensor([0.5], dtype=torch.float32)).dtype == torch.float32
    # the 1-DoF evaluator names the bad argument
    with pytest.raises(ValueError, match="qd"):
        elbow_inverse_dynamics(dyn, 0.1, float("nan"), 0.0)


def test_measured_acceleration_is_muscle_forward_dynamics() -> None:
    env = FESElbowEnv(obs_noise=(0.0, 0.0), qdd_noise=0.0)
    env.reset(seed=0)
    for _ in range(10):
        obs, _, _, _, info = env.step(np.array([42.0]))
    q, qd = float(env.data.qpos[0]), float(env.data.qvel[0])
    tau_muscle = env.muscle.torque(q, qd)
    dyn = env.dynamics
    expected = dyn.forward_dynamics(*(torch.tensor([v], dtype=torch.float64) for v in (q, qd, tau_muscle)))
    assert info["qdd"] == pytest.approx(float(expected[0]), rel=1e-9, abs=1e-9)
