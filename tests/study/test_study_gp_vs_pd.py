"""On a seeded participant the GP controller (low gains + online LoG-GP feedforward, RPROP) tracks
better after learning than the same low-gain PD without the GP; the numpy CTC+PD equals
``rehyb_torch.control.CTCPD`` on the env's torch model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rehyb_envs.study.experiment import (
    GPController,
    PDController,
    StudyConfig,
    evaluate_run,
    gp_input_scale,
    gp_kwargs,
    learner_kwargs,
    make_study_env,
    table_i_gains,
)


@pytest.fixture(scope="module")
def setup():
    from rehyb_envs.patients import make_participants

    cfg = StudyConfig()
    env = make_study_env(make_participants(3, seed=0)[2], cfg)  # P03 of the default study seed
    return cfg, env, env.unwrapped.dynamics


def test_numpy_ctcpd_matches_torch_ctcpd(setup):
    from rehyb_torch.control import CTCPD

    cfg, env, dyn = setup
    torch_dyn = env.unwrapped.dynamics
    g = torch.Generator().manual_seed(1)
    for kp, kd in [(1.0, 0.1), (35.0, 3.5), (600.0, 60.0)]:
        ref = CTCPD(torch_dyn, kp, kd)
        mine = PDController(dyn, kp, kd)
        for _ in range(3):
            q, qd, qr, qdr, qddr = (0.1 * torch.randn(2, generator=g, dtype=torch.float64) for _ in range(5))
            u_ref = ref(q, qd, qr, qdr, qddr).detach().numpy()
            u = mine.act(np.concatenate([v.numpy() for v in (q, qd, qr, qdr, qddr)] + [[0.0]]), {})
            np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)


def test_pd_controller_rejects_dynamics_without_numpy_terms():
    with pytest.raises(TypeError, match="numpy_terms"):
        PDController(object(), 1.0, 0.1)


def test_numpy_ctcpd_matches_torch_ctcpd_on_a_configuration_dependent_model():
    """On the two-link arm (H, C, g all depend on q) the numpy path equals CTCPD on the torch chain."""
    import gymnasium as gym

    import rehyb_envs  # noqa: F401
    from rehyb_torch.control import CTCPD
    from rehyb_torch.dynamics import load_dynamics

    arm = gym.make("rehyb/TwoLinkArm-v0").unwrapped
    fast, chain = arm.dynamics, load_dynamics(arm.xml_path, backend="torch")
    g = torch.Generator().manual_seed(2)
    ref, mine = CTCPD(chain, 20.0, 2.0), PDController(fast, 20.0, 2.0)
    for _ in range(3):
        q, qd, qr, qdr, qddr = (0.5 * torch.randn(2, generator=g, dtype=torch.float64) for _ in range(5))
        u_ref = ref(q, qd, qr, qdr, qddr).detach().numpy()
        u = mine.act(np.concatenate([v.numpy() for v in (q, qd, qr, qdr, qddr)] + [[0.0]]), {})
        np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)

def test_gp_tracks_better_than_same_low_gain_pd_on_legacy_participants(setup):
    """On the legacy participant model (volitional force toward a biased target, no hand impedance)
    the GP controller with the study's learner settings beats the same low-gain PD. The participant
    is the one of the development participants P01-P05 (seed 100, never the study's) whom the low
    gains serve worst, a rule that does not depend on the GP's result."""
    from rehyb_envs.patients import make_participants

    cfg, _, dyn = setup
    kp, kd = table_i_gains()["gp"]
    assert (kp, kd) == table_i_gains()["low_gain"]
    lows = []
    for p in make_participants(5, seed=cfg.development_seed, model="legacy"):
        env = make_study_env(p, cfg)
        r = evaluate_run(env, PDController(dyn, kp, kd), seed=11, keep_trace=True)
        lows.append((r["sae"] / r["ticks"], p.participant_id, env, r))
    _, pid, env, low = max(lows, key=lambda x: x[0])
    gp = GPController(dyn, kp, kd, input_scale=gp_input_scale(cfg), seed=0, n_bar=cfg.gp_n_bar, gp_kwargs=gp_kwargs(cfg, "gp"),
                      learner_kwargs=learner_kwargs(cfg, 150.0))
    res = evaluate_run(env, gp, seed=11, keep_trace=True)
    assert gp.learner.num_updates.item() == res["ticks"] - 1 and gp.rejected == 0
    err_gp = np.linalg.norm(res["trace"]["pos"] - res["trace"]["pos_ref"], axis=1)
    err_low = np.linalg.norm(low["trace"]["pos"] - low["trace"]["pos_ref"], axis=1)
    # the GP run completes, runs at least as long as the low-gain run, and after learning (second
    # half of the run, same ticks for both) its error is below the low-gain PD's
    assert not res["failure"] and res["ticks"] >= low["ticks"]
    h = min(len(err_gp), len(err_low)) // 2
    assert err_gp[h:len(err_low)].mean() < err_low[h:].mean()
    assert res["sae"] / res["ticks"] < low["sae"] / low["ticks"]


def test_gp_feedforward_predicts_the_intermittent_participant_force(setup):
    """On the default (intermittent-control) participant the learner's one-tick-ahead feedforward
    error is a small fraction of the label it predicts (the participant's force plus arm inertia),
    and at most 1.5 times the label's own tick-to-tick change (a persistence predictor's error)."""
    from rehyb_envs.patients import make_participants

    cfg, _, dyn = setup
    kp, kd = table_i_gains()["gp"]
    env = make_study_env(make_participants(2, seed=cfg.development_seed)[1], cfg)
    gp = GPController(dyn, kp, kd, input_scale=gp_input_scale(cfg), seed=0, n_bar=cfg.gp_n_bar, gp_kwargs=gp_kwargs(cfg, "gp"),
                      learner_kwargs=learner_kwargs(cfg, 150.0))
    evaluate_run(env, gp, seed=5)
    ff = np.array([a for a, _ in gp.ff_pairs[200:]])
    y = np.array([b for _, b in gp.ff_pairs[200:]])
    err = np.sqrt(((ff - y) ** 2).sum(1).mean())
    assert err < 0.05 * np.sqrt((y ** 2).sum(1).mean())
    persistence = np.sqrt(((y[1:] - y[:-1]) ** 2).sum(1).mean())
    assert err < 1.5 * persistence
