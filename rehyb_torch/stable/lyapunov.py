"""Control Lyapunov functions of paper 2: nonparametric V_NP (eqs. (12)-(18)) and the parametric
baselines WSAQF (eqs. (20)-(21)) and SOS (eq. (22)), the latter fitted by eq. (23).

All three act on states ``x`` in data units. The quadratic / polynomial parts are written in
``z = x / s``: with ``normalise=True`` (default of WSAQF and SOS) ``s = max_m ||x_k^(m)||`` (a buffer
set by ``fit``), which keeps their eq. (23) fit well conditioned and their values O(1); with
``normalise=False`` (default of V_NP, the paper's ``l(x) = x^T P0 x``) ``s = 1``. The PD matrices
have eigenvalues >= 0.01 in these coordinates.
"""

from __future__ import annotations

import math
import time

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rehyb_torch.gp._state import TransactionalLoad
from rehyb_torch.gp.kernels import se_ard_kernel
from rehyb_torch.gp.numerics import check_matrix, psd_cholesky
from rehyb_torch.gp.optim import minimise
from rehyb_torch.stable.gpssm import MAX_JITTER_TRIES, SEARDHyperparameters
from rehyb_torch.threads import scoped

__all__ = ["PDMatrix", "LyapunovFunction", "ParametricLyapunov", "NonparametricLyapunov", "WSAQFLyapunov", "SOSLyapunov"]


class PDMatrix(nn.Module):
    """Positive definite ``P = L L^T + floor I`` with a Cholesky factor ``L`` (diagonal through a
    softplus), so every eigenvalue of ``P`` is ``>= floor`` (paper 2 Sec. IV-A: 0.01).

    Args:
        n: matrix size. floor: eigenvalue floor. init_scale: ``P ~= init_scale I`` at start.
    """

    def __init__(self, n: int, floor: float = 0.01, init_scale: float = 1.0, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        if not (floor > 0):
            raise ValueError(f"floor must be > 0, got {floor!r}")
        self.n = n
        self.floor = float(floor)
        diag0 = math.sqrt(max(init_scale - floor, 1e-6))
        raw = torch.zeros(n, n, dtype=dtype)
        raw.diagonal().fill_(math.log(math.expm1(diag0)))
        self.raw = nn.Parameter(raw)

    def cholesky_factor(self) -> Tensor:
        """``[n, n]`` lower-triangular ``L`` with positive diagonal."""
        off = torch.tril(self.raw, -1)
        return off + torch.diag_embed(F.softplus(torch.diagonal(self.raw)))

    def forward(self) -> Tensor:
        """``[n, n]`` the PD matrix ``L L^T + floor I``."""
        L = self.cholesky_factor()
        return L @ L.T + self.floor * torch.eye(self.n, dtype=L.dtype, device=L.device)

    @torch.no_grad()
    def randomise(self, generator: torch.Generator, scale: float = 1.0) -> None:
        """Random restart: ``raw ~ N(0, scale^2)`` drawn from ``generator`` (on CPU)."""
        r = torch.randn(self.raw.shape, generator=generator, dtype=self.raw.dtype) * scale
        self.raw.copy_(r.to(self.raw.device))


class LyapunovFunction(TransactionalLoad, nn.Module):
    """Base class: ``V(x)`` for ``x [..., d]`` -> ``[...]``, with ``V(0) = 0`` and ``V > 0`` elsewhere.

    Subclasses implement :meth:`_value` on normalised states and :meth:`fit`. Loads are
    transactional and validated (:class:`~rehyb_torch.gp._state.TransactionalLoad`), checkpoints
    carry a CRC-32.
    """

    _state_checksum = True

    def __init__(self, state_dim: int = 2, dtype: torch.dtype = torch.float64, normalise: bool = True) -> None:
        super().__init__()
        if not isinstance(state_dim, int) or state_dim < 1:
            raise ValueError(f"state_dim must be a positive int, got {state_dim!r}")
        self.state_dim = state_dim
        self.normalise = bool(normalise)
        self.register_buffer("scale", torch.ones((), dtype=dtype))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))
        self.train_seconds = float("nan")

    def _check_pairs(self, x_k: Tensor, x_k1: Tensor) -> tuple[Tensor, Tensor]:
        check_matrix(x_k, "x_k", self.state_dim, min_rows=1)
        check_matrix(x_k1, "x_k1", self.state_dim, min_rows=1)
        if x_k.shape != x_k1.shape:
            raise ValueError(
                f"x_k and x_k1 must have the same shape [M, {self.state_dim}], got {tuple(x_k.shape)} and {tuple(x_k1.shape)}"
            )
        dtype, dev = self.scale.dtype, self.scale.device
        return x_k.to(dtype=dtype, device=dev), x_k1.to(dtype=dtype, device=dev)

    def forward(self, x: Tensor) -> Tensor:
        """``V(x)``: ``x [..., d]`` -> ``[...]``."""
        if x.shape[-1] != self.state_dim:
            raise ValueError(f"x must have shape [..., {self.state_dim}], got {tuple(x.shape)}")
        return self._value(x.to(self.scale.dtype))

    def _value(self, x: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def decrease_violation(self, x_k: Tensor, x_k1: Tensor) -> Tensor:
        """Eq. (23) objective: ``sum_m max(0, V(x_{k+1}^(m)) - V(x_k^(m)))`` (scalar)."""
        return torch.relu(self(x_k1) - self(x_k)).sum()

    def freeze(self) -> None:
        """Cache parameter-derived constants for repeated evaluation (no gradients to parameters);
        :meth:`unfreeze` drops the cache. The default implementation caches nothing."""

    def unfreeze(self) -> None:
        """Drop the cache made by :meth:`freeze`."""

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``V(x) [n]`` and ``dV/dx [n, d]`` for independent points ``x [n, d]`` (autograd)."""
        with torch.enable_grad():
            xg = x.detach().clone().requires_grad_(True)
            v = self(xg)
            (g,) = torch.autograd.grad(v.sum(), xg)
        return v.detach(), g


class ParametricLyapunov(LyapunovFunction):
    """Base of the parametric baselines (WSAQF, SOS): parameters fitted by eq. (23)."""

    def _randomise(self, gen: torch.Generator) -> None:
        """A random restart: re-draw every PD matrix (subclasses add their own parameters)."""
        for mod in self.modules():
            if isinstance(mod, PDMatrix):
                mod.randomise(gen, 0.7)

    @scoped()
    def fit(self, x_k: Tensor, x_k1: Tensor, steps: int = 200, lr: float = 0.05, restarts: int = 3,
            generator: torch.Generator | None = None) -> "ParametricLyapunov":
        """Fit the parameters by eq. (23): Adam from ``restarts`` starts (the first from the default
        init, the others from :meth:`_randomise`), keeping the best. ``x_k, x_k1``: ``[M, d]``."""
        x_k, x_k1 = self._check_pairs(x_k, x_k1)
        t0 = time.perf_counter()
        with torch.no_grad():
            self.scale.copy_(x_k.norm(dim=-1).max().clamp_min(1e-12) if self.normalise else torch.ones_like(self.scale))
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        params = list(self.parameters())
        best_loss = float("inf")
        best = [p.detach().clone() for p in params]
        init = [p.detach().clone() for p in params]
        for r in range(max(1, restarts)):
            with torch.no_grad():
                for p, p0 in zip(params, init):
                    p.copy_(p0)
                if r > 0:
                    self._randomise(gen)
            minimise(params, lambda: self.decrease_violation(x_k, x_k1), "adam", steps, lr, stop_at=0.0)
            with torch.no_grad():
                final = float(self.decrease_violation(x_k, x_k1))
            if final < best_loss and math.isfinite(final):
                best_loss = final
                best = [p.detach().clone() for p in params]
        with torch.no_grad():
            for p, b in zip(params, best):
                p.copy_(b)
        self.final_loss = best_loss
        self.train_seconds = time.perf_counter() - t0
        self.fitted.fill_(True)
        return self


class WSAQFLyapunov(ParametricLyapunov):
    """Weighted sum of asymmetric quadratic functions, eqs. (20)-(21) ([7] of paper 2):

    ``V(x) = z^T P0 z + sum_{l=1}^L beta_l(z) (z^T P_l (z - eps_l))^2``, ``beta_l = 1`` iff
    ``z^T P_l (z - eps_l) >= 0``; ``z = x / s``. ``L = 3`` gives 18 parameters in 2-D.
    """

    def __init__(
        self, state_dim: int = 2, num_terms: int = 3, floor: float = 0.01, dtype: torch.dtype = torch.float64, normalise: bool = True
    ) -> None:
        super().__init__(state_dim, dtype, normalise)
        if not isinstance(num_terms, int) or num_terms < 0:
            raise ValueError(f"num_terms must be a non-negative int, got {num_terms!r}")
        self.num_terms = num_terms
        self.P = nn.ModuleList([PDMatrix(state_dim, floor, 1.0, dtype) for _ in range(num_terms + 1)])
        self.eps = nn.Parameter(torch.zeros(num_terms, state_dim, dtype=dtype))
        if num_terms:
            with torch.no_grad():  # spread the asymmetry centres for a non-degenerate start
                ang = torch.arange(num_terms, dtype=dtype) * (2 * math.pi / num_terms)
                self.eps.copy_(0.3 * torch.stack([ang.cos(), ang.sin()], -1)[:, :state_dim])

    def _randomise(self, gen: torch.Generator) -> None:
        super()._randomise(gen)
        e = torch.randn(self.eps.shape, generator=gen, dtype=self.eps.dtype) * 0.5
        self.eps.copy_(e.to(self.eps.device))

    def _value(self, x: Tensor) -> Tensor:
        z = x / self.scale
        v = torch.einsum("...i,ij,...j->...", z, self.P[0](), z)
        for j in range(self.num_terms):
            s = torch.einsum("...i,ij,...j->...", z, self.P[j + 1](), z - self.eps[j])
            v = v + torch.where(s >= 0, s * s, torch.zeros_like(s))
        return v

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Analytic ``V [n]`` and ``dV/dx [n, d]``: ``grad_z V = 2 P0 z + sum_l beta_l 2 s_l
        P_l (2 z - eps_l)`` with ``s_l = z^T P_l (z - eps_l)``, then ``/ s``."""
        with torch.no_grad():
            x = x.to(self.scale.dtype)
            z = x / self.scale
            P0 = self.P[0]()
            v = torch.einsum("ni,ij,nj->n", z, P0, z)
            g = 2.0 * z @ P0
            for j in range(self.num_terms):
                Pl = self.P[j + 1]()
                s = torch.einsum("ni,ij,nj->n", z, Pl, z - self.eps[j])
                on = s >= 0
                v = v + torch.where(on, s * s, torch.zeros_like(s))
                g = g + torch.where(on, 2.0 * s, torch.zeros_like(s))[:, None] * ((2.0 * z - self.eps[j]) @ Pl)
            return v, g / self.scale


def _monomials_deg2(z: Tensor) -> Tensor:
    """``[..., d]`` -> all monomials of degree 1 and 2, ``[..., d + d (d + 1) / 2]`` (eq. (22))."""
    d = z.shape[-1]
    quad = [z[..., i] * z[..., j] for i in range(d) for j in range(i, d)]
    return torch.cat([z, torch.stack(quad, -1)], -1)


class SOSLyapunov(ParametricLyapunov):
    """Sum-of-squares Lyapunov function eq. (22) ([8] of paper 2): ``V(x) = m(z)^T P0 m(z)`` with
    the monomials of degree 1 and 2 of ``z = x / s`` (5 in 2-D, so 15 free parameters)."""

    def __init__(self, state_dim: int = 2, floor: float = 0.01, dtype: torch.dtype = torch.float64, normalise: bool = True) -> None:
        super().__init__(state_dim, dtype, normalise)
        n = state_dim + state_dim * (state_dim + 1) // 2
        self.P = PDMatrix(n, floor, 1.0, dtype)

    def _value(self, x: Tensor) -> Tensor:
        m = _monomials_deg2(x / self.scale)
        return torch.einsum("...i,ij,...j->...", m, self.P(), m)

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Analytic ``V [n]`` and ``dV/dx [n, d]``: ``grad_z V = 2 J_m(z)^T P0 m(z)``, then ``/ s``."""
        with torch.no_grad():
            x = x.to(self.scale.dtype)
            z = x / self.scale
            d = z.shape[-1]
            m = _monomials_deg2(z)
            pm = m @ self.P()
            g = 2.0 * pm[:, :d].clone()
            col = d
            for i in range(d):
                for j in range(i, d):
                    g[:, i] += 2.0 * pm[:, col] * z[:, j]
                    g[:, j] += 2.0 * pm[:, col] * z[:, i]
                    col += 1
            return (m * pm).sum(-1), g / self.scale


class NonparametricLyapunov(SEARDHyperparameters, LyapunovFunction):
    """Nonparametric control Lyapunov function V_NP, eqs. (12)-(16), Lemma 2.

    ``V_inf(x) = lambda^T (k(X_k, x) - k(X_{k+1}, x))`` (eq. (12)) with
    ``lambda = kappa^{-1} l(X_{k+1})`` (eq. (14)) and kappa of eq. (15), i.e. the GP-regression
    solution of the Bellman equation ``V_inf(x) - V_inf(f(x)) = l(f(x))`` on the training pairs.
    ``V(x) = l(x) + max{0, V_inf(x) - V_inf(0)}`` (eq. (16)) with ``l(x) = z^T P0 z``, by default
    in data units (``normalise=False``: ``z = x``, the paper's ``l(x) = x^T P0 x``, ``P0 >= 0.01 I``).

    Note on eq. (16): the paper prints ``+ V_inf(0)`` but states the intent "enforce V(0) = 0";
    only the shift ``- V_inf(0)`` gives ``V(0) = 0`` for every fit, so that is what is used.
    Along each training chain that ends at the origin, ``V_inf(x_k) - V_inf(0)`` is the sum of the
    remaining stage costs (>= 0), so the max is inactive there and
    ``V(x_k) - V(x_{k+1}) = l(x_k) > 0``.

    Hyperparameters ``psi = [l_1..l_d, sigma_f]`` and ``P0`` are fitted jointly by maximising the
    likelihood eq. (18) (the paper's eq. (17) writes min of the log-likelihood; the negative is
    minimised here).

    Args:
        regulariser: diagonal added to kappa (paper 1e-14), escalated only if Cholesky fails.
        lengthscale: initial length-scale of the eq. (18) fit (default: the middle of the bounds).
        lengthscale_bounds: bounds of the SE-ARD length-scales (data units).
        max_bellman_residual: if set, the Lemma 2 cap: after the eq. (18) fit the length-scales are
            shrunk by ``shrink`` until the Bellman identity
            ``V_inf(x_k) - V_inf(x_{k+1}) = l(x_{k+1})`` holds on every training pair within this
            fraction of ``max l(x_{k+1})``, every pair decreases ``V``, and kappa factorises with
            the bare regulariser; ``None`` keeps the eq. (18) optimum.
        shrink: factor of one cap step (0 < shrink < 1).
    """

    def __init__(self, state_dim: int = 2, regulariser: float = 1e-14, floor: float = 0.01,
                 lengthscale: float | None = None, signal_std: float = 1.0,
                 lengthscale_bounds: tuple[float, float] = (0.25, 1.25), dtype: torch.dtype = torch.float64,
                 normalise: bool = False, max_bellman_residual: float | None = None, shrink: float = 0.8) -> None:
        super().__init__(state_dim, dtype, normalise)
        if max_bellman_residual is not None and not (max_bellman_residual > 0 and math.isfinite(max_bellman_residual)):
            raise ValueError(f"max_bellman_residual must be None or a finite positive float, got {max_bellman_residual!r}")
        if not (0 < shrink < 1):
            raise ValueError(f"shrink must lie in (0, 1), got {shrink!r}")
        self.max_bellman_residual = None if max_bellman_residual is None else float(max_bellman_residual)
        self.shrink = float(shrink)
        self.cap_steps = 0
        lo, hi = (float(b) for b in lengthscale_bounds)
        if lengthscale is None:
            lengthscale = 0.5 * (lo + hi)
        if not (0 < lo < lengthscale < hi):
            raise ValueError(f"need 0 < lengthscale_bounds[0] < lengthscale < lengthscale_bounds[1], got {lengthscale}, {lengthscale_bounds}")
        if not (regulariser > 0 and math.isfinite(regulariser)):
            raise ValueError(f"regulariser must be a finite positive float, got {regulariser!r}")
        if not (signal_std > 0):
            raise ValueError(f"signal_std must be > 0, got {signal_std!r}")
        self.regulariser = float(regulariser)
        self.lengthscale_bounds = (lo, hi)
        self._init_se_ard((state_dim,), (), lengthscale, signal_std, (lo, hi), dtype)
        self.P0 = PDMatrix(state_dim, floor, 1.0, dtype)
        self.register_buffer("Z", torch.zeros(0, state_dim, dtype=dtype))  # [U, d] unique rows of [X_k; X_{k+1}]
        self.register_buffer("w", torch.zeros(0, dtype=dtype))  # [U] merged [lambda; -lambda]
        self.register_buffer("v_inf0", torch.zeros((), dtype=dtype))
        self.register_buffer("jitter", torch.zeros((), dtype=dtype))
        self._frozen: tuple[Tensor, Tensor, Tensor, Tensor] | None = None

    def stage_cost(self, x: Tensor) -> Tensor:
        """``l(x) = z^T P0 z``, ``z = x / s``: ``[..., d]`` -> ``[...]``."""
        z = x / self.scale
        P0 = self._frozen[2] if self._frozen is not None else self.P0()
        return torch.einsum("...i,ij,...j->...", z, P0, z)

    def kappa(self, x_k: Tensor, x_k1: Tensor) -> Tensor:
        """Eq. (15): ``kappa_mn = k(x_k^m, x_k^n) - k(x_{k+1}^m, x_k^n) - k(x_k^m, x_{k+1}^n)
        + k(x_{k+1}^m, x_{k+1}^n)`` (the paper's print repeats one index pair; this is the kernel
        of its proof). ``[M, d]`` x2 -> ``[M, M]``."""
        M = x_k.shape[0]
        Zs = torch.cat([x_k, x_k1])
        K = se_ard_kernel(Zs, Zs, self.lengthscale, self.signal_var, exact_diagonal=True)
        k11, k12, k21, k22 = K[:M, :M], K[:M, M:], K[M:, :M], K[M:, M:]
        kap = k11 - k21 - k12 + k22
        return 0.5 * (kap + kap.T)

    def negative_log_likelihood(self, x_k: Tensor, x_k1: Tensor) -> Tensor:
        """Negative of eq. (18): ``1/2 l^T kappa^-1 l + 1/2 log|kappa| + M/2 log 2 pi`` (scalar)."""
        kap = self.kappa(x_k, x_k1)
        _, jit_t = psd_cholesky(kap.detach(), regulariser=self.regulariser, max_tries=MAX_JITTER_TRIES, name="kappa (eq. (15))")
        jit = float(jit_t)
        L = torch.linalg.cholesky(kap + jit * torch.eye(kap.shape[0], dtype=kap.dtype, device=kap.device))
        y = self.stage_cost(x_k1).unsqueeze(-1)
        a = torch.cholesky_solve(y, L)
        M = x_k.shape[0]
        return 0.5 * (y * a).sum() + torch.log(L.diagonal()).sum() + 0.5 * M * math.log(2 * math.pi)

    def v_inf(self, x: Tensor) -> Tensor:
        """Eq. (12): ``[..., d]`` -> ``[...]``."""
        batch = x.shape[:-1]
        xf = x.reshape(-1, self.state_dim)
        if self._frozen is not None:
            ls, sf2, _, Zs = self._frozen
            k = self._kernel_scaled(xf / ls, Zs, sf2)
        else:
            k = se_ard_kernel(xf, self.Z, self.lengthscale, self.signal_var, exact_diagonal=True)
        return (k @ self.w).reshape(batch)

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Analytic ``V [n]`` and ``dV/dx [n, d]`` of eq. (16):
        ``grad V = 2 P0 z / s + 1[V_inf > V_inf(0)] grad V_inf`` with
        ``grad V_inf(x) = -sum_j w_j k(x, Z_j) (x - Z_j) / l^2``."""
        if self.Z.shape[0] == 0:
            raise RuntimeError("NonparametricLyapunov.fit must be called before evaluation")
        with torch.no_grad():
            x = x.to(self.scale.dtype)
            ls, sf2, P0, Zs = self._consts()
            z = x / self.scale
            l_val = torch.einsum("ni,ij,nj->n", z, P0, z)
            l_grad = 2.0 * (z @ P0) / self.scale
            kw = self._kernel_scaled(x / ls, Zs, sf2) * self.w  # [n, U]
            vinf = kw.sum(-1)
            ginf = -(vinf[:, None] * x - kw @ self.Z) / (ls * ls)
            on = vinf > self.v_inf0
            v = l_val + torch.where(on, vinf - self.v_inf0, torch.zeros_like(vinf))
            return v, l_grad + on[:, None].to(x.dtype) * ginf

    def _consts(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(lengthscale [d], sigma_f^2, P0 [d, d], Z / lengthscale [U, d])``, cached if frozen."""
        if self._frozen is not None:
            return self._frozen
        ls = self.lengthscale
        return ls, self.signal_var, self.P0(), self.Z / ls

    @staticmethod
    def _kernel_scaled(a: Tensor, b: Tensor, sf2: Tensor) -> Tensor:
        """SE kernel eq. (6) on pre-scaled inputs ``a [n, d]``, ``b [U, d]`` -> ``[n, U]``."""
        return se_ard_kernel(a, b, torch.ones(a.shape[-1], dtype=a.dtype, device=a.device), sf2, exact_diagonal=True)

    def freeze(self) -> None:
        """Cache length-scales, sigma_f^2, P0 and the scaled data (used by the control solver)."""
        self._frozen = None
        with torch.no_grad():
            self._frozen = tuple(t.detach() for t in self._consts())

    def unfreeze(self) -> None:
        self._frozen = None

    def _value(self, x: Tensor) -> Tensor:
        if self.Z.shape[0] == 0:
            raise RuntimeError("NonparametricLyapunov.fit must be called before evaluation")
        return self.stage_cost(x) + torch.relu(self.v_inf(x) - self.v_inf0)

    @scoped()
    def fit(
        self, x_k: Tensor, x_k1: Tensor, optimise: bool = True, max_iter: int = 10
    ) -> "NonparametricLyapunov":
        """Fit ``psi`` and ``P0`` by eq. (18) (L-BFGS), then solve eq. (14) for ``lambda``.

        Args:
            x_k: ``[M, d]``; x_k1: ``[M, d]`` (the pair ``(0, 0)`` must not be included: it makes
                kappa singular; it is implied by ``V(0) = 0``).

        Raises:
            ValueError: bad input (model unchanged).
        """
        x_k, x_k1 = self._check_pairs(x_k, x_k1)
        if bool(((x_k - x_k1).norm(dim=-1) == 0).any()):
            raise ValueError("x_k and x_k1 must differ in every pair (a pair (x, x) makes kappa singular)")
        self.unfreeze()
        old = {k: v.detach().clone() for k, v in self.state_dict().items()}
        t0 = time.perf_counter()
        try:
            with torch.no_grad():
                self.scale.copy_(x_k.norm(dim=-1).max().clamp_min(1e-12) if self.normalise else torch.ones_like(self.scale))
            if optimise:
                params = [self.raw_lengthscale, self.log_signal_std, self.P0.raw]
                M = float(x_k.shape[0])
                minimise(params, lambda: self.negative_log_likelihood(x_k, x_k1) / M, "lbfgs", max_iter, restore_nonfinite=True)
            self._condition(x_k, x_k1)
            if self.max_bellman_residual is not None:
                self._cap_lengthscales(x_k, x_k1)
        except Exception:
            self.load_state_dict(old)
            raise
        self.train_seconds = time.perf_counter() - t0
        self.fitted.fill_(True)
        return self

    @torch.no_grad()
    def bellman_residual(self, x_k: Tensor, x_k1: Tensor) -> Tensor:
        """``[M]`` residual ``V_inf(x_k) - V_inf(x_{k+1}) - l(x_{k+1})`` of the Bellman identity."""
        return self.v_inf(x_k) - self.v_inf(x_k1) - self.stage_cost(x_k1)

    @torch.no_grad()
    def _cap_lengthscales(self, x_k: Tensor, x_k1: Tensor, max_steps: int = 60) -> None:
        """Lemma 2 cap: shrink the length-scales until the Bellman identity holds on the pairs."""
        lo = self.lengthscale_bounds[0]
        self.cap_steps = 0

        def ok() -> bool:
            tol = self.max_bellman_residual * float(self.stage_cost(x_k1).max())
            res = float(self.bellman_residual(x_k, x_k1).abs().max())
            decreasing = bool((self(x_k1) < self(x_k)).all())
            return res <= tol and decreasing and float(self.jitter) <= self.regulariser * (1 + 1e-9)

        for _ in range(max_steps):
            if ok():
                return
            ls = self.lengthscale * self.shrink
            if bool((ls <= lo).any()):
                break
            self.raw_lengthscale.copy_(self.raw_lengthscale_constraint.inverse_transform(ls))
            self._condition(x_k, x_k1)
            self.cap_steps += 1
        if not ok():
            raise ValueError(
                f"no length-scale above lengthscale_bounds[0] = {lo} satisfies the Bellman identity within "
                f"max_bellman_residual = {self.max_bellman_residual}; the data contain (near-)repeated pairs"
            )

    @torch.no_grad()
    def _condition(self, x_k: Tensor, x_k1: Tensor) -> None:
        kap = self.kappa(x_k, x_k1)
        L, jit = psd_cholesky(kap, regulariser=self.regulariser, max_tries=MAX_JITTER_TRIES, name="kappa (eq. (15))")
        lam = torch.cholesky_solve(self.stage_cost(x_k1).unsqueeze(-1), L).squeeze(-1)
        if not bool(torch.isfinite(lam).all()):
            raise ValueError("eq. (14) produced non-finite weights; check for repeated pairs")
        # V_inf(x) = sum_j w_j k(x, Z_j) over Z = [X_k; X_{k+1}], w = [lambda; -lambda]; along chains
        # x_{k+1}^(m) = x_k^(m+1), so equal rows are merged (weights summed): same function, half
        # the kernel evaluations
        Zu, inv = torch.unique(torch.cat([x_k, x_k1]), dim=0, return_inverse=True)
        wu = torch.zeros(Zu.shape[0], dtype=lam.dtype, device=lam.device).index_add_(0, inv, torch.cat([lam, -lam]))
        self.Z = Zu
        self.w = wu
        self.jitter = jit
        zero = torch.zeros(1, self.state_dim, dtype=x_k.dtype, device=x_k.device)
        self.v_inf0 = self.v_inf(zero)[0]

    # merged centres [U, d] and weights [U] follow the data
    _resizable_buffers = {"Z": (0,), "w": (0,)}

    def _validate_loaded(self) -> None:
        self._frozen = None
        if self.w.shape[0] != self.Z.shape[0]:
            raise ValueError(f"loaded Z {list(self.Z.shape)} and w {list(self.w.shape)} must hold the same number of centres")
