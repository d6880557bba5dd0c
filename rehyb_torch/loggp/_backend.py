"""Per-leaf linear algebra for the LoG-GP, in two interchangeable backends.

* :class:`NumpyBackend` (CPU): works on zero-copy numpy views of the module's torch buffers
  (``tensor.numpy()`` shares memory) and calls BLAS ``?trsv``/``?trsm`` on sub-blocks of the
  preallocated slots without copying (:mod:`rehyb_torch.loggp._blas`).
* :class:`TorchBackend` (any device): the same operations with torch ops on the buffers.

Both expose the same small API, so the model code (:mod:`rehyb_torch.loggp.store`, ``.tree``,
``.split``, ``.hyper``, ``.aggregate``) is written once; tests check that both give the same results.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.linalg
import torch

from rehyb_torch.threads import (
    BlasThreadLimit,  # the one place that scopes thread pools
)

from . import _blas

__all__ = ["BlasThreadLimit", "NumpyBackend", "TorchBackend"]


class NumpyBackend:
    """numpy/BLAS backend on CPU views of the buffers."""

    is_numpy = True
    xp: Any = np

    def __init__(self, arrays: dict[str, np.ndarray]) -> None:
        self.a = arrays
        L = arrays["L"]
        self.double = L.dtype == np.float64
        self.nb = L.shape[-1]
        self.p = L.shape[1]
        self.itemsize = L.itemsize
        self.l_base = L.ctypes.data
        self.slot_stride = self.p * self.nb * self.nb * self.itemsize
        self.out_stride = self.nb * self.nb * self.itemsize
        self.dtype = L.dtype
        self.torch_dtype = torch.float64 if self.double else torch.float32  # of the buffers
        self.sq_safe = float(np.finfo(L.dtype).max) / 8  # see StoreMixin._sq_overflow
        self.fast = _blas.AVAILABLE and L.flags["C_CONTIGUOUS"]
        self.tril_ones = np.tril(np.ones((self.nb, self.nb), dtype=L.dtype))

    # ---- construction helpers -------------------------------------------------------------
    def asarray(self, x: Any) -> np.ndarray:
        return np.asarray(x, dtype=self.dtype)

    def zeros(self, *shape: int) -> np.ndarray:
        return np.zeros(shape, dtype=self.dtype)

    def eye(self, n: int) -> np.ndarray:
        return np.eye(n, dtype=self.dtype)

    def copy(self, a: np.ndarray) -> np.ndarray:
        return a.copy()

    def clamp_min(self, a: np.ndarray, lo: float) -> np.ndarray:
        return np.maximum(a, lo)

    # the ufunc reductions directly: the same results as a.max(0) / a.min(0) / a.mean(0)
    # (which add Python-level wrappers around them), cheaper on the rarely run split path
    def colmax(self, a: np.ndarray) -> np.ndarray:
        return np.maximum.reduce(a, axis=0)

    def colmean(self, a: np.ndarray) -> np.ndarray:
        return np.add.reduce(a, axis=0) / a.shape[0]

    def clip(self, a: np.ndarray, lo: float, hi: float) -> np.ndarray:
        return np.clip(a, lo, hi)

    def clamp_max_(self, a: np.ndarray, hi: float) -> np.ndarray:
        return np.minimum(a, hi, out=a)

    def colmin(self, a: np.ndarray) -> np.ndarray:
        return np.minimum.reduce(a, axis=0)

    def add_diag_(self, a: np.ndarray, c: float) -> None:
        a.flat[:: a.shape[0] + 1] += c

    def all_finite(self, a: np.ndarray) -> bool:
        # one reduction in the common case; NaN/inf propagate into the sum (an overflowing sum of
        # finite values falls through to the exact test)
        if math.isfinite(float(a.sum())):
            return True
        return bool(np.isfinite(a).all())

    def to_torch(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a))

    # ---- triangular solves with the leading n x n block of slot (s, i) ----------------------
    def solve(self, s: int, i: int, n: int, b: np.ndarray) -> np.ndarray:
        """``L_{s,i}[:n,:n]^{-1} b`` for ``b`` ``[n]`` (returns a new array)."""
        v = np.array(b, dtype=self.dtype, copy=True, order="C")
        if n == 0:
            return v
        if self.fast:
            _blas.trsv_lower(self.l_base + s * self.slot_stride + i * self.out_stride, self.nb, n, v, self.double)
            return v
        return scipy.linalg.solve_triangular(self.a["L"][s, i, :n, :n], v, lower=True, check_finite=False)

    def solve_all(self, s: int, n: int, K: np.ndarray) -> np.ndarray:
        """Row ``i`` of ``K`` ``[p, n]`` solved with ``L_{s,i}[:n,:n]``, in place if ``K`` is a
        C-contiguous float array (as made by the kernel evaluation); returns ``V [p, n]``."""
        if not (K.flags["C_CONTIGUOUS"] and K.dtype == self.dtype):
            K = np.ascontiguousarray(K, dtype=self.dtype)
        if not self.fast:
            for i in range(K.shape[0]):
                K[i] = scipy.linalg.solve_triangular(self.a["L"][s, i, :n, :n], K[i], lower=True, check_finite=False)
            return K
        base = self.l_base + s * self.slot_stride
        kp = K.ctypes.data
        row = n * self.itemsize
        for i in range(K.shape[0]):
            _blas.trsv_lower_ptr(base + i * self.out_stride, self.nb, n, kp + i * row, self.double)
        return K

    def maximum(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.maximum(a, b)

    def solve_leaves_(self, slots: list[int], counts: list[int], R: np.ndarray) -> None:
        """In place on the C-contiguous ``R [m, p, n_max]``: row ``R[j, i, :n_j]`` becomes
        ``L_{s_j, i}[:n_j, :n_j]^{-1} R[j, i, :n_j]`` (entries from ``n_j`` on are untouched)."""
        _m, p, nmax = R.shape
        if not (self.fast and R.flags["C_CONTIGUOUS"] and R.dtype == self.dtype):
            for j, (s, n) in enumerate(zip(slots, counts)):
                for i in range(p):
                    if n:
                        R[j, i, :n] = scipy.linalg.solve_triangular(self.a["L"][s, i, :n, :n], R[j, i, :n], lower=True, check_finite=False)
            return
        rp = R.ctypes.data
        row = nmax * self.itemsize
        base, ss, os_, nb, dbl = self.l_base, self.slot_stride, self.out_stride, self.nb, self.double
        trsv = _blas.trsv_lower_ptr
        for j, (s, n) in enumerate(zip(slots, counts)):
            if n:
                for i in range(p):
                    trsv(base + s * ss + i * os_, nb, n, rp + (j * p + i) * row, dbl)

    def solve_rows_(self, s: int, i: int, n: int, B: np.ndarray) -> None:
        """In-place :meth:`solve_rows` on a C-contiguous ``B`` ``[m, n]``."""
        if self.fast and B.flags["C_CONTIGUOUS"] and B.dtype == self.dtype:
            if n and B.shape[0]:
                _blas.trsm_lower(self.l_base + s * self.slot_stride + i * self.out_stride, self.nb, n, B, self.double)
        else:
            B[...] = self.solve_rows(s, i, n, B)

    def solve_rows(self, s: int, i: int, n: int, B: np.ndarray) -> np.ndarray:
        """``(L_{s,i}[:n,:n]^{-1} B^T)^T`` for ``B`` ``[m, n]`` (returns a new ``[m, n]`` array)."""
        V = np.array(B, dtype=self.dtype, copy=True, order="C")
        if n == 0 or V.shape[0] == 0:
            return V
        if self.fast:
            _blas.trsm_lower(self.l_base + s * self.slot_stride + i * self.out_stride, self.nb, n, V, self.double)
            return V
        return scipy.linalg.solve_triangular(self.a["L"][s, i, :n, :n], V.T, lower=True, check_finite=False).T

    def solve_t(self, s: int, i: int, n: int, b: np.ndarray) -> np.ndarray:
        """``L_{s,i}[:n,:n]^{-T} b`` for ``b`` ``[n]`` (returns a new array)."""
        v = np.array(b, dtype=self.dtype, copy=True, order="C")
        if n == 0:
            return v
        if self.fast:
            _blas.trsv_lower_t(self.l_base + s * self.slot_stride + i * self.out_stride, self.nb, n, v, self.double)
            return v
        return scipy.linalg.solve_triangular(self.a["L"][s, i, :n, :n], v, lower=True, trans="T", check_finite=False)

    def chol_inverse_slot(self, s: int, i: int, n: int) -> np.ndarray:
        """``(L L^T)^{-1}`` ``[n, n]`` from the factor stored in slot ``(s, i)`` (LAPACK ``potri``)."""
        # the model keeps the strict upper triangle of every slot zero, so potri's output (lower
        # triangle = inverse, upper untouched = 0) symmetrises without a tril
        T = np.array(self.a["L"][s, i, :n, :n], dtype=self.dtype, order="C")
        if self.fast:
            info = _blas.potri_lower(T.ctypes.data, n, n, self.double)
            inv = T
        else:
            potri = scipy.linalg.lapack.dpotri if self.double else scipy.linalg.lapack.spotri
            inv, info = potri(T, lower=1)
        if info != 0:  # pragma: no cover - factor came from a successful potrf
            raise np.linalg.LinAlgError(f"potri failed with info={info}")
        out = inv + inv.T
        out.flat[:: n + 1] *= 0.5
        return out

    def gram_slot(self, s: int, i: int, n: int, diag: float) -> np.ndarray:
        """``L L^T`` ``[n, n]`` of the factor in slot ``(s, i)`` with its diagonal set to
        ``diag``: the leaf's noise-free kernel matrix (``sigma_f^2`` on the diagonal) at the
        cost of one GEMM instead of ``n^2`` exponentials."""
        Lf = self.a["L"][s, i, :n, :n]
        G = Lf @ Lf.T
        G.flat[:: n + 1] = diag
        return G

    def trial_factor(self, K: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Factor the scratch matrix ``K~`` ``[n, n]`` (C-contiguous, overwritten) and solve
        ``z = L^{-1} y``, without touching any slot.

        Returns ``(Lfac, z)`` -- ``Lfac`` holds ``L`` in its lower triangle (the strict upper one
        is scratch; :meth:`commit_factor` writes only the lower one) -- or None if ``K~`` is not
        positive definite or a result is not finite.
        """
        n = K.shape[0]
        if not (K.flags["C_CONTIGUOUS"] and K.dtype == self.dtype):
            K = np.ascontiguousarray(K, dtype=self.dtype)
        if self.fast:
            if _blas.potrf_lower(K.ctypes.data, n, n, self.double) != 0:
                return None
        else:
            potrf = scipy.linalg.lapack.dpotrf if self.double else scipy.linalg.lapack.spotrf
            # K.T is Fortran-contiguous: the upper factor of K.T is written in place, i.e. L in
            # the row-major lower triangle of K
            _u, info = potrf(K.T, lower=0, clean=0, overwrite_a=1)
            if info != 0:
                return None
        if not math.isfinite(float(K.diagonal().sum())):
            return None
        z = np.array(y, dtype=self.dtype, copy=True, order="C")
        if self.fast:
            _blas.trsv_lower(K.ctypes.data, n, n, z, self.double)
        else:
            z = scipy.linalg.solve_triangular(np.tril(K), z, lower=True, check_finite=False)
        if not math.isfinite(float(z.sum())):
            return None
        return K, z

    def commit_factor(self, s: int, i: int, n: int, Lfac: np.ndarray) -> None:
        """Write the lower factor of :meth:`trial_factor` into slot ``(s, i)``; the slot's strict
        upper triangle (``[:n, :n]`` block and columns ``n:``) is set to 0."""
        L = self.a["L"][s, i]
        np.multiply(Lfac, self.tril_ones[:n, :n], out=L[:n, :n])
        L[:n, n:] = 0.0

    def half_logdet(self, Lfac: np.ndarray) -> float:
        """``sum_a log L_aa`` (= log det(K~) / 2) of a factor."""
        return float(np.log(Lfac.diagonal()).sum())

    # ---- dense helpers (refactorisation / hyperparameter step) ------------------------------
    def cholesky(self, K: np.ndarray) -> np.ndarray | None:
        """Lower Cholesky factor of ``K`` ``[n, n]`` or None if not positive definite."""
        potrf = scipy.linalg.lapack.dpotrf if self.double else scipy.linalg.lapack.spotrf
        # K is symmetric: its transpose view is Fortran-contiguous, so LAPACK factorises it in
        # place without f2py's copy (K is a scratch matrix owned by the caller)
        Lc, info = potrf(K.T, lower=1, clean=1, overwrite_a=1)
        if info != 0 or not np.isfinite(Lc.diagonal()).all():
            return None
        return Lc


class TorchBackend:
    """Pure-torch backend (any device); same API as :class:`NumpyBackend`."""

    is_numpy = False
    xp: Any = torch

    def __init__(self, arrays: dict[str, torch.Tensor]) -> None:
        self.a = arrays
        L = arrays["L"]
        self.dtype = L.dtype
        self.torch_dtype = L.dtype
        self.sq_safe = float(torch.finfo(L.dtype).max) / 8
        self.device = L.device
        self.nb = L.shape[-1]
        self.p = L.shape[1]

    def asarray(self, x: Any) -> torch.Tensor:
        return torch.as_tensor(x, dtype=self.dtype, device=self.device)

    def zeros(self, *shape: int) -> torch.Tensor:
        return torch.zeros(shape, dtype=self.dtype, device=self.device)

    def eye(self, n: int) -> torch.Tensor:
        return torch.eye(n, dtype=self.dtype, device=self.device)

    def copy(self, a: torch.Tensor) -> torch.Tensor:
        return a.clone()

    def clamp_min(self, a: torch.Tensor, lo: float) -> torch.Tensor:
        return torch.clamp_min(a, lo)

    def colmax(self, a: torch.Tensor) -> torch.Tensor:
        return a.max(0).values

    def clip(self, a: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
        return torch.clamp(a, lo, hi)

    def clamp_max_(self, a: torch.Tensor, hi: float) -> torch.Tensor:
        return a.clamp_max_(hi)

    def colmin(self, a: torch.Tensor) -> torch.Tensor:
        return a.min(0).values

    def colmean(self, a: torch.Tensor) -> torch.Tensor:
        return a.mean(0)

    def add_diag_(self, a: torch.Tensor, c: float) -> None:
        a.diagonal().add_(c)

    def all_finite(self, a: torch.Tensor) -> bool:
        return bool(torch.isfinite(a).all())

    def to_torch(self, a: torch.Tensor) -> torch.Tensor:
        return a

    def solve(self, s: int, i: int, n: int, b: torch.Tensor) -> torch.Tensor:
        if n == 0:
            return b.clone()
        return torch.linalg.solve_triangular(self.a["L"][s, i, :n, :n], b.reshape(n, 1), upper=False).reshape(n)

    def solve_all(self, s: int, n: int, K: torch.Tensor) -> torch.Tensor:
        return torch.linalg.solve_triangular(self.a["L"][s, :, :n, :n], K.unsqueeze(-1), upper=False).squeeze(-1)

    def maximum(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.maximum(a, b)

    def solve_rows_(self, s: int, i: int, n: int, B: torch.Tensor) -> None:
        B.copy_(self.solve_rows(s, i, n, B))

    def solve_rows(self, s: int, i: int, n: int, B: torch.Tensor) -> torch.Tensor:
        if n == 0 or B.shape[0] == 0:
            return B.clone()
        return torch.linalg.solve_triangular(self.a["L"][s, i, :n, :n], B.T, upper=False).T

    def cholesky(self, K: torch.Tensor) -> torch.Tensor | None:
        Lc, info = torch.linalg.cholesky_ex(K)
        if int(info) != 0 or not bool(torch.isfinite(Lc).all()):
            return None
        return Lc

    def solve_t(self, s: int, i: int, n: int, b: torch.Tensor) -> torch.Tensor:
        if n == 0:
            return b.clone()
        return torch.linalg.solve_triangular(self.a["L"][s, i, :n, :n].T, b.reshape(n, 1), upper=True).reshape(n)

    def chol_inverse_slot(self, s: int, i: int, n: int) -> torch.Tensor:
        return torch.cholesky_inverse(torch.tril(self.a["L"][s, i, :n, :n]))

    def gram_slot(self, s: int, i: int, n: int, diag: float) -> torch.Tensor:
        Lf = self.a["L"][s, i, :n, :n]
        G = Lf @ Lf.T
        G.diagonal().fill_(diag)
        return G

    def trial_factor(self, K: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        Lc = self.cholesky(K)
        if Lc is None:
            return None
        z = torch.linalg.solve_triangular(Lc, y.reshape(-1, 1).to(Lc.dtype), upper=False).reshape(-1)
        if not bool(torch.isfinite(z).all()):
            return None
        return Lc, z

    def commit_factor(self, s: int, i: int, n: int, Lfac: torch.Tensor) -> None:
        L = self.a["L"][s, i]
        L[:n, :n] = torch.tril(Lfac)
        L[:n, n:] = 0.0

    def half_logdet(self, Lfac: torch.Tensor) -> float:
        return float(torch.log(torch.diagonal(Lfac)).sum())
