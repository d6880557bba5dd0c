"""Paper 4 Sec. VI setup: ground-truth two-link arm, training data, fixed-step simulation.

Simulation: :class:`RK4Env` (one RK4 step per control interval, torque held) driven by the
library's one closed-loop driver :func:`rehyb_torch.control.run_episode`, with the Fig. 1
controllers (``train/lgp.py``) or no torque (:class:`ZeroTorque`, the free runs of Fig. 3);
:func:`state_trajectory` turns an episode into ``t [K + 1]``, ``x [K + 1, 2 n]``.

Ground truth: a planar two-link arm with unit masses and unit lengths, g = 10 m/s^2 along +x
(q = 0 is the stable equilibrium), as an MJCF model (:func:`rehyb_torch.dynamics.planar_two_link_mjcf`)
through :func:`rehyb_torch.dynamics.load_dynamics` (:class:`TwoLinkArm`: the Pinocchio fast path
by default, the batched torch RNEA/CRBA with ``backend="torch"``); the closed form
:class:`rehyb_torch.dynamics.PlanarTwoLink` (Spong et al.) is its test oracle (agreement 1e-10).
The nominal model scales masses and lengths by ``1 + (-1)^n / 2``; it stays in closed form
(:class:`~rehyb_torch.lagrangian.priors.TwoLinkPrior`): the L-GP differentiates it inside
``torch.func`` transforms (``vmap``/``jacrev``/``jacfwd``), which the RNEA path's data-dependent
input checks do not support.

Sec. VI-A only states "unit masses and unit lengths"; three readings of the
link geometry are available (:func:`two_link_params`):

* ``"point"`` (default): point masses at the link tips;
* ``"rods"``: uniform slender rods, CoM at mid-link, ``I = m l^2 / 12``;
* ``"reference"``: the distributed-link form of the paper's textbook reference (the
  ``alpha, beta, delta`` two-link example: CoM at ``l / 2``, link inertia ``I_z``) with the values of
  the authors' public L-GP release of the same two-link setup, ``I_z = m l^2 / 3`` about the CoM.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import torch
from torch import Tensor

from rehyb_torch.dynamics import PlanarTwoLinkParams, load_dynamics, planar_two_link_mjcf

__all__ = ["LINK_READINGS", "TwoLinkArm", "two_link_params", "paper_true_arm", "make_paper_dataset", "rk4", "RK4Env",
           "ZeroTorque", "state_trajectory", "sinusoid_reference"]


LINK_READINGS = ("point", "rods", "reference")


def two_link_params(m1: float, m2: float, l1: float, l2: float, links: str = "point", g: float = 10.0) -> PlanarTwoLinkParams:
    """Two-link parameters (gravity along +x) under one reading of the link geometry (module doc).

    ``links``: ``"point"`` (masses at the tips), ``"rods"`` (``lc = l/2``, ``I = m l^2/12``) or
    ``"reference"`` (``lc = l/2``, ``I = m l^2/3``, the authors' release).
    """
    if links == "point":
        return PlanarTwoLinkParams(m1, m2, l1, l2, l1, l2, 0.0, 0.0, g, "x")
    if links == "rods":
        return PlanarTwoLinkParams(m1, m2, l1, l2, l1 / 2, l2 / 2, m1 * l1**2 / 12, m2 * l2**2 / 12, g, "x")
    if links == "reference":
        return PlanarTwoLinkParams(m1, m2, l1, l2, l1 / 2, l2 / 2, m1 * l1**2 / 3, m2 * l2**2 / 3, g, "x")
    raise ValueError(f"links must be one of {LINK_READINGS}, got {links!r}")


class TwoLinkArm:
    """A planar two-link arm as an MJCF model (:func:`~rehyb_torch.dynamics.planar_two_link_mjcf`)
    through :func:`~rehyb_torch.dynamics.load_dynamics`.

    Methods (torch ``[..., 2]`` in; ``H``, ``C`` ``[..., 2, 2]``): ``inertia``, ``coriolis``,
    ``gravity``, ``inverse_dynamics`` = ``H qdd + C qd + g`` (paper 4 eq. (1)), ``forward_dynamics``
    (``qdd = H^{-1} (u - C qd - g)``), ``potential(q)`` shifted to ``V(0) = 0`` (the L-GP's gauge,
    Assumption 4) ``[...]``, ``kinetic_energy(q, qd) = 1/2 qd^T H qd`` ``[...]`` and
    ``forward_kinematics(q)`` (tip position in the plane, ``[..., 2]``). Point masses carry
    ``I = 1e-14`` kg m^2 (MuJoCo's lower bound, :data:`~rehyb_torch.dynamics.planar_two_link.MJCF_MIN_INERTIA`).

    Args:
        params: the arm (:class:`~rehyb_torch.dynamics.PlanarTwoLinkParams`).
        backend: ``"pinocchio"`` (default: the compiled fast path; the experiment never
            differentiates the true arm, and a tensor that requires grad is refused) or ``"torch"``
            (batched differentiable RNEA/CRBA).
        dtype: of the torch backend's buffers.
    """

    dof = 2

    def __init__(self, params: PlanarTwoLinkParams, backend: str = "pinocchio", dtype: torch.dtype = torch.float64) -> None:
        if not isinstance(params, PlanarTwoLinkParams):
            raise ValueError(f"params must be a PlanarTwoLinkParams, got {type(params).__name__}")
        if backend not in ("pinocchio", "torch"):
            raise ValueError(f"backend must be 'pinocchio' or 'torch', got {backend!r}")
        self.params, self.backend = params, backend
        self.xml = planar_two_link_mjcf(params)
        self.dynamics = load_dynamics(self.xml, backend, dtype=dtype)
        with torch.no_grad():
            self.potential_offset = float(self.dynamics.potential(torch.zeros(2, dtype=torch.float64)))

    def inertia(self, q: Tensor) -> Tensor:
        """``H(q)``: ``[..., 2] -> [..., 2, 2]``."""
        return self.dynamics.inertia(q)

    def coriolis(self, q: Tensor, qd: Tensor) -> Tensor:
        """Christoffel ``C(q, qd)``: ``[..., 2] x 2 -> [..., 2, 2]``."""
        return self.dynamics.coriolis(q, qd)

    def gravity(self, q: Tensor) -> Tensor:
        """``g(q) = dV/dq``: ``[..., 2] -> [..., 2]``."""
        return self.dynamics.gravity(q)

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """``u = H qdd + C qd + g``: ``[..., 2] x 3 -> [..., 2]``."""
        return self.dynamics.inverse_dynamics(q, qd, qdd)

    def forward_dynamics(self, q: Tensor, qd: Tensor, u: Tensor) -> Tensor:
        """``qdd = H^{-1} (u - C qd - g)``: ``[..., 2] x 3 -> [..., 2]``."""
        return self.dynamics.forward_dynamics(q, qd, u)

    def potential(self, q: Tensor) -> Tensor:
        """``V(q) - V(0)`` with ``V = -sum_i m_i gravity . c_i(q)``: ``[..., 2] -> [...]``."""
        return self.dynamics.potential(q) - self.potential_offset

    def kinetic_energy(self, q: Tensor, qd: Tensor) -> Tensor:
        """``T = 1/2 qd^T H(q) qd``: ``[..., 2] x 2 -> [...]``."""
        if not isinstance(qd, Tensor) or qd.shape[-1:] != (2,):
            raise ValueError(f"qd must be a torch.Tensor of shape [..., 2], got {getattr(qd, 'shape', type(qd).__name__)}")
        return 0.5 * torch.einsum("...i,...ij,...j->...", qd, self.inertia(q).to(qd), qd)

    def forward_kinematics(self, q: Tensor) -> Tensor:
        """Tip position ``(l1 c1 + l2 c12, l1 s1 + l2 s12)`` in the arm plane: ``[..., 2] -> [..., 2]``."""
        if not isinstance(q, Tensor) or q.shape[-1:] != (2,):
            raise ValueError(f"q must be a torch.Tensor of shape [..., 2], got {getattr(q, 'shape', type(q).__name__)}")
        p = self.params
        x = p.l1 * torch.cos(q[..., 0]) + p.l2 * torch.cos(q[..., 0] + q[..., 1])
        y = p.l1 * torch.sin(q[..., 0]) + p.l2 * torch.sin(q[..., 0] + q[..., 1])
        return torch.stack([x, y], -1)


def paper_true_arm(links: str = "point", backend: str = "pinocchio") -> TwoLinkArm:
    """True system of Sec. VI-A (m = l = 1, g = 10 along +x) under the reading ``links``, as an MJCF
    model through ``load_dynamics(..., backend)`` (:class:`TwoLinkArm`)."""
    return TwoLinkArm(two_link_params(1.0, 1.0, 1.0, 1.0, links), backend)


def make_paper_dataset(generator: torch.Generator, torque_noise_std: float = 0.1,
                       accel_noise_std: float = math.pi / 180.0, per_axis: int = 5, box: float = 1.0,
                       dtype: torch.dtype = torch.float64, links: str = "point") -> dict[str, Tensor]:
    """25 pairs equally spaced on ``q in [-1, 1]^2``, ``qd_n = (-1)^n``, ``qdd = 1`` (Sec. VI-A).

    The true acceleration is 1; the *measured* accelerations carry ``N(0, sigma_alpha^2)`` noise
    (eq. (3a)) and the torques ``N(0, sigma_eps^2)`` noise (eq. (3b)); positions and velocities are
    noise-free. Returns ``q, qd, qdd`` (measured), ``qdd_true``, ``tau`` (measured), ``tau_true``,
    each ``[D, 2]`` with ``D = per_axis^2``. ``links``: reading of the true arm (:func:`two_link_params`).
    """
    if per_axis < 1:
        raise ValueError(f"per_axis must be >= 1, got {per_axis}")
    ax = torch.linspace(-box, box, per_axis, dtype=dtype)
    q = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    D = q.shape[0]
    qd = torch.tensor([-1.0, 1.0], dtype=dtype).expand(D, 2).clone()  # (-1)^n for n = 1, 2
    qdd_true = torch.ones(D, 2, dtype=dtype)
    arm = paper_true_arm(links)
    tau_true = arm.inverse_dynamics(q, qd, qdd_true)
    tau = tau_true + torque_noise_std * torch.randn(D, 2, generator=generator, dtype=dtype)
    qdd = qdd_true + accel_noise_std * torch.randn(D, 2, generator=generator, dtype=dtype)
    return {"q": q, "qd": qd, "qdd": qdd, "qdd_true": qdd_true, "tau": tau, "tau_true": tau_true}


def rk4(f: Callable[[float, Tensor], Tensor], x: Tensor, t: float, dt: float) -> Tensor:
    """One classical Runge-Kutta step of ``xdot = f(t, x)``; ``x [..., n]``."""
    k1 = f(t, x)
    k2 = f(t + 0.5 * dt, x + 0.5 * dt * k1)
    k3 = f(t + 0.5 * dt, x + 0.5 * dt * k2)
    k4 = f(t + dt, x + dt * k3)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


class RK4Env:
    """A torque-driven mechanical system as an env for :func:`rehyb_torch.control.run_episode`.

    State and observation ``x = [q, qd]`` (torch ``[2 n]``), ``xdot = [qd, accel(q, qd, u)]``,
    advanced by one classical RK4 step (:func:`rk4`) per control interval ``dt`` with the torque
    ``u [n]`` held over it (zero-order hold). Reward 0. ``terminated`` (``info["failure"]``, the
    message in ``info["failure_reason"]``) when ``accel`` raises ``ValueError`` (e.g. a singular
    inertia or a state bound of the caller) or the state turns non-finite; the state then stays at
    the last good one. ``truncated`` after ``round(t_end / dt)`` steps. ``info`` of every step holds
    the finished transition: ``q_prev``, ``qd_prev`` (the state it started from), ``u`` (the torque
    held over it), ``qdd = (qd_{k+1} - qd_k) / dt`` (the mean acceleration over it) and ``time``
    (of the new observation).

    Args:
        accel: ``(q [n], qd [n], u [n]) -> qdd [n]`` (e.g. ``TwoLinkArm.forward_dynamics``).
        x0: start state ``[2 n]``.
        dt: control interval and RK4 step [s]; t_end: episode length [s].
    """

    def __init__(self, accel: Callable[[Tensor, Tensor, Tensor], Tensor], x0: Tensor, dt: float, t_end: float) -> None:
        if not (math.isfinite(dt) and math.isfinite(t_end) and dt > 0 and t_end > 0):
            raise ValueError(f"dt and t_end must be positive, got dt={dt}, t_end={t_end}")
        if not isinstance(x0, Tensor) or x0.dim() != 1 or x0.shape[0] % 2 or not bool(torch.isfinite(x0).all()):
            raise ValueError(f"x0 must be a finite torch.Tensor [2 n] = [q, qd], got {getattr(x0, 'shape', type(x0).__name__)}")
        self.accel, self.x0, self.dt, self.t_end = accel, x0, float(dt), float(t_end)
        self.n = x0.shape[0] // 2
        self.n_steps = int(round(t_end / dt))
        self.unwrapped = self
        self.x, self._k = x0, 0

    def _info(self, x: Tensor, u: Tensor, qdd: Tensor, reason: str | None) -> dict[str, Any]:
        return {"time": self._k * self.dt, "q_prev": x[:self.n], "qd_prev": x[self.n:], "u": u, "qdd": qdd,
                "failure": reason is not None, "failure_reason": reason}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Tensor, dict[str, Any]]:
        self.x, self._k = self.x0, 0
        z = torch.zeros(self.n, dtype=self.x0.dtype, device=self.x0.device)
        return self.x, self._info(self.x, z, z, None)

    def step(self, action: Any) -> tuple[Tensor, float, bool, bool, dict[str, Any]]:
        u = torch.as_tensor(action, dtype=self.x.dtype, device=self.x.device)
        if u.shape != (self.n,):
            raise ValueError(f"action must be joint torques of shape ({self.n},), got {tuple(u.shape)}")
        x, n, t = self.x, self.n, self._k * self.dt
        reason = None
        try:
            x1 = rk4(lambda _t, xx: torch.cat([xx[n:], self.accel(xx[:n], xx[n:], u)]), x, t, self.dt)
            if not torch.isfinite(x1).all():
                raise ValueError(f"simulation diverged at t = {t:.3f}")
        except ValueError as err:
            x1, reason = x, str(err)
        self._k += 1
        self.x = x1
        info = self._info(x, u, (x1[n:] - x[n:]) / self.dt, reason)
        return x1, 0.0, reason is not None, reason is None and self._k >= self.n_steps, info


class ZeroTorque:
    """The unforced system's policy: ``u = 0`` ``[n]`` (free runs of eq. (43))."""

    def __init__(self, n: int, dtype: torch.dtype = torch.float64) -> None:
        self.u = torch.zeros(n, dtype=dtype)

    def reset(self, seed: int | None = None) -> None:
        """Stateless: nothing to reset."""

    def act(self, obs: Tensor, info: Any) -> Tensor:
        return self.u.clone()


def state_trajectory(result: Any, dt: float) -> tuple[Tensor, Tensor]:
    """Time ``t [K + 1]`` and states ``x [K + 1, 2 n]`` of an :class:`RK4Env` episode run with
    ``keep_trace=True``: the start state and every state reached; an episode that terminated ends at
    its last good state."""
    trs = result.transitions
    if not trs:
        raise ValueError("result must come from run_episode(..., keep_trace=True) with at least one step")
    xs = [tr.obs for tr in trs] + ([] if result.terminated else [trs[-1].next_obs])
    X = torch.stack(xs)
    return torch.arange(X.shape[0], dtype=X.dtype, device=X.device) * dt, X


def sinusoid_reference(t: float | Tensor, amplitude: float = math.pi / 2, n: int = 2, dtype: torch.dtype = torch.float64):
    """Fig. 1 reference ``q_d = a_d sin(t) 1`` and its derivatives: three ``[..., n]`` tensors."""
    tt = torch.as_tensor(t, dtype=dtype)
    one = torch.ones(*tt.shape, n, dtype=dtype)
    s, c = torch.sin(tt).unsqueeze(-1), torch.cos(tt).unsqueeze(-1)
    return amplitude * s * one, amplitude * c * one, -amplitude * s * one
