"""Rigid-body dynamics models: H(q), C(q, qd), g(q) as batched torch functions.

* :class:`PlanarTwoLink` -- closed-form textbook planar two-link arm (the oracle).
* :class:`ChainDynamics` -- any hinge/slide chain read from MJCF via pytorch-kinematics.
"""

from rehyb_torch.dynamics.chain import ChainDynamics
from rehyb_torch.dynamics.planar_two_link import PlanarTwoLink, PlanarTwoLinkParams

__all__ = ["ChainDynamics", "PlanarTwoLink", "PlanarTwoLinkParams"]
