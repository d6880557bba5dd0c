"""Nominal (prior) Lagrangian models for the L-GP: quadratic priors of Assumption 4 (paper 4).

A prior supplies the kinetic prior matrix ``M_0(q)`` (so ``m_T = 1/2 qd^T M_0(q) qd``, eq. (12) with
k = 1) and the gravitational prior ``m_G(q)`` with ``m_G(0) = 0`` and ``grad m_G(0) = 0``
(Assumption 4). The elastic prior is ``m_U = 0``. From these the prior torque mean
``m_tau = L m_L`` of eq. (18) follows; the base class computes it (and ``C_0``, ``g_0``) with
``torch.func`` so any differentiable prior works; :class:`TwoLinkPrior` overrides them in closed form.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.func import jacfwd, jacrev, vmap

from rehyb_torch.dynamics import PlanarTwoLink, PlanarTwoLinkParams

__all__ = ["LagrangianPrior", "ZeroPrior", "TwoLinkPrior", "christoffel_coriolis"]


def christoffel_coriolis(dM: Tensor, qd: Tensor) -> Tensor:
    """Coriolis matrix of eq. (2), ``C = 1/2 [grad_qd grad_q^T T + Mdot - grad_q grad_qd^T T]``.

    Args:
        dM: ``[..., N, N, N]`` with ``dM[..., c, a, b] = dM_ab / dq_c``.
        qd: ``[..., N]``.
    Returns: ``[..., N, N]`` with ``C_ab = 1/2 sum_c (d_c M_ab + d_b M_ac - d_a M_cb) qd_c``
    (Christoffel form: ``Mdot - 2C`` is skew-symmetric).
    """
    t1 = torch.einsum("...cab,...c->...ab", dM, qd)
    t2 = torch.einsum("...bac,...c->...ab", dM, qd)
    t3 = torch.einsum("...acb,...c->...ab", dM, qd)
    return 0.5 * (t1 + t2 - t3)


class LagrangianPrior(nn.Module):
    """Base prior: subclasses implement :meth:`inertia` and :meth:`potential` (batched).

    Attributes:
        dof: number of generalised coordinates N.
    """

    def __init__(self, dof: int) -> None:
        super().__init__()
        if dof < 1:
            raise ValueError(f"dof must be >= 1, got {dof}")
        self.dof = int(dof)

    def inertia(self, q: Tensor) -> Tensor:  # pragma: no cover - abstract
        """M_0(q): ``[..., N] -> [..., N, N]`` symmetric positive definite."""
        raise NotImplementedError

    def potential(self, q: Tensor) -> Tensor:  # pragma: no cover - abstract
        """m_G(q): ``[..., N] -> [...]`` with ``m_G(0) = 0``, ``grad m_G(0) = 0``."""
        raise NotImplementedError

    # generic derived quantities (torch.func); subclasses may override in closed form
    def _flat(self, q: Tensor) -> tuple[Tensor, torch.Size]:
        return q.reshape(-1, self.dof), q.shape[:-1]

    def inertia_grad(self, q: Tensor) -> Tensor:
        """``dM_0[..., c, a, b] = dM_0ab/dq_c``: ``[..., N] -> [..., N, N, N]``."""
        qf, lead = self._flat(q)
        J = vmap(jacfwd(lambda x: self.inertia(x)))(qf)  # [B, a, b, c]
        # forward-mode AD of ops on 0-dim tensors and Python floats can come out in float64
        # for a float32 q: the derivative keeps q's dtype
        return J.permute(0, 3, 1, 2).reshape(*lead, self.dof, self.dof, self.dof).to(qf.dtype)

    def gravity(self, q: Tensor) -> Tensor:
        """g_0 = grad m_G: ``[..., N] -> [..., N]``."""
        qf, lead = self._flat(q)
        return vmap(jacrev(lambda x: self.potential(x)))(qf).reshape(*lead, self.dof).to(qf.dtype)

    def coriolis(self, q: Tensor, qd: Tensor) -> Tensor:
        """C_0(q, qd) (Christoffel form): ``[..., N] x 2 -> [..., N, N]``."""
        return christoffel_coriolis(self.inertia_grad(q), qd)

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """Prior torque mean ``m_tau = M_0 qdd + C_0 qd + g_0`` (eq. (18) applied to m_L): ``[..., N]``."""
        M = self.inertia(q)
        C = self.coriolis(q, qd)
        return (M @ qdd.unsqueeze(-1) + C @ qd.unsqueeze(-1)).squeeze(-1) + self.gravity(q)

    def kinetic_energy(self, q: Tensor, qd: Tensor) -> Tensor:
        """m_T = 1/2 qd^T M_0(q) qd: ``[..., N] x 2 -> [...]``."""
        return 0.5 * torch.einsum("...i,...ij,...j->...", qd, self.inertia(q), qd)


class ZeroPrior(LagrangianPrior):
    """No prior knowledge: ``M_0 = 0`` (allowed: the posterior adds the learned part), ``m_G = 0``."""

    def inertia(self, q: Tensor) -> Tensor:
        return torch.zeros(*q.shape, q.shape[-1], dtype=q.dtype, device=q.device) * q.unsqueeze(-1)

    def potential(self, q: Tensor) -> Tensor:
        return (q * 0.0).sum(-1)

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        return torch.zeros_like(q) + 0.0 * (qd + qdd)


class TwoLinkPrior(LagrangianPrior):
    """Closed-form planar two-link prior (paper 4 Sec. VI-A nominal model), parameters as buffers.

    The parameters ``[m1, m2, l1, l2, lc1, lc2, I1, I2, g]`` live in the buffer ``params`` so the
    prior round-trips through ``state_dict``. Gravity acts along +x (q = 0 is the equilibrium).
    """

    def __init__(self, params: PlanarTwoLinkParams | None = None, dtype: torch.dtype = torch.float64) -> None:
        super().__init__(2)
        p = params if params is not None else PlanarTwoLinkParams.point_masses()
        if p.gravity != "x":
            raise ValueError(f"params.gravity must be 'x' (equilibrium at q = 0, Assumption 3), got {p.gravity!r}")
        vals = [p.m1, p.m2, p.l1, p.l2, p.lc1, p.lc2, p.I1, p.I2, p.g]
        self.register_buffer("params", torch.tensor(vals, dtype=dtype))
        self._arm = PlanarTwoLink(p)

    @staticmethod
    def paper_nominal(dtype: torch.dtype = torch.float64, links: str = "point") -> "TwoLinkPrior":
        """Erroneous nominal model of Sec. VI-A: masses and lengths scaled by ``1 + (-1)^n / 2``
        (unit true masses and lengths, g = 10 along +x), link geometry read as ``links``
        (``"point"``, ``"rods"`` or ``"reference"``, see :func:`rehyb_torch.lagrangian.experiment.two_link_params`)."""
        from rehyb_torch.lagrangian.experiment import two_link_params

        s1, s2 = 0.5, 1.5
        return TwoLinkPrior(two_link_params(s1, s2, s1, s2, links), dtype)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # type: ignore[override]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        v = [float(x) for x in self.params.tolist()]
        self._arm = PlanarTwoLink(PlanarTwoLinkParams(*v, gravity="x"))

    def inertia(self, q: Tensor) -> Tensor:
        return self._arm.inertia(q)

    def potential(self, q: Tensor) -> Tensor:
        return self._arm.potential(q)

    def gravity(self, q: Tensor) -> Tensor:
        return self._arm.gravity(q)

    def coriolis(self, q: Tensor, qd: Tensor) -> Tensor:
        return self._arm.coriolis(q, qd)

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """Closed form ``M_0 qdd + C_0 qd + g_0`` with few tensor ops (1 kHz loops), ``[..., 2]``."""
        p = self._arm.p
        s2, c2 = torch.sin(q[..., 1]), torch.cos(q[..., 1])
        s1, s12 = torch.sin(q[..., 0]), torch.sin(q[..., 0] + q[..., 1])
        a, b = p.m2 * p.l1 * p.lc2, p.m2 * p.lc2**2 + p.I2
        m11 = p.m1 * p.lc1**2 + p.m2 * p.l1**2 + p.I1 + b + 2 * a * c2
        m12 = b + a * c2
        x1, x2, v1, v2 = qdd[..., 0], qdd[..., 1], qd[..., 0], qd[..., 1]
        h = -a * s2
        t1 = m11 * x1 + m12 * x2 + h * (v2 * v2 + 2 * v1 * v2) + p.g * ((p.m1 * p.lc1 + p.m2 * p.l1) * s1 + p.m2 * p.lc2 * s12)
        t2 = m12 * x1 + b * x2 - h * v1 * v1 + p.g * p.m2 * p.lc2 * s12
        return torch.stack([t1, t2], -1)
