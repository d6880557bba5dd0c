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

from rehyb_envs.base import RehybMujocoEnv
from rehyb_envs.patients import Participant, surrogate_participant
from rehyb_envs.references import Reference, rounded_rectangle

__all__ = ["ManipulandumEnv", "WORKSPACE_LIMIT", "FORCE_LIMIT"]

WORKSPACE_LIMIT = 0.20
"""Safety limit of both rails [m] (paper 1 Sec. V-A)."""
FORCE_LIMIT = 150.0
"""Actuator force limit per axis [N] (assumption for the Thrustube stages' output limitation)."""


class ManipulandumEnv(RehybMujocoEnv):
    """Manipulandum + participant tracking the rounded rectangle.

    Args:
        participant: a :class:`~rehyb_envs.patients.Participant` (``None``: the surrogate participant;
            :func:`~rehyb_envs.patients.no_participant` for the device alone).
        control_rate: controller rate [Hz]; must divide 4000 Hz (e.g. 200, 500, 1000, 4000).
        reference: a 2-DoF :class:`~rehyb_envs.references.Reference` (default: rounded rectangle).
        error_scale: tracking-error normaliser of the reward [m] (0.01 m).
        effort_weight: weight of the normalised control effort in the reward.
        init_noise: std of the initial handle position around ``q_ref(0)`` [m].
        obs_dtype: ``np.float64`` (default) or ``np.float32``.
        render_mode: ``None`` or ``"rgb_array"``.
    """

    def __init__(self, participant: Participant | None = None, control_rate: float = 200.0,
                 reference: Reference | None = None, error_scale: float = 0.01, effort_weight: float = 0.01,
                 failure_penalty: float = 100.0, init_noise: float = 0.0, obs_dtype: Any = np.float64,
                 render_mode: str | None = None) -> None:
        kwargs = dict(participant=participant, control_rate=control_rate, reference=reference, error_scale=error_scale,
                      effort_weight=effort_weight, failure_penalty=failure_penalty, init_noise=init_noise,
                      obs_dtype=obs_dtype, render_mode=render_mode)
        super().__init__(
            "manipulandum.xml", reference if reference is not None else rounded_rectangle(),
            participant if participant is not None else surrogate_participant(),
            control_rate, u_max=FORCE_LIMIT, safety_limits=WORKSPACE_LIMIT, error_scale=error_scale,
            effort_weight=effort_weight, failure_penalty=failure_penalty, init_noise=init_noise,
            obs_dtype=obs_dtype, render_mode=render_mode, init_kwargs=kwargs)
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
