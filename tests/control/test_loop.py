"""The one closed-loop driver ``rehyb_torch.control.run_episode``: against a hand-written loop
(the one-tick buffering the experiments used to do) on a tiny env, the transition ``observe``
receives, the finiteness check before stepping, the Policy protocol with a plain object, the
reward sum (gymnasium's reward-sum test) and the transition every registered env hands out."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import rehyb_envs
from rehyb_torch.control import EpisodeResult, Policy, Transition, evaluate_policy, run_episode


class TinyEnv:
    """Mass ``m`` on a rail with a constant unknown push ``f`` and seeded acceleration noise:
    ``qdd = (clip(u) + f) / m + noise``, explicit Euler with the force held over ``dt``; terminates
    at ``|q| >= q_max``, truncates after ``n`` steps; reward ``reward_tracking + reward_effort``."""

    def __init__(self, n: int = 60, f: float = 0.7, m: float = 2.0, u_max: float = 3.0, q_max: float = 5.0) -> None:
        self.n, self.f, self.m, self.u_max, self.q_max, self.dt = n, f, m, u_max, q_max, 0.05
        self.steps = 0  # env.step calls since construction

    def _obs(self) -> np.ndarray:
        return np.array([self.q, self.qd, self.k * self.dt])

    def reset(self, *, seed=None, options=None):
        self.rng = np.random.default_rng(seed)
        self.q, self.qd, self.k = float(self.rng.normal(0.0, 0.1)), 0.0, 0
        return self._obs(), {"time": 0.0, "u": np.zeros(1), "qdd": np.zeros(1), "q_prev": self.q, "qd_prev": self.qd}

    def step(self, action):
        self.steps += 1
        a = np.asarray(action, dtype=np.float64).reshape(1)
        if not np.isfinite(a).all():
            raise AssertionError("the driver let a non-finite action through")
        u = np.clip(a, -self.u_max, self.u_max)
        qdd = (u[0] + self.f) / self.m + 0.01 * float(self.rng.standard_normal())
        q_prev, qd_prev = self.q, self.qd
        self.q, self.qd, self.k = self.q + self.dt * self.qd, self.qd + self.dt * qdd, self.k + 1
        term = abs(self.q) >= self.q_max
        trunc = not term and self.k >= self.n
        info = {"time": self.k * self.dt, "u": u, "qdd": np.array([qdd]), "q_prev": q_prev, "qd_prev": qd_prev,
                "reward_tracking": -abs(self.q), "reward_effort": -0.01 * float(u[0] ** 2)}
        return self._obs(), info["reward_tracking"] + info["reward_effort"], term, trunc, info


class AdaptivePD:
    """PD to 0 plus a learned feedforward cancelling the push: the estimate ``f_hat`` is the running
    mean of the labels ``m qdd - u`` of the finished transitions (so its actions depend on observe)."""

    def __init__(self, m: float = 2.0) -> None:
        self.m = m

    def reset(self, seed=None) -> None:
        self.labels: list[float] = []

    def act(self, obs, info):
        f_hat = float(np.mean(self.labels)) if self.labels else 0.0
        return np.array([-4.0 * obs[0] - 2.0 * obs[1] - f_hat + 10.0 * (obs[2] > 2.0)])  # saturates late in the run

    def observe(self, tr: Transition) -> None:
        self.labels.append(self.m * float(tr.qdd[0]) - float(tr.action[0]))


def _hand_loop(env: TinyEnv, policy: AdaptivePD, seed: int):
    """The loop the experiments wrote by hand: keep (obs, action) of the tick, pair them with the
    measurement after the step (a one-tick buffer), learn, go on."""
    obs, info = env.reset(seed=seed)
    policy.reset(seed)
    rows, ret = [], 0.0
    while True:
        a = policy.act(obs, info)
        u = np.clip(a, -env.u_max, env.u_max)  # what the env applies
        prev_obs = obs
        obs, r, term, trunc, info = env.step(a)
        policy.labels.append(policy.m * float(info["qdd"][0]) - float(u[0]))
        rows.append((prev_obs, u, obs, r))
        ret += r
        if term or trunc:
            return rows, ret, term, trunc


@pytest.mark.parametrize("f, n", [(0.7, 60), (40.0, 200)])  # truncated run; a run that hits the limit
def test_driver_equals_a_hand_written_loop(f, n):
    ref_rows, ref_ret, ref_term, ref_trunc = _hand_loop(TinyEnv(n=n, f=f), AdaptivePD(), seed=3)
    res = run_episode(TinyEnv(n=n, f=f), AdaptivePD(), seed=3, keep_trace=True)
    assert isinstance(res, EpisodeResult)
    assert (res.terminated, res.truncated, res.length) == (ref_term, ref_trunc, len(ref_rows))
    assert ref_term == (f > 1.0)  # both outcomes are exercised
    np.testing.assert_array_equal(res.trace("obs"), np.array([r[0] for r in ref_rows]))
    np.testing.assert_array_equal(res.trace("action"), np.array([r[1] for r in ref_rows]))
    np.testing.assert_array_equal(res.trace("next_obs"), np.array([r[2] for r in ref_rows]))
    np.testing.assert_array_equal(res.trace("reward"), np.array([r[3] for r in ref_rows]))
    assert res.episode_return == ref_ret
    assert np.abs(res.trace("action")).max() == 3.0  # saturation happened: the applied action is the clipped one
    np.testing.assert_array_equal(res.final_obs, ref_rows[-1][2])


class _Recorder(TinyEnv):
    """TinyEnv that keeps every object it returned."""

    def reset(self, *, seed=None, options=None):
        self.returned = [super().reset(seed=seed, options=options)]
        return self.returned[-1]

    def step(self, action):
        self.returned.append(super().step(action))
        return self.returned[-1]


def test_observe_receives_exactly_the_envs_transition():
    env, events = _Recorder(n=25), []

    class Pol(AdaptivePD):
        def act(self, obs, info):
            events.append(("act", int(round(obs[2] / 0.05))))
            return super().act(obs, info) + 5.0  # saturates from the start

        def observe(self, tr):
            events.append(("observe", tr.step))
            self.seen = getattr(self, "seen", []) + [tr]
            super().observe(tr)

    pol = Pol()
    res = run_episode(env, pol, seed=1, callback=lambda tr: events.append(("callback", tr.step)))
    assert res.length == 25 and len(pol.seen) == 25
    assert events == [e for k in range(25) for e in (("act", k), ("observe", k), ("callback", k))]
    for k, tr in enumerate(pol.seen):
        obs_k, info_k = env.returned[k][0], env.returned[k][-1]
        next_obs, r, term, trunc, info = env.returned[k + 1]
        assert tr.obs is obs_k and tr.next_obs is next_obs and tr.info is info  # the env's own objects
        assert tr.action is info["u"] and np.all(np.abs(tr.action) <= env.u_max)
        np.testing.assert_array_equal(tr.qdd, info["qdd"])
        assert (tr.reward, tr.terminated, tr.truncated, tr.step) == (r, term, trunc, k)
        assert tr.time == info_k["time"] == k * env.dt
    with pytest.raises(AttributeError):
        pol.seen[0].reward = 0.0  # frozen


@pytest.mark.parametrize("bad", [np.array([np.nan]), np.array([np.inf]), torch.tensor([-math.inf]), [float("nan")]])
def test_non_finite_action_raises_before_the_env_is_stepped(bad):
    env = TinyEnv()

    class Pol(AdaptivePD):
        def act(self, obs, info):
            return bad if len(self.labels) == 3 else np.array([0.1])

    with pytest.raises(ValueError, match="step 3 must be finite.*not stepped"):
        run_episode(env, Pol(), seed=0)
    assert env.steps == 3
    # a real env: the simulation is exactly where the last finite action left it
    e = rehyb_envs.make("rehyb/TwoLinkArm-v0", duration=0.1)
    seen = []

    class Crash:
        def reset(self, seed=None):
            pass

        def act(self, obs, info):
            seen.append(obs.copy())
            return np.zeros(2) if len(seen) < 5 else np.array([0.0, np.nan])

    with pytest.raises(ValueError, match="finite"):
        run_episode(e, Crash(), seed=0)
    u = e.unwrapped
    np.testing.assert_array_equal(np.concatenate([u.data.qpos, u.data.qvel]), seen[-1][:4])
    assert u.time == pytest.approx(4 * u.dt)


def test_policy_protocol_with_a_plain_object():
    class Plain:  # no base class, no observe
        def reset(self, seed=None):
            self.n = 0

        def act(self, obs, info):
            self.n += 1
            return [0.0]

    p = Plain()
    assert isinstance(p, Policy) and not hasattr(p, "observe")
    res = run_episode(TinyEnv(n=7), p, seed=0)
    assert p.n == 7 and res.length == 7 and res.truncated and res.transitions is None

    class NoReset:
        def act(self, obs, info):
            return [0.0]

    assert not isinstance(NoReset(), Policy)
    with pytest.raises(ValueError, match="reset"):
        run_episode(TinyEnv(), NoReset(), seed=0)
    with pytest.raises(ValueError, match="max_steps"):
        run_episode(TinyEnv(), p, seed=0, max_steps=-1)


def test_max_steps_trace_and_evaluate_policy():
    res = run_episode(TinyEnv(n=60), AdaptivePD(), seed=2, max_steps=10, keep_trace=True)
    assert res.length == 10 and res.truncated and not res.terminated
    assert res.trace("q_prev").shape == (10,) and res.trace("qdd").shape == (10, 1)  # info key / field
    with pytest.raises(ValueError, match="Transition field"):
        res.trace("nope")
    out = evaluate_policy(TinyEnv(), AdaptivePD(), seeds=[4, 5])
    alone = [run_episode(TinyEnv(), AdaptivePD(), seed=s) for s in (4, 5)]
    assert [r.episode_return for r in out] == [r.episode_return for r in alone]
    assert out[0].episode_return != out[1].episode_return  # the seed reaches the env
    assert len(evaluate_policy(TinyEnv(n=5), AdaptivePD(), n_episodes=3)) == 3
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate_policy(TinyEnv(), AdaptivePD())


SHORT = {
    "rehyb/Manipulandum-v0": {"repetitions": 1, "lap_time": 4.0},
    "rehyb/TwoLinkArm-v0": {"duration": 0.3},
    "rehyb/ExoArm4-v0": {"repetitions": 1, "control_rate": 100.0},
    "rehyb/FESElbow-v0": {"session_duration": 6.0},
}


class RandomPolicy:
    """Uniform actions on a box 1.5 times the action space's (so some are clipped), seeded by reset."""

    def __init__(self, space) -> None:
        self.lo, self.hi = space.low.astype(np.float64), space.high.astype(np.float64)

    def reset(self, seed=None) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs, info):
        mid, half = (self.hi + self.lo) / 2, (self.hi - self.lo) / 2
        return mid + 1.5 * half * self.rng.uniform(-1.0, 1.0, mid.shape)


@pytest.mark.parametrize("env_id", rehyb_envs.ENV_IDS)
def test_reward_sum_equals_sum_of_reward_terms(env_id):
    env = rehyb_envs.make(env_id, **SHORT[env_id])
    res = run_episode(env, RandomPolicy(env.action_space), seed=0, max_steps=300, keep_trace=True)
    terms = [k for k in res.transitions[0].info if k.startswith("reward_")]
    assert {"reward_tracking", "reward_effort"} <= set(terms)
    per_step = [sum(tr.info[k] for k in terms) for tr in res.transitions]
    for tr, s in zip(res.transitions, per_step):
        assert tr.reward == pytest.approx(s, rel=1e-12, abs=1e-12)
    assert res.episode_return == pytest.approx(sum(per_step), rel=1e-12)
    assert res.episode_return == sum(tr.reward for tr in res.transitions)


@pytest.mark.parametrize("env_id", rehyb_envs.ENV_IDS)
def test_every_env_hands_out_the_finished_transition(env_id):
    env = rehyb_envs.make(env_id, **SHORT[env_id])
    u = env.unwrapped
    pol = RandomPolicy(env.action_space)
    actions = []
    orig = pol.act
    pol.act = lambda obs, info: actions.append(orig(obs, info)) or actions[-1]
    res = run_episode(env, pol, seed=1, max_steps=40, keep_trace=True)
    lo, hi = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    assert any(not np.array_equal(a, np.clip(a, lo, hi)) for a in actions)  # some actions were clipped
    for a, tr in zip(actions, res.transitions):
        np.testing.assert_array_equal(tr.action, np.clip(a, lo, hi))  # applied = saturated
        assert tr.qdd is not None and np.isfinite(tr.qdd).all()
        if env_id == "rehyb/FESElbow-v0":  # measured at the new (noisy) state, documented in the env
            np.testing.assert_array_equal(tr.qdd, [tr.info["qdd"]])
            assert tr.info["stimulation"] == tr.action[0]
            continue
        d = u.dof
        np.testing.assert_array_equal(tr.info["q_prev"], tr.obs[:d])  # the state the step started from
        np.testing.assert_array_equal(tr.info["qd_prev"], tr.obs[d:2 * d])
        np.testing.assert_allclose(tr.qdd, (tr.next_obs[d:2 * d] - tr.obs[d:2 * d]) / u.dt, rtol=1e-12, atol=1e-12)
        assert tr.time == pytest.approx(tr.obs[-1], abs=1e-12)
