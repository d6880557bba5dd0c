"""Baselines for paper 4 Sec. VI: nominal model alone and independent GPs per joint.

* :class:`NominalModel`: the erroneous prior (Assumption 4) used directly.
* :class:`IndependentJointGP`: one exact GP per joint on the input ``x = (q, qd, qdd)`` (the
  approach of the paper's ref. [11] that it criticises: no coupling, no energy structure), here
  on the residual ``tau - m_tau`` of the same nominal model, with the torque noise fixed to the known
  value. Uses :class:`rehyb_torch.gp.ExactGP` (SE-ARD kernel, LML-fitted lengthscales and signal
  variance).

* :class:`DeLaNBaseline`: a Deep-Lagrangian-Network-style model (Cholesky-factor network for M,
  network potential), trained by gradient descent on the same data.

All expose ``predict_torque(q, qd, qdd)`` and ``inertia(q)`` like :class:`LagrangianGP`; for the
independent GP the inertia estimate is the (symmetrised) Jacobian ``d tau_hat / d qdd`` at
``qd = qdd = 0``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.func import jacrev, vmap

from rehyb_torch.gp import ExactGP, SEARDKernel
from rehyb_torch.gp.optim import minimise
from rehyb_torch.lagrangian.operators import lagrangian_operator
from rehyb_torch.lagrangian.priors import LagrangianPrior

try:  # contract name; fall back to the module while the GP core is still exporting it
    from rehyb_torch.gp import fit_hyperparameters  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover - depends on the GP core's export list
    from rehyb_torch.gp.optim import fit_hyperparameters

__all__ = ["NominalModel", "IndependentJointGP", "DeLaNBaseline"]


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


class DeLaNBaseline(nn.Module):
    """Deep-Lagrangian-Network-style baseline (Lutter et al. 2019 idea, own implementation).

    ``M(q) = L(q) L(q)^T + eps I`` with ``L = chol(M_0(q)) + tril(net_L(q))`` (diagonal kept
    positive through a softplus), ``V(q) = m_G(q) + v(q) - v(0) - grad v(0)^T q`` (equilibrium pinned as in
    Assumption 3). The torque is the Lagrangian operator of eq. (17) applied to ``T - V`` with
    ``torch.func``. The networks are fitted to the torque data by Adam (MSE), with all output layers
    zero-initialised, so an untrained model equals the nominal prior.

    Args:
        prior: nominal model (anchor of M and V).
        hidden: width of the two tanh hidden layers.
        eps: inertia floor ``eps I``.
        generator: seeds the weight initialisation.
    """

    def __init__(
        self, prior: LagrangianPrior, hidden: int = 32, eps: float = 1e-3, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64
    ) -> None:
        super().__init__()
        n = prior.dof
        self.dof, self.prior, self.eps = n, prior, float(eps)
        self.n_tril = n * (n + 1) // 2

        def mlp(out: int) -> nn.Sequential:
            net = nn.Sequential(nn.Linear(n, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, out)).to(dtype)
            with torch.no_grad():
                for layer in net:
                    if isinstance(layer, nn.Linear):
                        layer.weight.copy_(torch.randn(layer.weight.shape, generator=generator, dtype=dtype) / math.sqrt(layer.in_features))
                        layer.bias.zero_()
                net[-1].weight.zero_()
            return net

        self.net_L = mlp(self.n_tril)
        self.net_V = mlp(1)
        self.register_buffer("tril_idx", torch.tril_indices(n, n))

    def _inertia_single(self, q: Tensor) -> Tensor:
        n = self.dof
        L0 = torch.linalg.cholesky(self.prior.inertia(q))
        raw = torch.zeros(n, n, dtype=q.dtype, device=q.device).index_put((self.tril_idx[0], self.tril_idx[1]), self.net_L(q))
        Lm = L0 + torch.tril(raw, -1)
        d = torch.diagonal(L0) + torch.diagonal(raw)
        dpos = torch.nn.functional.softplus(d, beta=100.0)  # smooth positive diagonal, = d for d >> 0.01
        Lm = Lm - torch.diag(torch.diagonal(Lm)) + torch.diag(dpos)
        return Lm @ Lm.T + self.eps * torch.eye(n, dtype=q.dtype, device=q.device)

    def _potential_single(self, q: Tensor) -> Tensor:
        z = torch.zeros_like(q)
        v = lambda x: self.net_V(x).squeeze(-1)  # noqa: E731
        g0 = jacrev(v)(z)
        return self.prior.potential(q) + v(q) - v(z) - (g0 * q).sum()

    def _lagrangian(self, x: Tensor) -> Tensor:
        n = self.dof
        q, qd = x[:n], x[n:]
        return 0.5 * (qd @ self._inertia_single(q) @ qd) - self._potential_single(q)

    def predict_torque(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """eq. (17) on the network Lagrangian: ``[..., N] x 3 -> [..., N]``."""
        n = self.dof
        lead = q.shape[:-1]
        Z = torch.cat([q, qd], -1).reshape(-1, 2 * n)
        W = torch.cat([qd, qdd], -1).reshape(-1, 2 * n)
        tau = vmap(lambda z, w: lagrangian_operator(self._lagrangian, z, w))(Z, W)
        return tau.reshape(*lead, n)

    def inertia(self, q: Tensor) -> Tensor:
        """``[..., N] -> [..., N, N]`` (PD by construction)."""
        lead = q.shape[:-1]
        return vmap(self._inertia_single)(q.reshape(-1, self.dof)).reshape(*lead, self.dof, self.dof)

    def potential(self, q: Tensor) -> Tensor:
        lead = q.shape[:-1]
        return vmap(self._potential_single)(q.reshape(-1, self.dof)).reshape(lead)

    def fit(self, q: Tensor, qd: Tensor, qdd: Tensor, tau: Tensor, steps: int = 1500, lr: float = 3e-3, weight_decay: float = 1e-4) -> list[float]:
        """Adam on the torque MSE over ``[D, N]`` data; returns the loss history."""
        for nm, x in (("q", q), ("qd", qd), ("qdd", qdd), ("tau", tau)):
            if x.ndim != 2 or x.shape != q.shape or x.shape[-1] != self.dof or not torch.isfinite(x).all():
                raise ValueError(f"{nm} must be a finite [D, {self.dof}] tensor like q, got {tuple(x.shape)}")
        params = list(self.net_L.parameters()) + list(self.net_V.parameters())
        return minimise(params, lambda: ((self.predict_torque(q, qd, qdd) - tau) ** 2).mean(), "adam", steps, lr,
                        weight_decay=weight_decay)
