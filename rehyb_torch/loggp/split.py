"""Splitting full leaves of the LoG-GP (paper 1 Sec. III-B steps 3)-4)).

A full leaf (``n_bar`` samples) is cut at the data mean along the dimension of largest spread,
its samples redistributed by draws from the new ramp of eq. (6), and both children factorised --
atomically (nothing changes unless everything succeeded).  A full leaf whose inputs all equal
the new one keeps its ``n_bar`` most recent samples instead.  Mixed into
:class:`rehyb_torch.loggp.LoGGP`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

__all__ = ["SplitMixin"]


class _SplitFailed(Exception):
    """Internal: a split could not be completed (the tree was left unchanged)."""


class SplitMixin:
    """Leaf splits (steps 3)-4)) and the one-point sliding window of :class:`LoGGP`."""

    # ------------------------------------------------------------------------------------------
    # splitting, steps 3)-4)
    # ------------------------------------------------------------------------------------------

    def _split(self, leaf: int) -> bool:
        """Split a full leaf along the dimension of largest spread at the data mean (step 3)).

        Atomic: the cut, the Bernoulli redistribution (eq. (6)) and both children's factors are
        computed into temporaries first; only when everything succeeded is the tree changed.
        Returns False (tree, counters and random stream exactly as before) when the cap
        ``max_leaves`` is reached; raises :class:`_SplitFailed` (tree unchanged) when a child's
        kernel matrix cannot be factorised.
        """
        a, be = self._a, self._be
        if self.max_leaves is not None and self.num_leaves >= self.max_leaves:
            return False
        s = self._ns[leaf]
        n = self._cnt[s]
        Xs = be.copy(a["X"][s, :n])
        Ys = be.copy(a["Y"][s, :n])
        err = np.seterr(over="ignore", invalid="ignore")  # (restored below; as np.errstate)
        try:
            hi, lo = be.colmax(Xs), be.colmin(Xs)
            ext = hi - lo
            inv_l = be.colmean(a["inv_ls"][s])
            if self.split_metric == "lengthscale":
                # spread in units of the leaf's (output-averaged) length scales
                j = int((ext * inv_l).argmax())
            else:
                j = int(ext.argmax())
            e = float(ext[j])
            col = Xs[:, j]
            lo_j, hi_j = float(lo[j]), float(hi[j])
            if not math.isfinite(e):  # extent overflows (values ~1e308 apart): cut at the midpoint
                sv = 0.5 * lo_j + 0.5 * hi_j
                e = float(np.finfo(np.float64).max)
            elif e == 0.0:
                sv = lo_j
            else:
                # mean of the column without overflow (scaled by the extent)
                sv = min(max(lo_j + e * float(be.colmean((col - lo_j) / e)), lo_j), hi_j)
            # overlap width; a zero extent (duplicate inputs) gets overlap_ratio * l_j, so eq. (6)
            # stays a continuous ramp (p = 1/2 exactly at the common value: a fair random halving)
            o = self.overlap_ratio * e
            if o == 0.0 and self.overlap_ratio > 0.0:
                o = self.overlap_ratio / float(inv_l[j])
            if not math.isfinite(o):
                o = float(np.finfo(np.float64).max)
            # eq. (6), vectorised: a uniform is drawn only inside the ramp, in sample order
            cv = np.asarray(col if be.is_numpy else col.cpu().numpy(), dtype=np.float64)
            if o > 0.0:
                pr = 0.5 + (cv - sv) / o
        finally:
            np.seterr(**err)
        if o > 0.0:
            right = pr >= 1.0
            inside = (pr > 0.0) & ~right
        else:
            right = cv > sv
            inside = cv == sv
            pr = np.full(n, 0.5)
        k = int(inside.sum())
        snap = self._rng_snapshot(k)
        if k:
            right[inside] = self._uniforms(k) < pr[inside]
        sides = ((~right).nonzero()[0], right.nonzero()[0])
        if not be.is_numpy:
            sides = tuple(torch.as_tensor(ii, dtype=torch.int64, device=Xs.device) for ii in sides)
        rows = [(Xs[ii], Ys[ii]) for ii in sides]
        # the parent's noise-free K_f, if cached (RPROP: the leaf being split is usually the one
        # just stepped), gives the children's kernel matrices as sub-blocks (same hyperparameters);
        # else both children's matrices come from one batched evaluation (zero-padded to one size)
        kf = self._kf
        if kf[0] == s and kf[1] == n and all(self._kf_ok):
            kbs = [self._kf_cache[:, ii][:, :, ii] if len(ii) else None for ii in sides]
        else:
            kbs = self._children_kmat(s, [Xc for Xc, _ in rows])
        parts = []
        for (Xc, Yc), Kb in zip(rows, kbs):
            f = self._factor_rows(s, Xc, Yc, Kb)  # both children inherit the parent's hyperparameters
            if f is None:
                self._rng_restore(snap)
                raise _SplitFailed("the kernel matrix of a child leaf is not positive definite")
            parts.append((Xc, Yc, f))
        # ---- commit (nothing below can fail) --------------------------------------------------
        self._st["ver"] += 1
        s2 = self._new_slot()
        a, be = self._a, self._be
        self._st["touched"] += [s, s2]
        nn_ = int(a["meta"][0])
        lnode, rnode = nn_, nn_ + 1
        a["meta"][0] = nn_ + 2
        a["split_dim"][leaf] = j
        a["split_val"][leaf] = sv
        a["overlap"][leaf] = o
        self._sd[leaf], self._sv[leaf], self._ov[leaf] = j, sv, o
        a["child"][leaf, 0] = lnode
        a["child"][leaf, 1] = rnode
        a["node_slot"][leaf] = -1
        a["parent"][lnode] = leaf
        a["parent"][rnode] = leaf
        a["child"][lnode] = -1
        a["child"][rnode] = -1
        self._cl[leaf], self._cr[leaf], self._ns[leaf] = lnode, rnode, -1
        for lst, v in ((self._cl, -1), (self._cr, -1), (self._sd, 0), (self._sv, 0.0), (self._ov, 0.0), (self._ns, -1), (self._nl, 1), (self._par, leaf)):
            lst.extend((v, v))
        # hyperparameters and RPROP state inherited from the parent
        for name in ("log_ls", "log_sf", "log_sn", "rp_step", "rp_prev", "inv_ls", "sf2", "sn2", "nhil2"):
            a[name][s2] = a[name][s]
        if self._kf[0] in (s, s2):
            self._kf[0] = -1
        for slot, node, (Xc, Yc, f) in ((s, lnode, parts[0]), (s2, rnode, parts[1])):
            m = Xc.shape[0]
            if m:
                a["X"][slot, :m] = Xc
                a["Y"][slot, :m] = Yc
                for i, (Lc, zi) in enumerate(f):
                    be.commit_factor(slot, i, m, Lc)
                    a["z"][slot, i, :m] = zi
            a["count"][slot] = m
            self._cnt[slot] = m
            a["slot_node"][slot] = node
            a["node_slot"][node] = slot
            self._ns[node] = slot
        # leaf counts on the path, then rebalance (monotone inputs would otherwise grow a chain)
        nd = leaf
        while nd >= 0:
            self._nl[nd] += 1
            nd = self._par[nd]
        if self.balance:
            self._rebalance(leaf)
        return True

    def _children_kmat(self, s: int, Xcs: list[Any]) -> list[Any]:
        """Noise-free kernel matrices ``[p, m_c, m_c]`` of a split's children (inputs
        ``Xcs[c] [m_c, d]``) under slot ``s``'s hyperparameters, in one batched
        :meth:`_kmat_batch` pass over the zero-padded, per-child centred inputs: each block is
        bit-identical to the child's own evaluation.  None entries: computed by the caller."""
        ms = [int(X.shape[0]) for X in Xcs]
        if min(ms) == 0 or not self._be.is_numpy:
            return [None] * len(Xcs)
        a = self._a
        P = np.zeros((len(Xcs), max(ms), self.input_dim), dtype=self._be.dtype)
        for c, Xc in enumerate(Xcs):
            P[c, : ms[c]] = Xc - self._be.colmean(Xc)
        G = self._kmat_batch(P, a["inv_ls"][s], a["sf2"][s])
        if G is None:
            return [None] * len(Xcs)
        return [np.ascontiguousarray(G[c, :, :m, :m]) for c, m in enumerate(ms)]

    def _point_leaf(self, s: int, x: Any) -> bool:
        """True if every input stored in slot ``s`` equals ``x`` (a full leaf at one point).

        Splitting such a leaf cannot separate its data: the cut would halve identical inputs at
        random and every new duplicate would add leaves whose weights tie exactly at that point
        (so a top-K aggregation would jump there, against the continuity of eq. (6)).
        """
        n = self._cnt[s]
        X = self._a["X"][s, :n]
        return bool((X == x).all())

    def _replace_oldest(self, s: int, x: Any, y: Any) -> None:
        """Sliding window at a full one-point leaf: drop its oldest sample and append ``(x, y)``.

        All inputs of the leaf are equal, so its kernel matrix ``K~ = sigma_f^2 1 1^T +
        sigma_n^2 I`` and hence its Cholesky factors are unchanged; only ``z = L^{-1} y`` is
        recomputed (one triangular solve per output, O(n_bar^2)).  No split, no hyperparameter
        step.  The dropped sample is counted in :attr:`num_discarded`.
        """
        a = self._a
        n = self._cnt[s]
        a["Y"][s, : n - 1] = self._be.copy(a["Y"][s, 1:n])
        a["Y"][s, n - 1] = y
        a["z"][s, :, :n] = self._be.solve_all(s, n, self._be.copy(a["Y"][s, :n].T))  # a C-contiguous [p, n] copy
        a["meta"][3] += 1
        self._st["ver"] += 1
        self._grow_tick(s)
