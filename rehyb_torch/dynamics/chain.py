"""Rigid-body dynamics of a kinematic chain read from MJCF: H(q), C(q, qd), g(q) in torch.

The Euler-Lagrange model of paper 1 eq. (1) without the human term,

    H(q) qdd + C(q, qd) qd + g(q) = u,

is built from the same MJCF file that MuJoCo simulates:

* Forward kinematics of every body frame comes from ``pytorch_kinematics`` (``forward_kinematics_tensor``
  with ``analytical_grad=False``, so that everything stays differentiable to any order by autograd).
  pytorch-kinematics parses the kinematic tree but drops the ``<inertial>`` elements, so the link
  masses, centres of mass and rotational inertias are read from the compiled ``mujoco.MjModel``.
* The geometric Jacobians of every body's centre of mass are assembled from those frames
  (revolute dof j: ``Jv = z_j x (c_b - p_j)``, ``Jw = z_j``; prismatic: ``Jv = z_j``, ``Jw = 0``),
  the same construction as ``pytorch_kinematics.SerialChain.jacobian`` (checked in the tests), and
  ``H(q) = sum_b m_b Jv_b^T Jv_b + Jw_b^T R_b I_b R_b^T Jw_b`` (+ MuJoCo's rotor ``armature``).
* ``C(q, qd)`` from the Christoffel symbols of the first kind,
  ``C_ij = sum_k 1/2 (dH_ij/dq_k + dH_ik/dq_j - dH_jk/dq_i) qd_k``, with ``dH/dq`` by forward-mode
  autograd (``torch.func.jvp``) through the kinematics (default), or optionally
  (``method="analytic"``) from closed-form screw derivatives of the Jacobians, 3-4x faster;
  ``H' - 2C`` is skew-symmetric.
* ``g(q) = dV/dq`` with the potential ``V(q) = -sum_b m_b gravity . c_b(q)``; the chain rule gives
  ``g = -sum_b m_b Jv_b^T gravity`` (checked against ``torch.autograd.grad`` of ``potential``).
* Inverse dynamics ``u_hat(x) = H qdd + C qd + g``, paper 1 eq. (11).

They match MuJoCo's ``mj_fullM``, ``qfrc_bias`` and ``mj_rne`` (tests/dynamics). Joint damping,
stiffness and dry friction are not modelled, so a model that has them is rejected (``ValueError``)
instead of silently diverging from the simulator.

Shapes: ``q``, ``qd``, ``qdd``, ``u`` are ``[..., d]`` (any leading batch dims), ``H`` and ``C``
are ``[..., d, d]``, ``g`` is ``[..., d]``. Joint order is MuJoCo's ``qpos`` order.
"""

from __future__ import annotations

import os
from typing import Callable

import mujoco
import numpy as np
import pytorch_kinematics as pk
import torch
from torch import Tensor, nn

__all__ = ["ChainDynamics"]


class ChainDynamics(nn.Module):
    """Batched torch dynamics of a serial/tree chain of hinge and slide joints from MJCF.

    Args:
        xml: the MJCF text (use :meth:`from_xml_path` for a file).
        dtype: floating dtype of the buffers (float64 recommended for identification).
        device: torch device.

    Buffers (all in MuJoCo's joint order, ``nb`` = number of bodies with mass):
        ``mass [nb]``, ``com_local [nb, 3]``, ``inertia_local [nb, 3, 3]`` (about the CoM, body
        frame), ``gravity_vec [3]``, ``axes [d, 3]``, ``is_revolute [d]``, ``ancestor_mask [nb, d]``,
        ``armature [d]``.
    """

    def __init__(self, xml: str, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> None:
        super().__init__()
        if not isinstance(xml, str) or "<mujoco" not in xml:
            raise ValueError("xml must be an MJCF string containing a <mujoco> element")
        m = mujoco.MjModel.from_xml_string(xml)
        self._check_model(m)
        self.xml = xml
        self.dof = int(m.nv)
        self.joint_names: list[str] = [m.joint(j).name for j in range(m.njnt)]
        chain = self._float64_chain(pk.build_chain_from_mjcf(xml), m)
        pk_names = chain.get_joint_parameter_names()
        if sorted(pk_names) != sorted(self.joint_names):
            raise ValueError(f"joint names differ between MuJoCo {self.joint_names} and pytorch-kinematics {pk_names}")
        # th_pk = q[..., perm]  (MuJoCo order -> pytorch-kinematics order)
        self.register_buffer("perm", torch.tensor([self.joint_names.index(n) for n in pk_names], dtype=torch.long))

        bodies = [b for b in range(1, m.nbody) if m.body_mass[b] > 0.0]
        self.body_names: list[str] = [m.body(b).name for b in bodies]
        self._body_frame_idx = [int(chain.frame_to_idx[n]) for n in self.body_names]
        jnt_bodies = [int(m.jnt_bodyid[j]) for j in range(m.njnt)]
        self._joint_frame_idx = [int(chain.frame_to_idx[m.body(b).name]) for b in jnt_bodies]

        mask = np.zeros((len(bodies), self.dof))
        for i, b in enumerate(bodies):
            a = b
            while a > 0:
                for j in range(m.body_jntadr[a], m.body_jntadr[a] + m.body_jntnum[a]):
                    mask[i, m.jnt_dofadr[j]] = 1.0
                a = int(m.body_parentid[a])
        proper = np.zeros((self.dof, self.dof))  # proper[k, j] = 1: dof k lies strictly above dof j
        for j in range(m.njnt):
            a = int(m.body_parentid[m.jnt_bodyid[j]])
            while a > 0:
                for k in range(m.body_jntadr[a], m.body_jntadr[a] + m.body_jntnum[a]):
                    proper[m.jnt_dofadr[k], m.jnt_dofadr[j]] = 1.0
                a = int(m.body_parentid[a])
        inertia_local = []
        for b in bodies:
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, m.body_iquat[b])
            R = R.reshape(3, 3)
            inertia_local.append(R @ np.diag(m.body_inertia[b]) @ R.T)

        kw = dict(dtype=dtype, device=device)
        self.register_buffer("mass", torch.tensor(m.body_mass[bodies], **kw))
        self.register_buffer("com_local", torch.tensor(m.body_ipos[bodies], **kw))
        self.register_buffer("inertia_local", torch.tensor(np.array(inertia_local), **kw).reshape(len(bodies), 3, 3))
        self.register_buffer("gravity_vec", torch.tensor(m.opt.gravity.copy(), **kw))
        self.register_buffer("axes", torch.tensor(m.jnt_axis.copy(), **kw))
        self.register_buffer("is_revolute", torch.tensor(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE))
        self.register_buffer("ancestor_mask", torch.tensor(mask, **kw))
        self.register_buffer("proper_ancestor", torch.tensor(proper, **kw))
        self.register_buffer("armature", torch.tensor(m.dof_armature.copy(), **kw))
        self.chain = chain.to(dtype=dtype, device=device)
        self.constant_inertia: bool = bool((m.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE).all())
        """True for chains of slide joints only: then H is constant, C = 0 and g is constant."""
        self._mj_model = m
        self._mj_data = mujoco.MjData(m)

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_xml_path(cls, path: str | os.PathLike, dtype: torch.dtype = torch.float64,
                      device: torch.device | str | None = None) -> "ChainDynamics":
        """Build from an MJCF file (self-contained: no ``<include>``)."""
        with open(path, encoding="utf-8") as fh:
            return cls(fh.read(), dtype=dtype, device=device)

    @staticmethod
    def _float64_chain(chain: "pk.Chain", m: "mujoco.MjModel") -> "pk.Chain":
        """Rebuild the pk chain with float64 link offsets and axes taken from the compiled model.

        pytorch-kinematics creates its transforms in float32, which rounds link offsets such as
        0.3255 m to ~1e-8 relative; the offsets are restored from MuJoCo's float64 values.
        """
        import pytorch_kinematics.transforms as tf

        f64 = torch.float64
        stack = [chain._root]
        while stack:
            fr = stack.pop()
            stack.extend(fr.children)
            name = fr.name.strip("\n")
            bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            if bid >= 0:
                pos, quat = m.body_pos[bid], m.body_quat[bid]
            else:
                sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
                if sid < 0:
                    raise ValueError(f"xml: frame {name!r} is neither a body nor a site")
                pos, quat = m.site_pos[sid], m.site_quat[sid]
            fr.link.offset = tf.Transform3d(rot=quat.copy(), pos=pos.copy(), dtype=f64)
            if fr.joint.joint_type != "fixed":
                jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, fr.joint.name)
                fr.joint.offset = tf.Transform3d(pos=m.jnt_pos[jid].copy(), dtype=f64)
                axis = torch.tensor(m.jnt_axis[jid], dtype=f64)
                fr.joint.axis = axis / axis.norm()
            else:
                fr.joint.axis = fr.joint.axis.to(f64)
                if fr.joint.offset is not None:
                    fr.joint.offset = fr.joint.offset.to(device="cpu", dtype=f64)
        return pk.chain.Chain(chain._root, dtype=f64)

    @staticmethod
    def _check_model(m: "mujoco.MjModel") -> None:
        if m.njnt == 0:
            raise ValueError("xml: the model has no joints")
        if m.nq != m.nv or m.njnt != m.nv:
            raise ValueError("xml: only hinge and slide joints are supported (nq == nv == njnt)")
        for j in range(m.njnt):
            if m.jnt_type[j] not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                raise ValueError(f"xml: joint {m.joint(j).name!r} must be hinge or slide")
            if np.any(np.abs(m.jnt_pos[j]) > 0.0):
                raise ValueError(f"xml: joint {m.joint(j).name!r} must sit at its body origin (pos='0 0 0')")
            if m.jnt_stiffness[j] != 0.0:
                raise ValueError(f"xml: joint {m.joint(j).name!r} has stiffness, which the torch model lacks")
        for b in range(1, m.nbody):
            if m.body_jntnum[b] > 1:
                raise ValueError(f"xml: body {m.body(b).name!r} has more than one joint")
        if np.any(m.dof_damping != 0.0) or np.any(m.dof_frictionloss != 0.0):
            raise ValueError("xml: joint damping / frictionloss are not modelled by the torch dynamics; set them to 0")

    def _apply(self, fn: Callable, recurse: bool = True) -> "ChainDynamics":  # keep the pk chain in sync
        super()._apply(fn, recurse)
        self.chain = self.chain.to(dtype=self.mass.dtype, device=self.mass.device)
        return self

    # ------------------------------------------------------------------ checks
    def _check(self, name: str, t: Tensor) -> Tensor:
        if not isinstance(t, Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape [..., {self.dof}]")
        if t.shape[-1:] != (self.dof,):
            raise ValueError(f"{name} must have shape [..., {self.dof}], got {tuple(t.shape)}")
        if not bool(torch.isfinite(t.detach()).all()):
            raise ValueError(f"{name} must be finite (got NaN or inf)")
        return t.to(dtype=self.mass.dtype, device=self.mass.device)

    # ------------------------------------------------------------------ kinematics
    def _frames(self, q: Tensor) -> Tensor:
        """World transforms of all pk frames: ``[..., d] -> [F, B, 4, 4]`` with ``B = prod(...)``."""
        th = q.reshape(-1, self.dof)[:, self.perm]
        return self.chain.forward_kinematics_tensor(th, analytical_grad=False)

    def _geometry(self, q: Tensor) -> tuple[Tensor, ...]:
        """Kinematic quantities in the internal layout (``B = prod(batch)``): ``com [nb, B, 3]``,
        joint axes ``z [d, B, 3]`` and anchors ``p [d, B, 3]``, ``R [nb, B, 3, 3]``,
        ``lever = com - p [nb, d, B, 3]``, Jacobian columns ``jv, jw [nb, d, B, 3]``."""
        T = self._frames(q)
        Tb = T[self._body_frame_idx]  # [nb, B, 4, 4]
        R = Tb[..., :3, :3]
        com = Tb[..., :3, 3] + torch.einsum("nbij,nj->nbi", R, self.com_local)  # [nb, B, 3]
        Tj = T[self._joint_frame_idx]  # [d, B, 4, 4]
        z = torch.einsum("dbij,dj->dbi", Tj[..., :3, :3], self.axes)  # [d, B, 3]
        pj = Tj[..., :3, 3]
        lever = com.unsqueeze(1) - pj.unsqueeze(0)  # [nb, d, B, 3]
        zz = z.unsqueeze(0).expand_as(lever)
        rev = self.is_revolute.view(1, -1, 1, 1)
        jv = torch.where(rev, torch.cross(zz, lever, dim=-1), zz)
        jw = torch.where(rev, zz, torch.zeros_like(zz))
        mask = self.ancestor_mask.view(*self.ancestor_mask.shape, 1, 1)
        return com, z, pj, R, lever, jv * mask, jw * mask

    def com_jacobians(self, q: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """CoM positions, linear and angular Jacobians and body rotations.

        Args:
            q: ``[..., d]``.
        Returns:
            ``com [..., nb, 3]``, ``Jv [..., nb, 3, d]``, ``Jw [..., nb, 3, d]``, ``R [..., nb, 3, 3]``.
        """
        q = self._check("q", q)
        batch = q.shape[:-1]
        com, _, _, R, _, jv, jw = self._geometry(q)
        nb = com.shape[0]
        Jv = jv.permute(2, 0, 3, 1).reshape(*batch, nb, 3, self.dof)
        Jw = jw.permute(2, 0, 3, 1).reshape(*batch, nb, 3, self.dof)
        return (com.permute(1, 0, 2).reshape(*batch, nb, 3), Jv, Jw, R.permute(1, 0, 2, 3).reshape(*batch, nb, 3, 3))

    def body_position(self, q: Tensor, name: str) -> Tensor:
        """World position of a body origin or site frame by name: ``[..., d] -> [..., 3]``."""
        q = self._check("q", q)
        if name not in self.chain.frame_to_idx:
            raise ValueError(f"name must be a body or site of the chain, got {name!r}")
        T = self._frames(q)[int(self.chain.frame_to_idx[name])]
        return T[:, :3, 3].reshape(*q.shape[:-1], 3)

    # ------------------------------------------------------------------ dynamics terms
    def inertia(self, q: Tensor) -> Tensor:
        """Generalised inertia H(q) (paper 1 eq. (1)): ``[..., d] -> [..., d, d]``, symmetric positive definite."""
        _, Jv, Jw, R = self.com_jacobians(q)
        Iw = R @ self.inertia_local @ R.transpose(-1, -2)  # [..., nb, 3, 3]
        H = torch.einsum("...n,...nid,...nie->...de", self.mass, Jv, Jv)
        H = H + torch.einsum("...nid,...nij,...nje->...de", Jw, Iw, Jw)
        return H + torch.diag_embed(self.armature)

    def inertia_derivative(self, q: Tensor, method: str = "autograd") -> Tensor:
        """``dH[..., i, j, k] = dH_ij / dq_k``: ``[..., d] -> [..., d, d, d]``.

        ``method="autograd"`` (default): forward-mode autograd (``torch.func.jvp``) of
        :meth:`inertia` through the kinematics, one pass per joint. ``method="analytic"``: the same
        derivative from the screw derivatives of the Jacobians (a revolute dof k moves every
        downstream point x by ``z_k x (x - p_k)`` and turns every downstream axis u by
        ``z_k x u``; a prismatic dof translates by ``z_k``), 3-4x faster at batch 1024 on CPU
        (``benchmarks/envs.py``); both agree to rounding (tested).
        """
        q = self._check("q", q)
        if method == "analytic":
            return self._inertia_derivative_analytic(q)
        if method != "autograd":
            raise ValueError(f"method must be 'autograd' or 'analytic', got {method!r}")
        eye = torch.eye(self.dof, dtype=q.dtype, device=q.device)
        cols = [torch.func.jvp(self.inertia, (q,), (eye[k].expand_as(q),))[1] for k in range(self.dof)]
        return torch.stack(cols, dim=-1)

    def _inertia_derivative_analytic(self, q: Tensor) -> Tensor:
        batch = q.shape[:-1]
        com, z, pj, R, lever, jv, jw = self._geometry(q)
        d, nb = self.dof, com.shape[0]
        B = z.shape[1]
        revk = self.is_revolute.view(d, 1, 1, 1)
        A = self.proper_ancestor.view(d, d, 1, 1)  # [k, j]
        zk = z.unsqueeze(1).expand(d, d, B, 3)  # [k, j, B, 3] holds z_k
        zj = z.unsqueeze(0).expand(d, d, B, 3)  # holds z_j
        dz = A * torch.where(revk, torch.cross(zk, zj, dim=-1), torch.zeros_like(zk))  # d z_j / d q_k
        dp = A * torch.where(revk, torch.cross(zk, pj.unsqueeze(0) - pj.unsqueeze(1), dim=-1), zk)  # d p_j / d q_k
        zkb = z.unsqueeze(1).expand(d, nb, B, 3)
        maskT = self.ancestor_mask.T.reshape(d, nb, 1, 1)  # [k, b]
        dc = maskT * torch.where(revk, torch.cross(zkb, com.unsqueeze(0) - pj.unsqueeze(1), dim=-1), zkb)  # d c_b / d q_k
        revj = self.is_revolute.view(1, 1, d, 1, 1)
        mask_bj = self.ancestor_mask.view(1, nb, d, 1, 1)
        dzb = dz.unsqueeze(1).expand(d, nb, d, B, 3)  # [k, b, j, B, 3]
        t1 = torch.cross(dzb, lever.unsqueeze(0).expand_as(dzb), dim=-1)
        t2 = torch.cross(z.view(1, 1, d, B, 3).expand_as(dzb), dc.unsqueeze(2) - dp.unsqueeze(1), dim=-1)
        dJv = mask_bj * torch.where(revj, t1 + t2, dzb)  # [k, b, j, B, 3]
        dJw = mask_bj * torch.where(revj, dzb, torch.zeros_like(dzb))
        Iw = R @ self.inertia_local.unsqueeze(1) @ R.transpose(-1, -2)  # [nb, B, 3, 3]
        zx, zy, zz = z.unbind(-1)
        o = torch.zeros_like(zx)
        S = torch.stack([torch.stack([o, -zz, zy], -1), torch.stack([zz, o, -zx], -1),
                         torch.stack([-zy, zx, o], -1)], -2)  # skew(z_k) [d, B, 3, 3]
        dIw = (maskT.unsqueeze(-1) * revk.unsqueeze(-1)
               * (S.unsqueeze(1) @ Iw.unsqueeze(0) - Iw.unsqueeze(0) @ S.unsqueeze(1)))  # [k, b, B, 3, 3]
        tv = torch.einsum("n,knibx,njbx->bijk", self.mass, dJv, jv)
        tw = torch.einsum("knibx,nbxy,njby->bijk", dJw, Iw, jw)
        dH = tv + tv.transpose(1, 2) + tw + tw.transpose(1, 2) + torch.einsum("nibx,knbxy,njby->bijk", jw, dIw, jw)
        return dH.reshape(*batch, d, d, d)

    def christoffel(self, q: Tensor, method: str = "autograd") -> Tensor:
        """Christoffel symbols of the first kind ``c[..., i, j, k]``: ``[..., d] -> [..., d, d, d]``."""
        dH = self.inertia_derivative(q, method)  # [i, j, k] = dH_ij/dq_k
        return 0.5 * (dH + dH.transpose(-1, -2) - dH.permute(*range(dH.dim() - 3), -1, -3, -2))

    def coriolis(self, q: Tensor, qd: Tensor, method: str = "autograd") -> Tensor:
        """Coriolis/centrifugal matrix ``C(q, qd)`` from Christoffel symbols: ``[..., d] x 2 -> [..., d, d]``.

        ``method``: how ``dH/dq`` is obtained, ``"autograd"`` (default) or ``"analytic"``
        (see :meth:`inertia_derivative`)."""
        qd = self._check("qd", qd)
        if self.constant_inertia:
            q = self._check("q", q)
            return torch.zeros(*np.broadcast_shapes(q.shape, qd.shape), self.dof, dtype=qd.dtype, device=qd.device)
        return torch.einsum("...ijk,...k->...ij", self.christoffel(q, method), qd)

    def potential(self, q: Tensor) -> Tensor:
        """Gravitational potential ``V(q) = -sum_b m_b gravity . c_b(q)``: ``[..., d] -> [...]``."""
        com, _, _, _ = self.com_jacobians(q)
        return -torch.einsum("...n,...ni,i->...", self.mass, com, self.gravity_vec)

    def gravity(self, q: Tensor) -> Tensor:
        """Gravity torque ``g(q) = dV/dq = -sum_b m_b Jv_b^T gravity``: ``[..., d] -> [..., d]``."""
        _, Jv, _, _ = self.com_jacobians(q)
        return -torch.einsum("...n,...nid,i->...d", self.mass, Jv, self.gravity_vec)

    def bias(self, q: Tensor, qd: Tensor, method: str = "autograd") -> Tensor:
        """``C(q, qd) qd + g(q)`` (MuJoCo's ``qfrc_bias``): ``[..., d] x 2 -> [..., d]``."""
        return (self.coriolis(q, qd, method) @ qd.unsqueeze(-1)).squeeze(-1) + self.gravity(q)

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor, method: str = "autograd") -> Tensor:
        """``u_hat(x) = H(q) qdd + C(q, qd) qd + g(q)``, paper 1 eq. (11): ``[..., d] x 3 -> [..., d]``."""
        qdd = self._check("qdd", qdd)
        return (self.inertia(q) @ qdd.unsqueeze(-1)).squeeze(-1) + self.bias(q, self._check("qd", qd), method)

    def forward_dynamics(self, q: Tensor, qd: Tensor, u: Tensor) -> Tensor:
        """``qdd = H^{-1} (u - C qd - g)`` by a Cholesky solve: ``[..., d] x 3 -> [..., d]``."""
        u = self._check("u", u)
        rhs = u - self.bias(q, self._check("qd", qd))
        L = torch.linalg.cholesky(self.inertia(q))
        return torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)

    def numpy_terms(self, q: np.ndarray, qd: np.ndarray, v: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-tick numpy fast path for controllers: ``H(q) [d, d]``, ``C(q, qd) v [d]``, ``g(q) [d]``.

        Computed by MuJoCo on the same compiled model (``mj_fullM``; recursive Newton-Euler
        ``mj_rne`` with zero acceleration). ``C(q, qd) v`` for ``v != qd`` uses the symmetry of the
        Christoffel symbols in their last two indices: with ``Q(x) = C(q, x) x``,
        ``C(q, qd) v = (Q(qd + v) - Q(qd - v)) / 4``. Single configuration only (``q``, ``qd``,
        ``v`` of shape ``[d]``, float64); tested against the torch path. ``v=None`` means ``v = qd``.
        """
        m, d = self._mj_model, self._mj_data
        q = np.asarray(q, dtype=np.float64)
        qd = np.asarray(qd, dtype=np.float64)
        if q.shape != (self.dof,) or qd.shape != (self.dof,):
            raise ValueError(f"q and qd must have shape ({self.dof},)")
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_makeM(m, d)  # composite rigid body + armature -> qM
        H = np.zeros((self.dof, self.dof))
        mujoco.mj_fullM(m, H, d.qM)
        g = np.zeros(self.dof)
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, g)
        r1 = np.zeros(self.dof)
        if v is None:
            d.qvel[:] = qd
            mujoco.mj_comVel(m, d)
            mujoco.mj_rne(m, d, 0, r1)
            return H, r1 - g, g
        v = np.asarray(v, dtype=np.float64)
        if v.shape != (self.dof,):
            raise ValueError(f"v must have shape ({self.dof},)")
        r2 = np.zeros(self.dof)
        d.qvel[:] = qd + v
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, r1)
        d.qvel[:] = qd - v
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, r2)
        return H, 0.25 * (r1 - r2), g

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_mj_data", None)
        state.pop("_mj_model", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self._mj_data = mujoco.MjData(self._mj_model)

    def constant_terms(self) -> tuple[np.ndarray, np.ndarray] | None:
        """For slide-only chains: the constant ``(H [d, d], g [d])`` as float64 numpy arrays, else None.

        Lets controllers take a numpy fast path (no torch call per control tick).
        """
        if not self.constant_inertia:
            return None
        z = torch.zeros(self.dof, dtype=self.mass.dtype, device=self.mass.device)
        with torch.no_grad():
            return (self.inertia(z).cpu().numpy().astype(np.float64), self.gravity(z).cpu().numpy().astype(np.float64))
