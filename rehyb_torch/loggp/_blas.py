"""Zero-copy BLAS triangular solves on sub-blocks of preallocated leaf slots.

scipy's f2py wrappers (``scipy.linalg.blas.dtrsv``) copy any matrix that is not contiguous with
leading dimension equal to its size, so solving with the leading ``n x n`` block of a
``[N_bar, N_bar]`` slot would cost an O(N_bar^2) copy per call.  The Fortran BLAS routines take a
leading dimension ``lda`` and need no copy; scipy exports them as Cython capsules
(``scipy.linalg.cython_blas.__pyx_capi__``), which we call through :mod:`ctypes`.

Storage convention: a leaf's lower Cholesky factor ``L`` is stored row-major (C order) in a slot of
shape ``[N_bar, N_bar]``.  Read column-major by Fortran, the same memory is ``U = L^T`` (upper) with
``lda = N_bar``; hence ``L v = b`` is solved as ``U^T v = b`` (``uplo='U', trans='T'``).

If the capsules are unavailable, :data:`AVAILABLE` is False and callers fall back to
``scipy.linalg.solve_triangular`` on a (copied) sub-block.
"""

from __future__ import annotations

import ctypes
import threading

import numpy as np

__all__ = ["AVAILABLE", "potrf_lower", "potri_lower", "trsm_lower", "trsv_lower", "trsv_lower_ptr", "trsv_lower_t"]

AVAILABLE = False
_FN: dict[str, object] = {}

try:  # pragma: no branch
    from scipy.linalg import cython_blas as _cb

    _get_ptr = ctypes.pythonapi.PyCapsule_GetPointer
    _get_ptr.restype = ctypes.c_void_p
    _get_ptr.argtypes = [ctypes.py_object, ctypes.c_char_p]
    _get_name = ctypes.pythonapi.PyCapsule_GetName
    _get_name.restype = ctypes.c_char_p
    _get_name.argtypes = [ctypes.py_object]

    def _bind(name: str, nargs: int) -> object:
        cap = _cb.__pyx_capi__[name]  # type: ignore[attr-defined]
        ptr = _get_ptr(cap, _get_name(cap))
        return ctypes.CFUNCTYPE(None, *([ctypes.c_void_p] * nargs))(ptr)

    for _name in ("dtrsv", "strsv"):
        _FN[_name] = _bind(_name, 8)
    for _name in ("dtrsm", "strsm"):
        _FN[_name] = _bind(_name, 11)
    from scipy.linalg import cython_lapack as _cl

    def _bind_lapack(name: str, nargs: int) -> object:
        cap = _cl.__pyx_capi__[name]  # type: ignore[attr-defined]
        ptr = _get_ptr(cap, _get_name(cap))
        return ctypes.CFUNCTYPE(None, *([ctypes.c_void_p] * nargs))(ptr)

    for _name in ("dpotrf", "spotrf", "dpotri", "spotri"):
        _FN[_name] = _bind_lapack(_name, 5)
    AVAILABLE = True
except Exception:  # pragma: no cover - exotic scipy builds
    AVAILABLE = False

_U = ctypes.c_char_p(b"U")
_T = ctypes.c_char_p(b"T")
_N = ctypes.c_char_p(b"N")
_L = ctypes.c_char_p(b"L")
_one = ctypes.c_int(1)
_pone = ctypes.byref(_one)
_alpha_d = ctypes.c_double(1.0)
_alpha_s = ctypes.c_float(1.0)
_palpha_d = ctypes.byref(_alpha_d)
_palpha_s = ctypes.byref(_alpha_s)


class _Scratch(threading.local):
    """The integer arguments of one call (BLAS/LAPACK take them by reference), one set per
    thread: concurrent calls from several threads never share them."""

    def __init__(self) -> None:
        self.n, self.m, self.lda, self.ldb, self.info = (ctypes.c_int(0) for _ in range(5))
        self.pn, self.pm, self.plda, self.pldb, self.pinfo = (ctypes.byref(v) for v in (self.n, self.m, self.lda, self.ldb, self.info))


_tls = _Scratch()


def trsv_lower(l_ptr: int, lda: int, n: int, b: np.ndarray, double: bool = True) -> None:
    """Solve ``L[:n, :n] v = b`` in place on the contiguous vector ``b`` ``[n]``.

    ``l_ptr`` is the address of ``L[0, 0]`` of a row-major slot with row stride ``lda``.
    """
    a = _tls
    a.n.value = n
    a.lda.value = lda
    (_FN["dtrsv"] if double else _FN["strsv"])(_U, _T, _N, a.pn, l_ptr, a.plda, b.ctypes.data, _pone)  # type: ignore[operator]


def trsv_lower_ptr(l_ptr: int, lda: int, n: int, b_ptr: int, double: bool = True) -> None:
    """As :func:`trsv_lower` with the right-hand side given by its address (contiguous)."""
    a = _tls
    a.n.value = n
    a.lda.value = lda
    (_FN["dtrsv"] if double else _FN["strsv"])(_U, _T, _N, a.pn, l_ptr, a.plda, b_ptr, _pone)  # type: ignore[operator]


def trsv_lower_t(l_ptr: int, lda: int, n: int, b: np.ndarray, double: bool = True) -> None:
    """Solve ``L[:n, :n]^T v = b`` in place on the contiguous vector ``b`` ``[n]``."""
    a = _tls
    a.n.value = n
    a.lda.value = lda
    (_FN["dtrsv"] if double else _FN["strsv"])(_U, _N, _N, a.pn, l_ptr, a.plda, b.ctypes.data, _pone)  # type: ignore[operator]


def trsm_lower(l_ptr: int, lda: int, n: int, b: np.ndarray, double: bool = True) -> None:
    """Solve ``L[:n, :n] V = B^T`` in place on the C-contiguous ``b`` ``[m, n]`` (rows are RHS).

    On return ``b`` holds ``V^T`` ``[m, n]``.
    """
    m = b.shape[0]
    if m == 0 or n == 0:
        return
    a = _tls
    a.n.value = n
    a.m.value = m
    a.lda.value = lda
    a.ldb.value = n
    (_FN["dtrsm"] if double else _FN["strsm"])(  # type: ignore[operator]
        _L, _U, _T, _N, a.pn, a.pm, _palpha_d if double else _palpha_s, l_ptr, a.plda, b.ctypes.data, a.pldb
    )


def potrf_lower(a_ptr: int, lda: int, n: int, double: bool = True) -> int:
    """Cholesky ``A[:n, :n] = L L^T`` in place on a row-major block with row stride ``lda``.

    Read column-major the row-major lower triangle is the upper one, so LAPACK ``?potrf`` with
    ``uplo='U'`` writes ``L`` (row-major lower) over the lower triangle; the strict upper
    triangle (row-major) is left as it was.  Returns LAPACK's ``info`` (0: success).
    """
    return _lapack_u("potrf", a_ptr, lda, n, double)


def _lapack_u(name: str, a_ptr: int, lda: int, n: int, double: bool) -> int:
    """``?<name>(uplo='U', n, a, lda, info)`` on the block at ``a_ptr``; returns ``info``."""
    a = _tls
    a.n.value = n
    a.lda.value = lda
    a.info.value = 0
    _FN[("d" if double else "s") + name](_U, a.pn, a_ptr, a.plda, a.pinfo)  # type: ignore[operator]
    return int(a.info.value)


def potri_lower(a_ptr: int, lda: int, n: int, double: bool = True) -> int:
    """``(L L^T)^{-1}`` in place from a row-major lower factor (``?potri``, ``uplo='U'`` on the
    column-major reading): the lower triangle (row-major) is overwritten by that of the
    inverse, the strict upper triangle is untouched.  Returns ``info``."""
    return _lapack_u("potri", a_ptr, lda, n, double)
