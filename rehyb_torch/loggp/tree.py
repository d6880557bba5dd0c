"""Routing tree of the LoG-GP: node arrays, eq. (6) ramps, leaf weights, balancing.

Paper 1 Sec. III-B step 1) (a sample descends by Bernoulli draws from ``p_n(x)`` of eq. (6)),
the weights ``omega_l(x)`` of eq. (9) (products of ``p_n`` along the path), their top-K
truncation (``max_active_leaves``), and weight-preserving rotations that keep the tree shallow
on monotone inputs.  The tree lives in the node buffers ``split_dim``, ``split_val``,
``overlap``, ``child [2S, 2]``, ``parent``, ``node_slot`` (see :mod:`.store`), mirrored in Python
lists for fast scalar access.  :class:`Routing` holds the routing code itself;
:class:`TreeMixin` (mixed into :class:`rehyb_torch.loggp.LoGGP`) and :class:`TreeStructure` (the
tree of the networked scheme, whose leaves live outside it) both run it.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .leaf import GPHyper, LeafGP

__all__ = ["Routing", "TreeMixin", "TreeStructure"]

_POOL = 1024  # uniforms drawn from the generator at a time (buffer rng_pool)


def _floats(x: Any) -> list[float]:
    """``x`` (array, tensor or sequence ``[d]``) as Python floats: the routing loops read one
    coordinate per visited node, and a list read is cheaper than an array element."""
    return x.tolist() if hasattr(x, "tolist") else [float(v) for v in x]


class Routing:
    """Eq. (6) ramps and eq. (9) weights on Python-list node arrays ``_cl``/``_cr`` (children,
    -1 at a leaf), ``_sd``, ``_sv``, ``_ov`` (split dimension, value, overlap width); a subclass
    supplies them and ``_uniform()`` (one U(0, 1) draw for the Bernoulli routing of step 1)).
    Shared by :class:`LoGGP` (through :class:`TreeMixin`) and :class:`TreeStructure`."""

    _cl: list[int]
    _cr: list[int]
    _sd: list[int]
    _sv: list[float]
    _ov: list[float]
    _uniform: Callable[[], float]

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
        if cl[node] < 0:
            return node
        xl = _floats(x)
        while True:
            left = cl[node]
            if left < 0:
                return node
            o = ov[node]
            xj = xl[sd[node]]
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
        xl = _floats(x)
        while stack:
            node, w = stack.pop()
            left = cl[node]
            if left < 0:
                if leaves is None or node in leaves:
                    out.append((node, w))
                continue
            pr = self._prob_right(node, xl[sd[node]])
            if pr < 1.0:
                stack.append((left, w * (1.0 - pr)))
            if pr > 0.0:
                stack.append((cr[node], w * pr))
        return out

    @staticmethod
    def _check_pointers(cl: list[int], cr: list[int], par: list[int], sd: list[int], ov: list[float], d: int,
                        what: str) -> list[int]:
        """Leaves reached from the root (node 0) of node lists of length ``N``, after checking
        that they form one tree: every node reached once (no cycle, no shared child), children in
        ``(0, N)`` with ``par`` pointing back, inner nodes with ``0 <= sd < d`` and ``ov >= 0``.
        A violation raises ValueError starting with ``what``."""
        n = len(cl)
        seen = [False] * n
        stack = [0]
        leaves = []
        while stack:
            v = stack.pop()
            if seen[v]:
                raise ValueError(f"{what}: tree pointers form a cycle or a shared child at node {v}")
            seen[v] = True
            lc, rc = cl[v], cr[v]
            if lc < 0 and rc < 0:
                leaves.append(v)
                continue
            if not (0 < lc < n and 0 < rc < n and lc != rc):
                raise ValueError(f"{what}: tree node {v} has invalid children {[lc, rc]}")
            if par[lc] != v or par[rc] != v:
                raise ValueError(f"{what}: parent pointers of the children of node {v} are inconsistent")
            if not (0 <= sd[v] < d) or not ov[v] >= 0.0:
                raise ValueError(f"{what}: inner node {v} has split_dim={sd[v]}, overlap={ov[v]}")
            stack.append(lc)
            stack.append(rc)
        if not all(seen):
            raise ValueError(f"{what}: nodes unreachable from the root")
        return leaves

    @staticmethod
    def _route_arrays(ch: np.ndarray, sd: np.ndarray, sv: np.ndarray, ov: np.ndarray,
                      xq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eq. (9) vectorised over the queries ``xq [M, d]`` on node arrays ``child [N, 2]``,
        ``split_dim``, ``split_val``, ``overlap`` ``[N]``: every (query, leaf, weight) triple with
        positive path weight, as ``P [T]`` (query index), ``Nd [T]`` (leaf id), ``W [T]``."""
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
        return P, Nd, W


class TreeMixin(Routing):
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
        cl, cr, sd, sv, ov = self._cl, self._cr, self._sd, self._sv, self._ov
        heap: list[tuple[float, int]] = [(-1.0, 0)]
        out: list[tuple[int, float]] = []
        pop, push = heapq.heappop, heapq.heappush
        cap = 4 * K + 32
        xl = _floats(x)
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
            # p_n(x) of eq. (6), as _prob_right (inlined: this search runs at every prediction)
            xj = xl[sd[node]]
            o = ov[node]
            if o > 0.0:
                pr = 0.5 + (xj - sv[node]) / o
                pr = 0.0 if pr <= 0.0 else min(1.0, pr)
            else:
                s_ = sv[node]
                pr = 1.0 if xj > s_ else (0.0 if xj < s_ else 0.5)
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
        P, Nd, W = self._route_arrays(ch, sd, sv, ov, xq)
        M = xq.shape[0]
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


@dataclass
class TreeStructure(Routing):
    """Routing part of a LoG-GP whose leaves live elsewhere (paper 3 Sec. III-B): binary tree,
    node 0 the root, leaf ids are node ids, leaf data in :class:`~rehyb_torch.loggp.leaf.LeafGP`
    objects held by their owners.

    Per node ``i``: ``dim[i]``, ``val[i]``, ``ovl[i]`` (cut dimension, split value, overlap width of
    the eq. (6) ramp ``p_right = clamp(0.5 + (x_j - s) / o, 0, 1)``), ``left[i]``, ``right[i]``
    (children, -1 for a leaf), ``parent[i]``.  Weights and routing are :class:`Routing`'s, the
    same code as :class:`LoGGP`'s; the leaf weight omega_l(x) is the product of the ramps along
    the path (eq. (9)).
    """

    overlap_ratio: float = 0.01
    dim: list[int] = field(default_factory=lambda: [-1])
    val: list[float] = field(default_factory=lambda: [0.0])
    ovl: list[float] = field(default_factory=lambda: [1.0])
    left: list[int] = field(default_factory=lambda: [-1])
    right: list[int] = field(default_factory=lambda: [-1])
    parent: list[int] = field(default_factory=lambda: [-1])

    def __post_init__(self) -> None:
        # the same list objects under the names :class:`Routing` reads (lists are only mutated in place)
        self._cl, self._cr, self._sd, self._sv, self._ov = self.left, self.right, self.dim, self.val, self.ovl

    @property
    def num_nodes(self) -> int:
        return len(self.dim)

    def is_leaf(self, i: int) -> bool:
        return self.left[i] < 0

    def leaf_ids(self) -> list[int]:
        """Ids of all current leaves, ascending."""
        return [i for i in range(self.num_nodes) if self.left[i] < 0]

    def p_right(self, i: int, xj: float) -> float:
        """Routing ramp of node ``i``, eq. (6): clamp(0.5 + (x_j - s) / o, 0, 1)."""
        return self._prob_right(i, xj)

    def weights(self, x: Sequence[float]) -> dict[int, float]:
        """Leaf weights omega_l(x) > 0 for one input (``d`` floats), leaves from left to right."""
        return dict(reversed(self._leaf_weights(x)))

    def _uniform(self) -> float:
        return float(torch.rand((), generator=self.__dict__["_gen"], dtype=torch.float64))

    def route_sample(self, x: Sequence[float], gen: torch.Generator) -> int:
        """Assign one new data point to a leaf by Bernoulli draws from the ramps (step 1); a draw
        from ``gen`` only where ``0 < p_right < 1``."""
        self.__dict__["_gen"] = gen
        try:
            return self._route_from(0, x)
        finally:
            del self.__dict__["_gen"]

    def _triples(self, X: Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ch = np.array([self.left, self.right], dtype=np.int64).T
        sd = np.array(self.dim, dtype=np.int64)
        return self._route_arrays(ch, sd, np.array(self.val), np.array(self.ovl),
                                  X.detach().cpu().numpy().astype(np.float64, copy=False))

    def weights_batch(self, X: Tensor) -> tuple[list[int], Tensor]:
        """Leaf weights for a batch ``X [m, d]``: (leaf ids from left to right, ``W [m, n_leaves]``)."""
        P, Nd, W = self._triples(X)
        leaves: list[int] = []
        stack = [0]
        while stack:
            i = stack.pop()
            if self.left[i] < 0:
                leaves.append(i)
            else:
                stack += (self.right[i], self.left[i])
        col = np.zeros(self.num_nodes, dtype=np.int64)
        col[leaves] = np.arange(len(leaves))
        dense = np.zeros((X.shape[0], len(leaves)))
        dense[P, col[Nd]] = W
        return leaves, torch.from_numpy(dense).to(dtype=X.dtype, device=X.device)

    def active_leaves_batch(self, X: Tensor) -> set[int]:
        """Union over ``X [m, d]`` of A_x = {l : omega_l(x) > 0} (Algorithm 1, lines 6-7)."""
        return set(self._triples(X)[1].tolist())

    def split(self, i: int, leaf: LeafGP, hyp: GPHyper, gen: torch.Generator) -> tuple[int, int, LeafGP, LeafGP]:
        """Split leaf ``i`` along its widest dimension at the mean (overlap = extent * ratio).

        Returns ``(left_id, right_id, left_leaf, right_leaf)``; children are refactorised.
        """
        n = leaf.n
        X = leaf.X[:n]
        ext = X.max(0).values - X.min(0).values
        j = int(torch.argmax(ext))
        s = float(X[:, j].mean())
        o = max(float(ext[j]) * self.overlap_ratio, 1e-9)
        pr = (0.5 + (X[:, j] - s) / o).clamp(0.0, 1.0)
        u = torch.rand(n, generator=gen, dtype=torch.float64).to(pr.dtype)
        go_right = u < pr
        lid, rid = self.num_nodes, self.num_nodes + 1
        self.dim[i], self.val[i], self.ovl[i], self.left[i], self.right[i] = j, s, o, lid, rid
        for _ in range(2):
            self.dim.append(-1)
            self.val.append(0.0)
            self.ovl.append(1.0)
            self.left.append(-1)
            self.right.append(-1)
            self.parent.append(i)
        p = leaf.Y.shape[1]
        children = []
        for mask in (~go_right, go_right):
            c = LeafGP.empty(leaf.capacity, X.shape[1], p, X.dtype, X.device)
            k = int(mask.sum())
            c.X[:k] = X[mask]
            c.Y[:k] = leaf.Y[:n][mask]
            c.ids[:k] = leaf.ids[:n][mask]
            c.n = k
            c.refactor(hyp)
            children.append(c)
        return lid, rid, children[0], children[1]

    def is_descendant(self, i: int, ancestor: int | set[int]) -> bool:
        """True if node ``i`` equals ``ancestor`` (or one node of a set) or lies below it."""
        anc = {ancestor} if isinstance(ancestor, int) else ancestor
        while i >= 0:
            if i in anc:
                return True
            i = self.parent[i]
        return False

    def to_dict(self) -> dict[str, Tensor]:
        """Tensor-only state (loads with ``torch.load(..., weights_only=True)``)."""
        return {
            "dim": torch.tensor(self.dim, dtype=torch.int64),
            "val": torch.tensor(self.val, dtype=torch.float64),
            "ovl": torch.tensor(self.ovl, dtype=torch.float64),
            "left": torch.tensor(self.left, dtype=torch.int64),
            "right": torch.tensor(self.right, dtype=torch.int64),
            "parent": torch.tensor(self.parent, dtype=torch.int64),
            "overlap_ratio": torch.tensor(self.overlap_ratio, dtype=torch.float64),
        }

    @staticmethod
    def from_dict(d: dict[str, Tensor], input_dim: int) -> TreeStructure:
        """Inverse of :meth:`to_dict` for inputs of dimension ``input_dim``; an inconsistent record
        (array lengths, root, pointers, a split that is not finite with overlap > 0) raises ValueError."""
        tree = TreeStructure(
            overlap_ratio=float(d["overlap_ratio"]),
            dim=[int(v) for v in d["dim"]],
            val=[float(v) for v in d["val"]],
            ovl=[float(v) for v in d["ovl"]],
            left=[int(v) for v in d["left"]],
            right=[int(v) for v in d["right"]],
            parent=[int(v) for v in d["parent"]],
        )
        n, what = tree.num_nodes, "invalid checkpoint"
        if n < 1 or not all(len(a) == n for a in (tree.val, tree.ovl, tree.left, tree.right, tree.parent)) or tree.parent[0] != -1:
            raise ValueError(f"{what}: tree arrays must have one length and node 0 must be the root without parent")
        tree._check_pointers(tree.left, tree.right, tree.parent, tree.dim, tree.ovl, input_dim, what)
        if any(c >= 0 and not (math.isfinite(v) and 0 < o < math.inf) for c, v, o in zip(tree.left, tree.val, tree.ovl)):
            raise ValueError(f"{what}: an inner node has a non-finite split value or an overlap that is not finite and > 0")
        return tree
