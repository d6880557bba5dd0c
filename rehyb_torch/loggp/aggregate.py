"""Prediction and aggregation of the LoG-GP, and its uniform error bound.

Mixture of experts (paper 1 eq. (9)), generalized product of experts (paper 3 eq. (8)),
prediction over a subset of leaves (paper 3 eq. (13)), single-point and batched paths, and the
probabilistic error bound of paper 3 eqs. (10)-(12).  Mixed into :class:`rehyb_torch.loggp.LoGGP`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..gp import bounds as gp_bounds

__all__ = ["AggregateMixin"]


class AggregateMixin:
    """``predict`` (eq. (9) / gPoE eq. (8) / eq. (13)) and ``error_bound`` (eqs. (10)-(12))."""

    # ------------------------------------------------------------------------------------------
    # public: prediction
    # ------------------------------------------------------------------------------------------
    def _leaf_predict_one(self, s: int, x: Any) -> tuple[Any, Any, Any]:
        """Mean ``[p]``, latent variance ``[p]`` and sigma_f^2 ``[p]`` of leaf slot ``s`` at ``x``.

        ``v = L^{-1} k(X, x)``; ``mu = v^T z`` (eq. (4)), ``sigma^2 = sigma_f^2 - v^T v`` (eq. (5)).
        """
        a, be = self._a, self._be
        n = self._cnt[s]
        sf2 = a["sf2"][s]
        if n == 0:
            return sf2 * 0.0, be.copy(sf2), sf2
        V = be.solve_all(s, n, self._kvec(s, n, x))
        mu = (V * a["z"][s, :, :n]).sum(1)
        var = be.clamp_min(sf2 - (V * V).sum(1), 0.0)
        return mu, var, sf2

    def _leaves_at_np(self, slots: list[int], x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Numpy path of :meth:`_leaf_predict_one` for all ``m`` leaf slots at once: one batched
        kernel evaluation ``[m, p, n_max]``, one ``dtrsv`` per (leaf, output), vectorised
        eqs. (4)-(5).  Returns mean, latent variance and sigma_f^2, each ``[m, p]`` (None if a
        kernel value overflows: the caller takes the per-leaf path).

        The kernel rows and ``v = L^{-1} k`` are kept until the next change of the model: an
        ``update`` at the same ``x`` (predict-then-update) reuses them for its rank-one step.
        """
        a, be = self._a, self._be
        cnt = self._cnt
        counts = [cnt[s] for s in slots]
        nmax = max(counts)
        idx = np.asarray(slots, dtype=np.int64)
        sf2 = a["sf2"][idx]  # [m, p]
        if nmax == 0:
            return np.zeros_like(sf2), sf2.copy(), sf2
        D = a["X"][idx, :nmax] - x  # [m, n_max, d]
        D *= D
        R = np.matmul(a["nhil2"][idx], D.transpose(0, 2, 1))  # [m, p, n_max]
        if math.isnan(float(R.sum())):
            return None
        np.exp(R, out=R)
        R *= sf2[:, :, None]
        Kraw = R.copy()
        be.solve_leaves_(slots, counts, R)
        for j, n in enumerate(counts):
            if n < nmax:
                R[j, :, n:] = 0.0
        mu = (R * a["z"][idx, :, :nmax]).sum(-1)
        var = np.maximum(sf2 - (R * R).sum(-1), 0.0)
        self._st["pc"] = (np.array(x, copy=True), self._st["ver"], {s: j for j, s in enumerate(slots)}, Kraw, R)
        return mu, var, sf2

    def _predict_vec(self, x: Any, sub: set[int] | None, agg: str) -> tuple[Any, Any]:
        """Single-point prediction ``[p], [p]`` (MoE eq. (9) / gPoE paper 3 eq. (8))."""
        lw = self._pred_weights(x, sub)
        ns = self._ns
        if not lw:
            f = self._be.asarray(np.exp(2.0 * self.init_log_sf.cpu().numpy()))
            return f * 0.0, f
        if self._be.is_numpy:
            res = self._leaves_at_np([ns[leaf] for leaf, _ in lw], x)
            if res is not None:
                mu, v, f = res
                if len(lw) == 1:
                    return mu[0], v[0]
                W = np.asarray([w for _, w in lw])[:, None]
                if agg == "moe":
                    tw = W.sum()
                    mean = (W * mu).sum(0) / tw
                    return mean, (W * (v + (mu - mean) ** 2)).sum(0) / tw
                iv = W / np.maximum(v, 1e-14 * f)
                prec = iv.sum(0)
                return (iv * mu).sum(0) / prec, 1.0 / prec
        if len(lw) == 1:
            mu, var, _ = self._leaf_predict_one(ns[lw[0][0]], x)
            return mu, var
        parts = [(w, *self._leaf_predict_one(ns[leaf], x)) for leaf, w in lw]
        if agg == "moe":
            tw = sum(w for w, _, _, _ in parts)
            mean = sum(w * mu for w, mu, _, _ in parts) / tw
            var = sum(w * (v + (mu - mean) ** 2) for w, mu, v, _ in parts) / tw
            return mean, var
        prec = 0.0
        num = 0.0
        for w, mu, v, f in parts:
            iv = w / self._be.maximum(v, 1e-14 * f)
            prec = prec + iv
            num = num + iv * mu
        return num / prec, 1.0 / prec

    def predict(self, x: Any, leaves: Iterable[int] | None = None, aggregation: str | None = None) -> tuple[Tensor, Tensor]:
        """Aggregated posterior mean and variance (paper 1 eq. (9) / paper 3 eq. (8)).

        Only leaves with omega_l(x) > 0 are evaluated.  With ``leaves`` given, the sum runs over
        that subset only (paper 3 eq. (13)); MoE weights are renormalised over the subset.
        MoE variance is the mixture variance ``sum_l w_l (sigma_l^2 + (mu_l - mu)^2) / sum w``;
        gPoE gives ``sigma~^2 = 1 / sum_l w_l / sigma_l^2``.

        Args:
            x: ``[d]`` or ``[M, d]`` query points.
            leaves: optional subset of leaf ids.
            aggregation: override of the model's ``aggregation`` ("moe" or "gpoe").

        Returns:
            ``(mean, var)``, each ``[p]`` (single x) or ``[M, p]``; ``var`` is the latent
            (noise-free) variance.  A query with no active leaf in ``leaves`` gets mean 0 and
            the prior variance sigma_f^2 of the initial hyperparameters.
        """
        agg = self.aggregation if aggregation is None else aggregation
        if agg not in ("moe", "gpoe"):
            raise ValueError(f"aggregation must be 'moe' or 'gpoe', got {agg!r}")
        xa, single = self._check_x(x, "x")
        sub = None if leaves is None else self._leaf_set(leaves)
        M = xa.shape[0]
        be = self._be
        if M == 0:
            e = torch.zeros(0, self.output_dim, dtype=self.X.dtype, device=self.X.device)
            return e, e.clone()
        if M <= 4:
            with self._blas:
                rows = [self._predict_vec(xa[r], sub, agg) for r in range(M)]
            if single:
                return be.to_torch(rows[0][0]), be.to_torch(rows[0][1])
            xp = self._xp
            return be.to_torch(xp.stack([r[0] for r in rows])), be.to_torch(xp.stack([r[1] for r in rows]))
        return self._predict_batch(xa, sub, agg)

    def _leaf_entries(self, xa: Any, sub: set[int] | None) -> tuple[np.ndarray, ...]:
        """Route all queries and evaluate every (query, active leaf) pair.

        Returns ``(P, Nd, W, mu_e [E, p], var_e [E, p], f_e [E, p])`` with one row per pair.
        """
        with self._blas:  # many small dtrsm calls: a multithreaded BLAS only spins
            return self._leaf_entries_impl(xa, sub)

    def _leaf_entries_impl(self, xa: Any, sub: set[int] | None) -> tuple[np.ndarray, ...]:
        a, be = self._a, self._be
        p = self.output_dim
        xq = xa if be.is_numpy else xa.cpu().numpy()
        P, Nd, W = self._route_batch(np.asarray(xq, dtype=np.float64), sub)
        order = np.argsort(Nd, kind="stable")
        P, Nd, W = P[order], Nd[order], W[order]
        mu_e = np.zeros((P.size, p))
        var_e = np.zeros((P.size, p))
        f_e = np.zeros((P.size, p))
        bounds = np.flatnonzero(np.diff(Nd)) + 1
        starts = np.concatenate([[0], bounds]) if P.size else np.zeros(0, dtype=np.int64)
        ends = np.concatenate([bounds, [P.size]]) if P.size else np.zeros(0, dtype=np.int64)
        ns, cnt = self._ns, self._cnt
        for st, en in zip(starts.tolist(), ends.tolist()):
            s = ns[int(Nd[st])]
            n = cnt[s]
            idx = P[st:en]
            qi = xa[idx] if be.is_numpy else xa[torch.as_tensor(idx, device=xa.device)]
            sf2 = a["sf2"][s]
            if n == 0:
                f = sf2 if be.is_numpy else sf2.cpu().numpy()
                f_e[st:en] = f
                var_e[st:en] = f
                continue
            mu, vv = self._leaf_batch(s, n, qi)
            if not be.is_numpy:
                mu, vv, sf2 = mu.cpu().numpy(), vv.cpu().numpy(), sf2.cpu().numpy()
            f_e[st:en] = sf2
            mu_e[st:en] = mu.T
            var_e[st:en] = np.maximum(vv.T, 0.0)
        return P, Nd, W, mu_e, var_e, f_e

    def _predict_batch(self, xa: Any, sub: set[int] | None, agg: str) -> tuple[Tensor, Tensor]:
        """Batched path: route all queries, then one [m, n] triangular solve per (leaf, output)."""
        p = self.output_dim
        M = xa.shape[0]
        P, _nd, W, mu_e, var_e, f_e = self._leaf_entries(xa, sub)
        mean = np.zeros((M, p))
        var = np.zeros((M, p))
        Wc = W[:, None]
        if agg == "moe":
            tw = np.zeros(M)
            np.add.at(tw, P, W)
            np.add.at(mean, P, Wc * mu_e)
            has = tw > 0
            mean[has] /= tw[has, None]
            np.add.at(var, P, Wc * (var_e + (mu_e - mean[P]) ** 2))
            var[has] /= tw[has, None]
        else:
            prec = np.zeros((M, p))
            ve = np.maximum(var_e, 1e-14 * f_e)
            np.add.at(prec, P, Wc / ve)
            np.add.at(mean, P, Wc * mu_e / ve)
            has = prec[:, 0] > 0
            mean[has] /= prec[has]
            var[has] = 1.0 / prec[has]
        tw_any = np.zeros(M)
        np.add.at(tw_any, P, W)
        none = tw_any <= 0
        if none.any():
            mean[none] = 0.0
            var[none] = np.exp(2.0 * self.init_log_sf.cpu().numpy())[None, :]
        dt, dev = self.X.dtype, self.X.device
        return torch.as_tensor(mean, dtype=dt, device=dev), torch.as_tensor(var, dtype=dt, device=dev)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Alias of :meth:`predict`."""
        return self.predict(x)

    # ------------------------------------------------------------------------------------------
    # public: error bound, paper 3 eqs. (10)-(12)
    # ------------------------------------------------------------------------------------------
    def beta(self, lower: Any, upper: Any, delta: float = 0.01, tau: float = 1e-4) -> float:
        """beta(delta, rho) of paper 3 eq. (11) with rho = tau on the box [lower, upper]."""
        lo, hi = self._box(lower, upper)
        d = self.input_dim
        if not (0.0 < delta < 1.0):
            raise ValueError(f"delta must be in (0, 1), got {delta}")
        if not tau > 0:
            raise ValueError(f"tau must be > 0, got {tau}")
        r = float((hi - lo).max())  # max ||x - x'||_inf over the box
        return float(gp_bounds.beta(d, r, float(tau), delta, n_leaves=self.num_leaves))

    def _box(self, lower: Any, upper: Any) -> tuple[np.ndarray, np.ndarray]:
        """Corners ``[d]`` (float64) of the compact domain Omega, checked finite with upper > lower."""
        lo, hi = (np.asarray(v.detach().cpu().numpy() if isinstance(v, Tensor) else self._to_array(v, name), dtype=np.float64)
                  for v, name in ((lower, "lower"), (upper, "upper")))
        d = self.input_dim
        if lo.shape != (d,) or hi.shape != (d,):
            raise ValueError(f"lower and upper must have shape [{d}], got {lo.shape} and {hi.shape}")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or not (hi > lo).all():
            raise ValueError("lower and upper must be finite with upper > lower elementwise")
        return lo, hi

    def _leaf_lipschitz(self, s: int, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """Per-output Lipschitz constant of mu_l and modulus of continuity of sigma_l at tau.

        The constants of :mod:`rehyb_torch.gp.bounds`: L_k = sigma_f^2 exp(-1/2) / min_i l_i,
        L_mu = L_k ||alpha||_1 and omega_sigma(tau) = sqrt(2 tau L_k (1 + n ||K~^{-1}|| max k)),
        with ||K~^{-1}|| <= 1/sigma_n^2 and max k = sigma_f^2 (Lederer et al. 2019, the bound
        behind paper 3 Lemma 1).
        """
        a, be = self._a, self._be
        n = int(a["count"][s])
        p = self.output_dim
        Lmu, ws = np.zeros(p), np.zeros(p)
        for i in range(p):
            sf2, sn2 = float(a["sf2"][s, i]), float(a["sn2"][s, i])
            Lk = gp_bounds.kernel_lipschitz(sf2, 1.0 / float(a["inv_ls"][s, i].max()))
            if n:
                alpha = be.solve_t(s, i, n, a["z"][s, i, :n])
                Lmu[i] = float(gp_bounds.mean_lipschitz(alpha, Lk))
            ws[i] = gp_bounds.std_modulus(tau, Lk, n, 1.0 / sn2, sf2)
        return Lmu, ws

    def error_bound(
        self,
        x: Any,
        lower: Any,
        upper: Any,
        delta: float = 0.01,
        tau: float = 1e-4,
        lipschitz_f: float | None = None,
        leaves: Iterable[int] | None = None,
    ) -> Tensor:
        """Probabilistic uniform error bound eta(x) of paper 3 eqs. (10)-(12).

        eta = sqrt(beta) sum_l c_l sigma_l + sum_l c_l (L_mu_l tau + sqrt(beta) omega_sigma_l(tau))
        + L_f tau, with c_l = omega_l sigma~^2 / sigma_l^2 (gPoE, eq. (10)) or the normalised MoE
        weight omega_l / sum omega (MoE: |f - sum w mu_l| <= sum w |f - mu_l|).  rho = tau.

        Args:
            x: ``[d]`` or ``[M, d]``.
            lower, upper: ``[d]`` corners of the compact domain Omega.
            delta: confidence, bound holds with probability >= 1 - delta.
            tau: grid constant rho = tau of the covering argument.
            lipschitz_f: L_f of the unknown function; None uses the high-probability bound of
                Lederer et al. 2019 Thm 3.2 for a GP sample (:func:`rehyb_torch.gp.bounds.sample_lipschitz_bound`
                on the box, max over the active leaves' hyperparameters) with ``delta / 2``, and
                ``delta / 2`` for beta, so that the total failure probability stays ``delta``.
            leaves: optional subset of leaves (eq. (13)).

        Returns:
            ``[p]`` or ``[M, p]``.
        """
        if lipschitz_f is not None and not (math.isfinite(lipschitz_f) and lipschitz_f >= 0):
            raise ValueError(f"lipschitz_f must be finite and >= 0, got {lipschitz_f}")
        delta_beta = delta if lipschitz_f is not None else delta / 2.0  # Thm 3.2 takes the other half
        beta = self.beta(lower, upper, delta_beta, tau)
        sb = math.sqrt(max(beta, 0.0))
        lo_, hi_ = self._box(lower, upper)
        diameter = float(np.linalg.norm(hi_ - lo_))  # r of Thm 3.2
        xa, single = self._check_x(x, "x")
        sub = self._leaf_set(leaves)
        M, p = xa.shape[0], self.output_dim
        P, Nd, W, _mu_e, var_e, f_e = self._leaf_entries(xa, sub)
        nodeslot = self._a["node_slot"]
        cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        Lmu_e = np.zeros((P.size, p))
        ws_e = np.zeros((P.size, p))
        lf_e = np.zeros((P.size, p))
        a = self._a
        for r, leaf in enumerate(Nd.tolist()):
            if leaf not in cache:
                s = int(nodeslot[leaf])
                Lmu, wsig = self._leaf_lipschitz(s, tau)
                inv = np.asarray(a["inv_ls"][s] if self._be.is_numpy else a["inv_ls"][s].cpu().numpy())
                sf = np.sqrt(np.asarray(a["sf2"][s] if self._be.is_numpy else a["sf2"][s].cpu().numpy()))
                lf = gp_bounds.sample_lipschitz_bound(torch.as_tensor(1.0 / inv), torch.as_tensor(sf), diameter, delta / 2.0).numpy()
                cache[leaf] = (Lmu, wsig, lf)
            Lmu_e[r], ws_e[r], lf_e[r] = cache[leaf]
        ve = np.maximum(var_e, 1e-14 * f_e)
        Wc = W[:, None]
        if self.aggregation == "gpoe":
            prec = np.zeros((M, p))
            np.add.at(prec, P, Wc / ve)
            c = Wc / ve / np.maximum(prec[P], 1e-300)
        else:
            tw = np.zeros(M)
            np.add.at(tw, P, W)
            c = Wc / np.maximum(tw[P], 1e-300)[:, None]
        eta = np.zeros((M, p))
        np.add.at(eta, P, c * (sb * np.sqrt(ve) + Lmu_e * tau + sb * ws_e))
        if lipschitz_f is None:
            lf = np.zeros((M, p))
            np.maximum.at(lf, P, lf_e)
        else:
            lf = np.full((M, p), float(lipschitz_f))
        eta += lf * tau
        out = torch.as_tensor(eta, dtype=self.X.dtype, device=self.X.device)
        return out[0] if single else out
