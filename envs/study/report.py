"""Report writer of the simulated user study: markdown summary, PNG figures, raw CSV/JSON.

Figures follow paper 1: Fig. 4 (SAE and max force of low-gain / high-gain / GP), Fig. 5 (tuned
PD vs GP on the surrogate and in the study), Fig. 6 (intra- and inter-subject std), plus RL
learning curves, the tuned-PD search and example trajectories.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .metrics import ControllerSummary, moving_average

__all__ = ["findings", "fmt", "plot_all", "write_json", "write_rows_csv", "write_summary_md"]

LABELS = {"low_gain": "low gain", "high_gain": "high gain", "gp": "GP", "gp_fixed": "GP fixed hyp.",
          "tuned_pd": "tuned PD", "ppo": "PPO", "sac": "SAC", "ppo_residual": "PPO residual",
          "sac_residual": "SAC residual"}


COLORS = {"low_gain": "#1f77b4", "high_gain": "#d62728", "gp": "#2ca02c", "gp_fixed": "#98df8a", "tuned_pd": "#9467bd",
          "ppo": "#ff7f0e", "sac": "#8c564b", "ppo_residual": "#ffbb78", "sac_residual": "#c49c94"}
"""One colour per controller, shared by every figure of the report."""

SAE_DEFINITION = ("SAE (summed absolute error) = sum over the run's 200 Hz control ticks of the Cartesian position "
                  "error norm ||p_k - p_ref,k||_2 [m] (paper 1 Sec. V-A; not multiplied by dt)")


def color(name: str) -> str:
    """The report colour of controller ``name`` (grey for unknown names)."""
    return COLORS.get(name, "0.5")


def fmt(x: float | None, nd: int = 3) -> str:
    """Number for tables with ``nd`` significant digits; missing (None/NaN/inf) shown as ``n/a``."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    x = float(x)
    if x == 0:
        return "0"
    mag = int(math.floor(math.log10(abs(x))))
    if mag >= 6 or mag < -3:
        return f"{x:.{max(nd - 1, 0)}e}"
    dec = max(nd - 1 - mag, 0)
    return f"{x:.{dec}f}"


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


def _bar(ax: Any, names: Sequence[str], means: Sequence[float], stds: Sequence[float], ylabel: str, title: str,
         counts: Sequence[str] | None = None) -> None:
    """Bars in the controllers' colours; a missing value is written "n/a" (never drawn as 0);
    ``counts`` labels each bar (e.g. ``n=18, 2 failed``)."""
    x = np.arange(len(names))
    m = np.asarray(means, float)
    sd = np.asarray(stds, float)
    ok = np.isfinite(m)
    ax.bar(x[ok], m[ok], yerr=np.where(np.isfinite(sd[ok]), sd[ok], 0.0), capsize=4,
           color=[color(n) for n, k in zip(names, ok) if k], edgecolor="k", linewidth=0.5)
    top = float(np.nanmax(np.where(ok, m + np.nan_to_num(sd), np.nan))) if ok.any() else 1.0
    for i in np.nonzero(~ok)[0]:
        ax.text(x[i], 0.02 * top, "n/a", ha="center", va="bottom", fontsize=8, color="0.3")
    if counts is not None:
        for i, c in enumerate(counts):
            y = (m[i] + (sd[i] if np.isfinite(sd[i]) else 0.0)) if ok[i] else 0.08 * top
            ax.text(x[i], y + 0.02 * top, c, ha="center", va="bottom", fontsize=6.5, color="0.2")
    ax.set_xticks(x, [LABELS.get(n, n) for n in names], rotation=20)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.set_ylim(0, 1.2 * top if top > 0 else 1.0)
    ax.grid(axis="y", alpha=0.3)


def _save(fig: Any, out: Path, name: str, files: list[str]) -> None:
    """Lay out, write ``out / name`` as PNG, close the figure and record its name in ``files``."""
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    files.append(name)


def _counts(s: ControllerSummary) -> str:
    done = s.runs - s.failures
    return f"n={done}" + (f", {s.failures} failed" if s.failures else "")


def plot_all(out: Path, study: Mapping[str, ControllerSummary], surrogate: Mapping[str, ControllerSummary],
             learning_curves: Mapping[str, Mapping[str, Sequence[float]]], tuning: Sequence[Mapping[str, Any]],
             traces: Mapping[str, Mapping[str, np.ndarray]], rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Write every PNG figure into ``out``; returns the file names."""
    files = []
    names = list(study.keys())
    # Fig. 4: SAE (top) and max force (bottom), all controllers.
    fig, axes = plt.subplots(2, 1, figsize=(7.5, 7))
    _bar(axes[0], names, [study[n].sae_mean for n in names], [study[n].sae_std for n in names], "SAE [m]",
         "summed absolute error, completed test runs (bar: mean, whisker: std over runs; n = completed runs)",
         [_counts(study[n]) for n in names])
    _bar(axes[1], names, [study[n].max_force_mean for n in names], [study[n].max_force_std for n in names], "max ||u|| [N]",
         "maximum applied control-force norm per run, all test runs (mean, std over runs)",
         [f"n={study[n].runs}" for n in names])
    _save(fig, out, "fig4_sae_force.png", files)
    # Fig. 5: tuned PD vs GP, surrogate vs study.
    pair = [n for n in ("tuned_pd", "gp") if n in study and n in surrogate]
    if pair:
        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        w = 0.35
        for i, n in enumerate(pair):
            ms = np.array([surrogate[n].sae_mean, study[n].sae_mean], float)
            ss = np.array([surrogate[n].sae_std, study[n].sae_std], float)
            xs = np.arange(2) + (i - 0.5) * w
            ok = np.isfinite(ms)
            ax.bar(xs[ok], ms[ok], w, yerr=np.nan_to_num(ss[ok]), capsize=4, color=color(n), edgecolor="k", linewidth=0.5,
                   label=LABELS[n])
            for x, v, summ in zip(xs, ms, (surrogate[n], study[n])):
                ax.text(x, (v if np.isfinite(v) else 0.0), ("" if np.isfinite(v) else "n/a\n") + _counts(summ),
                        ha="center", va="bottom", fontsize=7)
        ax.set_xticks(np.arange(2), ["surrogate participant", "study participants"])
        ax.set_ylabel("SAE [m]")
        ax.legend()
        ax.grid(axis="y", alpha=0.3)
        ax.set_title("tuned PD vs GP, completed test runs (mean, std over runs)", fontsize=9)
        _save(fig, out, "fig5_surrogate_vs_study.png", files)
    # Fig. 6: intra- and inter-subject std.
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    _bar(axes[0], names, [study[n].intra_subject_std for n in names], [float("nan")] * len(names), "std of SAE [m]",
         "mean intra-subject std (over a participant's runs)", [_counts(study[n]) for n in names])
    _bar(axes[1], names, [study[n].inter_subject_std for n in names], [float("nan")] * len(names), "std of SAE [m]",
         "inter-subject std of the participants' mean SAE")
    _save(fig, out, "fig6_intra_inter_std.png", files)
    # Per-participant SAE, failed runs marked.
    parts = sorted({r["participant"] for r in rows})
    fig, ax = plt.subplots(figsize=(10, 4.2))
    w = 0.8 / max(len(names), 1)
    for i, n in enumerate(names):
        xs = np.arange(len(parts)) + (i - len(names) / 2 + 0.5) * w
        for x, p in zip(xs, parts):
            sel = [r for r in rows if r["participant"] == p and r["controller"] == n and r["phase"] == "test"]
            ok = [float(r["sae"]) for r in sel if not r["failure"]]
            nf = len(sel) - len(ok)
            if ok:
                ax.bar(x, np.mean(ok), w, color=color(n), edgecolor="k", linewidth=0.3)
            elif sel:
                ax.text(x, 1.0, "n/a", rotation=90, ha="center", va="bottom", fontsize=6, color="0.3")
            if nf:
                ax.plot([x], [1.0 if not ok else np.mean(ok)], marker="x", color="k", ms=6, mew=1.5)
        ax.bar([np.nan], [np.nan], color=color(n), label=LABELS.get(n, n))
    ax.plot([], [], "kx", label="run(s) failed (workspace limit)")
    ax.set_xticks(np.arange(len(parts)), parts, rotation=30)
    ax.set_yscale("log")
    ax.set_ylabel("mean SAE of completed test runs [m]")
    ax.set_title("per participant (x: at least one failed run; n/a: every run failed)", fontsize=9)
    ax.legend(fontsize=7, ncol=4)
    ax.grid(axis="y", alpha=0.3)
    _save(fig, out, "per_participant_sae.png", files)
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
        _save(fig, out, "tuned_pd_search.png", files)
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
            ax.plot(tr["pos"][:, 0], tr["pos"][:, 1], color=color(c), lw=1)
            lim = 0.2
            ax.plot([-lim, lim, lim, -lim, -lim], [-lim, -lim, lim, lim, -lim], color="C3", lw=0.8)
            ax.set_xlim(-0.22, 0.22)
            ax.set_ylim(-0.22, 0.22)
            ax.set_title(LABELS.get(c, c), fontsize=9)
            ax.set_xlabel("x [m]", fontsize=7)
            ax.set_ylabel("y [m]", fontsize=7)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=7)
        _save(fig, out, "trajectories.png", files)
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
        out.append((f"{lab}'s inter-subject spread is smaller than the tuned PD's",
                    bool(gp.inter_subject_std < tu.inter_subject_std),
                    f"inter-subject std {lab} {fmt(gp.inter_subject_std)} vs tuned PD {fmt(tu.inter_subject_std)}; "
                    f"intra-subject std {lab} {fmt(gp.intra_subject_std)} vs tuned PD {fmt(tu.intra_subject_std)}"))
    return out


def write_summary_md(path: Path, *, config: Mapping[str, Any], study: Mapping[str, ControllerSummary],
                     surrogate: Mapping[str, ControllerSummary], gp_frac: float, gp_timing: Mapping[str, float],
                     rl_info: Mapping[str, Mapping[str, Any]], tuning: Sequence[Mapping[str, Any]],
                     figures: Sequence[str], notes: Sequence[str], wall_s: float,
                     extra: Mapping[str, Any] | None = None) -> None:
    """Markdown summary: comparison table, surrogate table, findings, adaptation protocol, safety
    claim, learner diagnostics, RL and timing details (``extra``: the results dict of the run)."""
    extra = extra or {}
    L: list[str] = ["# Simulated user study: personalised online-learning CTC vs PD and RL", ""]
    mode = ("paper scale (`--full`)" if config.get("full") else
            "**small default: a smoke-scale version of the study** (1 lap per run instead of 5; `--full` is the paper-scale result)")
    L.append(
        f"Mode: {mode}. Participants: {config['n_participants']} study participants (`make_participants({config['n_participants']}, "
        f"seed={config['seed']})`, participant model `{extra.get('participant_model', 'n/a')}`) + the surrogate; every "
        f"setting of the learner was chosen on development participants (seed {config.get('development_seed', 'n/a')}), "
        f"never on these. {config['repetitions']} lap(s) of the rounded rectangle per run; {config['train_runs']} training "
        f"run + {config['test_runs']} test runs per controller per participant (random order); control rate "
        f"{config['control_rate']:g} Hz; wall time {wall_s:.0f} s."
    )
    L += ["", f"{SAE_DEFINITION}."]
    L += ["", "## Study participants (test runs)", ""]
    L.append("| controller | SAE mean [m] | SAE std | mean error per tick, all runs [mm] | max force mean [N] | max force std | failures / runs | completed fraction | intra-subject std | inter-subject std |")
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    for n, s in study.items():
        L.append(
            f"| {LABELS.get(n, n)} | {fmt(s.sae_mean)} | {fmt(s.sae_std)} | {fmt(1e3 * s.sae_per_tick_mean)} | {fmt(s.max_force_mean)} | {fmt(s.max_force_std)} | "
            f"{s.failures} / {s.runs} | {fmt(s.completed_fraction)} | {fmt(s.intra_subject_std)} | {fmt(s.inter_subject_std)} |"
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
    ak = extra.get("adaptation_kpi_fraction", float("nan"))
    if isinstance(ak, float) and math.isfinite(ak):
        L.append(f"- Adaptation KPI (the GP recovers better than its fixed-gain twin after a mid-run change; deliverable "
                 f"goal: at least 80 % of cases; target here: all): **{'holds' if ak >= 0.8 else 'does not hold'}**, "
                 f"{ak * 100:.0f} % of the study participants (section below).")
    ad = extra.get("adaptation") or {}
    if ad:
        first = next(iter(ad.values()))
        ctrls = [c for c in first if isinstance(first[c], dict)]
        L += ["", "## Adaptation to a mid-run change", "",
              f"One run of {config.get('adapt_repetitions')} laps per controller and participant; the participant changes "
              f"(`{first['kind']}`, magnitude {first['magnitude']:g}) at t = {first['t_change']:g} s (start of lap "
              f"{config.get('adapt_change_lap', 0) + 1}); every controller starts the run fresh. Mean tracking error "
              "[mm]: `pre` = lap before the change, `final` = last lap, `peak` = largest 0.5 s moving average after the "
              "change; `t_half` [s] = time from the change until the error has recovered half of its rise; "
              "`excess` = final - pre. The GP recovers better than its fixed-gain twin (low gain, same PD gains) when "
              "its excess is smaller.", ""]
        L.append("| participant | " + " | ".join(f"{LABELS.get(c, c)} pre / peak / final [mm] | {LABELS.get(c, c)} t_half [s]"
                                                  for c in ctrls) + " |")
        L.append("|---" * (1 + 2 * len(ctrls)) + "|")
        for pid, a in ad.items():
            cells = []
            for c in ctrls:
                e = a[c]
                if e["failure"]:
                    cells += ["failed (n/a)", "n/a"]
                else:
                    cells += [f"{fmt(1e3 * e['pre'])} / {fmt(1e3 * e['peak'])} / {fmt(1e3 * e['final'])}", fmt(e["t_half"])]
            L.append(f"| {pid} | " + " | ".join(cells) + " |")
    sf = extra.get("safety") or {}
    if sf.get("per_participant"):
        L += ["", "## Safety claim of paper 1: the GP feedforward stays within the participant's own forces", "",
              "Per participant: largest GP feedforward ||mu|| and largest applied force ||u|| over the GP's test runs, "
              "against the largest force the participant applied themselves (||F_h||) in their low-gain test runs.", "",
              "| participant | human max, low gain [N] | GP max feedforward [N] | GP max force [N] | feedforward / human | force / human |",
              "|---|---|---|---|---|---|"]
        for pid, v in sf["per_participant"].items():
            L.append(f"| {pid} | {fmt(v['human_max_low_gain'])} | {fmt(v['gp_max_feedforward'])} | {fmt(v['gp_max_force'])} | "
                     f"{fmt(v['ff_over_human'])} | {fmt(v['force_over_human'])} |")
        r = sf.get("ff_over_human_max", float("nan"))
        L.append("")
        L.append(f"Largest ratio over participants: feedforward / human = {fmt(r)}, force / human = "
                 f"{fmt(sf.get('force_over_human_max', float('nan')))}; the claim "
                 f"{'holds' if isinstance(r, float) and math.isfinite(r) and r <= 1.0 else 'does not hold'} for the feedforward.")
    dg = extra.get("learner_diagnostics_summary") or {}
    if dg:
        L += ["", "## Online learner diagnostics (mean over study participants, model after its last run)", "",
              "| GP variant | splits on q_x / q_y / qd_x / qd_y / a_x / a_y / t | hyperparameters at a bound | "
              "prequential feedforward error RMS [N] | label RMS [N] |", "|---|---|---|---|---|"]
        for n, v in dg.items():
            spl = " / ".join(fmt(x, 2) for x in v["split_fraction_per_input"])
            L.append(f"| {LABELS.get(n, n)} | {spl} | {fmt(v['hyp_at_bound_fraction'], 2)} | {fmt(v['ff_error_rms'])} | "
                     f"{fmt(v['label_rms'])} |")
    L += ["", "## LoG-GP timing per control tick", ""]
    L.append("| update+predict mean [us] | p50 [us] | p99 [us] | max [us] | ticks | 200 Hz budget [us] |")
    L.append("|---|---|---|---|---|---|")
    L.append(f"| {fmt(gp_timing.get('mean_us', float('nan')), 1)} | {fmt(gp_timing.get('p50_us', float('nan')), 1)} | "
             f"{fmt(gp_timing.get('p99_us', float('nan')), 1)} | {fmt(gp_timing.get('max_us', float('nan')), 1)} | "
             f"{gp_timing.get('ticks', 0)} | 5000 |")
    L.append("")
    L.append("Timed with `time.perf_counter` around the LoG-GP update and prediction inside the loop, on a shared "
             "2-core CPU under load from other processes.")
    if rl_info:
        L += ["", "## RL baselines (stable-baselines3)", "", "| policy | algorithm | timesteps | wall time [s] | steps/s | loaded from disk | final mean return |", "|---|---|---|---|---|---|---|"]
        for n, info in rl_info.items():
            L.append(
                f"| {LABELS.get(n, n)} | {info.get('algo')} | {info.get('timesteps')} | {fmt(info.get('wall_s', float('nan')), 1)} | "
                f"{fmt(info.get('steps_per_s', float('nan')))} | {info.get('loaded', False)} | {fmt(info.get('final_return', float('nan')))} |"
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


def plot_adaptation(out: Path, adaptation: Mapping[str, Mapping[str, Any]], traces: Mapping[str, Mapping[str, np.ndarray]],
                    dt: float) -> list[str]:
    """Adaptation protocol figures: tracking error over time around the change (first participant)
    and, per participant, the excess error of the last lap over the lap before the change."""
    files: list[str] = []
    pids = list(adaptation)
    if not pids:
        return files
    ctrls = [c for c in next(iter(adaptation.values())) if isinstance(next(iter(adaptation.values()))[c], dict)]
    p0 = pids[0]
    a0 = adaptation[p0]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ns = max(1, int(round(0.5 / dt)))
    for c in ctrls:
        e = traces.get(p0, {}).get(c)
        if e is None or len(e) == 0:
            continue
        es = moving_average(e, ns)
        ax.plot(np.arange(len(e)) * dt, 1e3 * es, color=color(c), lw=1.2,
                label=LABELS.get(c, c) + (" (failed)" if a0[c]["failure"] else ""))
        if a0[c]["failure"]:
            ax.plot([(len(e) - 1) * dt], [1e3 * es[-1]], "kx", ms=8, mew=2)
    ax.axvline(a0["t_change"], color="k", ls=":", lw=1)
    ax.text(a0["t_change"], ax.get_ylim()[1] * 0.95, f" {a0['kind']} ({a0['magnitude']:g})", fontsize=8, va="top")
    ax.set_xlabel("time in run [s]")
    ax.set_ylabel("tracking error ||p - p_ref|| [mm]\n(0.5 s moving average)")
    ax.set_title(f"adaptation protocol, participant {p0}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, out, "adaptation_trace.png", files)
    fig, ax = plt.subplots(figsize=(9, 3.8))
    w = 0.8 / max(len(ctrls), 1)
    for i, c in enumerate(ctrls):
        xs = np.arange(len(pids)) + (i - len(ctrls) / 2 + 0.5) * w
        for x, p in zip(xs, pids):
            ent = adaptation[p][c]
            v = ent["excess_final"]
            if ent["failure"] or not math.isfinite(v):
                ax.plot([x], [0.0], "kx", ms=7, mew=1.5)
            else:
                ax.bar(x, 1e3 * v, w, color=color(c), edgecolor="k", linewidth=0.3)
        ax.bar([np.nan], [np.nan], color=color(c), label=LABELS.get(c, c))
    ax.plot([], [], "kx", label="run failed (n/a)")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(np.arange(len(pids)), pids, rotation=30)
    ax.set_ylabel("last lap minus lap before change:\nmean tracking error [mm]")
    ax.set_title("how far the change still shows at the end of the run (lower is better; one run each)", fontsize=9)
    ax.legend(fontsize=7, ncol=4)
    ax.grid(axis="y", alpha=0.3)
    _save(fig, out, "adaptation_excess.png", files)
    return files
