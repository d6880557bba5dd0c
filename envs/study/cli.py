"""Simulated user study of paper 1 (Sec. V): personalised online-learning CTC (LoG-GP feedforward)
versus fixed PD gains (low, high, tuned on a surrogate) and RL baselines (PPO, SAC).

Small default (minutes on 2 cores):   python train/study.py
Paper-scale study:                     python train/study.py --full
Re-evaluate saved RL policies:         python train/study.py --load-policies results/study/policies

Writes to --out (default results/study): summary.md (comparison table, findings), PNG figures
(Figs. 4-6 style, learning curves, tuned-PD search, trajectories), runs.csv, results.json,
policies/ (saved SB3 policies). See docs/study.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rehyb_envs.study.config import StudyConfig

__all__ = ["build_parser", "config_from_args", "main"]

CONTROLLERS = ("low_gain", "high_gain", "gp", "gp_fixed", "tuned_pd", "ppo", "sac")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="train/study.py",
        description="Simulated user study: online-learning GP CTC vs low/high/tuned PD and PPO/SAC (paper 1 Sec. V).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    d = StudyConfig()
    p.add_argument("--out", type=Path, default=Path("results/study"), help="report folder (default results/study)")
    p.add_argument("--full", action="store_true", help="paper-scale study: 5 laps per run, 4 test runs, 100k PPO / 12k SAC steps, residual RL variants")
    p.add_argument("--participants", type=int, default=None, help=f"number of study participants (default {d.n_participants})")
    p.add_argument("--repetitions", type=int, default=None, help=f"rounded-rectangle repetitions per run (default {d.repetitions}, --full 5)")
    p.add_argument("--test-runs", type=int, default=None, help=f"test runs per controller per participant (default {d.test_runs}, --full 4 as the paper)")
    p.add_argument("--train-runs", type=int, default=None, help=f"training runs per controller per participant (default {d.train_runs})")
    p.add_argument("--seed", type=int, default=None, help=f"seed of participants, run order and learners (default {d.seed})")
    p.add_argument("--ppo-timesteps", type=int, default=None, help=f"PPO training timesteps (default {d.ppo_timesteps}, --full 100000)")
    p.add_argument("--sac-timesteps", type=int, default=None, help=f"SAC training timesteps (default {d.sac_timesteps}, --full 12000)")
    p.add_argument("--rl-train-participants", type=int, default=None, help=f"randomised RL training participants (default {d.rl_train_participants})")
    p.add_argument("--residual-rl", action="store_true", help="also train/evaluate residual PPO/SAC acting on top of CTC + low-gain PD (on in --full)")
    p.add_argument("--controllers", type=str, default=",".join(CONTROLLERS), help="comma-separated subset of " + ",".join(CONTROLLERS))
    p.add_argument("--lap-time", type=float, default=None, help="lap time of the rounded rectangle [s] (default 10, as the env)")
    p.add_argument("--no-surrogate", action="store_true", help="do not run the session of the surrogate participant")
    p.add_argument("--load-policies", type=Path, default=None, help="folder with saved policies (ppo.zip, sac.zip, ...): evaluate without retraining")
    p.add_argument("--workers", type=int, default=d.workers, help=f"run the participants' sessions in N local processes (default {d.workers}, one per core of a 2-core machine; results identical for any N)")
    p.add_argument("--ray", type=str, default=None, metavar="ADDRESS", help="run the sessions on Ray at ADDRESS ('auto': a running cluster, 'local': a new local instance; needs ray)")
    p.add_argument("--no-adaptation", action="store_true", help="skip the mid-run-change adaptation protocol")
    p.add_argument("--no-progress", action="store_true", help="disable tqdm progress bars")
    return p


def config_from_args(a: argparse.Namespace) -> StudyConfig:
    kw: dict = {}
    for arg, key in (("participants", "n_participants"), ("repetitions", "repetitions"), ("test_runs", "test_runs"),
                     ("train_runs", "train_runs"), ("seed", "seed"), ("ppo_timesteps", "ppo_timesteps"),
                     ("sac_timesteps", "sac_timesteps"), ("rl_train_participants", "rl_train_participants")):
        v = getattr(a, arg)
        if v is not None:
            if v < (0 if arg == "train_runs" else 1):
                raise SystemExit(f"--{arg.replace('_', '-')} must be >= {0 if arg == 'train_runs' else 1}, got {v}")
            kw[key] = v
    ctrls = tuple(c.strip() for c in a.controllers.split(",") if c.strip())
    bad = [c for c in ctrls if c not in CONTROLLERS]
    if bad:
        raise SystemExit(f"--controllers: unknown {bad}; choose from {','.join(CONTROLLERS)}")
    if a.residual_rl or a.full:
        ctrls = ctrls + tuple(f"{c}_residual" for c in ("ppo", "sac") if c in ctrls)
    kw["controllers"] = ctrls
    kw["include_surrogate"] = not a.no_surrogate
    if a.workers < 1:
        raise SystemExit(f"--workers must be >= 1, got {a.workers}")
    kw["workers"] = a.workers
    kw["ray_address"] = a.ray
    kw["adapt"] = not a.no_adaptation
    if a.lap_time is not None:
        if not a.lap_time > 0:
            raise SystemExit(f"--lap-time must be > 0, got {a.lap_time}")
        kw["lap_time"] = a.lap_time
    if a.load_policies is not None:
        kw["load_policies"] = str(a.load_policies)
    return StudyConfig.full_scale(**kw) if a.full else StudyConfig(**kw)


def main(argv: list[str] | None = None) -> dict:
    a = build_parser().parse_args(argv)
    cfg = config_from_args(a)
    from rehyb_envs.study.experiment import run_study  # heavy imports (torch, SB3) after argument parsing
    from rehyb_envs.study.report import LABELS, fmt
    res = run_study(cfg, a.out, progress=not a.no_progress)
    print(f"\nreport: {a.out / 'summary.md'}")
    print(f"{'controller':<14}{'SAE mean':>10}{'SAE std':>10}{'max F':>9}{'fail':>6}{'intra':>9}{'inter':>9}")
    for c, s in res["study"].items():
        print(f"{LABELS.get(c, c):<14}{fmt(s['sae_mean']):>10}{fmt(s['sae_std']):>10}{fmt(s['max_force_mean']):>9}"
              f"{s['failures']:>6}{fmt(s['intra_subject_std']):>9}{fmt(s['inter_subject_std']):>9}")
    print(f"gp_beats_low_gain_fraction = {res['gp_beats_low_gain_fraction']:.2f}; "
          f"GP update+predict p99 = {fmt(res['gp_update_predict']['p99_us'])} us; wall {res['wall_s']:.0f} s")
    return res


if __name__ == "__main__":
    main()
