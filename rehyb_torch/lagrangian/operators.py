"""Energy kernels and the Lagrangian-differential operator of the L-GP (paper 4).

Equation numbers refer to "Physically Consistent Learning of Conservative Lagrangian Systems with Gaussian Processes" (Evangelisti & Hirche, CDC 2022).

All kernels here are *pure* functions of single points (no batch dimension); batching over data
pairs is done by the caller with :func:`torch.func.vmap`. A state is ``z = [q, qd]`` of shape
``[2N]`` and its time derivative ``w = [qd, qdd]`` of shape ``[2N]``.

* :func:`kinetic_kernel` is eq. (13) with k = 1 and the Cholesky matrix kernel of eqs. (14)-(15)
  whose entries are metric kernels, eqs. (29)-(31):
  ``Theta_1(q, q') = R^T R = exp(-d^T Lambda_1 d) Sigma_f^T Sigma_f`` with ``d = q - q'``
  (the product of two entries ``sigma^2 exp(-1/2 d^T Lambda d)`` gives the full exponent).
* :func:`gravity_kernel` is the metric kernel of eq. (29) for G, eq. (11a).
* :func:`elastic_kernel` is eq. (13) with k = 0 for U, eqs. (11b), (16a).
* :func:`lagrangian_operator` is eq. (17): ``L f = d/dt grad_qd f - grad_q f`` evaluated along
  ``zdot = w``, implemented as a forward-over-forward derivative (``jvp`` of ``jacfwd``; for the
  small state dimension 2N this is about 5x faster than ``jacrev`` under ``vmap``, same values).
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor
from torch.func import jacfwd, jvp

__all__ = ["kinetic_kernel", "gravity_kernel", "elastic_kernel", "lagrangian_operator", "torque_kernel"]


def kinetic_kernel(z1: Tensor, z2: Tensor, S: Tensor, lam: Tensor) -> Tensor:
    """k_T of eqs. (13)-(16b): ``1/4 (qd o qd')^T Theta_1(q, q') (qd o qd')``.

    Args:
        z1, z2: states ``[2N]`` (``[q, qd]``).
        S: ``[N, N]`` PSD matrix ``Sigma_f^T Sigma_f`` (eq. (31), upper-triangular Sigma_f).
        lam: ``[N]`` diagonal of the metric ``Lambda_1 = Sigma_d^{-1}`` (eq. (31)).
    Returns: scalar.
    """
    n = z1.shape[-1] // 2
    a = 0.5 * (z1[n:] * z2[n:])  # constants kept on non-0-dim tensors (torch.func dtype promotion)
    d = z1[:n] - z2[:n]
    return (a @ (S @ a)) * torch.exp(-(d * d * lam).sum())


def gravity_kernel(q1: Tensor, q2: Tensor, sigma2: Tensor, lam: Tensor) -> Tensor:
    """k_G of eq. (29): ``sigma_G^2 exp(-1/2 d^T Lambda_G d)``; ``q1, q2 [N]``, ``lam [N]`` -> scalar."""
    d = q1 - q2
    return sigma2 * torch.exp(-(d * d * (0.5 * lam)).sum())


def elastic_kernel(q1: Tensor, q2: Tensor, S: Tensor, lam: Tensor) -> Tensor:
    """k_U of eqs. (13), (16a) (k = 0): ``1/4 (q o q')^T Theta_0(q, q') (q o q')``; scalar."""
    a = 0.5 * (q1 * q2)
    d = q1 - q2
    return (a @ (S @ a)) * torch.exp(-(d * d * lam).sum())


def lagrangian_operator(f: Callable[[Tensor], Tensor], z: Tensor, w: Tensor) -> Tensor:
    """Apply eq. (17), ``L_{q,qd}(qd, qdd) = (grad_qd^T qdd + grad_q^T qd) grad_qd - grad_q``.

    Args:
        f: function of the state ``z [2N]`` returning a tensor of shape ``[*out]``.
        z: state ``[2N]`` = ``[q, qd]``.
        w: its time derivative ``[2N]`` = ``[qd, qdd]``.
    Returns: ``[*out, N]``: ``d/dt grad_qd f - grad_q f`` (the generalised force of ``f``).
    """
    n = z.shape[-1] // 2
    g, dg = jvp(jacfwd(f), (z,), (w,))
    return dg[..., n:] - g[..., :n]


def torque_kernel(
    kernel: Callable[[Tensor, Tensor], Tensor], z1: Tensor, w1: Tensor, z2: Tensor, w2: Tensor
) -> Tensor:
    """Torque kernel of eq. (18): ``K_tau = L_z L_{z'}^T k_L(z, z')``, shape ``[N, N]``.

    ``K_tau[a, b] = Cov(tau_a(z1, w1), tau_b(z2, w2))`` for a Lagrangian prior with kernel
    ``kernel(z1, z2)``.
    """

    def inner(za: Tensor) -> Tensor:  # [N] : L_{z'} k(za, .) at (z2, w2)
        return lagrangian_operator(lambda zb: kernel(za, zb), z2, w2)

    return lagrangian_operator(inner, z1, w1).transpose(-1, -2)
