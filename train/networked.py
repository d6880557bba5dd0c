#!/usr/bin/env python
"""Paper 3 Sec. V: networked online learning for the 4-DoF human-exoskeleton arm.

Runs the five Table I settings (low/medium/high bandwidth, large delay, state noise) plus the
unconstrained LoG-GP (M_bar = inf) and the no-learning baseline with the feedback-linearising
law (19), and writes to ``--out``:

* ``summary.md``   -- table: T_s (ours vs paper), max local memory, lost samples, Theorem 1
                      agreement, tracking error, mean update / prediction time;
* ``fig6_memory.png``, ``fig7_tracking_error.png`` -- local memory and tracking error over time;
* ``fig_theta_and_dj.png`` -- theta of eq. (22) per Algorithm 1 window and |D_j| per interval
  against Theorem 2's threshold;
* ``runs.csv`` (per 1 ms step of every run: setting, t, tracking error, local memory) and
  ``results.json`` (all numbers, Theorem 3 diagnostics per interval, interval sizes |D_j|).

Default: 40 s of simulated time per setting (a few minutes on 2 cores); ``--full``: 120 s.
The plant is simulated with MuJoCo directly (1 kHz, torques in ``qfrc_applied``), not through
the gym wrapper, for speed; torch runs single-threaded (tiny matrices).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time

SETTINGS = ["low_bandwidth", "medium_bandwidth", "high_bandwidth", "large_delay", "state_noise", "unconstrained", "no_learning"]




def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/networked", help="output folder (default: results/networked)")
    p.add_argument("--horizon", type=float, default=40.0, help="simulated seconds per setting (default 40)")
    p.add_argument("--full", action="store_true", help="paper horizon: 120 s per setting")
    p.add_argument("--settings", default=",".join(SETTINGS), help=f"comma-separated subset of {SETTINGS}")
    p.add_argument("--m-bar", type=float, default=4000, help="local memory budget M_bar [samples] (default 4000)")
    p.add_argument("--n-s", type=int, default=1000, help="samples per ball in Algorithm 1 (default 1000)")
    p.add_argument("--n-bar", type=int, default=100, help="leaf capacity N_bar (default 100)")
    p.add_argument("--lipschitz-mu", choices=["empirical", "rkhs", "bound"], default="empirical",
                   help="L_mu in condition (21): per-leaf Jacobian along the reference (estimate), the per-leaf RKHS "
                        "certificate, or the ||alpha||_1 L_k certificate")
    p.add_argument("--interval-mode", choices=["periodic", "lemma2"], default="periodic",
                   help="Delta_T: Lemma 2 bound rounded up to divide T_p = 6 s (Theorem 2 exactly), or the bound itself")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="threads for the library's hot paths (the script's own code runs on one)")
    p.add_argument("--workers", type=int, default=1,
                   help="run the settings in N local processes (default 1: serial, in this process); every setting "
                        "carries its own seed, so results are identical for any N (timings contend when N > 1)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the settings on Ray at ADDRESS ('auto': a running cluster, 'local': a new local "
                        "instance; needs pip install 'rehyb-torch[ray]')")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tqdm import tqdm

    from rehyb_torch.networked.experiment import (
        SettingTask,
        exo_setup,
        run_setting_task,
    )
    from rehyb_torch.sweep import run_tasks
    from rehyb_torch.threads import experiment_threads

    experiment_threads(args.threads)
    horizon = 120.0 if args.full else float(args.horizon)
    names = [s.strip() for s in args.settings.split(",") if s.strip()]
    for n in names:
        if n not in SETTINGS:
            raise SystemExit(f"--settings: unknown setting {n!r}; choose from {SETTINGS}")
    if args.workers < 1:
        raise SystemExit(f"--workers must be >= 1, got {args.workers}")
    if args.threads < 1:
        raise SystemExit(f"--threads must be >= 1, got {args.threads}")
    if args.ray is not None:
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise SystemExit("--ray needs Ray, an optional extra: pip install 'rehyb-torch[ray]'")
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    from rehyb_envs.exo_arm import exo_arm_task

    setup = exo_setup(*exo_arm_task(horizon), seed=args.seed)
    print(f"setup: L_f ~ {setup.L_f:.2f} (finite differences), L_xref = {setup.L_ref:.3f}, {time.time() - t0:.1f} s", file=sys.stderr)
    tasks = [SettingTask(setup, name, horizon, m_bar=args.m_bar, n_s=args.n_s, n_bar=args.n_bar, lipschitz_mu=args.lipschitz_mu,
                         seed=args.seed, interval_mode=args.interval_mode, threads=args.threads) for name in names]
    if args.workers == 1 and args.ray is None:  # serial, with a per-step progress bar per setting
        runs = []
        for task in tasks:
            with tqdm(total=round(horizon / 0.001), desc=task.name, unit="step", mininterval=2.0, file=sys.stderr) as bar:
                runs.append(run_setting_task(task, progress=bar.update))
    else:  # the settings fanned out to worker processes or a Ray cluster; results in task order
        with tqdm(total=len(tasks), desc=f"settings ({'ray' if args.ray else args.workers} workers)", unit="setting",
                  file=sys.stderr) as bar:
            runs = run_tasks(run_setting_task, tasks, workers=args.workers, ray_address=args.ray,
                             progress=lambda k: bar.update(k - bar.n))
    results = {r.name: r.summary for r in runs}
    series = {r.name: r for r in runs}
    # ---- raw data
    with open(os.path.join(args.out, "runs.csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["setting", "t", "tracking_error_rad", "local_memory_samples"])
        for name, r in series.items():
            for t, e, m in zip(r.t, r.err, r.mem):
                w.writerow([name, f"{t:.3f}", f"{e:.6e}", int(m)])
    meta = {"horizon_s": horizon, "m_bar": args.m_bar, "n_s": args.n_s, "n_bar": args.n_bar, "L_f": setup.L_f,
            "L_xref": setup.L_ref, "lipschitz_mu": args.lipschitz_mu, "interval_mode": args.interval_mode, "seed": args.seed, "threads": args.threads,
            "workers": args.workers, "ray": args.ray}
    with open(os.path.join(args.out, "results.json"), "w") as fh:
        json.dump({"meta": meta, "settings": results}, fh, indent=1, default=float)
    # ---- figures
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, r in series.items():
        if name != "no_learning":
            ax.plot(r.t, r.mem, label=name)
    if math.isfinite(args.m_bar):
        ax.axhline(args.m_bar, color="k", ls="--", lw=0.8, label="M_bar")
    for name, s in results.items():
        if s.get("T_s") is not None:
            ax.axvline(s["T_s"], ls=":", lw=0.8, color="gray")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("samples in local memory")
    ax.set_title("Fig. 6: local memory occupation")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "fig6_memory.png"), dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, r in series.items():
        k = max(1, round(1.0 / max(r.t[1] - r.t[0], 1e-9)))  # 1 s moving average
        k = min(k, len(r.err))  # horizons under 1 s: the mean over the whole run
        e = np.convolve(r.err, np.ones(k) / k, mode="valid")
        ax.semilogy(r.t[k - 1 :], e, label=name, ls="--" if name == "no_learning" else "-")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("||q - q_ref|| [rad] (1 s mean)")
    ax.set_title("Fig. 7: tracking error")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "fig7_tracking_error.png"), dpi=120)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, s in results.items():
        th = [d for d in s.get("theorem3", []) if "theta_max" in d]
        if th:
            axes[0].semilogy([d["t1"] for d in th], [d["theta_max"] for d in th], ".-", label=name, ms=3)
        iv = s.get("intervals", [])
        if iv:
            axes[1].plot([d["t_end"] for d in iv], [d["size"] for d in iv], ".-", label=name, ms=3)
    thr = sorted({s["theorem2_threshold"] for s in results.values() if math.isfinite(s.get("theorem2_threshold", math.inf))})
    for v in thr:
        axes[1].axhline(v, color="k", ls="--", lw=0.8, label=f"(M_bar - 2 m_bar)/2 = {v:g}")
    axes[0].set_xlabel("window start t1 [s]")
    axes[0].set_ylabel("theta (eq. 22), max over window")
    axes[1].set_xlabel("end of interval [s]")
    axes[1].set_ylabel("|D_j| (Theorem 2)")
    axes[0].legend(fontsize=6)
    axes[1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "fig_theta_and_dj.png"), dpi=120)
    plt.close(fig)
    # ---- markdown table
    lines = [
        f"# Networked LoG-GP, 4-DoF exoskeleton (paper 3 Sec. V), horizon {horizon:.0f} s",
        "",
        (f"M_bar = {args.m_bar:g}, N_bar = {args.n_bar}, N_s = {args.n_s}, k_c = 400, lambda = 1, "
        f"L_f ~ {setup.L_f:.1f}, L_mu: {args.lipschitz_mu}, Delta_T: {args.interval_mode}. Timings under shared 2-core load, torch threads = {args.threads}."),
        "",
        "| setting | Delta_T [s] | T_s [s] | T_s paper [s] | max local | lost | dup | agree (Thm 1) | agree numeric | err last 6 s [rad] | update [ms] | predict [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in results.items():
        ts = s.get("T_s")
        tsp = s.get("T_s_paper")
        def f(v, fmt):
            return "-" if v is None else format(v, fmt)
        lines.append(
            f"| {name} | {f(s.get('interval_s'), '.3g')} | {(f'never (<= {horizon:.0f} s)') if ts is None and name in SETTINGS[:5] else f(ts, '.2f')} "
            f"| {'never' if name == 'high_bandwidth' else f(tsp, '.2f')} | {f(s.get('max_local_samples'), 'd')} "
            f"| {f(s.get('lost_samples'), 'd')} | {f(s.get('duplicated_samples'), 'd')} | {f(s.get('agree_fraction'), '.4f')} | {f(s.get('agree_numeric'), '.4f')} "
            f"| {s['err_last_period_mean']:.2e} | {f(s.get('update_ms_mean'), '.3f')} | {f(s.get('predict_ms_mean'), '.3f')} |"
        )
    lines += ["", ("agree (Thm 1): fraction of 1 ms steps at which every leaf active at the state was local "
              "(then eq. (13) = eq. (8) exactly); agree numeric: local vs full-tree mean equal to 1e-10, "
              "checked every 50 steps."), "Paper: mean LoG-GP update 0.3 ms; no-learning error about 2e-2 rad.", ""]
    with open(os.path.join(args.out, "summary.md"), "w") as fh:
        fh.write("\n".join(lines))
    print("\n".join(lines))
    return results


if __name__ == "__main__":
    main()
