"""L-GP kernels and the Lagrangian operator (paper 4 eqs. (13)-(21)) against independent oracles:
a hand-derived closed form (N = 1), central finite differences, the closed-form two-link dynamics,
and the kernel-implied inertia covariance for the noise model (eq. (23))."""

from __future__ import annotations

import math

import torch
from torch.func import hessian, vmap

from rehyb_torch.dynamics import PlanarTwoLink, PlanarTwoLinkParams
from rehyb_torch.lagrangian import (
    LagrangianGP,
    TwoLinkPrior,
    gravity_kernel,
    kinetic_kernel,
    lagrangian_operator,
    torque_kernel,
)
from rehyb_torch.lagrangian.kernels import equilibrium_cov, potential_gamma_cov

DT = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_operator_on_true_lagrangian_gives_two_link_inverse_dynamics() -> None:
    """eq. (17) applied to L = T - V of the closed-form arm reproduces M qdd + C qd + g (eq. (2))."""
    arm = PlanarTwoLink(PlanarTwoLinkParams.uniform_rods(m=1.3, l=0.8, g=9.81, gravity="x"))
    g = _gen(1)
    for _ in range(5):
        q, qd, qdd = (torch.randn(2, generator=g) for _ in range(3))
        z, w = torch.cat([q, qd]), torch.cat([qd, qdd])
        L = lambda zz: arm.kinetic_energy(zz[:2], zz[2:]) - arm.potential(zz[:2])  # noqa: E731
        tau = lagrangian_operator(L, z, w)
        torch.testing.assert_close(tau, arm.inverse_dynamics(q, qd, qdd), rtol=1e-12, atol=1e-12)


def test_torque_kernel_closed_form_one_dof() -> None:
    """Hand-derived K_tau for N = 1 (kinetic + gravitational parts) equals the torch.func kernel.

    k_T = s/4 qd^2 qd'^2 exp(-l d^2):  K = s e [qd_j^2 (l d x_i - l^2 d^2 v_i^2 + l v_i^2 / 2) + x_j (x_i - l d v_i^2)]
    k_G = sg exp(-lg d^2 / 2):         K = sg exp(-lg d^2 / 2) lg (1 - lg d^2)       (d = q_i - q_j)
    """
    s, lam, sg, lg = 1.7, 0.6, 2.3, 0.8
    S, lamv, lgv = torch.tensor([[s]]), torch.tensor([lam]), torch.tensor([lg])
    k = lambda a, b: kinetic_kernel(a, b, S, lamv) + gravity_kernel(a[:1], b[:1], torch.tensor(sg), lgv)  # noqa: E731
    g = _gen(2)
    for _ in range(6):
        qi, vi, xi, qj, vj, xj = torch.randn(6, generator=g).tolist()
        zi, wi = torch.tensor([qi, vi]), torch.tensor([vi, xi])
        zj, wj = torch.tensor([qj, vj]), torch.tensor([vj, xj])
        d = qi - qj
        e = math.exp(-lam * d * d)
        kt = s * e * (vj**2 * (lam * d * xi - lam**2 * d * d * vi**2 + 0.5 * lam * vi**2) + xj * (xi - lam * d * vi**2))
        kg = sg * math.exp(-0.5 * lg * d * d) * lg * (1 - lg * d * d)
        K = torque_kernel(k, zi, wi, zj, wj)
        assert K.shape == (1, 1)
        assert abs(float(K) - (kt + kg)) < 1e-12 * max(1.0, abs(kt + kg))


def _fd_operator(f, z: torch.Tensor, w: torch.Tensor, h: float = 1e-4) -> torch.Tensor:
    """Finite-difference eq. (17): d/dt grad_qd f along w minus grad_q f (central differences)."""
    n = z.shape[0] // 2
    eye = torch.eye(2 * n)

    def grad(zz: torch.Tensor) -> torch.Tensor:
        return torch.stack([(f(zz + h * eye[k]) - f(zz - h * eye[k])) / (2 * h) for k in range(2 * n)], -1)

    ddt = (grad(z + h * w) - grad(z - h * w)) / (2 * h)
    return ddt[..., n:] - grad(z)[..., :n]


def test_torque_kernel_matches_finite_differences() -> None:
    """Both operator applications of eq. (18) checked by central differences (two-link, N = 2)."""
    S = torch.tensor([[1.2, 0.4], [0.4, 0.9]])
    lam = torch.tensor([0.5, 0.3])
    k = lambda a, b: kinetic_kernel(a, b, S, lam) + gravity_kernel(a[:2], b[:2], torch.tensor(1.5), lam)  # noqa: E731
    g = _gen(3)
    zi, wi, zj, wj = (torch.randn(4, generator=g) for _ in range(4))
    # inner operator (second argument) by FD on the raw kernel
    inner_ad = lagrangian_operator(lambda zb: k(zi, zb), zj, wj)
    inner_fd = _fd_operator(lambda zb: k(zi, zb), zj, wj)
    torch.testing.assert_close(inner_ad, inner_fd, rtol=1e-6, atol=1e-7)
    # outer operator by FD applied to the autograd inner covariance
    K_ad = torque_kernel(k, zi, wi, zj, wj)
    K_fd = _fd_operator(lambda za: lagrangian_operator(lambda zb: k(za, zb), zj, wj), zi, wi).T
    torch.testing.assert_close(K_ad, K_fd, rtol=1e-6, atol=1e-7)
    # symmetry of the matrix kernel: K(x, x') = K(x', x)^T
    torch.testing.assert_close(K_ad, torque_kernel(k, zj, wj, zi, wi).T, rtol=1e-12, atol=1e-12)


def test_torque_gram_is_psd_and_kinetic_kernel_needs_nonneg_entries() -> None:
    """The Gram of eq. (20) (noise-free) is PSD for element-wise non-negative S = Sigma_f^T Sigma_f;
    a PSD S with a negative entry gives an indefinite kinetic kernel (why Sigma_f has positive entries)."""
    g = _gen(4)
    Z, W = torch.randn(12, 4, generator=g), torch.randn(12, 4, generator=g)

    def gram(S: torch.Tensor) -> torch.Tensor:
        lam = torch.tensor([0.4, 0.4])
        k = lambda a, b: kinetic_kernel(a, b, S, lam)  # noqa: E731
        K = vmap(vmap(lambda z1, w1, z2, w2: torque_kernel(k, z1, w1, z2, w2), (None, None, 0, 0)), (0, 0, None, None))(Z, W, Z, W)
        return K.permute(0, 2, 1, 3).reshape(24, 24)

    U = torch.tensor([[1.0, 0.7], [0.0, 0.5]])
    ev = torch.linalg.eigvalsh(gram(U.T @ U))
    assert ev.min() > -1e-9 * ev.max()
    # kernel on qd only: Gram of 1/4 (qd o qd')^T S (qd o qd') with S PSD but S_12 < 0
    S_bad = torch.tensor([[1.0, -0.9], [-0.9, 1.0]])
    V = torch.randn(10, 2, generator=g)
    A = V[:, None, :] * V[None, :, :]
    Kq = 0.25 * torch.einsum("ijn,nm,ijm->ij", A, S_bad, A)
    assert torch.linalg.eigvalsh(Kq).min() < -1e-3


def test_noise_compensation_exact_matches_kernel_implied_inertia_covariance() -> None:
    """eq. (23), "exact" variant: Var[M(q) alpha] with Cov(M_ab, M_cd) taken from the 4th qd-derivative
    of k_T (torch.func), computed independently here."""
    prior = TwoLinkPrior.paper_nominal()
    sa = torch.tensor([0.3, 0.2])
    m = LagrangianGP(2, prior, chol_T=torch.tensor([[1.1, 0.6], [0.0, 0.8]]), accel_noise_std=sa, noise_compensation="exact", torque_noise_std=0.1)
    S, lam = m.S_T.detach(), m.lam_T.detach()
    q = torch.tensor([0.3, -0.7])
    z0 = torch.cat([q, torch.zeros(2)])
    # Cov(M_ab, M_cd) = d^2/dqd_a dqd_b d^2/dqd'_c dqd'_d k_T at (q, q)
    k4 = hessian(lambda v1: hessian(lambda v2: kinetic_kernel(torch.cat([q, v1]), torch.cat([q, v2]), S, lam))(z0[2:]))(z0[2:])
    cov = k4  # [a, b, c, d]
    Sa = torch.diag(sa**2)
    M0 = prior.inertia(q)
    expected = M0 @ Sa @ M0 + torch.einsum("abcd,bd->ac", cov, Sa) + torch.diag(torch.tensor([0.01, 0.01]))
    got = m.input_noise_covariance(q[None], torch.zeros(1, 2))[0].detach()
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-12)
    # the paper's verbatim formula differs only in the GP part and is returned with "paper"
    m.noise_compensation = "paper"
    got_p = m.input_noise_covariance(q[None], torch.zeros(1, 2))[0].detach()
    paper = M0 @ Sa @ M0 + torch.diag(S @ sa**2) + torch.diag(torch.tensor([0.01, 0.01]))
    torch.testing.assert_close(got_p, paper, rtol=1e-10, atol=1e-12)


def test_equilibrium_covariance_closed_form() -> None:
    """K_0 of eq. (19) for the metric gravity kernel is sigma_G^2 diag(1, Lambda_G) (proof of Thm. 2)."""
    m = LagrangianGP(2, gravity_std=1.7, gravity_lengthscale=[1.6, 2.7])
    K0 = equilibrium_cov(m._hyper(), 2, torch.zeros(1)).detach()
    expected = 1.7**2 * torch.diag(torch.tensor([1.0, 1 / 1.6**2, 1 / 2.7**2]))
    torch.testing.assert_close(K0, expected, rtol=1e-12, atol=1e-14)
    # cross-covariance Cov(V(q), gamma_0) = [k(q, 0), Lambda_G q k(q, 0)] (eq. (21a))
    q = torch.tensor([0.4, -0.2])
    c = potential_gamma_cov(m._hyper(), q).detach()
    k0 = 1.7**2 * math.exp(-0.5 * (0.4**2 / 1.6**2 + 0.2**2 / 2.7**2))
    torch.testing.assert_close(c, torch.tensor([k0, 0.4 / 1.6**2 * k0, -0.2 / 2.7**2 * k0]), rtol=1e-12, atol=1e-14)
