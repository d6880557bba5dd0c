"""Analytic (fast) query path of the L-GP: the closed forms of Lemma 1, eqs. (26)-(27), and eq. (40).

Equation numbers refer to "Physically Consistent Learning of Conservative Lagrangian Systems with
Gaussian Processes" (Evangelisti & Hirche, CDC 2022). :class:`FastPath` holds the query-independent
tensors, built once per posterior (:meth:`FastPath.build`); its methods give the posterior corrections
``Delta M_hat``, ``Delta V_hat`` and ``Delta tau_hat`` (the nominal prior's part is added by the model).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["FastPath", "FastGravity"]


@dataclass(frozen=True, eq=False)
class FastGravity:
    """Gravity part of :class:`FastPath` (eq. (40)); ``N`` = dof, ``D`` = number of data points.

    Fields:
        lamG: ``[N]`` diagonal of the gravity metric ``Lambda_G``.
        halfG: ``[N, 1]`` ``Lambda_G / 2`` as a column (exponent of ``k_G(0, q)`` by one matmul).
        lam_aG: ``[D, N]`` ``Lambda_G dx_i`` (``dx_i`` the torque posterior weights).
        sG2: ``[]`` ``sigma_G^2``.
        a0: ``[]`` posterior weight of ``V(0)`` in ``K^{-1} [0; Delta y]``.
        ag: ``[N]`` posterior weights of ``grad V(0)``.
        lamG_ag: ``[N]`` ``Lambda_G a_g``.
    """

    lamG: Tensor
    halfG: Tensor
    lam_aG: Tensor
    sG2: Tensor
    a0: Tensor
    ag: Tensor
    lamG_ag: Tensor


@dataclass(frozen=True, eq=False)
class FastPath:
    """Query-independent tensors of eqs. (26)-(27) and (40); ``N`` = dof, ``D`` = number of data points.

    Fields:
        Q: ``[D, N]`` training positions ``q_i`` (the model's buffer, not a copy).
        a: ``[D, N]`` torque posterior weights ``dx_i`` of Lemma 1.
        lamT: ``[N]`` diagonal of the kinetic metric ``Lambda_1``.
        lam_qd: ``[D, N]`` ``Lambda_1 qd_i``.
        lam_a: ``[D, N]`` ``Lambda_1 dx_i``.
        W: ``[D, 3, N, N]`` ``S o (dx_i qdd_i^T)``, ``S o (dx_i qd_i^T)``, ``S o (qd_i qd_i^T)``.
        F2: ``[D (N + 1), N^2]`` the symmetrised basis ``Fs_ik`` of :meth:`torque`, flattened.
        F2t: ``[N^2, D (N + 1)]`` its transpose (contiguous).
        Lmat: ``[N, 1]`` ``Lambda_1``, or ``[N, 2]`` ``[Lambda_1, Lambda_G / 2]`` with gravity
            (both exponents by one matmul).
        grav: the gravity part, ``None`` without a gravity GP.
    """

    Q: Tensor
    a: Tensor
    lamT: Tensor
    lam_qd: Tensor
    lam_a: Tensor
    W: Tensor
    F2: Tensor
    F2t: Tensor
    Lmat: Tensor
    grav: FastGravity | None

    @classmethod
    @torch.no_grad()
    def build(cls, alpha: Tensor, Q: Tensor, Qd: Tensor, Qdd: Tensor, S: Tensor, lamT: Tensor,
              gravity: tuple[Tensor, Tensor] | None) -> FastPath:
        """From the posterior weights ``alpha = K^{-1} [0; Delta y]`` ``[M]``, the data ``[D, N]``, the
        kinetic ``S [N, N]`` and ``lamT [N]``, and ``gravity = (lamG [N], sigma_G^2 [])`` or ``None``."""
        n = Q.shape[-1]
        m0 = n + 1 if gravity is not None else 0
        a = alpha[m0:].reshape(-1, n)  # delta x_i of Lemma 1, [D, N]
        W = torch.stack(
            [
                S * (a.unsqueeze(-1) * Qdd.unsqueeze(-2)),  # S o (dx_i qdd_i^T)
                S * (a.unsqueeze(-1) * Qd.unsqueeze(-2)),  # S o (dx_i qd_i^T)
                S * (Qd.unsqueeze(-1) * Qd.unsqueeze(-2)),  # S o (qd_i qd_i^T)
            ],
            1,
        )  # [D, 3, N, N]
        # eq. (27) is linear in d_i = q_i - q: N_1i = e_i (F_i0 + sum_c d_ic F_i,c+1) with
        # F_i0 = S o (dx qdd^T), F_i,c+1 = -2 (Lambda qd_i)_c S o (dx qd^T) + (Lambda dx_i)_c S o (qd qd^T)
        lam_qd, lam_a = lamT * Qd, lamT * a
        F = torch.cat(
            [W[:, :1], -2.0 * lam_qd[:, :, None, None] * W[:, 1:2] + lam_a[:, :, None, None] * W[:, 2:3]], 1
        )  # [D, N + 1, N, N]
        Fs = 0.5 * (F + F.transpose(-1, -2))
        F2 = Fs.reshape(-1, n * n).contiguous()
        grav = None
        Lmat = lamT.unsqueeze(-1)
        if gravity is not None:
            lamG, sG2 = gravity
            Lmat = torch.stack([lamT, 0.5 * lamG], -1)
            ag = alpha[1:m0]
            grav = FastGravity(lamG, (0.5 * lamG).unsqueeze(-1), lamG * a, sG2, alpha[0], ag, lamG * ag)
        return cls(Q, a, lamT, lam_qd, lam_a, W, F2, F2.T.contiguous(), Lmat, grav)

    def inertia(self, q: Tensor, with_grad: bool) -> tuple[Tensor, Tensor | None]:
        """Delta M_hat(q) = 1/2 sum_i (N_1i + N_1i^T), eqs. (26)-(27), and its q-derivative.

        ``N_1i = e_i [S o (dx_i qdd_i^T) - 2 phi_i S o (dx_i qd_i^T) + psi_i S o (qd_i qd_i^T)]`` with
        ``e_i = exp(-d_i^T Lambda d_i)``, ``d_i = q_i - q``, ``phi_i = d_i^T Lambda qd_i``,
        ``psi_i = d_i^T Lambda dx_i``. ``q [B, N]`` -> ``[B, N, N]``, ``[B, N, N, N]`` (``[b, c, x, y] = d/dq_c``).
        """
        d = self.Q.unsqueeze(0) - q.unsqueeze(1)  # [B, D, N]
        e = torch.exp(-(d * d * self.lamT).sum(-1))  # [B, D]
        phi = (d * self.lam_qd).sum(-1)
        psi = (d * self.lam_a).sum(-1)
        coef = torch.stack([e, -2.0 * e * phi, e * psi], -1)  # [B, D, 3]
        A = torch.einsum("bdk,dkxy->bxy", coef, self.W)
        dM = 0.5 * (A + A.transpose(-1, -2))
        if not with_grad:
            return dM, None
        de = 2.0 * e.unsqueeze(-1) * self.lamT * d  # [B, D, N]
        dcoef = torch.stack(
            [de, -2.0 * (de * phi.unsqueeze(-1) - e.unsqueeze(-1) * self.lam_qd), de * psi.unsqueeze(-1) - e.unsqueeze(-1) * self.lam_a],
            -1,
        )  # [B, D, N, 3]
        dA = torch.einsum("bdck,dkxy->bcxy", dcoef, self.W)
        return dM, 0.5 * (dA + dA.transpose(-1, -2))

    def potential(self, q: Tensor, with_grad: bool) -> tuple[Tensor, Tensor | None]:
        """Delta V_hat(q) of eq. (40) in closed form and its gradient: ``q [B, N]`` -> ``[B]``, ``[B, N]``.

        ``V_hat - m_G = sum_i k_G(q_i, q) dx_i^T Lambda_G (q - q_i) + k_G(0, q)(a_0 + a_g^T Lambda_G q)``
        where ``[a_0, a_g]`` are the gamma_0 components of ``K^{-1} [0; Delta y]``; 0 without gravity.
        """
        f = self.grav
        if f is None:
            z = torch.zeros(q.shape[0], dtype=q.dtype, device=q.device)
            return z, (torch.zeros_like(q) if with_grad else None)
        lamG = f.lamG
        d = self.Q.unsqueeze(0) - q.unsqueeze(1)  # q_i - q, [B, D, N]
        kG = f.sG2 * torch.exp(-0.5 * (d * d * lamG).sum(-1))  # [B, D]
        u = -(d * f.lam_aG).sum(-1)  # dx_i^T Lambda (q - q_i)
        k0 = f.sG2 * torch.exp(-0.5 * (q * q * lamG).sum(-1))  # [B]
        wv = f.a0 + (q * lamG * f.ag).sum(-1)
        V = (kG * u).sum(-1) + k0 * wv
        if not with_grad:
            return V, None
        g = torch.einsum("bd,bdn->bn", kG * u, lamG * d) + torch.einsum("bd,dn->bn", kG, f.lam_aG)
        g = g + k0.unsqueeze(-1) * (-(lamG * q) * wv.unsqueeze(-1) + lamG * f.ag)
        return V, g

    def torque(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """Single-pass eq. (42) correction ``L_{q,qd} (T_hat - m_T) - grad (V_hat - m_G)``, ``[B, N] x 3 -> [B, N]``.

        With ``f_i = [1, d_i]``, ``w_ik = e_i f_ik`` and the precomputed symmetric basis ``Fs`` of
        eqs. (26)-(27): ``Delta M = sum_ik w_ik Fs_ik``, ``dDelta M/dq_c = sum_ik 2 e_i (Lambda d_i)_c f_ik
        Fs_ik - sum_i e_i Fs_i,c+1``, so ``Delta tau = Delta M qdd + A qd - sum_i (sum_k w_ik qd^T Fs_ik qd)
        Lambda d_i + 1/2 sum_i e_i [qd^T Fs_i,c+1 qd]_c`` with ``A = sum_ik (2 (Lambda d_i . qd) w_ik -
        e_i [k > 0] qd_(k-1)) Fs_ik``. Everything is two matmuls against ``F2 = Fs [D (N+1), N^2]``.
        """
        B, n = q.shape
        D = self.Q.shape[0]
        d = self.Q - q.unsqueeze(1)  # [B, D, N]
        ex = torch.exp(-((d * d) @ self.Lmat))  # [B, D, 1 or 2]: kinetic and gravity exponents
        e = ex[..., :1]  # [B, D, 1]
        Ld = d * self.lamT
        w = torch.cat([e, e * d], -1)  # [B, D, N+1]
        Ldq = (Ld * qd.unsqueeze(1)).sum(-1, keepdim=True)  # [B, D, 1]
        alpha = 2.0 * Ldq * w - torch.cat([torch.zeros_like(e), e * qd.unsqueeze(1)], -1)
        MA = (torch.stack([w, alpha], 1).reshape(B, 2, -1) @ self.F2).reshape(B, 2, n, n)
        qq = (qd.unsqueeze(-1) * qd.unsqueeze(-2)).reshape(B, 1, n * n)
        qFq = (qq @ self.F2t).reshape(B, D, n + 1)
        sw = (w * qFq).sum(-1, keepdim=True)  # [B, D, 1]
        t = (MA[:, 0] @ qdd.unsqueeze(-1) + MA[:, 1] @ qd.unsqueeze(-1)).squeeze(-1)
        t = t + (0.5 * e * qFq[..., 1:] - sw * Ld).sum(1)
        f = self.grav
        if f is not None:
            lamG = f.lamG
            kG = f.sG2 * ex[..., 1:]  # [B, D, 1]
            u = (d * f.lam_aG).sum(-1, keepdim=True)  # -dx_i^T Lambda (q - q_i)
            k0 = f.sG2 * torch.exp(-((q * q) @ f.halfG))  # [B, 1]
            wv = f.a0 + q @ f.lamG_ag.unsqueeze(-1)  # [B, 1]
            t = t + (kG * (f.lam_aG - u * (d * lamG))).sum(1) + k0 * (f.lamG_ag - (lamG * q) * wv)
        return t
