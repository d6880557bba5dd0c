"""Model-based tracking controllers of paper 1 (eqs. (13)-(15)) and paper 3 (eq. (19)).

* :class:`CTCPD` -- ``u = u_CTC + u_PD + mu(x)`` (paper 1 eq. (13)) with the computed torque
  ``u_CTC = H(q) qdd_ref + C(q, qd) qd_ref + g(q)`` (eq. (14)), the PD term
  ``u_PD = -K_p e - K_d e_dot``, ``e = q - q_ref`` (eq. (15)), and an optional learned feedforward
  ``mu(x)`` from any object with ``predict(x) -> mean`` or ``-> (mean, var)``.
* :class:`FeedbackLinearization` -- paper 3 eq. (19) for Euler-Lagrange systems in the
  multi-input canonical form ``qdd = f(x) + G(q) u`` with ``G = H^{-1}``:
  ``u = H(q) (-mu(x) + nu + qdd_ref)``, ``nu = -k_c (lambda e + e_dot)``, where ``mu`` is the model
  of the drift ``f``; with ``nominal=True`` ``mu = -H^{-1}(C qd + g) + mu_learned(x)``.
* :func:`saturate` -- actuator saturation ``clip(u, -u_max, u_max)``; NaN raises.

Output safety (nothing non-finite reaches an actuator): every input (observation, references,
features, time) must be finite and within ``|x| <= max_abs_input`` (default
:data:`MAX_ABS_INPUT` ``= 1e6``, far beyond any joint angle [rad], velocity [rad/s], position [m]
or time [s] of the devices), a learned feedforward must return finite values, and the torque before
saturation must be finite; otherwise a ``ValueError`` naming the quantity is raised (no action is
returned, so the caller keeps its last safe command or stops). Limits ``u_max`` must be finite and
> 0. So every returned action is finite and, with ``u_max``, within ``[-u_max, u_max]``.

Both controllers are ``nn.Module`` s operating on batched torch tensors ``[..., d]``, and they are
usable as policies on the rehyb environments through :meth:`act` (one observation, numpy in and
out) or ``predict(obs)`` (stable-baselines3 style). For chains with constant inertia (the
manipulandum: ``C = 0``, constant ``H`` and ``g``) and no learned feedforward, :meth:`CTCPD.act`
takes a numpy fast path with the same arithmetic (tested to agree with the torch path).
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor, nn

__all__ = [
    "Dynamics", "CTCPD", "FeedbackLinearization", "saturate", "split_observation", "default_features", "MAX_ABS_INPUT",
]

MAX_ABS_INPUT = 1e6
"""Default bound on the magnitude of every controller input (states, references, features, time)."""


class Dynamics(Protocol):
    """What the controllers need: ``inertia(q)``, ``coriolis(q, qd)``, ``gravity(q)`` (batched torch)."""

    def inertia(self, q: Tensor) -> Tensor: ...
    def coriolis(self, q: Tensor, qd: Tensor) -> Tensor: ...
    def gravity(self, q: Tensor) -> Tensor: ...


def _as_limit(u_max: Any, dof: int | None = None, name: str = "u_max") -> Tensor | None:
    """``u_max`` as a float64 tensor (``[dof]`` when ``dof`` is given), validated finite and > 0."""
    if u_max is None:
        return None
    try:
        t = torch.as_tensor(u_max.detach().cpu() if isinstance(u_max, Tensor) else np.asarray(u_max, dtype=np.float64),
                            dtype=torch.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be None, a positive scalar or a [d] array, got {u_max!r}") from e
    if dof is not None:
        try:
            t = t.broadcast_to((dof,)).clone()
        except RuntimeError as e:
            raise ValueError(f"{name} must be a scalar or of shape [{dof}], got {tuple(t.shape)}") from e
    if not bool(torch.isfinite(t).all()) or not bool((t > 0).all()):
        raise ValueError(f"{name} must be finite and > 0 (actuator limit), got {t.tolist()}")
    return t


def saturate(u: Tensor, u_max: Tensor | float | None) -> Tensor:
    """Actuator saturation ``clip(u, -u_max, u_max)`` element-wise (``None``: no limit).

    Raises ``ValueError`` if ``u`` holds NaN (or inf without a limit): NaN must never reach an
    actuator, and ``torch.minimum`` / ``maximum`` would pass it through. ``+-inf`` is clipped to
    ``+-u_max``. ``u_max`` must be finite and > 0.
    """
    if bool(torch.isnan(u).any()):
        raise ValueError(f"saturate: u contains NaN (shape {tuple(u.shape)}); refusing to pass it to an actuator")
    if u_max is None:
        if not bool(torch.isfinite(u).all()):
            raise ValueError("saturate: u contains inf and no limit u_max is set")
        return u
    um = _as_limit(u_max).to(dtype=u.dtype, device=u.device)  # type: ignore[union-attr]
    return torch.clamp(u, -um, um)


def _check_inputs(limit: float, **arrays: Any) -> None:
    """Raise ``ValueError`` naming the first input that is non-finite or larger than ``limit``."""
    for name, v in arrays.items():
        if v is None:
            continue
        a = v.detach().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v, dtype=np.float64)
        if a.size == 0:
            continue
        m = float(np.abs(a).max())  # NaN propagates into the max
        if not math.isfinite(m):
            raise ValueError(f"{name} contains NaN or inf (shape {tuple(a.shape)}); controller inputs must be finite")
        if m > limit:
            raise ValueError(
                f"{name} has entries of magnitude {m:.3g} > max_abs_input={limit:.3g}; rejected as physically implausible"
            )


def _checked_states(ctrl: Any, dtype: torch.dtype, q: Tensor, qd: Tensor, q_ref: Tensor, qd_ref: Tensor,
                    qdd_ref: Tensor, x_feat: Tensor | None, t: Tensor | None) -> tuple[Tensor, ...]:
    """Shapes ``[..., dof]`` and magnitudes (:func:`_check_inputs`) of a control law's inputs checked;
    ``(q, qd, q_ref, qd_ref, qdd_ref)`` cast to ``dtype``."""
    states = (("q", q), ("qd", qd), ("q_ref", q_ref), ("qd_ref", qd_ref), ("qdd_ref", qdd_ref))
    for name, v in states:
        if v.shape[-1:] != (ctrl.dof,):
            raise ValueError(f"{name} must have shape [..., {ctrl.dof}], got {tuple(v.shape)}")
    _check_inputs(ctrl.max_abs_input, q=q, qd=qd, q_ref=q_ref, qd_ref=qd_ref, qdd_ref=qdd_ref, x_feat=x_feat, t=t)
    return tuple(v.to(dtype) for _, v in states)


def _check_output(u: Any, what: str) -> None:
    finite = bool(torch.isfinite(u).all()) if isinstance(u, Tensor) else bool(np.isfinite(u).all())
    if not finite:
        raise ValueError(f"{what} is not finite (overflow in the control law); no action is returned")


def split_observation(obs: np.ndarray | Tensor, dof: int) -> tuple[Any, Any, Any, Any, Any, Any]:
    """Split an env observation ``[..., 5 d + 1]`` into ``q, qd, q_ref, qd_ref, qdd_ref, t``."""
    if obs.shape[-1] != 5 * dof + 1:
        raise ValueError(f"obs must have shape [..., {5 * dof + 1}] for dof={dof}, got {tuple(obs.shape)}")
    return tuple(obs[..., i * dof:(i + 1) * dof] for i in range(5)) + (obs[..., 5 * dof:],)  # type: ignore[return-value]


def default_features(q: Tensor, qd: Tensor, qdd: Tensor, t: Tensor | None = None) -> Tensor:
    """Model input ``x = [q, qd, qdd(, t)]`` of paper 1 eq. (1): ``[..., 3 d (+1)]``.

    At control time the measured acceleration of the current instant is not available; the
    controllers pass ``qdd_ref`` (document your choice when you train a model on other features).
    """
    parts = [q, qd, qdd] + ([t] if t is not None else [])
    return torch.cat(parts, dim=-1)


def _predict_mean(model: Any, x: Tensor) -> Tensor:
    out = model.predict(x)
    return out[0] if isinstance(out, tuple) else out


def _as_input_limit(v: Any) -> float:
    f = float(v)
    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"max_abs_input must be finite and > 0, got {v!r}")
    return f


def _gain(name: str, value: Tensor | float | np.ndarray, dof: int) -> Tensor:
    g = torch.as_tensor(np.asarray(value, dtype=np.float64) if not isinstance(value, Tensor) else value,
                        dtype=torch.float64)
    if g.dim() == 0:
        g = g * torch.ones(dof, dtype=torch.float64)
    if g.shape == (dof,):
        g = torch.diag(g)
    if g.shape != (dof, dof):
        raise ValueError(f"{name} must be a scalar, [d] or [d, d] with d={dof}, got {tuple(g.shape)}")
    if not torch.isfinite(g).all():
        raise ValueError(f"{name} must be finite")
    return g


class _PolicyMixin:
    dof: int
    max_abs_input: float

    def act(self, obs: np.ndarray) -> np.ndarray:
        """One env observation ``[5 d + 1]`` -> action ``[d]`` (float64 numpy)."""
        obs = np.asarray(obs, dtype=np.float64)
        split = split_observation(obs, self.dof)
        _check_inputs(self.max_abs_input, obs=obs)
        with torch.no_grad():
            u = self(*(torch.from_numpy(np.ascontiguousarray(a)) for a in split[:5]), t=torch.from_numpy(split[5]))
        return u.cpu().numpy().astype(np.float64)

    def predict(self, obs: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        """stable-baselines3 style: ``obs [5 d + 1]`` or ``[n_envs, 5 d + 1]`` -> ``(action, None)``."""
        obs = np.asarray(obs, dtype=np.float64)
        f32 = float(np.finfo(np.float32).max)
        if obs.ndim == 1:
            return np.clip(self.act(obs), -f32, f32).astype(np.float32), state
        return np.clip(np.stack([self.act(o) for o in obs]), -f32, f32).astype(np.float32), state


class CTCPD(_PolicyMixin, nn.Module):
    """``u = H qdd_ref + C qd_ref + g - K_p e - K_d e_dot + mu(x)`` (paper 1 eqs. (13)-(15)), saturated.

    Args:
        dynamics: the device model (``ChainDynamics`` / ``PlanarTwoLink`` or any :class:`Dynamics`).
        kp, kd: gains, scalar (``K = k I``), diagonal ``[d]`` or full ``[d, d]`` (paper 1 Table I:
            :data:`rehyb_torch.control.GAINS_TABLE_I`).
        feedforward: ``None`` or any object with ``predict(x [M, p]) -> mean [M, d]`` (or
            ``(mean, var)``), e.g. a LoG-GP per paper 1 eq. (13).
        u_max: actuator limit (scalar or ``[d]``) or ``None``.
        dof: number of joints (read from ``dynamics.dof`` when present).
        features: ``x = features(q, qd, qdd_ref, t)`` for the feedforward (default
            :func:`default_features` without ``t``); ignored when ``x_feat`` is passed.
        max_abs_input: bound on ``|x|`` of every input (see the module docstring).

    Raises ``ValueError`` for non-finite or out-of-range inputs, a non-finite feedforward or an
    overflowing torque; every returned action is finite and within ``[-u_max, u_max]``.
    """

    def __init__(self, dynamics: Any, kp: Any, kd: Any, feedforward: Any = None, u_max: Any = None,
                 dof: int | None = None, features: Any = None, max_abs_input: float = MAX_ABS_INPUT) -> None:
        super().__init__()
        self.dynamics = dynamics
        self.dof = int(dof if dof is not None else getattr(dynamics, "dof", 2))
        if feedforward is not None and not callable(getattr(feedforward, "predict", None)):
            raise ValueError("feedforward must be None or an object with a predict(x) method")
        self.register_buffer("Kp", _gain("kp", kp, self.dof))
        self.register_buffer("Kd", _gain("kd", kd, self.dof))
        self.register_buffer("u_max", _as_limit(u_max, self.dof))
        self.max_abs_input = _as_input_limit(max_abs_input)
        self.feedforward = feedforward
        self.features = features
        self._fast: tuple[np.ndarray, ...] | None = None
        const = getattr(dynamics, "constant_terms", None)
        if callable(const):
            terms = const()
            if terms is not None:
                self._fast = terms

    def forward(self, q: Tensor, qd: Tensor, q_ref: Tensor, qd_ref: Tensor, qdd_ref: Tensor,
                x_feat: Tensor | None = None, t: Tensor | None = None) -> Tensor:
        """Control input ``[..., d]`` for states and references ``[..., d]`` (eq. (13))."""
        dt = self.Kp.dtype
        q, qd, q_ref, qd_ref, qdd_ref = _checked_states(self, dt, q, qd, q_ref, qd_ref, qdd_ref, x_feat, t)
        H = self.dynamics.inertia(q).to(dt)
        C = self.dynamics.coriolis(q, qd).to(dt)
        u = (H @ qdd_ref.unsqueeze(-1)).squeeze(-1) + (C @ qd_ref.unsqueeze(-1)).squeeze(-1)
        u = u + self.dynamics.gravity(q).to(dt)  # eq. (14)
        e, ed = q - q_ref, qd - qd_ref
        u = u - e @ self.Kp.T - ed @ self.Kd.T  # eq. (15)
        if self.feedforward is not None:  # eq. (13)
            if x_feat is None:
                x_feat = self.features(q, qd, qdd_ref, t) if self.features is not None else default_features(q, qd, qdd_ref)
            squeeze = x_feat.dim() == 1
            mu = _predict_mean(self.feedforward, x_feat.unsqueeze(0) if squeeze else x_feat)
            mu = mu.to(u.dtype).reshape(u.shape)
            _check_output(mu, "feedforward mu(x)")
            u = u + mu
        _check_output(u, "CTCPD torque before saturation")
        return saturate(u, self.u_max)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Policy interface ``obs [5 d + 1] -> u [d]`` with numpy fast paths (same arithmetic as
        :meth:`forward`): constant-inertia chains use the constant ``H, g``; dynamics with
        ``numpy_terms`` (``ChainDynamics``) are evaluated by MuJoCo's RNE on the same model.
        A learned feedforward is evaluated through its torch ``predict``."""
        obs = np.asarray(obs, dtype=np.float64)
        fast = self._fast is not None or callable(getattr(self.dynamics, "numpy_terms", None))
        if not fast or (self.feedforward is not None and self.features is not None):
            return super().act(obs)
        d = self.dof
        if obs.shape != (5 * d + 1,):
            raise ValueError(f"obs must have shape ({5 * d + 1},), got {obs.shape}")
        _check_inputs(self.max_abs_input, obs=obs)
        if not hasattr(self, "_np_gains"):
            self._np_gains = (self.Kp.cpu().numpy(), self.Kd.cpu().numpy(),
                              None if self.u_max is None else self.u_max.cpu().numpy())
        Kp, Kd, um = self._np_gains
        q, qd, q_ref, qd_ref, qdd_ref = obs[:d], obs[d:2 * d], obs[2 * d:3 * d], obs[3 * d:4 * d], obs[4 * d:5 * d]
        if self._fast is not None:
            H, g = self._fast
            u = H @ qdd_ref + g  # C = 0
        else:
            H, Cv, g = self.dynamics.numpy_terms(q, qd, qd_ref)
            u = H @ qdd_ref + Cv + g  # eq. (14)
        u = u - Kp @ (q - q_ref) - Kd @ (qd - qd_ref)  # eq. (15)
        if self.feedforward is not None:  # eq. (13), x = [q, qd, qdd_ref]
            x = torch.from_numpy(np.concatenate([q, qd, qdd_ref])).unsqueeze(0)
            with torch.no_grad():
                mu = _predict_mean(self.feedforward, x).reshape(-1).double().cpu().numpy()
            _check_output(mu, "feedforward mu(x)")
            u = u + mu
        _check_output(u, "CTCPD torque before saturation")
        if um is not None:
            u = np.clip(u, -um, um)
        return u


class FeedbackLinearization(_PolicyMixin, nn.Module):
    """Paper 3 eq. (19) for Euler-Lagrange systems: ``u = H(q) (-mu(x) + nu + qdd_ref)``.

    ``nu = -k_c (lambda e + e_dot)`` with ``e = q - q_ref`` (the canonical form of each joint has
    ``d_x = 2``, so the Hurwitz polynomial is ``s + lambda``; paper 3 Sec. V uses ``k_c = 400``,
    ``lambda = 1``).

    Args:
        dynamics: the nominal model providing ``H`` (and ``C``, ``g`` when ``nominal=True``).
        kc: control gain ``k_c > 0``. lam: ``lambda > 0`` (scalar or ``[d]``).
        model: ``None`` or an object with ``predict(x) -> mean [M, d]``: the learned drift (or
            residual drift when ``nominal=True``) ``mu(x)`` [rad/s^2].
        nominal: include the known drift ``-H^{-1}(C qd + g)`` in ``mu``.
        u_max: actuator limit (finite, > 0) or ``None``.
        max_abs_input: bound on ``|x|`` of every input (see the module docstring).

    Raises ``ValueError`` for non-finite or out-of-range inputs, a non-finite model output or an
    overflowing torque; every returned action is finite and within ``[-u_max, u_max]``.
    """

    def __init__(self, dynamics: Any, kc: float = 400.0, lam: Any = 1.0, model: Any = None, nominal: bool = True,
                 u_max: Any = None, dof: int | None = None, features: Any = None,
                 max_abs_input: float = MAX_ABS_INPUT) -> None:
        super().__init__()
        if not (isinstance(kc, (int, float)) and math.isfinite(kc) and kc > 0):
            raise ValueError(f"kc must be finite and > 0, got {kc}")
        self.dynamics = dynamics
        self.dof = int(dof if dof is not None else getattr(dynamics, "dof", 2))
        lam_t = torch.as_tensor(np.broadcast_to(np.asarray(lam, dtype=np.float64), (self.dof,)).copy())
        if not bool(torch.isfinite(lam_t).all()) or not bool((lam_t > 0).all()):
            raise ValueError(f"lam must be finite and > 0 (Hurwitz polynomial s + lambda), got {lam_t.tolist()}")
        if model is not None and not callable(getattr(model, "predict", None)):
            raise ValueError("model must be None or an object with a predict(x) method")
        self.register_buffer("kc", torch.tensor(float(kc), dtype=torch.float64))
        self.register_buffer("lam", lam_t)
        self.register_buffer("u_max", _as_limit(u_max, self.dof))
        self.max_abs_input = _as_input_limit(max_abs_input)
        self.model, self.nominal, self.features = model, bool(nominal), features

    def forward(self, q: Tensor, qd: Tensor, q_ref: Tensor, qd_ref: Tensor, qdd_ref: Tensor,
                x_feat: Tensor | None = None, t: Tensor | None = None) -> Tensor:
        """Control input ``[..., d]`` (eq. (19))."""
        dt = self.kc.dtype
        q, qd, q_ref, qd_ref, qdd_ref = _checked_states(self, dt, q, qd, q_ref, qd_ref, qdd_ref, x_feat, t)
        nu = -self.kc * (self.lam * (q - q_ref) + (qd - qd_ref))
        H = self.dynamics.inertia(q).to(dt)
        a = nu + qdd_ref
        if self.model is not None:
            if x_feat is None:
                x_feat = self.features(q, qd, qdd_ref, t) if self.features is not None else torch.cat([q, qd], -1)
            squeeze = x_feat.dim() == 1
            mu = _predict_mean(self.model, x_feat.unsqueeze(0) if squeeze else x_feat).to(dt).reshape(a.shape)
            _check_output(mu, "model mu(x)")
            a = a - mu
        u = (H @ a.unsqueeze(-1)).squeeze(-1)
        if self.nominal:  # -H mu_nominal = C qd + g
            C = self.dynamics.coriolis(q, qd).to(dt)
            u = u + (C @ qd.unsqueeze(-1)).squeeze(-1) + self.dynamics.gravity(q).to(dt)
        _check_output(u, "feedback-linearisation torque before saturation")
        return saturate(u, self.u_max)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Policy interface ``obs [5 d + 1] -> u [d]``; numpy fast path through ``numpy_terms``
        when the dynamics provide it and no custom ``features`` are set."""
        obs = np.asarray(obs, dtype=np.float64)
        if not callable(getattr(self.dynamics, "numpy_terms", None)) or self.features is not None:
            return super().act(obs)
        d = self.dof
        if obs.shape != (5 * d + 1,):
            raise ValueError(f"obs must have shape ({5 * d + 1},), got {obs.shape}")
        _check_inputs(self.max_abs_input, obs=obs)
        q, qd, q_ref, qd_ref, qdd_ref = obs[:d], obs[d:2 * d], obs[2 * d:3 * d], obs[3 * d:4 * d], obs[4 * d:5 * d]
        kc, lam = float(self.kc), self.lam.cpu().numpy()
        a = -kc * (lam * (q - q_ref) + (qd - qd_ref)) + qdd_ref
        if self.model is not None:
            x = torch.from_numpy(np.concatenate([q, qd])).unsqueeze(0)
            with torch.no_grad():
                mu = _predict_mean(self.model, x).reshape(-1).double().cpu().numpy()
            _check_output(mu, "model mu(x)")
            a = a - mu
        H, Cqd, g = self.dynamics.numpy_terms(q, qd)
        u = H @ a
        if self.nominal:
            u = u + Cqd + g
        _check_output(u, "feedback-linearisation torque before saturation")
        if self.u_max is not None:
            u = np.clip(u, -self.u_max.cpu().numpy(), self.u_max.cpu().numpy())
        return u
