"""Therapy-session harness for the FES elbow (duck-typed env: no gymnasium import here).

A session on ``rehyb/FESElbow-v0`` (or any env with its observation layout and ``info["qdd"]``) is
one episode of the library's closed-loop driver :func:`rehyb_torch.control.run_episode`, whose
policy is the :class:`TherapySession`:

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

from rehyb_torch.control.loop import Transition, run_episode
from rehyb_torch.fes.calibration import RecruitmentCurveMap, staircase_levels
from rehyb_torch.fes.elbow import elbow_inverse_dynamics

__all__ = ["DEFAULT_PULSE_WIDTH_US", "TherapySession", "feedback_delay", "measurement_noise", "run_session",
           "session_metrics", "window_rmse"]

# Charge per pulse = amplitude x pulse width. The env models the pulse amplitude at a fixed pulse width
# (Veltink's recruitment); 300 us is a common surface-FES setting (within the 100-500 us range of
# pulse-width modulated recruitment). Only the absolute mC depend on it; ratios between controllers
# do not.
DEFAULT_PULSE_WIDTH_US = 300.0

_CTRL_KEYS = ("fallback", "rejected", "eta", "tau_des", "step_s", "stim_filt")


class TherapySession:
    """A therapy session (module docstring, steps 1-3) as one :class:`rehyb_torch.control.Policy`.

    Calibration: ``act`` holds each level ``n_hold = round(hold_s / dt)`` steps; ``observe`` takes
    ``tau`` (paper eq. (11)) from each new observation and its ``info["qdd"]`` over the last ``n_avg
    = round(avg_s / dt)``; then ``calibration`` (the fitted map), ``samples``, the ``controller``
    (its activation filter at the last applied stimulation ``obs[6]``), ``therapy_start`` [s] and
    ``calibration_steps``. A session too short for the staircase raises ``ValueError``.
    Therapy: ``act = controller.step(obs, info["qdd"])`` after the sensor-fault hook ``corrupt(k,
    obs, qdd)`` (``k`` the therapy tick); ``log`` holds per tick ``fallback``, ``rejected``, ``eta``,
    ``tau_des``, ``step_s`` (wall time of the step [s]), ``stim_filt``; ``map_log`` every
    ``eval_every`` ticks of a map controller (measurement not rejected) the visited ``k, t, q, qd,
    stim`` with the controller's map (``model``) and the calibration's (``fixed``) there.
    """

    def __init__(self, dynamics: Any, make_controller: Callable[[RecruitmentCurveMap], Any], dt: float,
                 levels: list[float] | None = None, hold_s: float = 1.5, avg_s: float = 0.5, q_safe: float = 1.35,
                 qd_rest: float = 0.15, posture_term: bool = False, eval_every: int = 1,
                 corrupt: Callable[[int, np.ndarray, float], tuple[np.ndarray, float]] | None = None) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive control period [s], got {dt}")
        if not (isinstance(eval_every, int) and eval_every >= 1):
            raise ValueError(f"eval_every must be an int >= 1, got {eval_every!r}")
        self.dynamics, self.make_controller, self.dt = dynamics, make_controller, float(dt)
        self.levels = staircase_levels() if levels is None else list(levels)
        self.n_hold = max(1, int(round(hold_s / dt)))
        self.n_avg = max(1, min(self.n_hold, int(round(avg_s / dt))))
        self.q_safe, self.qd_rest, self.posture_term = q_safe, qd_rest, posture_term
        self.eval_every, self.corrupt = eval_every, corrupt
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Start a new session: calibration from the first level, no controller."""
        self.controller: Any = None
        self.calibration: RecruitmentCurveMap | None = None
        self.samples: dict[str, np.ndarray] = {}
        self.therapy_start = math.nan
        self.calibration_steps = 0
        self.therapy_ticks = 0
        self.log: dict[str, list] = {k: [] for k in _CTRL_KEYS}
        self.map_log: dict[str, list] = {k: [] for k in ("k", "t", "q", "qd", "stim", "model", "fixed")}
        self._level, self._tick = 0, 0
        self._S, self._Q, self._T = [], [], []  # staircase samples: level, settled angle, torque
        self._taus, self._qs, self._qds = [], [], []  # the current level's averaging window

    def act(self, obs: np.ndarray, info: Any) -> np.ndarray:
        if self.controller is None:
            return np.array([self.levels[self._level]])
        ctrl, k = self.controller, self.therapy_ticks
        qdd = float(info["qdd"])
        if self.corrupt is not None:
            obs, qdd = self.corrupt(k, obs.copy(), qdd)
        tic = time.perf_counter()
        stim, cinfo = ctrl.step(obs, qdd)
        lg = self.log
        lg["step_s"].append(time.perf_counter() - tic)
        if hasattr(ctrl, "map_torque") and k % self.eval_every == 0 and not cinfo["measurement_rejected"]:
            # the controller's model at the visited state and effective stimulation (against the truth: run_session)
            qv, qdv, sv, tv = (torch.tensor(float(v), dtype=torch.float64).reshape(1)
                               for v in (obs[0], obs[1], ctrl.stim_filt, obs[5]))
            for key, v in (("k", k), ("t", float(obs[5])), ("q", float(obs[0])), ("qd", float(obs[1])),
                           ("stim", float(ctrl.stim_filt)), ("model", float(ctrl.map_torque(qv, qdv, sv, tv)[0])),
                           ("fixed", float(self.calibration(qv, qdv, sv)[0]))):  # type: ignore[misc]
                self.map_log[key].append(v)
        for key, v in (("fallback", bool(cinfo["fallback"])), ("rejected", bool(cinfo["measurement_rejected"])),
                       ("eta", float(cinfo["eta"])), ("tau_des", float(cinfo["tau_des"])),
                       ("stim_filt", float(ctrl.stim_filt) if hasattr(ctrl, "stim_filt") else float("nan"))):
            lg[key].append(v)
        self.therapy_ticks += 1
        return np.array([stim])

    def observe(self, tr: Transition) -> None:
        if self.controller is not None:
            return  # the controller learns inside its step (from the observation and info["qdd"])
        if self._tick >= self.n_hold - self.n_avg:
            obs = tr.next_obs
            self._taus.append(float(elbow_inverse_dynamics(self.dynamics, obs[0], obs[1], tr.info["qdd"])))
            self._qs.append(float(obs[0]))
            self._qds.append(abs(float(obs[1])))
        if tr.truncated:
            raise ValueError("session_duration is too short for the calibration staircase")
        self._tick += 1
        if self._tick < self.n_hold:
            return
        q_mean = float(np.mean(self._qs))
        done = q_mean > self.q_safe  # past the safe posture: not a stable equilibrium, stop the staircase
        if not done and not float(np.mean(self._qds)) > self.qd_rest:  # settled: an equilibrium sample
            self._S.append(self.levels[self._level])
            self._Q.append(q_mean)
            self._T.append(float(np.mean(self._taus)))
        self._level, self._tick = self._level + 1, 0
        self._taus, self._qs, self._qds = [], [], []
        if done or self._level == len(self.levels):
            self._start_therapy(tr)

    def _start_therapy(self, tr: Transition) -> None:
        S, Q, T = self._S, self._Q, self._T
        self.calibration = RecruitmentCurveMap().fit(torch.tensor(S), torch.tensor(Q), torch.tensor(T),
                                                     posture_term=self.posture_term)
        self.samples = {"stim": np.array(S), "q": np.array(Q), "tau": np.array(T)}
        self.controller = self.make_controller(self.calibration)
        obs = tr.next_obs
        self.controller.reset_filter(stim_filt=float(obs[6]), stim_prev=float(obs[6]))
        self.therapy_start = float(obs[5])
        self.calibration_steps = tr.step + 1


def run_session(env: Any, make_controller: Callable[[RecruitmentCurveMap], Any], seed: int = 0,
                calibration_kwargs: dict[str, Any] | None = None, eval_every: int = 1, progress: Any = None,
                corrupt: Callable[[int, np.ndarray, float], tuple[np.ndarray, float]] | None = None,
                callback: Callable[[int, np.ndarray, Any, Any], None] | None = None) -> dict[str, Any]:
    """Calibrate, then run a controller through the therapy session (one :class:`TherapySession`
    episode of :func:`rehyb_torch.control.run_episode`); returns a log of arrays, one entry per
    therapy tick.

    ``calibration_kwargs`` go to :class:`TherapySession` (``levels``, ``hold_s``, ``avg_s``,
    ``q_safe``, ``qd_rest``, ``posture_term``); ``corrupt(k, obs, qdd) -> (obs, qdd)`` may inject
    sensor faults; ``callback(k, obs, controller, env)`` runs before every therapy tick ``k`` with
    the env's observation (snapshots). ``progress`` is an optional tqdm-like object with
    ``update(n)``, advanced once per session step (calibration included). The map against the
    truth: ``map_true`` is the env's hidden map ``true_map(q, qd, stim, mu)`` at the fitness ``mu``
    of that tick (before its step; ``muscle_state()`` is read after every step).
    """
    u = env.unwrapped
    session = TherapySession(u.dynamics, make_controller, u.dt, eval_every=eval_every, corrupt=corrupt,
                             **(calibration_kwargs or {}))
    mu: list[float] = []  # hidden fitness after every step (evaluation oracle, never given to the controller)

    def on_step(tr: Transition) -> None:
        mu.append(float(u.muscle_state()["mu"]))
        if progress is not None:
            progress.update(1)
        if callback is not None and session.controller is not None and not (tr.terminated or tr.truncated):
            callback(session.therapy_ticks, tr.next_obs, session.controller, env)

    res = run_episode(env, session, seed=seed, callback=on_step, keep_trace=True)
    n_cal = session.calibration_steps
    ther = res.transitions[n_cal:]  # type: ignore[index]
    out: dict[str, Any] = {k: np.asarray([float(tr.next_obs[i]) for tr in ther]) for k, i in (("t", 5), ("q", 0), ("qd", 1))}
    for k, key in (("q_ref", "q_ref"), ("err", "tracking_error"), ("stim", "stimulation"), ("qdd", "qdd")):
        out[k] = np.asarray([float(tr.info[key]) for tr in ther])
    out["mu"] = np.asarray(mu[n_cal:])
    out.update({k: np.asarray(v) for k, v in session.log.items()})
    ml = session.map_log
    out.update(map_t=np.asarray(ml["t"]), map_model=np.asarray(ml["model"]), map_fixed=np.asarray(ml["fixed"]))
    out["map_true"] = np.asarray([float(u.true_map(q, qd, s, mu[n_cal + k - 1]))  # fitness before tick k's step
                                  for k, q, qd, s in zip(ml["k"], ml["q"], ml["qd"], ml["stim"])])
    out.update(calibration=session.samples, calibration_map=session.calibration, controller=session.controller,
               therapy_start=session.therapy_start, session_end=float(out["t"][-1]),
               stim_freq_hz=float(getattr(getattr(u, "muscle_params", None), "freq", 40.0)))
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
