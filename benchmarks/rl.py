"""Benchmark of the RL baselines and of the reward's failure ordering.

1. On every registered env id: the return of a crash policy (maximal effort: drives the
   manipulandum and the exoskeleton into their safety limits) against CTC + tuned PD (paper 1
   Table I "tuned", k_p = 35, k_d = 3.5; FES: the shipped PID stimulation controller), on short
   runs. ``crash_return_below_completed[id]`` is True when the crash return is below the
   completed return.
2. On ``rehyb/Manipulandum-v0`` (one-lap runs, 2 s ramp + 10 s): residual PPO, residual SAC (on
   CTC + low-gain PD), plain PPO and plain SAC trained with :func:`rehyb_envs.rl.train_policy`
   on ``make_participants(16, seed=200)``, selected by EvalCallback on ``make_participants(4,
   seed=300)``, then tested on the study's held-out participants ``make_participants(9, seed=0)``
   (two seeded runs each) beside CTC + tuned PD and CTC + low-gain PD.

Prints a table and ends with one JSON line ``{"bench": "rl", ...}``. Default: about 15-20 min on
2 cores; ``--quick``: a smoke run (a couple of minutes). Writes ``results.json``,
``learning_curves.png`` and the policies to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="smoke run: tiny budgets, fewer participants")
    p.add_argument("--out", default="results/bench_rl", help="output folder (default results/bench_rl)")
    p.add_argument("--ppo-steps", type=int, default=None, help="PPO timesteps per baseline (default 100000; quick 2048)")
    p.add_argument("--sac-steps", type=int, default=None, help="SAC timesteps per baseline (default 12000; quick 600)")
    p.add_argument("--seed", type=int, default=1, help="training seed (default 1)")
    p.add_argument("--n-envs", type=int, default=2, help="SubprocVecEnv workers (default 2)")
    p.add_argument("--no-progress", action="store_true", help="hide SB3's progress bar")
    return p


SHORT = {  # short configurations for the crash check (keys are registered ids)
    "rehyb/Manipulandum-v0": {"repetitions": 1},
    "rehyb/TwoLinkArm-v0": {"duration": 2.0},
    "rehyb/ExoArm4-v0": {"repetitions": 1, "control_rate": 200.0},
    "rehyb/FESElbow-v0": {"session_duration": 12.0},
}


class _Act:
    """A callable ``act(obs, info)`` as a ``rehyb_torch.control.Policy`` (nothing to reset)."""

    def __init__(self, act) -> None:
        self.act = act

    def reset(self, seed: int | None = None) -> None:
        pass


def run_return(env_id: str, act, kw: dict, seed: int = 0) -> tuple[float, bool, int]:
    import rehyb_envs
    from rehyb_torch.control import run_episode

    env = rehyb_envs.make(env_id, **kw)
    res = run_episode(env, _Act(act), seed=seed)
    env.close()
    return res.episode_return, bool(res.final_info.get("failure", res.terminated)), res.length


def sane_controller(env_id: str, kw: dict):
    """CTC + tuned PD (Table I) as ``act(obs, info)``; FES: the PID stimulation controller."""
    import numpy as np

    import rehyb_envs

    env = rehyb_envs.make(env_id, **kw)
    if env_id == "rehyb/FESElbow-v0":
        from rehyb_torch.fes.controller import PIDStimController

        pid = PIDStimController(dt=env.unwrapped.dt, stim_max=env.unwrapped.stim_max)
        env.close()
        return lambda obs, info: np.array([pid.step(obs, info["qdd"])[0]])
    from rehyb_envs.wrappers import ctc_pd_base

    c = ctc_pd_base(env, "tuned")
    env.close()
    return lambda obs, info: c.act(obs)


def crash_check(quick: bool) -> dict:
    import numpy as np

    import rehyb_envs

    out = {}
    for env_id in rehyb_envs.ENV_IDS:
        kw = dict(SHORT[env_id])
        if quick and env_id == "rehyb/FESElbow-v0":
            kw["session_duration"] = 6.0
        env = rehyb_envs.make(env_id, **kw)
        high = env.action_space.high.astype(np.float64)
        env.close()
        r_crash, f_crash, k_crash = run_return(env_id, lambda o, i, high=high: high, kw)
        r_sane, f_sane, k_sane = run_return(env_id, sane_controller(env_id, kw), kw)
        out[env_id] = {"crash_return": r_crash, "crash_failed": f_crash, "crash_steps": k_crash,
                       "sane_return": r_sane, "sane_failed": f_sane, "sane_steps": k_sane,
                       "crash_return_below_completed": bool((not f_sane) and r_crash < r_sane)}
    return out


def main(argv: list[str] | None = None) -> dict:
    a = build_parser().parse_args(argv)
    import torch

    import rehyb_envs
    from rehyb_envs.patients import make_participants
    from rehyb_envs.rl import (
        EVAL_POOL_SEED,
        STUDY_SEED,
        TRAIN_POOL_SEED,
        evaluate_controller,
        load_policy,
        plot_learning_curve,
        train_policy,
    )
    from rehyb_envs.wrappers import ctc_pd_base

    torch.set_num_threads(1)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    ppo_steps = a.ppo_steps or (2048 if a.quick else 100_000)
    sac_steps = a.sac_steps or (600 if a.quick else 12_000)
    n_train, n_eval, n_test, test_seeds = (4, 2, 3, [1000]) if a.quick else (16, 4, 9, [1000, 1001])
    env_id, env_kwargs = "rehyb/Manipulandum-v0", {"repetitions": 1}

    crash = crash_check(a.quick)
    train_ps = make_participants(n_train, seed=TRAIN_POOL_SEED)
    eval_ps = make_participants(n_eval, seed=EVAL_POOL_SEED)
    test_ps = make_participants(9, seed=STUDY_SEED)[:n_test]  # the study's participants: test only

    env = rehyb_envs.make(env_id, **env_kwargs)
    rows = {}
    for name in ("tuned", "low"):
        m = evaluate_controller(ctc_pd_base(env, name), test_ps, test_seeds, env_id, env_kwargs)
        rows[f"{name}_pd"] = m
    env.close()

    results, minutes = {}, {}
    plan = [("residual_ppo", "ppo", True, ppo_steps), ("residual_sac", "sac", True, sac_steps),
            ("ppo", "ppo", False, ppo_steps), ("sac", "sac", False, sac_steps)]
    for name, algo, residual, steps in plan:
        res = train_policy(algo, residual, train_ps, eval_ps, steps, out / "policies" / name, seed=a.seed,
                           env_kwargs=env_kwargs, n_envs=a.n_envs, progress_bar=not a.no_progress,
                           eval_freq=max(steps // 5, 1))
        pol = load_policy(res.policy_path)
        m = evaluate_controller(pol, test_ps, test_seeds, env_id, env_kwargs)
        m["train_s"], m["timesteps"], m["chosen_timestep"] = res.train_s, res.timesteps, res.chosen_timestep
        rows[name], results[name], minutes[name] = m, res, res.train_s / 60.0
    fig = plot_learning_curve(results, out / "learning_curves.png", reference_return=_eval_ref(eval_ps, env_id, env_kwargs),
                              minutes=minutes)
    wall = time.perf_counter() - t_all
    load = os.getloadavg()

    print(f"\nRL baselines on {env_id} (one-lap runs), tested on make_participants(9, seed=0)[:{n_test}] x seeds {test_seeds}")
    print(f"{'controller':<14} {'completed':>9} {'SAE mean [m]':>13} {'max |u| [N]':>12} {'return':>10} {'steps':>8} {'train [s]':>10}")
    for name, m in rows.items():
        print(f"{name:<14} {m['completed_fraction']:>9.2f} {m['sae_mean']:>13.3f} {m['max_force_mean']:>12.1f} "
              f"{m['return_mean']:>10.0f} {m.get('timesteps', 0):>8} {m.get('train_s', 0.0):>10.1f}")
    print("\ncrash policy (max effort) vs CTC + tuned PD, short runs:")
    for k, v in crash.items():
        print(f"  {k:<24} crash {v['crash_return']:>12.1f} (failed {v['crash_failed']}, {v['crash_steps']} steps)   "
              f"sane {v['sane_return']:>10.1f} (failed {v['sane_failed']})   below: {v['crash_return_below_completed']}")
    print(f"wall {wall:.0f} s, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, figure {fig}")

    def agg(m: dict) -> dict:
        d = {"completed_fraction": m["completed_fraction"], "sae_mean": _f(m["sae_mean"]),
             "max_force_mean": _f(m["max_force_mean"]), "return_mean": _f(m["return_mean"])}
        if "train_s" in m:
            d.update(train_s=m["train_s"], timesteps=m["timesteps"], chosen_timestep=m["chosen_timestep"])
        return d

    line = {"bench": "rl", "crash_return_below_completed": {k: v["crash_return_below_completed"] for k, v in crash.items()},
            **{k: agg(rows[k]) for k in ("residual_ppo", "residual_sac", "ppo", "sac")},
            "tuned_pd": agg(rows["tuned_pd"]), "low_gain_pd": agg(rows["low_pd"]),
            "n_test_runs": rows["tuned_pd"]["n_runs"], "quick": bool(a.quick), "wall_s": wall, "loadavg": list(load)}
    (out / "results.json").write_text(json.dumps({"line": line, "crash": crash, "rows": rows,
                                                  "train": {k: r.to_json() for k, r in results.items()}}, indent=1, default=str))
    print(json.dumps(line))
    return line


def _eval_ref(eval_ps, env_id: str, env_kwargs: dict) -> float:
    """Tuned PD's mean return on the EvalCallback participants (the reference of the learning curves)."""
    import rehyb_envs
    from rehyb_envs.rl import evaluate_controller
    from rehyb_envs.wrappers import ctc_pd_base

    env = rehyb_envs.make(env_id, **env_kwargs)
    c = ctc_pd_base(env, "tuned")
    env.close()
    return evaluate_controller(c, eval_ps, [0], env_id, env_kwargs)["return_mean"]


def _f(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


if __name__ == "__main__":
    main(sys.argv[1:])
