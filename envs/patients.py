"""Participant models: the human interaction term ``f_i(q, qd, qdd, t)`` of paper 1 eq. (1).

In paper 1 eq. (1), ``H qdd + C qd + g + f_i(x) = u``: ``f_i`` is *minus* the force/torque that
the human applies to the device. Two models share the interface
``interaction(q, qd, q_ref, qd_ref, t, dt, state, rng) -> f_i [d]`` (called once per control
tick; ``state`` from ``initial_state()`` is updated in place):

* :class:`IntermittentParticipant` (``model = "intermittent"``, the DEFAULT of
  :func:`make_participants` and :func:`surrogate_participant`): a participant who plans intermittent
  minimum-jerk submovements toward a delayed, predicted target and holds their hand on that plan
  with a co-contraction-dependent endpoint impedance (so a device that fights them meets a stiff
  arm). Model and parameter table below.
* :class:`Participant` (``model = "legacy"``): the previous model, unchanged: a saturated,
  activation-filtered volitional force ``K_v (p_ref - p_hat) + D_v (v_ref - v)`` toward where the
  participant believes the target is, with a 10-50 N/m passive term as its only instantaneous
  stiffness. :func:`make_joint_participants` (joint-space envs) uses it (see there).

Intermittent participant (planar, 2 axes, SI units of the manipulandum)
-----------------------------------------------------------------------
The participant applies ``F_h = F_vol + F_pas + F_spa`` (``f_i = -F_h``):

1. **Perception** (paper 1 Sec. V-A): the participant sees the target and, of their own handle,
   only the pointer *angle* from the origin, both ``tau_v`` (``visual_delay``) old. The radius
   comes from biased, drifting proprioception fused with the prior "I am at the target's radius":
   ``r_hat = w (rho r + b) + (1 - w) |p_ref|``, ``p_hat = r_hat e_theta`` (``rho``:
   ``radial_gain``, ``w``: ``proprio_weight``, ``b``: Ornstein-Uhlenbeck drift with std
   ``drift_std`` and time constant ``drift_time``). ``feedback="full"``: ``p_hat = q + b``.
2. **Prediction** (forward model + delayed feedback): the perceived hand is the plan plus a
   low-passed percept-minus-plan offset, ``p_hat(t) = x_h(t) + o(t)``,
   ``o' = (p_hat(t - tau_v) - x_h(t - tau_v) - o) / T_e`` (``estimate_time`` ``T_e``), so that the
   hand's mechanical lag behind the plan is not fed back as a fresh error; the target is
   extrapolated from its delayed position, velocity and (finite-difference) acceleration,
   ``p*(s) = p_ref + (s - t + tau_v) v_ref + (s - t + tau_v)^2 a_ref / 2`` (all at ``t - tau_v``).
3. **Intermittent submovements** (intended hand trajectory ``x_h``): when the error that the
   current plan leaves at its end, ``e_end = p*(t_e) - [X_plan(t_e) + o(t)]``, exceeds
   the ``deadzone`` and at least ``refractory`` seconds have passed since the last onset, a new
   submovement starts from the current plan state ``(x_h, v_h, a_h)`` and ends after
   ``submovement_time`` ``T`` at ``p*(t + T) - o(t)`` with the target's predicted velocity
   (general minimum-jerk quintic, Flash & Hogan 1985; a new submovement takes over the ongoing one
   from its current state). After its end the plan continues at that end velocity.
4. **Yield or resist**: along the direction the participant cannot see (the radius, for
   ``feedback="angle"``) the intended trajectory relaxes toward the actual hand position,
   ``d x_h / dt += -lambda ((x_h - q) . e_r) e_r`` (``lambda``: ``yield_rate``): high ``lambda``
   yields to the device, low ``lambda`` resists it.
5. **Impedance around the plan, acting at once**:
   ``F_imp = a(t) (1 + c) [K (x_h - q) + beta K (v_h - qd)]`` with an anisotropic endpoint
   stiffness ``K = R(phi) diag(k, k / kappa) R(phi)^T`` (``stiffness``, ``stiffness_ratio``,
   ``stiffness_angle``), damping proportional to stiffness (``damping_ratio`` ``beta`` [s]),
   co-contraction ``c`` and the volitional capacity ``a(t)`` (fatigue).
6. **Co-contraction** ``c`` follows ``c_max s / (1 + s)``, ``s = |e| / e_c + |F_vol| / F_c``
   (``e = p_ref - p_hat`` at ``t - tau_v``: the perceived error; ``|F_vol|``: own force of the
   last tick), with time constant ``cocontraction_time``.
7. **Feedforward and motor noise**: an internal model of the own arm
   (``compensation`` ``m``: ``m (m_arm a_h + K_p (x_h - q_rest))``, Shadmehr & Mussa-Ivaldi 1994)
   plus signal-dependent noise ``N(0, (sigma_0 + cv |F_vol|)^2)`` per axis and tick is the command
   that first-order activation dynamics (``activation_time``) turn into force; it adds to
   ``F_imp``; ``|F_vol|`` is saturated at ``a(t) max_force``.
8. **Passive** visco-elasticity ``-K_p (q - q_rest) - B_p qd``, **spasticity**
   ``-k_s max(|qd| - v_th, 0) sign(qd)`` per axis (Lance 1980), **fatigue**
   ``a(t) = a_min + (1 - a_min) exp(-t / T_fat)``, and the arm's endpoint mass ``arm_mass``
   riding on the handle in the simulation (the env sets it; ``f_i`` then contains ``m_arm qdd``).
9. **Mid-run change** (:func:`with_change`): ``"fatigue_step"`` multiplies ``a(t)`` by
   ``1 - magnitude`` from ``change_time`` on; ``"spasticity_onset"`` adds ``magnitude`` [N s/m] to
   ``k_s`` and lowers ``v_th`` to ``min(v_th, 0.05 m/s)`` from ``change_time`` on.

Parameter ranges of :func:`make_participants` (uniform unless stated; taken from the literature
or stated as an assumption, never chosen from a study outcome):

=============================  =================  ================================================
parameter                      healthy range      source / rationale
=============================  =================  ================================================
visual_delay tau_v             0.12 - 0.20 s      visuomotor feedback latency of manual tracking,
                                                  about 150-200 ms (Miall, Weir & Stein 1993)
radial_gain rho                N(1, 0.15) in      proprioceptive distance errors of 10-20 %
                               [0.6, 1.4]         (van Beers, Sittig & Denier van der Gon 1998)
proprio_weight w               0.3 - 1.0          proficiency in using the limited feedback
drift_std / drift_time         0.01 - 0.04 m /    proprioceptive drift of the unseen hand, a few
                               30 - 120 s (OU)    cm in 1-2 min (Wann & Ibrahim 1992; Brown,
                                                  Rosenbaum & Sainburg 2003)
refractory                     0.17 - 0.55 s      ~170 ms between intermittent corrections (Miall
                                                  et al. 1993) up to the psychological refractory
                                                  period of 250-550 ms (van de Kamp et al. 2013)
deadzone                       0.005 - 0.009 m    error deadzone near 0.7 cm (Miall et al. 1993)
submovement_time T             0.25 - 0.45 s      assumption: corrective submovements of the
                                                  order of the refractory interval, minimum-jerk
                                                  shape (Flash & Hogan 1985)
estimate_time                  0.3 - 0.7 s        assumption: time constant with which the
                                                  delayed percept corrects the efference-copy
                                                  estimate of the hand (forward model + delayed
                                                  feedback, Wolpert, Ghahramani & Jordan 1995)
stiffness k (major axis)       300 - 700 N/m      postural endpoint stiffness of hundreds of N/m
stiffness_ratio kappa          1.5 - 3.0          with a 2-3:1 anisotropic ellipse (Mussa-Ivaldi,
                                                  Hogan & Bizzi 1985; Shadmehr & Mussa-Ivaldi
                                                  1993; Perreault, Kirsch & Crago 2001)
stiffness_angle phi            60 - 120 deg       major axis roughly along the shoulder-hand line
                                                  (Mussa-Ivaldi et al. 1985); assumption: the
                                                  device's +y rail points away from the body
damping_ratio beta = B / K     0.03 - 0.08 s      endpoint damping roughly 0.05 K (Selen, Franklin
                                                  & Wolpert 2009; Tsuji et al. 1995)
cocontraction_max c_max        0.5 - 1.5          co-contraction raises endpoint stiffness 1.5- to
                                                  2.5-fold (Gomi & Osu 1998; Perreault et al. 2001)
cocontraction_error e_c        0.01 - 0.03 m      co-activation grows with error (V-shaped rule,
                                                  Franklin et al. 2008); half-effect size is an
                                                  assumption (1-3 cm, a few deadzones)
cocontraction_force F_c        10 - 30 N          and with interaction force / instability
                                                  (Franklin et al. 2007); assumption: half effect
                                                  at about half the maximal force
cocontraction_time             0.10 - 0.30 s      assumption: faster than a submovement cycle
yield_rate lambda              0.2 - 2.0 1/s      assumption: time constant 0.5-5 s, between
                                                  yielding within a submovement and resisting over
                                                  a lap; unseen directions are not corrected
                                                  (minimal intervention, Todorov & Jordan 2002)
noise_base sigma_0             0.1 - 0.5 N        signal-independent floor
noise_cv cv                    0.02 - 0.05        signal-dependent noise with constant coefficient
                                                  of variation (Harris & Wolpert 1998; Jones,
                                                  Hamilton & Wolpert 2002)
activation_time                0.04 - 0.08 s      muscle activation dynamics (Winters & Stark 1985)
max_force                      20 - 40 N          comfortable planar arm forces
compensation m                 0.5 - 1.0          quality of the internal model of the own arm
passive_stiffness K_p          10 - 50 N/m        relaxed arm, well below active stiffness
passive_damping B_p            2 - 8 N s/m        endpoint viscosity (Tsuji et al. 1995)
rest_position                  N(0, 0.02) m       relaxed posture near the workspace centre
spasticity k_s / v_th          0 - 2 N s/m /      healthy: negligible; ``population="impaired"``:
                               0.10 - 0.20 m/s    10 - 40 N s/m above 0.03 - 0.08 m/s (Lance 1980)
fatigue a_min / T_fat          0.6 - 0.9 /        gradual loss of volitional capacity in a
                               60 - 300 s         session (paper 1 Remark 1)
arm_mass                       1.0 - 2.5 kg       effective endpoint mass of the arm coupled to
                                                  the handle (order of 1-3 kg, cf. Tsuji 1995)
=============================  =================  ================================================

Mid-run change ranges (:func:`with_change`): ``"fatigue_step"`` magnitude in (0, 0.8], typical
0.2-0.5 (maximal voluntary force drops by 20-50 % after fatiguing exercise, Gandevia 2001);
``"spasticity_onset"`` magnitude in (0, 60] N s/m, typical 10-40 N s/m (this module's impaired
range). ``change_time`` >= 0 s, within the run.

The acceptance experiments of this model (stiffness at 150 ms, tracking-error spectrum, low-gain
completion, force vs co-contraction) are in :mod:`rehyb_envs.participant_checks`.

Legacy model (:class:`Participant`), unchanged
----------------------------------------------
``F_h = F_vol + F_pas + F_spa`` with the volitional command
``K_v (p_ref - p_hat) + D_v (v_ref - v) + c K_p (p_hat - q_rest)`` (perception as in 1. above,
but from own states ``delay`` old with first-order forward prediction), saturated at
``max_force``, scaled by the fatigue factor, plus signal-independent noise ``noise_std``, low-pass
filtered by activation dynamics; passive, spastic, fatigue and arm-mass terms as in 8.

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
                                                   (Pruszynski & Scott 2012)
drift_std / drift_time       0.01-0.04 m /         proprioceptive drift of the unseen hand
                             30-120 s (OU process) (Wann & Ibrahim 1992; Brown et al. 2003)
compensation c               0.5 - 1.0             quality of the internal model of the own arm
arm_mass                     1.0 - 2.5 kg          effective endpoint mass (cf. Tsuji 1995)
==========================  ====================  ==============================================

The factories use an explicit ``torch.Generator`` seeded by ``seed``; the per-step noise uses the
environment's ``np_random`` generator, so seeded episodes are reproducible.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from typing import ClassVar, Literal

import numpy as np
import torch

__all__ = ["MODELS", "HumanState", "IntermittentParticipant", "IntermittentState", "Participant",
           "make_joint_participants", "make_participants", "no_participant", "quintic", "surrogate_participant",
           "with_change"]

MODELS = ("intermittent", "legacy")
"""Participant models of :func:`make_participants` / :func:`surrogate_participant` (first: default)."""


@dataclass
class HumanState:
    """Internal state of a participant during a run: filtered volitional force ``[d]`` and the
    queue of the last ``n_delay`` own states ``(q, qd)`` (feedback delay) and the drift ``[1]`` or ``[d]``."""

    f_vol: np.ndarray
    history: deque | None = None
    drift: np.ndarray | None = None

    def copy(self) -> HumanState:
        hist = None if self.history is None else deque((a.copy(), b.copy()) for a, b in self.history)
        return HumanState(self.f_vol.copy(), hist, None if self.drift is None else self.drift.copy())


class _ParticipantBase:
    """What both participant models share: range validation, ``dof``, ``as_dict``, ``describe``,
    ``initial_state`` and the gradual fatigue ``a(t) = a_min + (1 - a_min) exp(-t / T_fat)``
    (dataclass fields of the subclasses: ``participant_id``, ``rest_position``, ``feedback``,
    ``fatigue_min``, ``fatigue_time``, ...)."""

    _state_type: ClassVar[type] = HumanState

    def _validate(self, checks: dict[str, bool]) -> None:
        """Raise ``ValueError`` naming the first parameter whose check fails or that is not finite,
        or a ``feedback`` other than ``"angle"`` / ``"full"``."""
        for name, ok in checks.items():
            v = getattr(self, name)
            if not (ok and math.isfinite(v)):
                raise ValueError(f"{name} out of range or not finite: {v}")
        if self.feedback not in ("angle", "full"):  # type: ignore[attr-defined]
            raise ValueError(f"feedback must be 'angle' or 'full', got {self.feedback!r}")  # type: ignore[attr-defined]

    @property
    def dof(self) -> int:
        return len(self.rest_position)  # type: ignore[attr-defined]

    def as_dict(self) -> dict:
        """All parameters as a plain dict (JSON-serialisable)."""
        d = asdict(self)  # type: ignore[call-overload]
        d["rest_position"] = list(self.rest_position)  # type: ignore[attr-defined]
        return d

    def describe(self) -> str:
        """One line per parameter, for printing each participant's parameters."""
        return "\n".join(f"{k:>22s}: {v}" for k, v in self.as_dict().items())

    def initial_state(self) -> HumanState:
        """Zero volitional force ``[d]``, zero drift (``[1]`` radial for ``"angle"``, else ``[d]``)."""
        return self._state_type(np.zeros(self.dof), drift=np.zeros(1 if self.feedback == "angle" else self.dof))  # type: ignore[attr-defined]

    def fatigue(self, t: float) -> float:
        """Volitional capacity ``a(t) in [a_min, 1]``."""
        return self.fatigue_min + (1.0 - self.fatigue_min) * math.exp(-t / self.fatigue_time)  # type: ignore[attr-defined]


@dataclass(frozen=True)
class Participant(_ParticipantBase):
    """The LEGACY participant model (``model = "legacy"``, unchanged; module docstring, last part).

    Units are SI in the env's joint coordinates (m and N for the manipulandum; rad and N m in
    joint-space envs). ``rest_position`` has one entry per joint.
    """

    model: ClassVar[str] = "legacy"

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
        self._validate(checks)
        if self.feedback == "angle" and len(self.rest_position) != 2:
            raise ValueError("feedback='angle' needs a planar participant: rest_position must have 2 entries")
        object.__setattr__(self, "_rest", np.asarray(self.rest_position, dtype=np.float64))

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
        n_delay = round(self.delay / dt)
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


# ============================================================================ intermittent model
_CHANGE_KINDS = ("fatigue_step", "spasticity_onset")
_SPASTIC_ONSET_THRESHOLD = 0.05  # [m/s] catch velocity after a spasticity onset (impaired range centre)


@dataclass
class IntermittentState(HumanState):
    """Run state of an :class:`IntermittentParticipant` (extends :class:`HumanState`).

    ``f_vol [2]``: activation-filtered command (feedforward + motor noise) [N]; ``drift``: OU
    proprioceptive drift (``[1]`` radial or ``[2]``) [m]; ``buffer``: ring of the last
    ``n_delay + 1`` ticks ``(q, q_ref, qd_ref, x_h)`` (8 floats each) for the visual delay;
    ``plan``: current submovement ``[t0, T, cx0..cx5, cy0..cy5, x1x, x1y, v1x, v1y]`` (quintic
    coefficients in ``tau = t - t0``; after ``T`` the plan continues from ``x1`` at ``v1``);
    ``offset [2]``: yield relaxation added to the plan; ``cocontraction``: ``c``;
    ``force``: ``|F_vol|`` of the last tick [N]; ``n_submovements``: onsets so far;
    ``intended [2]``: the plan ``x_h`` of the last tick [m]; ``estimate [2]``: filtered
    percept-minus-plan offset ``o`` [m]; ``gains``: per-``dt`` filter constants.
    Plain Python data: copyable (:meth:`copy`) and picklable.
    """

    buffer: list | None = None
    k: int = 0
    dt: float = 0.0
    plan: list | None = None
    t_onset: float = -math.inf
    offset: list = field(default_factory=lambda: [0.0, 0.0])
    cocontraction: float = 0.0
    force: float = 0.0
    n_submovements: int = 0
    intended: list = field(default_factory=lambda: [0.0, 0.0])
    estimate: list | None = None
    gains: tuple = ()

    def copy(self) -> IntermittentState:
        return IntermittentState(
            self.f_vol.copy(), None, None if self.drift is None else self.drift.copy(),
            None if self.buffer is None else list(self.buffer), self.k, self.dt,
            None if self.plan is None else list(self.plan), self.t_onset, list(self.offset),
            self.cocontraction, self.force, self.n_submovements, list(self.intended),
            None if self.estimate is None else list(self.estimate), self.gains)


def quintic(x0: float, v0: float, a0: float, x1: float, v1: float, a1: float, T: float) -> tuple[float, ...]:
    """Coefficients ``c0..c5`` of the minimum-jerk quintic ``x(tau) = sum c_i tau^i`` on ``[0, T]``
    with ``x, x', x''`` equal to ``(x0, v0, a0)`` at 0 and ``(x1, v1, a1)`` at ``T`` (Flash & Hogan
    1985: the jerk-minimising path between two states is this quintic)."""
    h = x1 - x0
    T2 = T * T
    T3 = T2 * T
    c3 = (20.0 * h - (8.0 * v1 + 12.0 * v0) * T - (3.0 * a0 - a1) * T2) / (2.0 * T3)
    c4 = (-30.0 * h + (14.0 * v1 + 16.0 * v0) * T + (3.0 * a0 - 2.0 * a1) * T2) / (2.0 * T3 * T)
    c5 = (12.0 * h - 6.0 * (v1 + v0) * T + (a1 - a0) * T2) / (2.0 * T3 * T2)
    return x0, v0, 0.5 * a0, c3, c4, c5


@dataclass(frozen=True)
class IntermittentParticipant(_ParticipantBase):
    """Intermittent-control participant with hand impedance (see the module docstring for the
    model, the equations and the parameter ranges). Planar (2 axes), SI units: m, N, s.

    Defaults are the centre of every range of :func:`make_participants` (the surrogate).
    """

    model: ClassVar[str] = "intermittent"
    _state_type: ClassVar[type] = IntermittentState

    participant_id: str
    # perception and prediction
    visual_delay: float = 0.16
    radial_gain: float = 1.0
    proprio_weight: float = 0.65
    drift_std: float = 0.025
    drift_time: float = 75.0
    # intermittent planning
    refractory: float = 0.36
    deadzone: float = 0.007
    submovement_time: float = 0.35
    estimate_time: float = 0.5
    # hand impedance and co-contraction
    stiffness: float = 500.0
    stiffness_ratio: float = 2.25
    stiffness_angle: float = math.pi / 2
    damping_ratio: float = 0.055
    cocontraction_max: float = 1.0
    cocontraction_error: float = 0.02
    cocontraction_force: float = 20.0
    cocontraction_time: float = 0.2
    yield_rate: float = 1.1
    # command, noise, activation
    max_force: float = 30.0
    activation_time: float = 0.06
    noise_base: float = 0.3
    noise_cv: float = 0.035
    compensation: float = 0.75
    # passive arm, spasticity, fatigue, mass
    passive_stiffness: float = 30.0
    passive_damping: float = 5.0
    rest_position: tuple[float, ...] = (0.0, 0.0)
    spasticity_gain: float = 1.0
    spasticity_threshold: float = 0.15
    fatigue_min: float = 0.75
    fatigue_time: float = 180.0
    arm_mass: float = 1.75
    feedback: Literal["angle", "full"] = "angle"
    # mid-run change (see with_change)
    change_kind: str | None = None
    change_time: float = math.inf
    change_magnitude: float = 0.0
    active: bool = True

    def __post_init__(self) -> None:
        checks = {
            "visual_delay": 0 <= self.visual_delay <= 1.0, "radial_gain": self.radial_gain > 0,
            "proprio_weight": 0 <= self.proprio_weight <= 1, "drift_std": self.drift_std >= 0,
            "drift_time": self.drift_time > 0, "refractory": 0 <= self.refractory <= 5.0,
            "deadzone": self.deadzone >= 0, "estimate_time": self.estimate_time > 0, "submovement_time": 0.02 <= self.submovement_time <= 5.0,
            "stiffness": self.stiffness >= 0, "stiffness_ratio": self.stiffness_ratio >= 1,
            "stiffness_angle": abs(self.stiffness_angle) <= 2 * math.pi, "damping_ratio": self.damping_ratio >= 0,
            "cocontraction_max": self.cocontraction_max >= 0, "cocontraction_error": self.cocontraction_error > 0,
            "cocontraction_force": self.cocontraction_force > 0, "cocontraction_time": self.cocontraction_time > 0,
            "yield_rate": self.yield_rate >= 0, "max_force": self.max_force > 0,
            "activation_time": self.activation_time > 0, "noise_base": self.noise_base >= 0,
            "noise_cv": 0 <= self.noise_cv <= 1, "compensation": 0 <= self.compensation <= 1,
            "passive_stiffness": self.passive_stiffness >= 0, "passive_damping": self.passive_damping >= 0,
            "spasticity_gain": self.spasticity_gain >= 0, "spasticity_threshold": self.spasticity_threshold >= 0,
            "fatigue_min": 0 < self.fatigue_min <= 1, "fatigue_time": self.fatigue_time > 0,
            "arm_mass": self.arm_mass >= 0,
        }
        self._validate(checks)
        if len(self.rest_position) != 2 or not all(math.isfinite(float(v)) for v in self.rest_position):
            raise ValueError(f"rest_position must be 2 finite numbers [m] (planar participant), got {self.rest_position!r}")
        if self.change_kind is not None:
            if self.change_kind not in _CHANGE_KINDS:
                raise ValueError(f"change_kind must be None or one of {_CHANGE_KINDS}, got {self.change_kind!r}")
            if not (self.change_time >= 0 and math.isfinite(self.change_time)):
                raise ValueError(f"change_time must be a finite time >= 0 s, got {self.change_time}")
            hi = 0.8 if self.change_kind == "fatigue_step" else 60.0
            if not (0 < self.change_magnitude <= hi):
                raise ValueError(f"change_magnitude of {self.change_kind!r} must be in (0, {hi}], got {self.change_magnitude}")
        # endpoint stiffness matrix K = R diag(k, k / kappa) R^T (per unit capacity and co-contraction)
        c, s = math.cos(self.stiffness_angle), math.sin(self.stiffness_angle)
        k1, k2 = self.stiffness, self.stiffness / self.stiffness_ratio
        object.__setattr__(self, "_K", (k1 * c * c + k2 * s * s, (k1 - k2) * c * s, k1 * s * s + k2 * c * c))
        object.__setattr__(self, "_rest", np.asarray(self.rest_position, dtype=np.float64))

    @property
    def stiffness_matrix(self) -> np.ndarray:
        """Baseline endpoint stiffness ``K [2, 2]`` [N/m] (no co-contraction, full capacity)."""
        kxx, kxy, kyy = self._K  # type: ignore[attr-defined]
        return np.array([[kxx, kxy], [kxy, kyy]])

    def as_dict(self) -> dict:
        """All parameters as a plain dict (JSON-serialisable; ``model`` added, ``change_time`` inf -> None)."""
        d = super().as_dict()
        d["model"] = self.model
        if not math.isfinite(d["change_time"]):
            d["change_time"] = None
        return d

    def fatigue(self, t: float) -> float:
        """Volitional capacity ``a(t)`` (gradual fatigue times a ``"fatigue_step"`` change)."""
        a = super().fatigue(t)
        if self.change_kind == "fatigue_step" and t >= self.change_time:
            a *= 1.0 - self.change_magnitude
        return a

    def spasticity(self, t: float) -> tuple[float, float]:
        """``(k_s [N s/m], v_th [m/s])`` at time ``t`` (a ``"spasticity_onset"`` change included)."""
        if self.change_kind == "spasticity_onset" and t >= self.change_time:
            return self.spasticity_gain + self.change_magnitude, min(self.spasticity_threshold, _SPASTIC_ONSET_THRESHOLD)
        return self.spasticity_gain, self.spasticity_threshold

    def perceived_position(self, q: np.ndarray, q_ref: np.ndarray, drift: np.ndarray | None = None) -> np.ndarray:
        """``p_hat [2]``: angle seen, radius from biased drifting proprioception fused with the
        target's radius (module docstring, step 1); ``feedback="full"``: ``q + drift``."""
        d = (0.0, 0.0) if drift is None else tuple(float(v) for v in np.ravel(drift))
        x, y = self._percept(float(q[0]), float(q[1]), float(q_ref[0]), float(q_ref[1]), d[0], d[-1])
        return np.array([x, y])

    def _percept(self, qx: float, qy: float, rx: float, ry: float, b0: float, b1: float) -> tuple[float, float]:
        if self.feedback == "full":
            return qx + b0, qy + b1
        r = math.hypot(qx, qy)
        if r < 1e-9:  # the pointer angle is undefined at the origin: assume "I am where I started"
            return qx, qy
        r_hat = self.proprio_weight * (self.radial_gain * r + b0) + (1.0 - self.proprio_weight) * math.hypot(rx, ry)
        return r_hat / r * qx, r_hat / r * qy

    def _reset_state(self, st: IntermittentState, qx: float, qy: float, rx: float, ry: float, rvx: float,
                     rvy: float, t: float, dt: float) -> None:
        n = round(self.visual_delay / dt)
        st.buffer = [(qx, qy, rx, ry, rvx, rvy, qx, qy)] * (n + 1)
        st.k, st.dt = 0, dt
        a = dt / self.drift_time
        st.gains = (1.0 - math.exp(-dt / self.estimate_time), 1.0 - math.exp(-dt / self.cocontraction_time),
                    1.0 - math.exp(-dt / self.activation_time), a, self.drift_std * math.sqrt(2.0 * a))
        T = self.submovement_time  # an already finished "plan" that holds the start position
        st.plan = [t - T, T, qx, 0.0, 0.0, 0.0, 0.0, 0.0, qy, 0.0, 0.0, 0.0, 0.0, 0.0, qx, qy, 0.0, 0.0]
        st.offset = [0.0, 0.0]
        st.intended = [qx, qy]
        st.estimate = None

    def interaction(self, q: np.ndarray, qd: np.ndarray, q_ref: np.ndarray, qd_ref: np.ndarray, t: float,
                    dt: float, state: IntermittentState, rng: np.random.Generator) -> np.ndarray:
        """Advance the participant by ``dt`` and return ``f_i [2]`` (minus the applied force, eq. (1)).

        ``q, qd``: handle position/velocity ``[2]`` (m, m/s); ``q_ref, qd_ref``: target ``[2]``;
        ``t``: time since the start of the run [s]; ``state`` (from :meth:`initial_state`) is
        updated in place; ``rng`` supplies drift and motor noise.
        """
        if not self.active:
            return np.zeros(2)
        st = state
        qx, qy, vx, vy = float(q[0]), float(q[1]), float(qd[0]), float(qd[1])
        rx, ry, rvx, rvy = float(q_ref[0]), float(q_ref[1]), float(qd_ref[0]), float(qd_ref[1])
        if not math.isfinite(qx + qy + vx + vy + rx + ry + rvx + rvy + t):
            raise ValueError("q, qd, q_ref, qd_ref [2] and t must be finite (got NaN or inf); the state is unchanged")
        if st.buffer is None or st.dt != dt:
            if not (dt > 0 and math.isfinite(dt)):
                raise ValueError(f"dt must be a positive finite step [s], got {dt}")
            self._reset_state(st, qx, qy, rx, ry, rvx, rvy, t, dt)
        # --- intended trajectory x_h(t): current submovement (or its continuation) + yield offset
        P = st.plan
        tau = t - P[0]
        T = P[1]
        if tau < T:
            t2 = tau * tau
            t3 = t2 * tau
            t4 = t3 * tau
            xhx = P[2] + P[3] * tau + P[4] * t2 + P[5] * t3 + P[6] * t4 + P[7] * t4 * tau
            xhy = P[8] + P[9] * tau + P[10] * t2 + P[11] * t3 + P[12] * t4 + P[13] * t4 * tau
            vhx = P[3] + 2 * P[4] * tau + 3 * P[5] * t2 + 4 * P[6] * t3 + 5 * P[7] * t4
            vhy = P[9] + 2 * P[10] * tau + 3 * P[11] * t2 + 4 * P[12] * t3 + 5 * P[13] * t4
            ahx = 2 * P[4] + 6 * P[5] * tau + 12 * P[6] * t2 + 20 * P[7] * t3
            ahy = 2 * P[10] + 6 * P[11] * tau + 12 * P[12] * t2 + 20 * P[13] * t3
            t_end = P[0] + T
            ex, ey = P[14], P[15]  # plan position at its end
        else:
            vhx, vhy, ahx, ahy = P[16], P[17], 0.0, 0.0
            xhx, xhy = P[14] + vhx * (tau - T), P[15] + vhy * (tau - T)
            t_end, ex, ey = t, xhx, xhy
        ox, oy = st.offset
        xhx += ox
        xhy += oy
        ex += ox
        ey += oy
        # --- delayed percept (visual delay), drift, efference-copy and target prediction
        buf = st.buffer
        nb = len(buf)
        buf[st.k % nb] = (qx, qy, rx, ry, rvx, rvy, xhx, xhy)
        st.k += 1
        oqx, oqy, orx, ory, orvx, orvy, oxx, oxy = buf[st.k % nb]
        tau_v = (nb - 1) * dt
        drift = st.drift
        nd = 0 if (drift is None or self.drift_std <= 0) else drift.shape[0]
        z = rng.standard_normal(nd + 2).tolist()
        ke, kc, al, a, sq = st.gains  # per-dt filter gains (set at the first call)
        b0 = b1 = 0.0
        if nd:  # Ornstein-Uhlenbeck proprioceptive drift
            b0 = b1 = float(drift[0]) * (1.0 - a) + sq * z[2]
            drift[0] = b0
            if nd == 2:
                b1 = float(drift[1]) * (1.0 - a) + sq * z[3]
                drift[1] = b1
        px, py = self._percept(oqx, oqy, orx, ory, b0, b1)
        # perceived hand = plan + filtered (percept - plan) offset, both tau_v old (state estimate
        # from the efference copy and the delayed percept)
        of = st.estimate
        if of is None:
            of = st.estimate = [px - oxx, py - oxy]
        else:
            of[0] += ke * (px - oxx - of[0])
            of[1] += ke * (py - oxy - of[1])
        # target predicted from the delayed sample: position, velocity, acceleration (finite difference)
        if nb > 2:
            pvx, pvy = buf[(st.k + 2) % nb][4:6]
            oax, oay = (pvx - orvx) / (2 * dt), (pvy - orvy) / (2 * dt)
        else:
            oax = oay = 0.0
        # error that the current plan leaves at its end t_end (horizon h from the percept's time)
        h = t_end - t + tau_v
        eex = orx + h * orvx + 0.5 * h * h * oax - (ex + of[0])
        eey = ory + h * orvy + 0.5 * h * h * oay - (ey + of[1])
        if t - st.t_onset >= self.refractory - 1e-12 and eex * eex + eey * eey > self.deadzone * self.deadzone:
            Tn = self.submovement_time
            h = Tn + tau_v
            x1x, x1y = orx + h * orvx + 0.5 * h * h * oax - of[0], ory + h * orvy + 0.5 * h * h * oay - of[1]
            v1x, v1y = orvx + h * oax, orvy + h * oay
            st.plan = [t, Tn, *quintic(xhx, vhx, ahx, x1x, v1x, 0.0, Tn), *quintic(xhy, vhy, ahy, x1y, v1y, 0.0, Tn),
                       x1x, x1y, v1x, v1y]
            st.offset = [0.0, 0.0]
            st.t_onset = t
            st.n_submovements += 1
            ox = oy = 0.0
        enx, eny = orx - px, ory - py  # perceived error (delayed), drives co-contraction
        # --- co-contraction, capacity, impedance force (acting at once)
        cs = math.hypot(enx, eny) / self.cocontraction_error + st.force / self.cocontraction_force
        c = st.cocontraction
        c += kc * (self.cocontraction_max * cs / (1.0 + cs) - c)
        st.cocontraction = c
        cap = self.fatigue(t)
        g = cap * (1.0 + c)
        kxx, kxy, kyy = self._K  # type: ignore[attr-defined]
        dx, dy = xhx - qx, xhy - qy
        dvx, dvy = self.damping_ratio * (vhx - vx), self.damping_ratio * (vhy - vy)
        fx = g * (kxx * (dx + dvx) + kxy * (dy + dvy))
        fy = g * (kxy * (dx + dvx) + kyy * (dy + dvy))
        # --- feedforward (internal model of the own arm) + signal-dependent noise -> activation
        m = self.compensation
        rest = self.rest_position
        ufx = cap * m * (self.arm_mass * ahx + self.passive_stiffness * (xhx - rest[0]))
        ufy = cap * m * (self.arm_mass * ahy + self.passive_stiffness * (xhy - rest[1]))
        sd = self.noise_base + self.noise_cv * st.force
        fv = st.f_vol
        fv[0] += al * (ufx + sd * z[0] - fv[0])
        fv[1] += al * (ufy + sd * z[1] - fv[1])
        fx += fv[0]
        fy += fv[1]
        n = math.hypot(fx, fy)
        fmax = cap * self.max_force
        if n > fmax:
            fx, fy, n = fx * fmax / n, fy * fmax / n, fmax
        st.force = n
        # --- yield or resist: the plan relaxes toward the hand along the unseen (radial) direction
        if self.feedback == "angle" and self.yield_rate > 0:
            r = math.hypot(qx, qy)
            if r > 1e-9:
                erx, ery = qx / r, qy / r
                d = dx * erx + dy * ery
                ly = min(self.yield_rate * dt, 1.0) * d
                st.offset = [ox - ly * erx, oy - ly * ery]
        st.intended = [xhx, xhy]
        # f_i = -(F_vol + F_pas + F_spa)
        ks, vth = self.spasticity(t)
        sx = vx - min(max(vx, -vth), vth)
        sy = vy - min(max(vy, -vth), vth)
        return np.array([self.passive_stiffness * (qx - rest[0]) + self.passive_damping * vx + ks * sx - fx,
                         self.passive_stiffness * (qy - rest[1]) + self.passive_damping * vy + ks * sy - fy])


def with_change(p: IntermittentParticipant, kind: Literal["fatigue_step", "spasticity_onset"], time: float,
                magnitude: float) -> IntermittentParticipant:
    """A new frozen participant equal to ``p`` except for a change at ``time`` [s] within each run.

    ``kind="fatigue_step"``: volitional capacity (impedance, feedforward, force limit) multiplied by
    ``1 - magnitude`` from ``time`` on, ``magnitude`` in (0, 0.8] (typical 0.2-0.5);
    ``kind="spasticity_onset"``: ``magnitude`` N s/m added to the spasticity gain and the catch
    velocity lowered to ``min(v_th, 0.05 m/s)`` from ``time`` on, ``magnitude`` in (0, 60]
    (typical 10-40). Ranges and sources: module docstring. The participant id gets a suffix.
    """
    if getattr(p, "model", None) != "intermittent":
        raise ValueError(f"p must be an IntermittentParticipant (model='intermittent'), got {type(p).__name__}")
    if p.change_kind is not None:
        raise ValueError(f"p already has a change ({p.change_kind!r} at {p.change_time} s)")
    return replace(p, participant_id=f"{p.participant_id}+{kind}", change_kind=kind, change_time=float(time),
                   change_magnitude=float(magnitude))


def _u(g: torch.Generator, lo: float, hi: float) -> float:
    return float(lo + (hi - lo) * torch.rand((), generator=g, dtype=torch.float64))


def _n(g: torch.Generator, mean: float, std: float, lo: float, hi: float) -> float:
    return float(min(max(mean + std * torch.randn((), generator=g, dtype=torch.float64).item(), lo), hi))


def make_participants(n: int, seed: int = 0, population: Literal["healthy", "impaired"] = "healthy",
                      dof: int = 2, feedback: Literal["angle", "full"] = "angle",
                      model: Literal["intermittent", "legacy"] = "intermittent"
                      ) -> list[IntermittentParticipant] | list[Participant]:
    """``n`` diverse, seeded participants (ids ``"P01"``, ``"P02"``, ...), see the module docstring.

    Args:
        n: number of participants (>= 1).
        seed: seed of the explicit ``torch.Generator``.
        population: ``"healthy"`` (paper 1's user study) or ``"impaired"`` (marked spasticity).
        dof: number of axes/joints (2 for the manipulandum; the intermittent model is planar, dof 2).
        feedback: ``"angle"`` (paper 1 task) or ``"full"``.
        model: ``"intermittent"`` (default, :class:`IntermittentParticipant`) or ``"legacy"``
            (:class:`Participant`; draws identical to the previous versions of this module).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if population not in ("healthy", "impaired"):
        raise ValueError(f"population must be 'healthy' or 'impaired', got {population!r}")
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if model == "legacy":
        return _make_legacy(n, seed, population, dof, feedback)
    if dof != 2:
        raise ValueError(f"dof must be 2 for model='intermittent' (planar endpoint model), got {dof}; "
                         "use model='legacy' or make_joint_participants for joint-space participants")
    g = torch.Generator().manual_seed(int(seed))
    out = []
    for i in range(n):
        if population == "healthy":
            ks, vth = _u(g, 0.0, 2.0), _u(g, 0.10, 0.20)
        else:
            ks, vth = _u(g, 10.0, 40.0), _u(g, 0.03, 0.08)
        out.append(IntermittentParticipant(participant_id=f"P{i + 1:02d}", visual_delay=_u(g, 0.12, 0.20),
                                           radial_gain=_n(g, 1.0, 0.15, 0.6, 1.4), proprio_weight=_u(g, 0.3, 1.0),
                                           drift_std=_u(g, 0.01, 0.04), drift_time=_u(g, 30.0, 120.0),
                                           refractory=_u(g, 0.17, 0.55), deadzone=_u(g, 0.005, 0.009),
                                           submovement_time=_u(g, 0.25, 0.45), estimate_time=_u(g, 0.3, 0.7),
                                           stiffness=_u(g, 300.0, 700.0), stiffness_ratio=_u(g, 1.5, 3.0),
                                           stiffness_angle=math.radians(_u(g, 60.0, 120.0)),
                                           damping_ratio=_u(g, 0.03, 0.08), cocontraction_max=_u(g, 0.5, 1.5),
                                           cocontraction_error=_u(g, 0.01, 0.03), cocontraction_force=_u(g, 10.0, 30.0),
                                           cocontraction_time=_u(g, 0.10, 0.30), yield_rate=_u(g, 0.2, 2.0),
                                           max_force=_u(g, 20.0, 40.0), activation_time=_u(g, 0.04, 0.08),
                                           noise_base=_u(g, 0.1, 0.5), noise_cv=_u(g, 0.02, 0.05),
                                           compensation=_u(g, 0.5, 1.0), passive_stiffness=_u(g, 10.0, 50.0),
                                           passive_damping=_u(g, 2.0, 8.0),
                                           rest_position=(_n(g, 0.0, 0.02, -0.06, 0.06), _n(g, 0.0, 0.02, -0.06, 0.06)),
                                           spasticity_gain=ks, spasticity_threshold=vth, fatigue_min=_u(g, 0.6, 0.9),
                                           fatigue_time=_u(g, 60.0, 300.0), arm_mass=_u(g, 1.0, 2.5),
                                           feedback=feedback))
    return out


def _make_legacy(n: int, seed: int, population: str, dof: int, feedback: str) -> list[Participant]:
    """The previous factory, draw for draw (``model="legacy"``)."""
    g = torch.Generator().manual_seed(int(seed))
    out = []
    for i in range(n):
        kv = _u(g, 40.0, 160.0)
        if population == "healthy":
            ks, vth = _u(g, 0.0, 2.0), _u(g, 0.10, 0.20)
        else:
            ks, vth = _u(g, 10.0, 40.0), _u(g, 0.03, 0.08)
        out.append(Participant(participant_id=f"P{i + 1:02d}", vol_stiffness=kv, vol_damping=_u(g, 0.15, 0.30) * kv,
                               radial_gain=_n(g, 1.0, 0.15, 0.6, 1.4), proprio_weight=_u(g, 0.3, 1.0),
                               passive_stiffness=_u(g, 10.0, 50.0), passive_damping=_u(g, 2.0, 8.0),
                               rest_position=tuple(_n(g, 0.0, 0.02, -0.06, 0.06) for _ in range(dof)),
                               spasticity_gain=ks, spasticity_threshold=vth, fatigue_min=_u(g, 0.6, 0.9),
                               fatigue_time=_u(g, 60.0, 300.0), max_force=_u(g, 20.0, 40.0),
                               activation_time=_u(g, 0.04, 0.08), noise_std=_u(g, 0.2, 1.0), delay=_u(g, 0.04, 0.10),
                               drift_std=_u(g, 0.01, 0.04), drift_time=_u(g, 30.0, 120.0), arm_mass=_u(g, 1.0, 2.5),
                               compensation=_u(g, 0.5, 1.0), feedback=feedback))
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

    These participants use the LEGACY model (:class:`Participant`, ``feedback="full"``): the
    intermittent model's endpoint impedance and angle-only perception are planar-endpoint
    concepts of the manipulandum task and have no joint-space calibration here.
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


def surrogate_participant(dof: int = 2, feedback: Literal["angle", "full"] = "angle",
                          model: Literal["intermittent", "legacy"] = "intermittent"
                          ) -> IntermittentParticipant | Participant:
    """The "surrogate" individual of paper 1 Sec. V-C: every parameter at the centre of its range
    (``model="intermittent"``, default, planar: ``dof`` must be 2; ``"legacy"``: :class:`Participant`)."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if model == "legacy":
        return Participant(participant_id="surrogate", rest_position=(0.0,) * dof, feedback=feedback)
    if dof != 2:
        raise ValueError(f"dof must be 2 for model='intermittent', got {dof}; use model='legacy'")
    return IntermittentParticipant(participant_id="surrogate", feedback=feedback)


def no_participant(dof: int = 2) -> Participant:
    """A participant who applies no force at all (``f_i = 0``): the robot alone."""
    return Participant(participant_id="none", rest_position=(0.0,) * dof, feedback="full", active=False)


def _main() -> None:  # pragma: no cover - printing helper
    """``python -m rehyb_envs.patients [N] [SEED] [MODEL]``: print every participant's parameters."""
    import sys

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 9
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    model = sys.argv[3] if len(sys.argv) > 3 else "intermittent"
    for p in [surrogate_participant(model=model), *make_participants(n, seed=seed, model=model)]:
        print(f"--- {p.participant_id}")
        print(p.describe())


if __name__ == "__main__":  # pragma: no cover
    _main()
