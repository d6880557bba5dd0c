"""Reward ordering (failed < completed), registered episode lengths, EnvSpec JSON round trips and
input validation of reset options and actions, on every registered env id."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec

import rehyb_envs
from rehyb_envs.wrappers import ctc_pd_base

IDS = list(rehyb_envs.ENV_IDS)
SHORT = {  # short runs that still let the crash policy fail where the env has a safety limit
    "rehyb/Manipulandum-v0": {"repetitions": 1, "lap_time": 10.0},  # the task's lap; at 4 s the default participant outpaces CTC + tuned PD
    "rehyb/TwoLinkArm-v0": {"duration": 1.0},
    "rehyb/ExoArm4-v0": {"repetitions": 1, "control_rate": 100.0},
    "rehyb/FESElbow-v0": {"session_duration": 4.0},
}
HAS_FAILURE = {"rehyb/Manipulandum-v0", "rehyb/ExoArm4-v0"}


def _sane(env_id: str, env):
    if env_id == "rehyb/FESElbow-v0":
        from rehyb_torch.fes.controller import PIDStimController

        pid = PIDStimController(dt=env.unwrapped.dt, stim_max=env.unwrapped.stim_max)
        return lambda obs, info: np.array([pid.step(obs, info["qdd"])[0]])
    c = ctc_pd_base(env, "tuned")
    return lambda obs, info: c.act(obs)


def _run(env, act, seed=0):
    obs, info = env.reset(seed=seed)
    ret, n, rewards, infos = 0.0, 0, [], []
    while True:
        obs, r, term, trunc, info = env.step(act(obs, info))
        ret += r
        n += 1
        rewards.append(r)
        infos.append(info)
        if term or trunc:
            return ret, term, n, rewards, infos


@pytest.mark.parametrize("env_id", IDS)
def test_crash_policy_scores_below_ctc_tuned_pd(env_id):
    env = rehyb_envs.make(env_id, **SHORT[env_id])
    high = env.action_space.high.astype(np.float64)
    r_crash, failed, n_crash, rewards, infos = _run(env, lambda o, i: high)
    r_sane, sane_failed, n_sane, _, _ = _run(env, _sane(env_id, env))
    assert not sane_failed and n_sane == env.unwrapped.max_episode_steps
    assert r_crash < r_sane
    if env_id in HAS_FAILURE:
        u = env.unwrapped
        assert failed and infos[-1]["failure"] and n_crash < u.max_episode_steps
        # the bound of the reward definition: a failed run returns <= -failure_penalty, a completed one >= 0
        assert r_crash <= -u.failure_penalty < 0 <= r_sane
        assert infos[-1]["reward_failure"] == pytest.approx(-(u.failure_penalty + u.max_episode_steps * u.step_cost_max))
        # every step before the failure pays within [0, c_max]; the info terms add up to the reward
        for r, i in zip(rewards[:-1], infos[:-1]):
            assert 0.0 <= r <= u.step_cost_max + 1e-12
        for r, i in zip(rewards, infos):
            parts = i["reward_alive"] + i["reward_tracking"] + i["reward_effort"] + i["reward_failure"]
            assert r == pytest.approx(parts, rel=1e-12, abs=1e-9)


def test_reward_bound_holds_for_random_policies():
    # a failed run scores below every completed run whatever the policy: random full-scale actions
    env = rehyb_envs.make("rehyb/Manipulandum-v0", repetitions=1, lap_time=2.0)
    u = env.unwrapped
    rng = np.random.default_rng(0)
    for seed in range(3):
        ret, failed, n, rewards, _ = _run(env, lambda o, i: rng.uniform(-1, 1, 2) * u.u_max * 0.5, seed=seed)
        if failed:
            assert ret <= -u.failure_penalty
        else:
            assert ret >= 0 and n == u.max_episode_steps
        assert all(r >= 0 for r in rewards[:-1])


@pytest.mark.parametrize("env_id", IDS)
def test_max_episode_steps_registered(env_id):
    spec = gym.spec(env_id)
    assert spec.max_episode_steps == rehyb_envs.MAX_EPISODE_STEPS[env_id]
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == env.unwrapped.max_episode_steps == spec.max_episode_steps
    # rehyb_envs.make sizes the TimeLimit to the configured episode: it never cuts a run short
    e2 = rehyb_envs.make(env_id, **SHORT[env_id])
    assert e2.spec.max_episode_steps == e2.unwrapped.max_episode_steps
    if env_id in ("rehyb/TwoLinkArm-v0", "rehyb/FESElbow-v0"):  # cheap runs: the run ends exactly at N
        _, _, n, _, _ = _run(e2, _sane(env_id, e2))
        assert n == e2.unwrapped.max_episode_steps


def test_longer_configuration_gets_longer_time_limit():
    e = rehyb_envs.make("rehyb/Manipulandum-v0", repetitions=6)
    assert e.spec.max_episode_steps == e.unwrapped.max_episode_steps > rehyb_envs.MAX_EPISODE_STEPS["rehyb/Manipulandum-v0"]


JSON_KWARGS = {
    "rehyb/Manipulandum-v0": {"participant": {"seed": 200, "index": 1}, "control_rate": 400.0, "lap_time": 3.0, "repetitions": 1,
                                  "error_scale": 0.02, "effort_weight": 0.02, "failure_penalty": 50.0, "tracking_cap": 5.0,
                                  "init_noise": 0.001, "obs_dtype": np.float32, "render_mode": None},
    "rehyb/TwoLinkArm-v0": {"participant": "none", "control_rate": 500.0, "amplitude": 1.0, "omega": 2.0, "duration": 0.5,
                                "error_scale": 0.2, "effort_weight": 0.02, "failure_penalty": 50.0, "tracking_cap": 5.0,
                                "init_noise": 0.01, "obs_dtype": "float32", "render_mode": None},
    "rehyb/ExoArm4-v0": {"participant": {"seed": 200, "index": 0}, "control_rate": 100.0, "repetitions": 1, "error_scale": 0.1,
                             "effort_weight": 0.02, "failure_penalty": 50.0, "tracking_cap": 5.0, "init_noise": 0.01,
                             "obs_dtype": np.float32, "render_mode": None},
    "rehyb/FESElbow-v0": {"patient_seed": 3, "control_rate": 25.0, "session_duration": 2.0, "stim_max": 50.0, "ref_center": 1.0,
                              "ref_amplitude": 0.5, "ref_period": 5.0, "obs_noise": [0.001, 0.02], "qdd_noise": 0.2, "effort_weight": 0.02,
                              "error_scale": 0.2, "obs_dtype": np.float32, "render_mode": None},
}


@pytest.mark.parametrize("env_id", IDS)
def test_envspec_json_round_trip_with_every_kwarg(env_id):
    kw = JSON_KWARGS[env_id]
    env = gym.make(env_id, **kw)
    text = env.spec.to_json()
    spec2 = EnvSpec.from_json(text)
    assert spec2.id == env_id and spec2.max_episode_steps == env.spec.max_episode_steps
    env2 = gym.make(spec2)
    assert env2.unwrapped.obs_dtype == np.float32
    o1, _ = env.reset(seed=5)
    o2, _ = env2.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    env.action_space.seed(0)
    for _ in range(15):
        a = env.action_space.sample()
        s1, s2 = env.step(a), env2.step(a)
        np.testing.assert_array_equal(s1[0], s2[0])
        assert s1[1] == s2[1]
    # the kwargs took effect (not silently dropped)
    if "participant" in kw and isinstance(kw["participant"], dict):
        from rehyb_envs.patients import make_participants

        if env_id == "rehyb/Manipulandum-v0":
            assert env2.unwrapped.participant == make_participants(2, seed=200)[1]
    if "muscle" in kw or env_id == "rehyb/FESElbow-v0":
        assert env2.unwrapped.stim_max == 50.0


def test_fes_muscle_dict_form():
    from dataclasses import asdict

    from rehyb_envs.fes_muscle import sample_muscle_params

    m = sample_muscle_params(4)
    env = gym.make("rehyb/FESElbow-v0", muscle=asdict(m), session_duration=1.0)
    assert env.unwrapped.muscle_params == m
    env2 = gym.make(EnvSpec.from_json(env.spec.to_json()))
    assert env2.unwrapped.muscle_params == m
    with pytest.raises(ValueError, match="muscle"):
        gym.make("rehyb/FESElbow-v0", muscle={"nope": 1.0})


def _lockstep_pair(env_id):
    a = gym.make(env_id, **SHORT[env_id])
    b = gym.make(env_id, **SHORT[env_id])
    a.reset(seed=7)
    b.reset(seed=7)
    a.action_space.seed(3)
    acts = [a.action_space.sample() for _ in range(8)]
    for act in acts[:4]:
        a.step(act)
        b.step(act)
    return a, b, acts[4:]


def _bad_options(env_id, env):
    d = env.action_space.shape[0] if env_id != "rehyb/FESElbow-v0" else 1
    bad = [{"q0": np.full(d, np.nan)}, {"q0": np.full(d, np.inf)}, {"bogus": 1}, {"q0": np.zeros(d + 1)},
           {"q0": np.zeros(d) + 0j}, {"q0": "abc"}, "not a dict"]
    if env_id == "rehyb/FESElbow-v0":
        bad += [{"q0": 10.0}, {"qd0": 0.0}]
    else:
        bad += [{"qd0": np.full(d, np.nan)}]
        lim = env.unwrapped.safety_limits
        if lim is not None:
            bad.append({"q0": lim * 1.01})
    return bad


@pytest.mark.parametrize("env_id", IDS)
def test_reset_validates_options_before_touching_the_sim(env_id):
    a, b, acts = _lockstep_pair(env_id)
    for opt in _bad_options(env_id, a):
        with pytest.raises(ValueError):
            a.reset(seed=11, options=opt)
    # the rejected resets changed nothing: same state, RNG and episode as the twin
    for act in acts:
        s1, s2 = a.step(act), b.step(act)
        np.testing.assert_array_equal(s1[0], s2[0])
        assert s1[1] == s2[1]


@pytest.mark.parametrize("env_id", IDS)
def test_valid_q0_option_is_applied(env_id):
    env = gym.make(env_id, **SHORT[env_id])
    if env_id == "rehyb/FESElbow-v0":
        env.unwrapped.obs_noise = (0.0, 0.0)
        obs, _ = env.reset(seed=0, options={"q0": 0.7})
        assert obs[0] == pytest.approx(0.7)
        return
    d = env.unwrapped.dof
    q0 = np.asarray(env.reset(seed=0)[0][:d]) + 0.01
    obs, _ = env.reset(seed=0, options={"q0": q0, "qd0": np.full(d, 0.1)})
    np.testing.assert_allclose(obs[:d], q0)
    np.testing.assert_allclose(obs[d:2 * d], 0.1)


@pytest.mark.parametrize("env_id", IDS)
def test_huge_finite_actions_clipped_complex_rejected(env_id):
    a, b, _ = _lockstep_pair(env_id)
    shape = a.action_space.shape
    for bad in (np.full(shape, 1.0 + 1.0j), np.array(["x"] * shape[0]), object(), np.full(shape, np.nan)):
        with pytest.raises(ValueError):
            a.step(bad)
    huge = np.full(shape, 1.7e308)
    s1 = a.step(huge)
    s2 = b.step(b.action_space.high)
    np.testing.assert_array_equal(s1[0], s2[0])
    assert s1[4]["action_clipped"] and s1[1] == s2[1]
    s1 = a.step(-huge)
    s2 = b.step(b.action_space.low)
    np.testing.assert_array_equal(s1[0], s2[0])


def test_obs_dtype_strings_and_bad_values():
    env = gym.make("rehyb/TwoLinkArm-v0", obs_dtype="float32", duration=0.1)
    assert env.reset(seed=0)[0].dtype == np.float32
    for bad in ("float16", "int32", "banana"):
        with pytest.raises(ValueError, match="obs_dtype"):
            gym.make("rehyb/TwoLinkArm-v0", obs_dtype=bad)
    with pytest.raises(ValueError, match="participant"):
        gym.make("rehyb/Manipulandum-v0", participant={"seed": 1})
    with pytest.raises(ValueError, match="failure_penalty"):
        gym.make("rehyb/Manipulandum-v0", failure_penalty=0.0)
