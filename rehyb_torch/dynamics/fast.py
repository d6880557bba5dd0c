"""Control-rate rigid-body dynamics of any MJCF model through Pinocchio or MuJoCo.

The Euler-Lagrange model of paper 1 eq. (1) without the human term,
``H(q) qdd + C(q, qd) qd + g(q) = u``, evaluated by compiled recursive algorithms:

* :class:`PinocchioDynamics` -- Pinocchio's RNEA (``pin.rnea``, inverse dynamics, paper 1 eq. (11)),
  CRBA (``pin.crba``, H), ``computeGeneralizedGravity`` (g), ``nonLinearEffects`` (C qd + g) and
  ``computeCoriolisMatrix`` (C), on a
  Pinocchio model built from the *compiled* MuJoCo model (:class:`~rehyb_torch.dynamics.tree.LinkTree`),
  so gravity, armature and inertias are the simulator's numbers. (``pin.buildModelFromMJCF`` ignores
  ``<option gravity>`` and MuJoCo's inertia compilation.)
* :class:`MujocoDynamics` -- MuJoCo's own ``mj_rne`` and ``mj_fullM`` on the same model.

Both expose the interface of :class:`~rehyb_torch.dynamics.ChainDynamics` (``inertia``, ``coriolis``,
``gravity``, ``bias``, ``inverse_dynamics``, ``forward_dynamics``, ``potential``; torch tensors
``[..., d]`` in and out, a loop over the batch) and numpy single-state entries for control loops
(``*_np`` methods and ``numpy_terms`` as used by :class:`rehyb_torch.control.CTCPD`). They are not
differentiable: a tensor that requires grad is rejected (use ``backend="torch"``).

``C(q, qd)`` is the Christoffel-symbol matrix (the one of :class:`ChainDynamics`); where the backend
has no routine for it (MuJoCo; ``C v`` in ``numpy_terms``) it is obtained by polarisation of the
velocity product ``Q(x) = C(q, x) x`` (RNEA with ``qdd = 0`` minus ``g``): the Christoffel symbols are symmetric in their last two indices, so
``C(q, qd) v = (Q(qd + s v) - Q(qd - s v)) / (4 s)`` exactly, for any scale ``s > 0``.
"""

from __future__ import annotations

import math
import os
from typing import Any

import mujoco
import numpy as np
import torch
from torch import Tensor

from rehyb_torch.dynamics.tree import LinkTree, load_mj_model

__all__ = ["MujocoDynamics", "PinocchioDynamics", "load_dynamics", "pinocchio_model"]

_ND, _F64 = np.ndarray, np.dtype(np.float64)


def pinocchio_model(tree: LinkTree) -> Any:
    """A ``pinocchio.Model`` with one revolute/prismatic joint per link of ``tree``."""
    import pinocchio as pin

    model = pin.Model()
    unit = np.eye(3)
    for k in range(tree.dof):
        a = tree.axis[k]
        aligned = [i for i in range(3) if np.array_equal(a, unit[i])]
        if tree.revolute[k]:
            jm = (pin.JointModelRX, pin.JointModelRY, pin.JointModelRZ)[aligned[0]]() if aligned \
                else pin.JointModelRevoluteUnaligned(a.copy())
        else:
            jm = (pin.JointModelPX, pin.JointModelPY, pin.JointModelPZ)[aligned[0]]() if aligned \
                else pin.JointModelPrismaticUnaligned(a.copy())
        placement = pin.SE3(tree.R_fix[k].copy(), tree.p_fix[k].copy())
        jid = model.addJoint(int(tree.parent[k]) + 1, jm, placement, tree.names[k] or f"joint{k}")
        model.appendBodyToJoint(jid, pin.Inertia(float(tree.mass[k]), tree.com[k].copy(), tree.inertia[k].copy()),
                                pin.SE3.Identity())
    model.armature = tree.armature.copy()
    model.gravity = pin.Motion(tree.gravity.copy(), np.zeros(3))
    return model


class _NumpyBackend:
    """Shared torch/numpy plumbing of the compiled backends (subclasses define the ``*_np`` kernels)."""

    dof: int
    tree: LinkTree
    xml: str

    def __init__(self, xml: str | os.PathLike) -> None:
        m = load_mj_model(xml)
        self.tree = LinkTree.from_mujoco(m)  # validates the joints
        self.xml = xml if isinstance(xml, str) and "<mujoco" in xml else os.fspath(xml)
        self.dof = self.tree.dof
        self._shape = (self.dof,)
        self.joint_names = list(self.tree.names)
        self.constant_inertia = bool(not self.tree.revolute.any())
        """True for chains of slide joints only: then H is constant, C = 0 and g is constant."""
        self._com_first = self.tree.mass[:, None] * self.tree.com
        self._build(m)

    def _build(self, m: mujoco.MjModel) -> None:
        raise NotImplementedError

    @classmethod
    def from_xml_path(cls, path: str | os.PathLike) -> _NumpyBackend:
        """Build from an MJCF file (same as the constructor; mirrors ``ChainDynamics.from_xml_path``)."""
        return cls(os.fspath(path))

    # ------------------------------------------------------------------ numpy argument checks
    def _vec(self, name: str, x: Any) -> np.ndarray:
        """``x`` as a finite float64 array of shape ``(d,)``, else ``ValueError`` naming ``name``."""
        if type(x) is not _ND or x.dtype is not _F64:
            x = np.asarray(x, dtype=np.float64)
        if x.shape != self._shape:
            raise ValueError(f"{name} must have shape ({self.dof},), got {x.shape}")
        if not math.isfinite(x @ x):
            raise ValueError(f"{name} must be finite (got NaN or inf)")
        return x

    # ------------------------------------------------------------------ numpy single-state kernels
    def inverse_dynamics_np(self, q: Any, qd: Any, qdd: Any) -> np.ndarray:
        """``u = H qdd + C qd + g`` (paper 1 eq. (11)) for one state: ``[d] x 3 -> [d]`` float64."""
        raise NotImplementedError

    def inertia_np(self, q: Any) -> np.ndarray:
        """``H(q) [d, d]`` for one configuration ``q [d]``."""
        raise NotImplementedError

    def gravity_np(self, q: Any) -> np.ndarray:
        """``g(q) [d]`` for one configuration."""
        return self.inverse_dynamics_np(q, np.zeros(self.dof), np.zeros(self.dof))

    def bias_np(self, q: Any, qd: Any) -> np.ndarray:
        """``C(q, qd) qd + g(q) [d]`` (MuJoCo's ``qfrc_bias``) for one state."""
        return self.inverse_dynamics_np(q, qd, np.zeros(self.dof))

    def coriolis_np(self, q: Any, qd: Any) -> np.ndarray:
        """Christoffel ``C(q, qd) [d, d]`` for one state, by polarisation (module docstring)."""
        q, qd = self._vec("q", q), self._vec("qd", qd)
        if self.constant_inertia:
            return np.zeros((self.dof, self.dof))
        s = max(1.0, float(np.abs(qd).max()))
        C = np.empty((self.dof, self.dof))
        for k in range(self.dof):
            e = np.zeros(self.dof)
            e[k] = s
            C[:, k] = (self.bias_np(q, qd + e) - self.bias_np(q, qd - e)) / (4.0 * s)
        return C

    def numpy_terms(self, q: Any, qd: Any, v: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-tick entry of :class:`rehyb_torch.control.CTCPD`: ``H(q) [d, d]``, ``C(q, qd) v [d]``, ``g(q) [d]``.

        ``v=None`` means ``v = qd`` (then ``C qd = bias - g``); otherwise by polarisation.
        """
        q, qd = self._vec("q", q), self._vec("qd", qd)
        H, g = self.inertia_np(q), self.gravity_np(q)
        if v is None:
            return H, self.bias_np(q, qd) - g, g
        v = self._vec("v", v)
        s = max(1.0, float(np.abs(qd).max()))
        Cv = (self.bias_np(q, qd + s * v) - self.bias_np(q, qd - s * v)) / (4.0 * s)
        return H, Cv, g

    def constant_terms(self) -> tuple[np.ndarray, np.ndarray] | None:
        """For slide-only chains: the constant ``(H [d, d], g [d])``, else None (as ``ChainDynamics``)."""
        if not self.constant_inertia:
            return None
        z = np.zeros(self.dof)
        return self.inertia_np(z), self.gravity_np(z)

    def potential_np(self, q: Any) -> float:
        """Gravitational potential ``V(q) = -sum_b m_b gravity . c_b(q)`` for one configuration."""
        raise NotImplementedError

    # ------------------------------------------------------------------ batched torch interface
    def _t(self, name: str, t: Any) -> np.ndarray:
        if not isinstance(t, Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape [..., {self.dof}]")  # noqa: TRY004
        if t.shape[-1:] != (self.dof,):
            raise ValueError(f"{name} must have shape [..., {self.dof}], got {tuple(t.shape)}")
        if t.requires_grad and torch.is_grad_enabled():
            raise ValueError(f"{name} requires grad, but the {type(self).__name__} backend is not differentiable; "
                             "use load_dynamics(..., backend='torch')")
        a = t.detach().to("cpu", torch.float64).numpy()
        if not np.isfinite(a).all():
            raise ValueError(f"{name} must be finite (got NaN or inf)")
        return a

    def _batched(self, fn: Any, ref: Tensor, *args: np.ndarray, out_shape: tuple[int, ...]) -> Tensor:
        batch = np.broadcast_shapes(*(a.shape[:-1] for a in args))  # not torch's: its first call imports sympy (~0.4 s)
        flat = [np.ascontiguousarray(np.broadcast_to(a, (*batch, self.dof)).reshape(-1, self.dof)) for a in args]
        n = int(np.prod(batch)) if batch else 1
        out = np.empty((n, *out_shape))
        for i in range(n):
            out[i] = fn(*(f[i] for f in flat))
        return torch.from_numpy(out.reshape(*batch, *out_shape)).to(dtype=ref.dtype, device=ref.device)

    def inertia(self, q: Tensor) -> Tensor:
        """Generalised inertia ``H(q)`` (paper 1 eq. (1)): ``[..., d] -> [..., d, d]``."""
        return self._batched(self.inertia_np, q, self._t("q", q), out_shape=(self.dof, self.dof))

    def gravity(self, q: Tensor) -> Tensor:
        """Gravity torque ``g(q)``: ``[..., d] -> [..., d]``."""
        return self._batched(self.gravity_np, q, self._t("q", q), out_shape=(self.dof,))

    def coriolis(self, q: Tensor, qd: Tensor) -> Tensor:
        """Christoffel Coriolis/centrifugal matrix ``C(q, qd)``: ``[..., d] x 2 -> [..., d, d]``."""
        return self._batched(self.coriolis_np, q, self._t("q", q), self._t("qd", qd), out_shape=(self.dof, self.dof))

    def bias(self, q: Tensor, qd: Tensor) -> Tensor:
        """``C(q, qd) qd + g(q)``: ``[..., d] x 2 -> [..., d]``."""
        return self._batched(self.bias_np, q, self._t("q", q), self._t("qd", qd), out_shape=(self.dof,))

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """``u = H qdd + C qd + g`` (paper 1 eq. (11)): ``[..., d] x 3 -> [..., d]``."""
        return self._batched(self.inverse_dynamics_np, q, self._t("q", q), self._t("qd", qd), self._t("qdd", qdd),
                             out_shape=(self.dof,))

    def forward_dynamics(self, q: Tensor, qd: Tensor, u: Tensor) -> Tensor:
        """``qdd = H^{-1} (u - C qd - g)``: ``[..., d] x 3 -> [..., d]``."""
        def fd(q: np.ndarray, qd: np.ndarray, u: np.ndarray) -> np.ndarray:
            return np.linalg.solve(self.inertia_np(q), u - self.bias_np(q, qd))
        return self._batched(fd, q, self._t("q", q), self._t("qd", qd), self._t("u", u), out_shape=(self.dof,))

    def potential(self, q: Tensor) -> Tensor:
        """Gravitational potential ``V(q)``: ``[..., d] -> [...]``."""
        return self._batched(lambda x: np.array([self.potential_np(x)]), q, self._t("q", q),
                             out_shape=(1,)).squeeze(-1)

    def __getstate__(self) -> dict:
        return {"xml": self.xml}

    def __setstate__(self, state: dict) -> None:
        type(self).__init__(self, state["xml"])


class PinocchioDynamics(_NumpyBackend):
    """H, C, g and inverse dynamics of an MJCF model by Pinocchio's RNEA/CRBA (see module docstring).

    Args:
        xml: MJCF file path or MJCF text (hinge/slide joints, no passive joint forces).
    """

    def _build(self, m: mujoco.MjModel) -> None:
        import pinocchio as pin

        self._pin = pin
        self.model = pinocchio_model(self.tree)
        self.data = self.model.createData()
        self._rnea, self._crba = pin.rnea, pin.crba
        self._grav, self._nle = pin.computeGeneralizedGravity, pin.nonLinearEffects
        self._cor = pin.computeCoriolisMatrix  # Pinocchio returns fresh arrays (no aliasing of data)
        # does this Pinocchio fill only the upper triangle of H? (versions differ)
        H = pin.crba(self.model, self.data, np.full(self.dof, 0.3))
        self._sym = not np.array_equal(H, H.T)

    def inverse_dynamics_np(self, q: Any, qd: Any, qdd: Any) -> np.ndarray:
        try:  # fast path: Pinocchio checks sizes and types itself; on failure name the bad argument
            tau = self._rnea(self.model, self.data, q, qd, qdd)
        except (TypeError, ValueError, RuntimeError):
            tau = self._rnea(self.model, self.data, self._vec("q", q), self._vec("qd", qd), self._vec("qdd", qdd))
        # a NaN/inf input propagates to tau (one check); with slide joints only, tau does not depend on q
        if not math.isfinite(tau @ tau) or (self.constant_inertia and not math.isfinite(q @ q)):
            for name, x in (("q", q), ("qd", qd), ("qdd", qdd)):
                self._vec(name, x)
            raise ValueError("the result is not finite (overflow); check the magnitude of q, qd, qdd")
        return tau

    def inertia_np(self, q: Any) -> np.ndarray:
        H = self._crba(self.model, self.data, self._vec("q", q))
        return np.triu(H) + np.triu(H, 1).T if self._sym else H

    def gravity_np(self, q: Any) -> np.ndarray:
        return self._grav(self.model, self.data, self._vec("q", q))

    def bias_np(self, q: Any, qd: Any) -> np.ndarray:
        return self._nle(self.model, self.data, self._vec("q", q), self._vec("qd", qd))

    def coriolis_np(self, q: Any, qd: Any) -> np.ndarray:
        """Christoffel ``C(q, qd) [d, d]`` by ``pin.computeCoriolisMatrix`` (it is the Christoffel
        factorisation; tested against the polarisation and ``ChainDynamics``)."""
        return self._cor(self.model, self.data, self._vec("q", q), self._vec("qd", qd))

    def numpy_terms(self, q: Any, qd: Any, v: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-tick entry of :class:`rehyb_torch.control.CTCPD`: ``H(q) [d, d]``, ``C(q, qd) v [d]``,
        ``g(q) [d]`` (``v=None``: ``v = qd``, then ``C qd = nonLinearEffects - g``)."""
        m, d = self.model, self.data
        q, qd = self._vec("q", q), self._vec("qd", qd)
        H = self._crba(m, d, q)
        if self._sym:
            H = np.triu(H) + np.triu(H, 1).T
        g = self._grav(m, d, q)
        if v is None:
            return H, self._nle(m, d, q, qd) - g, g
        return H, self._cor(m, d, q, qd) @ self._vec("v", v), g

    def potential_np(self, q: Any) -> float:
        self._pin.forwardKinematics(self.model, self.data, self._vec("q", q))
        V = 0.0
        for k in range(self.dof):
            oMi = self.data.oMi[k + 1]
            V -= float(self.tree.mass[k] * (self.tree.gravity @ (oMi.rotation @ self.tree.com[k] + oMi.translation)))
        return V


class MujocoDynamics(_NumpyBackend):
    """H, C, g and inverse dynamics of an MJCF model by MuJoCo's ``mj_rne`` and ``mj_fullM``.

    Args:
        xml: MJCF file path or MJCF text (hinge/slide joints, no passive joint forces).

    ``mj_rne`` leaves the rotor ``armature`` out (MuJoCo adds it to ``qM`` only), so
    ``armature * qdd`` is added to the inverse dynamics.
    """

    def _build(self, m: mujoco.MjModel) -> None:
        self.model = m
        self.data = mujoco.MjData(m)
        self._arm = m.dof_armature.astype(np.float64)
        self._has_arm = bool(np.any(self._arm != 0.0))

    def _pos(self, q: np.ndarray) -> None:
        d = self.data
        d.qpos[:] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)

    def _rne(self, qd: np.ndarray, qdd: np.ndarray | None) -> np.ndarray:
        d = self.data
        d.qvel[:] = qd
        mujoco.mj_comVel(self.model, d)
        out = np.empty(self.dof)
        if qdd is None:
            mujoco.mj_rne(self.model, d, 0, out)
        else:
            d.qacc[:] = qdd
            mujoco.mj_rne(self.model, d, 1, out)
            if self._has_arm:
                out += self._arm * qdd
        return out

    def inverse_dynamics_np(self, q: Any, qd: Any, qdd: Any) -> np.ndarray:
        q, qd, qdd = self._vec("q", q), self._vec("qd", qd), self._vec("qdd", qdd)
        self._pos(q)
        return self._rne(qd, qdd)

    def inertia_np(self, q: Any) -> np.ndarray:
        self._pos(self._vec("q", q))
        mujoco.mj_makeM(self.model, self.data)
        H = np.empty((self.dof, self.dof))
        mujoco.mj_fullM(self.model, H, self.data.qM)
        return H

    def gravity_np(self, q: Any) -> np.ndarray:
        self._pos(self._vec("q", q))
        return self._rne(np.zeros(self.dof), None)

    def bias_np(self, q: Any, qd: Any) -> np.ndarray:
        q, qd = self._vec("q", q), self._vec("qd", qd)
        self._pos(q)
        return self._rne(qd, None)

    def potential_np(self, q: Any) -> float:
        self._pos(self._vec("q", q))
        m, d = self.model, self.data
        return float(-(m.body_mass[:, None] * d.xipos).sum(0) @ m.opt.gravity)


def load_dynamics(xml_path: str | os.PathLike, backend: str = "pinocchio", dtype: torch.dtype = torch.float64,
                  device: torch.device | str | None = None) -> Any:
    """One constructor for the rigid-body dynamics of an MJCF model.

    Args:
        xml_path: MJCF file (or MJCF text).
        backend: ``"pinocchio"`` (fastest single-state control path), ``"mujoco"``
            (the simulator's own ``mj_rne``/``mj_fullM``), ``"torch"`` (differentiable batched
            RNEA/CRBA, :class:`~rehyb_torch.dynamics.rnea.RigidBodyDynamics`) or ``"chain"`` (the
            pytorch-kinematics :class:`~rehyb_torch.dynamics.ChainDynamics`, kept as a reference).
        dtype, device: for the torch backends.
    """
    if backend == "pinocchio":
        return PinocchioDynamics(xml_path)
    if backend == "mujoco":
        return MujocoDynamics(xml_path)
    if backend == "torch":
        from rehyb_torch.dynamics.rnea import RigidBodyDynamics

        return RigidBodyDynamics(xml_path, dtype=dtype, device=device)
    if backend == "chain":
        from rehyb_torch.dynamics.chain import ChainDynamics

        if isinstance(xml_path, str) and "<mujoco" in xml_path:
            return ChainDynamics(xml_path, dtype=dtype, device=device)
        return ChainDynamics.from_xml_path(xml_path, dtype=dtype, device=device)
    raise ValueError(f"backend must be 'pinocchio', 'mujoco', 'torch' or 'chain', got {backend!r}")
