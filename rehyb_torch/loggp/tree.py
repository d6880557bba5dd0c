"""Routing tree of the LoG-GP: node arrays, eq. (6) ramps, leaf weights, balancing.

Paper 1 Sec. III-B step 1) (a sample descends by Bernoulli draws from ``p_n(x)`` of eq. (6)),
the weights ``omega_l(x)`` of eq. (9) (products of ``p_n`` along the path), their top-K
truncation (``max_active_leaves``), and weight-preserving rotations that keep the tree shallow
on monotone inputs.  The tree lives in the node buffers ``split_dim``, ``split_val``,
``overlap``, ``child [2S, 2]``, ``parent``, ``node_slot`` (see :mod:`.store`), mirrored in Python
lists for fast scalar access.  Mixed into :class:`rehyb_torch.loggp.LoGGP`.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["TreeMixin"]

_POOL = 1024  # uniforms drawn from the generator at a time (buffer rng_pool)


class TreeMixin:
    """Tree structure, routing (eq. (6)), leaf weights (eq. (9)) and rotations of :class:`LoGGP`."""

    # ------------------------------------------------------------------------------------------
    # tree queries
    # ------------------------------------------------------------------------------------------

    @property
    def num_leaves(self) -> int:
        return (int(self._a["meta"][0]) + 1) // 2

    def leaf_ids(self) -> list[int]:
        """Ids (node indices) of all leaves, ascending."""
        return [i for i, c in enumerate(self._cl) if c < 0]

    def leaf_depths(self) -> dict[int, int]:
        """Depth of every leaf (edges from the root), keyed by leaf id; ``max(...values())`` is the tree depth."""
        par = self.parent.tolist()
        out: dict[int, int] = {}
        for leaf in self.leaf_ids():
            d, n = 0, leaf
            while n > 0:
                n, d = par[n], d + 1
            out[leaf] = d
        return out

    # ------------------------------------------------------------------------------------------
    # random numbers (explicit torch.Generator, pooled)
    # ------------------------------------------------------------------------------------------

    def _uniform(self) -> float:
        a = self._a
        i = int(a["rng_idx"][0])
        if i >= _POOL:
            self.rng_pool.copy_(torch.rand(_POOL, generator=self._gen, dtype=torch.float64))
            i = 0
        a["rng_idx"][0] = i + 1
        return float(a["rng_pool"][i])

    def _uniforms(self, k: int) -> np.ndarray:
        """``k`` draws of :meth:`_uniform` at once (same values, same pool state afterwards)."""
        a = self._a
        out = np.empty(k)
        got = 0
        while got < k:
            i = int(a["rng_idx"][0])
            if i >= _POOL:
                self.rng_pool.copy_(torch.rand(_POOL, generator=self._gen, dtype=torch.float64))
                i = 0
            take = min(k - got, _POOL - i)
            pool = a["rng_pool"] if self._be.is_numpy else a["rng_pool"].cpu().numpy()
            out[got : got + take] = pool[i : i + take]
            a["rng_idx"][0] = i + take
            got += take
        return out

    def _rng_snapshot(self, k: int = _POOL + 1) -> tuple[int, Any, Tensor | None]:
        """State needed to undo ``k`` draws: the pool index, plus the pool and the generator
        state only if the draws will refill the pool."""
        i = int(self._a["rng_idx"][0])
        if i + k <= _POOL:
            return i, None, None
        return i, self._be.copy(self._a["rng_pool"]), self._gen.get_state()

    def _rng_restore(self, snap: tuple[int, Any, Tensor | None]) -> None:
        self._a["rng_idx"][0] = snap[0]
        if snap[2] is not None:
            self._a["rng_pool"][:] = snap[1]
            self._gen.set_state(snap[2])

    # ------------------------------------------------------------------------------------------
    # routing, eq. (6)
    # ------------------------------------------------------------------------------------------
    def _rebuild_lists(self) -> None:
        """Python-list mirrors of the tree arrays and leaf counts (fast scalar access for routing;
        the buffers stay the saved state and are written alongside at every change)."""
        nn_ = int(self.meta[0])
        ch = self.child[:nn_].cpu().tolist()
        self._cl = [c[0] for c in ch]
        self._cr = [c[1] for c in ch]
        self._sd = self.split_dim[:nn_].cpu().tolist()
        self._sv = self.split_val[:nn_].cpu().tolist()
        self._ov = self.overlap[:nn_].cpu().tolist()
        self._ns = self.node_slot[:nn_].cpu().tolist()
        self._cnt = self.count.cpu().tolist()
        self._par = self.parent[:nn_].cpu().tolist()
        if nn_:
            self._par[0] = -1
        # leaves per subtree (post-order from the root; node ids are not topologically ordered
        # after rotations)
        nl = [0] * nn_
        order, stack = [], [0] if nn_ else []
        while stack:
            nd = stack.pop()
            order.append(nd)
            if self._cl[nd] >= 0:
                stack.append(self._cl[nd])
                stack.append(self._cr[nd])
        for nd in reversed(order):
            nl[nd] = 1 if self._cl[nd] < 0 else nl[self._cl[nd]] + nl[self._cr[nd]]
        self._nl = nl

    def _prob_right(self, node: int, xj: float) -> float:
        """p_n(x) of eq. (6): continuous ramp clamp(0.5 + (x_j - s)/o, 0, 1) toward the right child."""
        s = self._sv[node]
        o = self._ov[node]
        if o > 0.0:
            v = 0.5 + (xj - s) / o
            return 0.0 if v <= 0.0 else (min(1.0, v))
        return 1.0 if xj > s else (0.0 if xj < s else 0.5)

    def _route_from(self, node: int, x: Any) -> int:
        """Step 1): descend by Bernoulli draws from p_n(x) until a leaf is reached."""
        cl, cr, sd, sv, ov = self._cl, self._cr, self._sd, self._sv, self._ov
        while True:
            left = cl[node]
            if left < 0:
                return node
            o = ov[node]
            xj = float(x[sd[node]])
            if o > 0.0:
                pr = 0.5 + (xj - sv[node]) / o
            else:
                s_ = sv[node]
                pr = 1.0 if xj > s_ else (0.0 if xj < s_ else 0.5)
            if pr >= 1.0:
                node = cr[node]
            elif pr <= 0.0:
                node = left
            else:
                node = cr[node] if self._uniform() < pr else left

    def _leaf_weights(self, x: Any, leaves: set[int] | None = None) -> list[tuple[int, float]]:
        """Leaves with positive weight w_m(x) = product of p_n along the path (eq. (9))."""
        cl, cr, sd = self._cl, self._cr, self._sd
        out: list[tuple[int, float]] = []
        stack = [(0, 1.0)]
        while stack:
            node, w = stack.pop()
            left = cl[node]
            if left < 0:
                if leaves is None or node in leaves:
                    out.append((node, w))
                continue
            pr = self._prob_right(node, float(x[sd[node]]))
            if pr < 1.0:
                stack.append((left, w * (1.0 - pr)))
            if pr > 0.0:
                stack.append((cr[node], w * pr))
        return out

    def _pred_weights(self, x: Any, leaves: set[int] | None = None) -> list[tuple[int, float]]:
        """Aggregation weights of a prediction at ``x``: all of :meth:`_leaf_weights`, or with
        ``max_active_leaves = K`` the K largest, each minus the (K+1)-th largest weight.

        Best-first descent: a node's path weight bounds every leaf below it, so the leaves come
        out in decreasing weight (ties by node id) and the search stops at the (K+1)-th.  The
        subtraction makes a leaf's weight reach 0 exactly where it drops out of the top K, so the
        aggregate stays continuous in x.  If the K+1 largest weights all tie (duplicate-input
        leaves), the K first keep their weights.
        """
        K = self.max_active_leaves
        if K is None:
            return self._leaf_weights(x, leaves)
        cl, cr, sd = self._cl, self._cr, self._sd
        heap: list[tuple[float, int]] = [(-1.0, 0)]
        out: list[tuple[int, float]] = []
        pop, push = heapq.heappop, heapq.heappush
        cap = 4 * K + 32
        while heap:
            if len(heap) > cap:
                # many leaves overlap x (e.g. duplicate inputs): finish with the vectorised
                # routing of this one query (ties broken by node id, as in the batched path)
                xq = np.asarray(x if self._be.is_numpy else x.cpu().numpy(), dtype=np.float64).reshape(1, -1)
                _, Nd, W = self._route_batch(xq, leaves)
                return list(zip(Nd.tolist(), W.tolist()))
            nw, node = pop(heap)
            left = cl[node]
            if left < 0:
                if leaves is None or node in leaves:
                    out.append((node, -nw))
                    if len(out) > K:
                        break
                continue
            pr = self._prob_right(node, float(x[sd[node]]))
            if pr < 1.0:
                push(heap, (nw * (1.0 - pr), left))
            if pr > 0.0:
                push(heap, (nw * pr, cr[node]))
        if len(out) <= K:
            return out
        t = out[K][1]
        top = [(leaf, w - t) for leaf, w in out[:K] if w > t]
        return top if top else out[:K]

    def active_leaves(self, x: Any) -> list[int]:
        """Set A_x = {l : omega_l(x) > 0} (paper 3 Sec. III-C, Algorithm 1 line 6), sorted ids.

        Args:
            x: ``[d]`` query point.
        """
        return sorted(leaf for leaf, _ in self._leaf_weights(self._check_point(x)))

    def leaf_weights(self, x: Any) -> dict[int, float]:
        """``{leaf_id: omega_l(x)}`` for the leaves with positive weight at ``x`` ``[d]``."""
        return dict(self._leaf_weights(self._check_point(x)))

    def _leaf_set(self, leaves: Iterable[int] | None) -> set[int] | None:
        if leaves is None:
            return None
        sub = {int(leaf) for leaf in leaves}
        valid = set(self.leaf_ids())
        bad = sub - valid
        if bad:
            raise ValueError(f"leaves contains ids that are not leaves: {sorted(bad)[:10]}")
        return sub

    def _route_batch(self, xq: np.ndarray, sub: set[int] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All (query, leaf, weight) triples with positive weight, vectorised over the queries."""
        t = self._a
        if self._be.is_numpy:
            ch, sd, sv, ov = t["child"], t["split_dim"], t["split_val"], t["overlap"]
        else:
            ch, sd, sv, ov = (t[k].cpu().numpy() for k in ("child", "split_dim", "split_val", "overlap"))
        M = xq.shape[0]
        pts = np.arange(M)
        nodes = np.zeros(M, dtype=np.int64)
        w = np.ones(M)
        done_p, done_n, done_w = [], [], []
        while pts.size:
            left = ch[nodes, 0]
            leaf = left < 0
            if leaf.any():
                done_p.append(pts[leaf])
                done_n.append(nodes[leaf])
                done_w.append(w[leaf])
            inner = ~leaf
            pts, nodes, w, left = pts[inner], nodes[inner], w[inner], left[inner]
            if not pts.size:
                break
            xj = xq[pts, sd[nodes]]
            o = ov[nodes]
            s = sv[nodes]
            with np.errstate(divide="ignore", invalid="ignore"):
                ramp = np.clip(0.5 + (xj - s) / o, 0.0, 1.0)
            pr = np.where(o > 0, ramp, np.where(xj > s, 1.0, np.where(xj < s, 0.0, 0.5)))
            right = ch[nodes, 1]
            gl, gr = pr < 1.0, pr > 0.0
            pts = np.concatenate([pts[gl], pts[gr]])
            nodes = np.concatenate([left[gl], right[gr]])
            w = np.concatenate([w[gl] * (1.0 - pr[gl]), w[gr] * pr[gr]])
        P = np.concatenate(done_p) if done_p else np.zeros(0, dtype=np.int64)
        Nd = np.concatenate(done_n) if done_n else np.zeros(0, dtype=np.int64)
        W = np.concatenate(done_w) if done_w else np.zeros(0)
        if sub is not None:
            keep = np.isin(Nd, np.fromiter(sub, dtype=np.int64, count=len(sub)))
            P, Nd, W = P[keep], Nd[keep], W[keep]
        K = self.max_active_leaves
        if K is not None and P.size:
            P, Nd, W = self._top_k(P, Nd, W, M, K)
        return P, Nd, W

    @staticmethod
    def _top_k(P: np.ndarray, Nd: np.ndarray, W: np.ndarray, M: int, K: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised :meth:`_pred_weights` truncation: per query the K largest weights (ties by
        node id) minus the (K+1)-th largest."""
        order = np.lexsort((Nd, -W, P))
        P, Nd, W = P[order], Nd[order], W[order]
        starts = np.concatenate([[0], np.flatnonzero(np.diff(P)) + 1])
        cnt = np.diff(np.concatenate([starts, [P.size]]))
        if not (cnt > K).any():
            return P, Nd, W
        rank = np.arange(P.size) - np.repeat(starts, cnt)
        t = np.zeros(M)
        over = cnt > K
        t[P[starts[over]]] = W[starts[over] + K]
        keep = rank < K
        P, Nd, W0 = P[keep], Nd[keep], W[keep]
        W = W0 - t[P]
        pos = np.zeros(M, dtype=bool)
        pos[P[W > 0]] = True
        tie = ~pos[P]  # all K + 1 largest equal: keep the first K with their weights
        W = np.where(tie, W0, W)
        keep = (W > 0) | tie
        return P[keep], Nd[keep], W[keep]

    # ------------------------------------------------------------------------------------------
    # balancing by weight-preserving rotations (monotone inputs such as time)
    # ------------------------------------------------------------------------------------------
    def _ramps_disjoint(self, lo_node: int, hi_node: int) -> bool:
        """True if the ramp of eq. (6) at ``lo_node`` lies entirely below the one at ``hi_node``
        (same split dimension): then ``p_lo = 1`` wherever ``p_hi > 0``."""
        return self._sd[lo_node] == self._sd[hi_node] and self._sv[hi_node] - 0.5 * self._ov[hi_node] >= self._sv[lo_node] + 0.5 * self._ov[lo_node]

    def _set_node(self, nd: int, j: int, sv: float, o: float, left: int, right: int) -> None:
        a = self._a
        a["split_dim"][nd], a["split_val"][nd], a["overlap"][nd] = j, sv, o
        a["child"][nd, 0], a["child"][nd, 1] = left, right
        a["parent"][left] = nd
        a["parent"][right] = nd
        self._sd[nd], self._sv[nd], self._ov[nd], self._cl[nd], self._cr[nd] = j, sv, o, left, right
        self._par[left] = nd
        self._par[right] = nd
        self._nl[nd] = self._nl[left] + self._nl[right]

    def _rotate_left(self, A: int) -> None:
        """``A(X, R(B, C)) -> A(R(X, B), C)``: A takes R's cut, R takes A's (node ids of the
        leaves and of A are kept).  Every leaf weight of eq. (9) is unchanged when the two ramps
        are disjoint (checked by the caller)."""
        R = self._cr[A]
        X, B, C = self._cl[A], self._cl[R], self._cr[R]
        jA, sA, oA = self._sd[A], self._sv[A], self._ov[A]
        jR, sR, oR = self._sd[R], self._sv[R], self._ov[R]
        self._set_node(R, jA, sA, oA, X, B)
        self._set_node(A, jR, sR, oR, R, C)

    def _rotate_right(self, A: int) -> None:
        """``A(Lc(Y, B), Z) -> A(Y, Lc(B, Z))`` (mirror of :meth:`_rotate_left`)."""
        Lc = self._cl[A]
        Y, B, Z = self._cl[Lc], self._cr[Lc], self._cr[A]
        jA, sA, oA = self._sd[A], self._sv[A], self._ov[A]
        jL, sL, oL = self._sd[Lc], self._sv[Lc], self._ov[Lc]
        self._set_node(Lc, jA, sA, oA, B, Z)
        self._set_node(A, jL, sL, oL, Y, Lc)

    def _rebalance(self, node: int) -> None:
        """Walk from ``node`` to the root; where one side holds more than twice the leaves of the
        other (+1) and a single rotation is weight-preserving (same split dimension, disjoint
        ramps, the outer grandchild at least as large as the inner one), rotate.  On a monotone
        input the splits all happen at the end of a chain; this keeps the depth logarithmic."""
        cl, cr, nl = self._cl, self._cr, self._nl
        nd = node
        while nd >= 0:
            for _ in range(4):
                L, R = cl[nd], cr[nd]
                if L < 0:
                    break
                if nl[R] > 2 * nl[L] + 1 and cl[R] >= 0 and nl[cr[R]] >= nl[cl[R]] and self._ramps_disjoint(nd, R):
                    self._rotate_left(nd)
                elif nl[L] > 2 * nl[R] + 1 and cl[L] >= 0 and nl[cl[L]] >= nl[cr[L]] and self._ramps_disjoint(L, nd):
                    self._rotate_right(nd)
                else:
                    break
            nd = self._par[nd]
