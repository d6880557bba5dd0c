"""``rehyb/ExoArm4-v0``: the 4-DoF upper-limb human-exoskeleton arm of paper 3 Sec. V.

Shoulder flexion, abduction and rotation plus elbow flexion as one rigid chain (human segments
from Dempster/Winter anthropometry for 70 kg / 1.75 m plus documented exoskeleton link masses; see
``assets/exo_arm.xml``). The hand tracks an ellipse with period 6 s (paper 3 Sec. V), mapped to
joint space by inverse kinematics (:func:`rehyb_envs.references.ellipse_joint_reference`): by
default semi-axes 0.10 m (lateral) and 0.06 m (vertical) in the frontal plane through the hand
position of the posture ``Q_START``. Simulation and control at 1 kHz (paper 3). Torque limits
60/60/30/30 N m; a joint beyond ``SAFETY_LIMITS`` ends the run as a failure. No participant by
default (the human's passive segment dynamics are in the model); pass a 4-DoF joint-space
:class:`~rehyb_envs.patients.Participant` (``feedback="full"``) for volitional/passive/spastic
torques. ``env.unwrapped.hand_position(q)`` gives the hand site position.
Spaces, reward and ``info`` are documented in :mod:`rehyb_envs.base`.
"""

from __future__ import annotations

import functools
import os
from typing import Any

import mujoco
import numpy as np

from rehyb_envs.base import ASSETS, RehybMujocoEnv, resolve_participant
from rehyb_envs.patients import Participant, no_participant
from rehyb_envs.references import FourierReference, Reference, ellipse_joint_reference

__all__ = ["ExoArm4Env", "Q_START", "TORQUE_LIMITS", "SAFETY_LIMITS", "ellipse_reference", "exo_arm_task"]

Q_START = (0.6, 0.25, 0.0, 1.3)
"""Posture [rad] at phase 0 of the ellipse (shoulder flexed forward, elbow flexed)."""
TORQUE_LIMITS = (60.0, 60.0, 30.0, 30.0)
"""Joint torque limits [N m]."""
SAFETY_LIMITS = (2.5, 2.5, 2.5, 2.8)
"""|q_i| at which the run ends as a failure [rad]."""


@functools.lru_cache(maxsize=8)
def ellipse_reference(semi_lateral: float = 0.10, semi_vertical: float = 0.06, period: float = 6.0,
                      repetitions: int = 10, ramp_time: float = 2.0) -> FourierReference:
    """Joint-space reference of the hand ellipse starting at ``Q_START`` (cached)."""
    path = os.path.join(ASSETS, "exo_arm.xml")
    m = mujoco.MjModel.from_xml_path(path)
    d = mujoco.MjData(m)
    d.qpos[:] = Q_START
    mujoco.mj_kinematics(m, d)
    hand = d.site("hand").xpos.copy()
    u = np.array([0.0, semi_lateral, 0.0])
    v = np.array([0.0, 0.0, semi_vertical])
    return ellipse_joint_reference(path, "hand", hand - u, u, v, Q_START, period=period, repetitions=repetitions,
                                   ramp_time=ramp_time)


def exo_arm_task(horizon: float, period: float = 6.0) -> tuple[str, FourierReference]:
    """The exoskeleton MJCF path and a hand-ellipse reference (period ``period`` s, paper 3 Sec. V)
    with enough repetitions to cover ``horizon`` seconds, for experiments that step MuJoCo directly."""
    repetitions = int(np.ceil(horizon / period)) + 1
    return os.path.join(ASSETS, "exo_arm.xml"), ellipse_reference(period=period, repetitions=repetitions)


class ExoArm4Env(RehybMujocoEnv):
    """Human-exoskeleton arm tracking the hand ellipse.

    Action space:
        ``Box(-tau_max, tau_max, (4,), float32)`` with ``tau_max = (60, 60, 30, 30)`` N m
        (``TORQUE_LIMITS``): torques of the three shoulder joints and the elbow; finite actions
        outside the box are clipped, NaN/inf or a wrong shape raise ``ValueError``.

    Observation space:
        ``Box(-inf, inf, (21,))``: ``[q (4), qd (4), q_ref (4), qd_ref (4), qdd_ref (4), t]`` (rad,
        rad/s, rad/s^2, s).

    Rewards:
        ``r = reward_alive + reward_tracking + reward_effort + reward_failure`` (all four in ``info``;
        equations in :mod:`rehyb_envs.base`): every failed run scores below every completed one.

    Episode end:
        ``terminated`` when a joint leaves ``SAFETY_LIMITS`` (2.5, 2.5, 2.5, 2.8 rad; ``info["failure"]``)
        or the state turns non-finite; ``truncated`` after the reference (2 s ramp + ``repetitions``
        ellipse periods of 6 s: 61,000 steps at 1 kHz).

    Transition info:
        ``q_prev``, ``qd_prev``, ``u`` (torque, after clipping), ``qdd`` ``[4]`` of the finished step, as
        in :mod:`rehyb_envs.base` (paper 1 eq. (12) label ``u - u_hat(q_prev, qd_prev, qdd)``).

    Arguments:
        participant: ``None`` or a 4-DoF joint-space participant, or the JSON forms ``"none"``,
            ``{"seed": s, "index": i}`` (joint-space participants).
        control_rate: controller rate [Hz] dividing 1000 Hz.
        repetitions: number of ellipse periods per run (10 x 6 s by default).
        reference: overrides the ellipse reference (a Python object, not JSON-serialisable).
        error_scale: tracking-error normaliser of the reward [rad].
        effort_weight, failure_penalty, tracking_cap: reward terms (:mod:`rehyb_envs.base`).
        init_noise: std of the initial angles [rad].
        obs_dtype: ``"float64"`` (default) or ``"float32"``; render_mode: ``None`` or ``"rgb_array"``.
    """

    def __init__(self, participant: Participant | None = None, control_rate: float = 1000.0, repetitions: int = 10,
                 reference: Reference | None = None, error_scale: float = 0.05, effort_weight: float = 0.01,
                 failure_penalty: float = 100.0, tracking_cap: float = 10.0, init_noise: float = 0.0,
                 obs_dtype: Any = np.float64, render_mode: str | None = None) -> None:
        kwargs = dict(participant=participant, control_rate=control_rate, repetitions=repetitions,
                      reference=reference, error_scale=error_scale, effort_weight=effort_weight,
                      failure_penalty=failure_penalty, tracking_cap=tracking_cap, init_noise=init_noise,
                      obs_dtype=obs_dtype, render_mode=render_mode)
        if reference is None and not (isinstance(repetitions, (int, np.integer)) and repetitions >= 1):
            raise ValueError(f"repetitions must be an integer >= 1, got {repetitions!r}")
        ref = reference if reference is not None else ellipse_reference(repetitions=int(repetitions))
        part = resolve_participant(participant, 4, None) if participant != "surrogate" else \
            resolve_participant(participant, 4, no_participant(4))
        super().__init__("exo_arm.xml", ref, part, control_rate, u_max=np.array(TORQUE_LIMITS),
                         safety_limits=np.array(SAFETY_LIMITS), error_scale=error_scale, effort_weight=effort_weight,
                         failure_penalty=failure_penalty, init_noise=init_noise, obs_dtype=obs_dtype,
                         render_mode=render_mode, init_kwargs=kwargs, tracking_cap=tracking_cap)
        self._kin = mujoco.MjData(self.model)

    def hand_position(self, q: np.ndarray) -> np.ndarray:
        """Hand site position ``[3]`` [m] for joint angles ``q [4]``."""
        self._kin.qpos[:] = q
        mujoco.mj_kinematics(self.model, self._kin)
        return self._kin.site("hand").xpos.copy()

    def _chain_points(self, q: np.ndarray) -> np.ndarray:
        self._kin.qpos[:] = q
        mujoco.mj_kinematics(self.model, self._kin)
        return np.stack([self._kin.body("upper_arm").xpos, self._kin.body("forearm").xpos, self._kin.site("hand").xpos])

    def _draw(self, ax: Any) -> None:
        # frontal view: y (lateral) horizontal, z vertical
        ts = np.linspace(0.0, 6.0, 120) + getattr(self.reference, "ramp_time", 0.0)
        ell = np.array([self.hand_position(self.reference(float(t))[0]) for t in ts])
        ax.plot(ell[:, 1], ell[:, 2], ":", color="tab:green", lw=1)
        ref = self._chain_points(self._ref[0])
        cur = self._chain_points(self.data.qpos)
        ax.plot(ref[:, 1], ref[:, 2], "--o", color="tab:green", ms=4)
        ax.plot(cur[:, 1], cur[:, 2], "-o", color="tab:blue", lw=3, ms=7)
        ax.set_xlim(-0.7, 0.7)
        ax.set_ylim(-0.7, 0.7)
        ax.set_aspect("equal")
        ax.set_xlabel("y (lateral) [m]")
        ax.set_ylabel("z (up) [m]")
