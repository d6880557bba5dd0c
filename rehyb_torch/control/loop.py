"""One closed-loop driver and one policy interface for every experiment of the library.

Shaped like stable-baselines3's ``evaluate_policy``: any *policy* with ``reset(seed)`` and
``act(obs, info) -> action`` (and, if it learns, ``observe(transition)``) runs on any *env* with the
gymnasium API (``reset(seed=...) -> (obs, info)``, ``step(action) -> (obs, reward, terminated,
truncated, info)``; duck-typed, nothing here imports gymnasium). Per step ``k``::

    a_k = policy.act(obs_k, info_k)             # finite, else ValueError before the env is stepped
    obs_{k+1}, r_k, term, trunc, info_{k+1} = env.step(a_k)
    policy.observe(Transition(obs_k, u_k, obs_{k+1}, qdd_k, r_k, term, trunc, info_{k+1}, t_k, k))
    callback(transition)

``u_k`` is the action the env *applied* (``info["u"]``, after its saturation, where the env reports
it) and ``qdd_k`` the acceleration it measured over the step (``info["qdd"]``): the env hands out the
finished transition, so no harness keeps a one-tick buffer of the state, the command and the
measurement to pair them for a learner (the learning label of paper 1 eq. (12) is
``y = u_k - u_hat(q_k, qd_k, qdd_k)``; which state ``qdd_k`` pairs with is documented per env).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

__all__ = ["EpisodeResult", "ObsPolicy", "Policy", "Transition", "evaluate_policy", "run_episode"]


@runtime_checkable
class Policy(Protocol):
    """What :func:`run_episode` drives: ``reset(seed)`` at the start of every episode (after the
    env's reset) and ``act(obs, info) -> action`` once per step, with the observation and the info
    the env returned with it. A policy that learns also defines ``observe(transition) -> None``
    (optional, so not part of this protocol's check); it is called after every step, before the
    next ``act``."""

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, obs: Any, info: Mapping[str, Any]) -> Any: ...


class ObsPolicy:
    """A controller with ``act(obs)`` (or a callable ``obs -> action``) and an optional ``reset()`` as
    a :class:`Policy` (the info is not passed on)."""

    def __init__(self, controller: Any) -> None:
        self.controller = controller
        self._act = getattr(controller, "act", None) or controller

    def reset(self, seed: int | None = None) -> None:
        if callable(getattr(self.controller, "reset", None)):
            self.controller.reset()

    def act(self, obs: Any, info: Mapping[str, Any]) -> Any:
        return self._act(obs)


@dataclass(frozen=True)
class Transition:
    """One finished control step, as the env reports it.

    Fields:
        obs: the observation the action was chosen from (``obs_k``).
        action: the action the env applied, after its saturation (``info["u"]`` where the env
            reports it, else the policy's action as a float64 array) ``[d]``.
        next_obs: the observation after the step (``obs_{k+1}``).
        qdd: the acceleration measured over the step (``info["qdd"]``, float64 ``[d]``), ``None``
            where the env reports none.
        reward: the step's reward ``r_k``.
        terminated, truncated: the env's flags of this step.
        info: the env's info of this step (the same object the env returned).
        time: time of ``obs`` [s] (``info["time"]`` that came with it; NaN where the env reports none).
        step: index ``k`` of the step in the episode (0-based).
    """

    obs: Any
    action: Any
    next_obs: Any
    qdd: np.ndarray | None
    reward: float
    terminated: bool
    truncated: bool
    info: Mapping[str, Any]
    time: float
    step: int


@dataclass
class EpisodeResult:
    """Outcome of :func:`run_episode`.

    ``episode_return`` is the sum of the rewards; ``length`` the number of steps; ``terminated`` /
    ``truncated`` the env's flags of the last step (``truncated`` also when ``max_steps`` ended the
    episode); ``final_obs`` / ``final_info`` what the last step returned (the reset's when no step
    ran); ``transitions`` every :class:`Transition` when ``keep_trace=True``, else ``None``.
    """

    episode_return: float
    length: int
    terminated: bool
    truncated: bool
    final_obs: Any
    final_info: Mapping[str, Any]
    transitions: list[Transition] | None = field(default=None, repr=False)

    def trace(self, name: str) -> np.ndarray:
        """``[T, ...]``: a :class:`Transition` field (``"obs"``, ``"action"``, ``"qdd"``, ...) or else an
        ``info`` key, of every step, stacked."""
        if not self.transitions:
            raise ValueError("trace needs the transitions of at least one step: run_episode(..., keep_trace=True)")
        is_field = name in Transition.__dataclass_fields__
        if not (is_field or name in self.transitions[0].info):
            raise ValueError(f"name must be a Transition field {list(Transition.__dataclass_fields__)} "
                             f"or an info key {sorted(self.transitions[0].info)}, got {name!r}")
        vals = [getattr(tr, name) if is_field else tr.info[name] for tr in self.transitions]
        return torch.stack(vals).numpy() if isinstance(vals[0], torch.Tensor) else np.stack([np.asarray(v) for v in vals])


def _check_finite(action: Any, policy: Any, k: int) -> None:
    if isinstance(action, torch.Tensor):
        ok = bool(torch.isfinite(action).all())
    else:
        try:
            ok = bool(np.isfinite(np.asarray(action)).all())
        except TypeError as exc:
            raise ValueError(f"action of {type(policy).__name__} at step {k} must be numeric, "
                             f"got {type(action).__name__}") from exc
    if not ok:
        raise ValueError(f"action of {type(policy).__name__} at step {k} must be finite, got {action!r}; "
                         "the env was not stepped")


def _applied(action: Any, info: Mapping[str, Any]) -> Any:
    if "u" in info:
        return info["u"]
    if isinstance(action, torch.Tensor):
        return action
    return np.asarray(action, dtype=np.float64)


def run_episode(env: Any, policy: Any, *, seed: int | None, max_steps: int | None = None,
                callback: Callable[[Transition], None] | None = None, keep_trace: bool = False,
                options: Mapping[str, Any] | None = None) -> EpisodeResult:
    """Run ``policy`` on ``env`` for one episode (the loop of the module docstring).

    Args:
        env: anything with the gymnasium ``reset`` / ``step`` API.
        policy: a :class:`Policy` (``reset(seed)``, ``act(obs, info)``; ``observe(transition)`` if
            defined is called after every step).
        seed: passed to ``env.reset(seed=...)`` and then to ``policy.reset(seed)``.
        max_steps: stop after this many steps (``None``: until the env terminates or truncates).
        callback: called with every :class:`Transition` after ``policy.observe``.
        keep_trace: keep every transition in :attr:`EpisodeResult.transitions`.
        options: passed to ``env.reset(options=...)`` (omitted when ``None``).

    Raises ``ValueError`` if an action is not finite (NaN / inf), before the env is stepped with it.
    """
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer))
                                  or max_steps < 0):
        raise ValueError(f"max_steps must be None or an int >= 0, got {max_steps!r}")
    if not (callable(getattr(policy, "act", None)) and callable(getattr(policy, "reset", None))):
        raise ValueError(f"policy must have reset(seed) and act(obs, info) (rehyb_torch.control.Policy), "
                         f"got {type(policy).__name__}")
    observe = getattr(policy, "observe", None) if callable(getattr(policy, "observe", None)) else None
    obs, info = env.reset(seed=seed) if options is None else env.reset(seed=seed, options=dict(options))
    policy.reset(seed)
    trace: list[Transition] | None = [] if keep_trace else None
    ret, k, term, trunc = 0.0, 0, False, False
    wants = observe is not None or callback is not None or trace is not None
    while max_steps is None or k < max_steps:
        action = policy.act(obs, info)
        _check_finite(action, policy, k)
        t = float(info["time"]) if "time" in info else math.nan
        next_obs, r, term, trunc, next_info = env.step(action)
        ret += float(r)
        if wants:  # the Transition is built only for someone who reads it
            qdd = next_info.get("qdd")
            tr = Transition(obs=obs, action=_applied(action, next_info), next_obs=next_obs,
                            qdd=None if qdd is None else np.asarray(qdd, dtype=np.float64).reshape(-1),
                            reward=float(r), terminated=bool(term), truncated=bool(trunc), info=next_info, time=t,
                            step=k)
            if observe is not None:
                observe(tr)
            if callback is not None:
                callback(tr)
            if trace is not None:
                trace.append(tr)
        k += 1
        obs, info = next_obs, next_info
        if term or trunc:
            break
    stopped = not (term or trunc) and max_steps is not None and k >= max_steps
    return EpisodeResult(episode_return=ret, length=k, terminated=bool(term), truncated=bool(trunc) or stopped,
                         final_obs=obs, final_info=info, transitions=trace)


def evaluate_policy(env: Any, policy: Any, n_episodes: int | None = None, seeds: Sequence[int] | None = None, *,
                    max_steps: int | None = None, callback: Callable[[Transition], None] | None = None,
                    keep_trace: bool = False) -> list[EpisodeResult]:
    """:func:`run_episode` once per seed (``seeds``, or ``0 .. n_episodes - 1``); one
    :class:`EpisodeResult` per episode, in order (stable-baselines3's ``evaluate_policy`` with
    ``return_episode_rewards=True``, per episode)."""
    if seeds is None:
        if isinstance(n_episodes, bool) or not isinstance(n_episodes, (int, np.integer)) or n_episodes < 1:
            raise ValueError(f"n_episodes must be an int >= 1 when seeds is not given, got {n_episodes!r}")
        seeds = range(int(n_episodes))
    elif n_episodes is not None and n_episodes != len(seeds):
        raise ValueError(f"n_episodes ({n_episodes}) must equal len(seeds) ({len(seeds)}) when both are given")
    return [run_episode(env, policy, seed=int(s), max_steps=max_steps, callback=callback, keep_trace=keep_trace)
            for s in seeds]
