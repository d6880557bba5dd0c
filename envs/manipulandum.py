"""``rehyb/Manipulandum-v0``: the two-DoF planar manipulandum of paper 1 Sec. V-A.

Two orthogonal linear rails (slide joints ``x``, ``y``) moving a cart and handle; the device runs
at 4 kHz (MuJoCo timestep 0.25 ms) and the controller at ``control_rate`` (200 Hz default, the
GP update/prediction rate of paper 1). Moving masses ``H = diag(8, 2) kg`` (see
``assets/manipulandum.xml``), ``C = 0``, ``g = 0`` (horizontal plane). Reaching the +-0.20 m
workspace limit in either axis ends the run as a failure (the device's safety shutdown); the
actuator force limit is +-150 N per axis (the device's inherent output force limitation).

The task is the rounded rectangle of paper 1 Fig. 3, five laps (:func:`rehyb_envs.references.rounded_rectangle`);
the participant (default: :func:`rehyb_envs.patients.surrogate_participant`) sees only the angle
of their handle from the origin; their arm's endpoint mass rides on the handle (part of ``f_i``,
unknown to ``env.unwrapped.dynamics``, which models the device only). Spaces, reward and ``info`` are documented in :mod:`rehyb_envs.base`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rehyb_envs.base import RehybMujocoEnv, resolve_participant
from rehyb_envs.patients import Participant, surrogate_participant
from rehyb_envs.references import Reference, rounded_rectangle

__all__ = ["ManipulandumEnv", "WORKSPACE_LIMIT", "FORCE_LIMIT"]

WORKSPACE_LIMIT = 0.20
"""Safety limit of both rails [m] (paper 1 Sec. V-A)."""
FORCE_LIMIT = 150.0
"""Actuator force limit per axis [N] (assumption for the Thrustube stages' output limitation)."""


class ManipulandumEnv(RehybMujocoEnv):
    """Manipulandum + participant tracking the rounded rectangle.

    Action space:
        ``Box(-150, 150, (2,), float32)``: rail forces ``[F_x, F_y]`` [N] (``FORCE_LIMIT``); finite
        actions outside the box are clipped (``info["action_clipped"]``), NaN/inf or a wrong shape
        raise ``ValueError``.

    Observation space:
        ``Box(-inf, inf, (11,))``: ``[q (2), qd (2), q_ref (2), qd_ref (2), qdd_ref (2), t]`` (handle
        position [m], velocity [m/s], reference position, velocity, acceleration, time [s]).

    Rewards:
        ``r = reward_alive + reward_tracking + reward_effort + reward_failure`` (all four in ``info``;
        equations in :mod:`rehyb_envs.base`): every failed run scores below every completed one.

    Episode end:
        ``terminated`` when the handle leaves the +-0.20 m workspace (``WORKSPACE_LIMIT``, the device's
        safety shutdown, ``info["failure"]``) or the state turns non-finite; ``truncated`` after the
        reference (2 s ramp + ``repetitions`` laps of ``lap_time`` s: 10,200 steps at 200 Hz).

    Transition info:
        ``q_prev``, ``qd_prev``, ``u`` (rail force, after clipping), ``qdd`` ``[2]`` of the finished step, as
        in :mod:`rehyb_envs.base` (paper 1 eq. (12) label ``u - u_hat(q_prev, qd_prev, qdd)``).

    Arguments:
        participant: a :class:`~rehyb_envs.patients.Participant` (``None``: the surrogate participant;
            :func:`~rehyb_envs.patients.no_participant` for the device alone), or its JSON form
            ``"surrogate"``, ``"none"``, ``{"seed": s, "index": i}`` (see
            :func:`rehyb_envs.base.resolve_participant`).
        control_rate: controller rate [Hz]; must divide 4000 Hz (e.g. 200, 500, 1000, 4000).
        lap_time: seconds per lap of the default rounded rectangle (10 s).
        repetitions: laps of the default rounded rectangle (5; plus a 2 s ramp).
        reference: a 2-DoF :class:`~rehyb_envs.references.Reference` overriding the rounded
            rectangle (a Python object: not JSON-serialisable, use ``lap_time``/``repetitions``
            where the spec must round-trip).
        error_scale: tracking-error normaliser of the reward [m] (0.01 m).
        effort_weight: weight of the normalised control effort in the reward.
        failure_penalty: extra penalty of a safety stop (> 0; see the reward in :mod:`rehyb_envs.base`).
        tracking_cap: bound of the per-step tracking cost, in units of ``error_scale``.
        init_noise: std of the initial handle position around ``q_ref(0)`` [m].
        obs_dtype: ``"float64"`` (default) or ``"float32"`` (numpy types accepted).
        render_mode: ``None`` or ``"rgb_array"``.
    """

    def __init__(self, participant: Participant | str | dict | None = None, control_rate: float = 200.0,
                 lap_time: float = 10.0, repetitions: int = 5,
                 reference: Reference | None = None, error_scale: float = 0.01, effort_weight: float = 0.01,
                 failure_penalty: float = 100.0, tracking_cap: float = 10.0, init_noise: float = 0.0,
                 obs_dtype: Any = np.float64, render_mode: str | None = None) -> None:
        kwargs = dict(participant=participant, control_rate=control_rate, lap_time=lap_time, repetitions=repetitions,
                      reference=reference, error_scale=error_scale, effort_weight=effort_weight,
                      failure_penalty=failure_penalty, tracking_cap=tracking_cap, init_noise=init_noise,
                      obs_dtype=obs_dtype, render_mode=render_mode)
        if reference is None:
            if not (isinstance(repetitions, (int, np.integer)) and repetitions >= 1):
                raise ValueError(f"repetitions must be an integer >= 1, got {repetitions!r}")
            if not (np.isfinite(lap_time) and lap_time > 0):
                raise ValueError(f"lap_time must be a positive number of seconds, got {lap_time!r}")
            reference = rounded_rectangle(lap_time=float(lap_time), repetitions=int(repetitions))
        super().__init__(
            "manipulandum.xml", reference, resolve_participant(participant, 2, surrogate_participant()),
            control_rate, u_max=FORCE_LIMIT, safety_limits=WORKSPACE_LIMIT, error_scale=error_scale,
            effort_weight=effort_weight, failure_penalty=failure_penalty, init_noise=init_noise,
            obs_dtype=obs_dtype, render_mode=render_mode, init_kwargs=kwargs, tracking_cap=tracking_cap)
        self._apply_participant()

    def _apply_participant(self) -> None:
        arm = self.model.body("human_arm").id
        self.model.body_mass[arm] = self.participant.arm_mass if self.participant.active else 0.0

    def _draw(self, ax: Any) -> None:
        L = WORKSPACE_LIMIT
        ax.plot([-L, L, L, -L, -L], [-L, -L, L, L, -L], color="0.3", lw=1.5)
        ts = np.linspace(0.0, self.reference.period if hasattr(self.reference, "period") else self.reference.duration, 400)
        path = np.array([self.reference(float(t) + getattr(self.reference, "ramp_time", 0.0))[0] for t in ts])
        ax.plot(path[:, 0], path[:, 1], "--", color="0.6", lw=1)
        x, y = self.data.qpos
        ax.plot([x, x], [-L, L], color="0.75", lw=3)  # upper rail (moves with x)
        ax.plot(*self._ref[0], "o", color="tab:green", ms=10)
        ax.plot(x, y, "o", color="0.4", ms=9)
        ang = np.arctan2(y, x)
        ax.plot([0, 0.8 * L * np.cos(ang)], [0, 0.8 * L * np.sin(ang)], color="tab:red", lw=2)  # angle pointer
        ax.set_xlim(-1.1 * L, 1.1 * L)
        ax.set_ylim(-1.1 * L, 1.1 * L)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
