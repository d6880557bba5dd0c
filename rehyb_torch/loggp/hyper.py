"""Online hyperparameters of the LoG-GP leaves, paper 1 eqs. (7)-(8).

Per leaf and output, one iRprop- (or steepest-ascent) step on the log marginal likelihood (3),
optionally with a Gaussian prior on the log-hyperparameters (``prior_std``), accepted only
if it improves (``accept="improve"``), and optionally spread over two updates
(``spread``), with the settings of :class:`HyperAdaptation`.  Mixed into :class:`rehyb_torch.loggp.LoGGP`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from ..gp.optim import RPROP_ETA_MINUS, RPROP_ETA_PLUS

__all__ = ["HyperAdaptation", "HyperMixin"]

# RPROP constants of the authors' Simulink block (see docs/loggp.md); _hyper_step is the in-place
# numpy form of rehyb_torch.gp.optim.rprop_step
_ETA_PLUS, _ETA_MINUS = RPROP_ETA_PLUS, RPROP_ETA_MINUS


@dataclass(frozen=True)
class HyperAdaptation:
    """Settings of the online hyperparameter step of eqs. (7)-(8) (``LoGGP(adaptation=...)``);
    the step itself is switched on by ``LoGGP(hyper_update="rprop" | "sgd")``.

    Args:
        lr: step width Delta_t of steepest ascent (``hyper_update="sgd"``, eq. (8) with
            psi = identity).
        init_step: initial RPROP step Delta_0 (in log-hyperparameter space).
        step_bounds: ``(min, max)`` RPROP step sizes (log space).  The authors' Simulink block
            bounds its steps to [1e-6, 50]; in log space 50 is meaningless, so the default upper
            bound is 0.2 (a factor e^0.2 = 1.22 per update at most).
        noise_min: lower bound on sigma_n (keeps K + sigma_n^2 I well conditioned).
        box: ``(lo, hi)`` multiplicative box around the initial values within which adapted
            lengthscales, sigma_f and sigma_n stay (per-sample LML steps on a leaf with a handful
            of points would otherwise run to degenerate values).
        every: step on every ``every``-th sample added to a leaf (1: every update, the paper's
            rule).
        outputs: ``"all"`` steps every output at each step; ``"cycle"`` steps one output per
            step, cycling through them (the O(N_bar^3) work of one update is one output's).
        min_samples: no step on leaves with fewer samples (at least 2, at most ``n_bar``).
        prior_std: tau; if set, the step ascends the log posterior of eq. (3) plus a Gaussian
            prior N(theta~_0, tau^2) on every log-hyperparameter around its initial value
            (gradient (7) minus (theta~ - theta~_0) / tau^2): a leaf of ~N_bar correlated
            trajectory samples then adapts without drifting away from well-fitted values.
        accept: ``"always"`` takes every step of eq. (8); ``"improve"`` keeps a step only if it
            raises the leaf's objective (LML (3), plus the prior's log density with
            ``prior_std``) on the leaf's data -- computed from the new factor at no extra O(n^3)
            cost -- and otherwise keeps the old values and halves the RPROP steps.
        spread: spread every step over two updates (the first computes eq. (7) and the step
            rule, the second refactorises and accepts), halving the work of one update.
        learn_noise: step sigma_n too (the paper's rule).  False keeps every leaf's sigma_n at
            its initial value and steps only the lengthscales and sigma_f: the measurement
            noise is a property of the sensor, not of a region of the state space, and a leaf's
            ~N_bar correlated trajectory samples estimate it poorly.
    """

    lr: float = 1e-3
    init_step: float = 0.02
    step_bounds: tuple[float, float] = (1e-6, 0.2)
    noise_min: float = 1e-3
    box: tuple[float, float] = (0.1, 10.0)
    every: int = 1
    outputs: Literal["all", "cycle"] = "all"
    min_samples: int = 2
    prior_std: float | None = None
    accept: Literal["always", "improve"] = "always"
    spread: bool = False
    learn_noise: bool = True

    def __post_init__(self) -> None:
        lo, hi = self.step_bounds
        if not (0 < lo <= self.init_step <= hi):
            raise ValueError(f"need 0 < step_bounds[0] <= init_step <= step_bounds[1], got {self.step_bounds}, {self.init_step}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be finite and > 0, got {self.lr!r}")
        if not (self.noise_min > 0 and 0 < self.box[0] <= 1.0 <= self.box[1]):
            raise ValueError(f"need noise_min > 0 and 0 < box[0] <= 1 <= box[1], got {self.noise_min}, {self.box}")
        if not isinstance(self.every, int) or self.every < 1:
            raise ValueError(f"every must be an int >= 1, got {self.every!r}")
        if self.outputs not in ("all", "cycle"):
            raise ValueError(f"outputs must be 'all' or 'cycle', got {self.outputs!r}")
        if not isinstance(self.min_samples, int) or self.min_samples < 2:
            raise ValueError(f"min_samples must be an int >= 2, got {self.min_samples!r}")
        if self.prior_std is not None and not (math.isfinite(self.prior_std) and self.prior_std > 0):
            raise ValueError(f"prior_std must be None or finite and > 0, got {self.prior_std!r}")
        if self.accept not in ("always", "improve"):
            raise ValueError(f"accept must be 'always' or 'improve', got {self.accept!r}")
        if not isinstance(self.learn_noise, bool):
            raise ValueError(f"learn_noise must be a bool, got {self.learn_noise!r}")
        for name in ("lr", "init_step", "noise_min"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "step_bounds", (float(lo), float(hi)))
        object.__setattr__(self, "box", (float(self.box[0]), float(self.box[1])))
        object.__setattr__(self, "prior_std", None if self.prior_std is None else float(self.prior_std))
        object.__setattr__(self, "spread", bool(self.spread))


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
        ``Kf`` (noise-free kernel matrix ``[n, n]`` at the current hyperparameters) is, if not
        given, ``L L^T`` of the leaf's factor with ``sigma_f^2`` on the diagonal (one GEMM),
        and ``alpha = K~^{-1} y`` comes from the inverse that eq. (7) needs anyway.
        Returns ``grad [d + 2]``.
        """
        a, be = self._a, self._be
        n = self._cnt[s]
        Xs = a["X"][s, :n]
        inv_ls = a["inv_ls"][s, i]
        sf2, sn2 = float(a["sf2"][s, i]), float(a["sn2"][s, i])
        Kinv = be.chol_inverse_slot(s, i, n)
        alpha = Kinv @ a["Y"][s, :n, i]
        if Xc is None:
            Xc = Xs - self._be.colmean(Xs)
        U = Xc * inv_ls
        if Kf is None:
            Kf = be.gram_slot(s, i, n, sf2)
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
        prior's, see ``prior_std``), the step rule and box, then the leaf is refactorised
        with the new values.  An output whose gradient is not finite, whose new kernel matrix is
        not positive definite or -- with ``accept="improve"`` -- whose step does not raise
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
        Xc = Xs - self._be.colmean(Xs)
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
        plus, with ``prior_std = tau``, ``-|theta~ - theta~_0|^2 / (2 tau^2)``."""
        v = -0.5 * float(z @ z) - half_logdet - 0.5 * n * math.log(2.0 * math.pi)
        tau = self.adaptation.prior_std
        if tau is not None:
            acc = 0.0
            for t, t0 in zip(theta, self._th0[i]):
                e = t - t0
                acc += e * e
            v -= 0.5 * acc / tau**2
        return v

    def _hyper_propose(self, s: int, i: int, Kf: Any, Xc: Any) -> bool | tuple[list[float], list[float], list[float] | None, list[float] | None]:
        """Gradient (7) (+ prior) and the step rule of eq. (8) for output ``i`` of slot ``s``.

        Returns a bool if the step is already complete (False: gradient not finite, steps
        halved; True: nothing moves), else ``(theta, new, step, g_eff)`` (the last two None for
        steepest ascent) for :meth:`_hyper_apply`.
        """
        a = self._a
        d = self.input_dim
        smin, smax = self.adaptation.step_bounds
        G = self._lml_grad(s, i, Kf, Xc).tolist()
        th = [*a["log_ls"][s, i].tolist(), float(a["log_sf"][s, i]), float(a["log_sn"][s, i])]
        tau = self.adaptation.prior_std
        if tau is not None:  # MAP: Gaussian prior around the initial values
            it2 = 1.0 / tau**2
            G = [g - (t - t0) * it2 for g, t, t0 in zip(G, th, self._th0[i])]
        fix_noise = not self.adaptation.learn_noise
        if fix_noise:  # sigma_n stays: no gradient, so no RPROP step or memory either
            G[d + 1] = 0.0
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
            lr = self.adaptation.lr
            for k in range(d + 2):
                t = th[k] + lr * G[k]
                new.append(min(max(t, lo[k]), hi[k]))
        if fix_noise:
            new[d + 1] = th[d + 1]  # exactly, even outside the box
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
                a["rp_step"][s, i] = be.clamp_min(a["rp_step"][s, i] * _ETA_MINUS, self.adaptation.step_bounds[0])
                a["rp_prev"][s, i] = 0.0
        return accepted

    def _hyper_apply(self, s: int, i: int, n: int, Xc: Any, th: list[float], new: list[float], st: list[float] | None, g_eff: list[float] | None) -> bool:
        """Refactorise output ``i`` of slot ``s`` (``n`` samples) at the proposed ``new``
        log-hyperparameters, test acceptance (``accept``) and commit."""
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
        if self.adaptation.accept == "improve":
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
        """``spread``: finish the pending step if there is one (its slot, refactorised at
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
            self._hyper_apply(s_p, i_p, n, Xs - self._be.colmean(Xs), th, pend[0], pend[1] if rprop else None, pend[2] if rprop else None)
            return s_p
        if i is None:
            return -1
        n = self._cnt[s]
        Kf = self._kf_get(s, n, i)
        Xs = a["X"][s, :n]
        self._st["ver"] += 1
        r = self._hyper_propose(s, i, Kf, Xs - self._be.colmean(Xs))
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
