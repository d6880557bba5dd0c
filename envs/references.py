"""Reference trajectories ``t -> (q_ref, qd_ref, qdd_ref)`` for the rehyb environments.

Every reference is twice continuously differentiable with bounded derivatives (paper 1,
Assumption 3) and returns exact analytic derivatives (no finite differences):

* :func:`rounded_rectangle` -- the task of paper 1 Fig. 3: a rounded rectangle traced
  counter-clockwise at constant path speed, five repetitions per run. A rectangle with circular
  corners has a curvature jump at every arc/straight junction, so a constant-speed traversal has a
  discontinuous acceleration; the path is therefore represented by a truncated Fourier series of
  the exact constant-speed curve with Lanczos sigma factors, which is C-infinity. The deviation from
  the exact geometric curve is reported by :attr:`FourierReference.fit_error` (below 1.5 mm for the
  default 0.30 m x 0.20 m rectangle).
* :class:`SineReference` -- ``q_d(t) = a_d sin(t) 1`` of paper 4 Sec. VI-B (``a_d = pi/2``).
* :func:`ellipse_joint_reference` -- the hand ellipse of paper 3 Sec. V (period 6 s) mapped to
  joint space by damped least-squares inverse kinematics on the MuJoCo model, again stored as a
  Fourier series in joint space (so ``qd_ref``, ``qdd_ref`` are exact derivatives of ``q_ref``).

A smooth start: :class:`FourierReference` runs the phase through a quintic speed ramp of
``ramp_time`` seconds, so that ``qd_ref(0) = 0`` and ``qdd_ref`` is continuous; the run lasts
``repetitions`` laps after the ramp's phase lag (``duration = repetitions * period + ramp_time / 2``).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = ["Reference", "FourierReference", "SineReference", "rounded_rectangle", "rounded_rectangle_path",
           "ellipse_joint_reference"]


class Reference:
    """Base class: ``ref(t) -> (q [d], qd [d], qdd [d])`` as float64 numpy arrays; ``duration`` [s]."""

    dof: int
    duration: float

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - abstract
        raise NotImplementedError

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluation on many times: ``times [T] -> q, qd, qdd`` each ``[T, d]``."""
        out = [self(float(t)) for t in np.asarray(times, dtype=np.float64).ravel()]
        return tuple(np.stack([o[i] for o in out]) for i in range(3))  # type: ignore[return-value]

    def table(self, dt: float, n: int) -> np.ndarray:
        """``[n, 3, d]``: ``(q, qd, qdd)`` at ``t_k = k dt``, ``k = 0..n-1`` (an env's per-step cache)."""
        q, qd, qdd = self.sample(np.arange(n) * dt)
        return np.ascontiguousarray(np.stack([q, qd, qdd], axis=1))


class FourierReference(Reference):
    """A periodic curve ``P(phi)`` (period ``2 pi`` in ``phi``) with a smooth phase ramp.

    Args:
        samples: ``[N, d]`` points of one period, equally spaced in phase (``phi_n = 2 pi n / N``).
        period: lap time [s].
        n_harmonics: number of retained harmonics ``K`` (Lanczos sigma factors reduce ringing).
        repetitions: number of laps per run.
        ramp_time: duration [s] of the quintic speed ramp from rest (0 disables it).

    ``q(t) = P(phi(t))``, ``qd = P'(phi) phi'``, ``qdd = P''(phi) phi'^2 + P'(phi) phi''``.
    """

    def __init__(self, samples: np.ndarray, period: float, n_harmonics: int = 25, repetitions: int = 5,
                 ramp_time: float = 2.0) -> None:
        x = np.asarray(samples, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] < 2 * n_harmonics + 1:
            raise ValueError(f"samples must have shape [N, d] with N >= 2 n_harmonics + 1, got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("samples must be finite")
        if not (period > 0 and math.isfinite(period)):
            raise ValueError(f"period must be a positive finite number of seconds, got {period}")
        if repetitions < 1:
            raise ValueError(f"repetitions must be >= 1, got {repetitions}")
        if ramp_time < 0:
            raise ValueError(f"ramp_time must be >= 0, got {ramp_time}")
        n = x.shape[0]
        self.dof = x.shape[1]
        F = np.fft.rfft(x, axis=0) / n  # [N//2+1, d]
        k = np.arange(1, n_harmonics + 1)
        sigma = np.sinc(k / (n_harmonics + 1))  # Lanczos sigma factors
        self._a0 = F[0].real.copy()
        self._a = 2.0 * F[1 : n_harmonics + 1].real * sigma[:, None]  # cos coefficients [K, d]
        self._b = -2.0 * F[1 : n_harmonics + 1].imag * sigma[:, None]  # sin coefficients [K, d]
        self._k = k.astype(np.float64)
        self._ka = self._k[:, None] * self._a
        self._kb = self._k[:, None] * self._b
        self._kka = self._k[:, None] * self._ka
        self._kkb = self._k[:, None] * self._kb
        self.period = float(period)
        self.omega = 2.0 * math.pi / self.period
        self.ramp_time = float(ramp_time)
        self.repetitions = int(repetitions)
        self.duration = self.repetitions * self.period + 0.5 * self.ramp_time
        phi = 2 * math.pi * np.arange(n) / n
        fit = np.stack([self.curve(p)[0] for p in phi])
        self.fit_error = float(np.max(np.linalg.norm(fit - x, axis=1)))
        """Largest distance between the Fourier curve and the given samples (same units as samples)."""

    def curve(self, phi: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``P(phi), P'(phi), P''(phi)``, each ``[d]`` (``phi [T, 1]``: each ``[T, d]``)."""
        kp = self._k * phi
        c, s = np.cos(kp), np.sin(kp)
        p = self._a0 + c @ self._a + s @ self._b
        dp = -s @ self._ka + c @ self._kb
        ddp = -c @ self._kka - s @ self._kkb
        return p, dp, ddp

    def phase(self, t: float) -> tuple[float, float, float]:
        """Phase ``phi(t)`` and its first two time derivatives (quintic ramp, then ``omega``)."""
        w, T = self.omega, self.ramp_time
        if T <= 0.0 or t >= T:
            return w * (t - 0.5 * T), w, 0.0
        if t <= 0.0:
            return 0.0, 0.0, 0.0
        u = t / T
        S = u**4 * (2.5 - 3.0 * u + u * u)  # integral of the quintic smoothstep
        s = u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
        ds = 30.0 * u * u * (1.0 - u) ** 2
        return w * T * S, w * s, w * ds / T

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        phi, dphi, ddphi = self.phase(float(t))
        p, dp, ddp = self.curve(phi)
        return p, dp * dphi, ddp * dphi * dphi + dp * ddphi

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised evaluation: ``times [T] -> q, qd, qdd`` each ``[T, d]``."""
        ph = np.array([self.phase(float(t)) for t in np.asarray(times, dtype=np.float64).ravel()])
        p, dp, ddp = self.curve(ph[:, :1])
        dphi, ddphi = ph[:, 1:2], ph[:, 2:3]
        return p, dp * dphi, ddp * dphi * dphi + dp * ddphi


def rounded_rectangle_path(half_width: float = 0.15, half_height: float = 0.10, corner_radius: float = 0.05,
                           n: int = 2048) -> np.ndarray:
    """``n`` points equally spaced in arc length on a rounded rectangle centred at the origin.

    Starts at ``(half_width, 0)`` and runs counter-clockwise. Returns ``[n, 2]`` [m].
    """
    a, b, r = half_width, half_height, corner_radius
    if not (0 < r <= min(a, b)):
        raise ValueError(f"corner_radius must be in (0, min(half_width, half_height)], got {r}")
    sx, sy, arc = 2 * (a - r), 2 * (b - r), 0.5 * math.pi * r
    # segments (counter-clockwise from the middle of the right edge)
    segs = [("line", (a, 0.0), (0.0, 1.0), b - r), ("arc", (a - r, b - r), 0.0, arc),
            ("line", (a - r, b), (-1.0, 0.0), sx), ("arc", (-a + r, b - r), 0.5 * math.pi, arc),
            ("line", (-a, b - r), (0.0, -1.0), sy), ("arc", (-a + r, -b + r), math.pi, arc),
            ("line", (-a + r, -b), (1.0, 0.0), sx), ("arc", (a - r, -b + r), 1.5 * math.pi, arc),
            ("line", (a, -b + r), (0.0, 1.0), b - r)]
    total = sum(s[3] for s in segs)
    out = np.empty((n, 2))
    for i, s in enumerate(np.arange(n) * total / n):
        for kind, p0, d, length in segs:
            if s <= length or (kind, p0) == segs[-1][:2]:
                if kind == "line":
                    out[i] = (p0[0] + d[0] * s, p0[1] + d[1] * s)
                else:
                    ang = d + s / r
                    out[i] = (p0[0] + r * math.cos(ang), p0[1] + r * math.sin(ang))
                break
            s -= length
    return out


def rounded_rectangle(half_width: float = 0.15, half_height: float = 0.10, corner_radius: float = 0.05,
                      lap_time: float = 10.0, repetitions: int = 5, ramp_time: float = 2.0,
                      n_harmonics: int = 40) -> FourierReference:
    """The rounded-rectangle task of paper 1 Fig. 3 in the manipulandum's (x, y) rails [m].

    Defaults: 0.30 m x 0.20 m with 0.05 m corners (inside the +-0.20 m workspace), 10 s per lap,
    five laps (50 s: about 10,000 samples at 200 Hz, as in paper 1 Sec. V-B).
    """
    path = rounded_rectangle_path(half_width, half_height, corner_radius)
    return FourierReference(path, lap_time, n_harmonics=n_harmonics, repetitions=repetitions, ramp_time=ramp_time)


class SineReference(Reference):
    """``q_d(t) = a_d sin(omega t) 1`` (paper 4 Sec. VI-B: ``a_d = pi/2``, ``omega = 1``).

    Args:
        dof: number of joints ``d``.
        amplitude: ``a_d`` [rad].
        omega: angular frequency [rad/s].
        duration: run length [s] (default ``4 pi``, two periods).
    """

    def __init__(self, dof: int = 2, amplitude: float = math.pi / 2, omega: float = 1.0,
                 duration: float = 4 * math.pi) -> None:
        if dof < 1:
            raise ValueError(f"dof must be >= 1, got {dof}")
        if not (duration > 0):
            raise ValueError(f"duration must be > 0, got {duration}")
        self.dof, self.amplitude, self.omega, self.duration = int(dof), float(amplitude), float(omega), float(duration)
        self._one = np.ones(self.dof)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, w = self.amplitude, self.omega
        s, c = math.sin(w * t), math.cos(w * t)
        return a * s * self._one, a * w * c * self._one, -a * w * w * s * self._one


def ellipse_joint_reference(xml_path: str, site: str, center: Sequence[float], axis_u: Sequence[float],
                            axis_v: Sequence[float], q_init: Sequence[float], period: float = 6.0,
                            repetitions: int = 10, ramp_time: float = 2.0, n_samples: int = 256,
                            n_harmonics: int = 20, posture_weight: float = 0.2,
                            tol: float = 1e-10) -> FourierReference:
    """Hand ellipse ``c + cos(phi) u + sin(phi) v`` (paper 3 Sec. V, period 6 s) in joint space.

    Damped least-squares IK on the MuJoCo model, warm-started along the curve; the redundancy of
    a 4-DoF arm tracking a 3-D point is resolved by a pull of gain ``posture_weight`` toward
    ``q_init`` projected into the Jacobian's null space, so the joint path is smooth and closes on itself.

    Args:
        xml_path: MJCF file. site: name of the hand site. center, axis_u, axis_v: ``[3]`` [m].
        q_init: ``[d]`` posture used to start and regularise the IK.
    Returns:
        A :class:`FourierReference` in joint space; ``hand_error`` attribute holds the largest
        Cartesian distance [m] between the achieved hand positions and the ellipse.
    """
    import mujoco

    m = mujoco.MjModel.from_xml_path(xml_path)
    d = mujoco.MjData(m)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid < 0:
        raise ValueError(f"site {site!r} not found in {xml_path}")
    c, u, v = (np.asarray(a, dtype=np.float64) for a in (center, axis_u, axis_v))
    q0 = np.asarray(q_init, dtype=np.float64)
    if q0.shape != (m.nq,):
        raise ValueError(f"q_init must have shape [{m.nq}], got {q0.shape}")
    jac = np.zeros((3, m.nv))
    q = q0.copy()
    qs, errs = [], []
    for sweep in range(2):  # the second sweep starts from the end of the first: the loop closes
        qs, errs = [], []
        for i in range(n_samples):
            phi = 2 * math.pi * i / n_samples
            target = c + math.cos(phi) * u + math.sin(phi) * v
            for _ in range(30):
                d.qpos[:] = q
                mujoco.mj_kinematics(m, d)
                mujoco.mj_comPos(m, d)
                err = target - d.site_xpos[sid]
                mujoco.mj_jacSite(m, d, jac, None, sid)
                jp = jac.T @ np.linalg.inv(jac @ jac.T + 1e-8 * np.eye(3))  # damped pseudo-inverse
                dq = jp @ err + (np.eye(m.nv) - jp @ jac) @ (posture_weight * (q0 - q))
                q = q + dq
                if float(err @ err) < tol * tol and np.linalg.norm(dq) < 1e-4:
                    break
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            errs.append(float(np.linalg.norm(target - d.site_xpos[sid])))
            qs.append(q.copy())
    ref = FourierReference(np.array(qs), period, n_harmonics=n_harmonics, repetitions=repetitions, ramp_time=ramp_time)
    ref.hand_error = max(errs)  # type: ignore[attr-defined]
    return ref
