"""Benchmark: online-learned FES stimulation map vs fixed calibration vs PID.

One therapy session per controller on ``rehyb/FESElbow-v0`` (same patient, same seed, same
calibration staircase), measured side by side in this run:

* ``rmse_late``: elbow tracking RMSE [rad] over the last third of the therapy phase;
* ``map_rel_error_late``: ||f_model - f_true|| / ||f_true|| of the stimulation-to-torque map
  against the env's hidden true map, over the states visited in the last third;
* ``fallback_fraction``: share of therapy ticks where the error bound made the online controller
  fall back to the conservative stimulation;
* ``update_predict_us_p99``: p99 of one LoG-GP map update + one single-point prediction on the
  learned map (replaying the late-third samples), microseconds of thread CPU time (the 2 cores of
  the dev machine are shared, so wall-clock p99 measures the scheduler; it is reported as
  ``update_predict_us_p99_wall``); ``control_tick_us_p99``: p99 wall time of a whole online control
  tick (update + secant inverse + error bound) measured in the loop.

Learner peer, side by side on the online session's own sample stream (prequential: predict each
sample before learning it): the LoG-GP map vs an exact GP (``rehyb_torch.gp.ExactGP``) on the
last ``--window`` samples, refactorised every update, same prior, scaling and hyperparameters.

Beyond tracking, per controller: ``charge_mC`` (stimulation charge delivered in the therapy phase,
pulse amplitude x ``--pulse-width-us`` x pulse rate, integrated) and ``fatigue_end`` (1 - Riener's
fitness mu at the end of the session). Extra scenarios (same three controllers, reported under
``"scenarios"``): a feedback delay of ``--delay-ms`` on the measured angle, velocity and acceleration,
extra measurement noise (``--noise``), and ``--patients`` sampled harder patients
(``sample_muscle_params``). ``pid_as_good_as_online`` lists the scenarios where the PID's late-third
RMSE is within 10 % of the online controller's (or better).

Usage: ``python benchmarks/fes.py [--duration 180] [--patients 2] [--delay-ms 60] [--noise 0.01] [--seed 0]``.
The top-level numbers are the nominal patient's. The last stdout line is the JSON record.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=180.0, help="therapy session length incl. calibration [s]")
    ap.add_argument("--patients", type=int, default=2, help="sampled (harder) patients run as extra scenarios")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window", type=int, default=300, help="sample window of the exact-GP learner peer (= LoG-GP n_bar)")
    ap.add_argument("--delay-ms", type=float, default=60.0, help="feedback-delay scenario: delay of q, qd, qdd [ms] (0: off)")
    ap.add_argument("--noise", type=float, default=0.01,
                    help="measurement-noise scenario: extra angle noise std [rad] (velocity 5x, acceleration 100x; 0: off)")
    ap.add_argument("--scenario-duration", type=float, default=None, help="session length of the extra scenarios (default --duration)")
    ap.add_argument("--pulse-width-us", type=float, default=300.0, help="pulse width for the charge [us]")
    return ap


if __name__ == "__main__":
    build_parser().parse_args()  # answers --help (and rejects bad arguments) before the heavy imports below

import numpy as np
import torch

from rehyb_envs.fes_elbow import FESElbowEnv
from rehyb_envs.fes_muscle import sample_muscle_params
from rehyb_torch.fes import (
    MapController,
    OnlineStimulationMap,
    PIDStimController,
    RecruitmentCurveMap,
    elbow_inverse_dynamics,
    feedback_delay,
    measurement_noise,
    run_session,
    session_metrics,
)


def controllers(env: FESElbowEnv) -> dict:
    upper = (2.6, 5.0, 60.0, env.session_duration)
    return {
        "online": lambda cal: MapController(env.dynamics, OnlineStimulationMap(cal, upper=upper), cal, dt=env.dt),
        "fixed": lambda cal: MapController(env.dynamics, cal, cal, dt=env.dt),
        "pid": lambda cal: PIDStimController(dt=env.dt),
    }


def time_update_predict(log: dict, n: int = 2000) -> dict[str, float]:
    """map.update + map.predict(1 point) [us] replaying late-third samples on a copy of the map.

    Reports thread CPU time (``time.thread_time``: immune to the preemption of a shared, loaded
    machine) and wall-clock time, median and p99.
    """
    src = log["controller"].stim_map
    m = OnlineStimulationMap(RecruitmentCurveMap())  # a copy: same defaults, learned state loaded
    m.load_state_dict(src.state_dict())
    dyn = log["controller"].dynamics
    t = log["t"]
    sel = np.nonzero(t >= log["session_end"] - (log["session_end"] - log["therapy_start"]) / 3.0)[0]
    sel = sel[np.isfinite(log["stim_filt"][sel])][:n]
    T64 = torch.float64
    samples = []
    for k in sel:
        q, qd, s, tk = (torch.tensor(float(v), dtype=T64) for v in (log["q"][k], log["qd"][k], log["stim_filt"][k], t[k]))
        tau = elbow_inverse_dynamics(dyn, q, qd, float(log["qdd"][k]))
        samples.append((q, qd, s, tk + 1e-3, tau))  # just after the recorded sample
    wall, cpu = [], []
    for q, qd, s, tk, tau in samples:
        tic, tic_c = time.perf_counter(), time.thread_time()
        m.update(q, qd, s, tk, tau)
        m.predict(q.reshape(1), qd.reshape(1), s.reshape(1), tk.reshape(1))
        cpu.append(time.thread_time() - tic_c)
        wall.append(time.perf_counter() - tic)
    w, c = np.asarray(wall) * 1e6, np.asarray(cpu) * 1e6
    return {"cpu_p99": float(np.percentile(c, 99)), "cpu_median": float(np.median(c)),
            "wall_p99": float(np.percentile(w, 99)), "wall_median": float(np.median(w))}


def sample_stream(log: dict) -> list[tuple[torch.Tensor, ...]]:
    """The (q, qd, I_f, t, tau_hat) samples the online controller learned from, in order."""
    dyn = log["controller"].dynamics
    T64 = torch.float64
    out = []
    n = len(log["t"])
    for k in range(n - 1):
        if log["rejected"][k + 1]:
            continue
        q, qd, s, tk, a = (torch.tensor(float(v), dtype=T64) for v in
                           (log["q"][k], log["qd"][k], log["stim_filt"][k + 1], log["t"][k], log["qdd"][k]))
        out.append((q, qd, s, tk, elbow_inverse_dynamics(dyn, q, qd, a)))
    return out


class WindowExactGP:
    """Learner peer: exact GP (rehyb_torch.gp.ExactGP, paper eqs. (4)-(5)) on the last ``window``
    samples, refactorised every update, with the same calibration prior, input scaling and
    hyperparameters as the LoG-GP map."""

    def __init__(self, omap: OnlineStimulationMap, window: int) -> None:
        from rehyb_torch.gp import ExactGP, SEARDKernel

        g = omap.gp
        self.omap, self.window = omap, window
        ls = g.init_log_ls.exp()[0]
        kern = SEARDKernel(4, lengthscale=ls, signal_std=float(g.init_log_sf.exp()[0]))
        self.gp = ExactGP(4, 1, kernel=kern, noise_std=float(g.init_log_sn.exp()[0]))
        self.X: list[torch.Tensor] = []
        self.Y: list[float] = []

    def update(self, q, qd, s, t, tau) -> None:
        self.X.append(self.omap._features(q, qd, s, t)[0])
        self.Y.append(float(tau - self.omap.calibration(q, qd, s)))
        self.X, self.Y = self.X[-self.window:], self.Y[-self.window:]
        self.gp.set_data(torch.stack(self.X), torch.tensor(self.Y, dtype=torch.float64)[:, None])

    def predict(self, q, qd, s, t) -> torch.Tensor:
        prior = self.omap.calibration(q, qd, s)
        if not self.X:
            return prior
        mean, _ = self.gp.predict(self.omap._features(q, qd, s, t))
        return prior + mean[0, 0]


def learner_peers(log: dict, window: int = 300) -> dict[str, dict[str, float]]:
    """Prequential comparison on the session's own sample stream: predict each sample's torque
    before learning it; RMSE [N m] over the last third and update + predict time (thread CPU)."""
    stream = sample_stream(log)
    n = len(stream)
    late0 = int(n * 2 / 3)
    cal = log["calibration_map"]
    upper = (2.6, 5.0, 60.0, float(log["session_end"]))
    res: dict[str, dict[str, float]] = {}
    for name in ("loggp", "exact_window"):
        omap = OnlineStimulationMap(cal, upper=upper)
        learner: object = omap if name == "loggp" else WindowExactGP(omap, window)
        start = 0 if name == "loggp" else max(0, late0 - window)  # a window model only needs its window
        err, cpu = [], []
        for k in range(start, n):
            q, qd, s, t, tau = stream[k]
            tic = time.thread_time()
            if name == "loggp":
                pred = omap.predict(q.reshape(1), qd.reshape(1), s.reshape(1), t.reshape(1))[0][0]
                omap.update(q, qd, s, t, tau)
            else:
                pred = learner.predict(q, qd, s, t)  # type: ignore[attr-defined]
                learner.update(q, qd, s, t, tau)  # type: ignore[attr-defined]
            if k >= late0:
                cpu.append(time.thread_time() - tic)
                err.append(float(pred - tau))
        taus = np.array([float(x[4]) for x in stream[late0:]])
        e = np.asarray(err)
        c = np.asarray(cpu) * 1e6
        res[name] = {"prequential_rmse_Nm": float(np.sqrt(np.mean(e**2))),
                     "prequential_rel": float(np.linalg.norm(e) / np.linalg.norm(taus)),
                     "update_predict_us_median": float(np.median(c)), "update_predict_us_p99": float(np.percentile(c, 99))}
    return res


SCENARIO_KEYS = ("rmse_early", "rmse_late", "charge_mC", "fatigue_end", "mu_end", "fallback_fraction", "stim_mean")


def main() -> None:
    ap = build_parser()
    args = ap.parse_args()
    torch.set_num_threads(1)
    sdur = args.duration if args.scenario_duration is None else args.scenario_duration

    # (scenario, muscle, corrupt-hook factory, duration)
    scenarios: list[tuple[str, object, object, float]] = [("nominal", None, None, args.duration)]
    dt_ctrl = FESElbowEnv().dt
    if args.delay_ms > 0:
        ticks = round(args.delay_ms / 1000.0 / dt_ctrl)
        scenarios.append((f"delay_{args.delay_ms:.0f}ms", None, lambda t=ticks: feedback_delay(t), sdur))
    if args.noise > 0:
        scenarios.append((f"noise_{args.noise:g}rad", None,
                          lambda: measurement_noise(args.noise, 5 * args.noise, 100 * args.noise, seed=args.seed + 17), sdur))
    scenarios += [(f"patient-{i + 1}", sample_muscle_params(i + 1), None, sdur) for i in range(args.patients)]

    rows = []
    res: dict[str, dict[str, dict[str, float]]] = {}
    nominal: dict[str, dict[str, float]] = {}
    up: dict[str, float] = {}
    peer: dict[str, dict[str, float]] = {}
    tick_p99 = tick_med = float("nan")
    load0 = os.getloadavg()
    for sname, muscle, hook, dur in scenarios:
        env = FESElbowEnv(muscle=muscle, session_duration=dur)  # type: ignore[arg-type]
        for cname, mk in controllers(env).items():
            tic = time.perf_counter()
            log = run_session(env, mk, seed=args.seed, eval_every=2, corrupt=hook() if hook is not None else None)  # type: ignore[operator]
            wall = time.perf_counter() - tic
            m = session_metrics(log, pulse_width_us=args.pulse_width_us)
            res.setdefault(sname, {})[cname] = m
            if sname == "nominal":
                nominal[cname] = m
                if cname == "online":
                    up = time_update_predict(log)
                    peer = learner_peers(log, args.window)
                    tick_p99, tick_med = m["step_us_p99"], m["step_us_median"]
            rows.append((sname, cname, m, wall))
            print(f"  {sname} {cname}: rmse_late {m['rmse_late']:.4f} rad, {wall:.0f} s wall", flush=True)
    load1 = os.getloadavg()

    print(f"FES therapy session benchmark: nominal {args.duration:.0f} s, scenarios {sdur:.0f} s, seed {args.seed}; "
          f"charge with pulse width {args.pulse_width_us:.0f} us; shared 2-core machine, load average "
          f"{load0[0]:.1f} (start) / {load1[0]:.1f} (end)")
    hdr = (f"{'scenario':<14} {'controller':<7} {'rmse_early':>10} {'rmse_late':>10} {'map_err_late':>12} {'fallback':>9} "
           f"{'stim_mean':>9} {'charge_mC':>9} {'mu_end':>7} {'fatigue':>7} {'wall_s':>7}")
    print(hdr)
    print("-" * len(hdr))
    for sname, cname, m, wall in rows:
        me = m.get("map_rel_error_late", float("nan")) if cname != "pid" else float("nan")
        print(f"{sname:<14} {cname:<7} {m['rmse_early']:>10.4f} {m['rmse_late']:>10.4f} {me:>12.4f} "
              f"{m['fallback_fraction']:>9.4f} {m['stim_mean']:>9.2f} {m['charge_mC']:>9.1f} {m['mu_end']:>7.3f} "
              f"{m['fatigue_end']:>7.3f} {wall:>7.1f}")
    # where the PID is as good as (or better than) the learned map: late tracking within 10 %
    pid_as_good = sorted(sc for sc, r in res.items() if r["pid"]["rmse_late"] <= 1.1 * r["online"]["rmse_late"])
    print(f"\nPID tracks as well as the online map (late-third RMSE within 10 %) in: {', '.join(pid_as_good) or 'none'}")
    print(f"online map update + predict [us]: CPU median {up['cpu_median']:.0f}, CPU p99 {up['cpu_p99']:.0f}, "
          f"wall median {up['wall_median']:.0f}, wall p99 {up['wall_p99']:.0f}; online control tick wall p99 "
          f"{tick_p99:.0f} us, median {tick_med:.0f} us")

    print(f"\nlearner peers on the online session's sample stream (prequential: predict, then learn; last third; "
          f"exact GP on the last {args.window} samples, refactorised per update):")
    print(f"{'learner':<13} {'rmse [N m]':>10} {'rel':>8} {'upd+pred med [us]':>18} {'p99 [us]':>10}")
    for n, v in peer.items():
        print(f"{n:<13} {v['prequential_rmse_Nm']:>10.4f} {v['prequential_rel']:>8.4f} {v['update_predict_us_median']:>18.0f} "
              f"{v['update_predict_us_p99']:>10.0f}")

    ctrl_names = ("online", "fixed", "pid")
    record = {
        "bench": "fes",
        "rmse_late": {c: nominal[c]["rmse_late"] for c in ctrl_names},
        "map_rel_error_late": {c: nominal[c]["map_rel_error_late"] for c in ("online", "fixed")},
        "charge_mC": {c: nominal[c]["charge_mC"] for c in ctrl_names},
        "fatigue_end": {c: nominal[c]["fatigue_end"] for c in ctrl_names},
        "mu_end": {c: nominal[c]["mu_end"] for c in ctrl_names},
        "fallback_fraction": nominal["online"]["fallback_fraction"],
        "update_predict_us_p99": up["cpu_p99"],
        "update_predict_us_median": up["cpu_median"],
        "update_predict_us_p99_wall": up["wall_p99"],
        "control_tick_us_p99": tick_p99,
        "rmse_early": {c: nominal[c]["rmse_early"] for c in ctrl_names},
        "scenarios": {sc: {k: {c: r[c][k] for c in ctrl_names} for k in SCENARIO_KEYS} for sc, r in res.items() if sc != "nominal"},
        "pid_as_good_as_online": pid_as_good,
        "learner_peers": peer,
        "duration_s": args.duration,
        "scenario_duration_s": sdur,
        "pulse_width_us": args.pulse_width_us,
        "seed": args.seed,
        "loadavg": [round(v, 2) for v in load1],
    }
    print(json.dumps(record))


if __name__ == "__main__":
    main()
