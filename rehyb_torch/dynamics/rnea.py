"""Differentiable batched recursive rigid-body algorithms in torch (RNEA, CRBA) for any MJCF tree.

The model ``H(q) qdd + C(q, qd) qd + g(q) = u`` of paper 1 eq. (1) (inverse dynamics: eq. (11))
is computed with Featherstone's algorithms written in *world (Pluecker) coordinates*, where the
spatial quantities of all links share one frame (the world origin):

* forward kinematics: the only sequential loop, ``T_i = T_parent T_fix,i J_i(q_i)`` (4x4, Rodrigues);
* motion axis of joint i: ``S_i = (z_i, o_i x z_i)`` (hinge) or ``(0, z_i)`` (slide);
* RNEA forward pass ``v_i = v_parent + S_i qd_i``,
  ``a_i = a_parent + S_i qdd_i + v_i x S_i qd_i`` with ``a_0 = (0, -gravity)``; in world
  coordinates these recursions are prefix sums along the tree, i.e. one product with the
  ancestor matrix ``A[i, j] = 1`` if ``j`` is ``i`` or an ancestor of ``i``;
* body forces ``f_i = I_i a_i + v_i x* I_i v_i`` and the backward pass
  ``F_j = sum_{i in subtree(j)} f_i`` (a product with ``A^T``), ``tau_j = S_j . F_j``
  (+ rotor ``armature * qdd``);
* CRBA: the force ``F_j = I^c_j S_j`` of the composite body ``subtree(j)`` moving with ``S_j``, and
  ``H_ij = S_i . F_j`` for ``i`` an ancestor of (or equal to) ``j``, mirrored;
* ``g(q)`` = RNEA(q, 0, 0), ``C(q, qd) qd + g`` = RNEA(q, qd, 0);
* the Christoffel matrix ``C(q, qd)`` by polarisation of ``Q(x) = C(q, x) x`` (one batched RNEA over
  ``2 d`` velocities, exact, see :mod:`rehyb_torch.dynamics.fast`), and the Christoffel symbols
  ``c_ijk = 1/2 (dH_ij/dq_k + dH_ik/dq_j - dH_jk/dq_i)`` by forward-mode autograd of the CRBA (``christoffel``).

Spatial inertias as point masses: the inertia of each link (mass ``m``, CoM ``c``, rotational
inertia ``I_c`` about the CoM) is represented *exactly* by four points of mass ``m / 4`` at
``c + L e_k / sqrt(m)``, with ``L L^T = tr(I_c)/2 1 - I_c`` (the second moment about the CoM) and
``e_k`` the vertices of a regular tetrahedron (``sum e_k = 0``, ``sum e_k e_k^T = 4 I``): same mass,
first and second moments, hence the same spatial inertia. A link's spatial force is then
``sum_k (x_k x f_k, f_k)`` with ``f_k = m/4 * (a_O + alpha x x_k + w x (v_O + w x x_k))``, the
Newton force of each point for the link twist ``(w, v_O)`` and spatial acceleration
``(alpha, a_O)``; this needs no world inertia matrices and few tensor operations.

Everything is plain differentiable torch (autograd to any order; checked by
``torch.autograd.gradcheck``).

Shapes: ``q``, ``qd``, ``qdd``, ``u`` are ``[..., d]``; ``H``, ``C`` are ``[..., d, d]``. Joint
order is MuJoCo's dof order.
"""

from __future__ import annotations

import math
import os
from types import SimpleNamespace

import numpy as np
import torch
from torch import Tensor, nn

from rehyb_torch.dynamics.tree import LinkTree, load_mj_model

__all__ = ["RigidBodyDynamics"]


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Cross product of ``[..., 3]`` vectors, broadcasting leading dims."""
    if a.dim() != b.dim():
        a, b = torch.broadcast_tensors(a, b)
    return torch.linalg.cross(a, b, dim=-1)


class RigidBodyDynamics(nn.Module):
    """Batched, differentiable RNEA/CRBA dynamics of an MJCF kinematic tree (module docstring).

    Args:
        xml: MJCF file path or MJCF text (hinge/slide joints, any tree, joint anchors, several
            joints per body, armature; no passive joint forces).
        dtype, device: of the buffers (float64 recommended).

    Buffers (``n = d`` links): ``T_fix, T_sin, T_cos, T_slide [n, 4, 4]`` (the link transform at
    ``q`` is ``T_fix + sin(q) T_sin + (1 - cos(q)) T_cos + q T_slide``, Rodrigues' formula;
    ``T_fix_cos = T_fix + T_cos`` and ``T_cos_neg = -T_cos`` are the same in the form evaluated),
    ``axis, com_local [n, 3]`` (link frame), ``cols [n, 4, 5]`` (homogeneous link-frame columns: the
    joint axis and the four inertia points), ``anc, ancT [n, n]`` (ancestor-or-self matrix and its transpose),
    ``rev [n]`` (1 hinge, 0 slide), ``mass [n]``, ``mu [n, 1, 1]`` (point masses ``m / 4``),
    ``mu_sub [n, n, 1, 1]`` (``ancT * mu``), ``inertia_local [n, 3, 3]`` (about the CoM, link axes),
    ``armature [n]``, ``gravity_vec [3]``, ``g6 [6]`` (spatial gravity), ``offdiag [n, n]``.
    """

    def __init__(self, xml: str | os.PathLike, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        m = load_mj_model(xml)
        tree = LinkTree.from_mujoco(m)
        self.tree = tree
        self.xml = xml if isinstance(xml, str) and "<mujoco" in xml else os.fspath(xml)
        self.dof = n = tree.dof
        self.joint_names = list(tree.names)
        self.parent: list[int] = [int(p) for p in tree.parent]
        self.constant_inertia = bool(not tree.revolute.any())
        """True for chains of slide joints only: then H is constant, C = 0 and g is constant."""
        self._all_rev = bool(tree.revolute.all())
        self._has_arm = bool(np.any(tree.armature != 0.0))
        a = tree.axis
        K = np.zeros((n, 3, 3))
        K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
        K = K - K.transpose(0, 2, 1)
        rev = tree.revolute.astype(np.float64)
        T_fix = np.zeros((n, 4, 4))
        T_fix[:, :3, :3], T_fix[:, :3, 3], T_fix[:, 3, 3] = tree.R_fix, tree.p_fix, 1.0
        T_sin, T_cos, T_slide = np.zeros((n, 4, 4)), np.zeros((n, 4, 4)), np.zeros((n, 4, 4))
        T_sin[:, :3, :3] = rev[:, None, None] * (tree.R_fix @ K)
        T_cos[:, :3, :3] = rev[:, None, None] * (tree.R_fix @ K @ K)
        T_slide[:, :3, 3] = (1.0 - rev)[:, None] * np.einsum("nij,nj->ni", tree.R_fix, a)
        cols = np.zeros((n, 4, 5))  # homogeneous link-frame columns: joint axis, then the four points
        cols[:, :3, 0] = a
        cols[:, 3, 1:] = 1.0
        tet = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])
        for i in range(n):
            if tree.mass[i] <= 0.0:
                continue
            Ic = tree.inertia[i]
            second = 0.5 * np.trace(Ic) * np.eye(3) - Ic  # sum over the body of m r r^T about the CoM
            lam, U = np.linalg.eigh(second)
            if lam.min() < -1e-9 * max(np.trace(Ic), 1e-300):
                raise ValueError(f"xml: link {tree.names[i]!r} has a non-physical inertia (triangle inequality)")
            L = U * np.sqrt(np.clip(lam, 0.0, None))
            cols[i, :3, 1:] = tree.com[i][:, None] + (L @ tet.T) / np.sqrt(tree.mass[i])
        A = tree.ancestors()
        kw = {"dtype": dtype, "device": device}
        for name, val in (("T_fix", T_fix), ("T_sin", T_sin), ("T_cos", T_cos), ("T_slide", T_slide), ("axis", a),
                          ("T_fix_cos", T_fix + T_cos), ("T_cos_neg", -T_cos),
                          ("com_local", tree.com), ("cols", cols), ("mu", (tree.mass / 4.0)[:, None, None]),
                          ("anc", A), ("ancT", A.T.copy()), ("rev", rev), ("mass", tree.mass),
                          ("inertia_local", tree.inertia), ("armature", tree.armature), ("gravity_vec", tree.gravity),
                          ("g6", np.r_[np.zeros(3), tree.gravity]), ("offdiag", 1.0 - np.eye(n)),
                          ("mu_sub", A.T[:, :, None, None] * (tree.mass / 4.0)[None, :, None, None])):
            self.register_buffer(name, torch.tensor(val, **kw))
        self._refresh()

    def _refresh(self) -> None:
        """Plain references to the buffers for the hot paths (a Module buffer lookup costs ~0.6 us)."""
        self._b = SimpleNamespace(**dict(self.named_buffers(recurse=False)))
        self._dtype, self._device = self.mass.dtype, self.mass.device

    def _apply(self, fn, recurse: bool = True):  # type: ignore[no-untyped-def]  # keep the references in sync
        super()._apply(fn, recurse)
        self._refresh()
        return self

    @classmethod
    def from_xml_path(cls, path: str | os.PathLike, dtype: torch.dtype = torch.float64,
                      device: torch.device | str | None = None) -> RigidBodyDynamics:
        """Build from an MJCF file (mirrors ``ChainDynamics.from_xml_path``)."""
        return cls(os.fspath(path), dtype=dtype, device=device)

    # ------------------------------------------------------------------ checks
    def _arg(self, name: str, t: Tensor) -> Tensor:
        """Type/shape check and cast (finiteness is checked on the result, see :meth:`_finite`)."""
        if not isinstance(t, Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape [..., {self.dof}]")  # noqa: TRY004
        if t.shape[-1:] != (self.dof,):
            raise ValueError(f"{name} must have shape [..., {self.dof}], got {tuple(t.shape)}")
        if t.dtype != self._dtype or t.device != self._device:
            t = t.to(dtype=self._dtype, device=self._device)
        return t

    def _check(self, name: str, t: Tensor) -> Tensor:
        t = self._arg(name, t)
        if not bool(torch.isfinite(t.detach()).all()):
            raise ValueError(f"{name} must be finite (got NaN or inf)")
        return t

    @staticmethod
    def _finite(out: Tensor, **inputs: Tensor | None) -> Tensor:
        """NaN/inf in an input propagates to the result: one check on ``out``, then name the culprit."""
        if math.isfinite(float(out.detach().sum())):  # NaN/inf anywhere makes the sum non-finite
            return out
        for name, t in inputs.items():
            if t is not None and not bool(torch.isfinite(t.detach()).all()):
                raise ValueError(f"{name} must be finite (got NaN or inf)")
        raise ValueError("the result is not finite (overflow); check the magnitude of the inputs")

    # ------------------------------------------------------------------ kinematics
    def _kinematics(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """Forward kinematics: ``q [..., n] ->`` motion axes ``S [..., n, 6]`` (angular, linear at the
        world origin) and the world positions ``X [..., n, 4, 3]`` of each link's four inertia points."""
        b = self._b
        batch, n = q.shape[:-1], self.dof
        qf = q.reshape(-1, n)
        th = qf if self._all_rev else qf * b.rev
        # T_fix + sin T_sin + (1 - cos) T_cos, written as (T_fix + T_cos) + sin T_sin - cos T_cos
        Tl = torch.addcmul(torch.addcmul(b.T_fix_cos, torch.sin(th).view(-1, n, 1, 1), b.T_sin),
                           torch.cos(th).view(-1, n, 1, 1), b.T_cos_neg)
        if not self._all_rev:
            Tl = Tl + qf.view(-1, n, 1, 1) * b.T_slide
        Tls = Tl.unbind(1)
        Ts: list[Tensor] = []
        for i, p in enumerate(self.parent):  # the only sequential loop
            Ts.append(Tls[i] if p < 0 else torch.bmm(Ts[p], Tls[i]))
        T = torch.stack(Ts, 1)  # [B, n, 4, 4] world link frames
        Y = T[..., :3, :] @ b.cols  # [B, n, 3, 5]: R a, world points
        z, o = Y[..., 0], T[..., :3, 3]
        X = Y[..., 1:].transpose(-1, -2)  # [B, n, 4, 3] world positions of the four points
        Sv = _cross(o, z)
        S = torch.cat([z, Sv], -1) if self._all_rev else torch.cat([z * b.rev.unsqueeze(-1), torch.where(
            b.rev.unsqueeze(-1) > 0, Sv, z)], -1)
        if len(batch) != 1:
            S, X = S.reshape(*batch, n, 6), X.reshape(*batch, n, 4, 3)
        return S, X

    def _rnea(self, kin: tuple[Tensor, ...], qd: Tensor | None, qdd: Tensor | None, gravity: bool = True) -> Tensor:
        """RNEA on precomputed kinematics (broadcast over leading dims): ``tau [..., n]``."""
        b = self._b
        S, X = kin
        acc = None
        if qd is not None:
            jS = S * qd.unsqueeze(-1)  # S_i qd_i
            v6 = b.anc @ jS  # v_i = sum over ancestors
            vw, vv = v6[..., :3], v6[..., 3:]
            jS2 = jS.unflatten(-1, (2, 3))
            Xc = _cross(vw.unsqueeze(-2), jS2)  # v_i x S_i qd_i = (vw x jw, vw x jv + vv x jw)
            Xc[..., 1, :] += _cross(vv, jS2[..., 0, :])
            acc = Xc.flatten(-2)
        if qdd is not None:
            acc = S * qdd.unsqueeze(-1) if acc is None else torch.addcmul(acc, S, qdd.unsqueeze(-1))
        if acc is None:  # gravity only: every point accelerates with -g
            if not gravity:
                return torch.zeros(S.shape[:-1], dtype=S.dtype, device=S.device)
            f = (-b.mu * b.gravity_vec).expand_as(X)
        else:
            a6 = (b.anc @ acc).unsqueeze(-2)  # [..., n, 1, 6] spatial accelerations
            if gravity:
                a6 = a6 - b.g6
            ap = a6[..., 3:] + _cross(a6[..., :3], X)  # a_O + alpha x x
            if qd is not None:
                w = vw.unsqueeze(-2)
                ap = ap + _cross(w, vv.unsqueeze(-2) + _cross(w, X))  # + w x (v_O + w x x)
            f = b.mu * ap  # Newton force of each point [..., n, 4, 3]
        F6 = torch.cat([_cross(X, f), f], -1).sum(-2)  # spatial force of each link at the origin
        tau = ((b.ancT @ F6) * S).sum(-1)  # tau_j = S_j . sum over the subtree of j
        if qdd is not None and self._has_arm:
            tau = tau + b.armature * qdd
        return tau

    def _crba(self, kin: tuple[Tensor, ...]) -> Tensor:
        """CRBA on precomputed kinematics: ``H [..., n, n]``."""
        b = self._b
        S, X = kin
        Sj = S.unsqueeze(-2).unsqueeze(-2)  # [..., j, 1, 1, 6]
        Xi = X.unsqueeze(-4)  # [..., 1, i, k, 3]
        u = Sj[..., 3:] + _cross(Sj[..., :3], Xi)  # point velocities for the unit motion S_j [..., j, i, k, 3]
        f = b.mu_sub * u  # momenta of the points of subtree(j)
        F = torch.cat([_cross(Xi, f), f], -1).sum((-3, -2))  # F_j = I^c_j S_j [..., j, 6]
        U = (S @ F.transpose(-1, -2)) * b.ancT  # [i, j] = S_i . F_j, i above j
        H = U + U.transpose(-1, -2) * b.offdiag
        return H + torch.diag(b.armature) if self._has_arm else H

    # ------------------------------------------------------------------ public interface
    def inertia(self, q: Tensor) -> Tensor:
        """Generalised inertia ``H(q)`` by CRBA (paper 1 eq. (1)): ``[..., d] -> [..., d, d]``."""
        q = self._arg("q", q)
        return self._finite(self._crba(self._kinematics(q)), q=q)

    def gravity(self, q: Tensor) -> Tensor:
        """Gravity torque ``g(q)`` = RNEA(q, 0, 0): ``[..., d] -> [..., d]``."""
        q = self._arg("q", q)
        return self._finite(self._rnea(self._kinematics(q), None, None), q=q)

    def bias(self, q: Tensor, qd: Tensor) -> Tensor:
        """``C(q, qd) qd + g(q)`` = RNEA(q, qd, 0) (MuJoCo's ``qfrc_bias``): ``[..., d] x 2 -> [..., d]``."""
        q, qd = self._arg("q", q), self._arg("qd", qd)
        return self._finite(self._rnea(self._kinematics(q), qd, None), q=q, qd=qd)

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """``u = H qdd + C qd + g`` by RNEA (paper 1 eq. (11)): ``[..., d] x 3 -> [..., d]``."""
        q, qd, qdd = self._arg("q", q), self._arg("qd", qd), self._arg("qdd", qdd)
        return self._finite(self._rnea(self._kinematics(q), qd, qdd), q=q, qd=qd, qdd=qdd)

    def coriolis(self, q: Tensor, qd: Tensor) -> Tensor:
        """Christoffel ``C(q, qd)`` by polarisation of RNEA: ``[..., d] x 2 -> [..., d, d]``.

        ``C(q, qd) e_k = (Q(qd + s e_k) - Q(qd - s e_k)) / (4 s)`` with ``Q(x) = RNEA(q, x, 0) - g``,
        ``s = max(1, |qd|_inf)``; one batched RNEA over the ``2 d`` velocities."""
        q, qd = self._check("q", q), self._check("qd", qd)
        batch = np.broadcast_shapes(q.shape[:-1], qd.shape[:-1])  # numpy: torch's first call imports sympy (~0.4 s)
        d = self.dof
        if self.constant_inertia:
            return torch.zeros(*batch, d, d, dtype=q.dtype, device=q.device)
        q, qd = q.expand(*batch, d), qd.expand(*batch, d)
        kin = tuple(t.unsqueeze(len(batch)) for t in self._kinematics(q))  # [..., 1, n, ...]
        s = qd.detach().abs().amax(-1, keepdim=True).clamp_min(1.0).unsqueeze(-1)  # [..., 1, 1]
        E = s * torch.eye(d, dtype=q.dtype, device=q.device)
        V = torch.cat([qd.unsqueeze(-2) + E, qd.unsqueeze(-2) - E], -2)  # [..., 2d, d]
        Q = self._rnea(kin, V, None, gravity=False)  # [..., 2d, d]
        return ((Q[..., :d, :] - Q[..., d:, :]) / (4.0 * s)).transpose(-1, -2)

    def inertia_derivative(self, q: Tensor) -> Tensor:
        """``dH[..., i, j, k] = dH_ij / dq_k`` by forward-mode autograd of the CRBA: ``[..., d] -> [..., d, d, d]``."""
        q = self._check("q", q)
        eye = torch.eye(self.dof, dtype=q.dtype, device=q.device)

        def f(x: Tensor) -> Tensor:
            return self._crba(self._kinematics(x))

        return torch.stack([torch.func.jvp(f, (q,), (eye[k].expand_as(q),))[1] for k in range(self.dof)], -1)

    def christoffel(self, q: Tensor) -> Tensor:
        """Christoffel symbols of the first kind ``c[..., i, j, k]``: ``[..., d] -> [..., d, d, d]``;
        ``C_ij = sum_k c_ijk qd_k``."""
        dH = self.inertia_derivative(q)
        return 0.5 * (dH + dH.transpose(-1, -2) - dH.permute(*range(dH.dim() - 3), -1, -3, -2))

    def forward_dynamics(self, q: Tensor, qd: Tensor, u: Tensor) -> Tensor:
        """``qdd = H^{-1} (u - C qd - g)`` by a Cholesky solve: ``[..., d] x 3 -> [..., d]``."""
        q, qd, u = self._check("q", q), self._check("qd", qd), self._check("u", u)
        kin = self._kinematics(q)
        L = torch.linalg.cholesky(self._crba(kin))
        rhs = u - self._rnea(kin, qd, None)
        return torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)

    def potential(self, q: Tensor) -> Tensor:
        """Gravitational potential ``V(q) = -sum_i m_i gravity . c_i(q)``: ``[..., d] -> [...]``."""
        c = self._kinematics(self._check("q", q))[1].mean(-2)  # CoMs (equal point masses)
        return -((c @ self.gravity_vec) * self.mass).sum(-1)

    def numpy_terms(self, q, qd, v=None):  # type: ignore[no-untyped-def]
        """``H [d, d]``, ``C(q, qd) v [d]``, ``g [d]`` as float64 numpy for one state (``v=None``: ``v = qd``).

        Same contract as ``ChainDynamics.numpy_terms``; for speed use ``load_dynamics(..., "pinocchio")``."""
        with torch.no_grad():
            qt = torch.as_tensor(np.asarray(q, dtype=np.float64), dtype=self.mass.dtype, device=self.mass.device)
            qdt = torch.as_tensor(np.asarray(qd, dtype=np.float64), dtype=self.mass.dtype, device=self.mass.device)
            if qt.shape != (self.dof,) or qdt.shape != (self.dof,):
                raise ValueError(f"q and qd must have shape ({self.dof},)")
            H, g = self.inertia(qt), self.gravity(qt)
            if v is None:
                Cv = self.bias(qt, qdt) - g
            else:
                vt = torch.as_tensor(np.asarray(v, dtype=np.float64), dtype=self.mass.dtype, device=self.mass.device)
                if vt.shape != (self.dof,):
                    raise ValueError(f"v must have shape ({self.dof},)")
                Cv = self.coriolis(qt, qdt) @ vt
            return tuple(t.cpu().double().numpy() for t in (H, Cv, g))

    def constant_terms(self):  # type: ignore[no-untyped-def]
        """For slide-only chains: the constant ``(H [d, d], g [d])`` as float64 numpy arrays, else None."""
        if not self.constant_inertia:
            return None
        z = torch.zeros(self.dof, dtype=self.mass.dtype, device=self.mass.device)
        with torch.no_grad():
            return self.inertia(z).cpu().double().numpy(), self.gravity(z).cpu().double().numpy()
