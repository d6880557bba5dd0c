"""Leaf store of the LoG-GP: preallocated slots, backend views, capacity growth, leaf math.

* **Preallocated slots.** Leaf data live in buffers ``X [S, N_bar, d]``, ``Y [S, N_bar, p]``,
  ``L [S, p, N_bar, N_bar]`` (lower Cholesky factor of ``K + sigma_n^2 I``) and
  ``z [S, p, N_bar] = L^{-1} y``; the tree in integer/float arrays (split dim, split value,
  overlap width, children, parent, node -> slot; see :mod:`.tree`).  On a split the left child
  reuses the parent's slot and the right child takes a new one.  Capacity grows by 25% ahead of
  need, a few slots copied per update (bounded work per update; memory proportional to the
  stored samples).  On CPU the work runs on zero-copy numpy views of the buffers
  (:class:`~rehyb_torch.loggp._backend.NumpyBackend`), elsewhere on the tensors.
* **Rank-one growth.** A new sample extends the leaf's factor by one row
  ``[l^T, sqrt(c - l^T l)]`` with ``l = L^{-1} k(X, x)`` and ``z`` by one entry: O(n^2), no
  refactorisation.  Predictions only need ``v = L^{-1} k(X, x)``: ``mu = v^T z``,
  ``sigma^2 = k(x, x) - v^T v`` (eqs. (4)-(5) of paper 1) -- ``alpha`` is never formed.
"""

from __future__ import annotations

import ctypes
import math
import mmap
import sys
from collections.abc import Iterable
from typing import Any, Self

import numpy as np
import torch
from torch import Tensor

from ..threads import hot_path
from ._backend import NumpyBackend, TorchBackend

__all__ = ["StoreMixin"]

_NEG_FILLED = ("child", "parent", "node_slot", "slot_node")  # index buffers, -1 = none
_DEFER_MAX = 8  # heavy updates in a row (and changed slots) whose growth work may wait for a light one


def _libc_madvise() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        f = libc.madvise
    except (OSError, AttributeError):  # pragma: no cover
        return None
    f.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    f.restype = ctypes.c_int
    return f


_MADVISE = _libc_madvise()
_MADV_DONTNEED = 4  # Linux
_PAGE = mmap.PAGESIZE


def _page_span(t: Tensor) -> tuple[int, int] | None:
    """Page-aligned inner address range of a large CPU tensor's memory (its first and last page
    excluded: they may hold the allocator's bookkeeping), or None (small, not CPU, no madvise)."""
    if _MADVISE is None or t.device.type != "cpu":
        return None
    nbytes = t.numel() * t.element_size()
    if nbytes < (4 << 20):
        return None
    p = t.data_ptr()
    lo = (p // _PAGE + 2) * _PAGE
    hi = ((p + nbytes) // _PAGE - 1) * _PAGE
    return (lo, hi) if hi > lo else None


def _madvise_dontneed(lo: int, hi: int) -> None:
    """Return the pages of ``[lo, hi)`` (memory that is about to be freed) to the OS."""
    _MADVISE(lo, hi - lo, _MADV_DONTNEED)


class StoreMixin:
    """Slot and node buffers, backend views, capacity growth and leaf linear algebra of :class:`LoGGP`."""

    # ------------------------------------------------------------------------------------------
    # storage
    # ------------------------------------------------------------------------------------------
    def _slot_shapes(self, S: int) -> dict[str, tuple[tuple[int, ...], torch.dtype | None]]:
        d, p, nb = self.input_dim, self.output_dim, self.n_bar
        i64 = torch.int64
        return {
            "X": ((S, nb, d), None),
            "Y": ((S, nb, p), None),
            "L": ((S, p, nb, nb), None),
            "z": ((S, p, nb), None),
            "count": ((S,), i64),
            "log_ls": ((S, p, d), None),
            "log_sf": ((S, p), None),
            "log_sn": ((S, p), None),
            "rp_step": ((S, p, d + 2), None),
            "rp_prev": ((S, p, d + 2), None),
            "slot_node": ((S,), i64),
            # derived caches
            "inv_ls": ((S, p, d), None),
            "sf2": ((S, p), None),
            "sn2": ((S, p), None),
            "nhil2": ((S, p, d), None),
        }

    def _node_shapes(self, S: int) -> dict[str, tuple[tuple[int, ...], torch.dtype | None]]:
        Nn = 2 * S
        i64 = torch.int64
        return {
            "split_dim": ((Nn,), i64),
            "split_val": ((Nn,), None),
            "overlap": ((Nn,), None),
            "child": ((Nn, 2), i64),
            "parent": ((Nn,), i64),
            "node_slot": ((Nn,), i64),
        }

    def _alloc(self, S: int, dtype: torch.dtype, dev: torch.device) -> None:
        # fills and copies of the buffers run on one thread, as every per-tick path (a growth
        # happens inside an update; a parallel fill only spins on a shared machine)
        with hot_path(threads=1, blas=False):
            for name, (shape, dt) in {**self._slot_shapes(S), **self._node_shapes(S)}.items():
                t = torch.full(shape, -1 if name in _NEG_FILLED else 0, dtype=dt or dtype, device=dev)
                # the derived caches (1/l, sigma_f^2, sigma_n^2) are saved too, so a loaded model
                # reproduces predictions bit for bit
                self.register_buffer(name, t)

    @property
    def capacity(self) -> int:
        """Number of preallocated leaf slots S."""
        return int(self._a["X"].shape[0]) if "_a" in self.__dict__ else int(self.X.shape[0])

    def _grow(self, new_S: int) -> None:
        """Reallocate all slot/node buffers to capacity ``new_S`` (copying the used part)."""
        with hot_path(threads=1, blas=False):
            for name, (shape, _dt) in {**self._slot_shapes(new_S), **self._node_shapes(new_S)}.items():
                old = self._buffers[name]
                t = torch.full(shape, -1 if name in _NEG_FILLED else 0, dtype=old.dtype, device=old.device)
                t[: old.shape[0]].copy_(old)
                self._buffers[name] = t
        self._refresh()
        if hasattr(self, "_cnt"):
            self._cnt.extend([0] * (new_S - len(self._cnt)))

    def _refresh(self) -> None:
        """(Re)create the backend views after allocation, ``.to()`` or loading."""
        names = (*self._slot_shapes(1), *self._node_shapes(1), "meta", "hyper_pend", "rng_pool", "rng_idx", "init_log_ls", "init_log_sf", "init_log_sn", "theta_lo", "theta_hi")
        use_numpy = self.X.device.type == "cpu" and self.backend_name in ("auto", "numpy")
        if self.backend_name == "numpy" and self.X.device.type != "cpu":
            raise ValueError("backend='numpy' needs the buffers on the CPU")
        # on CPU zero-copy numpy views of the buffers (cheap scalar access, BLAS on sub-blocks)
        self._a = {n: getattr(self, n).numpy() if use_numpy else getattr(self, n) for n in names}
        self._be: NumpyBackend | TorchBackend = NumpyBackend(self._a) if use_numpy else TorchBackend(self._a)
        self._xp = self._be.xp
        # single-slot cache of the noise-free kernel matrix (see _hyper_step); not saved
        self._kf_cache = self._be.zeros(self.output_dim, self.n_bar, self.n_bar)
        self._kf = [-1, 0]  # [slot, n] of the cache (a plain list: no nn.Module __setattr__)
        self._kf_ok = [False] * self.output_dim  # per output: cache row valid for [slot, n]
        # predict-then-update cache (see _leaves_at_np); _version counts changes of the model
        # (a plain dict: nn.Module.__setattr__ costs ~10 us per attribute write)
        st = self.__dict__.get("_st")
        self.__dict__["_st"] = {"ver": (st["ver"] + 1) if st else 0, "pc": None, "touched": [], "defer": 0}
        # buffers replaced by the last capacity growth, released a slice per update
        if "_release" not in self.__dict__:
            self.__dict__["_release"] = []
        self.__dict__["_mig"] = None
        if "meta" in self._buffers and int(self._a["meta"][5]):
            self._grow_alloc()  # mid-growth after loading, copying or moving: rebuild its buffers
        # Python-float copies of theta~_0 and of the box per output (the step rule runs on floats)
        th0 = torch.cat([self.init_log_ls, self.init_log_sf[:, None], self.init_log_sn[:, None]], 1)
        self._th0 = th0.double().cpu().tolist()
        self._th_lo = self.theta_lo.double().cpu().tolist()
        self._th_hi = self.theta_hi.double().cpu().tolist()

    def _apply(self, fn: Any, recurse: bool = True) -> Self:  # type: ignore[override]
        old = self.X.dtype if "X" in self._buffers else None
        super()._apply(fn, recurse)
        if "X" in self._buffers:
            self._refresh()
            if hasattr(self, "_cnt"):
                self._rebuild_lists()  # the routing mirrors must hold the (possibly rounded) buffer values
            if old is not None and self.X.dtype.is_floating_point and torch.finfo(self.X.dtype).eps < torch.finfo(old).eps:
                # to a higher precision: caches and factors are recomputed in it, so the model (and
                # its checkpoints) are as consistent as one trained in that precision
                self._sync_derived(slice(None))
                if hasattr(self, "_cnt"):
                    with self._blas:
                        for s in range(len(self._cnt)):
                            self._refactor(s)
        return self

    def _sync_derived(self, s: int | slice) -> None:
        """Derived caches ``1/l``, ``sigma_f^2``, ``sigma_n^2``, ``-1/(2 l^2)`` of slot(s) ``s``."""
        a, xp = self._a, self._xp
        self._st["ver"] += 1
        with np.errstate(over="ignore"):  # 1/l^2 may overflow to inf for l ~ 1e-160 (handled)
            a["inv_ls"][s] = xp.exp(-a["log_ls"][s])
            a["sf2"][s] = xp.exp(2.0 * a["log_sf"][s])
            a["sn2"][s] = xp.exp(2.0 * a["log_sn"][s])
            a["nhil2"][s] = -0.5 * a["inv_ls"][s] * a["inv_ls"][s]

    def _init_slot(self, s: int, node: int) -> None:
        """Slot ``s`` as the empty leaf ``node`` with the initial hyperparameters and RPROP steps."""
        a = self._a
        a["count"][s] = 0
        for name in ("log_ls", "log_sf", "log_sn"):
            a[name][s] = a["init_" + name]
        a["rp_step"][s] = self.adaptation.init_step
        a["rp_prev"][s] = 0.0
        a["slot_node"][s] = node
        a["node_slot"][node] = s
        a["child"][node] = -1
        self._sync_derived(s)

    # ------------------------------------------------------------------------------------------
    # kernel (eq. (2)) and leaf math
    # ------------------------------------------------------------------------------------------
    def _kvec(self, s: int, n: int, x: Any) -> Any:
        """k(X_s, x) for all outputs: ``[p, n]``."""
        a, xp = self._a, self._xp
        diff = a["X"][s, :n] - x  # [n, d]
        diff *= diff
        r = a["nhil2"][s] @ diff.T  # [p, n] = -1/2 sum_j (x_j - x'_j)^2 / l_j^2 (one GEMM)
        if xp.isnan(r).any():  # overflow (inf * 0): exact elementwise form, no NaN possible
            r = self._sqdist_safe(a["X"][s, :n], x[None, :], a["inv_ls"][s])[:, :, 0]
        r = xp.exp(r)
        r *= a["sf2"][s][:, None]
        return r

    def _kmat(self, Xs: Any, inv_ls: Any, sf2: float, centred: bool = False) -> Any:
        """Noise-free kernel matrix ``[n, n]`` of eq. (2) for one output.

        In-place numpy fast path of :func:`rehyb_torch.gp.kernels.se_ard_kernel` (as are
        :meth:`_kvec` and :meth:`_leaf_batch`); ``tests/gp/test_gp_kernel_floor.py`` checks that
        they agree.

        ``exp(u_a.u_b - |u_a|^2/2 - |u_b|^2/2)`` with ``u = (x - mean) / l`` (one GEMM, in-place
        elementwise ops, the exponent clamped at 0).
        """
        xp = self._xp
        U = (Xs if centred else Xs - self._be.colmean(Xs)) * inv_ls
        hsq = 0.5 * (U * U).sum(1)
        G = U @ U.T
        G -= hsq[:, None]
        G -= hsq[None, :]
        G = self._be.clamp_max_(G, 0.0)
        if self._sq_overflow(hsq, G):  # overflow of the expanded square: exact elementwise form
            G = self._sqdist_safe(Xs, Xs, inv_ls[None, :])[0]
        G = xp.exp(G, out=G)
        G *= sf2
        return G

    def _sq_overflow(self, hsq: Any, G: Any) -> bool:
        """True if the expanded square ``G = u_a.u_b - h_a - h_b`` (``hsq = h = |u|^2 / 2 >= 0``)
        of :meth:`_kmat` holds a NaN (an overflow).  Cheap test first: if ``sum(h)`` is finite
        and below max/8, every partial sum of ``u_a.u_b`` is bounded by ``h_a + h_b`` and every
        entry of ``G`` by ``4 sum(h)``, so no entry can be NaN; only otherwise is ``G`` scanned."""
        hs = float(hsq.sum())
        if hs < self._be.sq_safe:  # False for inf and NaN
            return False
        return bool(self._xp.isnan(G).any())

    def _sqdist_safe(self, A: Any, B: Any, inv_ls: Any) -> Any:
        """``-1/2 sum_j ((a_j - b_j) / l_j)^2`` as ``[p, n_a, n_b]`` by explicit differences.

        Slow path for inputs whose expanded squares overflow (values ~1e200 apart, length scales
        ~1e-160): every term is a square of a finite difference (at worst +inf), so the result is
        in [-inf, 0] and ``exp`` gives a kernel value in [0, 1] -- never NaN.
        """
        with np.errstate(over="ignore", invalid="ignore"):
            D = A[:, None, :] - B[None, :, :]  # [n_a, n_b, d] (inf only for |a - b| > 1.8e308)
            D = D[None] * inv_ls[:, None, None, :]  # [p, n_a, n_b, d]
            D = D * D
            r = -0.5 * D.sum(-1)
        if self._be.is_numpy:
            r = np.where(np.isnan(r), -np.inf, r)
        else:
            r = torch.nan_to_num(r, nan=-math.inf)
        return r

    def _leaf_batch(self, s: int, n: int, Xq: Any) -> tuple[Any, Any]:
        """Mean and latent variance ``[p, m]`` of leaf slot ``s`` (n > 0) at ``Xq`` ``[m, d]``.

        All outputs at once: ``r[i] = -1/2 sum_j (q_j - x_j)^2 / l_ij^2`` by expanding the square
        around the leaf's data mean (three GEMMs), then one ``dtrsm`` per output.
        """
        a, be, xp = self._a, self._be, self._xp
        Xs = a["X"][s, :n]
        c = Xs.mean(0)
        Q = Xq - c
        Xc = Xs - c
        w = a["nhil2"][s]  # [p, d], = -1/(2 l^2)
        r = (Q[None, :, :] * w[:, None, :]) @ Xc.T  # [p, m, n]
        r *= -2.0
        r += ((Q * Q) @ w.T).T[:, :, None]
        r += ((Xc * Xc) @ w.T).T[:, None, :]
        r = be.clamp_max_(r, 0.0)
        if xp.isnan(r).any():
            r = self._sqdist_safe(Xq, Xs, a["inv_ls"][s])
        r = xp.exp(r, out=r) if be.is_numpy else xp.exp(r)
        r *= a["sf2"][s][:, None, None]
        V = r
        for i in range(self.output_dim):
            be.solve_rows_(s, i, n, V[i])
        mu = (V * a["z"][s, :, None, :n]).sum(-1)
        vv = a["sf2"][s][:, None] - (V * V).sum(-1)
        return mu, vv

    def _refactor(self, s: int) -> bool:
        """Cholesky of slot ``s`` from scratch for every output (O(n^3)); False if not PD
        (then nothing was written)."""
        a, be = self._a, self._be
        self._st["ver"] += 1
        if self._kf[0] == s:
            self._kf[0] = -1
        n = self._cnt[s]
        if n == 0:
            return True
        f = self._factor_rows(s, a["X"][s, :n], a["Y"][s, :n])
        if f is None:
            return False
        for i, (Lc, zi) in enumerate(f):
            be.commit_factor(s, i, n, Lc)
            a["z"][s, i, :n] = zi
        return True

    def _add_to_slot(self, s: int, x: Any, y: Any) -> None:
        """Step 5): rank-one extension of the leaf's Cholesky factors and of z = L^{-1} y.

        With ``v = L^{-1} k(X, x)`` and ``c = k(x, x) + sigma_n^2`` the new row of ``L`` is
        ``[v^T, sqrt(c - v^T v)]`` and the new entry of ``z`` is ``(y - v^T z) / sqrt(c - v^T v)``:
        O(n^2) per output, no refactorisation.  All outputs are handled in one vectorised pass.
        """
        a, be, xp = self._a, self._be, self._xp
        n = self._cnt[s]
        L, z = a["L"], a["z"]
        c = a["sf2"][s] + a["sn2"][s]  # [p]
        if n == 0:
            dd = xp.sqrt(c)
            L[s, :, 0, :] = 0.0
            L[s, :, 0, 0] = dd
            z[s, :, 0] = y / dd
        else:
            pc = self._st["pc"]
            if pc is not None and pc[1] == self._st["ver"] and s in pc[2] and (pc[0].tobytes() == x.tobytes() or np.array_equal(pc[0], x)):
                # the prediction just made at this x already solved v = L^{-1} k for this leaf
                j = pc[2][s]
                k, V = pc[3][j, :, :n], pc[4][j, :, :n]
            else:
                k, V = self._kvec(s, n, x), None  # [p, n]
            kf = self._kf
            if kf[0] == s and kf[1] == n:
                kc = self._kf_cache
                kc[:, n, :n] = k
                kc[:, :n, n] = k
                kc[:, n, n] = a["sf2"][s]
                kf[1] = n + 1
            if V is None:
                V = be.solve_all(s, n, k)  # [p, n] (in place on k)
            d2 = c - (V * V).sum(1)
            dd = xp.sqrt(be.maximum(d2, 1e-12 * c))
            L[s, :, n, :n] = V
            L[s, :, n, n] = dd
            L[s, :, n, n + 1 :] = 0.0  # keep the strict upper triangle zero (stale slot data)
            z[s, :, n] = (y - (V * z[s, :, :n]).sum(1)) / dd
        a["X"][s, n] = x
        a["Y"][s, n] = y
        a["count"][s] = n + 1
        self._cnt[s] = n + 1
        self._st["ver"] += 1

    # ------------------------------------------------------------------------------------------
    # slots and incremental capacity growth (bounded work per update)
    # ------------------------------------------------------------------------------------------

    def _new_slot(self) -> int:
        a = self._a
        S = int(a["meta"][1])
        if S >= self.capacity:  # only if the incremental growth could not keep up
            if int(a["meta"][5]):
                self._grow_finish()
            else:
                self._grow(self._grow_target())
            a = self._a
        a["meta"][1] = S + 1
        if not int(a["meta"][5]) and self.capacity - (S + 1) < self._grow_reserve() and (self.max_leaves is None or self.capacity < self.max_leaves):
            self._grow_begin()
        return S

    def _grow_target(self) -> int:
        """Capacity after the next growth: 25% more slots (at least 16), at most ``max_leaves``."""
        new_S = self.capacity + max(16, self.capacity // 4)
        return new_S if self.max_leaves is None else min(new_S, self.max_leaves)

    def _grow_reserve(self) -> int:
        """Free slots left when a growth starts: one eighth of the capacity (at least 2)."""
        return max(2, self.capacity // 8)

    def _slot_bytes(self) -> int:
        item = self.X.element_size()
        return sum(math.prod(shape[1:]) * (item if dt is None else 8) for shape, dt in self._slot_shapes(1).values())

    def _grow_rate(self) -> int:
        """Slots copied (or initialised) per update during a growth: ~256 KiB of buffers, and
        enough to finish while the reserve lasts (a split needs ~N_bar/2 samples; factor 2 margin)."""
        target = int(self._a["meta"][5])
        need = math.ceil(target / (self._grow_reserve() * max(1, self.n_bar // 4)))
        return max(1, (1 << 18) // max(1, self._slot_bytes()), need)

    def _grow_begin(self) -> None:
        """Start growing the capacity by 25% (at least 16 slots): the new buffers are filled
        slot by slot over the following updates (:meth:`_grow_step`) while the old ones stay
        the model's state; the switch copies only the small node arrays."""
        new_S = self._grow_target()
        if new_S <= self.capacity:
            return
        self._a["meta"][5] = new_S
        self._a["meta"][6] = 0
        self._grow_alloc()

    def _grow_alloc(self) -> None:
        """(Re)create the shadow buffers of a growth in progress and bring them to its progress
        ``meta[6]`` (used after loading, copying or moving a model mid-growth)."""
        new_S = int(self._a["meta"][5])
        bufs = {}
        with hot_path(threads=1, blas=False):
            for name, (shape, _dt) in self._slot_shapes(new_S).items():
                old = self._buffers[name]
                bufs[name] = torch.empty(shape, dtype=old.dtype, device=old.device)
        views = {k: (v.numpy() if self._be.is_numpy else v) for k, v in bufs.items()}
        self.__dict__["_mig"] = {"bufs": bufs, "views": views}
        self._grow_units(0, int(self._a["meta"][6]))

    def _grow_units(self, lo: int, hi: int) -> None:
        """Growth units ``[lo, hi)``: unit ``u < S`` copies slot ``u`` into the new buffers,
        ``u >= S`` initialises the new slot ``u``."""
        S = self.capacity
        new, a = self._mig["views"], self._a
        c_hi = min(hi, S)
        if c_hi > lo:
            for name in new:
                new[name][lo:c_hi] = a[name][lo:c_hi]
        f_lo = max(lo, S)
        if hi > f_lo:
            for name in new:
                new[name][f_lo:hi] = -1 if name in _NEG_FILLED else 0

    def _grow_step(self, touched: Iterable[int], progress: bool = True) -> None:
        """Keep the copied slots of a growth in progress up to date (``touched``: slots changed
        since the last call) and, with ``progress``, copy the next :meth:`_grow_rate` slots;
        switch to the new buffers when all are done.  Also releases the memory of the buffers
        replaced by the last growth, a slice per update."""
        a = self._a
        target = int(a["meta"][5])
        if target:
            nxt = int(a["meta"][6])
            lim = min(nxt, self.capacity)
            for s in set(touched):
                if s < lim:
                    self._grow_units(s, s + 1)
            if progress:
                hi = min(nxt + self._grow_rate(), target)
                self._grow_units(nxt, hi)
                a["meta"][6] = hi
                if hi >= target:
                    self._grow_switch()
        if progress and self._release:
            self._release_step()

    def _grow_tick(self, s: int, heavy: bool = False) -> None:
        """End of an update that changed slot ``s``: while a growth is in progress, copy the
        slots changed since the last call and make progress (also releases replaced buffers).

        After a ``heavy`` update (a split or a whole hyperparameter step: the O(N_bar^3) ones)
        that work waits for the next light update, unless the growth is behind its schedule (the
        fraction of units done below twice the fraction of the reserve of free slots used up),
        ``_DEFER_MAX`` updates in a row have waited, or ``_DEFER_MAX`` changed slots wait for
        their copies: the memory work stays out of the longest ticks, each deferred flush is
        bounded, and every growth still ends before the free slots do (also when every update
        is heavy).  Only the timing of the memory work depends on this, never a result."""
        st = self._st
        a = self._a
        target = int(a["meta"][5])
        if not (st["touched"] or target or self._release):
            return
        if target:
            st["touched"].append(s)
        if heavy and st["defer"] < _DEFER_MAX and len(st["touched"]) <= _DEFER_MAX:
            behind = False
            if target:
                res = self._grow_reserve()
                used = res - (self.capacity - int(a["meta"][1]))
                behind = int(a["meta"][6]) * res < target * min(res, 2 * used)
            if not behind:
                st["defer"] += 1
                return
        st["defer"] = 0
        self._grow_step(st["touched"])
        st["touched"] = []

    def _grow_finish(self) -> None:
        """Complete a growth in progress at once (when the free slots ran out first)."""
        a = self._a
        target, nxt = int(a["meta"][5]), int(a["meta"][6])
        if not target:
            return
        self._grow_step(self._st["touched"], progress=False)  # slots changed since their copies (heavy updates)
        self._st["touched"] = []
        self._grow_units(nxt, target)
        self._grow_switch()

    def _grow_switch(self) -> None:
        old_S = self.capacity
        new_S = int(self._a["meta"][5])
        bufs = self._mig["bufs"]
        with hot_path(threads=1, blas=False):
            for name, (shape, _dt) in self._node_shapes(new_S).items():
                old = self._buffers[name]
                t = torch.full(shape, -1 if name in _NEG_FILLED else 0, dtype=old.dtype, device=old.device)
                t[: old.shape[0]].copy_(old)
                bufs[name] = t
        released = []
        for name, t in bufs.items():
            old = self._buffers[name]
            span = _page_span(old)
            if span is not None:  # large CPU buffer: released a slice per update
                released.append([old, span[0], span[1]])
            self._buffers[name] = t
        self._a["meta"][5] = 0
        self._a["meta"][6] = 0
        self.__dict__["_mig"] = None
        kf = (self._kf_cache, list(self._kf), list(self._kf_ok))
        self._refresh()
        self._kf_cache, self._kf[:], self._kf_ok[:] = kf[0], kf[1], kf[2]  # the K_f cache stays valid
        self._cnt.extend([0] * (new_S - old_S))
        self._release.extend(released)

    def _release_step(self) -> None:
        """Give the pages of a replaced buffer back to the OS a slice (1 MiB) at a time, so that
        freeing hundreds of MiB at once (~10 ms) never falls into one update."""
        ent = self._release[0]
        _t, lo, hi = ent
        if lo >= hi:
            self._release.pop(0)  # the rest (first and last page) is freed with the tensor
            return
        b = min(lo + (1 << 20), hi)
        _madvise_dontneed(lo, b)
        ent[1] = b

    def _factor_rows(self, s: int, Xs: Any, Ys: Any, Kb: Any = None) -> list[tuple[Any, Any]] | None:
        """Cholesky factors and ``z = L^{-1} y`` per output of data ``Xs [m, d]``, ``Ys [m, p]``
        under the hyperparameters of slot ``s`` -- computed into temporaries, nothing is written
        (commit with ``backend.commit_factor``).  The kernel matrices of all outputs are built
        in one batched pass (:meth:`_kmat_batch`).  None if a kernel matrix is not positive
        definite or a result is not finite."""
        a, be = self._a, self._be
        m, p = Xs.shape[0], self.output_dim
        if m == 0:
            return [(None, None)] * p
        if Kb is None:  # else: the noise-free kernel matrices [p, m, m] are given (a scratch copy)
            Kb = self._kmat_batch(Xs - be.colmean(Xs), a["inv_ls"][s], a["sf2"][s])
        out = []
        for i in range(p):
            K = Kb[i]
            be.add_diag_(K, float(a["sn2"][s, i]))
            f = be.trial_factor(K, Ys[:, i])
            if f is None:
                return None
            out.append(f)
        return out

    def _kmat_batch(self, Xc: Any, inv_ls: Any, sf2: Any) -> Any:
        """Noise-free kernel matrices ``[p, m, m]`` of eq. (2) for all outputs at once
        (``Xc [m, d]`` centred inputs, ``inv_ls [p, d]``, ``sf2 [p]``); same formula as
        :meth:`_kmat`, one batched GEMM.  ``Xc [c, m, d]`` (several input sets, e.g. a split's
        two children zero-padded to one size) gives ``[c, p, m, m]``, each block bit-identical to
        its own call; None then if the expanded square overflowed (the caller goes one by one)."""
        xp = self._xp
        U = Xc[..., None, :, :] * inv_ls[:, None, :]  # [(c,) p, m, d]
        hsq = 0.5 * (U * U).sum(-1)  # [(c,) p, m]
        G = U @ U.swapaxes(-1, -2)
        G -= hsq[..., :, None]
        G -= hsq[..., None, :]
        G = self._be.clamp_max_(G, 0.0)
        if self._sq_overflow(hsq, G):  # overflow of the expanded square: exact elementwise form
            if Xc.ndim == 3:
                return None
            G = self._sqdist_safe(Xc, Xc, inv_ls)
        G = xp.exp(G, out=G) if self._be.is_numpy else xp.exp(G)
        G *= sf2[:, None, None]
        return G
