"""Numerical helpers for exact GP regression: Cholesky with bounded jitter escalation, input checks.

All solves in :mod:`rehyb_torch.gp` go through a Cholesky factor of the regularised Gram matrix
``K + sigma_on^2 I`` (paper 1, eqs. (3)-(5)); no explicit inverse is ever formed for prediction.
"""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import torch
from torch import Tensor

__all__ = ["psd_cholesky", "solve_cholesky", "pivot_condition", "default_max_condition", "NumericalWarning",
           "CholeskyError", "check_finite", "check_matrix", "check_positive", "default_jitter", "jitter_events"]

#: Number of :func:`psd_cholesky` calls, process-wide, that needed jitter beyond the regulariser.
jitter_events = 0


class CholeskyError(ValueError):
    """Raised when a matrix stays non positive definite after the bounded jitter escalation.

    Subclass of :class:`ValueError`, so ``except ValueError`` catches it.
    """


class NumericalWarning(RuntimeWarning):
    """Issued when a factorisation needed diagonal jitter (ill-conditioned or indefinite matrix)."""


def default_max_condition(dtype: torch.dtype) -> float:
    """Largest accepted condition bound of ``K + sigma^2 I``: ``1e12`` (float64), ``1e6`` (others).

    A solve with condition number ``kappa`` loses about ``log10(kappa)`` of the ``-log10(eps)``
    significant digits (16 in float64, 7 in float32), so these keep about 4 and 1 digits in the
    worst direction; typical GP problems (noise >= 1e-4 of the signal std, N <= 1e4) stay far
    below them.
    """
    return 1e12 if dtype == torch.float64 else 1e6


def pivot_condition(L: Tensor, diag: Tensor) -> Tensor:
    """Lower bound ``max_i A_ii / min_i L_ii^2`` on ``cond_2(A)`` from a Cholesky factor ``L L^T = A``.

    ``lambda_max(A) >= max_i A_ii`` and every pivot ``L_ii^2`` (a Schur complement of a leading
    block) is ``>= lambda_min(A)``, so the ratio never exceeds the true condition number; it is
    large exactly when a pivot collapses, as for duplicated inputs with a tiny noise, where the
    plain factor exists but a solve has no correct digits left. ``O(n)``.

    Args:
        L: ``[..., n, n]`` lower factor; diag: ``[..., n]`` the diagonal of ``A``.

    Returns:
        ``[...]`` the bound (``inf`` for a zero pivot).
    """
    piv = L.diagonal(dim1=-2, dim2=-1).square().amin(-1)
    return diag.amax(-1) / piv


def solve_cholesky(L: Tensor, R: Tensor) -> Tensor:
    """``(L L^T)^{-1} r`` for ``L [..., n, n]`` (lower) and ``R [..., n]``, by two triangular solves.

    Used instead of ``torch.cholesky_solve`` (LAPACK ``potrs``): the same flops, but ``potrs``
    with two or more threads collapses (10-60x slower) when another process keeps a core busy,
    and the two ``trsv`` calls are also faster on one thread (see ``rehyb_torch.threads``).
    """
    v = torch.linalg.solve_triangular(L, R.unsqueeze(-1), upper=False)
    return torch.linalg.solve_triangular(L.mT, v, upper=True).squeeze(-1)


def default_jitter(dtype: torch.dtype) -> float:
    """Initial relative jitter: ``1e-10`` for float64, ``1e-6`` for float32 / half precision."""
    return 1e-10 if dtype == torch.float64 else 1e-6


def psd_cholesky(A: Tensor, *, jitter: float | None = None, max_tries: int = 6, growth: float = 10.0,
                 name: str = "matrix", check_finite: bool = True, regulariser: float = 0.0,
                 warn: bool = False) -> tuple[Tensor, Tensor]:
    """Lower Cholesky factor of a (batch of) symmetric positive (semi-)definite matrices.

    The one Cholesky entry point of the package (exact GP, GP-SSM, Lyapunov functions). A fixed
    ``regulariser`` (e.g. the 1e-14 of paper 2) is always added to the diagonal first. Then the
    plain factorisation is tried. If it fails for any batch element, a diagonal jitter
    ``eps * mean(diag(A))`` is added with ``eps = jitter * growth**k``, ``k = 0 .. max_tries - 1``
    (bounded escalation; each try only touches the failing batch elements). If the matrix is still
    not positive definite, a :class:`CholeskyError` (a ``ValueError``) is raised that names the
    matrix size and an estimate of the smallest eigenvalue.

    Args:
        A: ``[..., n, n]`` symmetric matrix (only the lower triangle is read).
        jitter: initial relative jitter; default :func:`default_jitter` of ``A.dtype``.
        max_tries: number of jitter escalations after the plain attempt (bounded).
        growth: factor by which the jitter grows per try.
        name: name used in the error message.
        check_finite: scan ``A`` for NaN/inf first (``False``: only the factor's diagonal is
            checked, which any NaN in the lower triangle reaches).
        regulariser: absolute diagonal always added (>= 0, included in ``added``).
        warn: issue a :class:`NumericalWarning` naming ``name`` when jitter beyond the
            regulariser was needed (callers that report it themselves leave this off).

    Returns:
        ``(L, added)`` with ``L`` of shape ``[..., n, n]`` (lower triangular, ``L L^T = A + added I``)
        and ``added`` of shape ``[...]``: the absolute diagonal added per batch element
        (``regulariser`` plus the escalated jitter; 0 if none). Every escalation is counted in
        :data:`jitter_events`.
    """
    if A.dim() < 2 or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"{name}: expected a square matrix of shape [..., n, n], got {tuple(A.shape)}")
    if check_finite and not torch.isfinite(A).all():
        raise ValueError(f"{name}: contains NaN or inf entries (shape {tuple(A.shape)})")
    if not (regulariser >= 0.0 and math.isfinite(regulariser)):
        raise ValueError(f"regulariser must be finite and >= 0, got {regulariser!r}")
    n = A.shape[-1]
    batch = A.shape[:-2]
    added = torch.zeros(batch, dtype=A.dtype, device=A.device)
    if n == 0:
        return A.clone(), added
    if regulariser > 0.0:
        A = A + regulariser * torch.eye(n, dtype=A.dtype, device=A.device)
    L, info = torch.linalg.cholesky_ex(A)
    if not check_finite and not torch.isfinite(L.diagonal(dim1=-2, dim2=-1)).all():
        raise ValueError(f"{name}: contains NaN or inf entries (shape {tuple(A.shape)})")
    if not bool((info != 0).any()):
        return L, added + regulariser
    eps0 = default_jitter(A.dtype) if jitter is None else float(jitter)
    diag_mean = A.diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp_min(torch.finfo(A.dtype).tiny)
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    L = L.clone()
    failed = info != 0
    for k in range(max_tries):
        eps = eps0 * growth**k
        jit = eps * diag_mean  # [...]
        Aj = A + jit[..., None, None] * eye
        Lk, info_k = torch.linalg.cholesky_ex(Aj)
        newly_ok = failed & (info_k == 0)
        if bool(newly_ok.any()):
            L = torch.where(newly_ok[..., None, None], Lk, L)
            added = torch.where(newly_ok, jit, added)
        failed = failed & (info_k != 0)
        if not bool(failed.any()):
            global jitter_events
            jitter_events += 1
            if warn:
                warnings.warn(
                    f"{name} of size {n}x{n}: added diagonal jitter up to {float(added.max()):.1e} "
                    f"(beyond the regulariser {regulariser:.1e}); the matrix is not numerically positive definite",
                    NumericalWarning,
                    stacklevel=2,
                )
            return L, added + regulariser
    # Estimate the smallest eigenvalue of the failing elements for the error message.
    with torch.no_grad():
        sym = 0.5 * (A + A.transpose(-1, -2))
        lam_min = torch.linalg.eigvalsh(sym.to(torch.float64))[..., 0]
        worst = float(lam_min[failed].min()) if failed.dim() > 0 else float(lam_min)
    raise CholeskyError(f"{name} of size {n}x{n} (batch {tuple(batch)}) is not positive definite after "
                        f"{max_tries} jitter tries up to {eps0 * growth ** (max_tries - 1):.1e} x mean diagonal; "
                        f"smallest eigenvalue estimate {worst:.3e}")


def check_finite(x: Tensor, name: str) -> None:
    """Raise ``ValueError`` naming ``name`` if ``x`` holds NaN or inf."""
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf values (shape {tuple(x.shape)}); all entries must be finite")


def check_matrix(x: Tensor, name: str, cols: int | None = None, min_rows: int = 0) -> Tensor:
    """The input validator of the GP models: ``x`` must be a finite floating ``[n, cols]`` tensor
    with ``n >= min_rows``; otherwise ``ValueError`` naming ``name`` and the expected shape.

    Returns ``x`` unchanged (no copy, no dtype conversion)."""
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape [n, {cols if cols is not None else 'd'}], got {type(x).__name__}")
    if x.dim() != 2 or (cols is not None and x.shape[1] != cols):
        raise ValueError(f"{name} must have shape [n, {cols if cols is not None else 'd'}], got {tuple(x.shape)}")
    if x.shape[0] < min_rows:
        raise ValueError(f"{name} must have at least {min_rows} rows, got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating point tensor, got dtype {x.dtype}")
    check_finite(x, name)
    return x


def check_positive(value: Tensor | float | Sequence[float], name: str) -> Tensor:
    """Return ``value`` as a tensor after checking that all entries are finite and > 0."""
    t = torch.as_tensor(value, dtype=torch.float64) if not isinstance(value, Tensor) else value
    if not torch.isfinite(t).all() or not bool((t > 0).all()):
        raise ValueError(f"{name} must be finite and strictly positive, got {t.tolist() if t.numel() < 20 else t}")
    return t
