"""``rehyb/TwoLinkArm-v0``: the planar two-link arm of paper 4 Sec. VI-A.

Unit link lengths and unit masses at the link tips (balls of radius 0.05 m, ``I = 1e-3 kg m^2``),
gravity ``g = 10 m/s^2`` along +x so that ``q = 0`` is the stable equilibrium (see
``assets/two_link_arm.xml``); the closed-form oracle is
``rehyb_torch.dynamics.PlanarTwoLink(TWO_LINK_PARAMS)``. The task is ``q_d(t) = a_d sin(t) 1`` with
``a_d = pi/2`` starting from rest at the equilibrium (paper 4 Sec. VI-B), two periods by default.
Simulation at 1 kHz; the controller runs at ``control_rate`` (1 kHz default). No participant by
default; pass a joint-space :class:`~rehyb_envs.patients.Participant` (``feedback="full"``) to add
one. Torque limit +-100 N m per joint; no safety limits (the arm may rotate freely).
Spaces, reward and ``info`` are documented in :mod:`rehyb_envs.base`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rehyb_envs.base import RehybMujocoEnv, resolve_participant
from rehyb_envs.patients import Participant, no_participant
from rehyb_envs.references import Reference, SineReference
from rehyb_torch.dynamics import PlanarTwoLinkParams

__all__ = ["TwoLinkArmEnv", "TWO_LINK_PARAMS", "TORQUE_LIMIT"]

TWO_LINK_PARAMS = PlanarTwoLinkParams(m1=1.0, m2=1.0, l1=1.0, l2=1.0, lc1=1.0, lc2=1.0, I1=1e-3, I2=1e-3,
                                      g=10.0, gravity="x")
"""Closed-form parameters of exactly the simulated arm (for ``PlanarTwoLink``)."""
TORQUE_LIMIT = 100.0
"""Joint torque limit [N m]."""


class TwoLinkArmEnv(RehybMujocoEnv):
    """Two-link arm tracking ``a_d sin(omega t) 1``.

    Action space:
        ``Box(-100, 100, (2,), float32)``: joint torques [N m] (``TORQUE_LIMIT``); finite actions
        outside the box are clipped, NaN/inf or a wrong shape raise ``ValueError``.

    Observation space:
        ``Box(-inf, inf, (11,))``: ``[q (2), qd (2), q_ref (2), qd_ref (2), qdd_ref (2), t]`` (rad,
        rad/s, rad/s^2, s).

    Rewards:
        ``r = reward_alive + reward_tracking + reward_effort + reward_failure`` (all four in ``info``;
        equations in :mod:`rehyb_envs.base`; the failure term only when the state turns non-finite,
        the arm has no safety limits): a failed run scores below every completed one.

    Episode end:
        ``terminated`` only when the state turns non-finite (no joint limits); ``truncated`` after
        ``duration`` seconds (4 pi s: 12,566 steps at 1 kHz).

    Transition info:
        ``q_prev``, ``qd_prev``, ``u`` (torque, after clipping), ``qdd`` ``[2]`` of the finished step, as
        in :mod:`rehyb_envs.base` (paper 1 eq. (12) label ``u - u_hat(q_prev, qd_prev, qdd)``).

    Arguments:
        participant: ``None`` (no human) or a 2-DoF joint-space participant, or the JSON forms
            ``"none"``, ``{"seed": s, "index": i}`` (joint-space participants).
        control_rate: controller rate [Hz], dividing 1000 Hz.
        amplitude: ``a_d`` [rad]; omega: [rad/s]; duration: run length [s].
        reference: overrides the sine reference (a Python object, not JSON-serialisable).
        error_scale: tracking-error normaliser of the reward [rad].
        effort_weight, failure_penalty, tracking_cap: reward terms (:mod:`rehyb_envs.base`).
        init_noise: std of the initial angles [rad].
        obs_dtype: ``"float64"`` (default) or ``"float32"``; render_mode: ``None`` or ``"rgb_array"``.
    """

    def __init__(self, participant: Participant | None = None, control_rate: float = 1000.0,
                 amplitude: float = math.pi / 2, omega: float = 1.0, duration: float = 4 * math.pi,
                 reference: Reference | None = None, error_scale: float = 0.1, effort_weight: float = 0.01,
                 failure_penalty: float = 100.0, tracking_cap: float = 10.0, init_noise: float = 0.0,
                 obs_dtype: Any = np.float64, render_mode: str | None = None) -> None:
        kwargs = dict(participant=participant, control_rate=control_rate, amplitude=amplitude, omega=omega,
                      duration=duration, reference=reference, error_scale=error_scale, effort_weight=effort_weight,
                      failure_penalty=failure_penalty, tracking_cap=tracking_cap, init_noise=init_noise,
                      obs_dtype=obs_dtype, render_mode=render_mode)
        ref = reference if reference is not None else SineReference(2, amplitude, omega, duration)
        part = resolve_participant(participant, 2, None) if participant != "surrogate" else \
            resolve_participant(participant, 2, no_participant(2))
        super().__init__("two_link_arm.xml", ref, part, control_rate, u_max=TORQUE_LIMIT, safety_limits=None,
                         error_scale=error_scale, effort_weight=effort_weight, failure_penalty=failure_penalty,
                         init_noise=init_noise, obs_dtype=obs_dtype, render_mode=render_mode, init_kwargs=kwargs,
                         tracking_cap=tracking_cap)
        self.params = TWO_LINK_PARAMS

    @staticmethod
    def _points(q: np.ndarray) -> np.ndarray:
        x1, y1 = math.cos(q[0]), math.sin(q[0])
        return np.array([[0.0, 0.0], [x1, y1], [x1 + math.cos(q[0] + q[1]), y1 + math.sin(q[0] + q[1])]])

    def _draw(self, ax: Any) -> None:
        # gravity along +x is drawn pointing down the page: plot (y, -x)
        ref = self._points(self._ref[0])
        cur = self._points(self.data.qpos)
        ax.plot(ref[:, 1], -ref[:, 0], "--o", color="tab:green", lw=1.5, ms=5, label="reference")
        ax.plot(cur[:, 1], -cur[:, 0], "-o", color="tab:blue", lw=3, ms=8, label="arm")
        ax.set_xlim(-2.2, 2.2)
        ax.set_ylim(-2.2, 2.2)
        ax.set_aspect("equal")
        ax.legend(loc="upper right", fontsize=7)
        ax.set_xlabel("y [m]")
        ax.set_ylabel("-x [m] (gravity down)")
