"""Benchmark of issue 9: online-learned FES stimulation map vs fixed calibration vs PID.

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

Usage: ``python benchmarks/fes.py [--duration 180] [--patients 0] [--seed 0]``; ``--patients N``
adds N sampled patients (``sample_muscle_params``) to the nominal one and reports means.
The last stdout line is the JSON record.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from rehyb_envs.fes_elbow import FESElbowEnv
from rehyb_envs.fes_muscle import sample_muscle_params
from rehyb_torch.fes import (MapController, OnlineStimulationMap, PIDStimController, RecruitmentCurveMap, run_session,
                             session_metrics)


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
        tau = dyn.inverse_dynamics(q, qd, torch.tensor(float(log["qdd"][k]), dtype=T64))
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=180.0, help="therapy session length incl. calibration [s]")
    ap.add_argument("--patients", type=int, default=0, help="extra sampled patients besides the nominal one")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)

    patients: list[tuple[str, object]] = [("nominal", None)]
    patients += [(f"patient-{i + 1}", sample_muscle_params(i + 1)) for i in range(args.patients)]
    rows, per = [], {"online": [], "fixed": [], "pid": []}
    up_us: list[dict[str, float]] = []
    tick_us: list[float] = []
    tick_med: list[float] = []
    for pname, muscle in patients:
        env = FESElbowEnv(muscle=muscle, session_duration=args.duration)  # type: ignore[arg-type]
        for cname, mk in controllers(env).items():
            tic = time.perf_counter()
            log = run_session(env, mk, seed=args.seed, eval_every=2)
            wall = time.perf_counter() - tic
            m = session_metrics(log)
            per[cname].append(m)
            if cname == "online":
                up_us.append(time_update_predict(log))
                tick_us.append(m["step_us_p99"])
                tick_med.append(m["step_us_median"])
            rows.append((pname, cname, m, wall))

    print(f"FES therapy session benchmark: duration {args.duration:.0f} s, seed {args.seed}, "
          f"{len(patients)} patient(s); timings on a shared 2-core machine")
    hdr = f"{'patient':<11} {'controller':<7} {'rmse_early':>10} {'rmse_late':>10} {'map_err_late':>12} {'fallback':>9} {'stim_mean':>9} {'mu_end':>7} {'wall_s':>7}"
    print(hdr)
    print("-" * len(hdr))
    for pname, cname, m, wall in rows:
        me = m.get("map_rel_error_late", float("nan")) if cname != "pid" else float("nan")
        print(f"{pname:<11} {cname:<7} {m['rmse_early']:>10.4f} {m['rmse_late']:>10.4f} {me:>12.4f} "
              f"{m['fallback_fraction']:>9.4f} {m['stim_mean']:>9.2f} {m['mu_end']:>7.3f} {wall:>7.1f}")
    up = {k: float(np.mean([u[k] for u in up_us])) for k in up_us[0]}
    print(f"online map update + predict [us]: CPU median {up['cpu_median']:.0f}, CPU p99 {up['cpu_p99']:.0f}, "
          f"wall median {up['wall_median']:.0f}, wall p99 {up['wall_p99']:.0f}; online control tick wall p99 "
          f"{np.mean(tick_us):.0f} us, median {np.mean(tick_med):.0f} us")

    def mean(c: str, k: str) -> float:
        return float(np.mean([m[k] for m in per[c]]))

    record = {
        "bench": "fes",
        "rmse_late": {c: mean(c, "rmse_late") for c in ("online", "fixed", "pid")},
        "map_rel_error_late": {"online": mean("online", "map_rel_error_late"), "fixed": mean("fixed", "map_rel_error_late")},
        "fallback_fraction": mean("online", "fallback_fraction"),
        "update_predict_us_p99": up["cpu_p99"],
        "update_predict_us_median": up["cpu_median"],
        "update_predict_us_p99_wall": up["wall_p99"],
        "control_tick_us_p99": float(np.mean(tick_us)),
        "rmse_early": {c: mean(c, "rmse_early") for c in ("online", "fixed", "pid")},
        "mu_end": mean("online", "mu_end"),
        "duration_s": args.duration,
        "patients": len(patients),
        "seed": args.seed,
    }
    print(json.dumps(record))


if __name__ == "__main__":
    main()
