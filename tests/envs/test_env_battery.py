"""One battery over every registered rehyb environment (gymnasium + SB3 checkers, seeding,
pickling, bad actions, termination)."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import rehyb_envs

# kwargs that make an episode end within a few hundred steps (for the termination checks)
SHORT = {
    "rehyb/Manipulandum-v0": {},
    "rehyb/TwoLinkArm-v0": {"duration": 0.2},
    "rehyb/ExoArm4-v0": {"repetitions": 1, "control_rate": 100.0},
    "rehyb/FESElbow-v0": {"session_duration": 1.0},
}
IDS = list(rehyb_envs.ENV_IDS)


def test_expected_ids_registered():
    for i in ("rehyb/Manipulandum-v0", "rehyb/TwoLinkArm-v0", "rehyb/ExoArm4-v0"):
        assert i in IDS and i in gym.registry


def _rollout(env_id: str, seed: int, n: int, **kw) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    env = gym.make(env_id, **kw)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    obs_l, rew_l, infos = [obs], [], []
    for _ in range(n):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        obs_l.append(obs)
        rew_l.append(r)
        infos.append(info)
        if term or trunc:
            break
    env.close()
    return np.array(obs_l), np.array(rew_l), infos


@pytest.mark.parametrize("env_id", IDS)
def test_checkers(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # infinite obs bounds / non-[-1, 1] action box are documented
        gym_check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(gym.make(env_id).unwrapped, warn=False)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert type(r) is float and type(term) is bool and type(trunc) is bool
    for key in ("tracking_error", "control_norm", "participant_id", "failure", "q_ref", "qd_ref", "qdd_ref", "qdd"):
        assert key in info, key
    assert np.isfinite(info["tracking_error"]) and info["tracking_error"] >= 0


@pytest.mark.parametrize("env_id", IDS)
def test_seeded_rollouts_equal(env_id):
    a = _rollout(env_id, 3, 60)
    b = _rollout(env_id, 3, 60)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    c = _rollout(env_id, 4, 60)
    assert not np.array_equal(a[0], c[0])  # another seed -> other random actions / noise


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_mid_episode(env_id):
    env = gym.make(env_id)
    env.reset(seed=1)
    env.action_space.seed(1)
    for _ in range(5):
        env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    acts = [env.action_space.sample() for _ in range(10)]
    for a in acts:
        o1, r1, *_ = env.step(a)
        o2, r2, *_ = clone.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2


@pytest.mark.parametrize("env_id", IDS)
def test_bad_actions(env_id):
    env = gym.make(env_id)
    ref = gym.make(env_id)
    env.reset(seed=2)
    ref.reset(seed=2)
    shape = env.action_space.shape
    for bad in (np.full(shape, np.nan), np.full(shape, np.inf), np.full(shape, -np.inf)):
        with pytest.raises(ValueError):
            env.step(bad)
    with pytest.raises(ValueError):
        env.step(np.zeros((shape[0] + 1,)))
    # the rejected actions changed nothing: env and ref stay in lockstep
    a = env.action_space.sample()
    o1, *_ = env.step(a)
    o2, *_ = ref.step(a)
    np.testing.assert_array_equal(o1, o2)
    # out of bounds -> clipped to the box, flagged in info
    big = env.action_space.high.astype(np.float64) * 10.0
    o1, r1, _, _, i1 = env.step(big)
    o2, r2, _, _, i2 = ref.step(env.action_space.high)
    np.testing.assert_array_equal(o1, o2)
    assert i1["action_clipped"] and not i2["action_clipped"]


@pytest.mark.parametrize("env_id", IDS)
def test_step_after_end_raises(env_id):
    env = gym.make(env_id, **SHORT.get(env_id, {}))
    env.reset(seed=0)
    a = env.action_space.high  # max effort: the manipulandum hits its workspace limit
    for _ in range(20000):
        _, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    assert term or trunc
    with pytest.raises(RuntimeError):
        env.step(a)
    env.reset(seed=0)  # a reset makes it usable again
    env.step(env.action_space.low)


@pytest.mark.parametrize("env_id", IDS)
def test_render_rgb_array(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 50
    assert img.std() > 0  # something was drawn
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_float32_observations(env_id):
    env = gym.make(env_id, obs_dtype=np.float32)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
