"""The hidden "true" FES-driven elbow-flexor model of ``rehyb/FESElbow-v0``.

Nothing in here is visible to a controller through the observation: the controller sees the joint
angle, velocity, the reference, time and the stimulation it applied. The map from stimulation to
joint torque is what the online stimulation map (`rehyb_torch.fes`) learns (the deliverable's "FES stimulation mapping" variable,
paper Sec. 2 and Table 2: low amplitudes, time-varying, short calibration).

Compact joint-space Hill-type model, stimulation ``I`` [mA] (pulse amplitude at a fixed pulse
width and frequency ``f``):

1. Recruitment curve (piecewise linear, Veltink et al. 1992, "Nonlinear joint angle control for
   artificially stimulated muscle", IEEE TBME 39(4)):
   ``u_r = clip((I - I_thr) / (I_sat - I_thr), 0, 1)``, times the frequency factor
   ``q(f) = (0.1 f)^2 / (1 + (0.1 f)^2)``;  ``u = u_r q(f)``.
2. First-order activation dynamics (electrically evoked, ``T_a`` about 0.26 s):
   ``a_dot = (u - a) / T_a``.
3. Riener's fatigue/recovery "fitness" (Riener, Quintern & Schmidt 1996, J. Biomech. 29(9);
   Riener & Fuhr 1998): ``mu_dot = (mu_min - mu) a lambda(f) / T_fat + (1 - mu)(1 - a lambda(f)) / T_rec``
   with ``lambda(f) = 1 - beta + beta (f / 100)^2``.
4. Torque ``tau = a mu tau_max f_l(l(q)) f_v(v(qd)) + tau_passive(q, qd)`` with De Groote et al.
   (2016, Ann. Biomed. Eng. 44(10)) active force-length (sum of three Gaussians) and force-velocity
   (asinh form) multipliers; normalised fibre length ``l(q) = 1 - k_l (q - q_opt)`` (the flexor
   shortens as the elbow flexes) and normalised fibre velocity ``v = -k_l qd / v_max``.
   Passive tissue: ``tau_passive = -k_p (q - q_rest) - b_p qd`` (linear elastic + viscous
   element, the antagonist together with gravity).

Parameters are per patient: :func:`sample_muscle_params` draws a seeded, plausible patient around
the nominal values. Everything is float64 numpy; the env integrates it at the MuJoCo rate.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

__all__ = ["MuscleParams", "FESMuscle", "recruitment", "force_length", "force_velocity", "sample_muscle_params"]

# De Groote et al. (2016) active force-length: three Gaussians (amplitude, centre, width terms)
_B1 = np.array([0.815, 0.433, 0.100])
_B2 = np.array([1.055, 0.717, 1.000])
_B3 = np.array([0.162, -0.030, 0.354])
_B4 = np.array([0.063, 0.200, 0.0])
# De Groote et al. (2016) force-velocity: f_v(v) = d1 log(d2 v + d3 + sqrt((d2 v + d3)^2 + 1)) + d4
_D = (-0.318, -8.149, -0.374, 0.886)


@dataclass(frozen=True)
class MuscleParams:
    """Parameters of the hidden FES elbow-flexor model (units in brackets).

    ``I_thr``/``I_sat`` [mA]: recruitment threshold and saturation (Veltink 1992: 20 / 60 mA).
    ``freq`` [Hz]: stimulation frequency. ``T_a`` [s]: activation time constant.
    ``T_fat``/``T_rec`` [s], ``mu_min``, ``beta``: Riener fatigue/recovery (T_fat 18-30 s,
    T_rec 40-50 s, mu_min 0.2). ``tau_max`` [N m]: maximal FES-evoked flexion torque (reduced,
    paretic muscle: the deliverable's "low amplitudes"). ``k_l`` [1/rad], ``q_opt`` [rad]: joint-
    space fibre-length map. ``v_max`` [optimal lengths/s]. ``k_p`` [N m/rad], ``q_rest`` [rad],
    ``b_p`` [N m s/rad]: passive tissue.
    """

    I_thr: float = 20.0
    I_sat: float = 60.0
    freq: float = 40.0
    T_a: float = 0.26
    T_fat: float = 20.0
    T_rec: float = 50.0
    mu_min: float = 0.2
    beta: float = 0.6
    tau_max: float = 7.0
    k_l: float = 0.35
    q_opt: float = 1.3
    v_max: float = 10.0
    k_p: float = 0.6
    q_rest: float = 0.35
    b_p: float = 0.15

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first parameter outside its physical range."""
        for name, value in asdict(self).items():
            if not math.isfinite(value):
                raise ValueError(f"MuscleParams.{name} must be finite, got {value}")
        if not 0.0 <= self.I_thr < self.I_sat:
            raise ValueError(f"MuscleParams needs 0 <= I_thr < I_sat, got {self.I_thr}, {self.I_sat}")
        for name in ("freq", "T_a", "T_fat", "T_rec", "tau_max", "k_l", "v_max"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"MuscleParams.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.mu_min < 1.0:
            raise ValueError(f"MuscleParams.mu_min must be in (0, 1), got {self.mu_min}")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"MuscleParams.beta must be in [0, 1], got {self.beta}")
        if self.k_p < 0.0 or self.b_p < 0.0:
            raise ValueError(f"MuscleParams.k_p and b_p must be >= 0, got {self.k_p}, {self.b_p}")

    @property
    def freq_factor(self) -> float:
        """Veltink's frequency factor q(f) = (0.1 f)^2 / (1 + (0.1 f)^2)."""
        x = (0.1 * self.freq) ** 2
        return x / (1.0 + x)

    @property
    def fatigue_lambda(self) -> float:
        """Riener's frequency dependence of fatigue, lambda(f) = 1 - beta + beta (f / 100)^2."""
        return 1.0 - self.beta + self.beta * (self.freq / 100.0) ** 2


def recruitment(I: np.ndarray | float, p: MuscleParams) -> np.ndarray:
    """Normalised muscle excitation u = clip((I - I_thr) / (I_sat - I_thr), 0, 1) q(f) (Veltink)."""
    u_r = np.clip((np.asarray(I, dtype=np.float64) - p.I_thr) / (p.I_sat - p.I_thr), 0.0, 1.0)
    return u_r * p.freq_factor


def force_length(l_norm: np.ndarray | float) -> np.ndarray:
    """De Groote (2016) active force-length multiplier of the normalised fibre length (~1 at 1)."""
    l = np.asarray(l_norm, dtype=np.float64)[..., None]
    return np.sum(_B1 * np.exp(-0.5 * (l - _B2) ** 2 / (_B3 + _B4 * l) ** 2), axis=-1)


def force_velocity(v_norm: np.ndarray | float) -> np.ndarray:
    """De Groote (2016) force-velocity multiplier of v / v_max (negative = shortening, ~1 at 0)."""
    d1, d2, d3, d4 = _D
    z = d2 * np.asarray(v_norm, dtype=np.float64) + d3
    return d1 * np.log(z + np.sqrt(z * z + 1.0)) + d4


class FESMuscle:
    """Stateful hidden muscle: activation ``a`` and fitness ``mu`` (Riener), integrated exactly.

    ``step(I, dt)`` advances (a, mu) over ``dt`` with the stimulation held constant: the activation
    ODE is linear and solved in closed form; mu uses the midpoint activation (its time scale,
    tens of seconds, is 4 orders of magnitude above the 1 ms step).
    """

    def __init__(self, params: MuscleParams | None = None) -> None:
        self.p = params if params is not None else MuscleParams()
        self.p.validate()
        self.a = 0.0
        self.mu = 1.0

    def reset(self, a: float = 0.0, mu: float = 1.0) -> None:
        """Rested muscle: no activation, full fitness."""
        self.a = float(a)
        self.mu = float(mu)

    def step(self, I: float, dt: float) -> None:
        """Advance activation (exact first-order lag) and fitness by ``dt`` seconds."""
        p = self.p
        u = min(max((float(I) - p.I_thr) / (p.I_sat - p.I_thr), 0.0), 1.0) * p.freq_factor
        a0 = self.a
        a1 = u + (a0 - u) * math.exp(-dt / p.T_a)
        am = 0.5 * (a0 + a1)
        lam = p.fatigue_lambda
        r_fat = am * lam / p.T_fat
        r_rec = (1.0 - am * lam) / p.T_rec
        # mu_dot = -(r_fat + r_rec) mu + (mu_min r_fat + r_rec): linear in mu, exact solution
        rate = r_fat + r_rec
        mu_inf = (p.mu_min * r_fat + r_rec) / rate
        self.mu = mu_inf + (self.mu - mu_inf) * math.exp(-rate * dt)
        self.a = a1

    def active_multiplier(self, q: np.ndarray | float, qd: np.ndarray | float) -> np.ndarray:
        """tau_max f_l(l(q)) f_v(v(qd)) [N m per unit activation and fitness]."""
        p = self.p
        l = 1.0 - p.k_l * (np.asarray(q, dtype=np.float64) - p.q_opt)
        v = -p.k_l * np.asarray(qd, dtype=np.float64) / p.v_max
        return p.tau_max * force_length(l) * np.maximum(force_velocity(v), 0.0)

    def passive_torque(self, q: np.ndarray | float, qd: np.ndarray | float) -> np.ndarray:
        """Linear elastic + viscous tissue torque [N m]."""
        p = self.p
        return -p.k_p * (np.asarray(q, dtype=np.float64) - p.q_rest) - p.b_p * np.asarray(qd, dtype=np.float64)

    def torque(self, q: float, qd: float) -> float:
        """Current total joint torque from the muscle state: a mu tau_max f_l f_v + passive [N m].

        Scalar fast path of ``a mu active_multiplier(q, qd) + passive_torque(q, qd)`` (the env calls
        it every 1 ms step).
        """
        p = self.p
        passive = -p.k_p * (q - p.q_rest) - p.b_p * qd
        if self.a == 0.0:
            return passive
        l = 1.0 - p.k_l * (q - p.q_opt)
        fl = 0.0
        for b1, b2, b3, b4 in zip(_B1.tolist(), _B2.tolist(), _B3.tolist(), _B4.tolist()):
            w = b3 + b4 * l
            fl += b1 * math.exp(-0.5 * (l - b2) ** 2 / (w * w))
        d1, d2, d3, d4 = _D
        z = d2 * (-p.k_l * qd / p.v_max) + d3
        fv = max(d1 * math.log(z + math.sqrt(z * z + 1.0)) + d4, 0.0)
        return self.a * self.mu * p.tau_max * fl * fv + passive

    def static_map(
        self, q: np.ndarray | float, qd: np.ndarray | float, I: np.ndarray | float, mu: float | None = None
    ) -> np.ndarray:
        """The hidden steady-state stimulation-to-torque map at fitness ``mu`` (default: current).

        ``T(q, qd, I) = u(I) mu tau_max f_l(q) f_v(qd) + tau_passive(q, qd)``: the torque the
        muscle settles to when ``I`` is held (activation converged). Broadcasts its array inputs.
        """
        m = self.mu if mu is None else float(mu)
        return recruitment(I, self.p) * m * self.active_multiplier(q, qd) + self.passive_torque(q, qd)

    def get_state(self) -> dict[str, float]:
        return {"a": self.a, "mu": self.mu}

    def set_state(self, state: dict[str, float]) -> None:
        self.a = float(state["a"])
        self.mu = float(state["mu"])


def sample_muscle_params(seed: int, spread: float = 0.15, base: MuscleParams | None = None) -> MuscleParams:
    """A seeded, plausible patient: each parameter scaled by a log-normal factor of std ``spread``.

    Recruitment threshold and saturation keep ``I_thr < I_sat``; ``mu_min`` stays in (0.1, 0.4).
    """
    if spread < 0.0 or not math.isfinite(spread):
        raise ValueError(f"spread must be a finite number >= 0, got {spread}")
    b = base if base is not None else MuscleParams()
    rng = np.random.default_rng(seed)

    def f() -> float:
        return float(np.exp(spread * rng.standard_normal()))

    I_thr = b.I_thr * f()
    I_sat = max(I_thr + 20.0, b.I_sat * f())
    p = replace(b, I_thr=I_thr, I_sat=I_sat, T_a=b.T_a * f(), T_fat=b.T_fat * f(), T_rec=b.T_rec * f(),
                mu_min=float(np.clip(b.mu_min * f(), 0.1, 0.4)), tau_max=b.tau_max * f(), k_l=b.k_l * f(),
                q_opt=b.q_opt * f(), k_p=b.k_p * f(), b_p=b.b_p * f())
    p.validate()
    return p
