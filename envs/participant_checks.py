"""Acceptance experiments of the participant model against the motor-control literature.

Each function runs one small experiment and returns plain numbers (dicts of floats/lists), so
that tests and benchmarks share them:

* :func:`stiffness_at_150ms` (a): an infinitely stiff, position-controlled device holds the hand
  at the target, then moves it 1 cm (20 ms minimum-jerk step) in each of ``n_directions``
  directions; the restoring-force change per displacement 150 ms after the step onset,
  ``-(dF_h . d) / |dq|`` [N/m], is compared with :data:`STIFFNESS_RANGE` (postural endpoint
  stiffness of hundreds of N/m: Mussa-Ivaldi, Hogan & Bizzi 1985; Gomi & Osu 1998; Perreault,
  Kirsch & Crago 2001).
* :func:`tracking_error_peak_hz` (b): free tracking of the rounded rectangle through a
  transparent device (the device applies no force; the participant moves the cart); after
  removing the lap-synchronous mean error (the periodic target's own harmonics), the frequency
  of the peak of the residual error's power spectrum (Welch, one-lap Hann windows, linear
  detrend, both axes summed) above :data:`TASK_BAND_HZ` (the lap frequency up to the corner
  rate, 0.1-0.4 Hz, is the task, not the corrective loop), compared with
  :data:`INTERMITTENT_BAND_HZ` (Miall, Weir & Stein 1993).
* :func:`low_gain_completion` (c): CTC + PD with Table I low gains (k_p = 1 N/m, k_d = 0.1 N s/m)
  and every participant's visual delay set to 0.2 s; "nominal" participants have their
  proprioceptive bias and drift removed (``radial_gain = 1``, ``drift_std = 0``), so a failure
  can only come from the delayed loop; fraction of runs completed without reaching the +-0.20 m
  workspace limit.
* :func:`force_vs_cocontraction` (d): CTC + PD with Table I high gains; the same participant
  with its co-contraction scaled by ``scales`` (0 = none); mean and max interaction force.
* :func:`interaction_cost_us`: microseconds per :meth:`interaction` call.

All runs use the manipulandum env (200 Hz control, 4 kHz MuJoCo) and explicit seeds.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import replace
from typing import Any

import numpy as np

__all__ = ["INTERMITTENT_BAND_HZ", "STIFFNESS_RANGE", "TASK_BAND_HZ", "acceptance_summary", "force_vs_cocontraction",
           "interaction_cost_us", "low_gain_completion", "stiffness_at_150ms", "tracking_error_peak_hz"]

STIFFNESS_RANGE = (100.0, 1500.0)
"""Documented endpoint stiffness range [N/m] for (a): a few hundred N/m along the weak and strong
axes of a relaxed postural hold (Mussa-Ivaldi, Hogan & Bizzi 1985; Shadmehr & Mussa-Ivaldi 1993),
raised up to about 1.5-2.5 fold by co-contraction (Gomi & Osu 1998; Perreault, Kirsch & Crago
2001; Burdet et al. 2001), which the participant's co-contraction rule starts within the 150 ms."""
INTERMITTENT_BAND_HZ = (0.5, 2.0)
"""Band of the corrective (intermittent) tracking power [Hz] for (b) (Miall et al. 1993)."""
TASK_BAND_HZ = 0.4
"""Frequencies up to this [Hz] are excluded from the peak search of (b): the task's own forcing,
the lap frequency of the rounded rectangle (0.1 Hz) up to its corner-passing rate (4 corners per
10 s lap = 0.4 Hz). (First set to 0.3 Hz; the surrogate's residual peak then lay on the 0.4 Hz
corner line, which is the task, not the corrective loop; see docs/envs.md.)"""


def _check_participant(p: Any) -> None:
    if not hasattr(p, "interaction") or not hasattr(p, "initial_state"):
        raise ValueError(f"p must be a participant (interaction/initial_state), got {type(p).__name__}")


def stiffness_at_150ms(p: Any, n_directions: int = 8, step: float = 0.01, hold_time: float = 1.5,
                       hold_position: tuple[float, float] = (0.10, 0.0), dt: float = 0.005,
                       step_time: float = 0.02, t_probe: float = 0.15, seed: int = 0,
                       full_feedback: bool = True) -> dict:
    """(a) Force/displacement [N/m] 150 ms after a 1 cm step of an infinitely stiff device.

    The device (position-controlled, so its mass does not matter) holds the handle at
    ``hold_position`` (also the target shown, so the participant holds still) for ``hold_time``,
    then moves it by ``step`` along direction ``d_j = (cos 2 pi j / n, sin 2 pi j / n)`` within
    ``step_time``. ``K_j = -(F_h(t_s + t_probe) - F_h(t_s^-)) . d_j / step`` with ``F_h = -f_i``
    (the participant's force, arm inertia excluded: the hand is at rest again at ``t_probe``).
    ``full_feedback=True`` lets the participant see the hand (``feedback="full"``), as in the
    postural stiffness experiments, so that a proprioceptive bias does not load the hold.

    Returns ``{"k_per_direction": [n], "min", "max", "mean", "directions_deg": [n]}``.
    """
    _check_participant(p)
    if full_feedback and hasattr(p, "feedback"):
        p = replace(p, feedback="full")
    if n_directions < 1:
        raise ValueError(f"n_directions must be >= 1, got {n_directions}")
    if not (0 < step <= 0.05):
        raise ValueError(f"step must be in (0, 0.05] m, got {step}")
    if not (0 < step_time < t_probe):
        raise ValueError(f"step_time must be in (0, t_probe), got {step_time}")
    q0 = np.asarray(hold_position, dtype=np.float64)
    if q0.shape != (2,):
        raise ValueError(f"hold_position must have 2 entries [m], got {hold_position!r}")
    n_hold, n_probe = round(hold_time / dt), round(t_probe / dt)
    zero = np.zeros(2)
    ks, angles = [], []
    for j in range(n_directions):
        ang = 2 * math.pi * j / n_directions
        d = np.array([math.cos(ang), math.sin(ang)])
        rng = np.random.default_rng(seed + 1000 * j)
        st = p.initial_state()
        pre = []
        for k in range(n_hold):
            f = p.interaction(q0, zero, q0, zero, k * dt, dt, st, rng)
            if k >= n_hold - round(0.05 / dt):
                pre.append(-f)
        f_pre = np.mean(pre, axis=0)
        for k in range(n_probe + 1):
            s = min(k * dt / step_time, 1.0)  # minimum-jerk step 0 -> 1
            pos = 10 * s**3 - 15 * s**4 + 6 * s**5
            vel = (30 * s**2 - 60 * s**3 + 30 * s**4) / step_time if s < 1 else 0.0
            f = p.interaction(q0 + step * pos * d, step * vel * d, q0, zero, (n_hold + k) * dt, dt, st, rng)
        ks.append(float(-(-f - f_pre) @ d / step))
        angles.append(math.degrees(ang))
    return {"k_per_direction": ks, "directions_deg": angles, "min": min(ks), "max": max(ks), "mean": float(np.mean(ks))}


def _rollout(env: Any, policy: Any, seed: int) -> dict:
    from rehyb_torch.control import ObsPolicy, run_episode

    res = run_episode(env, ObsPolicy(policy), seed=seed, keep_trace=True)
    obs = [tr.next_obs for tr in res.transitions]  # type: ignore[union-attr]
    return {"q": np.array([o[:2] for o in obs]), "e": np.array([o[:2] - o[4:6] for o in obs]),
            "f_h": np.array([-tr.info["human_force"] for tr in res.transitions]),  # type: ignore[union-attr]
            "failure": bool(res.final_info["failure"]), "t_end": float(res.final_info["time"]),
            "duration": float(env.unwrapped.reference.duration)}


def _welch(e: np.ndarray, dt: float, nseg: int) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of ``e [T, 2]`` (both axes summed): Hann windows of ``nseg`` samples, 50 % overlap,
    linear detrend per segment; ``(freqs [Hz], psd [m^2/Hz])``."""
    win = np.hanning(nseg)
    t = np.arange(nseg)
    psd = np.zeros(nseg // 2 + 1)
    starts = range(0, len(e) - nseg + 1, nseg // 2)
    for s0 in starts:
        seg = e[s0:s0 + nseg]
        for j in range(seg.shape[1]):
            y = seg[:, j] - np.polyval(np.polyfit(t, seg[:, j], 1), t)
            psd += np.abs(np.fft.rfft(win * y)) ** 2
    psd /= len(starts) * (win**2).sum() / dt
    return np.fft.rfftfreq(nseg, dt), psd


def _peak(freqs: np.ndarray, psd: np.ndarray, f_max: float) -> tuple[float, float]:
    sel = (freqs > TASK_BAND_HZ + 1e-9) & (freqs <= f_max + 1e-9)
    band = (freqs >= INTERMITTENT_BAND_HZ[0]) & (freqs <= INTERMITTENT_BAND_HZ[1])
    return float(freqs[sel][np.argmax(psd[sel])]), float(psd[band].sum() / psd[sel].sum())


def tracking_error_peak_hz(p: Any, laps: int = 5, seed: int = 0, f_max: float = 10.0) -> dict:
    """(b) Peak frequency [Hz] of the participant's own tracking-error power in free tracking.

    The participant tracks ``laps`` laps of the rounded rectangle (10 s each, after a 2 s ramp)
    through a transparent device (zero action). The error of a *periodic* target contains the
    target's own harmonics (lines at multiples of 0.1 Hz, shaped by the participant's lag), so the
    lap-synchronous mean error over the complete laps is removed first: what remains is the
    participant's lap-to-lap variability (intermittent corrections, noise, drift), as with the
    unpredictable targets of manual-tracking studies. Returns ``{"peak_hz"} `` of that residual
    (Welch, one-lap Hann windows, linear detrend, axes summed, peak above ``TASK_BAND_HZ``),
    ``"band_power_fraction"`` (residual power in the intermittent band / power in
    (``TASK_BAND_HZ``, ``f_max``]), ``"raw_peak_hz"`` (same on the raw error, task harmonics
    included), ``"freqs"``, ``"psd"`` (residual), ``"failure"``, ``"rms_error_m"``, ``"laps_used"``.
    A failed run (workspace limit) is analysed over its complete laps; fewer than 2: NaN.
    """
    import gymnasium as gym

    import rehyb_envs  # noqa: F401
    from rehyb_envs.references import rounded_rectangle

    _check_participant(p)
    if laps < 2:
        raise ValueError(f"laps must be >= 2 (lap-synchronous mean), got {laps}")
    ref = rounded_rectangle(repetitions=laps)
    env = gym.make("rehyb/Manipulandum-v0", participant=p, reference=ref)
    dt = env.unwrapped.dt
    r = _rollout(env, lambda obs: np.zeros(2), seed)
    rms = float(np.sqrt((r["e"] ** 2).sum(1).mean()))
    n_lap = round(ref.period / dt)
    e = r["e"][round(ref.ramp_time / dt) - 1:]  # obs k is at t = (k + 1) dt; from t = ramp_time on
    m = len(e) // n_lap
    out = {"failure": r["failure"], "rms_error_m": rms, "laps_used": m}
    if m < 2:
        return {**out, "peak_hz": float("nan"), "band_power_fraction": float("nan"), "raw_peak_hz": float("nan"),
                "freqs": [], "psd": []}
    laps_e = e[:m * n_lap].reshape(m, n_lap, 2)
    resid = (laps_e - laps_e.mean(axis=0, keepdims=True)).reshape(m * n_lap, 2)
    freqs, psd = _welch(resid, dt, n_lap)
    peak, frac = _peak(freqs, psd, f_max)
    raw_peak, _ = _peak(*_welch(e[:m * n_lap], dt, n_lap), f_max)
    keep = freqs <= f_max
    return {**out, "peak_hz": peak, "band_power_fraction": frac, "raw_peak_hz": raw_peak,
            "freqs": freqs[keep].tolist(), "psd": psd[keep].tolist()}


def _ctc(env: Any, gains: str) -> Any:
    from rehyb_torch.control import CTCPD, GAINS_TABLE_I

    g = GAINS_TABLE_I[gains]
    return CTCPD(env.unwrapped.dynamics, g.kp, g.kd, u_max=float(env.unwrapped.u_max.max())).act


def low_gain_completion(participants: list, laps: int = 5, visual_delay: float = 0.2, nominal: bool = True,
                        seed: int = 0) -> dict:
    """(c) Fraction of runs completed (no workspace-limit stop) under Table I low gains.

    Every participant gets ``visual_delay`` [s]; ``nominal=True`` removes the proprioceptive bias
    and drift (``radial_gain=1, drift_std=0``). Returns ``{"completed_fraction", "failed": [ids],
    "max_abs_position_m": [per participant], "mean_error_m": [per participant], "n"}``.
    """
    import gymnasium as gym

    import rehyb_envs  # noqa: F401
    from rehyb_envs.references import rounded_rectangle

    if not participants:
        raise ValueError("participants must be a non-empty list")
    ref = rounded_rectangle(repetitions=laps)
    failed, qmax, err = [], [], []
    for i, p0 in enumerate(participants):
        _check_participant(p0)
        p = replace(p0, visual_delay=visual_delay)
        if nominal:
            p = replace(p, radial_gain=1.0, drift_std=0.0)
        env = gym.make("rehyb/Manipulandum-v0", participant=p, reference=ref)
        r = _rollout(env, _ctc(env, "low"), seed + i)
        if r["failure"]:
            failed.append(p.participant_id)
        qmax.append(float(np.abs(r["q"]).max()))
        err.append(float(np.linalg.norm(r["e"], axis=1).mean()))
    n = len(participants)
    return {"completed_fraction": (n - len(failed)) / n, "failed": failed, "max_abs_position_m": qmax,
            "mean_error_m": err, "n": n}


def force_vs_cocontraction(p: Any, scales: tuple[float, ...] = (0.0, 1.0, 2.0), laps: int = 1,
                           seed: int = 0) -> dict:
    """(d) Interaction force under Table I high gains vs the co-contraction scale.

    ``p``'s ``cocontraction_max`` is multiplied by each of ``scales``. Returns ``{"scales",
    "mean_force_N", "max_force_N", "mean_error_m"}`` (force: ``|F_h|`` per tick, after the ramp).
    """
    import gymnasium as gym

    import rehyb_envs  # noqa: F401
    from rehyb_envs.references import rounded_rectangle

    _check_participant(p)
    if not hasattr(p, "cocontraction_max"):
        raise ValueError("p must have a cocontraction_max (model='intermittent')")
    ref = rounded_rectangle(repetitions=laps)
    mean_f, max_f, err = [], [], []
    for s in scales:
        ps = replace(p, cocontraction_max=p.cocontraction_max * float(s))
        env = gym.make("rehyb/Manipulandum-v0", participant=ps, reference=ref)
        r = _rollout(env, _ctc(env, "high"), seed)
        k0 = round(ref.ramp_time / env.unwrapped.dt)
        fn = np.linalg.norm(r["f_h"][k0:], axis=1)
        mean_f.append(float(fn.mean()))
        max_f.append(float(fn.max()))
        err.append(float(np.linalg.norm(r["e"][k0:], axis=1).mean()))
    return {"scales": list(scales), "mean_force_N": mean_f, "max_force_N": max_f, "mean_error_m": err}


def interaction_cost_us(p: Any, n: int = 20000, seed: int = 0) -> float:
    """Microseconds per ``interaction`` call (median of 5 blocks), on a moving handle."""
    _check_participant(p)
    rng = np.random.default_rng(seed)
    st = p.initial_state()
    dt = 0.005
    ts = np.arange(n) * dt
    qs = 0.12 * np.stack([np.cos(0.6 * ts), np.sin(0.6 * ts)], 1)
    vs = 0.072 * np.stack([-np.sin(0.6 * ts), np.cos(0.6 * ts)], 1)
    rs = qs * 1.02
    blocks = []
    m = n // 5
    for b in range(5):
        t0 = time.perf_counter()
        for k in range(b * m, (b + 1) * m):
            p.interaction(qs[k], vs[k], rs[k], vs[k], ts[k], dt, st, rng)
        blocks.append((time.perf_counter() - t0) / m * 1e6)
    return float(np.median(blocks))


def acceptance_summary(dev_participants: list, surrogate: Any, laps: int = 5, seed: int = 0) -> dict:
    """All four acceptance numbers on ``surrogate + dev_participants`` (for ``benchmarks/study.py``):
    ``{"stiffness_150ms_N_per_m": [min, max], "tracking_error_peak_hz": [per participant],
    "tracking_error_peak_hz_median", "tracking_error_band_power_fraction": [per participant],
    "free_tracking_failures", "kp1_completed_fraction", "kp1_failed", "force_vs_cocontraction"
    (surrogate), "interaction_us", "loadavg"}``."""
    ps = [surrogate, *dev_participants]
    k = [stiffness_at_150ms(p, seed=seed) for p in ps]
    tr = [tracking_error_peak_hz(p, laps=max(laps, 2), seed=seed) for p in ps]
    peaks = [x["peak_hz"] for x in tr]
    c = low_gain_completion(ps, laps=laps, seed=seed)
    d = force_vs_cocontraction(surrogate, laps=1, seed=seed)
    return {"stiffness_150ms_N_per_m": [min(x["min"] for x in k), max(x["max"] for x in k)],
            "tracking_error_peak_hz": peaks, "tracking_error_peak_hz_median": float(np.nanmedian(peaks)),
            "tracking_error_band_power_fraction": [x["band_power_fraction"] for x in tr],
            "free_tracking_failures": sum(x["failure"] for x in tr),
            "kp1_completed_fraction": c["completed_fraction"], "kp1_failed": c["failed"],
            "force_vs_cocontraction": d, "interaction_us": interaction_cost_us(surrogate),
            "loadavg": list(os.getloadavg())}


def _main() -> None:  # pragma: no cover - command-line helper
    """``python -m rehyb_envs.participant_checks [SEED] [N] [LAPS]``: the acceptance numbers on the
    surrogate + ``make_participants(N, seed=SEED)`` (development seeds; default 100, 9, 5) as one
    JSON line, with the as-drawn low-gain completion and (d) on every participant."""
    import json
    import sys

    from rehyb_envs.patients import make_participants, surrogate_participant

    seed = int(sys.argv[1]) if len(sys.argv) > 1 else 100
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 9
    laps = int(sys.argv[3]) if len(sys.argv) > 3 else 5
    t0 = time.time()
    ps = make_participants(n, seed=seed)
    s = surrogate_participant()
    r = acceptance_summary(ps, s, laps=laps)
    r["kp1_completed_fraction_as_drawn"] = low_gain_completion([s, *ps], laps=laps, nominal=False)["completed_fraction"]
    d = [force_vs_cocontraction(p, scales=(0.0, 1.0, 2.0)) for p in ps]
    r["force_rises_fraction"] = float(np.mean([x["mean_force_N"][0] < x["mean_force_N"][1] < x["mean_force_N"][2]
                                               for x in d]))
    r["force_mean_N_by_scale_median"] = np.median([x["mean_force_N"] for x in d], axis=0).tolist()
    r["legacy_interaction_us"] = interaction_cost_us(surrogate_participant(model="legacy"))
    r.update(seed=seed, n=n, laps=laps, seconds=time.time() - t0, loadavg_end=list(os.getloadavg()))
    print(json.dumps(r))


if __name__ == "__main__":  # pragma: no cover
    _main()
