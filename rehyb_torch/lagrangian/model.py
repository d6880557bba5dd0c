"""Lagrangian-Gaussian Process (L-GP), Evangelisti & Hirche, "Physically Consistent Learning of Conservative Lagrangian Systems with Gaussian Processes" (CDC 2022).

The model places GP priors on the kinetic energy ``T = 1/2 qd^T M(q) qd`` (eq. (13), k = 1), the
gravitational potential ``G`` (eq. (29)) and optionally the elastic potential ``U`` (eq. (13), k = 0),
maps them to torques with the Lagrangian operator of eq. (17) (``torch.func``, see
:mod:`rehyb_torch.lagrangian.operators`) and conditions jointly on the torque data and the
equilibrium ``gamma_0 = [V(0), grad V(0)] = 0`` (eq. (19)). Observation ordering:
``obs = [gamma_0 (1 + N, if gravity), tau_1, ..., tau_D]`` (``y = vec(Y^T)``).

:class:`LagrangianGP` is assembled by concern: this module holds the constructor, hyperparameters,
:meth:`~LagrangianGP.fit` and the state dict; :mod:`~rehyb_torch.lagrangian.kernels` the prior kernel
blocks, :mod:`~rehyb_torch.lagrangian.fast` the analytic path, :mod:`~rehyb_torch.lagrangian.noise`
the noise model (eqs. (22)-(23)), :mod:`~rehyb_torch.lagrangian.posterior` the data, Cholesky factor,
LML and posterior queries (both evaluation paths), :mod:`~rehyb_torch.lagrangian.certify` Theorem 1.
"""

from __future__ import annotations

import math
from typing import Any, Literal, Sequence

import torch
from torch import Tensor, nn

from rehyb_torch.gp._state import TransactionalLoad
from rehyb_torch.gp.optim import minimise
from rehyb_torch.lagrangian.certify import CertifyMixin
from rehyb_torch.lagrangian.fast import FastPath
from rehyb_torch.lagrangian.kernels import KernelHypers
from rehyb_torch.lagrangian.posterior import Method as Method  # re-exported: the query-path literal
from rehyb_torch.lagrangian.priors import LagrangianPrior, ZeroPrior
from rehyb_torch.threads import scoped

__all__ = ["LagrangianGP", "HYPER_NAMES"]

HYPER_NAMES = ("chol_T", "ls_T", "sigma_G", "ls_G", "chol_U", "ls_U")


def _vec(x: float | Sequence[float] | Tensor, n: int, name: str, dtype: torch.dtype) -> Tensor:
    t = torch.as_tensor(x, dtype=dtype).flatten()
    if t.numel() == 1:
        t = t.repeat(n)
    if t.numel() != n or not torch.isfinite(t).all() or (t <= 0).any():
        raise ValueError(f"{name} must be a positive finite scalar or a length-{n} vector, got {x!r}")
    return t


def _chol_init(x: float | Tensor | None, n: int, name: str, dtype: torch.dtype) -> Tensor:
    """Raw (log) parameter of the upper-triangular hypercovariance ``Sigma_f = [sigma_nm^2]`` (eq. (31)).

    All upper entries are positive (they are variances): this keeps ``S = Sigma_f^T Sigma_f``
    element-wise non-negative, which the kinetic kernel (13) needs to be positive semidefinite
    (``sum_nm S_nm B_nm^2 >= 0`` for every symmetric B). A scalar ``c`` gives ``c`` on the diagonal
    and ``0.1 c`` above it.
    """
    if x is None:
        x = 1.0
    t = torch.as_tensor(x, dtype=dtype)
    if t.ndim == 0:
        t = t * (torch.eye(n, dtype=dtype) + 0.1 * torch.triu(torch.ones(n, n, dtype=dtype), 1))
    iu = torch.triu_indices(n, n)
    if t.shape != (n, n) or not torch.isfinite(t).all() or (t[iu[0], iu[1]] <= 0).any():
        raise ValueError(f"{name} must be a positive scalar or an [{n}, {n}] upper-triangular matrix with positive upper entries")
    return torch.triu(torch.log(t.clamp_min(1e-300)))


class LagrangianGP(CertifyMixin, TransactionalLoad, nn.Module):
    """Physically consistent L-GP of paper 4 (eqs. (9)-(23), (26), (40), (42)-(44)).

    Args:
        dof: number of generalised coordinates N.
        prior: nominal model (Assumption 4); default :class:`ZeroPrior`.
        chol_T: initial upper-triangular hypercovariance ``Sigma_f`` of the kinetic Cholesky kernel
            (eq. (31)); scalar means ``chol_T * I``.
        kinetic_lengthscale: ``Sigma_d^{1/2}`` diagonal of the kinetic metric (eq. (31)), ``[N]``.
        gravity: model the gravitational potential G (and condition on gamma_0 = 0, eq. (19)).
        gravity_std, gravity_lengthscale: ``sigma_G`` and ``Sigma_dG^{1/2}`` of eq. (29).
        elastic: model an elastic potential U with the quadratic kernel of eq. (13), k = 0.
        chol_U, elastic_lengthscale: its hyperparameters.
        torque_noise_std: ``sigma_eps`` per joint (eq. (3b)).
        accel_noise_std, vel_noise_std: ``sigma_alpha``, ``sigma_omega`` per joint (eq. (3a)), only
            used when ``noise_compensation`` is set.
        noise_compensation: ``None``, ``"exact"`` or ``"paper"``: heteroscedastic input-noise
            model of eqs. (22)-(23) (see :meth:`input_noise_covariance`).
        learn: hyperparameters fitted by :meth:`fit` by default (subset of :data:`HYPER_NAMES`).
        jitter: relative diagonal jitter of the Gram matrix Cholesky.
    """

    def __init__(self, dof: int, prior: LagrangianPrior | None = None, *, chol_T: float | Tensor | None = 1.0,
                 kinetic_lengthscale: float | Sequence[float] | Tensor = 1.0, gravity: bool = True,
                 gravity_std: float = 1.0, gravity_lengthscale: float | Sequence[float] | Tensor = 1.0,
                 elastic: bool = False, chol_U: float | Tensor | None = 1.0,
                 elastic_lengthscale: float | Sequence[float] | Tensor = 1.0,
                 torque_noise_std: float | Sequence[float] | Tensor = 0.1,
                 accel_noise_std: float | Sequence[float] | Tensor | None = None,
                 vel_noise_std: float | Sequence[float] | Tensor | None = None,
                 noise_compensation: Literal["exact", "paper"] | None = None,
                 learn: Sequence[str] = ("chol_T", "sigma_G"), jitter: float = 1e-10,
                 dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> None:
        super().__init__()
        if not isinstance(dof, int) or dof < 1:
            raise ValueError(f"dof must be a positive int, got {dof!r}")
        if noise_compensation not in (None, "exact", "paper"):
            raise ValueError(f"noise_compensation must be None, 'exact' or 'paper', got {noise_compensation!r}")
        bad = [h for h in learn if h not in HYPER_NAMES]
        if bad:
            raise ValueError(f"learn entries must be in {HYPER_NAMES}, got {bad}")
        n = dof
        self.dof = n
        self.gravity_on = bool(gravity)
        self.elastic_on = bool(elastic)
        self.noise_compensation = noise_compensation
        self.learn = tuple(learn)
        self.jitter = float(jitter)
        self.prior = prior if prior is not None else ZeroPrior(n)
        if self.prior.dof != n:
            raise ValueError(f"prior.dof must equal dof={n}, got {self.prior.dof}")
        f = dict(dtype=dtype)
        self.raw_chol_T = nn.Parameter(_chol_init(chol_T, n, "chol_T", dtype))
        self.log_ls_T = nn.Parameter(torch.log(_vec(kinetic_lengthscale, n, "kinetic_lengthscale", dtype)))
        gs = torch.as_tensor(gravity_std, **f)
        if gs.numel() != 1 or not torch.isfinite(gs) or gs <= 0:
            raise ValueError(f"gravity_std must be a positive finite scalar, got {gravity_std!r}")
        self.log_sigma_G = nn.Parameter(torch.log(gs.reshape(())))
        self.log_ls_G = nn.Parameter(torch.log(_vec(gravity_lengthscale, n, "gravity_lengthscale", dtype)))
        self.raw_chol_U = nn.Parameter(_chol_init(chol_U, n, "chol_U", dtype))
        self.log_ls_U = nn.Parameter(torch.log(_vec(elastic_lengthscale, n, "elastic_lengthscale", dtype)))
        self.register_buffer("torque_noise_std", _vec(torque_noise_std, n, "torque_noise_std", dtype))
        zero = torch.zeros(n, **f)
        self.register_buffer(
            "accel_noise_std", zero.clone() if accel_noise_std is None else _vec(accel_noise_std, n, "accel_noise_std", dtype)
        )
        self.register_buffer(
            "vel_noise_std", zero.clone() if vel_noise_std is None else _vec(vel_noise_std, n, "vel_noise_std", dtype)
        )
        # data and posterior weights (empty until set_data)
        for name in ("Q", "Qd", "Qdd", "Y"):
            self.register_buffer(name, torch.zeros(0, n, **f))
        self.register_buffer("chol", torch.zeros(0, 0, **f))
        self.register_buffer("alpha", torch.zeros(0, **f))
        self._fast: FastPath | None = None
        self._basis_cache: tuple[tuple, Tensor] | None = None
        self._vel_cache: tuple[tuple, Tensor] | None = None
        self._fit_lengths = False
        if device is not None:
            self.to(device)

    # ------------------------------------------------------------------ presets
    @classmethod
    def paper_preset(cls, prior: LagrangianPrior, **kwargs: Any) -> "LagrangianGP":
        """Sec. VI-A split: ``Lambda_1^{-1} = sigma_dT^2 I`` with ``sigma_dT = 10^2`` and
        ``Sigma_dG^{1/2} = diag(1.6, 2.7)`` fixed; ``sigma_G^2`` and the upper-triangular
        ``Sigma_f`` learned by the log marginal likelihood. Torque noise 0.1 Nm, acceleration noise
        pi/180 rad/s^2 (used if ``noise_compensation`` is given)."""
        if prior.dof != 2:
            raise ValueError(f"paper_preset is the two-link setup (dof 2), got prior.dof={prior.dof}")
        opts: dict[str, Any] = dict(chol_T=1.0, kinetic_lengthscale=100.0, gravity=True, gravity_std=5.0,
                                    gravity_lengthscale=[1.6, 2.7], torque_noise_std=0.1,
                                    accel_noise_std=math.pi / 180.0, vel_noise_std=None, noise_compensation="paper",
                                    learn=("chol_T", "sigma_G"))
        opts.update(kwargs)
        return cls(2, prior, **opts)

    # ------------------------------------------------------------------ hyperparameters
    @property
    def chol_T(self) -> Tensor:
        """Upper-triangular ``Sigma_f`` of eq. (31), ``[N, N]``."""
        return torch.triu(torch.exp(self.raw_chol_T))

    @property
    def S_T(self) -> Tensor:
        """``Sigma_f^2 = Sigma_f^T Sigma_f`` (proof of Theorem 1), ``[N, N]``; Theta_1(q, q) = S_T."""
        U = self.chol_T
        return U.transpose(-1, -2) @ U

    @property
    def lam_T(self) -> Tensor:
        """Diagonal of the kinetic metric ``Lambda_1 = Sigma_d^{-1}``, ``[N]``."""
        return torch.exp(-2.0 * self.log_ls_T)

    @property
    def sigma_G2(self) -> Tensor:
        return torch.exp(2.0 * self.log_sigma_G)

    @property
    def lam_G(self) -> Tensor:
        return torch.exp(-2.0 * self.log_ls_G)

    @property
    def S_U(self) -> Tensor:
        r = self.raw_chol_U
        U = torch.triu(r, 1) + torch.diag(torch.exp(torch.diagonal(r)))
        return U.transpose(-1, -2) @ U

    @property
    def lam_U(self) -> Tensor:
        return torch.exp(-2.0 * self.log_ls_U)

    def _param_of(self, name: str) -> nn.Parameter:
        return {"chol_T": self.raw_chol_T, "ls_T": self.log_ls_T, "sigma_G": self.log_sigma_G, "ls_G": self.log_ls_G,
                "chol_U": self.raw_chol_U, "ls_U": self.log_ls_U}[name]

    def _hyper(self) -> KernelHypers:
        """The current hyperparameters as one kernel set (the terms of the enabled GPs only)."""
        h = KernelHypers(S=self.S_T, lamT=self.lam_T)
        if self.gravity_on:
            h = h._replace(sG2=self.sigma_G2, lamG=self.lam_G)
        if self.elastic_on:
            h = h._replace(SU=self.S_U, lamU=self.lam_U)
        return h

    # ------------------------------------------------------------------ fitting
    @scoped()
    def fit(self, learn: Sequence[str] | None = None, steps: int = 60, method: Literal["lbfgs", "adam"] = "lbfgs",
            lr: float | None = None) -> dict[str, float]:
        """Maximise :meth:`log_marginal_likelihood` over the hyperparameters in ``learn``
        (default: the preset split, Sec. VI-A). The others stay fixed. On a non-finite result the
        previous hyperparameters are restored and ValueError is raised.

        Returns: ``{"lml_start", "lml_end", "steps"}``.
        """
        names = tuple(self.learn if learn is None else learn)
        bad = [h for h in names if h not in HYPER_NAMES]
        if bad:
            raise ValueError(f"learn entries must be in {HYPER_NAMES}, got {bad}")
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        if self.num_data == 0:
            raise ValueError("no data: call set_data first")
        params = [self._param_of(h) for h in names]
        backup = {k: v.detach().clone() for k, v in self.state_dict().items()}
        flags = {p: p.requires_grad for p in self.parameters()}
        for p in self.parameters():
            p.requires_grad_(False)
        for p in params:
            p.requires_grad_(True)
        self._fit_lengths = any(h.startswith("ls_") for h in names)
        try:
            with torch.no_grad():
                lml0 = float(self.log_marginal_likelihood())
            scale = 1.0 / max(1, self.num_data * self.dof)
            minimise(params, lambda: -self.log_marginal_likelihood() * scale, method, steps, lr)
            with torch.no_grad():
                lml1 = float(self.log_marginal_likelihood())
            if not math.isfinite(lml1) or not all(torch.isfinite(p).all() for p in params):
                raise ValueError("hyperparameter fit diverged (non-finite LML)")
            self.refresh()
        except (ValueError, RuntimeError) as e:
            self.load_state_dict(backup)
            raise ValueError(f"fit failed, previous hyperparameters restored: {e}") from e
        finally:
            self._fit_lengths = False
            for p, f in flags.items():
                p.requires_grad_(f)
        return {"lml_start": lml0, "lml_end": lml1, "steps": float(steps)}

    # ------------------------------------------------------------------ state dict
    # data [D, N] and factor/weights [M, M], [M] (M = D N, plus N + 1 with gravity) follow the data;
    # loads are transactional and validated (TransactionalLoad), checkpoints carry a CRC-32
    _resizable_buffers = {"Q": (0,), "Qd": (0,), "Qdd": (0,), "Y": (0,), "chol": (0, 1), "alpha": (0,)}
    _state_checksum = True

    def _apply(self, fn: Any, recurse: bool = True) -> "LagrangianGP":  # type: ignore[override]
        super()._apply(fn, recurse)
        # query-independent tensors follow the parameters' new dtype/device
        self._basis_cache = None
        self._vel_cache = None
        if self._fast is not None:
            self._build_fast()
        return self

    def _validate_loaded(self) -> None:
        """After a load: data, factor and weights consistent, factor usable; rebuild the caches."""
        self._basis_cache = None
        self._vel_cache = None
        self._fast = None
        D, n = self.num_data, self.dof
        for name in ("Qd", "Qdd", "Y"):
            if getattr(self, name).shape[0] != D:
                raise ValueError(f"loaded {name} has {getattr(self, name).shape[0]} rows, Q has {D}")
        M = D * n + (n + 1 if self.gravity_on and D else 0)
        if self.chol.shape != (M, M) or self.alpha.shape != (M,):
            raise ValueError(f"loaded chol {list(self.chol.shape)} / alpha {list(self.alpha.shape)} do not match "
                             f"{D} data points of dof {n}: expected [{M}, {M}] / [{M}]")
        if D:
            diag = torch.diagonal(self.chol)
            if not bool((diag > 0).all()) or not torch.equal(self.chol, torch.tril(self.chol)):
                raise ValueError("loaded chol is not a lower-triangular Cholesky factor with positive diagonal")
            self._build_fast()

    def extra_repr(self) -> str:
        return f"dof={self.dof}, gravity={self.gravity_on}, elastic={self.elastic_on}, data={self.num_data}"
