"""Patient (participant) models: the human interaction term ``f_i(q, qd, qdd, t)`` of paper 1 eq. (1).

In paper 1 eq. (1), ``H qdd + C qd + g + f_i(x) = u``: ``f_i`` is *minus* the force/torque that
the human applies to the device. A :class:`Participant` applies

    F_h = F_vol + F_pas + F_spa,          f_i = -F_h,

* **Volitional effort** toward the target through imperfect feedback (paper 1 Sec. V-A: the
  participant sees the target, but of their own handle only the *angle* from the origin). The
  participant estimates their own radius by proprioception with a gain error ``radial_gain``
  (``r_hat = rho r``) that they trust with weight ``proprio_weight`` against the assumption
  "I am at the target's radius": ``r_hat = w (rho r + b) + (1 - w) |p_ref|``, ``p_hat = r_hat e_theta``
  (``b``: proprioceptive drift, below).
  Without vision of the hand, proprioception drifts: the radial estimate carries an
  Ornstein-Uhlenbeck drift ``b(t)`` (std ``drift_std``, time constant ``drift_time``),
  ``r_hat = w (rho r + b) + (1 - w) |p_ref|``. The participant also compensates the elastic
  pull of their own relaxed arm with an internal model of quality ``compensation`` ``c``,
  evaluated at the *perceived* position (internal models of limb dynamics: Shadmehr &
  Mussa-Ivaldi 1994; Wolpert, Ghahramani & Jordan 1995). The command
  ``K_v (p_ref - p_hat) + D_v (v_ref - v) + c K_p (p_hat - q_rest)`` is saturated at ``max_force``, scaled by
  the fatigue factor, corrupted by motor noise, and low-pass filtered by first-order muscle
  activation dynamics (time constant ``activation_time``). With ``feedback="full"`` (joint-space
  envs) the participant perceives the true position.
  Participants differ in proficiency: volitional stiffness/damping, radial bias and trust.
* **Passive** visco-elasticity of the relaxed arm about a rest posture: ``-K_p (q - q_rest) - B_p qd``.
* **Spasticity**: velocity-dependent resistance above a catch velocity (Lance 1980's definition of
  spasticity as a velocity-dependent increase of the tonic stretch reflex):
  ``-k_s max(|qd| - v_th, 0) sign(qd)`` per axis.
* **Inertia** of the arm: on the manipulandum the participant's effective endpoint mass
  ``arm_mass`` is rigidly attached to the handle in the simulation (``f_i`` then contains
  ``arm_mass qdd`` exactly), while the device model ``H`` does not know it.
* **Fatigue** (time-varying, paper 1 Remark 1): the volitional capacity decays within a run,
  ``a(t) = a_min + (1 - a_min) exp(-t / T_fat)``.

Parameter ranges of :func:`make_participants` (uniform unless stated; documented assumptions, not
fitted to any study outcome):

==========================  ====================  ==============================================
parameter                    healthy range         source / rationale
==========================  ====================  ==============================================
vol_stiffness K_v            40 - 160 N/m          visually guided tracking; endpoint stiffness of
                                                   the order of 10^2 N/m (Mussa-Ivaldi et al. 1985)
vol_damping D_v              (0.15 - 0.30) K_v s   near-critical damping of the arm's ~2 kg endpoint
radial_gain rho              N(1, 0.15) in         proprioceptive distance errors of 10-20 %
                             [0.6, 1.4]            (van Beers, Sittig & Denier van der Gon 1998)
proprio_weight w             0.3 - 1.0             proficiency in using the limited feedback
passive_stiffness K_p        10 - 50 N/m           relaxed arm, well below active postural stiffness
passive_damping B_p          2 - 8 N s/m           endpoint viscosity (Tsuji et al. 1995)
rest_position                N(0, 0.02) m          relaxed posture near the workspace centre
spasticity k_s / v_th        0 - 2 N s/m / 0.10-0.20 healthy: negligible; ``population="impaired"``:
                             m/s                   10 - 40 N s/m above 0.03 - 0.08 m/s
fatigue a_min / T_fat        0.6 - 0.9 / 60-300 s  gradual loss of volitional effort in a session
max_force                    20 - 40 N             comfortable planar arm forces
activation_time              0.04 - 0.08 s         muscle activation dynamics (Winters & Stark 1985)
noise_std                    0.2 - 1.0 N           signal-independent motor noise
delay                        0.04 - 0.10 s         latency of the proprioceptive (long-latency,
                                                   transcortical) feedback loop, 50-100 ms
                                                   (Pruszynski & Scott 2012); visual loops are
                                                   slower, but a healthy participant tracking a
                                                   predictable target does not destabilise a
                                                   compliant device (with 0.15 s the surrogate does)
drift_std / drift_time       0.01-0.04 m /         proprioceptive drift of the unseen hand, a
                             30-120 s (OU process) few cm over one to two minutes (Wann & Ibrahim
                                                   1992; Brown, Rosenbaum & Sainburg 2003)
compensation c               0.5 - 1.0             quality of the internal model of the own arm
arm_mass                     1.0 - 2.5 kg          effective endpoint mass of the arm coupled to
                                                   the handle (order of 1-3 kg, cf. Tsuji 1995)
==========================  ====================  ==============================================

The factory uses an explicit ``torch.Generator`` seeded by ``seed``; the per-step noise uses the
environment's ``np_random`` generator, so seeded episodes are reproducible.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch

__all__ = ["Participant", "HumanState", "make_participants", "make_joint_participants", "surrogate_participant",
           "no_participant"]


@dataclass
class HumanState:
    """Internal state of a participant during a run: filtered volitional force ``[d]`` and the
    queue of the last ``n_delay`` own states ``(q, qd)`` (feedback delay) and the drift ``[1]`` or ``[d]``."""

    f_vol: np.ndarray
    history: deque | None = None
    drift: np.ndarray | None = None

    def copy(self) -> "HumanState":
        hist = None if self.history is None else deque((a.copy(), b.copy()) for a, b in self.history)
        return HumanState(self.f_vol.copy(), hist, None if self.drift is None else self.drift.copy())


@dataclass(frozen=True)
class Participant:
    """Parameters of one participant (see the module docstring for the model and ranges).

    Units are SI in the env's joint coordinates (m and N for the manipulandum; rad and N m in
    joint-space envs). ``rest_position`` has one entry per joint.
    """

    participant_id: str
    vol_stiffness: float = 100.0
    vol_damping: float = 22.5
    radial_gain: float = 1.0
    proprio_weight: float = 0.65
    passive_stiffness: float = 30.0
    passive_damping: float = 5.0
    rest_position: tuple[float, ...] = (0.0, 0.0)
    spasticity_gain: float = 1.0
    spasticity_threshold: float = 0.15
    fatigue_min: float = 0.75
    fatigue_time: float = 180.0
    max_force: float = 30.0
    activation_time: float = 0.06
    noise_std: float = 0.6
    delay: float = 0.07
    arm_mass: float = 1.75
    drift_std: float = 0.025
    drift_time: float = 75.0
    compensation: float = 0.75
    feedback: Literal["angle", "full"] = "angle"
    active: bool = True

    def __post_init__(self) -> None:
        checks = {
            "vol_stiffness": self.vol_stiffness >= 0, "vol_damping": self.vol_damping >= 0,
            "radial_gain": self.radial_gain > 0, "proprio_weight": 0 <= self.proprio_weight <= 1,
            "passive_stiffness": self.passive_stiffness >= 0, "passive_damping": self.passive_damping >= 0,
            "spasticity_gain": self.spasticity_gain >= 0, "spasticity_threshold": self.spasticity_threshold >= 0,
            "fatigue_min": 0 < self.fatigue_min <= 1, "fatigue_time": self.fatigue_time > 0,
            "max_force": self.max_force > 0, "activation_time": self.activation_time > 0,
            "noise_std": self.noise_std >= 0, "delay": 0 <= self.delay <= 1.0,
            "arm_mass": self.arm_mass >= 0, "drift_std": self.drift_std >= 0, "drift_time": self.drift_time > 0,
            "compensation": 0 <= self.compensation <= 1,
        }
        for name, ok in checks.items():
            v = getattr(self, name)
            if not (ok and math.isfinite(v)):
                raise ValueError(f"{name} out of range or not finite: {v}")
        if self.feedback not in ("angle", "full"):
            raise ValueError(f"feedback must be 'angle' or 'full', got {self.feedback!r}")
        if self.feedback == "angle" and len(self.rest_position) != 2:
            raise ValueError("feedback='angle' needs a planar participant: rest_position must have 2 entries")
        object.__setattr__(self, "_rest", np.asarray(self.rest_position, dtype=np.float64))

    @property
    def dof(self) -> int:
        return len(self.rest_position)

    def as_dict(self) -> dict:
        """All parameters as a plain dict (JSON-serialisable)."""
        d = asdict(self)
        d["rest_position"] = list(self.rest_position)
        return d

    def describe(self) -> str:
        """One line per parameter, for printing each participant's parameters."""
        return "\n".join(f"{k:>22s}: {v}" for k, v in self.as_dict().items())

    def initial_state(self) -> HumanState:
        return HumanState(np.zeros(self.dof), drift=np.zeros(1 if self.feedback == "angle" else self.dof))

    def fatigue(self, t: float) -> float:
        """Volitional capacity ``a(t) in [a_min, 1]``."""
        return self.fatigue_min + (1.0 - self.fatigue_min) * math.exp(-t / self.fatigue_time)

    def perceived_position(self, q: np.ndarray, q_ref: np.ndarray, drift: np.ndarray | None = None) -> np.ndarray:
        """``p_hat``: what the participant believes their position is, ``[d]``.

        ``drift`` is the current proprioceptive drift (``[1]`` radial for ``"angle"``, ``[d]`` for
        ``"full"``; ``None``: none)."""
        if self.feedback == "full":
            return q if drift is None else q + drift
        r = math.hypot(q[0], q[1])
        if r < 1e-9:  # the pointer angle is undefined at the origin: assume "I am where I started"
            return q
        r_prop = self.radial_gain * r + (0.0 if drift is None else float(drift[0]))
        r_hat = self.proprio_weight * r_prop + (1.0 - self.proprio_weight) * math.hypot(q_ref[0], q_ref[1])
        return (r_hat / r) * q

    def interaction(self, q: np.ndarray, qd: np.ndarray, q_ref: np.ndarray, qd_ref: np.ndarray, t: float,
                    dt: float, state: HumanState, rng: np.random.Generator) -> np.ndarray:
        """Advance the participant by ``dt`` and return ``f_i [d]`` (minus the applied force).

        ``state`` is updated in place (activation filter); ``rng`` supplies the motor noise.
        """
        if not self.active:
            return np.zeros(self.dof)
        qv, qdv = q, qd
        n_delay = int(round(self.delay / dt))
        if n_delay > 0:  # the volitional loop sees the own state of n_delay control steps ago
            h = state.history
            if h is None or len(h) != n_delay:
                state.history = h = deque([(q.copy(), qd.copy())] * n_delay)
            q_old, qdv = h.popleft()
            h.append((q.copy(), qd.copy()))
            qv = q_old + self.delay * qdv  # first-order forward prediction of the own position
        drift = state.drift if self.drift_std > 0 else None
        k = 0 if drift is None else drift.shape[0]
        z = rng.standard_normal(k + self.dof) if (k or self.noise_std > 0) else None
        if drift is not None:  # Ornstein-Uhlenbeck proprioceptive drift
            a = dt / self.drift_time
            drift += -a * drift + self.drift_std * math.sqrt(2.0 * a) * z[:k]  # type: ignore[index]
        p_hat = self.perceived_position(qv, q_ref, drift)
        f_cmd = self.vol_stiffness * (q_ref - p_hat) + self.vol_damping * (qd_ref - qdv)
        if self.compensation > 0:  # internal model of the own arm's passive elasticity (at p_hat)
            f_cmd = f_cmd + self.compensation * self.passive_stiffness * (p_hat - self._rest)  # type: ignore[attr-defined]
        n = math.sqrt(float(f_cmd @ f_cmd))
        scale = self.fatigue(t) * (self.max_force / n if n > self.max_force else 1.0)
        if self.noise_std > 0:
            f_cmd = scale * f_cmd + self.noise_std * z[k:]  # type: ignore[index]
        else:
            f_cmd = scale * f_cmd
        alpha = 1.0 - math.exp(-dt / self.activation_time)
        state.f_vol += alpha * (f_cmd - state.f_vol)
        # f_i = -(F_vol + F_pas + F_spa) with F_pas = -K_p (q - q_rest) - B_p qd and
        # F_spa = -k_s max(|qd| - v_th, 0) sign(qd) = -k_s (qd - clip(qd, -v_th, v_th))
        spa = qd - np.minimum(np.maximum(qd, -self.spasticity_threshold), self.spasticity_threshold)
        return (self.passive_stiffness * (q - self._rest) + self.passive_damping * qd  # type: ignore[attr-defined]
                + self.spasticity_gain * spa - state.f_vol)


def _u(g: torch.Generator, lo: float, hi: float) -> float:
    return float(lo + (hi - lo) * torch.rand((), generator=g, dtype=torch.float64))


def _n(g: torch.Generator, mean: float, std: float, lo: float, hi: float) -> float:
    return float(min(max(mean + std * torch.randn((), generator=g, dtype=torch.float64).item(), lo), hi))


def make_participants(n: int, seed: int = 0, population: Literal["healthy", "impaired"] = "healthy",
                      dof: int = 2, feedback: Literal["angle", "full"] = "angle") -> list[Participant]:
    """``n`` diverse, seeded participants (ids ``"P01"``, ``"P02"``, ...), see the module docstring.

    Args:
        n: number of participants (>= 1).
        seed: seed of the explicit ``torch.Generator``.
        population: ``"healthy"`` (paper 1's user study) or ``"impaired"`` (marked spasticity).
        dof: number of axes/joints (2 for the manipulandum).
        feedback: ``"angle"`` (paper 1 task) or ``"full"``.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if population not in ("healthy", "impaired"):
        raise ValueError(f"population must be 'healthy' or 'impaired', got {population!r}")
    g = torch.Generator().manual_seed(int(seed))
    out = []
    for i in range(n):
        kv = _u(g, 40.0, 160.0)
        if population == "healthy":
            ks, vth = _u(g, 0.0, 2.0), _u(g, 0.10, 0.20)
        else:
            ks, vth = _u(g, 10.0, 40.0), _u(g, 0.03, 0.08)
        out.append(Participant(
            participant_id=f"P{i + 1:02d}",
            vol_stiffness=kv,
            vol_damping=_u(g, 0.15, 0.30) * kv,
            radial_gain=_n(g, 1.0, 0.15, 0.6, 1.4),
            proprio_weight=_u(g, 0.3, 1.0),
            passive_stiffness=_u(g, 10.0, 50.0),
            passive_damping=_u(g, 2.0, 8.0),
            rest_position=tuple(_n(g, 0.0, 0.02, -0.06, 0.06) for _ in range(dof)),
            spasticity_gain=ks,
            spasticity_threshold=vth,
            fatigue_min=_u(g, 0.6, 0.9),
            fatigue_time=_u(g, 60.0, 300.0),
            max_force=_u(g, 20.0, 40.0),
            activation_time=_u(g, 0.04, 0.08),
            noise_std=_u(g, 0.2, 1.0),
            delay=_u(g, 0.04, 0.10),
            drift_std=_u(g, 0.01, 0.04),
            drift_time=_u(g, 30.0, 120.0),
            arm_mass=_u(g, 1.0, 2.5),
            compensation=_u(g, 0.5, 1.0),
            feedback=feedback,
        ))
    return out


def make_joint_participants(n: int, dof: int, seed: int = 0,
                            population: Literal["healthy", "impaired"] = "healthy") -> list[Participant]:
    """``n`` seeded joint-space participants (``feedback="full"``, units N m and rad) for the arm envs.

    Ranges (uniform; documented assumptions): volitional stiffness 2-10 N m/rad with damping
    (0.15-0.30) x stiffness s; passive joint stiffness 0.5-2 N m/rad healthy / 2-6 N m/rad impaired
    and damping 0.05-0.3 N m s/rad (elbow values of the order reported with the NeuroFlexor,
    Lindberg et al. 2011); spasticity 0-0.1 N m s/rad above 2-3 rad/s healthy / 0.5-3 N m s/rad
    above 0.3-1.0 rad/s impaired (velocity-dependent, Lance 1980); fatigue as in
    :func:`make_participants`; max volitional torque 5-20 N m; noise 0.05-0.2 N m; delay
    0.04-0.10 s; joint-angle drift 0.005-0.02 rad over 30-120 s; rest posture N(0, 0.1) rad.
    The segments' masses are in the MJCF already (``arm_mass = 0``).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if dof < 1:
        raise ValueError(f"dof must be >= 1, got {dof}")
    if population not in ("healthy", "impaired"):
        raise ValueError(f"population must be 'healthy' or 'impaired', got {population!r}")
    g = torch.Generator().manual_seed(int(seed))
    out = []
    for i in range(n):
        kv = _u(g, 2.0, 10.0)
        if population == "healthy":
            kp, ks, vth = _u(g, 0.5, 2.0), _u(g, 0.0, 0.1), _u(g, 2.0, 3.0)
        else:
            kp, ks, vth = _u(g, 2.0, 6.0), _u(g, 0.5, 3.0), _u(g, 0.3, 1.0)
        out.append(Participant(
            participant_id=f"J{i + 1:02d}", vol_stiffness=kv, vol_damping=_u(g, 0.15, 0.30) * kv,
            passive_stiffness=kp, passive_damping=_u(g, 0.05, 0.3),
            rest_position=tuple(_n(g, 0.0, 0.1, -0.3, 0.3) for _ in range(dof)),
            spasticity_gain=ks, spasticity_threshold=vth, fatigue_min=_u(g, 0.6, 0.9), fatigue_time=_u(g, 60.0, 300.0),
            max_force=_u(g, 5.0, 20.0), activation_time=_u(g, 0.04, 0.08), noise_std=_u(g, 0.05, 0.2),
            delay=_u(g, 0.04, 0.10), arm_mass=0.0, drift_std=_u(g, 0.005, 0.02), drift_time=_u(g, 30.0, 120.0),
            compensation=_u(g, 0.5, 1.0), feedback="full"))
    return out


def surrogate_participant(dof: int = 2, feedback: Literal["angle", "full"] = "angle") -> Participant:
    """The "surrogate" individual of paper 1 Sec. V-C: every parameter at the centre of its range."""
    return Participant(participant_id="surrogate", rest_position=(0.0,) * dof, feedback=feedback)


def no_participant(dof: int = 2) -> Participant:
    """A participant who applies no force at all (``f_i = 0``): the robot alone."""
    return Participant(participant_id="none", rest_position=(0.0,) * dof, feedback="full", active=False)


def _main() -> None:  # pragma: no cover - printing helper
    """``python -m rehyb_envs.patients [N] [SEED]``: print every participant's parameters."""
    import sys

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 9
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    for p in [surrogate_participant(), *make_participants(n, seed=seed)]:
        print(f"--- {p.participant_id}")
        print(p.describe())


if __name__ == "__main__":  # pragma: no cover
    _main()
