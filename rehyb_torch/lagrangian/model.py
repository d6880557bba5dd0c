"""Lagrangian-Gaussian Process (L-GP), Evangelisti & Hirche, "Physically Consistent Learning of Conservative Lagrangian Systems with Gaussian Processes" (CDC 2022).

The model places GP priors on the kinetic energy ``T = 1/2 qd^T M(q) qd`` (eq. (13), k = 1), the
gravitational potential ``G`` (eq. (29)) and optionally the elastic potential ``U`` (eq. (13), k = 0),
maps them to torques with the Lagrangian operator of eq. (17) (``torch.func``, see
:mod:`rehyb_torch.lagrangian.operators`) and conditions jointly on the torque data and the
equilibrium ``gamma_0 = [V(0), grad V(0)] = 0`` (eq. (19)).

Two evaluation paths give the same posterior:

* ``method="autograd"``: the cross-covariances of eqs. (19)-(21) by ``torch.func`` (jacrev / jvp /
  hessian, ``vmap`` over data points); M_hat is the Hessian of T_hat in qd, g_hat the gradient of
  V_hat. This is the reference.
* ``method="analytic"`` (default, fast): the closed-form basis-matrix decomposition of Lemma 1,
  eqs. (26)-(27), and its q-derivative for C_hat, plus the closed form of V_hat, eq. (40). The
  posterior weights are precomputed, so a torque query costs O(D N^3).

Observation ordering: ``obs = [gamma_0 (1 + N, if gravity), tau_1, ..., tau_D]`` (``y = vec(Y^T)``).
"""

from __future__ import annotations

import math
from typing import Any, Literal, Sequence

import torch
from torch import Tensor, nn
from torch.func import hessian, jacfwd, jacrev, vmap

from rehyb_torch.gp._state import TransactionalLoad
from rehyb_torch.gp.numerics import psd_cholesky
from rehyb_torch.lagrangian.operators import (
    elastic_kernel,
    gravity_kernel,
    kinetic_kernel,
    lagrangian_operator,
    torque_kernel,
)
from rehyb_torch.lagrangian.priors import LagrangianPrior, ZeroPrior, christoffel_coriolis
from rehyb_torch.threads import scoped

__all__ = ["LagrangianGP", "HYPER_NAMES"]

HYPER_NAMES = ("chol_T", "ls_T", "sigma_G", "ls_G", "chol_U", "ls_U")
Method = Literal["analytic", "autograd"]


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


def _chol_from_raw(raw: Tensor) -> Tensor:
    return torch.triu(torch.exp(raw))


class LagrangianGP(TransactionalLoad, nn.Module):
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

    def __init__(
        self,
        dof: int,
        prior: LagrangianPrior | None = None,
        *,
        chol_T: float | Tensor | None = 1.0,
        kinetic_lengthscale: float | Sequence[float] | Tensor = 1.0,
        gravity: bool = True,
        gravity_std: float = 1.0,
        gravity_lengthscale: float | Sequence[float] | Tensor = 1.0,
        elastic: bool = False,
        chol_U: float | Tensor | None = 1.0,
        elastic_lengthscale: float | Sequence[float] | Tensor = 1.0,
        torque_noise_std: float | Sequence[float] | Tensor = 0.1,
        accel_noise_std: float | Sequence[float] | Tensor | None = None,
        vel_noise_std: float | Sequence[float] | Tensor | None = None,
        noise_compensation: Literal["exact", "paper"] | None = None,
        learn: Sequence[str] = ("chol_T", "sigma_G"),
        jitter: float = 1e-10,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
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
        self._fast: dict[str, Tensor] | None = None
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
        opts: dict[str, Any] = dict(
            chol_T=1.0,
            kinetic_lengthscale=100.0,
            gravity=True,
            gravity_std=5.0,
            gravity_lengthscale=[1.6, 2.7],
            torque_noise_std=0.1,
            accel_noise_std=math.pi / 180.0,
            vel_noise_std=None,
            noise_compensation="paper",
            learn=("chol_T", "sigma_G"),
        )
        opts.update(kwargs)
        return cls(2, prior, **opts)

    # ------------------------------------------------------------------ hyperparameters
    @property
    def chol_T(self) -> Tensor:
        """Upper-triangular ``Sigma_f`` of eq. (31), ``[N, N]``."""
        return _chol_from_raw(self.raw_chol_T)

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
        return {
            "chol_T": self.raw_chol_T,
            "ls_T": self.log_ls_T,
            "sigma_G": self.log_sigma_G,
            "ls_G": self.log_ls_G,
            "chol_U": self.raw_chol_U,
            "ls_U": self.log_ls_U,
        }[name]

    def _hyper(self) -> dict[str, Tensor]:
        h: dict[str, Tensor] = {"S": self.S_T, "lamT": self.lam_T}
        if self.gravity_on:
            h["sG2"] = self.sigma_G2
            h["lamG"] = self.lam_G
        if self.elastic_on:
            h["SU"] = self.S_U
            h["lamU"] = self.lam_U
        return h

    # ------------------------------------------------------------------ kernels (single points)
    def _kT(self, h: dict[str, Tensor], z1: Tensor, z2: Tensor) -> Tensor:
        if "S" not in h:
            return (z1 * z2 * 0.0).sum()
        return kinetic_kernel(z1, z2, h["S"], h["lamT"])

    def _kV(self, h: dict[str, Tensor], q1: Tensor, q2: Tensor) -> Tensor:
        out = (q1 * q2 * 0.0).sum()
        if "sG2" in h:
            out = out + gravity_kernel(q1, q2, h["sG2"], h["lamG"])
        if "SU" in h:
            out = out + elastic_kernel(q1, q2, h["SU"], h["lamU"])
        return out

    def _kL(self, h: dict[str, Tensor], z1: Tensor, z2: Tensor) -> Tensor:
        """k_L = k_T + k_V (eq. (9)); T and V are independent."""
        n = self.dof
        return self._kT(h, z1, z2) + self._kV(h, z1[:n], z2[:n])

    def _gamma_cov(self, h: dict[str, Tensor], q: Tensor) -> Tensor:
        """Cov(V(q), gamma_0) = [k_V(q, 0), grad_{q'} k_V(q, q')|_{q'=0}], ``[1 + N]`` (eq. (21a))."""
        z0 = torch.zeros_like(q)
        c = self._kV(h, q, z0)
        g = jacfwd(lambda b: self._kV(h, q, b))(z0)
        return torch.cat([c.reshape(1), g])

    def _K0(self, h: dict[str, Tensor], like: Tensor) -> Tensor:
        """Equilibrium covariance K_0 of eq. (19), ``[1 + N, 1 + N]``."""
        z0 = torch.zeros(self.dof, dtype=like.dtype, device=like.device)
        c = self._kV(h, z0, z0)
        ga = jacrev(lambda a: self._kV(h, a, z0))(z0)
        gb = jacrev(lambda b: self._kV(h, z0, b))(z0)
        H = jacrev(jacrev(lambda a, b: self._kV(h, a, b), argnums=1), argnums=0)(z0, z0)  # [b, a]
        top = torch.cat([c.reshape(1, 1), gb.reshape(1, -1)], 1)
        bot = torch.cat([ga.reshape(-1, 1), H.transpose(0, 1)], 1)
        return torch.cat([top, bot], 0)

    def _tau_gamma_cov(self, h: dict[str, Tensor], z: Tensor, w: Tensor) -> Tensor:
        """Cov(tau(z, w), gamma_0) = L_z Cov(L(z), gamma_0) = -L_z Cov(V(q), gamma_0): ``[N, 1 + N]``."""
        n = self.dof
        return -lagrangian_operator(lambda zz: self._gamma_cov(h, zz[:n]), z, w).transpose(0, 1)

    # ------------------------------------------------------------------ Gram matrices
    def _full_kernel(self, h: dict[str, Tensor], Z: Tensor, Wd: Tensor) -> Tensor:
        """Noise-free joint covariance of ``[gamma_0; y]``, eqs. (19)-(21): ``[M, M]``."""
        D, n2 = Z.shape
        n = n2 // 2
        kfun = lambda z1, w1, z2, w2: torque_kernel(lambda a, b: self._kL(h, a, b), z1, w1, z2, w2)  # noqa: E731
        Kyy = vmap(vmap(kfun, in_dims=(None, None, 0, 0)), in_dims=(0, 0, None, None))(Z, Wd, Z, Wd)  # [D, D, N, N]
        Kyy = Kyy.permute(0, 2, 1, 3).reshape(D * n, D * n)
        if not self.gravity_on:
            return Kyy
        Ky0 = vmap(lambda z, w: self._tau_gamma_cov(h, z, w))(Z, Wd).reshape(D * n, n + 1)
        K0 = self._K0(h, Z)
        return torch.cat([torch.cat([K0, Ky0.T], 1), torch.cat([Ky0, Kyy], 1)], 0)

    def _basis(self) -> tuple[list[Tensor], list[dict[str, Tensor]]]:
        """The kernel is linear in the entries of S_T, sigma_G^2 and S_U: coefficients and the
        matching one-hot hyperparameter sets, with the actual metrics."""
        n = self.dof
        coefs: list[Tensor] = []
        hs: list[dict[str, Tensor]] = []
        ref = self.raw_chol_T
        S = self.S_T
        lamT = self.lam_T
        for a in range(n):
            for b in range(a, n):
                E = torch.zeros(n, n, dtype=ref.dtype, device=ref.device)
                E[a, b] = 1.0
                E[b, a] = 1.0
                coefs.append(S[a, b])
                hs.append({"S": E, "lamT": lamT})
        if self.gravity_on:
            coefs.append(self.sigma_G2)
            hs.append({"sG2": torch.ones((), dtype=ref.dtype, device=ref.device), "lamG": self.lam_G})
        if self.elastic_on:
            SU = self.S_U
            for a in range(n):
                for b in range(a, n):
                    E = torch.zeros(n, n, dtype=ref.dtype, device=ref.device)
                    E[a, b] = 1.0
                    E[b, a] = 1.0
                    coefs.append(SU[a, b])
                    hs.append({"SU": E, "lamU": self.lam_U})
        return coefs, hs

    def _basis_grams(self, hs: list[dict[str, Tensor]], Z: Tensor, Wd: Tensor) -> Tensor:
        """Gram of every basis kernel, ``[P, M, M]``; the matrix-coefficient groups (S_T, S_U entries)
        are evaluated in one ``vmap`` over their one-hot coefficient matrices."""
        out: list[Tensor] = []
        i = 0
        while i < len(hs):
            key = "S" if "S" in hs[i] else ("SU" if "SU" in hs[i] else None)
            if key is None:
                out.append(self._full_kernel(hs[i], Z, Wd).unsqueeze(0))
                i += 1
                continue
            j = i
            while j < len(hs) and key in hs[j]:
                j += 1
            Es = torch.stack([h[key] for h in hs[i:j]])
            base = {k: v for k, v in hs[i].items() if k != key}
            out.append(vmap(lambda E: self._full_kernel({**base, key: E}, Z, Wd))(Es))
            i = j
        return torch.cat(out, 0)

    def _kernel_matrix(self, Z: Tensor, Wd: Tensor, use_cache: bool) -> Tensor:
        coefs, hs = self._basis()
        # the Gram basis depends only on the (fixed) metrics: rebuilt with gradients only while fit()
        # learns a lengthscale, otherwise cached per lengthscale value
        lengths_grad = self._fit_lengths and torch.is_grad_enabled()
        key = tuple(t.detach().clone() for t in (self.log_ls_T, self.log_ls_G, self.log_ls_U))
        B = None
        if use_cache and not lengths_grad and self._basis_cache is not None:
            if all(torch.equal(x, y) for x, y in zip(self._basis_cache[0], key)):
                B = self._basis_cache[1]
        if B is None:
            hs_eval = hs
            if not lengths_grad:
                hs_eval = [{k: v.detach() for k, v in h.items()} for h in hs]
            B = self._basis_grams(hs_eval, Z, Wd)
            if use_cache and not lengths_grad:
                self._basis_cache = (key, B.detach())
        return torch.einsum("p,pij->ij", torch.stack(coefs), B)

    def input_noise_covariance(self, q: Tensor, qd: Tensor, qdd: Tensor | None = None) -> Tensor:
        """Heteroscedastic torque-noise covariance of eqs. (22)-(23), ``[D, N, N]``.

        ``Sigma = Sigma_eps + Sigma_alpha~ + Sigma_omega~`` with
        ``Sigma_alpha~ = M_0 Sigma_alpha M_0 + (inertia-GP part)``. With ``"paper"`` the GP part is
        eq. (23) verbatim, ``(1 - I) o Sigma_alpha o Theta_1ii + diag(Theta_1ii sigma_alpha)``; with
        ``"exact"`` it is the variance of ``Delta M alpha`` implied by the kinetic kernel (13)
        (``Var[M_nn] = Theta_nn``, ``Var[M_nm] = Theta_nm / 2``):
        ``1/2 Theta_1ii o Sigma_alpha + 1/2 diag(Theta_1ii sigma_alpha)``.
        ``Sigma_omega~ = J_0 Sigma_omega J_0^T + (GP part)`` with the prior Jacobian
        ``J_0 = d m_tau / d qd`` (the C_0 term of eq. (23), first order in the velocity noise).
        The GP part is the variance of ``Delta J omega``, ``Delta J = d (tau - m_tau) / d qd``, that the
        kinetic kernel implies: ``E[Delta J Sigma_omega Delta J^T]_ab = sum_kl Sigma_omega,kl
        d^2 K_tau,ab / d qd_k d qd'_l`` at ``qd = qd' = qd_i`` (both velocity slots of the operator
        (17), :meth:`velocity_noise_gp_term`). With ``"exact"`` the full matrix is used; with ``"paper"``
        eq. (23)'s diagonal form ``diag(Gamma sigma_omega)`` with ``Gamma_ak = Var[Delta J_ak]``.
        Shapes: ``q, qd, qdd [D, N]`` -> ``[D, N, N]`` (``qdd``, the measured accelerations that
        enter the operator's time derivative, only matters for the velocity term; default 0).
        """
        D, n = q.shape
        eye = torch.eye(n, dtype=q.dtype, device=q.device)
        out = torch.diag(self.torque_noise_std**2).expand(D, n, n).clone()
        if self.noise_compensation is None:
            return out
        sa = self.accel_noise_std**2  # [N] variances
        Sa = torch.diag(sa)
        M0 = self.prior.inertia(q)
        out = out + M0 @ Sa @ M0
        Th = self.S_T  # Theta_1(q_i, q_i) = exp(0) Sigma_f^2
        if self.noise_compensation == "paper":
            out = out + ((1 - eye) * Sa * Th + torch.diag(Th @ sa)).expand(D, n, n)
        else:
            out = out + (0.5 * Th * Sa + 0.5 * torch.diag(Th @ sa)).expand(D, n, n)
        sw = self.vel_noise_std**2
        if bool((sw > 0).any()):
            zero = torch.zeros_like(qd)
            J = vmap(jacrev(lambda a, b, c: self.prior.inverse_dynamics(a, b, c), argnums=1))(q, qd, zero)
            out = out + J @ torch.diag(sw) @ J.transpose(-1, -2)
            G = self.velocity_noise_gp_term(q, qd, torch.zeros_like(qd) if qdd is None else qdd)  # [D, N, N, N, N]
            if self.noise_compensation == "paper":
                gam = torch.diagonal(torch.diagonal(G, dim1=1, dim2=2), dim1=1, dim2=2)  # Gamma [D, N(a), N(k)]
                out = out + torch.diag_embed((gam * sw).sum(-1))
            else:
                out = out + torch.einsum("dabkl,kl->dab", G, torch.diag(sw))
        return out

    def velocity_noise_gp_term(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """Second velocity derivatives of the torque kernel, ``[D, N, N, N, N]`` (index ``[i, a, b, k, l]``):

        ``E[Delta J_ak Delta J_bl] = d^2 / (d v_k d v'_l) K_tau,ab((q, v), (v, qdd); (q, v'), (v', qdd))`` at
        ``v = v' = qd_i`` with the kinetic kernel of eqs. (13)-(16b) (the potential does not depend on
        ``qd``); it gives the GP part of ``Sigma_omega~`` in eq. (23). ``q, qd, qdd [D, N]``.
        """
        # linear in S = Sigma_f^T Sigma_f: one derivative evaluation per one-hot basis matrix, cached
        # per inputs and metric (fit() then only recombines), times the differentiable coefficients
        coefs, hs = self._basis()
        sel = [i for i, hh in enumerate(hs) if "S" in hh]
        key = tuple(t.detach().clone() for t in (q, qd, qdd, self.log_ls_T))
        cache = self._vel_cache
        if cache is not None and len(cache[0]) == len(key) and all(
            a.shape == b.shape and torch.equal(a, b) for a, b in zip(cache[0], key)
        ):
            B = cache[1]
        else:
            lamT = self.lam_T.detach()

            def K(v1: Tensor, v2: Tensor, qq: Tensor, aa: Tensor, E: Tensor) -> Tensor:
                def kt(a: Tensor, b: Tensor) -> Tensor:
                    return kinetic_kernel(a, b, E, lamT)

                return torque_kernel(kt, torch.cat([qq, v1]), torch.cat([v1, aa]), torch.cat([qq, v2]), torch.cat([v2, aa]))

            d2 = jacfwd(jacfwd(K, argnums=0), argnums=1)  # [a, b, k, l]
            with torch.no_grad():
                Es = torch.stack([hs[i]["S"].detach() for i in sel])
                B = vmap(lambda E: vmap(lambda qq, vv, aa: d2(vv, vv, qq, aa, E))(q, qd, qdd))(Es)
            self._vel_cache = (key, B)
        return torch.einsum("p,pdabkl->dabkl", torch.stack([coefs[i] for i in sel]), B)

    def _noise_matrix(self, Q: Tensor, Qd: Tensor) -> Tensor:
        D, n = Q.shape
        blocks = self.input_noise_covariance(Q, Qd, self.Qdd if self.Qdd.shape == Q.shape else None)  # [D, N, N]
        Sy = torch.block_diag(*blocks) if D > 0 else torch.zeros(0, 0, dtype=Q.dtype)
        m0 = n + 1 if self.gravity_on else 0
        if m0:
            Sy = torch.block_diag(torch.zeros(m0, m0, dtype=Q.dtype, device=Q.device), Sy)
        return Sy

    def _stacked(self) -> tuple[Tensor, Tensor]:
        Z = torch.cat([self.Q, self.Qd], -1)
        Wd = torch.cat([self.Qd, self.Qdd], -1)
        return Z, Wd

    def _residual(self) -> Tensor:
        """``[gamma_0 - 0; y - m_y]`` with ``m_y = [m_tau(q_i; qd_i, qdd_i)]`` (eq. (19)), ``[M]``."""
        dy = (self.Y - self.prior.inverse_dynamics(self.Q, self.Qd, self.Qdd)).reshape(-1)
        if self.gravity_on:
            dy = torch.cat([torch.zeros(self.dof + 1, dtype=dy.dtype, device=dy.device), dy])
        return dy

    def _cholesky(self, K: Tensor) -> Tensor:
        """Factor of ``K + jitter * mean|diag K| I`` (:func:`rehyb_torch.gp.numerics.psd_cholesky`,
        escalating by 100x up to 7 times if needed; ``ValueError`` when it stays indefinite)."""
        scale = float(torch.diagonal(K).detach().abs().mean().clamp_min(1e-300))
        L, _ = psd_cholesky(K, regulariser=self.jitter * scale, jitter=max(self.jitter * 100.0, 1e-12), growth=100.0,
                            max_tries=7, name="Gram matrix of the L-GP")
        return L

    def _joint(self, use_cache: bool = True) -> tuple[Tensor, Tensor]:
        Z, Wd = self._stacked()
        K = self._kernel_matrix(Z, Wd, use_cache) + self._noise_matrix(self.Q, self.Qd)
        return K, self._residual()

    # ------------------------------------------------------------------ data / fitting
    @property
    def num_data(self) -> int:
        return int(self.Q.shape[0])

    def _check_points(self, name: str, x: Any, allow_1d: bool = True) -> Tensor:
        ref = self.raw_chol_T
        t = torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
        if t.ndim < 1 or t.shape[-1] != self.dof or (t.ndim == 1 and not allow_1d):
            raise ValueError(f"{name} must have shape [..., {self.dof}], got {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise ValueError(f"{name} must be finite (NaN/inf never enters the model)")
        return t

    def _check_triplet(self, q: Any, qd: Any, qdd: Any) -> tuple[Tensor, Tensor, Tensor]:
        """Shape/finiteness check of a torque query with one reduction on the fast path."""
        ref = self.raw_chol_T
        ts = []
        for nm, x in (("q", q), ("qd", qd), ("qdd", qdd)):
            t = x if isinstance(x, Tensor) and x.dtype == ref.dtype else torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
            if t.ndim < 1 or t.shape[-1] != self.dof:
                raise ValueError(f"{nm} must have shape [..., {self.dof}], got {tuple(t.shape)}")
            ts.append(t)
        if ts[0].shape == ts[1].shape == ts[2].shape:
            s = ts[0] + ts[1] + ts[2]
        else:
            try:
                ts = list(torch.broadcast_tensors(*ts))
            except RuntimeError as err:
                raise ValueError(f"q, qd, qdd must broadcast to a common shape [..., {self.dof}]: {err}") from err
            s = ts[0] + ts[1] + ts[2]
        if not bool(torch.isfinite(s).all()):
            for nm, t in zip(("q", "qd", "qdd"), ts):
                if not torch.isfinite(t).all():
                    raise ValueError(f"{nm} must be finite (NaN/inf never enters the model)")
        return ts[0], ts[1], ts[2]

    @scoped()
    def set_data(self, q: Tensor, qd: Tensor, qdd: Tensor, tau: Tensor) -> "LagrangianGP":
        """Store the data set ``D = {Q, Xdot, Y}`` (Sec. II) and factorise the Gram matrix (eq. (20)).

        Args: ``q, qd, qdd, tau``: ``[D, N]`` positions, measured velocities/accelerations, torques.
        Raises ValueError on bad shapes / non-finite values; the model is then unchanged.
        """
        arrs = [self._check_points(nm, x) for nm, x in zip(("q", "qd", "qdd", "tau"), (q, qd, qdd, tau))]
        for nm, a in zip(("q", "qd", "qdd", "tau"), arrs):
            if a.ndim != 2 or a.shape[0] < 1:
                raise ValueError(f"{nm} must have shape [D, {self.dof}] with D >= 1, got {tuple(a.shape)}")
        D = arrs[0].shape[0]
        for nm, a in zip(("qd", "qdd", "tau"), arrs[1:]):
            if a.shape[0] != D:
                raise ValueError(f"{nm} must have shape [{D}, {self.dof}] like q, got {tuple(a.shape)}")
        old = (self.Q, self.Qd, self.Qdd, self.Y, self.chol, self.alpha, self._fast, self._basis_cache)
        self.Q, self.Qd, self.Qdd, self.Y = (a.clone() for a in arrs)
        self._basis_cache = None
        try:
            self.refresh()
        except ValueError:
            self.Q, self.Qd, self.Qdd, self.Y, self.chol, self.alpha, self._fast, self._basis_cache = old
            raise
        return self

    @torch.no_grad()
    @scoped()
    def refresh(self) -> None:
        """Recompute the Cholesky factor, posterior weights ``K^{-1} [0; Delta y]`` and the
        query-independent tensors of the analytic path (call after changing hyperparameters)."""
        if self.num_data == 0:
            raise ValueError("no data: call set_data(q, qd, qdd, tau) first")
        K, r = self._joint()
        L = self._cholesky(K)
        alpha = torch.cholesky_solve(r.unsqueeze(-1), L).squeeze(-1)
        if not torch.isfinite(alpha).all():
            raise ValueError("posterior weights are not finite; check hyperparameters/data")
        self.chol, self.alpha = L, alpha
        self._build_fast()

    def log_marginal_likelihood(self) -> Tensor:
        """``log p(y | gamma_0 = 0)`` (eq. (19) conditioned on the equilibrium), differentiable.

        ``y | gamma_0 ~ N(m_y, K_D)``, ``K_D = K_y - K_y0 K_0^{-1} K_y0^T`` (Lemma 1); computed from the
        joint Cholesky: ``log|K_D| = log|K| - log|K_0|`` and the quadratic form of ``[0; Delta y]``.
        """
        if self.num_data == 0:
            raise ValueError("no data: call set_data first")
        K, r = self._joint()
        L = self._cholesky(K)
        v = torch.linalg.solve_triangular(L, r.unsqueeze(-1), upper=False).squeeze(-1)
        m0 = self.dof + 1 if self.gravity_on else 0
        logdet_D = 2.0 * torch.log(torch.diagonal(L)[m0:]).sum()
        ny = r.shape[0] - m0
        return -0.5 * (v @ v) - 0.5 * logdet_D - 0.5 * ny * math.log(2 * math.pi)

    @scoped()
    def fit(
        self,
        learn: Sequence[str] | None = None,
        steps: int = 60,
        method: Literal["lbfgs", "adam"] = "lbfgs",
        lr: float | None = None,
    ) -> dict[str, float]:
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
            if method == "lbfgs":
                opt = torch.optim.LBFGS(params, lr=1.0 if lr is None else lr, max_iter=steps, line_search_fn="strong_wolfe")

                def closure() -> Tensor:
                    opt.zero_grad()
                    loss = -self.log_marginal_likelihood() * scale
                    loss.backward()
                    return loss

                opt.step(closure)
            elif method == "adam":
                opt = torch.optim.Adam(params, lr=0.05 if lr is None else lr)
                for _ in range(steps):
                    opt.zero_grad()
                    loss = -self.log_marginal_likelihood() * scale
                    loss.backward()
                    opt.step()
            else:
                raise ValueError(f"method must be 'lbfgs' or 'adam', got {method!r}")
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
            raise ValueError(
                f"loaded chol {list(self.chol.shape)} / alpha {list(self.alpha.shape)} do not match "
                f"{D} data points of dof {n}: expected [{M}, {M}] / [{M}]"
            )
        if D:
            diag = torch.diagonal(self.chol)
            if not bool((diag > 0).all()) or not torch.equal(self.chol, torch.tril(self.chol)):
                raise ValueError("loaded chol is not a lower-triangular Cholesky factor with positive diagonal")
            self._build_fast()

    # ------------------------------------------------------------------ analytic (fast) path
    def _require_data(self) -> None:
        if self.num_data == 0 or self.alpha.numel() == 0:
            raise ValueError("model has no data: call set_data(q, qd, qdd, tau) first")

    @torch.no_grad()
    def _build_fast(self) -> None:
        """Query-independent tensors of eqs. (26)-(27) and (40)."""
        n = self.dof
        m0 = n + 1 if self.gravity_on else 0
        a = self.alpha[m0:].reshape(-1, n)  # delta x_i of Lemma 1, [D, N]
        S = self.S_T
        lamT = self.lam_T
        Qd, Qdd = self.Qd, self.Qdd
        W = torch.stack(
            [
                S * (a.unsqueeze(-1) * Qdd.unsqueeze(-2)),  # S o (dx_i qdd_i^T)
                S * (a.unsqueeze(-1) * Qd.unsqueeze(-2)),  # S o (dx_i qd_i^T)
                S * (Qd.unsqueeze(-1) * Qd.unsqueeze(-2)),  # S o (qd_i qd_i^T)
            ],
            1,
        )  # [D, 3, N, N]
        # eq. (27) is linear in d_i = q_i - q: N_1i = e_i (F_i0 + sum_c d_ic F_i,c+1) with
        # F_i0 = S o (dx qdd^T), F_i,c+1 = -2 (Lambda qd_i)_c S o (dx qd^T) + (Lambda dx_i)_c S o (qd qd^T)
        lam_qd, lam_a = lamT * Qd, lamT * a
        F = torch.cat(
            [W[:, :1], -2.0 * lam_qd[:, :, None, None] * W[:, 1:2] + lam_a[:, :, None, None] * W[:, 2:3]], 1
        )  # [D, N + 1, N, N]
        Fs = 0.5 * (F + F.transpose(-1, -2))
        F2 = Fs.reshape(-1, n * n).contiguous()
        fast = {"W": W, "a": a, "lam_qd": lam_qd, "lam_a": lam_a, "lamT": lamT, "Fs": Fs, "F2": F2, "F2t": F2.T.contiguous()}
        fast["Lmat"] = lamT.unsqueeze(-1)
        if self.gravity_on:
            lamG = self.lam_G
            fast["Lmat"] = torch.stack([lamT, 0.5 * lamG], -1)
            fast["halfG"] = (0.5 * lamG).unsqueeze(-1)
            fast.update(lamG=lamG, lam_aG=lamG * a, sG2=self.sigma_G2, a0=self.alpha[0], ag=self.alpha[1:m0])
            fast["lamG_ag"] = lamG * self.alpha[1:m0]
        self._fast = fast

    def _fast_inertia(self, q: Tensor, with_grad: bool) -> tuple[Tensor, Tensor | None]:
        """Delta M_hat(q) = 1/2 sum_i (N_1i + N_1i^T), eqs. (26)-(27), and its q-derivative.

        ``N_1i = e_i [S o (dx_i qdd_i^T) - 2 phi_i S o (dx_i qd_i^T) + psi_i S o (qd_i qd_i^T)]`` with
        ``e_i = exp(-d_i^T Lambda d_i)``, ``d_i = q_i - q``, ``phi_i = d_i^T Lambda qd_i``,
        ``psi_i = d_i^T Lambda dx_i``. ``q [B, N]`` -> ``[B, N, N]``, ``[B, N, N, N]`` (``[b, c, x, y] = d/dq_c``).
        """
        f = self._fast
        assert f is not None
        d = self.Q.unsqueeze(0) - q.unsqueeze(1)  # [B, D, N]
        e = torch.exp(-(d * d * f["lamT"]).sum(-1))  # [B, D]
        phi = (d * f["lam_qd"]).sum(-1)
        psi = (d * f["lam_a"]).sum(-1)
        coef = torch.stack([e, -2.0 * e * phi, e * psi], -1)  # [B, D, 3]
        A = torch.einsum("bdk,dkxy->bxy", coef, f["W"])
        dM = 0.5 * (A + A.transpose(-1, -2))
        if not with_grad:
            return dM, None
        de = 2.0 * e.unsqueeze(-1) * f["lamT"] * d  # [B, D, N]
        dcoef = torch.stack(
            [de, -2.0 * (de * phi.unsqueeze(-1) - e.unsqueeze(-1) * f["lam_qd"]), de * psi.unsqueeze(-1) - e.unsqueeze(-1) * f["lam_a"]],
            -1,
        )  # [B, D, N, 3]
        dA = torch.einsum("bdck,dkxy->bcxy", dcoef, f["W"])
        return dM, 0.5 * (dA + dA.transpose(-1, -2))

    def _fast_potential(self, q: Tensor, with_grad: bool) -> tuple[Tensor, Tensor | None]:
        """Delta V_hat(q) of eq. (40) in closed form and its gradient: ``[B]``, ``[B, N]``.

        ``V_hat - m_G = sum_i k_G(q_i, q) dx_i^T Lambda_G (q - q_i) + k_G(0, q)(a_0 + a_g^T Lambda_G q)``
        where ``[a_0, a_g]`` are the gamma_0 components of ``K^{-1} [0; Delta y]``.
        """
        f = self._fast
        assert f is not None
        if not self.gravity_on:
            z = torch.zeros(q.shape[0], dtype=q.dtype, device=q.device)
            return z, (torch.zeros_like(q) if with_grad else None)
        lamG = f["lamG"]
        d = self.Q.unsqueeze(0) - q.unsqueeze(1)  # q_i - q, [B, D, N]
        kG = f["sG2"] * torch.exp(-0.5 * (d * d * lamG).sum(-1))  # [B, D]
        u = -(d * f["lam_aG"]).sum(-1)  # dx_i^T Lambda (q - q_i)
        k0 = f["sG2"] * torch.exp(-0.5 * (q * q * lamG).sum(-1))  # [B]
        wv = f["a0"] + (q * lamG * f["ag"]).sum(-1)
        V = (kG * u).sum(-1) + k0 * wv
        if not with_grad:
            return V, None
        g = torch.einsum("bd,bdn->bn", kG * u, lamG * d) + torch.einsum("bd,dn->bn", kG, f["lam_aG"])
        g = g + k0.unsqueeze(-1) * (-(lamG * q) * wv.unsqueeze(-1) + lamG * f["ag"])
        return V, g

    def _fast_tau(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """Single-pass eq. (42) correction ``L_{q,qd} (T_hat - m_T) - grad (V_hat - m_G)``, ``[B, N]``.

        With ``f_i = [1, d_i]``, ``w_ik = e_i f_ik`` and the precomputed symmetric basis ``Fs`` of
        eqs. (26)-(27): ``Delta M = sum_ik w_ik Fs_ik``, ``dDelta M/dq_c = sum_ik 2 e_i (Lambda d_i)_c f_ik
        Fs_ik - sum_i e_i Fs_i,c+1``, so ``Delta tau = Delta M qdd + A qd - sum_i (sum_k w_ik qd^T Fs_ik qd)
        Lambda d_i + 1/2 sum_i e_i [qd^T Fs_i,c+1 qd]_c`` with ``A = sum_ik (2 (Lambda d_i . qd) w_ik -
        e_i [k > 0] qd_(k-1)) Fs_ik``. Everything is two matmuls against ``F2 = Fs [D (N+1), N^2]``.
        """
        f = self._fast
        assert f is not None
        B, n = q.shape
        D = self.Q.shape[0]
        d = self.Q - q.unsqueeze(1)  # [B, D, N]
        ex = torch.exp(-((d * d) @ f["Lmat"]))  # [B, D, 1 or 2]: kinetic and gravity exponents
        e = ex[..., :1]  # [B, D, 1]
        Ld = d * f["lamT"]
        w = torch.cat([e, e * d], -1)  # [B, D, N+1]
        Ldq = (Ld * qd.unsqueeze(1)).sum(-1, keepdim=True)  # [B, D, 1]
        alpha = 2.0 * Ldq * w - torch.cat([torch.zeros_like(e), e * qd.unsqueeze(1)], -1)
        MA = (torch.stack([w, alpha], 1).reshape(B, 2, -1) @ f["F2"]).reshape(B, 2, n, n)
        qq = (qd.unsqueeze(-1) * qd.unsqueeze(-2)).reshape(B, 1, n * n)
        qFq = (qq @ f["F2t"]).reshape(B, D, n + 1)
        sw = (w * qFq).sum(-1, keepdim=True)  # [B, D, 1]
        t = (MA[:, 0] @ qdd.unsqueeze(-1) + MA[:, 1] @ qd.unsqueeze(-1)).squeeze(-1)
        t = t + (0.5 * e * qFq[..., 1:] - sw * Ld).sum(1)
        if self.gravity_on:
            lamG = f["lamG"]
            kG = f["sG2"] * ex[..., 1:]  # [B, D, 1]
            u = (d * f["lam_aG"]).sum(-1, keepdim=True)  # -dx_i^T Lambda (q - q_i)
            k0 = f["sG2"] * torch.exp(-((q * q) @ f["halfG"]))  # [B, 1]
            wv = f["a0"] + q @ f["lamG_ag"].unsqueeze(-1)  # [B, 1]
            t = t + (kG * (f["lam_aG"] - u * (d * lamG))).sum(1) + k0 * (f["lamG_ag"] - (lamG * q) * wv)
        return t

    def _use_fast(self, method: Method) -> bool:
        if method not in ("analytic", "autograd"):
            raise ValueError(f"method must be 'analytic' or 'autograd', got {method!r}")
        return method == "analytic" and not self.elastic_on

    # ------------------------------------------------------------------ autograd (reference) path
    def _obs_cov_T(self, h: dict[str, Tensor], z: Tensor) -> Tensor:
        """Cov(T(z), obs) ``[M]`` (eq. (21b)); T is independent of gamma_0."""
        Z, Wd = self._stacked()
        n = self.dof
        c = vmap(lambda zj, wj: lagrangian_operator(lambda zb: self._kT(h, z, zb), zj, wj))(Z, Wd).reshape(-1)
        if self.gravity_on:
            c = torch.cat([torch.zeros(n + 1, dtype=c.dtype, device=c.device), c])
        return c

    def _obs_cov_V(self, h: dict[str, Tensor], q: Tensor) -> Tensor:
        """Cov(V(q), obs) ``[M]`` (eqs. (21a), (21c)); ``Cov(V, tau_j) = -L_j k_V(q, .)``."""
        Z, Wd = self._stacked()
        n = self.dof
        c = vmap(lambda zj, wj: -lagrangian_operator(lambda zb: self._kV(h, q, zb[:n]), zj, wj))(Z, Wd).reshape(-1)
        if self.gravity_on:
            c = torch.cat([self._gamma_cov(h, q), c])
        return c

    def _obs_cov_tau(self, h: dict[str, Tensor], z: Tensor, w: Tensor) -> Tensor:
        """Cov(tau(z, w), obs) ``[N, M]`` (eq. (19) with an explicit test torque, Prop. 2)."""
        Z, Wd = self._stacked()
        n = self.dof
        K = vmap(lambda zj, wj: torque_kernel(lambda a, b: self._kL(h, a, b), z, w, zj, wj))(Z, Wd)  # [D, N, N]
        K = K.permute(1, 0, 2).reshape(n, -1)
        if self.gravity_on:
            K = torch.cat([self._tau_gamma_cov(h, z, w), K], 1)
        return K

    def _T_hat_single(self, q: Tensor, qd: Tensor) -> Tensor:
        h = self._hyper()
        z = torch.cat([q, qd])
        return (0.5 * qd) @ self.prior.inertia(q) @ qd + self._obs_cov_T(h, z) @ self.alpha

    def _V_hat_single(self, q: Tensor) -> Tensor:
        h = self._hyper()
        return self.prior.potential(q) + self._obs_cov_V(h, q) @ self.alpha

    # ------------------------------------------------------------------ public posterior API
    @staticmethod
    def _flat(x: Tensor, n: int) -> tuple[Tensor, torch.Size]:
        return x.reshape(-1, n), x.shape[:-1]

    def inertia(self, q: Tensor, method: Method = "analytic") -> Tensor:
        """M_hat(q), eq. (26) for k = 1: ``[..., N] -> [..., N, N]`` (symmetric)."""
        self._require_data()
        q = self._check_points("q", q)
        qf, lead = self._flat(q, self.dof)
        if self._use_fast(method):
            dM, _ = self._fast_inertia(qf, False)
            M = self.prior.inertia(qf) + dM
        else:
            zeros = torch.zeros(self.dof, dtype=q.dtype, device=q.device)
            M = vmap(lambda qq: hessian(lambda v: self._T_hat_single(qq, v))(zeros))(qf)
        return M.reshape(*lead, self.dof, self.dof)

    def inertia_grad(self, q: Tensor, method: Method = "analytic") -> Tensor:
        """``dM_hat[..., c, a, b] = d M_hat_ab / d q_c``: ``[..., N] -> [..., N, N, N]``."""
        self._require_data()
        q = self._check_points("q", q)
        qf, lead = self._flat(q, self.dof)
        n = self.dof
        if self._use_fast(method):
            _, dd = self._fast_inertia(qf, True)
            out = self.prior.inertia_grad(qf) + dd
        else:
            zeros = torch.zeros(n, dtype=q.dtype, device=q.device)
            Mf = lambda qq: hessian(lambda v: self._T_hat_single(qq, v))(zeros)  # noqa: E731
            out = vmap(jacrev(Mf))(qf).permute(0, 3, 1, 2)
        return out.reshape(*lead, n, n, n)

    def kinetic_energy(self, q: Tensor, qd: Tensor, method: Method = "analytic") -> Tensor:
        """T_hat(q, qd) (eq. (25) for k = 1): ``[..., N] x 2 -> [...]``."""
        self._require_data()
        q, qd = self._check_points("q", q), self._check_points("qd", qd)
        q, qd = torch.broadcast_tensors(q, qd)
        qf, lead = self._flat(q, self.dof)
        qdf = qd.reshape(-1, self.dof)
        if self._use_fast(method):
            M = self.inertia(qf)
            T = 0.5 * torch.einsum("bi,bij,bj->b", qdf, M, qdf)
        else:
            T = vmap(self._T_hat_single)(qf, qdf)
        return T.reshape(lead)

    def potential(self, q: Tensor, method: Method = "analytic") -> Tensor:
        """V_hat(q), eq. (40): ``[..., N] -> [...]``."""
        self._require_data()
        q = self._check_points("q", q)
        qf, lead = self._flat(q, self.dof)
        if self._use_fast(method):
            V = self.prior.potential(qf) + self._fast_potential(qf, False)[0]
        else:
            V = vmap(self._V_hat_single)(qf)
        return V.reshape(lead)

    def gravity(self, q: Tensor, method: Method = "analytic") -> Tensor:
        """g_hat = grad V_hat (Prop. 2): ``[..., N] -> [..., N]``."""
        self._require_data()
        q = self._check_points("q", q)
        qf, lead = self._flat(q, self.dof)
        if self._use_fast(method):
            g = self.prior.gravity(qf) + self._fast_potential(qf, True)[1]
        else:
            g = vmap(jacrev(self._V_hat_single))(qf)
        return g.reshape(*lead, self.dof)

    def coriolis(self, q: Tensor, qd: Tensor, method: Method = "analytic") -> Tensor:
        """C_hat(q, qd) of eq. (42) (Christoffel form, ``Mdot - 2C`` skew): ``[..., N, N]``."""
        q, qd = self._check_points("q", q), self._check_points("qd", qd)
        q, qd = torch.broadcast_tensors(q, qd)
        return christoffel_coriolis(self.inertia_grad(q, method), qd)

    def energy(self, q: Tensor, qd: Tensor, method: Method = "analytic") -> Tensor:
        """E_hat = T_hat + V_hat, eq. (44): ``[...]``."""
        return self.kinetic_energy(q, qd, method) + self.potential(q, method)

    def lagrangian(self, q: Tensor, qd: Tensor, method: Method = "analytic") -> Tensor:
        """L_hat = T_hat - V_hat (Corollary 1): ``[...]``."""
        return self.kinetic_energy(q, qd, method) - self.potential(q, method)

    def dynamics_terms(self, q: Tensor, qd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Fast ``(M_hat [B, N, N], c_hat = C_hat qd [B, N], g_hat [B, N])`` for flat ``[B, N]`` inputs."""
        self._require_data()
        if self.elastic_on:
            M = self.inertia(q, "autograd")
            C = self.coriolis(q, qd, "autograd")
            return M, (C @ qd.unsqueeze(-1)).squeeze(-1), self.gravity(q, "autograd")
        dM, ddM = self._fast_inertia(q, True)
        assert ddM is not None
        M = self.prior.inertia(q) + dM
        # Delta c_a = sum_cb dM[c,a,b] qd_c qd_b - 1/2 sum_xy dM[a,x,y] qd_x qd_y
        c = torch.einsum("bcxy,bc,by->bx", ddM, qd, qd) - 0.5 * torch.einsum("baxy,bx,by->ba", ddM, qd, qd)
        c = c + (self.prior.coriolis(q, qd) @ qd.unsqueeze(-1)).squeeze(-1)
        g = self.prior.gravity(q) + self._fast_potential(q, True)[1]
        return M, c, g

    @scoped()
    def predict_torque(
        self,
        q: Tensor,
        qd: Tensor,
        qdd: Tensor,
        method: Method = "analytic",
        return_cov: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """tau_hat = M_hat qdd + C_hat qd + g_hat, eq. (42): ``[..., N] x 3 -> [..., N]``.

        With ``return_cov=True`` also the posterior covariance of the latent torque,
        ``K_tau(x, x) - k_*^T K^{-1} k_*`` (eqs. (18)-(20)), ``[..., N, N]`` (autograd path).
        """
        self._require_data()
        q, qd, qdd = self._check_triplet(q, qd, qdd)
        n = self.dof
        qf, lead = self._flat(q, n)
        qdf, qddf = qd.reshape(-1, n), qdd.reshape(-1, n)
        if self._use_fast(method) and not return_cov:
            tau = self.prior.inverse_dynamics(qf, qdf, qddf) + self._fast_tau(qf, qdf, qddf)
            return tau.reshape(*lead, n)
        h = self._hyper()
        Z = torch.cat([qf, qdf], -1)
        Wq = torch.cat([qdf, qddf], -1)
        kx = vmap(lambda z, w: self._obs_cov_tau(h, z, w))(Z, Wq)  # [B, N, M]
        tau = self.prior.inverse_dynamics(qf, qdf, qddf) + kx @ self.alpha
        if not return_cov:
            return tau.reshape(*lead, n)
        kxx = vmap(lambda z, w: torque_kernel(lambda a, b: self._kL(h, a, b), z, w, z, w))(Z, Wq)
        v = torch.linalg.solve_triangular(self.chol, kx.transpose(-1, -2), upper=False)  # [B, M, N]
        cov = kxx - v.transpose(-1, -2) @ v
        return tau.reshape(*lead, n), cov.reshape(*lead, n, n)

    def forward_dynamics(self, q: Tensor, qd: Tensor, u: Tensor) -> Tensor:
        """L-GP dynamics of eq. (43): ``qdd = M_hat^{-1} (u - C_hat qd - g_hat)``, flat ``[B, N]``.

        Solved by LU, so it is defined wherever M_hat is invertible; the losslessness identity
        ``dE_hat/dt = qd^T u`` holds there. Corollary 2's domain Xi additionally needs M_hat > 0
        (check with :meth:`min_eig_on_grid` / :meth:`pd_lower_bound`). Raises ValueError where
        M_hat is singular.
        """
        M, c, g = self.dynamics_terms(q, qd)
        out = torch.linalg.solve_ex(M, (u - c - g).unsqueeze(-1))
        if bool((out.info != 0).any()) or not torch.isfinite(out.result).all():
            raise ValueError("M_hat(q) is singular here: the L-GP dynamics (43) are undefined")
        return out.result.squeeze(-1)

    # ------------------------------------------------------------------ Theorem 1
    @torch.no_grad()
    def pd_lower_bound(self, q: Tensor, alpha: Tensor | None = None) -> Tensor:
        """Deterministic lower bound on ``lambda_N(M_hat(q))`` (Theorem 1 / eq. (38) with (35)):

        ``lambda_N(M_hat) >= lambda_N(M_0) + sum_i lambda_N(1/2 (N_1i + N_1i^T))`` (Weyl), so
        ``{q : bound > 0}`` is a certified positive-definiteness domain and
        ``delta_1(q) <= Pr{bound <= 0}``. ``q [..., N] -> [...]``. ``alpha`` optionally replaces the
        torque part of the posterior weights (``[D, N]``), for Monte-Carlo use.
        """
        self._require_data()
        q = self._check_points("q", q)
        qf, lead = self._flat(q, self.dof)
        f = self._fast
        assert f is not None
        a = f["a"] if alpha is None else alpha
        S, lamT = self.S_T, f["lamT"]
        W = torch.stack(
            [S * (a.unsqueeze(-1) * self.Qdd.unsqueeze(-2)), S * (a.unsqueeze(-1) * self.Qd.unsqueeze(-2)), f["W"][:, 2]], 1
        )
        d = self.Q.unsqueeze(0) - qf.unsqueeze(1)
        e = torch.exp(-(d * d * lamT).sum(-1))
        phi = (d * f["lam_qd"]).sum(-1)
        psi = (d * (lamT * a)).sum(-1)
        coef = torch.stack([e, -2.0 * e * phi, e * psi], -1)
        Ni = torch.einsum("bdk,dkxy->bdxy", coef, W)
        Hi = 0.5 * (Ni + Ni.transpose(-1, -2))
        lb = torch.linalg.eigvalsh(self.prior.inertia(qf))[..., 0] + torch.linalg.eigvalsh(Hi)[..., 0].sum(-1)
        return lb.reshape(lead)

    @torch.no_grad()
    def pd_violation_probability(self, q: Tensor, n_samples: int = 200, generator: torch.Generator | None = None) -> Tensor:
        """Monte-Carlo estimate of the Theorem 1 bound ``Pr{lambda_N(M_0) + sum_i lambda_N(H_1i) <= 0}``.

        The data randomness is resampled as ``y^(s) = tau_hat(X) + eps^(s)``,
        ``eps^(s) ~ N(0, Sigma)`` (eq. (20)); the posterior weights are linear in y.
        ``q [..., N] -> [...]`` in [0, 1].
        """
        self._require_data()
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        q = self._check_points("q", q)
        n = self.dof
        m0 = n + 1 if self.gravity_on else 0
        Ln = torch.linalg.cholesky(self.input_noise_covariance(self.Q, self.Qd, self.Qdd))  # [D, N, N]
        mean_tau = self.predict_torque(self.Q, self.Qd, self.Qdd)
        my = self.prior.inverse_dynamics(self.Q, self.Qd, self.Qdd)
        count = torch.zeros(q.shape[:-1], dtype=q.dtype, device=q.device)
        for _ in range(n_samples):
            eps = torch.randn(self.Q.shape, generator=generator, dtype=q.dtype, device=q.device)
            ys = mean_tau + (Ln @ eps.unsqueeze(-1)).squeeze(-1)
            r = torch.cat([torch.zeros(m0, dtype=q.dtype, device=q.device), (ys - my).reshape(-1)])
            al = torch.cholesky_solve(r.unsqueeze(-1), self.chol).squeeze(-1)[m0:].reshape(-1, n)
            count += (self.pd_lower_bound(q, al) <= 0).to(q.dtype)
        return count / n_samples

    def _inertia_for_weights(self, q: Tensor, a: Tensor) -> Tensor:
        """``M_hat(q)`` for torque posterior weights ``a [S, D, N]`` (eqs. (26)-(27), linear in ``a``):
        ``q [B, N]`` -> ``[B, S, N, N]``."""
        f = self._fast
        assert f is not None
        S, lamT = self.S_T, f["lamT"]
        d = self.Q.unsqueeze(0) - q.unsqueeze(1)  # [B, D, N]
        e = torch.exp(-(d * d * lamT).sum(-1))  # [B, D]
        phi = (d * f["lam_qd"]).sum(-1)
        psi = torch.einsum("bdn,sdn->bsd", d * lamT, a)
        A = torch.einsum("bd,sdx,dy->bsxy", e, a, self.Qdd)  # e S o (dx qdd^T)
        A = A - torch.einsum("bd,sdx,dy->bsxy", 2.0 * e * phi, a, self.Qd)  # - 2 e phi S o (dx qd^T)
        A = A + torch.einsum("bsd,dx,dy->bsxy", e.unsqueeze(1) * psi, self.Qd, self.Qd)  # e psi S o (qd qd^T)
        A = S * A
        return self.prior.inertia(q).unsqueeze(1) + 0.5 * (A + A.transpose(-1, -2))

    def _weights_for_targets(self, Y: Tensor) -> Tensor:
        """Torque posterior weights ``[S, D, N]`` for measured torques ``Y [S, D, N]`` (same inputs,
        hyperparameters and factor): ``K^{-1} [0; y - m_y]`` (eqs. (19)-(20))."""
        n = self.dof
        m0 = n + 1 if self.gravity_on else 0
        my = self.prior.inverse_dynamics(self.Q, self.Qd, self.Qdd)
        r = (Y - my).reshape(Y.shape[0], -1)
        r = torch.cat([torch.zeros(Y.shape[0], m0, dtype=Y.dtype, device=Y.device), r], -1)
        al = torch.cholesky_solve(r.T, self.chol).T
        return al[:, m0:].reshape(Y.shape[0], -1, n)

    @torch.no_grad()
    def data_predictive(self) -> tuple[Tensor, Tensor]:
        """Posterior predictive of the torque measurements at the training inputs (eqs. (19)-(20)):
        mean ``tau_hat(X)`` ``[D N]`` and covariance ``Sigma + K_f - K_f K^{-1} K_f`` ``[D N, D N]``
        (latent posterior conditioned on the data and gamma_0 = 0, plus the noise of eq. (20))."""
        self._require_data()
        m0 = self.dof + 1 if self.gravity_on else 0
        Z, Wd = self._stacked()
        Kf = self._kernel_matrix(Z, Wd, True)
        Sn = self._noise_matrix(self.Q, self.Qd)
        V = torch.linalg.solve_triangular(self.chol, Kf[:, m0:], upper=False)
        cov = Sn[m0:, m0:] + Kf[m0:, m0:] - V.T @ V
        mean = self.predict_torque(self.Q, self.Qd, self.Qdd).reshape(-1)
        return mean, 0.5 * (cov + cov.T)

    @torch.no_grad()
    @scoped()
    def pd_probability(
        self, q: Tensor, n_samples: int = 200, generator: torch.Generator | None = None, chunk: int = 1024
    ) -> tuple[float, Tensor]:
        """Monte-Carlo estimate of Theorem 1's ``Pr{M_hat(q) > 0} = 1 - delta_1(q)`` (eq. (36)).

        The randomness of M_hat is that of the data (the random vector beta of eqs. (33)-(35)): data
        sets are drawn from the posterior predictive at the training inputs,
        ``y^(s) ~ N(tau_hat(X), Sigma + K_f - K_f K^{-1} K_f)`` (latent posterior of eq. (19) plus the
        noise of eq. (20), conditioned on gamma_0 = 0), and ``M_hat^(s)`` is recomputed from each
        (it is linear in y). Returns ``(joint, pointwise)``: the fraction of draws whose ``M_hat`` is
        positive definite at *every* point of ``q [..., N]`` (a float), and the per-point
        fraction ``[...]``.
        """
        self._require_data()
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        q = self._check_points("q", q)
        qf, lead = self._flat(q, self.dof)
        n = self.dof
        mean, cov = self.data_predictive()
        Lc = self._cholesky(cov)
        eps = torch.randn(n_samples, mean.shape[0], generator=generator, dtype=q.dtype, device=q.device)
        Ys = (mean + eps @ Lc.T).reshape(n_samples, -1, n)
        a = self._weights_for_targets(Ys)
        pd = torch.cat([torch.linalg.eigvalsh(self._inertia_for_weights(c, a))[..., 0] > 0 for c in qf.split(chunk)])  # [B, S]
        joint = float(pd.all(0).to(q.dtype).mean())
        return joint, pd.to(q.dtype).mean(-1).reshape(lead)

    @torch.no_grad()
    @scoped()
    def min_eig_on_grid(self, lower: Sequence[float], upper: Sequence[float], n: int = 101) -> tuple[float, Tensor]:
        """Dense-grid check of ``lambda_min(M_hat)`` over the box ``[lower, upper]`` (``n`` points per axis).

        Returns ``(min over the grid, argmin q [N])``.
        """
        lo = torch.as_tensor(lower, dtype=self.raw_chol_T.dtype, device=self.raw_chol_T.device)
        hi = torch.as_tensor(upper, dtype=self.raw_chol_T.dtype, device=self.raw_chol_T.device)
        if lo.shape != (self.dof,) or hi.shape != (self.dof,) or not (hi > lo).all():
            raise ValueError(f"lower/upper must be length-{self.dof} with upper > lower")
        if n < 2:
            raise ValueError(f"n must be >= 2, got {n}")
        axes = [torch.linspace(float(a), float(b), n, dtype=lo.dtype, device=lo.device) for a, b in zip(lo, hi)]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, self.dof)
        ev = torch.cat([torch.linalg.eigvalsh(self.inertia(c))[:, 0] for c in grid.split(4096)])
        i = int(torch.argmin(ev))
        return float(ev[i]), grid[i]

    def extra_repr(self) -> str:
        return f"dof={self.dof}, gravity={self.gravity_on}, elastic={self.elastic_on}, data={self.num_data}"
