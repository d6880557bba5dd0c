"""Known rigid-body dynamics of the 1-DoF elbow (forearm + hand).

The model the FES env, controllers and experiments use is the env's MJCF
(``envs/assets/fes_elbow.xml``) through :func:`rehyb_torch.dynamics.load_dynamics` (Pinocchio fast
path: ``FESElbowEnv.dynamics``); :func:`elbow_inverse_dynamics` evaluates any such model at one
state. :class:`ElbowDynamics` is the same model in closed form, kept as the independent oracle the
tests compare the MJCF model against (MuJoCo, Pinocchio and the closed form agree to 1e-10):

``H qdd + g(q) = tau``  with ``H = I_com + m lc^2`` (parallel-axis theorem) and
``g(q) = m g0 lc sin q`` (q = 0: forearm hanging down, q > 0: flexion). This is paper eq. (11),
``u_hat(x) = H(q) qdd + C(q, qd) qd + g(q)``, for one joint (C = 0 for a single hinge with a fixed
proximal segment). It is what the FES controller uses for computed torque, paper eq. (14), and to
estimate the produced muscle torque from the measured motion (paper eqs. (10)-(12)).

Default segment parameters: forearm + hand of a 70 kg, 1.75 m person, Dempster's table via Winter
(Biomechanics and Motor Control of Human Movement, Table 4.1): m = 1.54 kg, lc = 0.174 m,
I_com = 0.0220 kg m^2 (the same numbers as ``envs/assets/fes_elbow.xml``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["ElbowDynamics", "check_elbow_dynamics", "elbow_inverse_dynamics"]


def check_elbow_dynamics(dynamics: Any, name: str = "dynamics") -> None:
    """``ValueError`` (naming ``name``) unless ``dynamics`` is a 1-DoF model with ``inverse_dynamics``."""
    if not callable(getattr(dynamics, "inverse_dynamics_np", None)) and not callable(getattr(dynamics, "inverse_dynamics", None)):
        raise ValueError(f"{name} must provide inverse_dynamics (a rehyb_torch.dynamics model), got {type(dynamics).__name__}")
    dof = getattr(dynamics, "dof", None)
    if dof != 1:
        raise ValueError(f"{name} must be a 1-DoF (elbow) model, got dof={dof!r}")


def elbow_inverse_dynamics(dynamics: Any, q: Any, qd: Any, qdd: Any) -> Tensor:
    """``u_hat = H(q) qdd + C(q, qd) qd + g(q)`` (paper eq. (11)) of a 1-DoF model at one state [N m].

    Args:
        dynamics: a 1-DoF model of :mod:`rehyb_torch.dynamics`; its compiled single-state kernel
            ``inverse_dynamics_np`` (``load_dynamics(xml, "pinocchio" | "mujoco")``, what
            ``FESElbowEnv.dynamics`` is) is used when present, else its torch ``inverse_dynamics`` on
            ``[1]`` tensors (``load_dynamics(xml, "torch")``, :class:`ElbowDynamics`).
        q, qd, qdd: angle [rad], velocity [rad/s], acceleration [rad/s^2]: floats or 0-d tensors.
    Returns: a 0-d float64 tensor.
    """
    fast = getattr(dynamics, "inverse_dynamics_np", None)
    if fast is not None:
        u = fast(np.array([float(q)]), np.array([float(qd)]), np.array([float(qdd)]))
        return torch.tensor(float(u[0]), dtype=torch.float64)
    args = [torch.as_tensor(x, dtype=torch.float64).reshape(1) for x in (q, qd, qdd)]
    return dynamics.inverse_dynamics(*args).reshape(()).to(torch.float64)


class ElbowDynamics(nn.Module):
    """1-DoF elbow inverse dynamics; all methods broadcast over leading dimensions ``[...]``.

    Buffers: ``mass`` [kg], ``lc`` [m], ``inertia_com`` [kg m^2], ``gravity`` [m/s^2] (scalars).
    """

    dof = 1

    def __init__(self, mass: float = 1.54, lc: float = 0.174, inertia_com: float = 0.0220, gravity: float = 9.81,
                 dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        for name, v in (("mass", mass), ("lc", lc), ("inertia_com", inertia_com), ("gravity", gravity)):
            if not math.isfinite(v) or v < 0.0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        if mass <= 0.0:
            raise ValueError(f"mass must be > 0, got {mass}")
        self.register_buffer("mass", torch.tensor(float(mass), dtype=dtype))
        self.register_buffer("lc", torch.tensor(float(lc), dtype=dtype))
        self.register_buffer("inertia_com", torch.tensor(float(inertia_com), dtype=dtype))
        self.register_buffer("gravity", torch.tensor(float(gravity), dtype=dtype))

    def inertia(self, q: Tensor) -> Tensor:
        """H(q) = I_com + m lc^2 (constant): ``[...] -> [...]``."""
        return (self.inertia_com + self.mass * self.lc**2).expand_as(q).to(q)

    def coriolis(self, q: Tensor, qd: Tensor) -> Tensor:
        """C(q, qd) = 0 for a single hinge: ``[...] -> [...]``."""
        return torch.zeros_like(qd)

    def gravity_torque(self, q: Tensor) -> Tensor:
        """g(q) = m g0 lc sin q [N m]: ``[...] -> [...]`` (the torque needed to hold the arm)."""
        return (self.mass * self.gravity * self.lc).to(q) * torch.sin(q)

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """u_hat = H qdd + C qd + g(q), paper eq. (11): ``[...] x3 -> [...]``."""
        return self.inertia(q) * qdd + self.coriolis(q, qd) * qd + self.gravity_torque(q)

    def forward_dynamics(self, q: Tensor, qd: Tensor, tau: Tensor) -> Tensor:
        """qdd = (tau - C qd - g(q)) / H: ``[...] x3 -> [...]``."""
        return (tau - self.coriolis(q, qd) * qd - self.gravity_torque(q)) / self.inertia(q)
