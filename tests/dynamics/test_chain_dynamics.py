"""ChainDynamics (MJCF + pytorch-kinematics) against MuJoCo, the closed-form two-link arm,
autograd and finite differences."""

from __future__ import annotations

import io
import os

import mujoco
import numpy as np
import pytest
import pytorch_kinematics as pk
import torch

from rehyb_envs.base import ASSETS
from rehyb_envs.two_link_arm import TWO_LINK_PARAMS
from rehyb_torch.dynamics import ChainDynamics, PlanarTwoLink

FILES = ["manipulandum.xml", "two_link_arm.xml", "exo_arm.xml"]
F64 = torch.float64


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


@pytest.fixture(scope="module")
def models():
    return {f: ChainDynamics.from_xml_path(os.path.join(ASSETS, f)) for f in FILES}


def _states(n: int, d: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(n, d, generator=g, dtype=F64) * s for s in (1.0, 2.0, 3.0)]


@pytest.mark.parametrize("fname", FILES)
def test_matches_mujoco(models, fname):
    dyn = models[fname]
    m = mujoco.MjModel.from_xml_path(os.path.join(ASSETS, fname))
    d = mujoco.MjData(m)
    n = m.nv
    assert not np.any(m.dof_damping) and not np.any(m.dof_armature) and not np.any(m.dof_frictionloss)
    q, qd, qdd = _states(6, n, 0)
    if fname == "manipulandum.xml":
        q = 0.2 * q
    H, b, tau = dyn.inertia(q), dyn.bias(q, qd), dyn.inverse_dynamics(q, qd, qdd)
    u = torch.randn(6, n, generator=torch.Generator().manual_seed(5), dtype=F64)
    acc = dyn.forward_dynamics(q, qd, u)
    for i in range(6):
        d.qpos[:], d.qvel[:] = q[i].numpy(), qd[i].numpy()
        mujoco.mj_forward(m, d)
        M = np.zeros((n, n))
        mujoco.mj_fullM(m, M, d.qM)
        assert _rel(H[i].numpy(), M) < 1e-6
        assert np.abs(b[i].numpy() - d.qfrc_bias).max() <= 1e-6 * max(np.abs(d.qfrc_bias).max(), 1.0)
        r = np.zeros(n)
        d.qacc[:] = qdd[i].numpy()
        mujoco.mj_rne(m, d, 1, r)
        assert _rel(tau[i].numpy(), r) < 1e-6
        d.qfrc_applied[:] = 0.0
        d.ctrl[:] = 0.0
        d.qfrc_applied[:] = u[i].numpy()
        mujoco.mj_forward(m, d)
        assert _rel(acc[i].numpy(), d.qacc) < 1e-6


def test_two_link_matches_closed_form(models):
    dyn = models["two_link_arm.xml"]
    oracle = PlanarTwoLink(TWO_LINK_PARAMS)
    q, qd, qdd = _states(20, 2, 1)
    torch.testing.assert_close(dyn.inertia(q), oracle.inertia(q), rtol=1e-10, atol=1e-12)
    # C is not unique; C qd and the inverse dynamics are
    torch.testing.assert_close(dyn.coriolis(q, qd) @ qd.unsqueeze(-1), oracle.coriolis(q, qd) @ qd.unsqueeze(-1),
                               rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(dyn.gravity(q), oracle.gravity(q), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(dyn.inverse_dynamics(q, qd, qdd), oracle.inverse_dynamics(q, qd, qdd),
                               rtol=1e-10, atol=1e-12)
    # V differs by a constant only
    dv = dyn.potential(q) - oracle.potential(q)
    torch.testing.assert_close(dv, dv[:1].expand_as(dv), rtol=0, atol=1e-10)
    # point masses, q = 0: M = [[5, 2], [2, 1]] + inertias
    H0 = dyn.inertia(torch.zeros(2, dtype=F64))
    torch.testing.assert_close(H0, torch.tensor([[5.002, 2.001], [2.001, 1.001]], dtype=F64))


@pytest.mark.parametrize("fname", ["two_link_arm.xml", "exo_arm.xml"])
def test_christoffel_properties(models, fname):
    dyn = models[fname]
    q, qd, _ = _states(4, dyn.dof, 2)
    C = dyn.coriolis(q, qd)
    # Hdot by central finite differences along qd:  Hdot - 2 C is skew-symmetric
    h = 1e-6
    Hdot = (dyn.inertia(q + h * qd) - dyn.inertia(q - h * qd)) / (2 * h)
    N = Hdot - 2 * C
    torch.testing.assert_close(N, -N.transpose(-1, -2), rtol=0, atol=1e-6)
    # dH/dq by autograd against finite differences
    dH = dyn.inertia_derivative(q)
    for k in range(dyn.dof):
        e = torch.zeros(dyn.dof, dtype=F64)
        e[k] = h
        fd = (dyn.inertia(q + e) - dyn.inertia(q - e)) / (2 * h)
        torch.testing.assert_close(dH[..., k], fd, rtol=0, atol=1e-6)


@pytest.mark.parametrize("fname", FILES)
def test_analytic_inertia_derivative_equals_autograd(models, fname):
    dyn = models[fname]
    q, qd, qdd = _states(5, dyn.dof, 11)
    torch.testing.assert_close(dyn.inertia_derivative(q, "analytic"), dyn.inertia_derivative(q), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(dyn.inverse_dynamics(q, qd, qdd, "analytic"), dyn.inverse_dynamics(q, qd, qdd),
                               rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="method"):
        dyn.inertia_derivative(q, "symbolic")


@pytest.mark.parametrize("fname", ["two_link_arm.xml", "exo_arm.xml"])
def test_gravity_is_gradient_of_potential(models, fname):
    dyn = models[fname]
    q = _states(5, dyn.dof, 3)[0].requires_grad_(True)
    (grad,) = torch.autograd.grad(dyn.potential(q).sum(), q)
    torch.testing.assert_close(dyn.gravity(q.detach()), grad, rtol=1e-10, atol=1e-12)


def test_second_derivatives_through_inverse_dynamics(models):
    """Reverse-mode autograd through C (Christoffel symbols, itself an autograd derivative):
    d u_hat / d q by autograd equals central finite differences."""
    dyn = models["exo_arm.xml"]
    q, qd, qdd = (s[0] for s in _states(1, 4, 4))
    qv = q.clone().requires_grad_(True)
    J = torch.autograd.functional.jacobian(lambda x: dyn.inverse_dynamics(x, qd, qdd), qv)
    h = 1e-6
    fd = torch.stack([(dyn.inverse_dynamics(q + h * e, qd, qdd) - dyn.inverse_dynamics(q - h * e, qd, qdd)) / (2 * h)
                      for e in torch.eye(4, dtype=F64)], -1)
    torch.testing.assert_close(J, fd, rtol=1e-5, atol=1e-6)


def test_jacobian_matches_pytorch_kinematics_and_mujoco(models):
    dyn = models["exo_arm.xml"]
    q = _states(3, 4, 6)[0]
    com, Jv, Jw, _ = dyn.com_jacobians(q)
    # pytorch-kinematics' own geometric Jacobian of the forearm CoM
    b = dyn.body_names.index("forearm")
    sc = pk.SerialChain(dyn.chain, "forearm", dtype=F64)
    R = dyn._frames(q)[dyn._body_frame_idx[b]][:, :3, :3]
    J_pk = sc.jacobian(q, locations=dyn.com_local[b].expand(3, 3))
    torch.testing.assert_close(Jv[:, b], J_pk[:, :3], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(Jw[:, b], J_pk[:, 3:], rtol=1e-10, atol=1e-12)
    assert R.shape == (3, 3, 3)
    # MuJoCo's CoM Jacobian
    m = mujoco.MjModel.from_xml_path(os.path.join(ASSETS, "exo_arm.xml"))
    d = mujoco.MjData(m)
    d.qpos[:] = q[0].numpy()
    mujoco.mj_forward(m, d)
    jp, jr = np.zeros((3, 4)), np.zeros((3, 4))
    mujoco.mj_jacBodyCom(m, d, jp, jr, m.body("forearm").id)
    np.testing.assert_allclose(Jv[0, b].numpy(), jp, atol=1e-12)
    np.testing.assert_allclose(com[0, b].numpy(), d.xipos[m.body("forearm").id], atol=1e-12)


@pytest.mark.parametrize("fname", ["two_link_arm.xml", "exo_arm.xml"])
def test_numpy_fast_path_matches_torch(models, fname):
    dyn = models[fname]
    q, qd, v = (s[0] for s in _states(1, dyn.dof, 7))
    H, Cv, g = dyn.numpy_terms(q.numpy(), qd.numpy(), v.numpy())
    np.testing.assert_allclose(H, dyn.inertia(q).numpy(), atol=1e-12)
    np.testing.assert_allclose(Cv, (dyn.coriolis(q, qd) @ v).numpy(), atol=1e-10)
    np.testing.assert_allclose(g, dyn.gravity(q).numpy(), atol=1e-10)
    H2, Cqd, _ = dyn.numpy_terms(q.numpy(), qd.numpy())
    np.testing.assert_allclose(Cqd, (dyn.coriolis(q, qd) @ qd).numpy(), atol=1e-10)


def test_manipulandum_is_constant(models):
    dyn = models["manipulandum.xml"]
    assert dyn.constant_inertia
    H, g = dyn.constant_terms()
    np.testing.assert_allclose(H, np.diag([8.0, 2.0]))
    np.testing.assert_allclose(g, 0.0, atol=1e-12)
    q, qd, _ = _states(3, 2, 8)
    assert torch.count_nonzero(dyn.coriolis(q, qd)) == 0


def test_state_dict_save_load_and_dtype(models, tmp_path):
    src = models["exo_arm.xml"]
    path = tmp_path / "dyn.pt"
    torch.save(src.state_dict(), path)
    other = ChainDynamics(src.xml)
    other.load_state_dict(torch.load(path, weights_only=True))
    q = _states(2, 4, 9)[0]
    torch.testing.assert_close(other.inertia(q), src.inertia(q))
    f32 = ChainDynamics(src.xml).to(torch.float32)
    H32 = f32.inertia(q.float())
    assert H32.dtype == torch.float32
    torch.testing.assert_close(H32.double(), src.inertia(q), rtol=1e-5, atol=1e-6)
    # leading batch dims are preserved
    assert src.inertia(torch.zeros(2, 3, 4, dtype=F64)).shape == (2, 3, 4, 4)


def test_bad_input(models):
    dyn = models["two_link_arm.xml"]
    with pytest.raises(ValueError, match="q must have shape"):
        dyn.inertia(torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="qd must have shape"):
        dyn.coriolis(torch.zeros(2, dtype=F64), torch.zeros(5, dtype=F64))
    with pytest.raises(ValueError):
        dyn.inertia(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        dyn.gravity(torch.tensor([0.0, float("nan")], dtype=F64))
    with pytest.raises(ValueError, match="xml"):
        ChainDynamics("not a model")
    damped = dyn.xml.replace('<joint damping="0"', '<joint damping="0.5"')
    assert damped != dyn.xml
    with pytest.raises(ValueError, match="damping"):
        ChainDynamics(damped)


def test_pickle(models):
    import pickle

    dyn = pickle.loads(pickle.dumps(models["two_link_arm.xml"]))
    q, qd, _ = (s[0] for s in _states(1, 2, 10))
    H, _, _ = dyn.numpy_terms(q.numpy(), qd.numpy())
    np.testing.assert_allclose(H, dyn.inertia(q).numpy(), atol=1e-12)
    buf = io.BytesIO()
    torch.save(dyn.state_dict(), buf)
