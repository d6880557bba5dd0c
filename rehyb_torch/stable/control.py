"""Reproductivity-preserving stabilisation, paper 2 Sec. III-C: eq. (19) with the constraint of
eq. (24), warm-started at the closest training state that satisfies it, skipped when the nominal
model already satisfies it (Remark 5). Stabilised model eq. (2): ``f_hat(x) = mu(x) + u*(x)``.

Two solvers of the same problem

    min_u 1/2 u^T u   s.t.   g(u) = V(mu(x) + u) - V(x) + rho log(1 + V(x)) <= 0      (19a), (24)

- ``"sqp"`` (default): a batched feasible sequential-quadratic-programming method in torch. Each
  iteration linearises ``g`` at the current feasible ``u``; the QP "min 1/2 |v|^2 s.t.
  g + a^T (v - u) <= 0" (one linear constraint) has the closed-form solution
  ``v = 0`` if ``a^T u - g >= 0`` else ``v = (a^T u - g) / |a|^2 a`` (projection of 0 onto a
  half-space). Candidates: ``v`` pulled back onto ``g = -tau`` (tau = 1e-9 (1 + |b|)) by one and by two
  Newton steps along ``grad g`` (second-order correction) and ``u + t (v - u)`` for ``t`` in ``{1, 1/4}`` (times the step factor), all
  evaluated in one batch; the feasible candidate (``g <= 0``) of smallest norm that lowers
  ``|u|`` is taken, so every iterate is feasible and the objective decreases monotonically. When no
  candidate is accepted the step factor shrinks 20-fold (it doubles back towards 1 on success). It
  stops when a full-length iteration lowers ``|u|^2`` by less than ``tol`` (relative), when the
  step factor falls below 1e-7, or after ``max_iter``.
- ``"slsqp"``: scipy's SLSQP per point (reference, slow), same start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from rehyb_torch.gp._state import TransactionalLoad
from rehyb_torch.stable.gpssm import GPSSM
from rehyb_torch.stable.lyapunov import LyapunovFunction
from rehyb_torch.threads import scoped

__all__ = ["StabilisedModel", "ControlInfo"]


@dataclass
class ControlInfo:
    """Diagnostics of one batched control solve.

    Attributes:
        nontrivial: ``[n]`` bool, points where the nominal model violates eq. (24) (``u* != 0``).
        iterations: SQP iterations used (max over the batch) or SLSQP iterations summed.
        feasible: ``[n]`` bool, eq. (24) holds at the returned ``u``.
    """

    nontrivial: Tensor
    iterations: int
    feasible: Tensor


class StabilisedModel(TransactionalLoad, nn.Module):
    """Stabilised GP-SSM, eq. (2), with the optimal virtual control of eqs. (19)/(24).

    Args:
        nominal: fitted :class:`GPSSM` (the nominal model eq. (11)).
        lyapunov: fitted control Lyapunov function (NP, WSAQF or SOS).
        candidates: ``[C, d]`` training states used as warm starts (the origin is added).
        rho: margin of eq. (24) (paper 0.01).
        solver: ``"sqp"`` (batched torch) or ``"slsqp"`` (scipy, per point).
        max_iter: iteration limit of the solver.
        tol: SQP stops when an iteration lowers ``|u|^2`` by less than this fraction.
    """

    def __init__(self, nominal: GPSSM, lyapunov: LyapunovFunction, candidates: Tensor, rho: float = 0.01,
                 solver: str = "sqp", max_iter: int = 20, tol: float = 1e-4) -> None:
        super().__init__()
        if solver not in ("sqp", "slsqp"):
            raise ValueError(f"solver must be 'sqp' or 'slsqp', got {solver!r}")
        if not (rho > 0 and math.isfinite(rho)):
            raise ValueError(f"rho must be a finite positive float, got {rho!r}")
        d = nominal.state_dim
        if candidates.dim() != 2 or candidates.shape[1] != d or not bool(torch.isfinite(candidates).all()):
            raise ValueError(f"candidates must be a finite tensor of shape [C, {d}], got {tuple(candidates.shape)}")
        self.nominal = nominal
        self.lyapunov = lyapunov
        self.rho = float(rho)
        self.solver = solver
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        dtype = nominal.X.dtype
        c = torch.cat([torch.zeros(1, d, dtype=dtype, device=candidates.device), candidates.to(dtype)])
        self.register_buffer("candidates", c)
        with torch.no_grad():
            self.register_buffer("candidate_values", lyapunov(c))

    def bound(self, v_x: Tensor) -> Tensor:
        """Right-hand side of eq. (24) moved over: ``V(x) - rho log(1 + V(x))``."""
        return v_x - self.rho * torch.log1p(v_x)

    @torch.no_grad()
    @scoped(0)  # a few [n, d] states per call: one thread (a second one only forks and spins)
    def control(self, x: Tensor) -> tuple[Tensor, ControlInfo]:
        """Optimal virtual control ``u*(x)`` of eqs. (19)/(24).

        Args:
            x: ``[n, d]`` states.

        Returns:
            ``(u [n, d], info)``; ``u = 0`` where the nominal model satisfies eq. (24) (Remark 5).
        """
        if x.dim() != 2 or x.shape[1] != self.nominal.state_dim:
            raise ValueError(f"x must have shape [n, {self.nominal.state_dim}], got {tuple(x.shape)}")
        self.lyapunov.freeze()
        try:
            return self._control(x.to(self.candidates.dtype))
        finally:
            self.lyapunov.unfreeze()

    def _control(self, x: Tensor) -> tuple[Tensor, ControlInfo]:
        V = self.lyapunov
        mu = self.nominal(x)
        b = self.bound(V(x))
        bad = V(mu) > b
        u = torch.zeros_like(x)
        feasible = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        iters = 0
        if bool(bad.any()):
            idx = bad.nonzero().squeeze(-1)
            mu_b, b_b = mu[idx], b[idx]
            # warm start: closest training state (incl. origin) with V(c) <= bound
            ok = self.candidate_values[None, :] <= b_b[:, None]
            dist = torch.cdist(mu_b, self.candidates)
            dist = torch.where(ok, dist, torch.full_like(dist, float("inf")))
            j = dist.argmin(-1)
            u0 = self.candidates[j] - mu_b
            if self.solver == "sqp":
                ub, iters = self._sqp(mu_b, b_b, u0)
            else:
                ub, iters = self._slsqp(mu_b, b_b, u0)
            u[idx] = ub
            feasible[idx] = V(mu_b + ub) <= b_b + 1e-12 * (1 + b_b.abs())
        return u, ControlInfo(bad, iters, feasible)

    def _sqp(self, mu: Tensor, b: Tensor, u: Tensor) -> tuple[Tensor, int]:
        V = self.lyapunov
        n, d = u.shape
        ts = torch.tensor([1.0, 0.25], dtype=u.dtype, device=u.device)  # [T]
        active = torch.ones(n, dtype=torch.bool, device=u.device)
        radius = torch.ones(n, dtype=u.dtype, device=u.device)  # step-length factor (shrinks on failure)
        it = 0
        for it in range(1, self.max_iter + 1):
            ia = active.nonzero().squeeze(-1)
            if ia.numel() == 0:
                break
            ua, mua, ba, ra = u[ia], mu[ia], b[ia], radius[ia]
            m = ia.numel()
            val, a = V.value_and_grad(mua + ua)
            g = val - ba
            rhs = (a * ua).sum(-1) - g
            an2 = (a * a).sum(-1)
            coef = torch.where((rhs < 0) & (an2 > 0), rhs / an2.clamp_min(1e-300), torch.zeros_like(rhs))
            v = coef[:, None] * a  # closed-form solution of the linearised QP
            # second-order correction: two Newton steps of g onto the level set g = -tau (slightly
            # inside, so that convex constraints, where Newton stays outside, are met)
            tau = 1e-9 * (1.0 + ba.abs())
            corr = []
            vc = v
            for _ in range(2):
                gv, av = V.value_and_grad(mua + vc)
                gv = gv - ba
                avn = (av * av).sum(-1).clamp_min(1e-300)
                vc = vc - torch.where(gv > -tau, (gv + 2.0 * tau) / avn, torch.zeros_like(gv))[:, None] * av
                corr.append(vc[:, None, :])
            step = v - ua
            tt = ra[:, None] * ts[None, :]  # [m, T]
            trial = torch.cat([*corr, ua[:, None, :] + tt[:, :, None] * step[:, None, :]], 1)  # [m, T+2, d]
            gt = V(mua[:, None, :] + trial) - ba[:, None]
            nt = (trial * trial).sum(-1)
            nu = (ua * ua).sum(-1, keepdim=True)
            acc = (gt <= 0) & (nt < nu * (1 - 1e-9))
            any_acc = acc.any(-1)
            best = torch.where(acc, nt, torch.full_like(nt, float("inf"))).argmin(-1)
            new_u = trial[torch.arange(m, device=u.device), best]
            new_n = nt[torch.arange(m, device=u.device), best]
            u[ia] = torch.where(any_acc[:, None], new_u, ua)
            radius[ia] = torch.where(any_acc, (ra * 2.0).clamp_max(1.0), ra * 0.05)
            converged = any_acc & (ra >= 1.0) & (new_n > nu.squeeze(-1) * (1 - self.tol))
            done = converged | (radius[ia] < 1e-7)
            active[ia[done]] = False
        return u, it

    def _slsqp(self, mu: Tensor, b: Tensor, u0: Tensor) -> tuple[Tensor, int]:
        from scipy.optimize import minimize  # noqa: PLC0415

        V = self.lyapunov
        out = u0.clone()
        total = 0
        for i in range(u0.shape[0]):
            m_i, b_i = mu[i : i + 1], float(b[i])

            def con(uu: np.ndarray) -> float:
                t = torch.as_tensor(uu, dtype=mu.dtype).reshape(1, -1)
                return b_i - float(V(m_i + t))

            def con_jac(uu: np.ndarray) -> np.ndarray:
                t = torch.as_tensor(uu, dtype=mu.dtype).reshape(1, -1)
                _, gr = V.value_and_grad(m_i + t)
                return -gr[0].cpu().numpy()

            res = minimize(lambda uu: 0.5 * float(uu @ uu), u0[i].cpu().numpy(), jac=lambda uu: uu, method="SLSQP",
                           constraints=[{"type": "ineq", "fun": con, "jac": con_jac}],
                           options={"maxiter": self.max_iter * 5, "ftol": 1e-12})
            cand = torch.as_tensor(res.x, dtype=mu.dtype)
            # keep SLSQP's answer only if feasible (it may end slightly infeasible)
            if con(res.x) >= 0:
                out[i] = cand
            total += int(res.nit)
        return out, total

    # warm-start candidates [C, d] and their values [C]; loads are transactional and validated
    # (TransactionalLoad), checkpoints carry a CRC-32
    _resizable_buffers = {"candidates": (0,), "candidate_values": (0,)}
    _state_checksum = True

    def _validate_loaded(self) -> None:
        if self.candidate_values.shape[0] != self.candidates.shape[0]:
            raise ValueError(f"loaded candidates {list(self.candidates.shape)} and candidate_values "
                             f"{list(self.candidate_values.shape)} must hold the same number of states")

    @torch.no_grad()
    def forward(self, x: Tensor) -> Tensor:
        """Eq. (2): ``f_hat(x) = mu(x) + u*(x)`` for ``x [n, d]`` -> ``[n, d]``."""
        u, _ = self.control(x)
        return self.nominal(x.to(self.candidates.dtype)) + u

    @torch.no_grad()
    @scoped(0)  # up to max_steps small steps: one thread
    def simulate(self, x0: Tensor, target_radius: float = 10.0, max_steps: int = 1000) -> tuple[list[Tensor], Tensor]:
        """Roll out eq. (2) from ``x0 [n, d]`` until ``||x|| <= target_radius`` or ``max_steps``.

        Returns:
            ``(trajectories, converged)``: ``n`` tensors ``[T_i + 1, d]`` (start included, last state
            the first one inside the target ball, or the state after ``max_steps``) and ``[n]``
            bool whether the target ball was reached.
        """
        if x0.dim() != 2 or x0.shape[1] != self.nominal.state_dim:
            raise ValueError(f"x0 must have shape [n, {self.nominal.state_dim}], got {tuple(x0.shape)}")
        if not (target_radius > 0):
            raise ValueError(f"target_radius must be > 0, got {target_radius!r}")
        x = x0.to(self.candidates.dtype).clone()
        n = x.shape[0]
        hist = [[x[i].clone()] for i in range(n)]
        alive = x.norm(dim=-1) > target_radius
        for _ in range(max_steps):
            ia = alive.nonzero().squeeze(-1)
            if ia.numel() == 0:
                break
            xn = self(x[ia])
            x[ia] = xn
            for k, i in enumerate(ia.tolist()):
                hist[i].append(xn[k].clone())
            alive[ia] = xn.norm(dim=-1) > target_radius
        converged = x.norm(dim=-1) <= target_radius
        return [torch.stack(h) for h in hist], converged
