"""Baselines for paper 4 Sec. VI: nominal model alone and independent GPs per joint.

* :class:`NominalModel`: the erroneous prior (Assumption 4) used directly.
* :class:`IndependentJointGP`: one exact GP per joint on the input ``x = (q, qd, qdd)`` (the
  approach of the paper's ref. [11] that it criticises: no coupling, no energy structure), here
  on the residual ``tau - m_tau`` of the same nominal model, with the torque noise fixed to the known
  value. Uses :class:`rehyb_torch.gp.ExactGP` (SE-ARD kernel, LML-fitted lengthscales and signal
  variance).

Both expose ``predict_torque(q, qd, qdd)`` and ``inertia(q)`` like :class:`LagrangianGP`; for the
independent GP the inertia estimate is the (symmetrised) Jacobian ``d tau_hat / d qdd`` at
``qd = qdd = 0``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from rehyb_torch.gp import ExactGP, SEARDKernel
from rehyb_torch.lagrangian.priors import LagrangianPrior

try:  # contract name; fall back to the module while the GP core is still exporting it
    from rehyb_torch.gp import fit_hyperparameters  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover - depends on the GP core's export list
    from rehyb_torch.gp.optim import fit_hyperparameters

__all__ = ["NominalModel", "IndependentJointGP"]


class NominalModel(nn.Module):
    """The nominal (prior) model alone: ``tau = M_0 qdd + C_0 qd + g_0``."""

    def __init__(self, prior: LagrangianPrior) -> None:
        super().__init__()
        self.prior = prior

    def predict_torque(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """``[..., N] x 3 -> [..., N]``."""
        return self.prior.inverse_dynamics(q, qd, qdd)

    def inertia(self, q: Tensor) -> Tensor:
        """``[..., N] -> [..., N, N]``."""
        return self.prior.inertia(q)


class _PriorMean(nn.Module):
    def __init__(self, prior: LagrangianPrior) -> None:
        super().__init__()
        self.prior = prior

    def forward(self, X: Tensor) -> Tensor:
        n = self.prior.dof
        return self.prior.inverse_dynamics(X[..., :n], X[..., n : 2 * n], X[..., 2 * n :])


class IndependentJointGP(nn.Module):
    """Independent GP per joint on ``(q, qd, qdd)`` (paper 4 ref. [11] style), residual on a prior.

    Args:
        prior: nominal model providing the GP mean (use :class:`ZeroPrior` for a plain GP).
        noise_std: known torque noise (kept fixed during fitting).
        lengthscale: initial SE-ARD lengthscale (all 3N inputs).
    """

    def __init__(self, prior: LagrangianPrior, noise_std: float = 0.1, lengthscale: float = 1.0, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        n = prior.dof
        self.dof = n
        kern = SEARDKernel(3 * n, lengthscale=lengthscale, signal_std=1.0, batch_shape=torch.Size([n]), dtype=dtype)
        self.gp = ExactGP(3 * n, n, kernel=kern, noise_std=noise_std, mean=_PriorMean(prior), dtype=dtype)
        self.gp.raw_log_noise_std.requires_grad_(False)

    def set_data(self, q: Tensor, qd: Tensor, qdd: Tensor, tau: Tensor, fit_steps: int = 100) -> "IndependentJointGP":
        """Store ``[D, N]`` data and fit the hyperparameters by the LML (L-BFGS)."""
        X = torch.cat([q, qd, qdd], -1)
        self.gp.set_data(X, tau)
        if fit_steps > 0:
            fit_hyperparameters(self.gp, method="lbfgs", steps=fit_steps)
        return self

    def predict_torque(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """Posterior mean torque ``[..., N]``."""
        lead = q.shape[:-1]
        X = torch.cat([q, qd, qdd], -1).reshape(-1, 3 * self.dof)
        return self.gp.predict(X)[0].reshape(*lead, self.dof)

    def inertia(self, q: Tensor) -> Tensor:
        """Symmetrised ``d tau_hat / d qdd`` at ``qd = qdd = 0``: ``[..., N] -> [..., N, N]``."""
        n = self.dof
        lead = q.shape[:-1]
        qf = q.reshape(-1, n).detach()
        z = torch.zeros_like(qf)
        qdd = torch.zeros_like(qf, requires_grad=True)
        with torch.enable_grad():
            tau = self.predict_torque(qf, z, qdd)
            rows = [torch.autograd.grad(tau[:, a].sum(), qdd, retain_graph=a < n - 1)[0] for a in range(n)]
        J = torch.stack(rows, -2)  # [B, a, b] = d tau_a / d qdd_b
        return (0.5 * (J + J.transpose(-1, -2))).reshape(*lead, n, n).detach()
