"""rehyb_envs.wrappers (normalised actions, participant pool, residual action, tracking observation)
and rehyb_envs.rl (SB3 training, saving with VecNormalize statistics, loading, evaluation, figure)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import rehyb_envs
from rehyb_envs.patients import make_participants
from rehyb_envs.wrappers import (
    ParticipantPool,
    ResidualAction,
    ctc_pd_base,
    normalized_actions,
    tracking_features,
    tracking_observation,
)

KW = {"repetitions": 1, "lap_time": 1.0, "control_rate": 100.0}  # 2 s runs (ramp + 1 s lap), 200 steps


def _pair(**kw):
    a = rehyb_envs.make("rehyb/Manipulandum-v0", **{**KW, **kw})
    b = rehyb_envs.make("rehyb/Manipulandum-v0", **{**KW, **kw})
    return a, b


def test_normalized_actions_map_affinely_to_the_box():
    raw, ref = _pair()
    env = normalized_actions(raw)
    assert env.action_space.low.tolist() == [-1, -1] and env.action_space.dtype == np.float32
    env.reset(seed=0)
    ref.reset(seed=0)
    high = ref.action_space.high.astype(np.float64)
    for a, u in (([1.0, -1.0], [high[0], -high[1]]), ([0.0, 0.5], [0.0, 0.5 * high[1]]), ([-0.25, 0.0], [-0.25 * high[0], 0.0])):
        s1 = env.step(np.array(a, np.float32))
        s2 = ref.step(np.array(u))
        np.testing.assert_allclose(s1[0], s2[0], rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(s1[4]["u"], u, rtol=1e-6)


def test_participant_pool_seeded_and_equal_to_a_fresh_env():
    pool = make_participants(4, seed=200)
    env = ParticipantPool(rehyb_envs.make("rehyb/Manipulandum-v0", **KW), pool, seed=5)
    ids, seq = [], []
    for _ in range(12):
        _, info = env.reset()
        ids.append(info["pool_index"])
        seq.append(env.unwrapped.participant)
    assert len(set(ids)) > 1 and all(seq[k] is pool[i] for k, i in enumerate(ids))
    env2 = ParticipantPool(rehyb_envs.make("rehyb/Manipulandum-v0", **KW), pool, seed=5)
    assert [env2.reset()[1]["pool_index"] for _ in range(12)] == ids  # seeded
    # a run of the pool equals a run of a fresh env built with that participant and the run seed
    obs, info = env.reset(seed=42)
    i = info["pool_index"]
    g = np.random.default_rng(42)
    assert int(g.integers(4)) == i
    run_seed = int(g.integers(2**31 - 1))
    fresh = rehyb_envs.make("rehyb/Manipulandum-v0", participant=pool[i], **KW)
    obs_f, _ = fresh.reset(seed=run_seed)
    np.testing.assert_array_equal(obs, obs_f)
    assert fresh.unwrapped.model.body_mass[fresh.unwrapped.model.body("human_arm").id] == \
        env.unwrapped.model.body_mass[env.unwrapped.model.body("human_arm").id] == pool[i].arm_mass
    for _ in range(30):
        u = np.array([3.0, -2.0])
        np.testing.assert_array_equal(env.step(u)[0], fresh.step(u)[0])
    # cyclic order for evaluation
    cyc = ParticipantPool(rehyb_envs.make("rehyb/Manipulandum-v0", **KW), pool, seed=0, order="cycle")
    assert [cyc.reset()[1]["pool_index"] for _ in range(6)] == [0, 1, 2, 3, 0, 1]
    # a bad option leaves the participant in place
    before = cyc.unwrapped.participant
    with pytest.raises(ValueError):
        cyc.reset(options={"bogus": 1})
    assert cyc.unwrapped.participant is before
    with pytest.raises(ValueError):
        ParticipantPool(rehyb_envs.make("rehyb/Manipulandum-v0", **KW), [], seed=0)
    with pytest.raises(ValueError):
        ParticipantPool(rehyb_envs.make("rehyb/Manipulandum-v0", **KW), pool, order="sorted")


def test_residual_action_adds_to_ctc_low_gain_pd():
    raw, ref = _pair()
    base = ctc_pd_base(raw, "low")
    oracle = ctc_pd_base(ref, "low")
    env = ResidualAction(raw, base, scale=20.0)
    assert env.action_space.shape == (2,) and env.action_space.high.tolist() == [1, 1]
    obs, _ = env.reset(seed=1)
    obs_r, _ = ref.reset(seed=1)
    rng = np.random.default_rng(0)
    for k in range(40):
        a = rng.uniform(-1.2, 1.2, 2) if k else np.zeros(2)
        u = np.clip(oracle.act(obs_r) + 20.0 * np.clip(a, -1, 1), -150, 150)
        obs, r, *_, info = env.step(a)
        obs_r, r_r, *_ = ref.step(u)
        np.testing.assert_array_equal(obs, obs_r)
        assert r == r_r
        np.testing.assert_allclose(info["base_action"] + info["residual_action"], info["u"], atol=1e-12)
    with pytest.raises(ValueError):
        ResidualAction(raw, base, scale=-1.0)
    with pytest.raises(ValueError):
        env.step(np.array([np.nan, 0.0]))
    bad = ResidualAction(rehyb_envs.make("rehyb/Manipulandum-v0", **KW), lambda o: np.full(2, np.nan))
    bad.reset(seed=0)
    with pytest.raises(ValueError, match="base controller"):
        bad.step(np.zeros(2))


def test_tracking_observation():
    env = tracking_observation(rehyb_envs.make("rehyb/Manipulandum-v0", **KW))
    raw = rehyb_envs.make("rehyb/Manipulandum-v0", **KW)
    o, _ = env.reset(seed=3)
    r, _ = raw.reset(seed=3)
    for _ in range(5):
        o, *_ = env.step(np.array([5.0, 1.0]))
        r, *_ = raw.step(np.array([5.0, 1.0]))
    assert o.shape == (10,) and o.dtype == np.float32 and env.observation_space.contains(o)
    q, qd, qr, qdr, qddr = r[0:2], r[2:4], r[4:6], r[6:8], r[8:10]
    np.testing.assert_allclose(o, np.concatenate([q - qr, qd - qdr, qr, qdr, qddr]).astype(np.float32))
    np.testing.assert_array_equal(tracking_features(r, 2), o)


def test_wrapped_stack_passes_env_checkers():
    from stable_baselines3.common.env_checker import check_env

    from rehyb_envs.rl import make_training_env

    env = make_training_env("rehyb/Manipulandum-v0", make_participants(3, seed=200), seed=0, residual=True, env_kwargs=KW)
    check_env(env, warn=False)
    env2 = make_training_env("rehyb/Manipulandum-v0", make_participants(3, seed=200), seed=0, residual=False, env_kwargs=KW)
    from gymnasium.utils.env_checker import check_env as gym_check_env

    gym_check_env(env2.unwrapped, skip_render_check=True)
    check_env(env2, warn=False)


@pytest.fixture(scope="module")
def tiny_ppo(tmp_path_factory):
    from rehyb_envs.rl import train_policy

    out = tmp_path_factory.mktemp("ppo")
    res = train_policy("ppo", True, make_participants(3, seed=200), make_participants(1, seed=300), 256, out, seed=0,
                       env_kwargs=KW, n_envs=1, vec_env="dummy", eval_freq=128, checkpoint_freq=128, progress_bar=False,
                       algo_kwargs={"n_steps": 64, "batch_size": 32, "n_epochs": 2})
    return res


def test_train_policy_writes_everything(tiny_ppo):
    r = tiny_ppo
    out = r.out_dir
    for f in ("policy.zip", "policy_vecnormalize.pkl", "policy.json", "result.json", "final_model.zip",
              "final_vecnormalize.pkl", "eval/evaluations.npz", "logs/progress.csv", "best/best_model.zip"):
        assert os.path.exists(os.path.join(out, f)), f
    assert any(f.endswith(".zip") for f in os.listdir(os.path.join(out, "checkpoints")))
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(os.path.join(out, "logs")))
    assert r.learning_curve["timesteps"] == [128, 256]
    assert r.chosen_timestep in (128, 256) and r.train_s > 0 and r.timesteps == 256
    # completed fraction from the returns (completed runs return >= 0, failed < 0)
    z = np.load(os.path.join(out, "eval", "evaluations.npz"))
    lens = z["ep_lengths"]
    n = rehyb_envs.make("rehyb/Manipulandum-v0", **KW).unwrapped.max_episode_steps
    np.testing.assert_allclose(r.learning_curve["eval_completed_fraction"], (lens == n).mean(axis=1))
    with open(os.path.join(out, "result.json")) as f:
        saved = json.load(f)
    assert saved["policy_path"] == r.policy_path and saved["learning_curve"] == r.learning_curve


def test_loaded_policy_acts_like_the_training_stack(tiny_ppo):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from rehyb_envs.rl import evaluate_controller, load_policy, make_training_env

    pol = load_policy(tiny_ppo.policy_path)
    # oracle: the SB3 model and VecNormalize loaded SB3's way, stepping through the training wrappers
    venv = DummyVecEnv([lambda: make_training_env("rehyb/Manipulandum-v0", make_participants(1, seed=300), 9, True,
                                                  env_kwargs=KW)])
    vn = VecNormalize.load(os.path.join(tiny_ppo.out_dir, "policy_vecnormalize.pkl"), venv)
    vn.training, vn.norm_reward = False, False
    model = PPO.load(tiny_ppo.policy_path, device="cpu")
    vn.reset()
    inner = venv.envs[0]
    for _ in range(25):
        phys = inner.env._obs  # the physical observation the residual wrapper holds
        a_ref, _ = model.predict(vn.normalize_obs(inner.observation(phys)[None]), deterministic=True)
        u_ref, _ = inner.env.physical_action(phys, a_ref[0])
        np.testing.assert_array_equal(pol.act(phys), u_ref)
        vn.step(a_ref)
    m1 = evaluate_controller(pol, make_participants(1, seed=0), [0], env_kwargs=KW)
    m2 = evaluate_controller(load_policy(os.path.dirname(tiny_ppo.policy_path)), make_participants(1, seed=0), [0],
                             env_kwargs=KW)
    assert m1 == m2  # a reloaded policy gives identical metrics
    with pytest.raises(ValueError):
        pol.act(np.full(11, np.nan))


def test_plain_sac_and_learning_curve_png(tmp_path, tiny_ppo):
    from rehyb_envs.rl import load_policy, plot_learning_curve, train_policy

    res = train_policy("sac", False, make_participants(2, seed=200), make_participants(1, seed=300), 100, tmp_path / "sac",
                       seed=0, env_kwargs=KW, n_envs=1, vec_env="dummy", eval_freq=100, progress_bar=False,
                       algo_kwargs={"learning_starts": 60, "batch_size": 16})
    pol = load_policy(res.policy_path)
    env = rehyb_envs.make("rehyb/Manipulandum-v0", **KW)
    obs, _ = env.reset(seed=0)
    u = pol.act(obs)
    a = pol.policy_action(obs)
    np.testing.assert_allclose(u, a * 150.0, rtol=1e-6, atol=1e-9)  # plain: affine map to the +-150 N box
    png = plot_learning_curve({"residual PPO": tiny_ppo, "SAC": res}, tmp_path / "lc.png", reference_return=1000.0)
    assert os.path.getsize(png) > 10_000


def test_train_policy_rejects_bad_input(tmp_path):
    from rehyb_envs.rl import train_policy

    ps = make_participants(2, seed=200)
    with pytest.raises(ValueError, match="algo"):
        train_policy("a2c", True, ps, make_participants(1, seed=300), 100, tmp_path)
    with pytest.raises(ValueError, match="disjoint"):
        train_policy("ppo", True, ps, ps[:1], 100, tmp_path)
    with pytest.raises(ValueError, match="timesteps"):
        train_policy("ppo", True, ps, make_participants(1, seed=300), 0, tmp_path)
