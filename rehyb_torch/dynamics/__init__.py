"""Rigid-body dynamics models: H(q), C(q, qd), g(q) and inverse dynamics of MJCF models.

* :func:`load_dynamics` -- one constructor: ``backend="pinocchio"`` (:class:`PinocchioDynamics`,
  the control-rate fast path), ``"mujoco"`` (:class:`MujocoDynamics`, MuJoCo's ``mj_rne`` /
  ``mj_fullM``), ``"torch"`` (:class:`RigidBodyDynamics`, differentiable batched RNEA/CRBA) or
  ``"chain"`` (:class:`ChainDynamics`, the pytorch-kinematics reference).
* :class:`PlanarTwoLink` -- closed-form textbook planar two-link arm (the oracle);
  :func:`planar_two_link_mjcf` -- the same arm as MJCF text for :func:`load_dynamics`.
"""

from rehyb_torch.dynamics.chain import ChainDynamics
from rehyb_torch.dynamics.fast import MujocoDynamics, PinocchioDynamics, load_dynamics
from rehyb_torch.dynamics.planar_two_link import PlanarTwoLink, PlanarTwoLinkParams, planar_two_link_mjcf
from rehyb_torch.dynamics.rnea import RigidBodyDynamics
from rehyb_torch.dynamics.tree import LinkTree

__all__ = ["ChainDynamics", "LinkTree", "MujocoDynamics", "PinocchioDynamics", "PlanarTwoLink", "PlanarTwoLinkParams",
           "RigidBodyDynamics", "load_dynamics", "planar_two_link_mjcf"]
