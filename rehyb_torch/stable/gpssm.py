"""Noise-free Gaussian process state-space model (paper 2, Sec. III-A, eqs. (6)-(11), Lemma 1).

The nominal model predicts the next state of a discrete-time system ``x_{k+1} = mu(x_k)`` with one
independent zero-mean GP per state dimension (eq. (7)), SE-ARD kernels (eq. (6)) and the posterior
mean of eq. (9). The training set is augmented with the pair ``(0, 0)`` (Lemma 1) so that the origin
is an equilibrium of the nominal model and every training pair is reproduced (up to the diagonal
regulariser, 1e-14 in the paper).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from rehyb_torch.gp._state import TransactionalLoad
from rehyb_torch.gp.constraints import Interval, register_constraint
from rehyb_torch.gp.kernels import se_ard_kernel
from rehyb_torch.gp.numerics import check_matrix, psd_cholesky
from rehyb_torch.gp.optim import minimise
from rehyb_torch.threads import scoped

__all__ = ["GPSSM"]

#: jitter escalations of :func:`~rehyb_torch.gp.numerics.psd_cholesky` after the 1e-14 regulariser
MAX_JITTER_TRIES = 12


class SEARDHyperparameters:
    """The SE-ARD hyperparameters (eq. (6)) of :class:`GPSSM` and of
    :class:`~rehyb_torch.stable.lyapunov.NonparametricLyapunov`: sigmoid-bounded length-scales
    ``raw_lengthscale`` and ``log_signal_std``."""

    def _init_se_ard(self, ls_shape: tuple[int, ...], sf_shape: tuple[int, ...], lengthscale: float,
                     signal_std: float, bounds: tuple[float, float], dtype: torch.dtype) -> float:
        """Register both parameters at ``lengthscale`` / ``signal_std``; returns the raw length-scale."""
        bounded = Interval(*bounds)
        raw = bounded.inverse_transform(float(lengthscale))
        self.raw_lengthscale = nn.Parameter(torch.full(ls_shape, raw, dtype=dtype))
        register_constraint(self, "raw_lengthscale", bounded)  # type: ignore[arg-type]
        self.log_signal_std = nn.Parameter(torch.full(sf_shape, math.log(signal_std), dtype=dtype))
        return raw

    @property
    def lengthscale(self) -> Tensor:
        """SE-ARD length-scales inside ``lengthscale_bounds``: ``[d_out, d]`` (GPSSM, one row per output
        GP) or ``[d]`` (V_NP)."""
        return self.raw_lengthscale_constraint.transform(self.raw_lengthscale)  # type: ignore[attr-defined]

    @property
    def signal_var(self) -> Tensor:
        """Signal variances ``sigma_f^2``: ``[d_out]`` (GPSSM) or scalar (V_NP)."""
        return (2.0 * self.log_signal_std).exp()


class GPSSM(SEARDHyperparameters, TransactionalLoad, nn.Module):
    """Noise-free GP state-space model ``x_{k+1} = mu(x_k)`` (eqs. (7)-(11)).

    One GP per output dimension ``i`` with its own SE-ARD hyperparameters ``psi_i = [l, sigma_f]``,
    fitted by maximising the log marginal likelihood eq. (10), then conditioned on the training
    pairs plus ``(0, 0)`` (Lemma 1) with a diagonal regulariser (paper: 1e-14). The mean (eq. (9))
    ``mu_i(x) = k_i(x)^T K_i^{-1} y_i`` is what the nominal model (eq. (11)) uses.

    Args:
        state_dim: ``d``.
        regulariser: diagonal added to ``K_i`` for the final model (paper 1e-14); escalated by
            :func:`~rehyb_torch.gp.numerics.psd_cholesky` only if the factorisation fails (the used
            value is in ``jitter``).
        fit_noise_var: noise variance (relative to ``sigma_f^2``) used while maximising eq. (10);
            the noise-free likelihood is numerically singular for smooth data, so hyperparameter
            fitting uses this floor and the final model the regulariser.
        lengthscale: initial length-scale of the eq. (10) fit (default: the middle of the bounds).
        lengthscale_bounds: ``(lo, hi)`` of the sigmoid-bounded length-scales (data units).
        max_reproduction_error: if set, the Lemma 1 cap: after the eq. (10) fit, the length-scales
            of every output GP whose noise-free model misses a training pair by more than this
            (absolute, data units) or whose ``K_i + 1e-14 I`` needs jitter escalation are shrunk by
            ``shrink`` until it reproduces them (the longest fitted length-scale with exact
            reproduction in floating point); ``None`` keeps the eq. (10) optimum as it is.
        max_rollout_error: with the cap, also shrink (all outputs) until the nominal model rolled
            out from every training state along its chain (successors found by exact row match
            ``x_k1[m] == x_k[n]``) stays within this distance (data units) of the chain to its end;
            Lemma 1 holds pair by pair, but a rounding error of 1e-9 can grow by orders of
            magnitude per step where the interpolant is steep.
        shrink: factor of one cap step (0 < shrink < 1).
        dtype: floating dtype (float64 is needed for the 1e-14 regulariser).
    """

    def __init__(self, state_dim: int = 2, regulariser: float = 1e-14, fit_noise_var: float = 1e-4,
                 lengthscale: float | None = None, signal_std: float = 1.0, prior_mean: str = "identity",
                 lengthscale_bounds: tuple[float, float] = (0.25, 1.25), max_reproduction_error: float | None = None,
                 max_rollout_error: float | None = None, shrink: float = 0.8,
                 dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        if max_rollout_error is not None and not (max_rollout_error > 0 and math.isfinite(max_rollout_error)):
            raise ValueError(f"max_rollout_error must be None or a finite positive float, got {max_rollout_error!r}")
        self.max_rollout_error = None if max_rollout_error is None else float(max_rollout_error)
        if max_reproduction_error is not None and not (max_reproduction_error > 0 and math.isfinite(max_reproduction_error)):
            raise ValueError(f"max_reproduction_error must be None or a finite positive float, got {max_reproduction_error!r}")
        if not (0 < shrink < 1):
            raise ValueError(f"shrink must lie in (0, 1), got {shrink!r}")
        self.max_reproduction_error = None if max_reproduction_error is None else float(max_reproduction_error)
        self.shrink = float(shrink)
        if prior_mean not in ("zero", "identity"):
            raise ValueError(f"prior_mean must be 'zero' or 'identity', got {prior_mean!r}")
        self.prior_mean = prior_mean
        if not isinstance(state_dim, int) or state_dim < 1:
            raise ValueError(f"state_dim must be a positive int, got {state_dim!r}")
        if not (regulariser > 0 and math.isfinite(regulariser)):
            raise ValueError(f"regulariser must be a finite positive float, got {regulariser!r}")
        if not (fit_noise_var > 0 and math.isfinite(fit_noise_var)):
            raise ValueError(f"fit_noise_var must be a finite positive float, got {fit_noise_var!r}")
        lo, hi = (float(b) for b in lengthscale_bounds)
        if not (0 < lo < hi and math.isfinite(hi)):
            raise ValueError(f"lengthscale_bounds must be (lo, hi) with 0 < lo < hi, got {lengthscale_bounds!r}")
        if lengthscale is None:
            lengthscale = 0.5 * (lo + hi)
        if not (lo < lengthscale < hi and signal_std > 0):
            raise ValueError(f"lengthscale must lie in lengthscale_bounds {lengthscale_bounds} and signal_std > 0")
        self.lengthscale_bounds = (lo, hi)
        self.state_dim = state_dim
        self.regulariser = float(regulariser)
        self.fit_noise_var = float(fit_noise_var)
        d = state_dim
        self._raw_init = self._init_se_ard((d, d), (d,), lengthscale, signal_std, (lo, hi), dtype)  # eq. (10) start
        self.cap_steps = 0  # Lemma 1 cap steps taken by the last fit (per fit, all outputs)
        # noise used only while fitting eq. (10) (absorbs near-duplicate conflicts); the final
        # model is noise-free apart from the regulariser
        self.log_fit_noise_std = nn.Parameter(torch.full((d,), 0.5 * math.log(fit_noise_var), dtype=dtype))
        self.register_buffer("X", torch.zeros(0, d, dtype=dtype))
        self.register_buffer("Y", torch.zeros(0, d, dtype=dtype))
        self.register_buffer("alpha", torch.zeros(d, 0, dtype=dtype))
        self.register_buffer("jitter", torch.zeros(d, dtype=dtype))

    @property
    def num_data(self) -> int:
        """Number of conditioning points (training pairs plus the origin pair)."""
        return int(self.X.shape[0])

    def _mean(self, x: Tensor) -> Tensor:
        """Prior mean ``m(x)``: zero (paper) or the identity ``m(x) = x`` (GP on increments)."""
        return x if self.prior_mean == "identity" else torch.zeros_like(x)

    def _kernel(self, x1: Tensor, x2: Tensor) -> Tensor:
        """``[d_out, n, m]`` kernel matrices of all output GPs."""
        return se_ard_kernel(x1.unsqueeze(0), x2.unsqueeze(0), self.lengthscale, self.signal_var, exact_diagonal=True)

    def log_marginal_likelihood(self, X: Tensor, Y: Tensor, noise_var: float | None = None) -> Tensor:
        """Eq. (10) for each output GP: ``-1/2 y^T K^-1 y - 1/2 log|K| - N/2 log 2 pi``.

        Args:
            X: ``[N, d]`` inputs. Y: ``[N, d]`` targets (column ``i`` is ``y_i`` of eq. (8)).
            noise_var: diagonal variance relative to ``sigma_f^2`` (default ``fit_noise_var``).

        Returns:
            ``[d]`` log likelihoods.
        """
        K = self._kernel(X, X)
        n = X.shape[0]
        if noise_var is None:
            nv = (2.0 * self.log_fit_noise_std).exp().clamp_min(self.fit_noise_var)[:, None, None]
        else:
            nv = torch.as_tensor(float(noise_var), dtype=K.dtype, device=K.device)
        K = K + nv * torch.eye(n, dtype=K.dtype, device=K.device)
        L = torch.linalg.cholesky(K)
        y = Y.T.unsqueeze(-1)  # [d, N, 1]
        a = torch.cholesky_solve(y, L)
        quad = (y * a).sum((-1, -2))
        logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        return -0.5 * quad - 0.5 * logdet - 0.5 * n * math.log(2 * math.pi)

    # -- training --------------------------------------------------------------------------
    @scoped()
    def fit(self, x_k: Tensor, x_k1: Tensor, optimise: bool = True, max_iter: int = 10,
            add_origin: bool = True) -> "GPSSM":
        """Condition on the pairs ``(x_k[m], x_k1[m])`` (plus ``(0, 0)``), optionally after fitting
        the hyperparameters by maximising eq. (10) with L-BFGS.

        Args:
            x_k: ``[M, d]`` states. x_k1: ``[M, d]`` successor states.

        Raises:
            ValueError: bad shapes / non-finite data; the model is left unchanged.
        """
        d = self.state_dim
        check_matrix(x_k, "x_k", d, min_rows=1)
        check_matrix(x_k1, "x_k1", d, min_rows=1)
        if x_k.shape != x_k1.shape:
            raise ValueError(f"x_k and x_k1 must have the same shape [M, {d}], got {tuple(x_k.shape)} and {tuple(x_k1.shape)}")
        dtype, dev = self.log_signal_std.dtype, self.log_signal_std.device
        X = x_k.to(dtype=dtype, device=dev)
        Y = x_k1.to(dtype=dtype, device=dev)
        if add_origin:
            z = torch.zeros(1, d, dtype=dtype, device=dev)
            X = torch.cat([X, z])
            Y = torch.cat([Y, z])
        old = {k: v.detach().clone() for k, v in self.state_dict().items()}
        try:
            if optimise:
                self._optimise(X, Y - self._mean(X), max_iter)
            self._condition(X, Y)
            if self.max_reproduction_error is not None:
                self._cap_lengthscales(X, Y)
        except Exception:
            self.load_state_dict(old)
            raise
        return self

    @torch.no_grad()
    def reproduction_errors(self, X: Tensor, Y: Tensor) -> Tensor:
        """``[d_out]`` max absolute error ``max_m |mu_i(x_m) - y_{m,i}|`` of each output GP."""
        return (self(X) - Y).abs().amax(0)

    @torch.no_grad()
    @scoped(0)  # a chain of single-state steps: one thread
    def rollout_error(self, X: Tensor, Y: Tensor) -> float:
        """Largest distance between the nominal rollout from any training state ``X[m]`` and its
        chain ``X[m] -> Y[m] -> Y[next(m)] -> ...`` (``next(m) = n`` where ``X[n] == Y[m]``), over
        every step to the end of the chain. ``X, Y``: ``[N, d]`` pairs."""
        index = {tuple(r): i for i, r in enumerate(X.tolist())}
        nxt = torch.tensor([index.get(tuple(r), -1) for r in Y.tolist()], dtype=torch.long, device=X.device)
        nxt[nxt == torch.arange(X.shape[0], device=X.device)] = -1  # a fixed point (the origin pair) ends a chain
        cur = torch.arange(X.shape[0], device=X.device)  # pair whose input the rollout should be at
        x = X.clone()
        worst = 0.0
        for _ in range(X.shape[0]):
            alive = cur >= 0
            if not bool(alive.any()):
                break
            x = x[alive]
            cur = cur[alive]
            x = self(x)
            worst = max(worst, float((x - Y[cur]).norm(dim=-1).max()))
            cur = nxt[cur]
            if not bool(torch.isfinite(x).all()):
                return float("inf")
        return worst

    @torch.no_grad()
    def _cap_lengthscales(self, X: Tensor, Y: Tensor, max_steps: int = 60) -> None:
        """Lemma 1 cap: shrink the length-scales of the output GPs that do not reproduce the data."""
        lo = self.lengthscale_bounds[0]
        tol = self.max_reproduction_error
        self.cap_steps = 0
        for _ in range(max_steps):
            bad = (self.reproduction_errors(X, Y) > tol) | (self.jitter > self.regulariser * (1 + 1e-9))
            if not bool(bad.any()) and self.max_rollout_error is not None:
                if self.rollout_error(X, Y) > self.max_rollout_error:
                    bad = torch.ones_like(bad)
            if not bool(bad.any()):
                return
            ls = self.lengthscale * torch.where(bad, self.shrink, 1.0)[:, None]
            if bool((ls <= lo).any()):
                break
            self.raw_lengthscale.copy_(self.raw_lengthscale_constraint.inverse_transform(ls))
            self._condition(X, Y)
            self.cap_steps += 1
        errs = self.reproduction_errors(X, Y)
        if bool((errs > tol).any()):
            raise ValueError(
                f"no length-scale above lengthscale_bounds[0] = {lo} reproduces the training pairs within "
                f"max_reproduction_error = {tol} (errors {errs.tolist()}); the data contain (near-)repeated inputs"
            )

    def _optimise(self, X: Tensor, Y: Tensor, max_iter: int) -> None:
        # initialisation: the constructor's lengthscale (default mid-bounds), sigma_f ~ target RMS,
        # fit noise 5% of it
        with torch.no_grad():
            self.raw_lengthscale.fill_(self._raw_init)
            ystd = Y.pow(2).mean(0).sqrt().clamp_min(1e-3)
            self.log_signal_std.copy_(torch.log(ystd))
            self.log_fit_noise_std.copy_(torch.log(0.05 * ystd))
        params = [self.raw_lengthscale, self.log_signal_std, self.log_fit_noise_std]
        scale = float(X.shape[0])
        minimise(params, lambda: -self.log_marginal_likelihood(X, Y).sum() / scale, "lbfgs", max_iter,
                 failures=(torch.linalg.LinAlgError,), restore_nonfinite=True)

    @torch.no_grad()
    def _condition(self, X: Tensor, Y: Tensor) -> None:
        K = self._kernel(X, X)
        L, jitter = psd_cholesky(K, regulariser=self.regulariser, max_tries=MAX_JITTER_TRIES, name="GP-SSM kernel matrix")
        alpha = torch.cholesky_solve((Y - self._mean(X)).T.unsqueeze(-1), L).squeeze(-1)  # [d, N]
        if not bool(torch.isfinite(alpha).all()):
            raise ValueError("conditioning produced non-finite weights; data may contain repeated inputs")
        self.X, self.Y, self.alpha, self.jitter = X.clone(), Y.clone(), alpha, jitter

    # -- prediction ------------------------------------------------------------------------
    @scoped()
    def forward(self, x: Tensor) -> Tensor:
        """Posterior mean eq. (9), the nominal model eq. (11).

        Args:
            x: ``[..., d]`` states.

        Returns:
            ``[..., d]`` predicted next states ``mu(x)``.
        """
        if self.num_data == 0:
            raise RuntimeError("GPSSM.fit must be called before prediction")
        if x.shape[-1] != self.state_dim:
            raise ValueError(f"x must have shape [..., {self.state_dim}], got {tuple(x.shape)}")
        batch = x.shape[:-1]
        xf = x.reshape(-1, self.state_dim).to(self.X.dtype)
        k = self._kernel(xf, self.X)  # [d, n, N]
        mean = self._mean(xf) + torch.einsum("inN,iN->ni", k, self.alpha)
        return mean.reshape(*batch, self.state_dim)

    # conditioning data [N, d] and weights [d, N] follow the data; loads are transactional and
    # validated (TransactionalLoad), checkpoints carry a CRC-32
    _resizable_buffers = {"X": (0,), "Y": (0,), "alpha": (1,)}
    _state_checksum = True

    def _validate_loaded(self) -> None:
        N = self.num_data
        if self.Y.shape[0] != N or self.alpha.shape[1] != N:
            raise ValueError(
                f"loaded X {list(self.X.shape)}, Y {list(self.Y.shape)} and alpha {list(self.alpha.shape)} "
                f"must hold the same number of points"
            )
