"""Heteroscedastic torque-noise model of the L-GP, eqs. (22)-(23) (mixed into :class:`LagrangianGP`).

Equation numbers refer to "Physically Consistent Learning of Conservative Lagrangian Systems with
Gaussian Processes" (Evangelisti & Hirche, CDC 2022).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.func import jacfwd, jacrev, vmap

from rehyb_torch.lagrangian.kernels import kernel_basis
from rehyb_torch.lagrangian.operators import kinetic_kernel, torque_kernel

__all__ = ["NoiseMixin"]


class NoiseMixin:
    """Noise covariance of the torque observations. Uses the host's (:class:`LagrangianGP`) ``prior``,
    ``gravity_on``, ``noise_compensation``, noise buffers, ``Qdd``, ``S_T``, ``lam_T``, ``log_ls_T``,
    ``_hyper()`` and ``_vel_cache``."""

    def input_noise_covariance(self, q: Tensor, qd: Tensor, qdd: Tensor | None = None) -> Tensor:
        """Heteroscedastic torque-noise covariance of eqs. (22)-(23), ``[D, N, N]``.

        ``Sigma = Sigma_eps + Sigma_alpha~ + Sigma_omega~`` with
        ``Sigma_alpha~ = M_0 Sigma_alpha M_0 + (inertia-GP part)``. With ``"paper"`` the GP part is
        eq. (23) verbatim, ``(1 - I) o Sigma_alpha o Theta_1ii + diag(Theta_1ii sigma_alpha)``; with
        ``"exact"`` it is the variance of ``Delta M alpha`` implied by the kinetic kernel (13)
        (``Var[M_nn] = Theta_nn``, ``Var[M_nm] = Theta_nm / 2``):
        ``1/2 Theta_1ii o Sigma_alpha + 1/2 diag(Theta_1ii sigma_alpha)``.
        ``Sigma_omega~ = J_0 Sigma_omega J_0^T + (GP part)`` with the prior Jacobian
        ``J_0 = d m_tau / d qd`` (the C_0 term of eq. (23), first order in the velocity noise).
        The GP part is the variance of ``Delta J omega``, ``Delta J = d (tau - m_tau) / d qd``, that the
        kinetic kernel implies: ``E[Delta J Sigma_omega Delta J^T]_ab = sum_kl Sigma_omega,kl
        d^2 K_tau,ab / d qd_k d qd'_l`` at ``qd = qd' = qd_i`` (both velocity slots of the operator
        (17), :meth:`velocity_noise_gp_term`). With ``"exact"`` the full matrix is used; with ``"paper"``
        eq. (23)'s diagonal form ``diag(Gamma sigma_omega)`` with ``Gamma_ak = Var[Delta J_ak]``.
        Shapes: ``q, qd, qdd [D, N]`` -> ``[D, N, N]`` (``qdd``, the measured accelerations that
        enter the operator's time derivative, only matters for the velocity term; default 0).
        """
        D, n = q.shape
        eye = torch.eye(n, dtype=q.dtype, device=q.device)
        out = torch.diag(self.torque_noise_std**2).expand(D, n, n).clone()
        if self.noise_compensation is None:
            return out
        sa = self.accel_noise_std**2  # [N] variances
        Sa = torch.diag(sa)
        M0 = self.prior.inertia(q)
        out = out + M0 @ Sa @ M0
        Th = self.S_T  # Theta_1(q_i, q_i) = exp(0) Sigma_f^2
        if self.noise_compensation == "paper":
            out = out + ((1 - eye) * Sa * Th + torch.diag(Th @ sa)).expand(D, n, n)
        else:
            out = out + (0.5 * Th * Sa + 0.5 * torch.diag(Th @ sa)).expand(D, n, n)
        sw = self.vel_noise_std**2
        if bool((sw > 0).any()):
            zero = torch.zeros_like(qd)
            J = vmap(jacrev(lambda a, b, c: self.prior.inverse_dynamics(a, b, c), argnums=1))(q, qd, zero)
            out = out + J @ torch.diag(sw) @ J.transpose(-1, -2)
            G = self.velocity_noise_gp_term(q, qd, torch.zeros_like(qd) if qdd is None else qdd)  # [D, N, N, N, N]
            if self.noise_compensation == "paper":
                gam = torch.diagonal(torch.diagonal(G, dim1=1, dim2=2), dim1=1, dim2=2)  # Gamma [D, N(a), N(k)]
                out = out + torch.diag_embed((gam * sw).sum(-1))
            else:
                out = out + torch.einsum("dabkl,kl->dab", G, torch.diag(sw))
        return out

    def velocity_noise_gp_term(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """Second velocity derivatives of the torque kernel, ``[D, N, N, N, N]`` (index ``[i, a, b, k, l]``):

        ``E[Delta J_ak Delta J_bl] = d^2 / (d v_k d v'_l) K_tau,ab((q, v), (v, qdd); (q, v'), (v', qdd))`` at
        ``v = v' = qd_i`` with the kinetic kernel of eqs. (13)-(16b) (the potential does not depend on
        ``qd``); it gives the GP part of ``Sigma_omega~`` in eq. (23). ``q, qd, qdd [D, N]``.
        """
        # linear in S = Sigma_f^T Sigma_f: one derivative evaluation per one-hot basis matrix, cached
        # per inputs and metric (fit() then only recombines), times the differentiable coefficients
        coefs, hs = kernel_basis(self._hyper())
        sel = [i for i, hh in enumerate(hs) if hh.S is not None]
        key = tuple(t.detach().clone() for t in (q, qd, qdd, self.log_ls_T))
        cache = self._vel_cache
        if cache is not None and len(cache[0]) == len(key) and all(
            a.shape == b.shape and torch.equal(a, b) for a, b in zip(cache[0], key)
        ):
            B = cache[1]
        else:
            lamT = self.lam_T.detach()

            def K(v1: Tensor, v2: Tensor, qq: Tensor, aa: Tensor, E: Tensor) -> Tensor:
                def kt(a: Tensor, b: Tensor) -> Tensor:
                    return kinetic_kernel(a, b, E, lamT)

                return torque_kernel(kt, torch.cat([qq, v1]), torch.cat([v1, aa]), torch.cat([qq, v2]), torch.cat([v2, aa]))

            d2 = jacfwd(jacfwd(K, argnums=0), argnums=1)  # [a, b, k, l]
            with torch.no_grad():
                Es = torch.stack([hs[i].S.detach() for i in sel])
                B = vmap(lambda E: vmap(lambda qq, vv, aa: d2(vv, vv, qq, aa, E))(q, qd, qdd))(Es)
            self._vel_cache = (key, B)
        return torch.einsum("p,pdabkl->dabkl", torch.stack([coefs[i] for i in sel]), B)

    def _noise_matrix(self, Q: Tensor, Qd: Tensor) -> Tensor:
        """Block-diagonal noise covariance of ``[gamma_0; y]`` (``gamma_0`` is noise-free), ``[M, M]``."""
        D, n = Q.shape
        blocks = self.input_noise_covariance(Q, Qd, self.Qdd if self.Qdd.shape == Q.shape else None)  # [D, N, N]
        Sy = torch.block_diag(*blocks) if D > 0 else torch.zeros(0, 0, dtype=Q.dtype)
        m0 = n + 1 if self.gravity_on else 0
        if m0:
            Sy = torch.block_diag(torch.zeros(m0, m0, dtype=Q.dtype, device=Q.device), Sy)
        return Sy
