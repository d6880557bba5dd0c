"""Stationary covariance functions.

:class:`SEARDKernel` is the squared-exponential kernel with automatic relevance determination,
paper 1 eq. (2)::

    k(x, x') = sigma_f^2 exp(-sum_i (x_i - x'_i)^2 / (2 l_i^2))

Hyperparameters are held through a log transform (``sigma_f = exp(raw)``, ``l_i = exp(raw_i)``),
so they are positive by construction and the analytic gradient of the log marginal likelihood
(paper 1 eq. (7)) is taken with respect to the log parameters.

:func:`se_ard_kernel` is the same kernel as a function of explicit hyperparameter tensors; the
module, the GP-SSM and Lyapunov functions of :mod:`rehyb_torch.stable` and the leaves of the
networked scheme all evaluate it. The LoG-GP keeps an in-place numpy copy of the same formula on
its hot path (``LoGGP._kmat`` / ``_kvec`` / ``_leaf_batch``), checked against this function by the
tests.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ._state import TransactionalLoad
from .constraints import Positive, register_constraint
from .numerics import check_positive

__all__ = ["SEARDKernel", "StationaryKernel", "scaled_sqdist", "se_ard_kernel"]

_DIFF_LIMIT = 1 << 20


def scaled_sqdist(z1: Tensor, z2: Tensor) -> Tensor:
    """Squared Euclidean distances between the rows of ``z1 [..., n, d]`` and ``z2 [..., m, d]``.

    Uses ``|a|^2 + |b|^2 - 2 a.b`` after centring both sets on the mean of ``z2`` (reduces
    cancellation), clamped at 0. Returns ``[..., n, m]``.
    """
    c = z2.mean(-2, keepdim=True)
    a = z1 - c
    b = z2 - c
    an = (a * a).sum(-1, keepdim=True)
    bn = (b * b).sum(-1, keepdim=True)
    if torch.is_grad_enabled():
        d2 = an + bn.transpose(-1, -2) - 2.0 * (a @ b.transpose(-1, -2))
        return d2.clamp_min(0.0)
    d2 = a @ b.transpose(-1, -2)
    d2.mul_(-2.0).add_(an).add_(bn.transpose(-1, -2))
    return d2.clamp_min_(0.0)



def se_ard_kernel(x1: Tensor, x2: Tensor, lengthscale: Tensor, signal_var: Tensor | float | None = None, *,
                  log_signal_var: Tensor | None = None, exact_diagonal: bool = False) -> Tensor:
    """Squared-exponential ARD kernel, paper 1 eq. (2) (paper 2 eq. (6))::

        k(x, x') = sigma_f^2 exp(-1/2 sum_i ((x_i - x'_i) / l_i)^2)

    Args:
        x1: ``[..., n, d]``; x2: ``[..., m, d]``.
        lengthscale: ``[..., d]`` length scales ``l`` (> 0; leading dimensions broadcast as a batch
            of hyperparameter sets).
        signal_var: ``sigma_f^2``, scalar or ``[...]``; or ``log_signal_var`` (``log sigma_f^2``)
            instead: exactly one of the two.
        exact_diagonal: squared distances by explicit differences for blocks of up to ``2^20``
            entries, so that ``k(x, x) = sigma_f^2`` exactly (needed by the 1e-14 regulariser of the
            noise-free GP-SSM); larger blocks, and ``False``, use the expansion
            ``|a|^2 + |b|^2 - 2 a.b`` centred on the mean of ``x2`` (:func:`scaled_sqdist`).

    Returns:
        ``[..., n, m]``. Outside autograd and without ``exact_diagonal`` the exponent
        ``a.b - |a|^2/2 - |b|^2/2 + log sigma_f^2`` is built in one buffer after a single GEMM and
        clamped at ``log sigma_f^2`` (so ``k <= sigma_f^2``).
    """
    if (signal_var is None) == (log_signal_var is None):
        raise ValueError("se_ard_kernel: give exactly one of signal_var and log_signal_var")
    ls = lengthscale.unsqueeze(-2)  # [..., 1, d]
    z1, z2 = x1 / ls, x2 / ls
    if signal_var is not None:
        signal_var = torch.as_tensor(signal_var, dtype=z1.dtype, device=z1.device)
    if exact_diagonal and z1.shape[-2] * z2.shape[-2] <= _DIFF_LIMIT:
        diff = z1.unsqueeze(-2) - z2.unsqueeze(-3)
        sq = (diff * diff).sum(-1)
    elif exact_diagonal or torch.is_grad_enabled():
        sq = scaled_sqdist(z1, z2)
    else:
        return _se_ard_inference(z1, z2, signal_var.log() if log_signal_var is None else log_signal_var)
    sf2 = log_signal_var.exp() if signal_var is None else signal_var
    return sf2[..., None, None] * torch.exp(-0.5 * sq)


def _se_ard_inference(z1: Tensor, z2: Tensor, log_sf2: Tensor) -> Tensor:
    """No-grad path of :func:`se_ard_kernel` on scaled inputs: one ``n x m`` buffer, 3 passes after the GEMM."""
    c = z2.mean(-2, keepdim=True)
    a = z1 - c
    b = z2 - c
    half_an = 0.5 * (a * a).sum(-1, keepdim=True)  # [..., n, 1]
    log_sf2 = log_sf2[..., None, None]
    row = log_sf2 - 0.5 * (b * b).sum(-1, keepdim=True).transpose(-1, -2)  # [..., 1, m]
    bt = b.transpose(-1, -2)
    if a.dim() == 2 and bt.dim() == 2 and row.dim() <= 2:
        K = torch.addmm(row.reshape(1, -1), a, bt)
    else:
        shape = np.broadcast_shapes(a.shape[:-2], bt.shape[:-2], row.shape[:-2])  # torch's first call imports sympy (~0.4 s)
        K = torch.baddbmm(
            row.expand(*shape, 1, bt.shape[-1]).reshape(-1, 1, bt.shape[-1]),
            a.expand(*shape, *a.shape[-2:]).reshape(-1, *a.shape[-2:]),
            bt.expand(*shape, *bt.shape[-2:]).reshape(-1, *bt.shape[-2:]),
        ).reshape(*shape, a.shape[-2], bt.shape[-1])
    K.sub_(half_an)
    torch.minimum(K, log_sf2, out=K)  # exponent <= log sf^2 (rounding guard, k <= sf^2)
    return K.exp_()


def _positive_broadcast(value: float | Sequence[float] | Tensor, name: str, shape: torch.Size) -> Tensor:
    """``value`` as a positive, finite float64 tensor broadcast to ``shape``; ``ValueError`` naming ``name``."""
    t = check_positive(torch.as_tensor(value, dtype=torch.float64).detach().cpu(), name)
    try:
        return t.broadcast_to(shape)
    except RuntimeError as e:
        raise ValueError(f"{name} must broadcast to shape {tuple(shape)}, got {tuple(t.shape)}") from e

class StationaryKernel(TransactionalLoad, nn.Module):
    """Interface of the kernels used by :class:`~rehyb_torch.gp.ExactGP`.

    A kernel maps ``x1 [..., n, d]`` and ``x2 [..., m, d]`` to ``[*batch, ..., n, m]``, has
    ``diag(x [..., n, d]) -> [*batch, ..., n]``, a ``batch_shape`` (one hyperparameter set per batch
    element, e.g. per output dimension), an ``input_dim``, and ``lml_gradient(X, K, W)`` returning,
    for each raw parameter, ``0.5 * sum(W * dK/d raw)`` (the trace term of paper 1 eq. (7)).
    """

    input_dim: int
    batch_shape: torch.Size

    def diag(self, x: Tensor) -> Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def lml_gradient(self, X: Tensor, K: Tensor, W: Tensor) -> dict[str, Tensor]:  # pragma: no cover
        raise NotImplementedError


class SEARDKernel(StationaryKernel):
    """Squared-exponential ARD kernel, paper 1 eq. (2), as an ``nn.Module``.

    Args:
        input_dim: input dimension ``d``.
        lengthscale: initial length scales ``l`` (scalar, ``[d]`` or ``[*batch, d]``), > 0.
        signal_std: initial signal standard deviation ``sigma_f`` (scalar or ``[*batch]``), > 0.
        batch_shape: shape of independent hyperparameter sets (``(p,)`` for ``p`` outputs).
        dtype, device: of the raw parameters.

    Attributes:
        raw_log_lengthscale: ``nn.Parameter [*batch, d]``, ``l = exp(raw)``.
        raw_log_signal_std: ``nn.Parameter [*batch]``, ``sigma_f = exp(raw)``.
    """

    def __init__(self, input_dim: int, lengthscale: float | Sequence[float] | Tensor = 1.0,
                 signal_std: float | Sequence[float] | Tensor = 1.0,
                 batch_shape: torch.Size | Sequence[int] = torch.Size(), dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        if not isinstance(input_dim, int) or input_dim < 1:
            raise ValueError(f"input_dim must be a positive int, got {input_dim!r}")
        self.input_dim = input_dim
        self.batch_shape = torch.Size(batch_shape)
        self.raw_log_lengthscale = nn.Parameter(torch.zeros(*self.batch_shape, input_dim, dtype=dtype, device=device))
        self.raw_log_signal_std = nn.Parameter(torch.zeros(self.batch_shape, dtype=dtype, device=device))
        register_constraint(self, "raw_log_lengthscale", Positive())
        register_constraint(self, "raw_log_signal_std", Positive())
        self.set_hyperparameters(lengthscale=lengthscale, signal_std=signal_std)

    # ------------------------------------------------------------------ hyperparameters
    @property
    def lengthscale(self) -> Tensor:
        """Length scales ``l``, shape ``[*batch, d]``."""
        return self.raw_log_lengthscale_constraint.transform(self.raw_log_lengthscale)

    @property
    def signal_std(self) -> Tensor:
        """Signal standard deviation ``sigma_f``, shape ``[*batch]``."""
        return self.raw_log_signal_std_constraint.transform(self.raw_log_signal_std)

    @lengthscale.setter
    def lengthscale(self, value: float | Sequence[float] | Tensor) -> None:
        self.set_hyperparameters(lengthscale=value)

    @signal_std.setter
    def signal_std(self, value: float | Sequence[float] | Tensor) -> None:
        self.set_hyperparameters(signal_std=value)

    def set_hyperparameters(self, lengthscale: float | Sequence[float] | Tensor | None = None,
                            signal_std: float | Sequence[float] | Tensor | None = None) -> None:
        """Set ``l`` (broadcast to ``[*batch, d]``) and/or ``sigma_f`` (broadcast to ``[*batch]``).

        Raises ``ValueError`` (and changes nothing) if a value is non-finite, <= 0 or of a shape that
        does not broadcast.
        """
        new_ls = None if lengthscale is None else _positive_broadcast(lengthscale, "lengthscale", self.raw_log_lengthscale.shape)
        new_sf = None if signal_std is None else _positive_broadcast(signal_std, "signal_std", self.raw_log_signal_std.shape)
        with torch.no_grad():
            if new_ls is not None:
                self.raw_log_lengthscale.copy_(self.raw_log_lengthscale_constraint.inverse_transform(new_ls))
            if new_sf is not None:
                self.raw_log_signal_std.copy_(self.raw_log_signal_std_constraint.inverse_transform(new_sf))

    # ------------------------------------------------------------------ evaluation
    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:
        """Kernel matrix ``k(x1, x2)``, eq. (2), by :func:`se_ard_kernel`.

        Args:
            x1: ``[n, d]`` (or ``[*batch, n, d]``); x2: ``[m, d]`` (or ``[*batch, m, d]``).

        Returns:
            ``[*batch, n, m]``.
        """
        if x1.shape[-1] != self.input_dim or x2.shape[-1] != self.input_dim:
            raise ValueError(
                f"kernel inputs must have last dimension d={self.input_dim}, got {tuple(x1.shape)} and {tuple(x2.shape)}"
            )
        return se_ard_kernel(
            x1, x2, self.lengthscale.to(x1.dtype), log_signal_var=(2.0 * self.raw_log_signal_std).to(x1.dtype)
        )

    def diag(self, x: Tensor) -> Tensor:
        """Prior variance ``k(x, x) = sigma_f^2``, shape ``[*batch, n]`` for ``x [n, d]``."""
        sf2 = (2.0 * self.raw_log_signal_std).exp().to(x.dtype)
        return sf2[..., None].expand(*self.batch_shape, x.shape[-2]) if self.batch_shape else sf2.expand(x.shape[-2])

    def max_variance(self) -> Tensor:
        """``max_{x, x'} k(x, x') = sigma_f^2``, shape ``[*batch]``."""
        return (2.0 * self.raw_log_signal_std).exp()

    # ------------------------------------------------------------------ eq. (7)
    def lml_gradient(self, X: Tensor, K: Tensor, W: Tensor) -> dict[str, Tensor]:
        """Trace term ``0.5 tr(W dK/d theta)`` of eq. (7) for the raw (log) parameters.

        With ``W = alpha alpha^T - (K + sigma^2 I)^{-1}``, eq. (7) reads
        ``d log p / d theta = 0.5 tr(W dK/d theta)``. For the SE-ARD kernel
        ``dK/d log sigma_f = 2 K`` and ``dK_ab / d log l_i = K_ab (x_ai - x_bi)^2 / l_i^2``; the
        latter contraction is done in ``O(n^2 d)`` via
        ``sum_ab M_ab (z_ai - z_bi)^2 = 2 sum_a z_ai^2 (M 1)_a - 2 sum_a z_ai (M z)_ai``
        with ``M = W * K`` (symmetric) and ``z = x / l``.

        Args:
            X: ``[n, d]`` training inputs; K: ``[*batch, n, n]`` noise-free Gram matrix;
            W: ``[*batch, n, n]`` symmetric; overwritten with ``W * K`` outside autograd.

        Returns:
            dict with ``raw_log_lengthscale [*batch, d]`` and ``raw_log_signal_std [*batch]``.
        """
        M = W.mul_(K) if not torch.is_grad_enabled() else W * K  # W is consumed (overwritten)
        g_sf = M.sum((-1, -2))  # 0.5 * sum(W * 2K)
        z = X / self.lengthscale.to(X.dtype).unsqueeze(-2)  # [*batch, n, d]
        rows = M.sum(-1)  # [*batch, n]
        Mz = M @ z  # [*batch, n, d]
        g_ls = ((z * z) * rows.unsqueeze(-1)).sum(-2) - (z * Mz).sum(-2)
        if not self.batch_shape:
            g_sf = g_sf.sum() if g_sf.dim() > 0 else g_sf
            g_ls = g_ls.reshape(-1, self.input_dim).sum(0)
        return {"raw_log_lengthscale": g_ls, "raw_log_signal_std": g_sf}

    # ------------------------------------------------------------------ Lipschitz constants
    def lipschitz_constant(self) -> Tensor:
        """Lipschitz constant ``L_k = sigma_f^2 exp(-1/2) / l_min`` of ``x -> k(x, x')``, ``[*batch]``
        (:func:`rehyb_torch.gp.bounds.kernel_lipschitz`)."""
        from .bounds import kernel_lipschitz

        return kernel_lipschitz(self.max_variance(), self.lengthscale)

    def derivative_kernel_bounds(self) -> tuple[Tensor, Tensor]:
        """``(sqrt_diag [*batch, d], lipschitz [*batch, d])`` of the derivative kernels
        (:func:`rehyb_torch.gp.bounds.derivative_kernel_bounds`)."""
        from .bounds import derivative_kernel_bounds

        return derivative_kernel_bounds(self.signal_std, self.lengthscale)

    def extra_repr(self) -> str:
        return f"input_dim={self.input_dim}, batch_shape={tuple(self.batch_shape)}"
