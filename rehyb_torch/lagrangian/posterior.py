"""Data, Gram matrix, Cholesky factor and posterior queries of the L-GP (mixed into :class:`LagrangianGP`).

Equation numbers refer to "Physically Consistent Learning of Conservative Lagrangian Systems with
Gaussian Processes" (Evangelisti & Hirche, CDC 2022). The Gram matrix of eqs. (19)-(21) is recombined
from the cached basis Grams of :mod:`rehyb_torch.lagrangian.kernels`. Two evaluation paths give the
same posterior (``method=``):

* ``"autograd"``: the cross-covariances of eqs. (19)-(21) by ``torch.func`` (jacrev / jvp / hessian,
  ``vmap`` over data points); M_hat is the Hessian of T_hat in qd, g_hat the gradient of V_hat. This
  is the reference.
* ``"analytic"`` (default, fast): the closed-form basis-matrix decomposition of Lemma 1,
  eqs. (26)-(27), and its q-derivative for C_hat, plus the closed form of V_hat, eq. (40)
  (:class:`~rehyb_torch.lagrangian.fast.FastPath`). The posterior weights are precomputed, so a
  torque query costs O(D N^3).
"""

from __future__ import annotations

import math
from typing import Any, Literal, Self

import torch
from torch import Tensor
from torch.func import hessian, jacrev, vmap

from rehyb_torch.gp.numerics import psd_cholesky
from rehyb_torch.lagrangian import kernels
from rehyb_torch.lagrangian.fast import FastPath
from rehyb_torch.lagrangian.noise import NoiseMixin
from rehyb_torch.lagrangian.operators import lagrangian_operator, torque_kernel
from rehyb_torch.lagrangian.priors import christoffel_coriolis
from rehyb_torch.threads import scoped

__all__ = ["PosteriorMixin", "Method"]

Method = Literal["analytic", "autograd"]



def _query_flops(model: Any, q: Any) -> float:
    """Work estimate of a torque query for :func:`rehyb_torch.threads.scoped`: about 4e3 flop per
    (query point, training point) of the analytic kernel rows, so single queries stay on one
    thread (a second one only forks) and batches of about 1,000 queries on 25 pairs get two."""
    try:
        n_q = max(int(q.numel()) // max(int(model.dof), 1), 1)
        n_d = max(int(model.num_data), 1)
    except (AttributeError, TypeError):
        return 0.0
    return 4e3 * n_q * n_d

class PosteriorMixin(NoiseMixin):
    """Conditioning on the data and the posterior M_hat, V_hat, g_hat, C_hat, tau_hat. Uses the host's
    (:class:`LagrangianGP`) parameters, buffers, hyperparameter properties and caches."""

    def _kernel_matrix(self, Z: Tensor, Wd: Tensor) -> Tensor:
        """Noise-free joint covariance of ``[gamma_0; y]`` (eqs. (19)-(21)), ``[M, M]``."""
        coefs, hs = kernels.kernel_basis(self._hyper())
        # the Gram basis depends only on the (fixed) metrics: rebuilt with gradients only while fit()
        # learns a lengthscale, otherwise cached per lengthscale value
        lengths_grad = self._fit_lengths and torch.is_grad_enabled()
        key = tuple(t.detach().clone() for t in (self.log_ls_T, self.log_ls_G, self.log_ls_U))
        B = None
        if not lengths_grad and self._basis_cache is not None:
            if all(torch.equal(x, y) for x, y in zip(self._basis_cache[0], key)):
                B = self._basis_cache[1]
        if B is None:
            hs_eval = hs
            if not lengths_grad:
                hs_eval = [h.detached() for h in hs]
            B = kernels.basis_grams(hs_eval, Z, Wd, self.gravity_on)
            if not lengths_grad:
                self._basis_cache = (key, B.detach())
        return torch.einsum("p,pij->ij", torch.stack(coefs), B)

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

    def _joint(self) -> tuple[Tensor, Tensor]:
        """Gram matrix with noise, ``[M, M]``, and residual ``[M]`` of the stored data."""
        Z, Wd = self._stacked()
        K = self._kernel_matrix(Z, Wd) + self._noise_matrix(self.Q, self.Qd)
        return K, self._residual()

    # ------------------------------------------------------------------ data / fitting
    @property
    def num_data(self) -> int:
        return int(self.Q.shape[0])

    def _check_points(self, name: str, x: Any) -> Tensor:
        ref = self.raw_chol_T
        t = torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
        if t.ndim < 1 or t.shape[-1] != self.dof:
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
    def set_data(self, q: Tensor, qd: Tensor, qdd: Tensor, tau: Tensor) -> Self:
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

    def _require_data(self) -> None:
        if self.num_data == 0 or self.alpha.numel() == 0:
            raise ValueError("model has no data: call set_data(q, qd, qdd, tau) first")

    @torch.no_grad()
    def _build_fast(self) -> None:
        """Query-independent tensors of the analytic path (eqs. (26)-(27), (40)), :class:`FastPath`."""
        grav = (self.lam_G, self.sigma_G2) if self.gravity_on else None
        self._fast = FastPath.build(self.alpha, self.Q, self.Qd, self.Qdd, self.S_T, self.lam_T, grav)

    def _fast_path(self) -> FastPath:
        f = self._fast
        assert f is not None  # built by refresh() and by loads whenever there are data
        return f

    def _use_fast(self, method: Method) -> bool:
        if method not in ("analytic", "autograd"):
            raise ValueError(f"method must be 'analytic' or 'autograd', got {method!r}")
        return method == "analytic" and not self.elastic_on

    def _obs_cov_T(self, h: kernels.KernelHypers, z: Tensor) -> Tensor:
        """Cov(T(z), obs) ``[M]`` (eq. (21b)); T is independent of gamma_0."""
        Z, Wd = self._stacked()
        n = self.dof
        c = vmap(lambda zj, wj: lagrangian_operator(lambda zb: kernels.k_T(h, z, zb), zj, wj))(Z, Wd).reshape(-1)
        if self.gravity_on:
            c = torch.cat([torch.zeros(n + 1, dtype=c.dtype, device=c.device), c])
        return c

    def _obs_cov_V(self, h: kernels.KernelHypers, q: Tensor) -> Tensor:
        """Cov(V(q), obs) ``[M]`` (eqs. (21a), (21c)); ``Cov(V, tau_j) = -L_j k_V(q, .)``."""
        Z, Wd = self._stacked()
        n = self.dof
        c = vmap(lambda zj, wj: -lagrangian_operator(lambda zb: kernels.k_V(h, q, zb[:n]), zj, wj))(Z, Wd).reshape(-1)
        if self.gravity_on:
            c = torch.cat([kernels.potential_gamma_cov(h, q), c])
        return c

    def _obs_cov_tau(self, h: kernels.KernelHypers, z: Tensor, w: Tensor) -> Tensor:
        """Cov(tau(z, w), obs) ``[N, M]`` (eq. (19) with an explicit test torque, Prop. 2)."""
        Z, Wd = self._stacked()
        n = self.dof
        K = vmap(lambda zj, wj: torque_kernel(lambda a, b: kernels.k_L(h, a, b), z, w, zj, wj))(Z, Wd)  # [D, N, N]
        K = K.permute(1, 0, 2).reshape(n, -1)
        if self.gravity_on:
            K = torch.cat([kernels.torque_gamma_cov(h, z, w), K], 1)
        return K

    def _T_hat_single(self, q: Tensor, qd: Tensor) -> Tensor:
        h = self._hyper()
        z = torch.cat([q, qd])
        return (0.5 * qd) @ self.prior.inertia(q) @ qd + self._obs_cov_T(h, z) @ self.alpha

    def _V_hat_single(self, q: Tensor) -> Tensor:
        h = self._hyper()
        return self.prior.potential(q) + self._obs_cov_V(h, q) @ self.alpha

    # ------------------------------------------------------------------ posterior quantities
    @staticmethod
    def _flat(x: Tensor, n: int) -> tuple[Tensor, torch.Size]:
        return x.reshape(-1, n), x.shape[:-1]

    def _query(self, q: Any) -> tuple[Tensor, torch.Size]:
        """Checked query positions ``[..., N]`` flattened to ``[B, N]``, and the leading shape."""
        self._require_data()
        return self._flat(self._check_points("q", q), self.dof)

    def inertia(self, q: Tensor, method: Method = "analytic") -> Tensor:
        """M_hat(q), eq. (26) for k = 1: ``[..., N] -> [..., N, N]`` (symmetric)."""
        qf, lead = self._query(q)
        if self._use_fast(method):
            dM, _ = self._fast_path().inertia(qf, False)
            M = self.prior.inertia(qf) + dM
        else:
            zeros = torch.zeros(self.dof, dtype=qf.dtype, device=qf.device)
            M = vmap(lambda qq: hessian(lambda v: self._T_hat_single(qq, v))(zeros))(qf)
        return M.reshape(*lead, self.dof, self.dof)

    def inertia_grad(self, q: Tensor, method: Method = "analytic") -> Tensor:
        """``dM_hat[..., c, a, b] = d M_hat_ab / d q_c``: ``[..., N] -> [..., N, N, N]``."""
        qf, lead = self._query(q)
        n = self.dof
        if self._use_fast(method):
            _, dd = self._fast_path().inertia(qf, True)
            out = self.prior.inertia_grad(qf) + dd
        else:
            zeros = torch.zeros(n, dtype=qf.dtype, device=qf.device)
            Mf = lambda qq: hessian(lambda v: self._T_hat_single(qq, v))(zeros)  # noqa: E731
            out = vmap(jacrev(Mf))(qf).permute(0, 3, 1, 2)
        return out.reshape(*lead, n, n, n).to(qf.dtype)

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
        qf, lead = self._query(q)
        if self._use_fast(method):
            V = self.prior.potential(qf) + self._fast_path().potential(qf, False)[0]
        else:
            V = vmap(self._V_hat_single)(qf)
        return V.reshape(lead)

    def gravity(self, q: Tensor, method: Method = "analytic") -> Tensor:
        """g_hat = grad V_hat (Prop. 2): ``[..., N] -> [..., N]``."""
        qf, lead = self._query(q)
        if self._use_fast(method):
            g = self.prior.gravity(qf) + self._fast_path().potential(qf, True)[1]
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
        dM, ddM = self._fast_path().inertia(q, True)
        assert ddM is not None
        M = self.prior.inertia(q) + dM
        # Delta c_a = sum_cb dM[c,a,b] qd_c qd_b - 1/2 sum_xy dM[a,x,y] qd_x qd_y
        c = torch.einsum("bcxy,bc,by->bx", ddM, qd, qd) - 0.5 * torch.einsum("baxy,bx,by->ba", ddM, qd, qd)
        c = c + (self.prior.coriolis(q, qd) @ qd.unsqueeze(-1)).squeeze(-1)
        g = self.prior.gravity(q) + self._fast_path().potential(q, True)[1]
        return M, c, g

    @scoped(lambda self, q, *args, **kwargs: _query_flops(self, q))
    def predict_torque(self, q: Tensor, qd: Tensor, qdd: Tensor, method: Method = "analytic",
                       return_cov: bool = False) -> Tensor | tuple[Tensor, Tensor]:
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
            tau = self.prior.inverse_dynamics(qf, qdf, qddf) + self._fast_path().torque(qf, qdf, qddf)
            return tau.reshape(*lead, n)
        h = self._hyper()
        Z = torch.cat([qf, qdf], -1)
        Wq = torch.cat([qdf, qddf], -1)
        kx = vmap(lambda z, w: self._obs_cov_tau(h, z, w))(Z, Wq)  # [B, N, M]
        tau = self.prior.inverse_dynamics(qf, qdf, qddf) + kx @ self.alpha
        if not return_cov:
            return tau.reshape(*lead, n)
        kxx = vmap(lambda z, w: torque_kernel(lambda a, b: kernels.k_L(h, a, b), z, w, z, w))(Z, Wq)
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

