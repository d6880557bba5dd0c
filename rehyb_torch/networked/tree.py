"""Locally growing tree of GPs with *movable* leaves (paper 3 Sec. III-B, eqs. (6)-(8), (13)).

The networked scheme of paper 3 needs a LoG-GP whose leaf models can live in different places
(local memory, cloud, network). This module therefore separates

* :class:`TreeStructure` -- the routing part of a LoG-GP (split dimension, split value, overlap
  width per internal node; a few floats per node, shared by the local system and the cloud), and
* :class:`LeafGP` -- the data of one leaf: inputs ``X [n, d]``, targets ``Y [n, p]``, the global
  sample ids ``ids [n]``, the Cholesky factor ``L`` of ``K + sigma_y^2 I`` and ``z = L^{-1} Y``.

The aggregation of eq. (8) over *all* leaves (full tree) and of eq. (13) over a subset of leaves
(the locally available ones) are the same function, :func:`aggregate`, called with different leaf
maps. The routing probability of a node cutting dimension ``j`` at ``s`` with overlap ``o`` is the
continuous ramp ``p_right(x) = clamp(0.5 + (x_j - s) / o, 0, 1)`` (Lipschitz, as required by the
LoG-GP); the leaf weight ``omega_l(x)`` is the product of the probabilities along the path.

Leaf GP maths (eqs. (6)-(7)), all outputs share one kernel (the paper's hyperparameters are equal
for all outputs), so one Cholesky factor serves the ``p`` outputs:

    v = L^{-1} k(X, x),   mu_l(x) = v^T z,   sigma_l^2(x) = sigma_f^2 - v^T v.

Adding a point is a rank-one extension of ``L`` (O(n^2)); a leaf with ``n_bar`` points is split
along its widest dimension at the mean, points being assigned to the children by sampling the
routing probability with an explicit :class:`torch.Generator`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from rehyb_torch.gp import bounds as gp_bounds
from rehyb_torch.gp.kernels import se_ard_kernel

__all__ = ["GPHyper", "LeafGP", "TreeStructure", "aggregate", "aggregate_batch"]


@dataclass(frozen=True)
class GPHyper:
    """Squared-exponential hyperparameters shared by all leaves (paper 3 Sec. III-A).

    ``lengthscale`` has shape ``[d]``; ``signal_std`` is sigma_f, ``noise_std`` is sigma_y.
    """

    lengthscale: tuple[float, ...]
    signal_std: float = 1.0
    noise_std: float = 0.05

    def __post_init__(self) -> None:
        if len(self.lengthscale) == 0 or any(not (l > 0 and math.isfinite(l)) for l in self.lengthscale):
            raise ValueError(f"lengthscale must be a non-empty sequence of positive finite floats, got {self.lengthscale}")
        if not (self.signal_std > 0 and math.isfinite(self.signal_std)):
            raise ValueError(f"signal_std must be positive and finite, got {self.signal_std}")
        if not (self.noise_std > 0 and math.isfinite(self.noise_std)):
            raise ValueError(f"noise_std must be positive and finite, got {self.noise_std}")

    @property
    def input_dim(self) -> int:
        return len(self.lengthscale)

    def kernel(self, X1: Tensor, X2: Tensor) -> Tensor:
        """k(x, x') of :func:`rehyb_torch.gp.kernels.se_ard_kernel` (exact diagonal): ``[n, d], [m, d] -> [n, m]``."""
        key = (X1.dtype, X1.device)
        cache = self.__dict__.setdefault("_ls", {})
        ls = cache.get(key)
        if ls is None:
            ls = cache[key] = torch.tensor(self.lengthscale, dtype=X1.dtype, device=X1.device)
        return se_ard_kernel(X1, X2, ls, self.signal_std**2, exact_diagonal=True)

    @property
    def kernel_lipschitz(self) -> float:
        """L_k: Lipschitz constant of k(., x') for the SE kernel, sigma_f^2 e^{-1/2} / min_i l_i
        (:func:`rehyb_torch.gp.bounds.kernel_lipschitz`)."""
        return gp_bounds.kernel_lipschitz(self.signal_std**2, self.lengthscale)


@dataclass
class LeafGP:
    """Data and factorisation of one local GP (eqs. (6)-(7)). Capacity ``n_bar`` samples.

    Shapes: ``X [n_bar, d]``, ``Y [n_bar, p]``, ``ids [n_bar]`` (int64), ``L [n_bar, n_bar]``
    (lower Cholesky factor of ``K + sigma_y^2 I``, first ``n`` rows/cols valid), ``z [n_bar, p]``.
    """

    X: Tensor
    Y: Tensor
    ids: Tensor
    L: Tensor
    z: Tensor
    n: int = 0
    version: int = 0  # bumped on every change; used by caches

    @staticmethod
    def empty(n_bar: int, d: int, p: int, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu") -> LeafGP:
        """An empty leaf with room for ``n_bar`` samples of ``d`` inputs and ``p`` outputs."""
        return LeafGP(
            X=torch.zeros(n_bar, d, dtype=dtype, device=device),
            Y=torch.zeros(n_bar, p, dtype=dtype, device=device),
            ids=torch.full((n_bar,), -1, dtype=torch.int64, device=device),
            L=torch.zeros(n_bar, n_bar, dtype=dtype, device=device),
            z=torch.zeros(n_bar, p, dtype=dtype, device=device),
        )

    @property
    def capacity(self) -> int:
        return int(self.X.shape[0])

    def add(self, x: Tensor, y: Tensor, sid: int, hyp: GPHyper) -> None:
        """Rank-one extension of the Cholesky factor with sample ``(x [d], y [p])``: O(n^2)."""
        n = self.n
        if n >= self.capacity:
            raise ValueError(f"leaf is full (capacity {self.capacity})")
        c = hyp.signal_std**2 + hyp.noise_std**2
        if n == 0:
            d_ = math.sqrt(c)
            self.L[0, 0] = d_
            self.z[0] = y / d_
        else:
            cached = self.__dict__.get("_last_v")
            if cached is not None and cached[0] == self.version and torch.equal(cached[1], x):
                l = cached[2]  # predict-then-update: v = L^{-1} k(X, x) of the last prediction at x
            else:
                l = self._solve_k(x, hyp)
            d2 = c - float(l @ l)
            d_ = math.sqrt(max(d2, 1e-12 * c))
            self.L[n, :n] = l
            self.L[n, n] = d_
            self.z[n] = (y - l @ self.z[:n]) / d_
        self.X[n] = x
        self.Y[n] = y
        self.ids[n] = sid
        self.n = n + 1
        self.version += 1

    def refactor(self, hyp: GPHyper) -> None:
        """Recompute ``L`` and ``z`` from ``X[:n], Y[:n]`` from scratch (O(n^3))."""
        n = self.n
        self.L.zero_()
        self.z.zero_()
        if n > 0:
            K = hyp.kernel(self.X[:n], self.X[:n])
            K = K + (hyp.noise_std**2) * torch.eye(n, dtype=K.dtype, device=K.device)
            Lc = torch.linalg.cholesky(K)
            self.L[:n, :n] = Lc
            self.z[:n] = torch.linalg.solve_triangular(Lc, self.Y[:n], upper=False)
        self.version += 1

    def predict(self, Xs: Tensor, hyp: GPHyper) -> tuple[Tensor, Tensor]:
        """Posterior mean ``[m, p]`` and latent variance ``[m]`` at ``Xs [m, d]``, eqs. (6)-(7)."""
        n = self.n
        m = Xs.shape[0]
        if n == 0:
            return (
                torch.zeros(m, self.Y.shape[1], dtype=Xs.dtype, device=Xs.device),
                torch.full((m,), hyp.signal_std**2, dtype=Xs.dtype, device=Xs.device),
            )
        k = hyp.kernel(self.X[:n], Xs)  # [n, m]
        v = torch.linalg.solve_triangular(self.L[:n, :n], k, upper=False)  # [n, m]
        mean = v.transpose(0, 1) @ self.z[:n]
        var = (hyp.signal_std**2 - v.pow(2).sum(0)).clamp_min(1e-12)
        return mean, var

    def _solve_k(self, x: Tensor, hyp: GPHyper) -> Tensor:
        """v = L^{-1} k(X, x) for one input ``x [d]`` -> ``[n]``.

        The kernel row is the single-point fast path of :meth:`GPHyper.kernel` (one GEMV with
        ``1 / l^2``, no ``[n, 1, d]`` difference tensor); the tests check that both agree.
        """
        n = self.n
        key = (x.dtype, x.device)
        cache = hyp.__dict__.setdefault("_inv_ls2", {})
        w = cache.get(key)
        if w is None:
            w = cache[key] = torch.tensor([1.0 / l**2 for l in hyp.lengthscale], dtype=x.dtype, device=x.device)
        diff = self.X[:n] - x
        k = torch.exp((diff * diff) @ w * -0.5)
        if hyp.signal_std != 1.0:
            k = k * hyp.signal_std**2
        return torch.linalg.solve_triangular(self.L[:n, :n], k.unsqueeze(-1), upper=False).squeeze(-1)

    def predict_one(self, x: Tensor, hyp: GPHyper) -> tuple[Tensor, float]:
        """Fast single-input path of :meth:`predict`: ``x [d] -> (mean [p], var float)``.

        Keeps ``v = L^{-1} k(X, x)`` so that an :meth:`add` at the same ``x`` right after reuses it
        (predict-then-update).
        """
        n = self.n
        if n == 0:
            return torch.zeros(self.Y.shape[1], dtype=x.dtype, device=x.device), hyp.signal_std**2
        v = self._solve_k(x, hyp)
        self.__dict__["_last_v"] = (self.version, x.clone(), v)
        var = max(hyp.signal_std**2 - float(v @ v), 1e-12)
        return v @ self.z[:n], var

    def alpha(self) -> Tensor:
        """alpha = (K + sigma_y^2 I)^{-1} Y = L^{-T} z: ``[n, p]``."""
        n = self.n
        return torch.linalg.solve_triangular(self.L[:n, :n].transpose(0, 1), self.z[:n], upper=True)

    def mean_lipschitz(self, hyp: GPHyper) -> Tensor:
        """Per-output Lipschitz bound of mu_l: ``||alpha||_1 L_k`` (``[p]``), used in eqs. (12), (21)."""
        if self.n == 0:
            return torch.zeros(self.Y.shape[1], dtype=self.Y.dtype, device=self.Y.device)
        return gp_bounds.mean_lipschitz(self.alpha(), hyp.kernel_lipschitz, dim=0)

    def clone(self) -> LeafGP:
        return LeafGP(self.X.clone(), self.Y.clone(), self.ids.clone(), self.L.clone(), self.z.clone(), self.n, self.version)

    def to_dict(self, full: bool = False) -> dict[str, Tensor]:
        """Wire / checkpoint format (tensors only): valid rows of X, Y, ids; ``full`` adds the
        factor ``L [n, n]`` and ``z [n, p]`` so that the rebuilt leaf is bit-identical."""
        n = self.n
        out = {"X": self.X[:n].clone(), "Y": self.Y[:n].clone(), "ids": self.ids[:n].clone()}
        if full:
            out["L"] = self.L[:n, :n].clone()
            out["z"] = self.z[:n].clone()
        return out

    @staticmethod
    def from_dict(data: dict[str, Tensor], n_bar: int, hyp: GPHyper) -> LeafGP:
        """Rebuild a leaf from :meth:`to_dict` output: refactorised, or with the given ``L``, ``z``
        after checking them (finite, lower triangular, ``L L^T = K + sigma_y^2 I`` and ``L z = Y``
        to 1e-8 relative) -- a corrupted factor raises ValueError."""
        X, Y, ids = data["X"], data["Y"], data["ids"]
        if X.ndim != 2 or Y.ndim != 2 or ids.ndim != 1 or not (X.shape[0] == Y.shape[0] == ids.shape[0]):
            raise ValueError(f"leaf data must be X [n, d], Y [n, p], ids [n], got {tuple(X.shape)}, {tuple(Y.shape)}, {tuple(ids.shape)}")
        n = int(X.shape[0])
        if n > n_bar:
            raise ValueError(f"leaf data has {n} samples, more than n_bar={n_bar}")
        if not (bool(torch.isfinite(X).all()) and bool(torch.isfinite(Y).all())):
            raise ValueError("leaf data X and Y must be finite")
        leaf = LeafGP.empty(n_bar, X.shape[1], Y.shape[1], X.dtype, X.device)
        leaf.X[:n] = X
        leaf.Y[:n] = Y
        leaf.ids[:n] = ids.to(torch.int64)
        leaf.n = n
        if "L" in data and n > 0:
            L, z = data["L"].to(X.dtype), data["z"].to(X.dtype)
            if L.shape != (n, n) or z.shape != (n, Y.shape[1]) or not bool(torch.isfinite(L).all() and torch.isfinite(z).all()):
                raise ValueError(f"leaf factor must be finite L [{n}, {n}] and z [{n}, {Y.shape[1]}]")
            K = hyp.kernel(X, X) + hyp.noise_std**2 * torch.eye(n, dtype=X.dtype, device=X.device)
            scale = float(K.abs().max())
            if (bool((L.triu(1) != 0).any()) or bool((L.diagonal() <= 0).any())
                    or float((L @ L.T - K).abs().max()) > 1e-8 * scale
                    or float((L @ z - Y).abs().max()) > 1e-8 * max(1.0, float(Y.abs().max()))):
                raise ValueError("leaf factor L, z is inconsistent with X, Y (corrupted leaf record)")
            leaf.L[:n, :n] = L
            leaf.z[:n] = z
            leaf.version += 1
        else:
            leaf.refactor(hyp)
        return leaf


@dataclass
class TreeStructure:
    """Routing part of a LoG-GP: binary tree, node 0 the root (paper 3 Sec. III-B).

    Per node ``i``: ``dim[i]``, ``val[i]``, ``ovl[i]`` (cut dimension, split value, overlap width),
    ``left[i]``, ``right[i]`` (children, -1 for a leaf), ``parent[i]``. Leaf ids are node ids.
    """

    overlap_ratio: float = 0.01
    dim: list[int] = field(default_factory=lambda: [-1])
    val: list[float] = field(default_factory=lambda: [0.0])
    ovl: list[float] = field(default_factory=lambda: [1.0])
    left: list[int] = field(default_factory=lambda: [-1])
    right: list[int] = field(default_factory=lambda: [-1])
    parent: list[int] = field(default_factory=lambda: [-1])

    @property
    def num_nodes(self) -> int:
        return len(self.dim)

    def is_leaf(self, i: int) -> bool:
        return self.left[i] < 0

    def leaf_ids(self) -> list[int]:
        """Ids of all current leaves, ascending."""
        return [i for i in range(self.num_nodes) if self.left[i] < 0]

    def p_right(self, i: int, xj: float) -> float:
        """Routing ramp of node ``i``: clamp(0.5 + (x_j - s) / o, 0, 1)."""
        return min(1.0, max(0.0, 0.5 + (xj - self.val[i]) / self.ovl[i]))

    def weights(self, x: list[float]) -> dict[int, float]:
        """Leaf weights omega_l(x) > 0 for one input (Python list of ``d`` floats)."""
        out: dict[int, float] = {}
        stack = [(0, 1.0)]
        while stack:
            i, w = stack.pop()
            if self.left[i] < 0:
                out[i] = w
                continue
            pr = self.p_right(i, x[self.dim[i]])
            if pr > 0.0:
                stack.append((self.right[i], w * pr))
            if pr < 1.0:
                stack.append((self.left[i], w * (1.0 - pr)))
        return out

    def weights_batch(self, X: Tensor) -> tuple[list[int], Tensor]:
        """Leaf weights for a batch ``X [m, d]``: returns (leaf ids, ``W [m, n_leaves]``)."""
        m = X.shape[0]
        node_w = {0: torch.ones(m, dtype=X.dtype, device=X.device)}
        leaves: list[int] = []
        cols: list[Tensor] = []
        order = [0]
        while order:
            i = order.pop()
            w = node_w.pop(i)
            if self.left[i] < 0:
                leaves.append(i)
                cols.append(w)
                continue
            pr = (0.5 + (X[:, self.dim[i]] - self.val[i]) / self.ovl[i]).clamp(0.0, 1.0)
            node_w[self.right[i]] = w * pr
            node_w[self.left[i]] = w * (1.0 - pr)
            order.append(self.right[i])
            order.append(self.left[i])
        return leaves, torch.stack(cols, -1)

    def active_leaves_batch(self, X: Tensor) -> set[int]:
        """Union over ``X [m, d]`` of A_x = {l : omega_l(x) > 0} (Algorithm 1, lines 6-7)."""
        out: set[int] = set()
        stack: list[tuple[int, Tensor]] = [(0, X)]
        while stack:
            i, Xi = stack.pop()
            if Xi.shape[0] == 0:
                continue
            if self.left[i] < 0:
                out.add(i)
                continue
            pr = 0.5 + (Xi[:, self.dim[i]] - self.val[i]) / self.ovl[i]
            stack.append((self.right[i], Xi[pr > 0.0]))
            stack.append((self.left[i], Xi[pr < 1.0]))
        return out

    def route_sample(self, x: list[float], gen: torch.Generator) -> int:
        """Assign one new data point to a leaf by sampling the routing probabilities."""
        i = 0
        while self.left[i] >= 0:
            pr = self.p_right(i, x[self.dim[i]])
            if pr >= 1.0:
                i = self.right[i]
            elif pr <= 0.0:
                i = self.left[i]
            else:
                u = float(torch.rand((), generator=gen, dtype=torch.float64))
                i = self.right[i] if u < pr else self.left[i]
        return i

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

    def is_descendant(self, i: int, ancestor: int) -> bool:
        """True if node ``i`` equals ``ancestor`` or lies below it."""
        while i >= 0:
            if i == ancestor:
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
    def from_dict(d: dict[str, Tensor]) -> TreeStructure:
        return TreeStructure(
            overlap_ratio=float(d["overlap_ratio"]),
            dim=[int(v) for v in d["dim"]],
            val=[float(v) for v in d["val"]],
            ovl=[float(v) for v in d["ovl"]],
            left=[int(v) for v in d["left"]],
            right=[int(v) for v in d["right"]],
            parent=[int(v) for v in d["parent"]],
        )


def aggregate(x: Tensor, weights: dict[int, float], leaves: dict[int, LeafGP], hyp: GPHyper,
              p: int | None = None) -> tuple[Tensor, Tensor, list[int]]:
    """Generalised product of experts over the leaves present in ``leaves`` (eq. (8) / (13)).

    ``x [d]``; ``weights`` maps active leaf id -> omega_l(x). Leaves absent from ``leaves`` are
    skipped (eq. (13) with A-hat = the available leaves). Returns mean ``[p]``, variance
    sigma-tilde^2 ``[]`` and the list of active leaf ids that were missing. With no available
    active leaf, the prior (mean 0 ``[p]``, variance sigma_f^2) is returned.
    """
    missing: list[int] = []
    num = None
    prec = 0.0
    for lid, w in weights.items():
        leaf = leaves.get(lid)
        if leaf is None:
            missing.append(lid)
            continue
        mu, var = leaf.predict_one(x, hyp)
        r = w / var
        prec += r
        num = mu * r if num is None else num + mu * r
    if num is None or prec <= 0.0:
        if p is None:
            p = next(iter(leaves.values())).Y.shape[1] if leaves else 1
        return torch.zeros(p, dtype=x.dtype, device=x.device), torch.tensor(hyp.signal_std**2, dtype=x.dtype), missing
    s2 = 1.0 / prec
    return num * s2, torch.tensor(s2, dtype=x.dtype), missing


def aggregate_batch(
    X: Tensor, tree: TreeStructure, leaves: dict[int, LeafGP], hyp: GPHyper, p: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Batched eq. (8) over the leaves in ``leaves`` for ``X [m, d]``.

    Returns mean ``[m, p]``, aggregated variance ``[m]``, the eq. (10) std term
    ``sum_l omega_l sigma~^2 / sigma_l`` ``[m]`` and the eq. (12) weight-mass
    ``sum_l omega_l sigma~^2 / sigma_l^2`` ``[m]`` (equals 1 with all active leaves present).
    """
    ids, W = tree.weights_batch(X)
    m = X.shape[0]
    num = torch.zeros(m, p, dtype=X.dtype, device=X.device)
    prec = torch.zeros(m, dtype=X.dtype, device=X.device)
    sd_term = torch.zeros(m, dtype=X.dtype, device=X.device)
    for c, lid in enumerate(ids):
        w = W[:, c]
        sel = w > 0
        if not bool(sel.any()) or lid not in leaves:
            continue
        mu, var = leaves[lid].predict(X[sel], hyp)
        r = w[sel] / var
        prec[sel] += r
        num[sel] += mu * r.unsqueeze(-1)
        sd_term[sel] += w[sel] / var.sqrt()
    ok = prec > 0
    s2 = torch.where(ok, 1.0 / prec.clamp_min(1e-300), torch.full_like(prec, hyp.signal_std**2))
    mean = torch.where(ok.unsqueeze(-1), num * s2.unsqueeze(-1), torch.zeros_like(num))
    sd = torch.where(ok, sd_term * s2, torch.full_like(prec, hyp.signal_std))
    mass = torch.where(ok, prec * s2, torch.ones_like(prec))
    return mean, s2, sd, mass
