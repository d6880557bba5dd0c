"""Benchmark: the headline study's small default (paper 1 Sec. V), every controller side by side.

    python benchmarks/study.py [--out results/bench_study] [study.py knobs ...]

Runs the small default of ``train/study.py`` (:mod:`rehyb_envs.study`) (``--full``: the paper-scale study) (9 participants + surrogate, low/high/tuned PD, GP with
RPROP, GP with fixed hyperparameters, PPO, SAC), prints a table, and ends stdout with one JSON line

    {"bench": "study", "controllers": {"low_gain": {"sae_mean", "max_force_mean", "failures",
     "intra_subject_std", "inter_subject_std", ...}, ...}, "gp_update_predict_us_p99": ...,
     "gp_beats_low_gain_fraction": ..., "participant_model", "development_seed", "study_seed",
     "hyp_at_bound_fraction", "split_fraction_per_input", "adaptation_kpi_fraction",
     "gp_ff_over_human_max_ratio", "acceptance": {"stiffness_150ms_N_per_m": [min, max],
     "tracking_error_peak_hz": ..., "kp1_completed_fraction": ...}, "full": ..., "wall_s": ...}

The acceptance checks of the participant model run on the surrogate and
``--acceptance-participants`` (default 4) development participants, never on the study's.

(sae = summed absolute tracking error per run over completed test runs; NaN is written as null).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from rehyb_envs.study.cli import build_parser, config_from_args

ROOT = Path(__file__).resolve().parents[1]

__all__ = ["main"]

KEYS = ("sae_mean", "sae_std", "max_force_mean", "failures", "runs", "intra_subject_std", "inter_subject_std",
        "sae_per_tick_mean", "completed_fraction")


def _clean(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def _acceptance(dev_seed: int, n: int) -> dict[str, Any]:
    """Literature acceptance checks of the participant model on the surrogate + ``n`` development
    participants (never the study's): stiffness at 150 ms, tracking-error peak frequency, low-gain
    completion with k_p = 1 N/m and 0.2 s visual delay (``rehyb_envs.participant_checks``)."""
    from rehyb_envs.participant_checks import acceptance_summary
    from rehyb_envs.patients import make_participants, surrogate_participant

    a = acceptance_summary(make_participants(n, seed=dev_seed), surrogate_participant())
    return {"stiffness_150ms_N_per_m": a["stiffness_150ms_N_per_m"],
            "tracking_error_peak_hz": a["tracking_error_peak_hz_median"],
            "tracking_error_peak_hz_per_participant": a["tracking_error_peak_hz"],
            "kp1_completed_fraction": a["kp1_completed_fraction"]}


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    n_acc = 4
    if "--acceptance-participants" in argv:
        i = argv.index("--acceptance-participants")
        n_acc = int(argv[i + 1])
        del argv[i:i + 2]
    if "--out" not in argv:
        argv += ["--out", str(ROOT / "results" / "bench_study")]
    if "--no-progress" not in argv:
        argv.append("--no-progress")
    a = build_parser().parse_args(argv)
    from rehyb_envs.study.experiment import run_study  # heavy imports after argument parsing
    from rehyb_envs.study.report import LABELS, fmt

    t0 = time.perf_counter()
    res = run_study(config_from_args(a), a.out, progress=False)
    wall = time.perf_counter() - t0
    print(f"{'controller':<15}{'SAE mean':>10}{'SAE std':>10}{'err/tick mm':>12}{'max F [N]':>10}{'fail/runs':>11}{'intra':>9}{'inter':>9}")
    for c, s in res["study"].items():
        print(f"{LABELS.get(c, c):<15}{fmt(s['sae_mean']):>10}{fmt(s['sae_std']):>10}{fmt(1e3 * s['sae_per_tick_mean']):>12}"
              f"{fmt(s['max_force_mean']):>10}{str(s['failures']) + '/' + str(s['runs']):>11}{fmt(s['intra_subject_std']):>9}"
              f"{fmt(s['inter_subject_std']):>9}")
    t = res["gp_update_predict"]
    print(f"LoG-GP update+predict per tick: mean {fmt(t['mean_us'])} us, p50 {fmt(t['p50_us'])} us, "
          f"p99 {fmt(t['p99_us'])} us over {t['ticks']} ticks (200 Hz budget 5000 us; shared 2-core CPU)")
    for n, info in res["rl"].items():
        print(f"{n}: {info.get('timesteps')} timesteps in {fmt(info.get('wall_s', float('nan')), 1)} s")
    print(f"gp_beats_low_gain_fraction {res['gp_beats_low_gain_fraction']:.2f} "
          f"(per-tick criterion {res['gp_beats_low_gain_fraction_per_tick']:.2f}); report in {a.out}")
    line = {
        "bench": "study",
        "controllers": {c: {k: s[k] for k in KEYS} for c, s in res["study"].items()},
        "gp_update_predict_us_p99": t["p99_us"],
        "gp_update_predict_us_p50": t["p50_us"],
        "gp_beats_low_gain_fraction": res["gp_beats_low_gain_fraction"],
        "gp_beats_low_gain_fraction_per_tick": res["gp_beats_low_gain_fraction_per_tick"],
        "tuned_pd": {"kp": res["tuned_pd"]["kp"], "kd": res["tuned_pd"]["kd"]},
        "rl_timesteps": {n: i.get("timesteps") for n, i in res["rl"].items()},
        "participant_model": res["participant_model"],
        "development_seed": res["seeds"]["development"],
        "study_seed": res["seeds"]["study"],
        "hyp_at_bound_fraction": {n: d["hyp_at_bound_fraction"] for n, d in res["learner_diagnostics_summary"].items()},
        "split_fraction_per_input": {n: d["split_fraction_per_input"] for n, d in res["learner_diagnostics_summary"].items()},
        "ff_error_rms_N": {n: d["ff_error_rms"] for n, d in res["learner_diagnostics_summary"].items()},
        "adaptation_kpi_fraction": res["adaptation_kpi_fraction"],
        "gp_ff_over_human_max_ratio": res["safety"].get("ff_over_human_max"),
        "gp_force_over_human_max_ratio": res["safety"].get("force_over_human_max"),
        "full": bool(res["config"]["full"]),
        "loadavg": list(os.getloadavg()),
        "wall_s": wall,
    }
    t_acc = time.perf_counter()
    line["acceptance"] = _acceptance(res["seeds"]["development"], n_acc)
    print(f"participant acceptance checks (surrogate + {n_acc} development participants, {time.perf_counter() - t_acc:.0f} s): "
          f"{line['acceptance']}")
    print(json.dumps(_clean(line), allow_nan=False))
    return line


if __name__ == "__main__":
    main()
