"""Therapy-session harness for the FES elbow (duck-typed env: no gymnasium import here).

A session on ``rehyb/FESElbow-v0`` (or any env with its observation layout and ``info["qdd"]``):

1. ``reset(seed)``; **calibration**: a stimulation staircase (:func:`staircase_levels`), each
   level held ``hold_s`` seconds; the steady torque at each level is estimated from the measured
   motion through the known inverse dynamics (paper eq. (11)) over the last ``avg_s`` seconds.
   The staircase stops at the first level where the arm passes ``q_safe`` (~77 deg); levels where
   the arm did not settle are no equilibrium and are left out of the fit.
2. a :class:`RecruitmentCurveMap` is fitted to the staircase samples;
3. **therapy**: ``make_controller(calibration)`` runs until the env truncates. Every tick logs
   time, tracking error, stimulation, fallback, and (for map controllers) the controller's map
   against the env's hidden true map ``env.unwrapped.true_map`` at the visited state.

:func:`session_metrics` turns a log into the session numbers (late third = the last third of
the therapy phase).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from rehyb_torch.fes.calibration import RecruitmentCurveMap, staircase_levels
from rehyb_torch.fes.elbow import elbow_inverse_dynamics

__all__ = [
    "DEFAULT_PULSE_WIDTH_US",
    "feedback_delay",
    "measurement_noise",
    "run_calibration",
    "run_session",
    "session_metrics",
    "window_rmse",
]

# Charge per pulse = amplitude x pulse width. The env models the pulse amplitude at a fixed pulse width
# (Veltink's recruitment); 300 us is a common surface-FES setting (within the 100-500 us range of
# pulse-width modulated recruitment). Only the absolute mC depend on it; ratios between controllers
# do not.
DEFAULT_PULSE_WIDTH_US = 300.0


def run_calibration(
    env: Any,
    seed: int,
    levels: list[float] | None = None,
    hold_s: float = 1.5,
    avg_s: float = 0.5,
    q_safe: float = 1.35,
    qd_rest: float = 0.15,
    posture_term: bool = False,
) -> tuple[RecruitmentCurveMap, dict[str, np.ndarray], Any, dict]:
    """Reset ``env`` with ``seed`` and run the staircase; returns (fitted map, samples, obs, info).

    A level enters the fit only if the arm settled there (mean |qd| < ``qd_rest`` over the
    averaging window) below ``q_safe``; the first level past ``q_safe`` ends the staircase.
    """
    u = env.unwrapped
    dyn = u.dynamics
    levels = staircase_levels() if levels is None else list(levels)
    n_hold = max(1, int(round(hold_s / u.dt)))
    n_avg = max(1, min(n_hold, int(round(avg_s / u.dt))))
    obs, info = env.reset(seed=seed)
    S, Q, T = [], [], []
    for level in levels:
        taus, qs, qds = [], [], []
        for k in range(n_hold):
            obs, _, _, truncated, info = env.step(np.array([level]))
            if k >= n_hold - n_avg:
                tau = elbow_inverse_dynamics(dyn, obs[0], obs[1], info["qdd"])
                taus.append(float(tau))
                qs.append(float(obs[0]))
                qds.append(abs(float(obs[1])))
            if truncated:
                raise ValueError("session_duration is too short for the calibration staircase")
        q_mean = float(np.mean(qs))
        if q_mean > q_safe:
            break  # past the safe posture: not a stable equilibrium, stop the staircase
        if float(np.mean(qds)) > qd_rest:
            continue  # not settled yet: no equilibrium sample at this level
        S.append(level)
        Q.append(q_mean)
        T.append(float(np.mean(taus)))
    cal = RecruitmentCurveMap().fit(torch.tensor(S), torch.tensor(Q), torch.tensor(T), posture_term=posture_term)
    samples = {"stim": np.array(S), "q": np.array(Q), "tau": np.array(T)}
    return cal, samples, obs, info


def run_session(
    env: Any,
    make_controller: Callable[[RecruitmentCurveMap], Any],
    seed: int = 0,
    calibration_kwargs: dict[str, Any] | None = None,
    eval_every: int = 1,
    progress: Any = None,
    corrupt: Callable[[int, np.ndarray, float], tuple[np.ndarray, float]] | None = None,
    callback: Callable[[int, np.ndarray, Any, Any], None] | None = None,
) -> dict[str, Any]:
    """Calibrate, then run a controller through the therapy session; returns a log of arrays.

    ``corrupt(k, obs, qdd) -> (obs, qdd)`` may inject sensor faults (tests);
    ``callback(k, obs, controller, env)`` runs before every therapy tick (snapshots). ``progress``
    is an optional tqdm-like object with ``update(n)``. Timings of ``controller.step`` are recorded [s].
    """
    u = env.unwrapped
    cal, samples, obs, info = run_calibration(env, seed, **(calibration_kwargs or {}))
    ctrl = make_controller(cal)
    ctrl.reset_filter(stim_filt=float(obs[6]), stim_prev=float(obs[6]))
    has_map = hasattr(ctrl, "map_torque")
    t0 = float(obs[5])
    logs: dict[str, list] = {k: [] for k in (
        "t", "q", "qd", "q_ref", "err", "stim", "fallback", "eta", "tau_des", "step_s", "rejected",
        "mu", "map_t", "map_true", "map_model", "map_fixed", "stim_filt", "qdd")}
    truncated = False
    while not truncated:
        qdd = float(info["qdd"])
        if corrupt is not None:
            obs, qdd = corrupt(len(logs["t"]), obs.copy(), qdd)
        if callback is not None:
            callback(len(logs["t"]), obs, ctrl, env)
        tic = time.perf_counter()
        stim, cinfo = ctrl.step(obs, qdd)
        logs["step_s"].append(time.perf_counter() - tic)
        k = len(logs["t"])
        if has_map and k % eval_every == 0 and not cinfo["measurement_rejected"]:
            # model vs hidden true steady-state map at the visited state and effective stimulation
            qv, qdv, sv, tv = (torch.tensor(float(v), dtype=torch.float64).reshape(1)
                               for v in (obs[0], obs[1], ctrl.stim_filt, obs[5]))
            logs["map_t"].append(float(obs[5]))
            logs["map_true"].append(float(u.true_map(float(obs[0]), float(obs[1]), float(ctrl.stim_filt))))
            logs["map_model"].append(float(ctrl.map_torque(qv, qdv, sv, tv)[0]))
            logs["map_fixed"].append(float(cal(qv, qdv, sv)[0]))
        obs, _, _, truncated, info = env.step(np.array([stim]))
        logs["t"].append(float(obs[5]))
        logs["q"].append(float(obs[0]))
        logs["qd"].append(float(obs[1]))
        logs["q_ref"].append(float(info["q_ref"]))
        logs["err"].append(float(info["tracking_error"]))
        logs["stim"].append(float(info["stimulation"]))
        logs["fallback"].append(bool(cinfo["fallback"]))
        logs["rejected"].append(bool(cinfo["measurement_rejected"]))
        logs["eta"].append(float(cinfo["eta"]))
        logs["tau_des"].append(float(cinfo["tau_des"]))
        logs["mu"].append(float(u.muscle_state()["mu"]))
        logs["stim_filt"].append(float(ctrl.stim_filt) if hasattr(ctrl, "stim_filt") else float("nan"))
        logs["qdd"].append(float(info["qdd"]))
        if progress is not None:
            progress.update(1)
    out: dict[str, Any] = {k: np.asarray(v) for k, v in logs.items()}
    out["calibration"] = samples
    out["calibration_map"] = cal
    out["controller"] = ctrl
    out["therapy_start"] = t0
    out["session_end"] = float(out["t"][-1])
    params = getattr(u, "muscle_params", None)
    out["stim_freq_hz"] = float(getattr(params, "freq", 40.0))
    return out


def feedback_delay(ticks: int) -> Callable[[int, np.ndarray, float], tuple[np.ndarray, float]]:
    """A ``corrupt`` hook for :func:`run_session`: the controller sees the angle, velocity and
    acceleration measured ``ticks`` control periods earlier (time and reference stay current)."""
    if not (isinstance(ticks, int) and ticks >= 0):
        raise ValueError(f"ticks must be an int >= 0, got {ticks!r}")
    hist: list[tuple[float, float, float]] = []

    def corrupt(k: int, obs: np.ndarray, qdd: float) -> tuple[np.ndarray, float]:
        hist.append((float(obs[0]), float(obs[1]), float(qdd)))
        q, qd, a = hist[max(0, len(hist) - 1 - ticks)]
        if len(hist) > ticks + 1:
            del hist[0]
        obs[0], obs[1] = q, qd
        return obs, a

    return corrupt


def measurement_noise(q_std: float, qd_std: float, qdd_std: float = 0.0, seed: int = 0
                      ) -> Callable[[int, np.ndarray, float], tuple[np.ndarray, float]]:
    """A ``corrupt`` hook adding seeded Gaussian noise (on top of the env's own sensor noise) to the
    measured angle [rad], velocity [rad/s] and acceleration [rad/s^2]."""
    for name, v in (("q_std", q_std), ("qd_std", qd_std), ("qdd_std", qdd_std)):
        if not (math.isfinite(v) and v >= 0.0):
            raise ValueError(f"{name} must be a finite std >= 0, got {v}")
    rng = np.random.default_rng(seed)

    def corrupt(k: int, obs: np.ndarray, qdd: float) -> tuple[np.ndarray, float]:
        e = rng.standard_normal(3)
        obs[0] += q_std * e[0]
        obs[1] += qd_std * e[1]
        return obs, qdd + qdd_std * e[2]

    return corrupt


def window_rmse(t: np.ndarray, err: np.ndarray, t_lo: float, t_hi: float) -> float:
    """Root mean square of ``err`` over ticks with ``t_lo <= t < t_hi``."""
    m = (t >= t_lo) & (t < t_hi)
    return float(np.sqrt(np.mean(err[m] ** 2))) if m.any() else float("nan")


def _rel(model: np.ndarray, true: np.ndarray) -> float:
    return float(np.linalg.norm(model - true) / max(np.linalg.norm(true), 1e-12))


def session_metrics(log: dict[str, Any], pulse_width_us: float = DEFAULT_PULSE_WIDTH_US) -> dict[str, float]:
    """RMSE and map relative error of the first and last thirds of the therapy phase, fallbacks,
    stimulation charge and fatigue.

    ``charge_mC``: charge delivered during the therapy phase, ``sum_k I_k [mA] * pw [s] * f [Hz] * dt_k [s]``
    (pulse amplitude x pulse width ``pulse_width_us`` x pulse rate ``log["stim_freq_hz"]``);
    ``mu_end``: Riener's fitness at the end (1 = rested); ``fatigue_end = 1 - mu_end``.
    """
    if not (math.isfinite(pulse_width_us) and pulse_width_us > 0.0):
        raise ValueError(f"pulse_width_us must be a positive finite number, got {pulse_width_us}")
    t0, t1 = log["therapy_start"], log["session_end"] + 1e-9
    third = (t1 - t0) / 3.0
    t = log["t"]
    dt = np.diff(np.concatenate([[t0], t]))
    freq = float(log.get("stim_freq_hz", 40.0))
    m: dict[str, float] = {
        "rmse_all": window_rmse(t, log["err"], t0, t1),
        "rmse_early": window_rmse(t, log["err"], t0, t0 + third),
        "rmse_late": window_rmse(t, log["err"], t1 - third, t1),
        "fallback_fraction": float(np.mean(log["fallback"])) if len(log["fallback"]) else float("nan"),
        "stim_mean": float(np.mean(log["stim"])),
        "stim_max": float(np.max(log["stim"])),
        "step_us_p99": float(np.percentile(log["step_s"], 99) * 1e6),
        "step_us_median": float(np.median(log["step_s"]) * 1e6),
        "mu_end": float(log["mu"][-1]),
        "fatigue_end": 1.0 - float(log["mu"][-1]),
        "charge_mC": float(np.sum(np.asarray(log["stim"]) * dt) * pulse_width_us * 1e-6 * freq),
    }
    if len(log["map_t"]):
        mt = log["map_t"]
        for name, lo, hi in (("early", t0, t0 + third), ("late", t1 - third, t1)):
            sel = (mt >= lo) & (mt < hi)
            if sel.any():
                m[f"map_rel_error_{name}"] = _rel(log["map_model"][sel], log["map_true"][sel])
                m[f"map_rel_error_fixed_{name}"] = _rel(log["map_fixed"][sel], log["map_true"][sel])
    return {k: (v if math.isfinite(v) else float("nan")) for k, v in m.items()}
