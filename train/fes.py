#!/usr/bin/env python
"""A therapy session with FES elbow flexion, learning the stimulation map online.

Runs one seeded therapy session per controller on ``rehyb/FESElbow-v0`` (same patient, same
calibration staircase at the start):

* ``online`` -- CTC + PD (paper eqs. (14)-(15)) through the LoG-GP stimulation map learned every
  tick (paper 1 Sec. III-B, eqs. (10)-(12)) with the error-bound fallback (paper 3 eqs. (9)-(12));
* ``fixed``  -- the same CTC + PD through the session-start recruitment-curve calibration;
* ``pid``    -- a model-free PID on the elbow angle.

and writes to ``--out`` (default ``results/fes``):

* ``summary.md``          -- table: tracking RMSE (first/last third, all), stimulation mean/max,
                             charge delivered, fitness / fatigue at the end, fallback fraction,
                             map relative error vs the hidden truth, tick time; PID vs online map;
* ``tracking_error.png``  -- tracking error over time (RMS over one reference period) + fitness mu;
* ``stimulation.png``     -- stimulation used over time, online fallbacks and error bound;
* ``map_start_end.png``   -- learned (online), fixed and true stimulation-to-torque maps at the
                             start, early and end of the therapy;
* ``runs.csv``            -- per tick of every run: controller, t, q, q_ref, error, stimulation,
                             fallback, eta, mu;
* ``results.json``        -- all numbers, calibration samples, patient parameters, map snapshots.

Default: a 180 s session (fitness drops to ~0.6; a few minutes on 2 cores); ``--full``: 600 s.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from typing import Any

CONTROLLERS = ("online", "fixed", "pid")


def _load() -> None:
    """Heavy imports, after argparse (``--help`` answers without loading torch / MuJoCo / matplotlib)."""
    global np, torch, tqdm, plt, T64, FESElbowEnv, sample_muscle_params, MapController, OnlineStimulationMap
    global PIDStimController, run_session, session_metrics, DEFAULT_PULSE_WIDTH_US
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import torch
    from tqdm import tqdm

    from rehyb_envs.fes_elbow import FESElbowEnv
    from rehyb_envs.fes_muscle import sample_muscle_params
    from rehyb_torch.fes import MapController, OnlineStimulationMap, PIDStimController, run_session, session_metrics
    from rehyb_torch.fes.session import DEFAULT_PULSE_WIDTH_US

    T64 = torch.float64


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/fes", help="output folder (default: results/fes)")
    p.add_argument("--duration", type=float, default=180.0, help="session length incl. calibration [s] (default 180)")
    p.add_argument("--full", action="store_true", help="a 600 s (10 min) session")
    p.add_argument("--seed", type=int, default=0, help="env seed (sensor noise, start jitter)")
    p.add_argument("--patient-seed", type=int, default=None, help="sampled patient (default: nominal muscle)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help=f"comma-separated subset of {CONTROLLERS}")
    p.add_argument("--eval-every", type=int, default=2, help="map-vs-truth evaluation every N ticks (default 2)")
    return p.parse_args(argv)


def make_controller(name: str, env: FESElbowEnv) -> Any:
    if name == "online":
        upper = (2.6, 5.0, 60.0, env.session_duration)
        return lambda cal: MapController(env.dynamics, OnlineStimulationMap(cal, upper=upper), cal, dt=env.dt)
    if name == "fixed":
        return lambda cal: MapController(env.dynamics, cal, cal, dt=env.dt)
    if name == "pid":
        return lambda cal: PIDStimController(dt=env.dt)
    raise ValueError(f"unknown controller {name!r}; choose from {CONTROLLERS}")


def rolling_rms(t: np.ndarray, x: np.ndarray, window: float) -> np.ndarray:
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    n = max(1, min(len(x), int(round(window / dt))))
    c = np.cumsum(np.concatenate([[0.0], x**2]))
    out = np.sqrt((c[n:] - c[:-n]) / n)
    return np.concatenate([np.full(n - 1, np.nan), out])


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    _load()
    duration = 600.0 if args.full else args.duration
    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    for c in names:
        if c not in CONTROLLERS:
            raise SystemExit(f"--controllers: unknown {c!r}; choose from {CONTROLLERS}")
    os.makedirs(args.out, exist_ok=True)
    from rehyb_torch.threads import experiment_threads

    experiment_threads(1)  # per-tick scalar work: one thread for the glue and the library
    muscle = sample_muscle_params(args.patient_seed) if args.patient_seed is not None else None
    env = FESElbowEnv(muscle=muscle, patient_seed=args.patient_seed, session_duration=duration)

    q_probe = 1.5  # the top of the flexion reference, where qd ~ 0: a visited state for qd = 0
    grid = np.linspace(15.0, 58.0, 44)
    snaps: dict[str, dict[str, Any]] = {}
    logs: dict[str, dict[str, Any]] = {}
    walls: dict[str, float] = {}
    for name in names:
        snap_ticks: dict[int, str] = {}
        steps_total = env.max_steps

        def cb(k: int, obs: np.ndarray, ctrl: Any, e: Any, _name: str = name) -> None:
            if not snap_ticks:  # first therapy tick: schedule start / early (2 periods) / end
                n_ther = steps_total - int(round(obs[5] / env.dt))
                snap_ticks.update({0: "start", int(round(2 * env.ref_period / env.dt)): "early", n_ther - 1: "end"})
            if k in snap_ticks and hasattr(ctrl, "map_torque"):
                t = float(obs[5])
                I = torch.tensor(grid, dtype=T64)
                z = torch.zeros_like(I)
                learned = ctrl.map_torque(z + q_probe, z, I, z + t).numpy()
                true = e.unwrapped.true_map(q_probe, 0.0, grid)
                snaps.setdefault(_name, {})[snap_ticks[k]] = {
                    "t": t, "mu": e.unwrapped.muscle_state()["mu"], "learned": learned.tolist(), "true": np.asarray(true).tolist()}

        with tqdm(total=env.max_steps, desc=f"{name:>6} session", unit="tick", leave=True) as bar:
            tic = time.perf_counter()
            log = run_session(env, make_controller(name, env), seed=args.seed, eval_every=args.eval_every,
                              progress=bar, callback=cb)
            walls[name] = time.perf_counter() - tic
        logs[name] = log

    metrics = {n: session_metrics(logs[n]) for n in names}
    t0 = logs[names[0]]["therapy_start"]

    def visited_band(n: str, t_snap: float) -> tuple[float, float] | None:
        """Effective-stimulation range used near (q_probe, qd ~ 0) within one period of t_snap."""
        lg = logs[n]
        sel = (np.abs(lg["t"] - t_snap) <= env.ref_period) & (np.abs(lg["q"] - q_probe) < 0.06) & (np.abs(lg["qd"]) < 0.25)
        sf = lg["stim_filt"][sel]
        sf = sf[np.isfinite(sf)]
        return (float(sf.min()) - 1.0, float(sf.max()) + 1.0) if sf.size else None

    for n in snaps:
        for s_ in snaps[n].values():
            band = visited_band(n, s_["t"])
            s_["visited_band"] = band
            tr, le = np.asarray(s_["true"]), np.asarray(s_["learned"])
            s_["rel_error_grid"] = float(np.linalg.norm(le - tr) / np.linalg.norm(tr))
            if band is not None:
                inb = (grid >= band[0]) & (grid <= band[1])
                if inb.any():
                    s_["rel_error_visited"] = float(np.linalg.norm(le[inb] - tr[inb]) / np.linalg.norm(tr[inb]))

    # ---------------------------------------------------------------- summary.md
    lines = [
        f"# FES elbow therapy session ({duration:.0f} s, seed {args.seed}, "
        f"patient {env.participant_id})",
        "",
        f"Calibration staircase: {len(logs[names[0]]['calibration']['stim'])} levels, therapy from t = {t0:.1f} s; "
        f"fitness mu {logs[names[0]]['mu'][0]:.3f} -> {logs[names[0]]['mu'][-1]:.3f}. Timings under a shared 2-core machine.",
        "",
        "| controller | RMSE first third [rad] | RMSE last third [rad] | RMSE all [rad] | stim mean [mA] | stim max [mA] "
        "| charge [mC] | fitness mu at end | fatigue at end (1 - mu) "
        "| fallback fraction | map rel. error first third | map rel. error last third | tick median [us] | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n in names:
        m = metrics[n]
        me = f"{m['map_rel_error_early']:.4f}" if "map_rel_error_early" in m else "-"
        ml = f"{m['map_rel_error_late']:.4f}" if "map_rel_error_late" in m else "-"
        lines.append(f"| {n} | {m['rmse_early']:.4f} | {m['rmse_late']:.4f} | {m['rmse_all']:.4f} | {m['stim_mean']:.2f} | "
                     f"{m['stim_max']:.2f} | {m['charge_mC']:.1f} | {m['mu_end']:.3f} | {m['fatigue_end']:.3f} | "
                     f"{m['fallback_fraction']:.4f} | {me} | {ml} | {m['step_us_median']:.0f} | {walls[n]:.1f} |")
    lines += ["", "Map relative error = ||f_model - f_true|| / ||f_true|| over the visited (q, qd, effective stimulation) "
              "against the env's hidden steady-state map at the current fitness. Charge: therapy-phase stimulation "
              f"charge (amplitude x {DEFAULT_PULSE_WIDTH_US:.0f} us pulse width x pulse rate, integrated). "
              "The PID has no map: '-' in the map columns.", ""]
    if "pid" in metrics and "online" in metrics:
        mo, mp = metrics["online"], metrics["pid"]
        as_good = mp["rmse_late"] <= 1.1 * mo["rmse_late"]
        lines += [f"PID vs online map: late-third RMSE {mp['rmse_late']:.4f} vs {mo['rmse_late']:.4f} rad "
                  f"({'the PID tracks as well as the learned map here' if as_good else 'the learned map tracks better'}); "
                  f"charge {mp['charge_mC']:.1f} vs {mo['charge_mC']:.1f} mC; fatigue at the end {mp['fatigue_end']:.3f} vs "
                  f"{mo['fatigue_end']:.3f}.", ""]
    if "online" in snaps:
        lines += [f"Map snapshots at q = {q_probe} rad, qd = 0 (top of the reference), relative error against the true "
                  "map on the stimulation range visited there within one period (and over the whole grid 15-58 mA, "
                  "which includes stimulation levels never applied at this posture):", "",
                  "| when | t [s] | mu | visited I [mA] | online, visited | fixed, visited | online, whole grid | fixed, whole grid |",
                  "|---|---|---|---|---|---|---|---|"]
        fixed_curve = None
        if "fixed" in snaps and "start" in snaps["fixed"]:
            fixed_curve = np.asarray(snaps["fixed"]["start"]["learned"])
        for when in ("start", "early", "end"):
            s = snaps["online"].get(when)
            if s is None:
                continue
            tr = np.asarray(s["true"])
            band = s.get("visited_band")
            relf_g = np.linalg.norm(fixed_curve - tr) / np.linalg.norm(tr) if fixed_curve is not None else float("nan")
            relf_v = float("nan")
            if band is not None and fixed_curve is not None:
                inb = (grid >= band[0]) & (grid <= band[1])
                if inb.any():
                    relf_v = np.linalg.norm(fixed_curve[inb] - tr[inb]) / np.linalg.norm(tr[inb])
            bs = f"{band[0]:.1f}-{band[1]:.1f}" if band is not None else "-"
            lines.append(f"| {when} | {s['t']:.1f} | {s['mu']:.3f} | {bs} | {s.get('rel_error_visited', float('nan')):.4f} | "
                         f"{relf_v:.4f} | {s['rel_error_grid']:.4f} | {relf_g:.4f} |")
    lines += ["", "Patient parameters (hidden from the controllers):", "", "| parameter | value |", "|---|---|"]
    lines += [f"| {k} | {v:.4g} |" for k, v in env.patient_parameters().items()]
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write("\n".join(lines) + "\n")

    # ---------------------------------------------------------------- figures
    colors = {"online": "tab:blue", "fixed": "tab:red", "pid": "tab:green"}
    fig, ax = plt.subplots(figsize=(8, 4))
    for n in names:
        lg = logs[n]
        ax.plot(lg["t"], rolling_rms(lg["t"], lg["err"], env.ref_period), color=colors[n], label=n)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"tracking error, RMS over {env.ref_period:.0f} s [rad]")
    ax.set_yscale("log")
    ax2 = ax.twinx()
    for n in names:  # each controller's stimulation fatigues the muscle differently
        ax2.plot(logs[n]["t"], logs[n]["mu"], ":", color=colors[n], label=f"fitness mu, {n} (hidden)")
    ax2.set_ylabel("fitness mu")
    ax.axvline(t0, color="0.6", lw=0.8)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8)
    ax.set_title("FES elbow: tracking error over the therapy session")
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "tracking_error.png"), dpi=120)
    plt.close(fig)

    fig, axs = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for n in names:
        lg = logs[n]
        axs[0].plot(lg["t"], lg["stim"], color=colors[n], lw=0.4, alpha=0.7, label=n)
    axs[0].set_ylabel("stimulation [mA]")
    axs[0].legend(fontsize=8)
    if "online" in logs:
        lg = logs["online"]
        axs[1].plot(lg["t"], lg["eta"], color="tab:blue", lw=0.5, label="error bound eta at I*")
        fb = lg["fallback"]
        axs[1].plot(lg["t"][fb], lg["eta"][fb], "r.", ms=3, label=f"fallback ({fb.mean():.2%} of ticks)")
        axs[1].axhline(float(lg["controller"].eta_max), color="k", ls="--", lw=0.8, label="eta_max")
        axs[1].set_yscale("log")
        axs[1].set_ylabel("eta [N m]")
        axs[1].legend(fontsize=8)
    axs[1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "stimulation.png"), dpi=120)
    plt.close(fig)

    if "online" in snaps:
        fig, ax = plt.subplots(figsize=(6.5, 4.5))
        styles = {"start": ":", "early": "--", "end": "-"}
        for when, s in snaps["online"].items():
            ax.plot(grid, s["true"], "k" + styles[when], lw=1.5, label=f"true, {when} (mu={s['mu']:.2f})")
            ax.plot(grid, s["learned"], color="tab:blue", ls=styles[when], label=f"online learned, {when}")
            if s.get("visited_band") is not None and when in ("start", "end"):
                ax.axvspan(*s["visited_band"], color="tab:blue" if when == "end" else "0.7", alpha=0.12)
        if "fixed" in snaps and "start" in snaps["fixed"]:
            ax.plot(grid, snaps["fixed"]["start"]["learned"], color="tab:red", label="fixed calibration")
        ax.set_xlabel("effective stimulation [mA]")
        ax.set_ylabel("elbow torque [N m]")
        ax.set_title(f"stimulation-to-torque map at q = {q_probe} rad, qd = 0\n(shaded: stimulation visited there, start/end)",
                     fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(os.path.join(args.out, "map_start_end.png"), dpi=120)
        plt.close(fig)

    # ---------------------------------------------------------------- raw data
    with open(os.path.join(args.out, "runs.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["controller", "t", "q", "q_ref", "err", "stim", "fallback", "eta", "mu"])
        for n in names:
            lg = logs[n]
            for k in range(len(lg["t"])):
                w.writerow([n, f"{lg['t'][k]:.3f}", f"{lg['q'][k]:.6f}", f"{lg['q_ref'][k]:.6f}", f"{lg['err'][k]:.6f}",
                            f"{lg['stim'][k]:.4f}", int(lg["fallback"][k]), f"{lg['eta'][k]:.5g}", f"{lg['mu'][k]:.5f}"])
    summary = {
        "duration_s": duration, "seed": args.seed, "patient": env.participant_id,
        "patient_parameters": env.patient_parameters(), "therapy_start_s": t0,
        "metrics": metrics, "wall_s": walls,
        "calibration": {k: v.tolist() for k, v in logs[names[0]]["calibration"].items()},
        "calibration_map": {k: float(v) for k, v in logs[names[0]]["calibration_map"].state_dict().items()},
        "map_snapshots": {"q": q_probe, "stim_grid": grid.tolist(), **snaps},
    }
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print("\n".join(lines[:6 + len(names)]))
    print("\n".join(ln for ln in lines if ln.startswith("PID vs online map")))
    print(f"wrote {args.out}/summary.md, results.json, runs.csv, tracking_error.png, stimulation.png, map_start_end.png")


if __name__ == "__main__":
    main()
