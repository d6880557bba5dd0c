"""Log marginal likelihood of an exact GP and its analytic gradient (paper 1 eqs. (3) and (7)).

With ``Kt = K + sigma_on^2 I = L L^T``, residuals ``r = y - m(X)`` and ``alpha = Kt^{-1} r``::

    log p(y | X, theta) = -1/2 r^T alpha - sum_i log L_ii - n/2 log(2 pi)                 (3)
    d log p / d theta_i = 1/2 tr((alpha alpha^T - Kt^{-1}) dKt/d theta_i)                (7)

Eq. (7) is written with ``Kt^{-1}`` (the paper's ``tilde K``); the inverse is formed once per
gradient evaluation by ``torch.cholesky_inverse`` from the same factor (needed for the trace), never
for prediction. Everything is batched over independent output dimensions ``[p, ...]``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["lml_from_factor", "lml_gradient_terms"]


def lml_from_factor(L: Tensor, alpha: Tensor, R: Tensor) -> Tensor:
    """Eq. (3) from a Cholesky factor.

    Args:
        L: ``[p, n, n]`` lower Cholesky factor of ``K + sigma^2 I``.
        alpha: ``[p, n]`` = ``(K + sigma^2 I)^{-1} r``.
        R: ``[p, n]`` residual targets ``y - m(X)``.

    Returns:
        ``[p]`` log marginal likelihood per output.
    """
    n = R.shape[-1]
    logdet_half = torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (R * alpha).sum(-1) - logdet_half - 0.5 * n * math.log(2.0 * math.pi)


def lml_gradient_terms(L: Tensor, alpha: Tensor) -> Tensor:
    """The matrix ``W = alpha alpha^T - (K + sigma^2 I)^{-1}`` of eq. (7), shape ``[p, n, n]``.

    ``d log p / d theta = 0.5 * sum(W * dKt/d theta)``; for the noise std held as
    ``sigma = exp(raw)``, ``dKt / d raw = 2 sigma^2 I`` so the gradient is ``sigma^2 tr(W)``.
    """
    W = torch.cholesky_inverse(L)
    if not W.is_contiguous() and W.mT.is_contiguous():
        # LAPACK returns column-major storage; the matrix is symmetric, so its transpose view is
        # the same matrix in row-major order (elementwise work below is then cache friendly).
        W = W.mT
    # W <- alpha alpha^T - Kinv in one fused pass
    return W.baddbmm_(alpha.unsqueeze(-1), alpha.unsqueeze(-2), beta=-1.0) if W.dim() == 3 else (
        torch.outer(alpha, alpha) - W
    )
