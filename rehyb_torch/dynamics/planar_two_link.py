"""Closed-form dynamics of a planar two-link (elbow) manipulator.

Textbook model (Spong, Hutchinson & Vidyasagar, *Robot Modeling and Control*, Sec. 7.3), used as
an oracle for the MJCF-derived torch dynamics and as the ground-truth system of paper 4 Sec. VI-A:

    M11 = m1 lc1^2 + m2 (l1^2 + lc2^2 + 2 l1 lc2 cos q2) + I1 + I2
    M12 = m2 (lc2^2 + l1 lc2 cos q2) + I2,          M22 = m2 lc2^2 + I2
    h   = -m2 l1 lc2 sin q2,   C = [[h qd2, h (qd1 + qd2)], [-h qd1, 0]]
    g (gravity along -y): g1 = g [(m1 lc1 + m2 l1) cos q1 + m2 lc2 cos(q1 + q2)],
                          g2 = g m2 lc2 cos(q1 + q2)
    g (gravity along +x, paper 4, q = 0 hanging at equilibrium): same with sin for cos.

All functions are batched over leading dimensions: ``q``, ``qd``, ``qdd`` have shape ``[..., 2]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

__all__ = ["MJCF_MIN_INERTIA", "PlanarTwoLinkParams", "PlanarTwoLink", "planar_two_link_mjcf"]


@dataclass(frozen=True)
class PlanarTwoLinkParams:
    """Link masses ``m`` [kg], lengths ``l`` [m], CoM distances ``lc`` [m] from the proximal joint,
    inertias ``I`` [kg m^2] about the CoM, gravity magnitude ``g`` [m/s^2] and its direction.

    ``gravity="x"`` is gravity along +x (q = 0 is the stable equilibrium, paper 4);
    ``gravity="-y"`` is the classic vertical arm; ``gravity="none"`` a horizontal arm.
    """

    m1: float = 1.0
    m2: float = 1.0
    l1: float = 1.0
    l2: float = 1.0
    lc1: float = 1.0
    lc2: float = 1.0
    I1: float = 0.0
    I2: float = 0.0
    g: float = 10.0
    gravity: Literal["x", "-y", "none"] = "x"

    @staticmethod
    def point_masses(m: float = 1.0, l: float = 1.0, g: float = 10.0, gravity: str = "x") -> "PlanarTwoLinkParams":
        """Point masses at the link tips (paper 4 Sec. VI-A: unit masses and lengths)."""
        return PlanarTwoLinkParams(m, m, l, l, l, l, 0.0, 0.0, g, gravity)  # type: ignore[arg-type]

    @staticmethod
    def uniform_rods(m: float = 1.0, l: float = 1.0, g: float = 10.0, gravity: str = "x") -> "PlanarTwoLinkParams":
        """Uniform slender rods: lc = l/2, I = m l^2 / 12."""
        return PlanarTwoLinkParams(m, m, l, l, l / 2, l / 2, m * l * l / 12, m * l * l / 12, g, gravity)  # type: ignore[arg-type]


class PlanarTwoLink:
    """Closed-form H(q), C(q, qd), g(q), inverse and forward dynamics of a planar 2-link arm.

    Implements ``H(q) qdd + C(q, qd) qd + g(q) = u`` (paper 1 eq. (1) without the human term).
    """

    def __init__(self, params: PlanarTwoLinkParams | None = None) -> None:
        self.p = params if params is not None else PlanarTwoLinkParams.point_masses()
        if self.p.gravity not in ("x", "-y", "none"):
            raise ValueError(f"gravity must be 'x', '-y' or 'none', got {self.p.gravity!r}")

    @staticmethod
    def _check(name: str, t: Tensor) -> None:
        if t.shape[-1:] != (2,):
            raise ValueError(f"{name} must have shape [..., 2], got {tuple(t.shape)}")

    def inertia(self, q: Tensor) -> Tensor:
        """H(q): ``[..., 2] -> [..., 2, 2]``."""
        self._check("q", q)
        p = self.p
        c2 = torch.cos(q[..., 1])
        m11 = p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2 + 2 * p.l1 * p.lc2 * c2) + p.I1 + p.I2
        m12 = p.m2 * (p.lc2**2 + p.l1 * p.lc2 * c2) + p.I2
        m22 = torch.full_like(c2, p.m2 * p.lc2**2 + p.I2)
        return torch.stack([torch.stack([m11, m12], -1), torch.stack([m12, m22], -1)], -2)

    def coriolis(self, q: Tensor, qd: Tensor) -> Tensor:
        """C(q, qd) from the Christoffel symbols: ``[..., 2], [..., 2] -> [..., 2, 2]``."""
        self._check("q", q)
        self._check("qd", qd)
        p = self.p
        h = -p.m2 * p.l1 * p.lc2 * torch.sin(q[..., 1])
        row1 = torch.stack([h * qd[..., 1], h * (qd[..., 0] + qd[..., 1])], -1)
        row2 = torch.stack([-h * qd[..., 0], torch.zeros_like(h)], -1)
        return torch.stack([row1, row2], -2)

    def gravity(self, q: Tensor) -> Tensor:
        """g(q) = dV/dq: ``[..., 2] -> [..., 2]``."""
        self._check("q", q)
        p = self.p
        if p.gravity == "none":
            return torch.zeros_like(q)
        f = torch.sin if p.gravity == "x" else torch.cos
        a1, a12 = f(q[..., 0]), f(q[..., 0] + q[..., 1])
        g1 = p.g * ((p.m1 * p.lc1 + p.m2 * p.l1) * a1 + p.m2 * p.lc2 * a12)
        g2 = p.g * p.m2 * p.lc2 * a12
        return torch.stack([g1, g2], -1)

    def potential(self, q: Tensor) -> Tensor:
        """Potential energy V(q) with V = 0 at q = 0 for gravity along +x: ``[..., 2] -> [...]``."""
        self._check("q", q)
        p = self.p
        if p.gravity == "none":
            return torch.zeros_like(q[..., 0])
        if p.gravity == "x":  # height coordinate is -x: V = -g * sum m_i x_i, shifted to V(0) = 0
            f = lambda a: 1.0 - torch.cos(a)  # noqa: E731
        else:  # gravity along -y: V = g * sum m_i y_i
            f = torch.sin
        return p.g * ((p.m1 * p.lc1 + p.m2 * p.l1) * f(q[..., 0]) + p.m2 * p.lc2 * f(q[..., 0] + q[..., 1]))

    def kinetic_energy(self, q: Tensor, qd: Tensor) -> Tensor:
        """T = 0.5 qd^T H(q) qd: ``[..., 2] -> [...]``."""
        return 0.5 * torch.einsum("...i,...ij,...j->...", qd, self.inertia(q), qd)

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """u = H qdd + C qd + g (paper 1 eq. (11)): ``[..., 2] x 3 -> [..., 2]``."""
        self._check("qdd", qdd)
        return (
            (self.inertia(q) @ qdd.unsqueeze(-1)).squeeze(-1)
            + (self.coriolis(q, qd) @ qd.unsqueeze(-1)).squeeze(-1)
            + self.gravity(q)
        )

    def forward_dynamics(self, q: Tensor, qd: Tensor, u: Tensor) -> Tensor:
        """qdd = H^{-1} (u - C qd - g): ``[..., 2] x 3 -> [..., 2]`` (Cholesky solve)."""
        self._check("u", u)
        rhs = u - (self.coriolis(q, qd) @ qd.unsqueeze(-1)).squeeze(-1) - self.gravity(q)
        L = torch.linalg.cholesky(self.inertia(q))
        return torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)

    def forward_kinematics(self, q: Tensor) -> Tensor:
        """Tip position in the arm plane (x along link 1 at q = 0): ``[..., 2] -> [..., 2]``."""
        self._check("q", q)
        p = self.p
        x = p.l1 * torch.cos(q[..., 0]) + p.l2 * torch.cos(q[..., 0] + q[..., 1])
        y = p.l1 * torch.sin(q[..., 0]) + p.l2 * torch.sin(q[..., 0] + q[..., 1])
        return torch.stack([x, y], -1)


#: Smallest rotational inertia written to the MJCF [kg m^2]: MuJoCo refuses a moving body whose
#: inertia is below ``mjMINVAL = 1e-15``, so point masses (``I = 0``) carry this instead. It adds at
#: most ``2e-14`` to any entry of ``H`` (a relative change of about 1e-14 for unit masses and lengths).
MJCF_MIN_INERTIA = 1e-14


def planar_two_link_mjcf(params: PlanarTwoLinkParams, min_inertia: float = MJCF_MIN_INERTIA) -> str:
    """MJCF text of the planar two-link arm of ``params``, for :func:`rehyb_torch.dynamics.load_dynamics`.

    Two hinges about ``z`` at the origin and at ``(l1, 0, 0)`` of link 1 (q = 0: the arm along +x),
    link CoMs at ``(lc_i, 0, 0)`` of their link frames, mass ``m_i`` and the inertia
    ``diag(I_i, I_i, I_i)`` about the CoM (only ``I_zz`` acts in the plane; an isotropic tensor keeps
    it physical), ``I_i`` raised to ``min_inertia`` (MuJoCo's lower bound, :data:`MJCF_MIN_INERTIA`);
    gravity ``g`` along +x, -y or none as ``params.gravity``; no damping, armature, limits or contacts.
    Its ``H, C, g`` are those of :class:`PlanarTwoLink` (Spong et al. Sec. 7.3) up to ``min_inertia``.
    """
    p = params
    for name in ("m1", "m2"):
        v = getattr(p, name)
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"params.{name} must be a positive finite mass [kg], got {v}")
    for name in ("l1", "l2", "lc1", "lc2", "I1", "I2", "g"):
        v = getattr(p, name)
        if not math.isfinite(v) or (name in ("I1", "I2", "g") and v < 0.0):
            raise ValueError(f"params.{name} must be finite{' and >= 0' if name in ('I1', 'I2', 'g') else ''}, got {v}")
    if not (math.isfinite(min_inertia) and min_inertia > 1e-15):
        raise ValueError(f"min_inertia must be a finite number > 1e-15 (MuJoCo's mjMINVAL), got {min_inertia}")
    grav = {"x": (p.g, 0.0, 0.0), "-y": (0.0, -p.g, 0.0), "none": (0.0, 0.0, 0.0)}.get(p.gravity)
    if grav is None:
        raise ValueError(f"params.gravity must be 'x', '-y' or 'none', got {p.gravity!r}")
    f = repr
    i1, i2 = max(float(p.I1), min_inertia), max(float(p.I2), min_inertia)
    return f"""<mujoco model="planar_two_link">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.001" gravity="{f(float(grav[0]))} {f(float(grav[1]))} 0">
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 0 1" damping="0" armature="0"/>
      <inertial pos="{f(float(p.lc1))} 0 0" mass="{f(float(p.m1))}" diaginertia="{f(i1)} {f(i1)} {f(i1)}"/>
      <body name="link2" pos="{f(float(p.l1))} 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" damping="0" armature="0"/>
        <inertial pos="{f(float(p.lc2))} 0 0" mass="{f(float(p.m2))}" diaginertia="{f(i2)} {f(i2)} {f(i2)}"/>
        <site name="tip" pos="{f(float(p.l2))} 0 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
