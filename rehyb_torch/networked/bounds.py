"""Tracking bounds of paper 3 (the constants of the error bound eqs. (10)-(12) are those of
:mod:`rehyb_torch.gp.bounds`, which ``NetworkedLoGGP.eta`` evaluates): Theorem 3
(eqs. (20)-(22), feedback-linearising law (19)), eq. (14) (ball radius of Algorithm 1), Lemma 2
(interval length) and Theorem 2 (stopping rule, eq. (16)).

Multi-output extension (the paper states the results for a scalar chain and says they extend to
multi-input canonical forms): for ``n`` joints with state ``e = [e_q, e_qd]`` the error dynamics
(20) read ``e_dot = A e + B (f - mu)`` with ``A = [[0, I], [-lambda k_c I, -k_c I]]`` and
``B = [0; I]``. The column ``p_d`` of the scalar case becomes the block ``P B`` and its Euclidean
norm the spectral norm ``||P B||_2``; the scalar error bound becomes the Euclidean norm of the
per-output bounds. For decoupled joints ``P = P_1 (x) I_n``, so ``||P B|| = ||p_d||`` of the
scalar problem (checked in the tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

if TYPE_CHECKING:
    from rehyb_torch.loggp.leaf import GPHyper, LeafGP
    from rehyb_torch.loggp.tree import TreeStructure

__all__ = [
    "TrackingErrorBound",
    "ball_radius",
    "certified_mean_lipschitz",
    "error_dynamics_matrices",
    "interval_for_period",
    "lemma2_min_interval",
    "reference_box_width",
    "sample_ball",
    "theorem2_threshold",
]


def error_dynamics_matrices(n_joints: int, k_c: float, lam: float | list[float] = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``A [2n, 2n]`` and ``B [2n, n]`` of the error dynamics (20) for the law (19).

    Second-order chain per joint (``d_x = 2``): ``nu = -k_c (lambda e_q + e_qd)``, so
    ``A = [[0, I], [-lambda k_c I, -k_c I]]``. ``lambda`` may be a scalar or one per joint.
    """
    if n_joints < 1:
        raise ValueError(f"n_joints must be >= 1, got {n_joints}")
    if not (k_c > 0 and math.isfinite(k_c)):
        raise ValueError(f"k_c must be positive and finite, got {k_c}")
    lam_v = np.broadcast_to(np.asarray(lam, dtype=np.float64), (n_joints,))
    if np.any(lam_v <= 0):
        raise ValueError(f"lambda must be > 0 (Hurwitz polynomial s + lambda), got {lam}")
    n = n_joints
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -k_c * np.diag(lam_v)
    A[n:, n:] = -k_c * np.eye(n)
    B = np.zeros((2 * n, n))
    B[n:, :] = np.eye(n)
    return A, B


@dataclass
class TrackingErrorBound:
    """Theorem 3: ultimate bound theta(kappa) = c * max eta(x_ref), eqs. (21)-(22).

    Solves ``A^T P + P A = -Q`` (scipy), checks condition (21)
    ``||P B|| < lambda_min(Q) / (2 (L_f + L_mu))`` and exposes the factor
    ``c = 2 ||P B|| sqrt(lambda_max P) / ((lambda_min Q - 2 ||P B|| (L_f + L_mu)) sqrt(lambda_min P))``
    so that ``theta = c * max_t' ||eta(x_ref(t'))||``. ``c = inf`` when (21) fails.
    """

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    L_f: float
    L_mu: float

    def __post_init__(self) -> None:
        n = self.A.shape[0]
        if self.A.shape != (n, n):
            raise ValueError(f"A must be square [n, n], got {self.A.shape}")
        if self.B.ndim != 2 or self.B.shape[0] != n:
            raise ValueError(f"B must have shape [{n}, m], got {self.B.shape}")
        if self.Q.shape != (n, n) or not np.allclose(self.Q, self.Q.T):
            raise ValueError(f"Q must be symmetric [{n}, {n}], got shape {self.Q.shape}")
        if np.linalg.eigvalsh(self.Q).min() <= 0:
            raise ValueError("Q must be positive definite")
        if np.max(np.linalg.eigvals(self.A).real) >= 0:
            raise ValueError("A must be Hurwitz (choose k_c > 0, lambda > 0)")
        if not (self.L_f >= 0 and self.L_mu >= 0):
            raise ValueError(f"L_f and L_mu must be >= 0, got {self.L_f}, {self.L_mu}")
        # scipy solves  a X + X a^H = q ; with a = A^T: A^T P + P A = -Q
        self.P = scipy.linalg.solve_continuous_lyapunov(self.A.T, -self.Q)
        self.P = 0.5 * (self.P + self.P.T)

    @staticmethod
    def for_joints(n_joints: int, k_c: float, lam: float = 1.0, L_f: float = 0.0, L_mu: float = 0.0, Q: np.ndarray | None = None) -> TrackingErrorBound:
        """Convenience constructor for the law (19) on ``n_joints`` second-order chains (Q = I by default)."""
        A, B = error_dynamics_matrices(n_joints, k_c, lam)
        return TrackingErrorBound(A, B, np.eye(2 * n_joints) if Q is None else np.asarray(Q, float), float(L_f), float(L_mu))

    @property
    def pd_norm(self) -> float:
        """||p_d(k_c)|| (scalar case) / ||P B||_2 (multi-input case)."""
        return float(np.linalg.norm(self.P @ self.B, 2))

    @property
    def condition_rhs(self) -> float:
        """Right-hand side of (21): lambda_min(Q) / (2 (L_f + L_mu))."""
        L = self.L_f + self.L_mu
        return math.inf if L == 0 else float(np.linalg.eigvalsh(self.Q).min()) / (2.0 * L)

    @property
    def condition_21(self) -> bool:
        """True if (21) holds, i.e. Theorem 3 applies."""
        return self.pd_norm < self.condition_rhs

    @property
    def factor(self) -> float:
        """c in theta = c * max eta(x_ref), eq. (22); ``inf`` when (21) fails."""
        if not self.condition_21:
            return math.inf
        ev = np.linalg.eigvalsh(self.P)
        lq = float(np.linalg.eigvalsh(self.Q).min())
        den = (lq - 2.0 * self.pd_norm * (self.L_f + self.L_mu)) * math.sqrt(ev.min())
        return 2.0 * self.pd_norm * math.sqrt(ev.max()) / den

    def theta(self, eta_max: Tensor | float) -> Tensor | float:
        """eq. (22): theta(kappa_t) = factor * max_t' eta(x_ref(t'))."""
        return eta_max * self.factor


def lemma2_min_interval(m_bar: float, bandwidth: float, delay: float) -> float:
    """Lemma 2: smallest admissible interval Delta_T = M_bar / B + 2 T_d."""
    if not (m_bar > 0 and bandwidth > 0 and delay >= 0):
        raise ValueError(f"need m_bar > 0, bandwidth > 0, delay >= 0, got {m_bar}, {bandwidth}, {delay}")
    return m_bar / bandwidth + 2.0 * delay


def interval_for_period(min_interval: float, period: float) -> tuple[float, int]:
    """Theorem 2 needs ``T_p = q Delta_T``: the smallest ``Delta_T >= min_interval`` dividing ``T_p``.

    Returns ``(Delta_T, q)``; if ``min_interval > T_p`` the interval is a multiple of the period
    and ``q`` is reported as 1 (the stopping rule then looks one interval ahead).
    """
    if not (period > 0 and min_interval > 0):
        raise ValueError(f"period and min_interval must be > 0, got {period}, {min_interval}")
    if min_interval <= period:
        q = int(math.floor(period / min_interval + 1e-9))
        return period / q, q
    k = int(math.ceil(min_interval / period - 1e-9))
    return k * period, 1


def theorem2_threshold(m_bar: float, m_growth: int) -> float:
    """Stopping threshold of Theorem 2 / eq. (16): learning stops q intervals after |D_j| > (M_bar - 2 m_bar) / 2."""
    return (m_bar - 2.0 * m_growth) / 2.0


def ball_radius(theta: Tensor, zeta: float, L_ref: float, dt: float) -> Tensor:
    """eq. (14): xi = 2 zeta + L_xref dt / 2 + theta(kappa_{t1 + j dt})."""
    return 2.0 * zeta + L_ref * dt / 2.0 + theta


def sample_ball(centers: Tensor, radius: Tensor, n: int, gen: torch.Generator) -> Tensor:
    """``n`` uniform samples in each Euclidean ball: ``centers [J, d]``, ``radius [J]`` -> ``[J, n, d]``."""
    J, d = centers.shape
    g = torch.randn(J, n, d, generator=gen, dtype=centers.dtype)
    g = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    r = torch.rand(J, n, 1, generator=gen, dtype=centers.dtype).pow(1.0 / d)
    return centers.unsqueeze(1) + g * r * radius.view(J, 1, 1)


def reference_box_width(xr: Tensor) -> float:
    """``max_{x, x' in Omega} ||x - x'||_inf`` for Omega = the bounding box of the reference points ``xr [J, d]``.

    Theorem 3 only evaluates eta at x_ref(t), so this box is the smallest compact Omega on which
    Lemma 1 is needed; eq. (11) as printed maximises over R^d, which is infinite.
    """
    if xr.ndim != 2 or xr.shape[0] < 1 or not bool(torch.isfinite(xr).all()):
        raise ValueError(f"xr must be finite points of shape [J, d], got {tuple(xr.shape)}")
    return float((xr.max(0).values - xr.min(0).values).max())


def certified_mean_lipschitz(tree: TreeStructure, leaves: dict[int, LeafGP], hyp: GPHyper) -> dict[str, float]:
    """A certified (global) Lipschitz constant of the aggregated mean of eq. (8), gating ramps included.

    With ``c_l = g_l / G``, ``g_l = omega_l / sigma_l^2``, ``G = sum_k g_k`` (so ``mu~ = sum_l c_l mu_l``):

    * ``|grad sum_l c_l grad mu_l| <= max_l L_mu_l`` with the RKHS bound
      ``L_mu_l = ||mu_l||_H sigma_f / l_min``, ``||mu_l||_H = sqrt(alpha^T K alpha)`` (per output);
    * ``|sum_l grad(c_l) mu_l| <= (sum_l |grad c_l|) max_l sup|mu_l|`` with ``sup|mu_l| <= ||mu_l||_H sigma_f``,
      ``sum_l |grad c_l| <= 2 sum_l |grad g_l| / G`` and ``G >= 1 / sigma_f^2``;
    * ``sum_l |grad omega_l| <= 2 sum_levels max_i 1 / o_i`` (product rule over the ramps
      ``clamp(0.5 + (x_j - s_i) / o_i, 0, 1)``; per tree level the reach probabilities sum to <= 1);
    * the posterior std is ``sigma_f / l_min``-Lipschitz and the latent posterior variance of a leaf
      with ``n`` points is at least ``s_l = sigma_f^2 sigma_y^2 / (sigma_y^2 + n sigma_f^2)``, so
      ``|grad (1 / sigma_l^2)| <= 2 sigma_f / (l_min s_l^{3/2})``.

    Returns ``leaf_rkhs`` (max_l L_mu_l: the individual-means constant the paper's proof uses),
    ``ramp_term`` (the gating part) and ``L_mu_certified`` (their sum), each the 2-norm over outputs.
    """
    sf, sn, lmin = hyp.signal_std, hyp.noise_std, min(hyp.lengthscale)
    depth: dict[int, int] = {0: 0}
    level_max: dict[int, float] = {}
    for i in range(tree.num_nodes):  # parents precede children (children are appended on split)
        if i > 0:
            depth[i] = depth[tree.parent[i]] + 1
        if not tree.is_leaf(i):
            level_max[depth[i]] = max(level_max.get(depth[i], 0.0), 1.0 / tree.ovl[i])
    R = 2.0 * sum(level_max.values())
    rk_max: Tensor | None = None
    inv_s_max = 0.0
    dvar_max = 0.0
    for leaf in leaves.values():
        if leaf.n == 0:
            continue
        a = leaf.alpha()  # [n, p]
        K = hyp.kernel(leaf.X[: leaf.n], leaf.X[: leaf.n])
        rk = (a * (K @ a)).sum(0).clamp_min(0).sqrt()  # ||mu_l,i||_H  [p]
        rk_max = rk if rk_max is None else torch.maximum(rk_max, rk)
        s_l = sf**2 * sn**2 / (sn**2 + leaf.n * sf**2)
        inv_s_max = max(inv_s_max, 1.0 / s_l)
        dvar_max = max(dvar_max, 2.0 * sf / (lmin * s_l**1.5))
    if rk_max is None:
        return {"leaf_rkhs": 0.0, "ramp_term": 0.0, "L_mu_certified": 0.0, "ramp_slope_sum": R}
    leaf_term = rk_max * sf / lmin
    sum_grad_c = 2.0 * sf**2 * (R * inv_s_max + dvar_max)
    ramp = sum_grad_c * rk_max * sf
    return {"leaf_rkhs": float(leaf_term.norm()), "ramp_term": float(ramp.norm()),
            "L_mu_certified": float((leaf_term + ramp).norm()), "ramp_slope_sum": R}
