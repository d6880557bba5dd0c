"""Movable leaf GPs of a LoG-GP and their aggregation (paper 3 Sec. III-B, eqs. (6)-(8), (13)).

The networked scheme of paper 3 needs leaf models that live in different places (local memory,
cloud, a message in flight) while the routing tree (:class:`rehyb_torch.loggp.tree.TreeStructure`)
is shared.  A :class:`LeafGP` is one such leaf: inputs ``X [n, d]``, targets ``Y [n, p]``, the
global sample ids ``ids [n]``, the Cholesky factor ``L`` of ``K + sigma_y^2 I`` and
``z = L^{-1} Y``; :func:`aggregate` / :func:`aggregate_batch` are the generalised product of
experts of eq. (8) over whichever leaves a leaf map holds -- over a subset of the active leaves
this is eq. (13).

Leaf GP maths (eqs. (6)-(7)), all outputs share one kernel (the paper's hyperparameters are equal
for all outputs), so one Cholesky factor serves the ``p`` outputs:

    v = L^{-1} k(X, x),   mu_l(x) = v^T z,   sigma_l^2(x) = sigma_f^2 - v^T v.

Adding a point is a rank-one extension of ``L`` (O(n^2)); a full leaf is split by
:meth:`TreeStructure.split`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from rehyb_torch.gp import bounds as gp_bounds
from rehyb_torch.gp.kernels import se_ard_kernel

if TYPE_CHECKING:
    from .tree import TreeStructure

__all__ = ["GPHyper", "LeafGP", "aggregate", "aggregate_batch"]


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
    def from_dict(data: dict[str, Tensor], n_bar: int, hyp: GPHyper, output_dim: int | None = None,
                  dtype: torch.dtype | None = None) -> LeafGP:
        """Rebuild a leaf from :meth:`to_dict` output (floating entries cast to ``dtype`` if given;
        with ``output_dim`` the record must be ``X [n, hyp.input_dim]``, ``Y [n, output_dim]``):
        refactorised, or with the given ``L``, ``z`` after checking them (finite, lower triangular,
        ``L L^T = K + sigma_y^2 I`` and ``L z = Y`` to 1e-8 relative; below float64 to ``50 n eps``, ``L z = Y``
        relative to ``|L| |z|``) -- a corrupted record raises ValueError."""
        if dtype is not None:
            data = {k: v.to(dtype) if v.is_floating_point() else v for k, v in data.items()}
        X, Y, ids = data["X"], data["Y"], data["ids"]
        if (X.ndim != 2 or Y.ndim != 2 or ids.ndim != 1 or not (X.shape[0] == Y.shape[0] == ids.shape[0])
                or (output_dim is not None and (X.shape[1] != hyp.input_dim or Y.shape[1] != output_dim))):
            raise ValueError(f"leaf data must be X [n, {hyp.input_dim if output_dim else 'd'}], Y [n, {output_dim or 'p'}], ids [n], "
                             f"got {tuple(X.shape)}, {tuple(Y.shape)}, {tuple(ids.shape)}")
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
            if X.dtype == torch.float64:
                tol, zscale = 1e-8, max(1.0, float(Y.abs().max()))
            else:  # rounding level of the lower precision; L z = Y in backward-error form
                tol = 50 * n * torch.finfo(X.dtype).eps
                zscale = max(1.0, float(Y.abs().max()), float(L.abs().max()) * float(z.abs().max()))
            if (bool((L.triu(1) != 0).any()) or bool((L.diagonal() <= 0).any())
                    or float((L @ L.T - K).abs().max()) > tol * scale
                    or float((L @ z - Y).abs().max()) > tol * zscale):
                raise ValueError("leaf factor L, z is inconsistent with X, Y (corrupted leaf record)")
            leaf.L[:n, :n] = L
            leaf.z[:n] = z
            leaf.version += 1
        else:
            leaf.refactor(hyp)
        return leaf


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
