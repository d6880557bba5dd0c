"""Report writer of the simulated user study: markdown summary, PNG figures, raw CSV/JSON.

Figures follow paper 1: Fig. 4 (SAE and max force of low-gain / high-gain / GP), Fig. 5 (tuned
PD vs GP on the surrogate and in the study), Fig. 6 (intra- and inter-subject std), plus RL
learning curves, the tuned-PD search and example trajectories.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from study_metrics import ControllerSummary  # noqa: E402

__all__ = ["write_rows_csv", "write_json", "plot_all", "findings", "write_summary_md", "fmt"]

LABELS = {
    "low_gain": "low gain",
    "high_gain": "high gain",
    "gp": "GP",
    "gp_fixed": "GP fixed hyp.",
    "tuned_pd": "tuned PD",
    "ppo": "PPO",
    "sac": "SAC",
    "ppo_residual": "PPO residual",
    "sac_residual": "SAC residual",
}


def fmt(x: float, nd: int = 3) -> str:
    """Compact number formatting for tables (NaN shown as ``n/a``)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    if abs(x) >= 1000 or (abs(x) < 1e-3 and x != 0):
        return f"{x:.{nd}g}"
    return f"{x:.{nd}f}"


def write_rows_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Raw per-run rows as CSV (one line per run, every run including failures)."""
    if not rows:
        raise ValueError("rows must be non-empty")
    keys = list(rows[0].keys())
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in keys})


def write_json(path: Path, obj: Any) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=2, default=float)


def _bar(ax: Any, names: Sequence[str], means: Sequence[float], stds: Sequence[float], ylabel: str, title: str) -> None:
    x = np.arange(len(names))
    m = np.nan_to_num(np.asarray(means, float))
    s = np.nan_to_num(np.asarray(stds, float))
    ax.bar(x, m, yerr=s, capsize=4, color=[f"C{i}" for i in range(len(names))])
    ax.set_xticks(x, [LABELS.get(n, n) for n in names], rotation=20)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)


def plot_all(
    out: Path,
    study: Mapping[str, ControllerSummary],
    surrogate: Mapping[str, ControllerSummary],
    learning_curves: Mapping[str, Mapping[str, Sequence[float]]],
    tuning: Sequence[Mapping[str, Any]],
    traces: Mapping[str, Mapping[str, np.ndarray]],
    rows: Sequence[Mapping[str, Any]],
) -> list[str]:
    """Write every PNG figure into ``out``; returns the file names."""
    files = []
    names = list(study.keys())
    # Fig. 4: SAE (top) and max force (bottom), all controllers.
    fig, axes = plt.subplots(2, 1, figsize=(7, 6.5))
    _bar(axes[0], names, [study[n].sae_mean for n in names], [study[n].sae_std for n in names], "SAE [m]", "summed absolute error, test runs (completed)")
    _bar(axes[1], names, [study[n].max_force_mean for n in names], [study[n].max_force_std for n in names], "max ||u|| [N]", "maximum applied control-force norm per run")
    fig.tight_layout()
    fig.savefig(out / "fig4_sae_force.png", dpi=110)
    plt.close(fig)
    files.append("fig4_sae_force.png")
    # Fig. 5: tuned PD vs GP, surrogate vs study.
    pair = [n for n in ("tuned_pd", "gp") if n in study and n in surrogate]
    if pair:
        fig, ax = plt.subplots(figsize=(6, 4))
        w = 0.35
        for i, n in enumerate(pair):
            ms = [surrogate[n].sae_mean, study[n].sae_mean]
            ss = [surrogate[n].sae_std, study[n].sae_std]
            ax.bar(np.arange(2) + (i - 0.5) * w, np.nan_to_num(ms), w, yerr=np.nan_to_num(ss), capsize=4, label=LABELS[n])
        ax.set_xticks(np.arange(2), ["surrogate participant", "user study"])
        ax.set_ylabel("SAE [m]")
        ax.legend()
        ax.grid(axis="y", alpha=0.3)
        ax.set_title("tuned PD vs GP (Fig. 5 style)", fontsize=10)
        fig.tight_layout()
        fig.savefig(out / "fig5_surrogate_vs_study.png", dpi=110)
        plt.close(fig)
        files.append("fig5_surrogate_vs_study.png")
    # Fig. 6: intra- and inter-subject std.
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    _bar(axes[0], names, [study[n].intra_subject_std for n in names], [0] * len(names), "std of SAE [m]", "mean intra-subject std")
    _bar(axes[1], names, [study[n].inter_subject_std for n in names], [0] * len(names), "std of SAE [m]", "inter-subject std of mean SAE")
    fig.tight_layout()
    fig.savefig(out / "fig6_intra_inter_std.png", dpi=110)
    plt.close(fig)
    files.append("fig6_intra_inter_std.png")
    # Per-participant SAE.
    parts = sorted({r["participant"] for r in rows})
    fig, ax = plt.subplots(figsize=(9, 4))
    w = 0.8 / max(len(names), 1)
    for i, n in enumerate(names):
        vals = []
        for p in parts:
            s = [float(r["sae"]) for r in rows if r["participant"] == p and r["controller"] == n and r["phase"] == "test" and not r["failure"]]
            vals.append(np.mean(s) if s else np.nan)
        ax.bar(np.arange(len(parts)) + (i - len(names) / 2 + 0.5) * w, np.nan_to_num(vals), w, label=LABELS.get(n, n))
    ax.set_xticks(np.arange(len(parts)), parts, rotation=30)
    ax.set_yscale("log")
    ax.set_ylabel("mean test SAE [m]")
    ax.legend(fontsize=8, ncol=3)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "per_participant_sae.png", dpi=110)
    plt.close(fig)
    files.append("per_participant_sae.png")
    # RL learning curves.
    if learning_curves:
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for n, lc in learning_curves.items():
            if len(lc.get("timesteps", [])):
                ax.plot(lc["timesteps"], lc["episode_return"], marker=".", label=LABELS.get(n, n))
        ax.set_xlabel("training timesteps")
        ax.set_ylabel("episode return")
        ax.set_title("RL learning curves (training participants)", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "rl_learning_curves.png", dpi=110)
        plt.close(fig)
        files.append("rl_learning_curves.png")
    # Tuned-PD search.
    if tuning:
        kp = [t["kp"] for t in tuning]
        fig, ax1 = plt.subplots(figsize=(6.5, 4))
        ax1.plot(kp, [t["sae"] for t in tuning], "o-", color="C0", label="SAE")
        ax1.set_xscale("log")
        ax1.set_xlabel("k_p (k_d = k_p / 10)")
        ax1.set_ylabel("SAE [m]", color="C0")
        ax2 = ax1.twinx()
        ax2.plot(kp, [t["max_force"] for t in tuning], "s--", color="C3", label="max force")
        ax2.set_ylabel("max ||u|| [N]", color="C3")
        best = [t for t in tuning if t.get("chosen")]
        if best:
            ax1.axvline(best[0]["kp"], color="k", alpha=0.4, ls=":")
        ax1.set_title("tuned-PD search on the surrogate participant", fontsize=10)
        fig.tight_layout()
        fig.savefig(out / "tuned_pd_search.png", dpi=110)
        plt.close(fig)
        files.append("tuned_pd_search.png")
    # Example trajectories.
    if traces:
        order = [c for c in names if c in traces] + [c for c in traces if c not in names]
        ncol = min(4, len(order))
        nrow = int(math.ceil(len(order) / ncol))
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 3.0 * nrow), squeeze=False)
        for ax in axes.ravel()[len(order):]:
            ax.axis("off")
        for ax, c in zip(axes.ravel(), order):
            tr = traces[c]
            ax.plot(tr["pos_ref"][:, 0], tr["pos_ref"][:, 1], "--", color="0.5", lw=1)
            ax.plot(tr["pos"][:, 0], tr["pos"][:, 1], color="C2", lw=1)
            lim = 0.2
            ax.plot([-lim, lim, lim, -lim, -lim], [-lim, -lim, lim, lim, -lim], color="C3", lw=0.8)
            ax.set_xlim(-0.22, 0.22)
            ax.set_ylim(-0.22, 0.22)
            ax.set_title(LABELS.get(c, c), fontsize=9)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=7)
        fig.tight_layout()
        fig.savefig(out / "trajectories.png", dpi=110)
        plt.close(fig)
        files.append("trajectories.png")
    return files


def findings(study: Mapping[str, ControllerSummary], gp_frac: float, gp_name: str = "gp") -> list[tuple[str, bool | None, str]]:
    """The paper's findings checked against the measured numbers: ``(claim, holds, evidence)``.

    "Far better" / "well below" are read as: GP mean SAE at most half of low gain's, GP mean max
    force at most half of high gain's (stated in the claim text)."""
    out: list[tuple[str, bool | None, str]] = []
    lo, hi, gp, tu = (study.get(k) for k in ("low_gain", "high_gain", gp_name, "tuned_pd"))
    lab = LABELS.get(gp_name, gp_name)
    if lo and gp:
        ratio = gp.sae_mean / lo.sae_mean if lo.sae_mean > 0 else float("nan")
        tick = gp.sae_per_tick_mean / lo.sae_per_tick_mean if lo.sae_per_tick_mean > 0 else float("nan")
        out.append((
            f"{lab} tracks far better than low-gain PD (mean SAE at most half of low gain's)",
            bool(ratio <= 0.5) if math.isfinite(ratio) else None,
            f"SAE {lab} {fmt(gp.sae_mean)} vs low gain {fmt(lo.sae_mean)} (ratio {fmt(ratio)}; per-tick error ratio over all runs "
            f"{fmt(tick)}); failures {lab} {gp.failures}, low gain {lo.failures}",
        ))
    if hi and gp:
        ratio = gp.max_force_mean / hi.max_force_mean if hi.max_force_mean > 0 else float("nan")
        out.append((
            f"{lab}'s max force stays well below high-gain PD's (mean max force at most half)",
            bool(ratio <= 0.5) if math.isfinite(ratio) else None,
            f"max force {lab} {fmt(gp.max_force_mean)} N vs high gain {fmt(hi.max_force_mean)} N (ratio {fmt(ratio)})",
        ))
    if tu and gp:
        out.append((
            f"{lab}'s inter-subject spread is smaller than the tuned PD's",
            bool(gp.inter_subject_std < tu.inter_subject_std),
            f"inter-subject std {lab} {fmt(gp.inter_subject_std)} vs tuned PD {fmt(tu.inter_subject_std)}; "
            f"intra-subject std {lab} {fmt(gp.intra_subject_std)} vs tuned PD {fmt(tu.intra_subject_std)}",
        ))
    return out


def write_summary_md(
    path: Path,
    *,
    config: Mapping[str, Any],
    study: Mapping[str, ControllerSummary],
    surrogate: Mapping[str, ControllerSummary],
    gp_frac: float,
    gp_timing: Mapping[str, float],
    rl_info: Mapping[str, Mapping[str, Any]],
    tuning: Sequence[Mapping[str, Any]],
    figures: Sequence[str],
    notes: Sequence[str],
    wall_s: float,
) -> None:
    """Markdown summary: comparison table, surrogate table, findings, RL and timing details."""
    L: list[str] = ["# Simulated user study: personalised online-learning CTC vs PD and RL", ""]
    L.append(
        f"Participants: {config['n_participants']} study + surrogate; {config['repetitions']} repetition(s) of the "
        f"rounded rectangle per run; {config['train_runs']} training run + {config['test_runs']} test runs per "
        f"controller per participant (random order, seed {config['seed']}); control rate {config['control_rate']} Hz. "
        f"Mode: {'full' if config.get('full') else 'small default'}; wall time {wall_s:.0f} s."
    )
    L += ["", "## Study participants (test runs)", ""]
    L.append("| controller | SAE mean [m] | SAE std | mean error per tick, all runs [mm] | max force mean [N] | max force std | failures / runs | completed fraction | intra-subject std | inter-subject std |")
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    for n, s in study.items():
        L.append(
            f"| {LABELS.get(n, n)} | {fmt(s.sae_mean)} | {fmt(s.sae_std)} | {fmt(1e3 * s.sae_per_tick_mean, 2)} | {fmt(s.max_force_mean)} | {fmt(s.max_force_std)} | "
            f"{s.failures} / {s.runs} | {fmt(s.completed_fraction, 2)} | {fmt(s.intra_subject_std)} | {fmt(s.inter_subject_std)} |"
        )
    L += ["", "SAE statistics (mean, std, intra/inter-subject std) use completed runs only, as paper 1 Fig. 4 does; "
          "failed runs (workspace limit) are counted in the failures column, enter the per-tick error and the "
          "max-force statistics, and are listed in `runs.csv`.", ""]
    L += ["## Surrogate participant (test runs)", "", "| controller | SAE mean [m] | SAE std | max force mean [N] | failures / runs |", "|---|---|---|---|---|"]
    for n, s in surrogate.items():
        L.append(f"| {LABELS.get(n, n)} | {fmt(s.sae_mean)} | {fmt(s.sae_std)} | {fmt(s.max_force_mean)} | {s.failures} / {s.runs} |")
    L += ["", "## Do the paper's findings hold in simulation?", ""]
    for gp_name in [n for n in ("gp", "gp_fixed") if n in study]:
        for claim, holds, ev in findings(study, gp_frac, gp_name):
            verdict = "**holds**" if holds else ("**does not hold**" if holds is False else "**undetermined**")
            L.append(f"- {claim}: {verdict}. {ev}.")
    L.append(f"- GP beats the same low-gain PD without GP for {gp_frac * 100:.0f} % of the study participants "
             "(deliverable KPI: at least 80 %).")
    for n in notes:
        L.append(f"- {n}")
    L += ["", "## LoG-GP timing per control tick", ""]
    L.append("| update+predict mean [us] | p50 [us] | p99 [us] | max [us] | ticks | 200 Hz budget [us] |")
    L.append("|---|---|---|---|---|---|")
    L.append(
        f"| {fmt(gp_timing.get('mean_us', float('nan')), 1)} | {fmt(gp_timing.get('p50_us', float('nan')), 1)} | "
        f"{fmt(gp_timing.get('p99_us', float('nan')), 1)} | {fmt(gp_timing.get('max_us', float('nan')), 1)} | "
        f"{gp_timing.get('ticks', 0)} | 5000 |"
    )
    L.append("")
    L.append("Timed with `time.perf_counter` around the LoG-GP update and prediction inside the loop, on a shared "
             "2-core CPU under load from other processes.")
    if rl_info:
        L += ["", "## RL baselines (stable-baselines3)", "", "| policy | algorithm | timesteps | wall time [s] | steps/s | loaded from disk | final mean return |", "|---|---|---|---|---|---|---|"]
        for n, info in rl_info.items():
            L.append(
                f"| {LABELS.get(n, n)} | {info.get('algo')} | {info.get('timesteps')} | {fmt(info.get('wall_s', float('nan')), 1)} | "
                f"{fmt(info.get('steps_per_s', float('nan')), 0)} | {info.get('loaded', False)} | {fmt(info.get('final_return', float('nan')), 2)} |"
            )
    if tuning:
        L += ["", "## Tuned-PD search on the surrogate (paper 1 Sec. V-C)", "",
              "Cost J = SAE/SAE_low + w * Fmax/Fmax_high (one run each, failures cost inf); the cautious choice is the "
              "lowest gain whose cost is within the tolerance of the minimum.", "",
              "| k_p | k_d | SAE [m] | max force [N] | failure | cost J | chosen |", "|---|---|---|---|---|---|---|"]
        for t in tuning:
            L.append(f"| {fmt(t['kp'], 3)} | {fmt(t['kd'], 3)} | {fmt(t['sae'])} | {fmt(t['max_force'])} | {t['failure']} | {fmt(t['cost'])} | {'yes' if t.get('chosen') else ''} |")
    L += ["", "## Files", ""]
    L += [f"- `{f}`" for f in figures]
    L += ["- `runs.csv`: one row per run (every run, failures included)", "- `results.json`: summaries, config, timings, tuning, RL info",
          "- `policies/`: saved RL policies (reuse with `--load-policies`)", ""]
    path.write_text("\n".join(L))
