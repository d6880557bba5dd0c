"""Prior kernel blocks of the L-GP (paper 4, eqs. (9), (17)-(21)) for one hyperparameter set.

Equation numbers refer to "Physically Consistent Learning of Conservative Lagrangian Systems with
Gaussian Processes" (Evangelisti & Hirche, CDC 2022). The functions are pure: single points (batching
by :func:`torch.func.vmap`) and a :class:`KernelHypers` set. States are ``z = [q, qd]`` ``[2N]``, their
time derivatives ``w = [qd, qdd]`` ``[2N]``, and the observations are ordered
``[gamma_0 (1 + N, with gravity), tau_1, ..., tau_D]``.

The prior kernel is linear in ``S = Sigma_f^T Sigma_f``, ``sigma_G^2`` and ``S_U``:
:func:`kernel_basis` splits it into one-hot sets and :func:`basis_grams` evaluates the Gram of each
(one ``vmap`` per matrix group), so a hyperparameter step only recombines them.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor
from torch.func import jacfwd, jacrev, vmap

from rehyb_torch.lagrangian.operators import (
    elastic_kernel,
    gravity_kernel,
    kinetic_kernel,
    lagrangian_operator,
    torque_kernel,
)

__all__ = ["KernelHypers", "k_T", "k_V", "k_L", "potential_gamma_cov", "equilibrium_cov", "torque_gamma_cov",
           "joint_prior_cov", "kernel_basis", "basis_grams"]


class KernelHypers(NamedTuple):
    """One hyperparameter set of ``k_L = k_T + k_G + k_U`` (eq. (9)); a ``None`` coefficient drops its term.

    Fields (``N`` = dof):
        S: ``[N, N]`` ``Sigma_f^T Sigma_f`` of the kinetic kernel (eq. (31)), or a one-hot basis matrix.
        lamT: ``[N]`` diagonal of the kinetic metric ``Lambda_1``.
        sG2: ``[]`` gravity variance ``sigma_G^2`` (eq. (29)).
        lamG: ``[N]`` diagonal of the gravity metric ``Lambda_G``.
        SU: ``[N, N]`` elastic coefficient matrix (eq. (13), k = 0).
        lamU: ``[N]`` diagonal of the elastic metric.
    """

    S: Tensor | None = None
    lamT: Tensor | None = None
    sG2: Tensor | None = None
    lamG: Tensor | None = None
    SU: Tensor | None = None
    lamU: Tensor | None = None

    def detached(self) -> KernelHypers:
        """The same set cut from the autograd graph."""
        return KernelHypers(*(None if v is None else v.detach() for v in self))


def k_T(h: KernelHypers, z1: Tensor, z2: Tensor) -> Tensor:
    """k_T(z1, z2) of eq. (13), k = 1 (0 without ``S``): ``[2N] x 2 -> []``."""
    if h.S is None:
        return (z1 * z2 * 0.0).sum()
    return kinetic_kernel(z1, z2, h.S, h.lamT)


def k_V(h: KernelHypers, q1: Tensor, q2: Tensor) -> Tensor:
    """k_V = k_G + k_U (eqs. (29), (13) with k = 0): ``[N] x 2 -> []``."""
    out = (q1 * q2 * 0.0).sum()
    if h.sG2 is not None:
        out = out + gravity_kernel(q1, q2, h.sG2, h.lamG)
    if h.SU is not None:
        out = out + elastic_kernel(q1, q2, h.SU, h.lamU)
    return out


def k_L(h: KernelHypers, z1: Tensor, z2: Tensor) -> Tensor:
    """k_L = k_T + k_V (eq. (9); T and V are independent): ``[2N] x 2 -> []``."""
    n = z1.shape[-1] // 2
    return k_T(h, z1, z2) + k_V(h, z1[:n], z2[:n])


def potential_gamma_cov(h: KernelHypers, q: Tensor) -> Tensor:
    """Cov(V(q), gamma_0) = [k_V(q, 0), grad_{q'} k_V(q, q')|_{q'=0}], ``[N] -> [1 + N]`` (eq. (21a))."""
    z0 = torch.zeros_like(q)
    c = k_V(h, q, z0)
    g = jacfwd(lambda b: k_V(h, q, b))(z0)
    return torch.cat([c.reshape(1), g])


def equilibrium_cov(h: KernelHypers, n: int, like: Tensor) -> Tensor:
    """Equilibrium covariance K_0 of eq. (19), ``[1 + N, 1 + N]`` (dtype/device of ``like``)."""
    z0 = torch.zeros(n, dtype=like.dtype, device=like.device)
    c = k_V(h, z0, z0)
    ga = jacrev(lambda a: k_V(h, a, z0))(z0)
    gb = jacrev(lambda b: k_V(h, z0, b))(z0)
    H = jacrev(jacrev(lambda a, b: k_V(h, a, b), argnums=1), argnums=0)(z0, z0)  # [b, a]
    top = torch.cat([c.reshape(1, 1), gb.reshape(1, -1)], 1)
    bot = torch.cat([ga.reshape(-1, 1), H.transpose(0, 1)], 1)
    return torch.cat([top, bot], 0)


def torque_gamma_cov(h: KernelHypers, z: Tensor, w: Tensor) -> Tensor:
    """Cov(tau(z, w), gamma_0) = -L_z Cov(V(q), gamma_0): ``[2N] x 2 -> [N, 1 + N]``."""
    n = z.shape[-1] // 2
    return -lagrangian_operator(lambda zz: potential_gamma_cov(h, zz[:n]), z, w).transpose(0, 1)


def joint_prior_cov(h: KernelHypers, Z: Tensor, Wd: Tensor, gravity: bool) -> Tensor:
    """Noise-free joint covariance of ``[gamma_0; y]``, eqs. (19)-(21): ``Z, Wd [D, 2N] -> [M, M]``
    (``M = D N``, plus ``1 + N`` with ``gravity``)."""
    D, n2 = Z.shape
    n = n2 // 2
    kfun = lambda z1, w1, z2, w2: torque_kernel(lambda a, b: k_L(h, a, b), z1, w1, z2, w2)  # noqa: E731
    Kyy = vmap(vmap(kfun, in_dims=(None, None, 0, 0)), in_dims=(0, 0, None, None))(Z, Wd, Z, Wd)  # [D, D, N, N]
    Kyy = Kyy.permute(0, 2, 1, 3).reshape(D * n, D * n)
    if not gravity:
        return Kyy
    Ky0 = vmap(lambda z, w: torque_gamma_cov(h, z, w))(Z, Wd).reshape(D * n, n + 1)
    K0 = equilibrium_cov(h, n, Z)
    return torch.cat([torch.cat([K0, Ky0.T], 1), torch.cat([Ky0, Kyy], 1)], 0)


def kernel_basis(h: KernelHypers) -> tuple[list[Tensor], list[KernelHypers]]:
    """``k_L(h) = sum_p coefs[p] k_L(sets[p])``: the upper entries of ``S``, then ``sigma_G^2``, then
    the upper entries of ``S_U`` (the terms present in ``h``), each with a one-hot set that keeps the
    metric. Returns ``(coefs [P] of 0-dim tensors, sets [P])``."""
    coefs: list[Tensor] = []
    hs: list[KernelHypers] = []
    for key, lam in (("S", "lamT"), ("sG2", "lamG"), ("SU", "lamU")):
        c = getattr(h, key)
        if c is None:
            continue
        if c.ndim == 0:  # sigma_G^2
            coefs.append(c)
            hs.append(KernelHypers(**{key: torch.ones((), dtype=c.dtype, device=c.device), lam: getattr(h, lam)}))
            continue
        n = c.shape[0]
        for a in range(n):
            for b in range(a, n):
                E = torch.zeros(n, n, dtype=c.dtype, device=c.device)
                E[a, b] = E[b, a] = 1.0
                coefs.append(c[a, b])
                hs.append(KernelHypers(**{key: E, lam: getattr(h, lam)}))
    return coefs, hs


def basis_grams(hs: list[KernelHypers], Z: Tensor, Wd: Tensor, gravity: bool) -> Tensor:
    """:func:`joint_prior_cov` of every basis set, ``[P, M, M]``; consecutive sets of one matrix group
    (``S`` or ``SU`` entries) are evaluated in one ``vmap`` over their one-hot matrices."""
    out: list[Tensor] = []
    i = 0
    while i < len(hs):
        key = "S" if hs[i].S is not None else ("SU" if hs[i].SU is not None else None)
        if key is None:
            out.append(joint_prior_cov(hs[i], Z, Wd, gravity).unsqueeze(0))
            i += 1
            continue
        j = i
        while j < len(hs) and getattr(hs[j], key) is not None:
            j += 1
        Es = torch.stack([getattr(h, key) for h in hs[i:j]])
        base = hs[i]
        out.append(vmap(lambda E: joint_prior_cov(base._replace(**{key: E}), Z, Wd, gravity))(Es))
        i = j
    return torch.cat(out, 0)
