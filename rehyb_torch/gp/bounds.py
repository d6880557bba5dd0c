"""Probabilistic uniform error bound of an exact GP (paper 3 eqs. (9)-(12) with ``|L| = 1``).

Following Lederer, Umlauft & Hirche (2019), "Uniform error bounds for Gaussian process regression
with application to safe control" (Theorems 3.1 and 3.2), specialised to one GP (a LoG-GP with a
single leaf, ``omega_l = 1``, ``tilde sigma = sigma_l``), for every output separately::

    P( |f(x) - mu(x)| <= eta(x)  for all x in Omega ) >= 1 - delta                         (9)
    eta(x)  = sqrt(beta) sigma(x) + gamma                                                   (10)
    beta    = 2 log( d^{d/2} r_inf^d ) - 2 log( delta_beta 2^d tau^d )                      (11)
            = 2 log( M(tau) / delta_beta ),  M(tau) = (sqrt(d) r_inf / (2 tau))^d
    gamma   = (L_mu + L_f) tau + sqrt(beta) omega_sigma(tau)                                (12)

with ``Omega = [lower, upper]`` (a box), ``r_inf = max_i (upper_i - lower_i)`` (edge of the
enclosing cube, as in eq. (11)) and ``tau`` the grid constant of the covering of ``Omega``.
The constants are the package's one choice, one function each (the docstrings give the
derivations); :class:`UniformErrorBound` (one GP), ``LoGGP.error_bound`` (per leaf, ``|L|``
leaves in eq. (11)) and the networked scheme's ``eta`` all evaluate them:

* :func:`kernel_lipschitz` ``L_k = sigma_f^2 exp(-1/2) / l_min`` (SE-ARD kernel);
* :func:`mean_lipschitz` ``L_mu = L_k ||(K + sigma_on^2 I)^{-1} (y - m(X))||_1`` (posterior mean);
* :func:`std_modulus` ``omega_sigma(tau) = sqrt(2 tau L_k (1 + N ||(K + sigma_on^2 I)^{-1}||_2 sigma_f^2))``
  (posterior std; eq. (12) writes it ``L_sigma tau``);
* :func:`beta` (eq. (11), ``|L|`` local GPs) and :func:`sample_lipschitz_bound` (``L_f`` of a GP
  sample, Lederer Thm 3.2, with probability ``1 - delta_lipschitz``) unless ``L_f`` is given.

When ``L_f`` is derived from Thm 3.2 the failure probability is split, ``delta_beta + delta_L =
delta`` (half each by default), so the returned bound holds with probability ``>= 1 - delta`` for
each output. With a prior mean ``m``, ``f - mu = (f - m) - (mu - m)`` so the bound concerns the GP
part only and needs no Lipschitz constant of ``m``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ._state import TransactionalLoad
from .exact import ExactGP
from .kernels import SEARDKernel

__all__ = ["UniformErrorBound", "beta", "derivative_kernel_bounds", "kernel_lipschitz", "mean_lipschitz",
           "sample_lipschitz_bound", "std_modulus"]


_Num = Tensor | np.ndarray | float


def _sqrt(x: _Num) -> _Num:
    if isinstance(x, Tensor):
        return torch.sqrt(x)
    if isinstance(x, np.ndarray):
        return np.sqrt(x)
    return math.sqrt(x)


def kernel_lipschitz(signal_var: _Num, lengthscale: _Num | Sequence[float]) -> _Num:
    """``L_k = sigma_f^2 exp(-1/2) / min_i l_i``: Lipschitz constant of ``x -> k(x, x')`` (SE-ARD).

    ``||grad_x k|| = sigma_f^2 exp(-r^2/2) ||u / l^2||`` with ``r = ||u / l||``, ``u = x - x'``;
    ``||u / l^2|| <= r / l_min`` and ``max_r r exp(-r^2/2) = exp(-1/2)``.

    Args:
        signal_var: ``sigma_f^2``, ``[...]`` (tensor / array) or a float.
        lengthscale: ``[..., d]`` (the minimum is taken over the last axis) or a sequence of floats.

    Returns:
        ``[...]`` (or a float).
    """
    if isinstance(lengthscale, Tensor):
        lmin = lengthscale.min(-1).values
    elif isinstance(lengthscale, np.ndarray):
        lmin = lengthscale.min(-1)
    else:
        lmin = min(lengthscale) if isinstance(lengthscale, Sequence) else float(lengthscale)
    return signal_var * math.exp(-0.5) / lmin


def mean_lipschitz(alpha: Tensor | np.ndarray, L_k: _Num, dim: int = -1) -> _Num:
    """``L_mu = L_k ||alpha||_1``: Lipschitz constant of the posterior mean ``mu(x) = k(x)^T alpha``.

    ``|mu(x) - mu(x')| <= sum_i |alpha_i| |k(x, x_i) - k(x', x_i)| <= L_k ||alpha||_1 ||x - x'||``
    with ``alpha = (K + sigma_on^2 I)^{-1} (y - m(X))``. This is the proof of Lederer et al. (2019)
    Thm 3.1 with Hoelder's inequality, and never exceeds the theorem's printed
    ``L_k sqrt(N) ||alpha||_2`` (Cauchy-Schwarz), so eq. (12) keeps its guarantee.

    Args:
        alpha: weights with the ``N`` samples along ``dim``; L_k: from :func:`kernel_lipschitz`.
    """
    return abs(alpha).sum(dim) * L_k


def std_modulus(tau: _Num, L_k: _Num, n: int, inv_gram_norm: _Num, max_k: _Num) -> _Num:
    """``omega_sigma(tau) = sqrt(2 tau L_k (1 + N ||(K + sigma_on^2 I)^{-1}||_2 max k))``.

    Modulus of continuity of the posterior standard deviation (Lederer et al. 2019 Thm 3.1; paper 3
    eq. (12) writes it ``L_sigma tau``). ``inv_gram_norm`` is ``1 / lambda_min(K + sigma_on^2 I)``
    where that eigenvalue is computed (exact GP, ``N <= 2000``), else its upper bound
    ``1 / sigma_on^2`` (LoG-GP leaves, networked leaves, large ``N``); ``max k = sigma_f^2``.
    """
    return _sqrt(2.0 * tau * L_k * (1.0 + n * inv_gram_norm * max_k))


def beta(d: int, r_inf: float, tau: _Num, delta: float, n_leaves: int = 1, edges: Tensor | None = None) -> _Num:
    """``beta(delta, tau)`` of paper 3 eq. (11)::

        beta = 2 log( d^{d/2} |L| r_inf^d ) - 2 log( delta 2^d tau^d ) = 2 log( |L| M(tau) / delta )

    with the covering number ``M(tau) = (sqrt(d) r_inf / (2 tau))^d`` of the cube of edge ``r_inf``
    (``max ||x - x'||_inf`` over ``Omega``), floored at 1, and ``|L|`` the number of local GPs
    (1 for one GP). With ``edges [d]`` (the box's edge lengths) the covering number is instead the
    number of cubes of edge ``2 tau / sqrt(d)`` tiling the box, ``prod_i ceil(sqrt(d) edges_i / (2 tau))``.

    Args:
        tau: grid constant, a float or a tensor ``[...]`` (then the result is ``[...]``).
    """
    if not (0.0 < float(delta) < 1.0):
        raise ValueError(f"delta must lie in (0, 1), got {delta}")
    if not (r_inf > 0.0 and math.isfinite(r_inf)):
        raise ValueError(f"r_inf must be finite and > 0, got {r_inf}")
    if not bool((torch.as_tensor(tau) > 0).all()):
        raise ValueError(f"tau must be > 0, got {tau}")
    if edges is not None:
        t = torch.as_tensor(tau, dtype=torch.float64)
        log_cover = torch.log(torch.ceil(math.sqrt(d) * edges / (2.0 * t.unsqueeze(-1)))).sum(-1)
    elif isinstance(tau, Tensor):
        log_cover = d * torch.log(math.sqrt(d) * r_inf / (2.0 * tau)).clamp_min(0.0)
    else:
        log_cover = d * max(math.log(math.sqrt(d) * r_inf / (2.0 * tau)), 0.0)
    return 2.0 * (log_cover + math.log(max(n_leaves, 1))) - 2.0 * math.log(delta)


def derivative_kernel_bounds(signal_std: Tensor, lengthscale: Tensor) -> tuple[Tensor, Tensor]:
    """Bounds for the partial-derivative kernels ``k^{d_i}(x, x') = d^2 k / dx_i dx'_i`` (SE-ARD).

    ``k^{d_i}(x, x') = k(x, x') (1 / l_i^2 - u_i^2 / l_i^4)``, so
    ``max_x sqrt(k^{d_i}(x, x)) = sigma_f / l_i``. Its Lipschitz constant in ``x`` is bounded by
    ``sigma_f^2 / l_i^2 (h* / l_min + 2 exp(-1/2) / l_i)`` with
    ``h* = max_r (r + r^3) exp(-r^2/2)`` (at ``r^2 = 1 + sqrt(2)``).

    Args:
        signal_std: ``[...]``; lengthscale: ``[..., d]``.

    Returns:
        ``(sqrt_diag [..., d], lipschitz [..., d])``.
    """
    r2 = 1.0 + math.sqrt(2.0)
    h_star = (math.sqrt(r2) + r2 ** 1.5) * math.exp(-0.5 * r2)
    lmin = lengthscale.min(-1, keepdim=True).values
    sqrt_diag = signal_std.unsqueeze(-1) / lengthscale
    lip = (signal_std**2).unsqueeze(-1) / lengthscale**2 * (h_star / lmin + 2.0 * math.exp(-0.5) / lengthscale)
    return sqrt_diag, lip


def sample_lipschitz_bound(lengthscale: Tensor, signal_std: Tensor, diameter: float, delta_lipschitz: float) -> Tensor:
    """Lederer et al. 2019 Thm 3.2: ``L_f`` of a sample of ``GP(0, k)`` with probability ``>= 1 - delta_lipschitz``::

        L_f = || ( sqrt(2 log(2 d / delta_L)) s_i + 12 sqrt(6 d) max(s_i, sqrt(r L_i)) )_{i=1..d} ||_2

    with ``(s, L)`` from :func:`derivative_kernel_bounds`.

    Args:
        lengthscale: ``[..., d]``; signal_std: ``[...]`` (SE-ARD hyperparameters of the prior).
        diameter: ``r = max_{x, x' in Omega} ||x - x'||_2``.
        delta_lipschitz: failure probability in ``(0, 1)``.

    Returns:
        ``[...]`` Lipschitz constants.
    """
    if not (0.0 < float(delta_lipschitz) < 1.0):
        raise ValueError(f"delta_lipschitz must lie in (0, 1), got {delta_lipschitz}")
    s, lip = derivative_kernel_bounds(signal_std, lengthscale)
    d = lengthscale.shape[-1]
    a = math.sqrt(2.0 * math.log(2.0 * d / delta_lipschitz)) * s
    b = 12.0 * math.sqrt(6.0 * d) * torch.maximum(s, torch.sqrt(diameter * lip))
    return torch.linalg.vector_norm(a + b, dim=-1)


class UniformErrorBound(TransactionalLoad, nn.Module):
    """Uniform error bound ``eta(x) = sqrt(beta) sigma(x) + gamma`` for an :class:`ExactGP` (eqs. (9)-(12)).

    Args:
        gp: a GP with data and an :class:`SEARDKernel` (hyperparameters assumed to be those of
            the prior that generated ``f``).
        lower, upper: ``[d]`` box ``Omega`` (``lower < upper``), the set on which the bound holds.
        delta: total failure probability in ``(0, 1)``.
        tau: grid constant ``tau > 0`` (scalar or ``[p]``); ``None`` picks, per output, the value of
            ``r_inf * 10^-k`` (``k = 1..14``) minimising ``sqrt(beta) sigma_on + gamma``.
        lipschitz_f: known Lipschitz constant of ``f - m`` (scalar or ``[p]``); ``None`` uses
            :func:`sample_lipschitz_bound` with ``delta_lipschitz``.
        delta_lipschitz: share of ``delta`` spent on ``L_f`` (default ``delta / 2``; only when
            ``lipschitz_f`` is None).
        covering: ``"cube"`` - covering number of eq. (11), ``(sqrt(d) r_inf / (2 tau))^d`` for the
            cube enclosing the box; ``"box"`` - ``prod_i ceil(sqrt(d) (upper_i - lower_i) / (2 tau))``,
            the number of cubes of edge ``2 tau / sqrt(d)`` (each inside a ``tau``-ball) that tile
            the box: smaller for elongated boxes.
        union_over_outputs: if True, ``delta`` is split evenly over the ``p`` outputs (union bound),
            so that all outputs are bounded simultaneously with probability ``>= 1 - delta``;
            otherwise each output separately holds with ``>= 1 - delta``.

    Attributes (all ``[p]``, refreshed automatically when the GP's data or hyperparameters change):
        ``beta``, ``gamma``, ``tau``, ``L_k``, ``L_mu``, ``omega_sigma``, ``L_f``, ``delta_beta``.

    Calling the module: ``eta = bound(Xs [M, d]) -> [M, p]``; :meth:`predict` returns
    ``(mean, var, eta)``.
    """

    def __init__(self, gp: ExactGP, lower: Tensor | Sequence[float], upper: Tensor | Sequence[float],
                 delta: float = 0.01, tau: float | Tensor | None = None, lipschitz_f: float | Tensor | None = None,
                 delta_lipschitz: float | None = None, union_over_outputs: bool = False,
                 covering: str = "cube") -> None:
        super().__init__()
        if not isinstance(gp, ExactGP):
            raise ValueError(f"gp must be an ExactGP, got {type(gp).__name__}")
        if not isinstance(gp.kernel, SEARDKernel):
            raise ValueError(f"UniformErrorBound needs an SEARDKernel (its Lipschitz constants), got {type(gp.kernel).__name__}")
        d = gp.input_dim
        lo = torch.as_tensor(lower, dtype=torch.float64).detach().cpu()
        hi = torch.as_tensor(upper, dtype=torch.float64).detach().cpu()
        if lo.shape != (d,) or hi.shape != (d,):
            raise ValueError(f"lower and upper must have shape [{d}], got {tuple(lo.shape)} and {tuple(hi.shape)}")
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()) or not bool((hi > lo).all()):
            raise ValueError("lower and upper must be finite with lower < upper in every dimension")
        if not (0.0 < float(delta) < 1.0):
            raise ValueError(f"delta must lie in (0, 1), got {delta}")
        if covering not in ("cube", "box"):
            raise ValueError(f"covering must be 'cube' or 'box', got {covering!r}")
        self.covering = covering
        self.delta_total = float(delta)
        if union_over_outputs:
            delta = float(delta) / gp.output_dim
            if delta_lipschitz is not None:
                delta_lipschitz = float(delta_lipschitz) / gp.output_dim
        if lipschitz_f is None:
            dl = float(delta) / 2.0 if delta_lipschitz is None else float(delta_lipschitz)
            if not (0.0 < dl < float(delta)):
                raise ValueError(f"delta_lipschitz must lie in (0, delta={delta}), got {dl}")
        else:
            lf = torch.as_tensor(lipschitz_f, dtype=torch.float64)
            if not torch.isfinite(lf).all() or bool((lf < 0).any()):
                raise ValueError(f"lipschitz_f must be finite and >= 0, got {lipschitz_f}")
            dl = 0.0
        if tau is not None:
            t = torch.as_tensor(tau, dtype=torch.float64)
            if not torch.isfinite(t).all() or not bool((t > 0).all()):
                raise ValueError(f"tau must be finite and > 0, got {tau}")
        self.gp = gp
        self.delta = float(delta)
        self.delta_lipschitz = dl
        self._tau_arg = tau
        self._lf_arg = lipschitz_f
        self.register_buffer("lower", lo.to(gp.dtype))
        self.register_buffer("upper", hi.to(gp.dtype))
        self._for_cache: object | None = None
        self._consts: dict[str, Tensor] = {}
        self._compute()

    def _validate_loaded(self) -> None:
        d = self.gp.input_dim
        if self.lower.shape != (d,) or self.upper.shape != (d,) or not bool((self.upper > self.lower).all()):
            raise ValueError(f"UniformErrorBound: loaded lower/upper must have shape [{d}] with lower < upper")
        self._for_cache = None
        self._compute()

    # ------------------------------------------------------------------ constants
    def _beta(self, tau: Tensor, delta_beta: float) -> Tensor:
        edges = (self.upper - self.lower).to(dtype=torch.float64, device="cpu")
        tau = tau.to(dtype=torch.float64, device="cpu")
        return beta(self.gp.input_dim, float(edges.max()), tau, delta_beta, edges=edges if self.covering == "box" else None)

    def _compute(self) -> None:
        gp = self.gp
        cache = gp._ensure_cache()
        p, n = gp.output_dim, gp.num_data
        cpu = dict(dtype=torch.float64, device="cpu")  # the [p] constants live on the CPU in float64
        with torch.no_grad():
            kern: SEARDKernel = gp.kernel  # type: ignore[assignment]
            L_k = kern.lipschitz_constant().to(**cpu).expand(p)
            max_k = kern.max_variance().to(**cpu).expand(p)
            alpha = cache["alpha"].to(**cpu)  # [p, N]
            L_mu = mean_lipschitz(alpha, L_k)
            # lambda_min(K + sigma_on^2 I) >= sigma_on^2 since K is PSD; the eigenvalue itself is
            # tighter and affordable for moderate N.
            noise_var = (2.0 * gp.raw_log_noise_std.detach()).exp().to(**cpu)
            if n <= 2000:
                Lc = cache["L"].to(**cpu)
                lam_min = torch.maximum(torch.linalg.eigvalsh(Lc @ Lc.transpose(-1, -2))[..., 0], noise_var)
            else:
                lam_min = noise_var
            inv_norm = 1.0 / lam_min
            diameter = float(torch.linalg.vector_norm((self.upper - self.lower).to(**cpu)))
            if self._lf_arg is None:
                L_f = sample_lipschitz_bound(kern.lengthscale, kern.signal_std, diameter, self.delta_lipschitz).to(**cpu).expand(p)
            else:
                L_f = torch.as_tensor(self._lf_arg, dtype=torch.float64).expand(p)
            delta_beta = self.delta - self.delta_lipschitz

            def gamma_of(tau: Tensor) -> tuple[Tensor, Tensor, Tensor]:
                b = self._beta(tau, delta_beta)
                omega = std_modulus(tau, L_k, n, inv_norm, max_k)
                return b, (L_mu + L_f) * tau + b.sqrt() * omega, omega

            if self._tau_arg is None:
                r_inf = float((self.upper - self.lower).max())
                cands = r_inf * torch.logspace(-1, -14, 14, dtype=torch.float64)  # [C]
                betas, gammas, _ = gamma_of(cands[:, None].expand(-1, p))
                score = betas.sqrt() * noise_var.sqrt() + gammas  # [C, p]
                tau = cands[score.argmin(0)]
            else:
                tau = torch.as_tensor(self._tau_arg, dtype=torch.float64).expand(p).clone()
            b, gamma, omega = gamma_of(tau)
        self._consts = {
            "beta": b, "gamma": gamma, "tau": tau, "L_k": L_k, "L_mu": L_mu, "omega_sigma": omega,
            "L_f": L_f, "delta_beta": torch.full((p,), delta_beta, dtype=torch.float64),
            "inv_gram_norm": inv_norm,
        }
        self._for_cache = cache

    def constants(self) -> dict[str, Tensor]:
        """All constants of eqs. (11)-(12), each ``[p]`` float64 (recomputed if the GP changed)."""
        if self.gp._ensure_cache() is not self._for_cache:
            self._compute()
        return dict(self._consts)

    def __getattr__(self, name: str):  # beta, gamma, tau, L_k, ... as attributes
        if name in ("beta", "gamma", "tau", "L_k", "L_mu", "omega_sigma", "L_f", "delta_beta"):
            return self.constants()[name]
        return super().__getattr__(name)

    # ------------------------------------------------------------------ evaluation
    def _check_inside(self, Xs: Tensor) -> Tensor:
        if not isinstance(Xs, Tensor) or Xs.dim() != 2 or Xs.shape[1] != self.gp.input_dim:
            raise ValueError(f"Xs must have shape [M, {self.gp.input_dim}], got {tuple(getattr(Xs, 'shape', ()))}")
        if not torch.isfinite(Xs).all():
            raise ValueError("Xs contains NaN or inf values")
        X = Xs.to(self.gp.dtype)
        tol = 1e-12 * float((self.upper - self.lower).abs().max())
        if bool(((X < self.lower - tol) | (X > self.upper + tol)).any()):
            raise ValueError("Xs lies outside the box [lower, upper] on which the bound was derived")
        return X

    def predict(self, Xs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Posterior ``mean [M, p]``, latent ``var [M, p]`` and bound ``eta [M, p]`` (eq. (10))."""
        X = self._check_inside(Xs)
        c = self.constants()
        mean, var = self.gp.predict(X)
        eta = c["beta"].sqrt().to(var) * var.sqrt() + c["gamma"].to(var)
        return mean, var, eta

    def forward(self, Xs: Tensor) -> Tensor:
        """``eta(x) = sqrt(beta) sigma(x) + gamma`` for ``Xs [M, d]`` inside the box; returns ``[M, p]``."""
        return self.predict(Xs)[2]
