"""The L-GP experiment's ground truth: the two-link arm as MJCF through load_dynamics (Pinocchio / torch).

Oracles: the closed form :class:`PlanarTwoLink` (Spong et al. Sec. 7.3) for every link reading,
MuJoCo's ``mj_rne``/``mj_fullM`` and Pinocchio on the same MJCF, finite differences of the potential.
"""

from __future__ import annotations

import pytest
import torch

from rehyb_torch.dynamics import PlanarTwoLink, PlanarTwoLinkParams, load_dynamics, planar_two_link_mjcf
from rehyb_torch.lagrangian import LINK_READINGS, TwoLinkArm, make_paper_dataset, paper_true_arm, two_link_params

DT = torch.float64


def _states(n: int = 64, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return tuple(2.0 * torch.randn(n, 2, generator=g, dtype=DT) for _ in range(3))


@pytest.mark.parametrize("backend", ["pinocchio", "torch"])
@pytest.mark.parametrize("links", LINK_READINGS)
def test_true_arm_matches_closed_form_mujoco_and_pinocchio(links: str, backend: str) -> None:
    arm = paper_true_arm(links, backend)
    assert arm.backend == backend
    p = two_link_params(1.0, 1.0, 1.0, 1.0, links)
    cf = PlanarTwoLink(p)
    q, qd, qdd = _states()
    tol = dict(rtol=1e-10, atol=1e-10)
    tau = arm.inverse_dynamics(q, qd, qdd)
    torch.testing.assert_close(tau, cf.inverse_dynamics(q, qd, qdd), **tol)
    torch.testing.assert_close(arm.inertia(q), cf.inertia(q), **tol)
    torch.testing.assert_close(arm.coriolis(q, qd), cf.coriolis(q, qd), **tol)
    torch.testing.assert_close(arm.gravity(q), cf.gravity(q), **tol)
    torch.testing.assert_close(arm.forward_dynamics(q, qd, tau), qdd, **tol)
    torch.testing.assert_close(arm.potential(q), cf.potential(q), **tol)
    torch.testing.assert_close(arm.kinetic_energy(q, qd), cf.kinetic_energy(q, qd), **tol)
    torch.testing.assert_close(arm.forward_kinematics(q), cf.forward_kinematics(q), **tol)
    # the other backends on the same MJCF (MuJoCo's own RNE and mass matrix, Pinocchio, torch RNEA)
    xml = planar_two_link_mjcf(p)
    assert arm.xml == xml
    for other in ("mujoco", "pinocchio"):
        fast = load_dynamics(xml, other)
        for i in range(8):
            u = torch.as_tensor(fast.inverse_dynamics_np(q[i].numpy(), qd[i].numpy(), qdd[i].numpy()))
            torch.testing.assert_close(u, tau[i], **tol)
            torch.testing.assert_close(torch.as_tensor(fast.inertia_np(q[i].numpy())), arm.inertia(q[i]), **tol)
    # g = dV/dq by central differences of the shifted potential, V(0) = 0
    h = 1e-6
    e = torch.eye(2, dtype=DT) * h
    fd = torch.stack([(arm.potential(q + e[k]) - arm.potential(q - e[k])) / (2 * h) for k in range(2)], -1)
    torch.testing.assert_close(fd, arm.gravity(q), rtol=1e-7, atol=1e-7)
    assert float(arm.potential(torch.zeros(2, dtype=DT))) == 0.0


def test_true_arm_dataset_and_gradients() -> None:
    # the paper's 25 training pairs: the true torques equal the closed form's
    d = make_paper_dataset(torch.Generator().manual_seed(0))
    torch.testing.assert_close(d["tau_true"], PlanarTwoLink(two_link_params(1, 1, 1, 1)).inverse_dynamics(
        d["q"], d["qd"], d["qdd_true"]), rtol=1e-10, atol=1e-10)
    # the torch backend is differentiable: dtau/dqd by autograd against the closed form's
    arm = paper_true_arm(backend="torch")
    q, qd, qdd = (x[:3] for x in _states(seed=1))
    J = torch.autograd.functional.jacobian(lambda v: arm.inverse_dynamics(q, v, qdd), qd)
    Jc = torch.autograd.functional.jacobian(lambda v: PlanarTwoLink(arm.params).inverse_dynamics(q, v, qdd), qd)
    torch.testing.assert_close(J, Jc, rtol=1e-10, atol=1e-10)
    # the default (Pinocchio) refuses a tensor that requires grad instead of silently cutting the graph
    with pytest.raises(ValueError, match="requires grad"):
        paper_true_arm().inverse_dynamics(q, qd.clone().requires_grad_(True), qdd)


def test_true_arm_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError, match="params must be a PlanarTwoLinkParams"):
        TwoLinkArm((1.0, 1.0))
    with pytest.raises(ValueError, match="params.m2"):
        planar_two_link_mjcf(PlanarTwoLinkParams(m2=0.0))
    with pytest.raises(ValueError, match="params.I1"):
        planar_two_link_mjcf(PlanarTwoLinkParams(I1=-1.0))
    with pytest.raises(ValueError, match="min_inertia"):
        planar_two_link_mjcf(PlanarTwoLinkParams(), min_inertia=0.0)
    with pytest.raises(ValueError, match="links"):
        paper_true_arm("bars")
    with pytest.raises(ValueError, match="backend"):
        paper_true_arm(backend="chain")
    with pytest.raises(ValueError, match="qd must be"):
        paper_true_arm().kinetic_energy(torch.zeros(2, dtype=DT), torch.zeros(3, dtype=DT))


@pytest.mark.parametrize("gravity", ["-y", "none"])
def test_mjcf_two_link_other_gravity_directions(gravity: str) -> None:
    p = PlanarTwoLinkParams(1.25, 0.8, 1.0, 0.9, 0.55, 0.45, 0.1, 0.06, 9.81, gravity)
    arm, cf = load_dynamics(planar_two_link_mjcf(p), "torch"), PlanarTwoLink(p)
    q, qd, qdd = _states(seed=2)
    torch.testing.assert_close(arm.inverse_dynamics(q, qd, qdd), cf.inverse_dynamics(q, qd, qdd), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(arm.gravity(q), cf.gravity(q), rtol=1e-10, atol=1e-10)
