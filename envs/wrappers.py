"""Wrappers for RL on the rehyb environments, built on gymnasium's own wrappers.

* :func:`normalized_actions` -- actions in ``[-1, 1]^d`` mapped affinely to the env's physical box
  (gymnasium's :class:`~gymnasium.wrappers.RescaleAction`).
* :class:`ParticipantPool` -- a new seeded participant from a pool at every ``reset`` (random or
  cyclic order), so one env trains or evaluates across many people.
* :class:`ResidualAction` -- the policy's action ``a in [-1, 1]^d`` is added to a base controller:
  ``u = clip(base(obs) + scale * a, -u_max, u_max)`` in physical units (e.g. CTC + low-gain PD,
  :func:`ctc_pd_base`).
* :func:`tracking_observation` -- ``[q - q_ref, qd - qd_ref, q_ref, qd_ref, qdd_ref]`` (float32,
  time dropped so a policy trained on one-lap runs sees the same inputs in five-lap runs), via
  gymnasium's :class:`~gymnasium.wrappers.TransformObservation`.

Order when stacking (what :mod:`rehyb_envs.rl` does)::

    env = rehyb_envs.make("rehyb/Manipulandum-v0", repetitions=1)
    env = ParticipantPool(env, make_participants(32, seed=200), seed=1)   # physical obs and actions
    env = ResidualAction(env, ctc_pd_base(env, "low"), scale=20.0)       # or normalized_actions(env)
    env = tracking_observation(env)

:class:`ResidualAction` needs the physical observation, so it goes below observation transforms.
The env's own reward (:mod:`rehyb_envs.base`) is kept unchanged by every wrapper.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import RescaleAction, TransformObservation

__all__ = ["ParticipantPool", "ResidualAction", "ctc_pd_base", "normalized_actions", "tracking_features",
           "tracking_observation"]


def normalized_actions(env: gym.Env) -> gym.Env:
    """Actions in ``[-1, 1]^d`` (float32): ``u = low + (a + 1) (high - low) / 2`` (gymnasium's ``RescaleAction``).
    Values outside ``[-1, 1]`` map outside the box and the env clips them (``info["action_clipped"]``)."""
    if not isinstance(env.action_space, spaces.Box):
        raise ValueError(f"env.action_space must be a Box, got {env.action_space}")  # noqa: TRY004 (project convention: ValueError)
    return RescaleAction(env, np.float32(-1.0), np.float32(1.0))


class ParticipantPool(gym.Wrapper):
    """Draw a participant from ``participants`` at every ``reset`` and reset the env with them.

    Args:
        env: a rehyb MuJoCo env (``env.unwrapped.set_participant`` is used; FESElbow has none).
        participants: the pool (opaque :class:`~rehyb_envs.patients.Participant` objects, e.g.
            ``make_participants(32, seed=200)``), non-empty, each of the env's dof.
        seed: seed of the pool's own ``numpy`` generator (participant choice and per-run reset seeds).
        order: ``"random"`` (uniform with replacement) or ``"cycle"`` (0, 1, 2, ... in turn; for evaluation).

    ``reset(seed=s)`` reseeds the pool's generator (the choice sequence restarts); the inner env is
    reset with a seed drawn from the generator, so every run has its own noise. ``options`` are
    passed through. ``info["pool_index"]`` names the participant of the run.
    """

    def __init__(self, env: gym.Env, participants: Sequence[Any], seed: int = 0, order: str = "random") -> None:
        super().__init__(env)
        if not callable(getattr(env.unwrapped, "set_participant", None)):
            raise ValueError(f"env {type(env.unwrapped).__name__} has no set_participant(); ParticipantPool needs a "  # noqa: TRY004 (project convention: ValueError)
                             "rehyb MuJoCo env")
        self.participants = list(participants)
        if not self.participants:
            raise ValueError("participants must be a non-empty sequence of Participant objects")
        dof = int(env.unwrapped.dof)
        for i, p in enumerate(self.participants):
            if getattr(p, "dof", None) != dof:
                raise ValueError(f"participants[{i}] must have dof {dof}, got {getattr(p, 'dof', None)}")
        if order not in ("random", "cycle"):
            raise ValueError(f"order must be 'random' or 'cycle', got {order!r}")
        self.order = order
        self._seed = int(seed)
        self._rng = np.random.default_rng(self._seed)
        self._next = 0
        self.index = -1

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        if seed is not None:
            self._rng = np.random.default_rng(int(seed))
            self._next = 0
        if self.order == "cycle":
            i = self._next % len(self.participants)
            self._next += 1
        else:
            i = int(self._rng.integers(len(self.participants)))
        run_seed = int(self._rng.integers(2**31 - 1))
        # options are validated by the env's reset before anything changes; check them first so
        # a bad option leaves the current participant in place too
        validate = getattr(self.env.unwrapped, "_validate_options", None)
        if callable(validate):
            validate(options)
        self.env.unwrapped.set_participant(self.participants[i])
        self.index = i
        obs, info = self.env.reset(seed=run_seed, options=options)
        info["pool_index"] = i
        return obs, info


def ctc_pd_base(env: gym.Env, gains: str = "low") -> Any:
    """``CTCPD`` of paper 1 eqs. (13)-(15) with ``GAINS_TABLE_I[gains]`` on ``env.unwrapped.dynamics``,
    saturated at the env's ``u_max`` (the base controller of the residual baselines)."""
    from rehyb_torch.control import CTCPD, GAINS_TABLE_I

    if gains not in GAINS_TABLE_I:
        raise ValueError(f"gains must be one of {sorted(GAINS_TABLE_I)}, got {gains!r}")
    g = GAINS_TABLE_I[gains]
    u = env.unwrapped
    return CTCPD(u.dynamics, g.kp, g.kd, u_max=np.asarray(u.u_max, dtype=np.float64))


class ResidualAction(gym.Wrapper):
    """Residual action: ``u = clip(base(obs) + scale * clip(a, -1, 1), low, high)`` [physical units].

    Args:
        env: an env with a ``Box`` action space and the physical observation (put this wrapper
            below any observation transform).
        base: the base controller: an object with ``act(obs) -> u [d]`` (e.g. :func:`ctc_pd_base`)
            or a callable ``obs -> u``; its output must be finite.
        scale: residual authority per joint, scalar or ``[d]``, > 0, in the action's units.

    Action space ``Box(-1, 1, (d,), float32)``. ``info["base_action"]`` and ``info["residual_action"]``
    (``scale * a``) are added. A base controller with a ``reset()`` is reset with the env.
    """

    def __init__(self, env: gym.Env, base: Any, scale: float | Sequence[float] = 20.0) -> None:
        super().__init__(env)
        if not isinstance(env.action_space, spaces.Box):
            raise ValueError(f"env.action_space must be a Box, got {env.action_space}")  # noqa: TRY004 (project convention: ValueError)
        fn = getattr(base, "act", None)
        self._base: Callable[[np.ndarray], np.ndarray] = fn if callable(fn) else base
        if not callable(self._base):
            raise ValueError("base must have act(obs) or be callable obs -> action")  # noqa: TRY004 (project convention: ValueError)
        self.base = base
        d = int(env.action_space.shape[0])
        sc = np.broadcast_to(np.asarray(scale, dtype=np.float64), (d,)).copy()
        if not (np.isfinite(sc).all() and (sc > 0).all()):
            raise ValueError(f"scale must be finite and > 0 (scalar or [{d}]), got {scale!r}")
        self.scale = sc
        self._low = env.action_space.low.astype(np.float64)
        self._high = env.action_space.high.astype(np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (d,), np.float32)
        self._obs: np.ndarray | None = None

    def physical_action(self, obs: np.ndarray, action: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(u, base(obs))`` for a physical observation and a policy action ``[-1, 1]^d``."""
        a = np.asarray(action, dtype=np.float64).reshape(self.scale.shape)
        if not np.isfinite(a).all():
            raise ValueError("action must be finite (got NaN or inf)")
        ub = np.asarray(self._base(np.asarray(obs, dtype=np.float64)), dtype=np.float64).reshape(self.scale.shape)
        if not np.isfinite(ub).all():
            raise ValueError(f"base controller returned a non-finite action {ub}")
        return np.clip(ub + self.scale * np.clip(a, -1.0, 1.0), self._low, self._high), ub

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        if callable(getattr(self.base, "reset", None)):
            self.base.reset()
        self._obs = np.asarray(obs, dtype=np.float64)
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        if self._obs is None:
            raise RuntimeError("step() before reset()")
        u, ub = self.physical_action(self._obs, action)
        obs, r, term, trunc, info = self.env.step(u)
        info["base_action"] = ub
        info["residual_action"] = u - ub
        self._obs = np.asarray(obs, dtype=np.float64)
        return obs, r, term, trunc, info


def tracking_features(obs: np.ndarray, dof: int) -> np.ndarray:
    """``[q - q_ref, qd - qd_ref, q_ref, qd_ref, qdd_ref]`` ``[..., 5 d]`` (float32) from a
    physical observation ``[..., 5 d + 1]`` (the time entry is dropped)."""
    o = np.asarray(obs, dtype=np.float64)
    d = dof
    q, qd, q_ref, qd_ref, qdd_ref = (o[..., i * d:(i + 1) * d] for i in range(5))
    return np.concatenate([q - q_ref, qd - qd_ref, q_ref, qd_ref, qdd_ref], axis=-1).astype(np.float32)


def tracking_observation(env: gym.Env) -> gym.Env:
    """Observation ``[q - q_ref, qd - qd_ref, q_ref, qd_ref, qdd_ref]`` ``[5 d]`` float32 (gymnasium's
    ``TransformObservation``); the run time is dropped (fatigue aside, the task is periodic)."""
    d = int(env.unwrapped.dof)
    if env.observation_space.shape != (5 * d + 1,):
        raise ValueError(f"env must have the rehyb observation [5 d + 1] = [{5 * d + 1}], got {env.observation_space.shape}")
    space = spaces.Box(-np.inf, np.inf, (5 * d,), np.float32)
    return TransformObservation(env, lambda o: tracking_features(o, d), space)
