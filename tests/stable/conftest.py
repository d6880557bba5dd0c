"""Shared small fixtures for the stable-dynamics tests (a thinned 3-demo LASA S shape)."""

from __future__ import annotations

import pytest
import torch

from rehyb_torch.stable.data import load_lasa_shape, pairs_from_trajectories, thin_trajectories
from rehyb_torch.stable.gpssm import GPSSM
from rehyb_torch.stable.lyapunov import NonparametricLyapunov


@pytest.fixture(scope="session")
def sshape():
    """``(demos [3, 100, 2], thinned trajectories, x_k, x_k1)`` of the S shape, thinned at 1.0."""
    torch.set_num_threads(1)
    shape = load_lasa_shape("Sshape")
    demos = shape.demos[:3]
    thinned = thin_trajectories(demos, 1.0)
    x_k, x_k1 = pairs_from_trajectories(thinned)
    return demos, thinned, x_k, x_k1


@pytest.fixture(scope="session")
def fitted(sshape):
    """A fitted nominal GP-SSM and V_NP on :func:`sshape` (few optimiser iterations)."""
    _, _, x_k, x_k1 = sshape
    bounds = (0.5, 2.5)
    nominal = GPSSM(2, lengthscale_bounds=bounds).fit(x_k, x_k1, max_iter=5)
    V = NonparametricLyapunov(2, lengthscale_bounds=bounds).fit(x_k, x_k1, max_iter=5)
    return nominal, V
