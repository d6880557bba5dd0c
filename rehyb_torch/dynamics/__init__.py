"""Rigid-body dynamics models: H(q), C(q, qd), g(q) as batched torch functions."""

from rehyb_torch.dynamics.planar_two_link import PlanarTwoLink, PlanarTwoLinkParams

__all__ = ["PlanarTwoLink", "PlanarTwoLinkParams"]
