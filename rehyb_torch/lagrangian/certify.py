"""Certification of the L-GP posterior (mixed into :class:`LagrangianGP`): Theorem 1's positive
definiteness of M_hat, deterministic (Weyl bound) and by Monte-Carlo over the posterior, and a dense-grid
check of lambda_min(M_hat).

Equation numbers refer to "Physically Consistent Learning of Conservative Lagrangian Systems with
Gaussian Processes" (Evangelisti & Hirche, CDC 2022). M_hat is linear in the torque posterior weights
(eqs. (26)-(27)), so each posterior draw only recomputes the weights and the closed form.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from rehyb_torch.lagrangian.posterior import PosteriorMixin
from rehyb_torch.threads import scoped

__all__ = ["CertifyMixin"]


class CertifyMixin(PosteriorMixin):
    """Theorem 1 checks on the posterior of :class:`PosteriorMixin`."""

    @torch.no_grad()
    def pd_lower_bound(self, q: Tensor, alpha: Tensor | None = None) -> Tensor:
        """Deterministic lower bound on ``lambda_N(M_hat(q))`` (Theorem 1 / eq. (38) with (35)):

        ``lambda_N(M_hat) >= lambda_N(M_0) + sum_i lambda_N(1/2 (N_1i + N_1i^T))`` (Weyl), so
        ``{q : bound > 0}`` is a certified positive-definiteness domain and
        ``delta_1(q) <= Pr{bound <= 0}``. ``q [..., N] -> [...]``. ``alpha`` optionally replaces the
        torque part of the posterior weights (``[D, N]``), for Monte-Carlo use.
        """
        qf, lead = self._query(q)
        f = self._fast_path()
        a = f.a if alpha is None else alpha
        S, lamT = self.S_T, f.lamT
        W = torch.stack(
            [S * (a.unsqueeze(-1) * self.Qdd.unsqueeze(-2)), S * (a.unsqueeze(-1) * self.Qd.unsqueeze(-2)), f.W[:, 2]], 1
        )
        d = self.Q.unsqueeze(0) - qf.unsqueeze(1)
        e = torch.exp(-(d * d * lamT).sum(-1))
        phi = (d * f.lam_qd).sum(-1)
        psi = (d * (lamT * a)).sum(-1)
        coef = torch.stack([e, -2.0 * e * phi, e * psi], -1)
        Ni = torch.einsum("bdk,dkxy->bdxy", coef, W)
        Hi = 0.5 * (Ni + Ni.transpose(-1, -2))
        lb = torch.linalg.eigvalsh(self.prior.inertia(qf))[..., 0] + torch.linalg.eigvalsh(Hi)[..., 0].sum(-1)
        return lb.reshape(lead)

    @torch.no_grad()
    def pd_violation_probability(self, q: Tensor, n_samples: int = 200, generator: torch.Generator | None = None) -> Tensor:
        """Monte-Carlo estimate of the Theorem 1 bound ``Pr{lambda_N(M_0) + sum_i lambda_N(H_1i) <= 0}``.

        The data randomness is resampled as ``y^(s) = tau_hat(X) + eps^(s)``,
        ``eps^(s) ~ N(0, Sigma)`` (eq. (20)); the posterior weights are linear in y.
        ``q [..., N] -> [...]`` in [0, 1].
        """
        self._require_data()
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        q = self._check_points("q", q)
        Ln = torch.linalg.cholesky(self.input_noise_covariance(self.Q, self.Qd, self.Qdd))  # [D, N, N]
        mean_tau = self.predict_torque(self.Q, self.Qd, self.Qdd)
        count = torch.zeros(q.shape[:-1], dtype=q.dtype, device=q.device)
        for _ in range(n_samples):
            eps = torch.randn(self.Q.shape, generator=generator, dtype=q.dtype, device=q.device)
            ys = mean_tau + (Ln @ eps.unsqueeze(-1)).squeeze(-1)
            count += (self.pd_lower_bound(q, self._weights_for_targets(ys[None])[0]) <= 0).to(q.dtype)
        return count / n_samples

    def _inertia_for_weights(self, q: Tensor, a: Tensor) -> Tensor:
        """``M_hat(q)`` for torque posterior weights ``a [S, D, N]`` (eqs. (26)-(27), linear in ``a``):
        ``q [B, N]`` -> ``[B, S, N, N]``."""
        f = self._fast_path()
        S, lamT = self.S_T, f.lamT
        d = self.Q.unsqueeze(0) - q.unsqueeze(1)  # [B, D, N]
        e = torch.exp(-(d * d * lamT).sum(-1))  # [B, D]
        phi = (d * f.lam_qd).sum(-1)
        psi = torch.einsum("bdn,sdn->bsd", d * lamT, a)
        A = torch.einsum("bd,sdx,dy->bsxy", e, a, self.Qdd)  # e S o (dx qdd^T)
        A = A - torch.einsum("bd,sdx,dy->bsxy", 2.0 * e * phi, a, self.Qd)  # - 2 e phi S o (dx qd^T)
        A = A + torch.einsum("bsd,dx,dy->bsxy", e.unsqueeze(1) * psi, self.Qd, self.Qd)  # e psi S o (qd qd^T)
        A = S * A
        return self.prior.inertia(q).unsqueeze(1) + 0.5 * (A + A.transpose(-1, -2))

    def _weights_for_targets(self, Y: Tensor) -> Tensor:
        """Torque posterior weights ``[S, D, N]`` for measured torques ``Y [S, D, N]`` (same inputs,
        hyperparameters and factor): ``K^{-1} [0; y - m_y]`` (eqs. (19)-(20))."""
        n = self.dof
        m0 = n + 1 if self.gravity_on else 0
        my = self.prior.inverse_dynamics(self.Q, self.Qd, self.Qdd)
        r = (Y - my).reshape(Y.shape[0], -1)
        r = torch.cat([torch.zeros(Y.shape[0], m0, dtype=Y.dtype, device=Y.device), r], -1)
        al = torch.cholesky_solve(r.T, self.chol).T
        return al[:, m0:].reshape(Y.shape[0], -1, n)

    @torch.no_grad()
    def data_predictive(self) -> tuple[Tensor, Tensor]:
        """Posterior predictive of the torque measurements at the training inputs (eqs. (19)-(20)):
        mean ``tau_hat(X)`` ``[D N]`` and covariance ``Sigma + K_f - K_f K^{-1} K_f`` ``[D N, D N]``
        (latent posterior conditioned on the data and gamma_0 = 0, plus the noise of eq. (20))."""
        self._require_data()
        m0 = self.dof + 1 if self.gravity_on else 0
        Z, Wd = self._stacked()
        Kf = self._kernel_matrix(Z, Wd)
        Sn = self._noise_matrix(self.Q, self.Qd)
        V = torch.linalg.solve_triangular(self.chol, Kf[:, m0:], upper=False)
        cov = Sn[m0:, m0:] + Kf[m0:, m0:] - V.T @ V
        mean = self.predict_torque(self.Q, self.Qd, self.Qdd).reshape(-1)
        return mean, 0.5 * (cov + cov.T)

    @torch.no_grad()
    @scoped()
    def pd_probability(
        self, q: Tensor, n_samples: int = 200, generator: torch.Generator | None = None, chunk: int = 1024
    ) -> tuple[float, Tensor]:
        """Monte-Carlo estimate of Theorem 1's ``Pr{M_hat(q) > 0} = 1 - delta_1(q)`` (eq. (36)).

        The randomness of M_hat is that of the data (the random vector beta of eqs. (33)-(35)): data
        sets are drawn from the posterior predictive at the training inputs,
        ``y^(s) ~ N(tau_hat(X), Sigma + K_f - K_f K^{-1} K_f)`` (latent posterior of eq. (19) plus the
        noise of eq. (20), conditioned on gamma_0 = 0), and ``M_hat^(s)`` is recomputed from each
        (it is linear in y). Returns ``(joint, pointwise)``: the fraction of draws whose ``M_hat`` is
        positive definite at *every* point of ``q [..., N]`` (a float), and the per-point
        fraction ``[...]``.
        """
        self._require_data()
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        q = self._check_points("q", q)
        qf, lead = self._flat(q, self.dof)
        n = self.dof
        mean, cov = self.data_predictive()
        Lc = self._cholesky(cov)
        eps = torch.randn(n_samples, mean.shape[0], generator=generator, dtype=q.dtype, device=q.device)
        Ys = (mean + eps @ Lc.T).reshape(n_samples, -1, n)
        a = self._weights_for_targets(Ys)
        pd = torch.cat([torch.linalg.eigvalsh(self._inertia_for_weights(c, a))[..., 0] > 0 for c in qf.split(chunk)])  # [B, S]
        joint = float(pd.all(0).to(q.dtype).mean())
        return joint, pd.to(q.dtype).mean(-1).reshape(lead)

    @torch.no_grad()
    @scoped()
    def min_eig_on_grid(self, lower: Sequence[float], upper: Sequence[float], n: int = 101) -> tuple[float, Tensor]:
        """Dense-grid check of ``lambda_min(M_hat)`` over the box ``[lower, upper]`` (``n`` points per axis).

        Returns ``(min over the grid, argmin q [N])``.
        """
        lo = torch.as_tensor(lower, dtype=self.raw_chol_T.dtype, device=self.raw_chol_T.device)
        hi = torch.as_tensor(upper, dtype=self.raw_chol_T.dtype, device=self.raw_chol_T.device)
        if lo.shape != (self.dof,) or hi.shape != (self.dof,) or not (hi > lo).all():
            raise ValueError(f"lower/upper must be length-{self.dof} with upper > lower")
        if n < 2:
            raise ValueError(f"n must be >= 2, got {n}")
        axes = [torch.linspace(float(a), float(b), n, dtype=lo.dtype, device=lo.device) for a, b in zip(lo, hi)]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, self.dof)
        ev = torch.cat([torch.linalg.eigvalsh(self.inertia(c))[:, 0] for c in grid.split(4096)])
        i = int(torch.argmin(ev))
        return float(ev[i]), grid[i]

