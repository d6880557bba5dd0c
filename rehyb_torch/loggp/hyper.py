"""Online hyperparameters of the LoG-GP leaves, paper 1 eqs. (7)-(8).

Per leaf and output, one iRprop- (or steepest-ascent) step on the log marginal likelihood (3),
optionally with a Gaussian prior on the log-hyperparameters (``hyper_prior_std``), accepted only
if it improves (``hyper_accept="improve"``), and optionally spread over two updates
(``hyper_spread``).  Mixed into :class:`rehyb_torch.loggp.LoGGP`.
"""

from __future__ import annotations

import math
from typing import Any

from ..gp.optim import RPROP_ETA_MINUS, RPROP_ETA_PLUS

__all__ = ["HyperMixin"]

# RPROP constants of the authors' Simulink block (see docs/loggp.md); _hyper_step is the in-place
# numpy form of rehyb_torch.gp.optim.rprop_step
_ETA_PLUS, _ETA_MINUS = RPROP_ETA_PLUS, RPROP_ETA_MINUS


class HyperMixin:
    """Gradient (7), step rule (8), acceptance and spreading of the leaf hyperparameter steps."""

    # ------------------------------------------------------------------------------------------
    # online hyperparameters, eqs. (7)-(8)
    # ------------------------------------------------------------------------------------------
    def _lml_grad(self, s: int, i: int, Kf: Any = None, Xc: Any = None) -> Any:
        """Gradient of eq. (3) w.r.t. theta~ = [log l, log sigma_f, log sigma_n] via eq. (7).

        With ``W = alpha alpha^T - K~^{-1}`` and ``A = W o K_f``:
        ``d/d log l_j = sum_a rowsum(A)_a u_aj^2 - u_j^T A u_j`` (``u = x / l``),
        ``d/d log sigma_f = sum(A)``, ``d/d log sigma_n = sigma_n^2 tr(W)``.
        ``Kf`` (noise-free kernel matrix ``[n, n]`` at the current hyperparameters) is computed
        if not given.  Returns ``grad [d + 2]``.
        """
        a, be = self._a, self._be
        n = self._cnt[s]
        Xs = a["X"][s, :n]
        inv_ls = a["inv_ls"][s, i]
        sf2, sn2 = float(a["sf2"][s, i]), float(a["sn2"][s, i])
        Kinv = be.chol_inverse_slot(s, i, n)
        alpha = be.solve_t(s, i, n, a["z"][s, i, :n])
        if Xc is None:
            Xc = Xs - Xs.mean(0)
        U = Xc * inv_ls
        if Kf is None:
            Kf = self._kmat(Xc, inv_ls, sf2, centred=True)
        tr_w = float(alpha @ alpha) - float(Kinv.diagonal().sum())  # tr(W)
        A = alpha[:, None] * alpha[None, :]
        A -= Kinv  # W = alpha alpha^T - K~^{-1}
        A *= Kf  # A = W o K_f (in place)
        rs = A.sum(1)
        g = be.zeros(self.input_dim + 2)
        g[: self.input_dim] = rs @ (U * U) - (U * (A @ U)).sum(0)
        g[self.input_dim] = rs.sum()
        g[self.input_dim + 1] = sn2 * tr_w
        return g

    def _hyper_step(self, s: int, outputs: list[int] | None = None) -> bool:
        """One RPROP (iRprop-) or steepest-ascent step of the leaf's LML per output, eq. (8).

        Every stepped output (all, or ``outputs``) is handled on its own: gradient (7) (plus the
        prior's, see ``hyper_prior_std``), the step rule and box, then the leaf is refactorised
        with the new values.  An output whose gradient is not finite, whose new kernel matrix is
        not positive definite or -- with ``hyper_accept="improve"`` -- whose step does not raise
        the leaf's log posterior keeps its old hyperparameters and factor (and halves its RPROP
        steps).  A step that changes no hyperparameter (sign changes of every component, or the
        box) refactorises nothing.  Returns True if a step was accepted for all of them.

        The step rule runs on the ``d + 2`` log-hyperparameters as Python floats (no small-array
        overhead); the O(n^3) work per output is one ``potri`` (in eq. (7)), one kernel matrix
        and one ``potrf``.
        """
        n = self._cnt[s]
        if n < 2:
            return False
        self._st["ver"] += 1
        Xs = self._a["X"][s, :n]
        Xc = Xs - Xs.mean(0)
        self._kf_bind(s, n)
        ok = True
        for i in range(self.output_dim) if outputs is None else outputs:
            r = self._hyper_propose(s, i, self._kf_get(s, n, i), Xc)
            ok = (r if isinstance(r, bool) else self._hyper_apply(s, i, n, Xc, *r)) and ok
        return ok

    def _kf_bind(self, s: int, n: int) -> None:
        """Point the noise-free kernel-matrix cache ``[p, n, n]`` at slot ``s`` with ``n``
        samples; if it held another leaf (or size), every output's row becomes invalid."""
        kf = self._kf
        if not (kf[0] == s and kf[1] == n):
            kf[0], kf[1] = s, n
            for k in range(self.output_dim):
                self._kf_ok[k] = False

    def _kf_get(self, s: int, n: int, i: int) -> Any:
        """Cached noise-free kernel matrix ``[n, n]`` of output ``i`` of slot ``s``, or None."""
        kf = self._kf
        return self._kf_cache[i, :n, :n] if (kf[0] == s and kf[1] == n and self._kf_ok[i]) else None

    def _log_posterior(self, i: int, n: int, theta: list[float], z: Any, half_logdet: float) -> float:
        """Objective of the step for output ``i``: LML (3) ``-z^T z / 2 - sum log L_aa - n/2 log 2 pi``
        plus, with ``hyper_prior_std = tau``, ``-|theta~ - theta~_0|^2 / (2 tau^2)``."""
        v = -0.5 * float((z * z).sum()) - half_logdet - 0.5 * n * math.log(2.0 * math.pi)
        tau = self.hyper_prior_std
        if tau is not None:
            v -= 0.5 * sum((t - t0) ** 2 for t, t0 in zip(theta, self._th0[i])) / tau**2
        return v

    def _hyper_propose(self, s: int, i: int, Kf: Any, Xc: Any) -> bool | tuple[list[float], list[float], list[float] | None, list[float] | None]:
        """Gradient (7) (+ prior) and the step rule of eq. (8) for output ``i`` of slot ``s``.

        Returns a bool if the step is already complete (False: gradient not finite, steps
        halved; True: nothing moves), else ``(theta, new, step, g_eff)`` (the last two None for
        steepest ascent) for :meth:`_hyper_apply`.
        """
        a = self._a
        d = self.input_dim
        smin, smax = self.rprop_step_bounds
        G = self._lml_grad(s, i, Kf, Xc).tolist()
        th = [*a["log_ls"][s, i].tolist(), float(a["log_sf"][s, i]), float(a["log_sn"][s, i])]
        tau = self.hyper_prior_std
        if tau is not None:  # MAP: Gaussian prior around the initial values
            it2 = 1.0 / tau**2
            G = [g - (t - t0) * it2 for g, t, t0 in zip(G, th, self._th0[i])]
        rprop = self.hyper_update == "rprop"
        if not all(math.isfinite(g) for g in G):
            self._hyper_keep(s, i, False, None, None)
            return False
        lo, hi = self._th_lo[i], self._th_hi[i]
        new: list[float] = []
        st: list[float] | None = None
        g_eff: list[float] | None = None
        if rprop:
            prev = a["rp_prev"][s, i].tolist()
            st = a["rp_step"][s, i].tolist()
            g_eff = []
            for k in range(d + 2):
                pk = G[k] * prev[k]
                sk = st[k] * (_ETA_PLUS if pk > 0 else (_ETA_MINUS if pk < 0 else 1.0))
                sk = min(max(sk, smin), smax)
                gk = 0.0 if pk < 0 else G[k]  # iRprop-: no step (and no memory) after a sign change
                t = th[k] + (sk if gk > 0 else (-sk if gk < 0 else 0.0))
                new.append(min(max(t, lo[k]), hi[k]))
                st[k] = sk
                g_eff.append(gk)
        else:
            lr = self.lr
            for k in range(d + 2):
                t = th[k] + lr * G[k]
                new.append(min(max(t, lo[k]), hi[k]))
        if new == th:  # nothing moves (sign changes, box): the factor stays valid
            self._hyper_keep(s, i, True, st, g_eff)
            return True
        return th, new, st, g_eff

    def _hyper_keep(self, s: int, i: int, accepted: bool, st: list[float] | None, g_eff: list[float] | None) -> bool:
        """RPROP bookkeeping of a finished step: the new step sizes and gradient if accepted,
        else halved steps and no gradient memory."""
        if self.hyper_update == "rprop":
            a, be = self._a, self._be
            if accepted:
                a["rp_step"][s, i] = be.asarray(st)
                a["rp_prev"][s, i] = be.asarray(g_eff)
            else:
                a["rp_step"][s, i] = be.clamp_min(a["rp_step"][s, i] * _ETA_MINUS, self.rprop_step_bounds[0])
                a["rp_prev"][s, i] = 0.0
        return accepted

    def _hyper_apply(self, s: int, i: int, n: int, Xc: Any, th: list[float], new: list[float], st: list[float] | None, g_eff: list[float] | None) -> bool:
        """Refactorise output ``i`` of slot ``s`` (``n`` samples) at the proposed ``new``
        log-hyperparameters, test acceptance (``hyper_accept``) and commit."""
        a, be, xp = self._a, self._be, self._xp
        d = self.input_dim
        self._st["ver"] += 1
        inv_ls = xp.exp(-be.asarray(new[:d]))
        sf2 = math.exp(2.0 * new[d])
        sn2 = math.exp(2.0 * new[d + 1])
        Kf_new = self._kmat(Xc, inv_ls, sf2, centred=True)
        K = be.copy(Kf_new)
        be.add_diag_(K, sn2)
        f = be.trial_factor(K, a["Y"][s, :n, i])
        if f is None:
            return self._hyper_keep(s, i, False, st, g_eff)
        Lc, z = f
        if self.hyper_accept == "improve":
            old = self._log_posterior(i, n, th, a["z"][s, i, :n], be.half_logdet(a["L"][s, i, :n, :n]))
            if not self._log_posterior(i, n, new, z, be.half_logdet(Lc)) > old:
                return self._hyper_keep(s, i, False, st, g_eff)
        # noise-free K of this leaf at its new hyperparameters: the next rank-one add extends
        # it by the kernel row it computes anyway, so the next step needs no kernel matrix
        self._kf_bind(s, n)
        self._kf_cache[i, :n, :n] = Kf_new
        self._kf_ok[i] = True
        be.commit_factor(s, i, n, Lc)
        a["z"][s, i, :n] = z
        a["log_ls"][s, i] = be.asarray(new[:d])
        a["log_sf"][s, i] = new[d]
        a["log_sn"][s, i] = new[d + 1]
        a["inv_ls"][s, i] = inv_ls
        a["nhil2"][s, i] = -0.5 * inv_ls * inv_ls
        a["sf2"][s, i] = sf2
        a["sn2"][s, i] = sn2
        return self._hyper_keep(s, i, True, st, g_eff)

    def _hyper_spread_step(self, s: int, i: int | None) -> int:
        """``hyper_spread``: finish the pending step if there is one (its slot, refactorised at
        the leaf's current data; dropped if the leaf was split since), else propose a step for
        output ``i`` of slot ``s`` (None: no step due).  Returns the slot changed, or -1."""
        a = self._a
        ps = int(a["meta"][7])
        if ps:
            s_p, i_p, node = ps - 1, int(a["meta"][8]), int(a["meta"][9])
            a["meta"][7] = 0
            if int(a["slot_node"][s_p]) != node:
                return -1  # the leaf was split: the children start from the parent's values
            n = self._cnt[s_p]
            Xs = a["X"][s_p, :n]
            pend = a["hyper_pend"].tolist()
            th = [*a["log_ls"][s_p, i_p].tolist(), float(a["log_sf"][s_p, i_p]), float(a["log_sn"][s_p, i_p])]
            rprop = self.hyper_update == "rprop"
            self._hyper_apply(s_p, i_p, n, Xs - Xs.mean(0), th, pend[0], pend[1] if rprop else None, pend[2] if rprop else None)
            return s_p
        if i is None:
            return -1
        n = self._cnt[s]
        Kf = self._kf_get(s, n, i)
        Xs = a["X"][s, :n]
        self._st["ver"] += 1
        r = self._hyper_propose(s, i, Kf, Xs - Xs.mean(0))
        if isinstance(r, bool):
            return s
        _th, new, st, g_eff = r
        d2 = self.input_dim + 2
        pend = a["hyper_pend"]
        pend[0] = self._be.asarray(new)
        pend[1] = self._be.asarray(st if st is not None else [0.0] * d2)
        pend[2] = self._be.asarray(g_eff if g_eff is not None else [0.0] * d2)
        a["meta"][7] = s + 1
        a["meta"][8] = i
        a["meta"][9] = int(a["slot_node"][s])
        return s
