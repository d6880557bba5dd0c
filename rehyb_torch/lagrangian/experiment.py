"""Paper 4 Sec. VI setup: ground-truth two-link arm, training data, fixed-step simulation.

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
from typing import Callable

import torch
from torch import Tensor

from rehyb_torch.dynamics import PlanarTwoLinkParams, load_dynamics, planar_two_link_mjcf

__all__ = [
    "LINK_READINGS",
    "TwoLinkArm",
    "two_link_params",
    "paper_true_arm",
    "make_paper_dataset",
    "rk4",
    "simulate",
    "sinusoid_reference",
]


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


def make_paper_dataset(
    generator: torch.Generator,
    torque_noise_std: float = 0.1,
    accel_noise_std: float = math.pi / 180.0,
    per_axis: int = 5,
    box: float = 1.0,
    dtype: torch.dtype = torch.float64,
    links: str = "point",
) -> dict[str, Tensor]:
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


def simulate(
    f: Callable[[float, Tensor], Tensor],
    x0: Tensor,
    t_end: float,
    dt: float,
    progress: bool = False,
    desc: str = "sim",
    truncate_on_failure: bool = False,
) -> tuple[Tensor, Tensor]:
    """Fixed-step RK4 integration from ``x0 [n]``: returns ``t [K+1]``, ``x [K+1, n]``.

    If the right-hand side raises ValueError or the state becomes non-finite, the error is re-raised,
    or with ``truncate_on_failure=True`` the trajectory up to the last good step is returned.
    """
    if dt <= 0 or t_end <= 0:
        raise ValueError(f"dt and t_end must be positive, got dt={dt}, t_end={t_end}")
    steps = int(round(t_end / dt))
    xs = [x0]
    x = x0
    it = range(steps)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=desc, leave=False)
    for k in it:
        try:
            x = rk4(f, x, k * dt, dt)
            if not torch.isfinite(x).all():
                raise ValueError(f"simulation diverged at t = {k * dt:.3f}")
        except ValueError:
            if not truncate_on_failure:
                raise
            break
        xs.append(x)
    t = torch.arange(len(xs), dtype=x0.dtype, device=x0.device) * dt
    return t, torch.stack(xs)


def sinusoid_reference(t: float | Tensor, amplitude: float = math.pi / 2, n: int = 2, dtype: torch.dtype = torch.float64):
    """Fig. 1 reference ``q_d = a_d sin(t) 1`` and its derivatives: three ``[..., n]`` tensors."""
    tt = torch.as_tensor(t, dtype=dtype)
    one = torch.ones(*tt.shape, n, dtype=dtype)
    s, c = torch.sin(tt).unsqueeze(-1), torch.cos(tt).unsqueeze(-1)
    return amplitude * s * one, amplitude * c * one, -amplitude * s * one
