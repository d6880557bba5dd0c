"""Pinocchio / MuJoCo fast paths and the torch RNEA/CRBA path against independent oracles:
MuJoCo (mj_fullM, qfrc_bias, mj_rne), Pinocchio's own MJCF parser, the pytorch-kinematics
ChainDynamics (Christoffel symbols by autograd), finite differences and torch.autograd.gradcheck."""

from __future__ import annotations

import os
import pickle

import mujoco
import numpy as np
import pinocchio as pin
import pytest
import torch

from rehyb_envs.base import ASSETS
from rehyb_torch.control import CTCPD, FeedbackLinearization
from rehyb_torch.dynamics import (
    ChainDynamics,
    RigidBodyDynamics,
    load_dynamics,
)

F64 = torch.float64
SHIPPED = ["exo_arm.xml", "two_link_arm.xml", "manipulandum.xml", "fes_elbow.xml"]
BACKENDS = ["pinocchio", "mujoco", "torch"]
TOL = 1e-10

# A tree no shipped model covers: branching, hinge + slide, unaligned axes, a joint anchor away from
# the body origin, two joints in one body, a welded child with a rotated full inertia, armature,
# a non-standard gravity.
STRESS = """
<mujoco model="stress">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option gravity="1.5 -2.0 -9.0"/>
  <worldbody>
    <body name="base" pos="0.1 -0.2 0.3" quat="0.9 0.1 -0.3 0.2">
      <joint name="j0" type="hinge" axis="0.3 -0.5 0.8" pos="0.05 0.02 -0.1" armature="0.02"/>
      <inertial pos="0.1 0.0 -0.05" mass="1.3" fullinertia="0.03 0.02 0.025 0.004 -0.002 0.003"/>
      <body name="slider" pos="0.2 0.1 0" quat="0.7 0.0 0.7 0.1">
        <joint name="j1" type="slide" axis="0.2 0.9 -0.1"/>
        <inertial pos="0.0 0.05 0.02" mass="0.7" diaginertia="0.004 0.006 0.005"/>
        <body name="tip" pos="0 0.3 0.1">
          <joint name="j2" type="hinge" axis="1 0 0"/>
          <joint name="j3" type="hinge" axis="0 0.6 0.8" pos="0.02 0.01 0.03"/>
          <inertial pos="0.05 0.1 0" quat="0.8 0.2 0.1 0.5" mass="0.9" diaginertia="0.007 0.005 0.003"/>
          <body name="weld" pos="0.1 0.2 -0.05" euler="0.3 -0.2 0.5">
            <inertial pos="0.03 -0.02 0.04" quat="0.6 0.3 -0.5 0.2" mass="0.4" diaginertia="0.002 0.0015 0.001"/>
          </body>
        </body>
      </body>
      <body name="branch" pos="-0.1 0.0 -0.2">
        <joint name="j4" type="hinge" axis="0 -1 0" pos="0 0 0.05" armature="0.01"/>
        <inertial pos="0 0 -0.15" mass="1.1" diaginertia="0.01 0.012 0.003"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _path(f: str) -> str:
    return os.path.join(ASSETS, f)


def _model(f: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(STRESS) if f == "stress" else mujoco.MjModel.from_xml_path(_path(f))


def _src(f: str) -> str:
    return STRESS if f == "stress" else _path(f)


def _states(n: int, d: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(n, d, generator=g, dtype=F64) * s for s in (1.0, 2.0, 3.0))


def _mujoco_oracle(m: mujoco.MjModel, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> dict[str, np.ndarray]:
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, 0.0
    mujoco.mj_forward(m, d)
    g = d.qfrc_bias.copy()
    d.qvel[:] = qd
    mujoco.mj_forward(m, d)
    H = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, H, d.qM)
    return {"H": H, "bias": d.qfrc_bias.copy(), "g": g, "tau": H @ qdd + d.qfrc_bias}


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1.0))


@pytest.fixture(scope="module")
def dyns() -> dict:
    return {(f, b): load_dynamics(_src(f), backend=b) for f in SHIPPED + ["stress"] for b in BACKENDS}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("fname", SHIPPED + ["stress"])
def test_matches_mujoco(dyns, fname, backend):
    dyn, m = dyns[(fname, backend)], _model(fname)
    q, qd, qdd = _states(5, m.nv, 0)
    H, g, b, tau = dyn.inertia(q), dyn.gravity(q), dyn.bias(q, qd), dyn.inverse_dynamics(q, qd, qdd)
    C = dyn.coriolis(q, qd)
    u = torch.randn(5, m.nv, generator=torch.Generator().manual_seed(1), dtype=F64)
    acc = dyn.forward_dynamics(q, qd, u)
    for i in range(5):
        ref = _mujoco_oracle(m, q[i].numpy(), qd[i].numpy(), qdd[i].numpy())
        assert _rel(H[i].numpy(), ref["H"]) < TOL
        assert _rel(g[i].numpy(), ref["g"]) < TOL
        assert _rel(b[i].numpy(), ref["bias"]) < TOL
        assert _rel(tau[i].numpy(), ref["tau"]) < TOL
        assert _rel((C[i] @ qd[i]).numpy(), ref["bias"] - ref["g"]) < TOL
        assert _rel(acc[i].numpy(), np.linalg.solve(ref["H"], u[i].numpy() - ref["bias"])) < 1e-9


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("fname", SHIPPED)
def test_matches_pinocchio_parser(dyns, fname, backend):
    """Pinocchio's own MJCF parser (independent of our tree), with the MJCF gravity it ignores."""
    dyn, m = dyns[(fname, backend)], _model(fname)
    pm = pin.buildModelFromMJCF(_path(fname))
    pm.gravity = pin.Motion(m.opt.gravity.copy(), np.zeros(3))
    pd = pm.createData()
    q, qd, qdd = _states(5, m.nv, 2)
    tau, H, g = dyn.inverse_dynamics(q, qd, qdd), dyn.inertia(q), dyn.gravity(q)
    for i in range(5):
        qi, qdi, qddi = q[i].numpy(), qd[i].numpy(), qdd[i].numpy()
        assert _rel(tau[i].numpy(), pin.rnea(pm, pd, qi, qdi, qddi)) < TOL
        M = pin.crba(pm, pd, qi)
        assert _rel(H[i].numpy(), np.triu(M) + np.triu(M, 1).T) < TOL
        assert _rel(g[i].numpy(), pin.computeGeneralizedGravity(pm, pd, qi)) < TOL


@pytest.mark.parametrize("fname", ["exo_arm.xml", "two_link_arm.xml"])
def test_coriolis_is_christoffel(dyns, fname):
    """C(q, qd) of every backend equals ChainDynamics' Christoffel matrix (autograd of its own H)
    and the torch path's Christoffel symbols (forward-mode autograd of the CRBA); H' - 2C is skew."""
    ref = ChainDynamics.from_xml_path(_path(fname))
    d = ref.dof
    q, qd, _ = _states(4, d, 3)
    C_ref = ref.coriolis(q, qd)
    for b in BACKENDS:
        torch.testing.assert_close(dyns[(fname, b)].coriolis(q, qd), C_ref, rtol=TOL, atol=TOL)
    tr = dyns[(fname, "torch")]
    torch.testing.assert_close(torch.einsum("...ijk,...k->...ij", tr.christoffel(q), qd), C_ref, rtol=TOL, atol=TOL)
    h = 1e-6
    Hdot = (tr.inertia(q + h * qd) - tr.inertia(q - h * qd)) / (2 * h)
    N = Hdot - 2 * tr.coriolis(q, qd)
    torch.testing.assert_close(N, -N.transpose(-1, -2), rtol=0, atol=1e-6)


def test_coriolis_backends_agree_on_stress_tree(dyns):
    """pin.computeCoriolisMatrix (Pinocchio backend), polarisation of mj_rne (MuJoCo backend), of the
    torch RNEA, and the torch Christoffel symbols all give the same C on the stress tree."""
    tr = dyns[("stress", "torch")]
    q, qd, _ = _states(3, tr.dof, 12)
    C_ref = torch.einsum("...ijk,...k->...ij", tr.christoffel(q), qd)
    for b in BACKENDS:
        torch.testing.assert_close(dyns[("stress", b)].coriolis(q, qd), C_ref, rtol=TOL, atol=TOL)


def test_gradcheck_torch_path(dyns):
    """First and second derivatives of the torch RNEA/CRBA against finite differences."""
    for f in ["exo_arm.xml", "stress"]:
        tr = dyns[(f, "torch")]
        q, qd, qdd = (x[:2].clone().requires_grad_(True) for x in _states(2, tr.dof, 4))
        assert torch.autograd.gradcheck(tr.inverse_dynamics, (q, qd, qdd))
        assert torch.autograd.gradcheck(tr.inertia, (q,))
        assert torch.autograd.gradcheck(tr.coriolis, (q, qd))
        assert torch.autograd.gradcheck(tr.gravity, (q,))
        assert torch.autograd.gradgradcheck(tr.inverse_dynamics, (q, qd, qdd))
    # g = dV/dq by autograd of the potential
    tr = dyns[("exo_arm.xml", "torch")]
    q = _states(3, 4, 5)[0].requires_grad_(True)
    (grad,) = torch.autograd.grad(tr.potential(q).sum(), q)
    torch.testing.assert_close(tr.gravity(q.detach()), grad, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_numpy_entries_and_potential(dyns, backend):
    dyn = dyns[("stress", backend)]
    ref = dyns[("stress", "pinocchio")]
    q, qd, v = (x[0] for x in _states(1, dyn.dof, 6))
    H, Cv, g = dyn.numpy_terms(q.numpy(), qd.numpy(), v.numpy())
    np.testing.assert_allclose(H, ref.inertia(q).numpy(), rtol=TOL, atol=TOL)
    np.testing.assert_allclose(Cv, (ref.coriolis(q, qd) @ v).numpy(), rtol=TOL, atol=TOL)
    np.testing.assert_allclose(g, ref.gravity(q).numpy(), rtol=TOL, atol=TOL)
    _, Cqd, _ = dyn.numpy_terms(q.numpy(), qd.numpy())
    np.testing.assert_allclose(Cqd, (ref.coriolis(q, qd) @ qd).numpy(), rtol=TOL, atol=TOL)
    # V differs between backends by at most a constant: compare differences of V
    qs = _states(3, dyn.dof, 7)[0]
    dv, dv_ref = dyn.potential(qs), ref.potential(qs)
    torch.testing.assert_close(dv - dv[0], dv_ref - dv_ref[0], rtol=TOL, atol=TOL)
    if backend != "torch":
        np.testing.assert_allclose(dyn.inverse_dynamics_np(q.numpy(), qd.numpy(), v.numpy()),
                                   ref.inverse_dynamics(q, qd, v).numpy(), rtol=TOL, atol=TOL)


def test_batch_shapes_dtype_and_state_dict(dyns, tmp_path):
    tr = dyns[("exo_arm.xml", "torch")]
    q, qd, qdd = (torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(8), dtype=F64) for _ in range(3))
    for b in BACKENDS:
        dyn = dyns[("exo_arm.xml", b)]
        assert dyn.inertia(q).shape == (2, 3, 4, 4)
        assert dyn.coriolis(q, qd).shape == (2, 3, 4, 4)
        assert dyn.inverse_dynamics(q, qd, qdd).shape == (2, 3, 4)
        assert dyn.inverse_dynamics(q[0, 0], qd[0, 0], qdd[0, 0]).shape == (4,)
    torch.testing.assert_close(tr.inverse_dynamics(q, qd, qdd)[1, 2], tr.inverse_dynamics(q[1, 2], qd[1, 2], qdd[1, 2]))
    path = tmp_path / "rb.pt"
    torch.save(tr.state_dict(), path)
    other = RigidBodyDynamics(_path("exo_arm.xml"))
    other.load_state_dict(torch.load(path, weights_only=True))
    torch.testing.assert_close(other.inverse_dynamics(q, qd, qdd), tr.inverse_dynamics(q, qd, qdd))
    f32 = RigidBodyDynamics(_path("exo_arm.xml")).to(torch.float32)
    tau32 = f32.inverse_dynamics(q.float(), qd.float(), qdd.float())
    assert tau32.dtype == torch.float32
    torch.testing.assert_close(tau32.double(), tr.inverse_dynamics(q, qd, qdd), rtol=1e-4, atol=1e-4)
    for b in ("pinocchio", "mujoco"):
        dyn = pickle.loads(pickle.dumps(dyns[("exo_arm.xml", b)]))
        torch.testing.assert_close(dyn.inertia(q), tr.inertia(q), rtol=TOL, atol=TOL)
        assert dyn.inertia(q.float()).dtype == torch.float32


def test_ctcpd_drop_in(dyns):
    """CTCPD and FeedbackLinearization on each backend give the torch-path and numpy-path actions
    of ChainDynamics."""
    ref = ChainDynamics.from_xml_path(_path("exo_arm.xml"))
    obs = torch.randn(21, generator=torch.Generator().manual_seed(9), dtype=F64).numpy()
    c_ref = CTCPD(ref, kp=50.0, kd=10.0, u_max=60.0)
    u_ref = c_ref.act(obs)
    parts = [torch.from_numpy(obs[i * 4:(i + 1) * 4]) for i in range(5)]
    f_ref = c_ref(*parts)
    for b in BACKENDS:
        ctrl = CTCPD(dyns[("exo_arm.xml", b)], kp=50.0, kd=10.0, u_max=60.0)
        np.testing.assert_allclose(ctrl.act(obs), u_ref, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(ctrl(*parts), f_ref, rtol=1e-10, atol=1e-10)
        fl, fl_ref = FeedbackLinearization(dyns[("exo_arm.xml", b)], kc=20.0), FeedbackLinearization(ref, kc=20.0)
        np.testing.assert_allclose(fl.act(obs), fl_ref.act(obs), rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(fl(*parts), fl_ref(*parts), rtol=1e-10, atol=1e-10)
    man = load_dynamics(_path("manipulandum.xml"), "pinocchio")
    H, g = man.constant_terms()
    np.testing.assert_allclose(H, np.diag([8.0, 2.0]), atol=1e-12)
    np.testing.assert_allclose(g, 0.0, atol=1e-12)
    assert dyns[("exo_arm.xml", "pinocchio")].constant_terms() is None


def test_bad_input(dyns):
    for b in BACKENDS:
        dyn = dyns[("exo_arm.xml", b)]
        with pytest.raises(ValueError, match="qd must have shape"):
            dyn.inverse_dynamics(torch.zeros(4, dtype=F64), torch.zeros(3, dtype=F64), torch.zeros(4, dtype=F64))
        with pytest.raises(ValueError, match="q must be a torch.Tensor"):
            dyn.inertia(np.zeros(4))
        with pytest.raises(ValueError, match="qdd"):
            dyn.inverse_dynamics(torch.zeros(4, dtype=F64), torch.zeros(4, dtype=F64),
                                 torch.tensor([0.0, float("inf"), 0.0, 0.0], dtype=F64))
        with pytest.raises(ValueError, match="q must"):
            dyn.gravity(torch.tensor([0.0, float("nan"), 0.0, 0.0], dtype=F64))
    fast = dyns[("exo_arm.xml", "pinocchio")]
    with pytest.raises(ValueError, match="q must have shape"):
        fast.inverse_dynamics_np(np.zeros(5), np.zeros(4), np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        fast.inverse_dynamics_np(np.zeros(4), np.array([0.0, np.nan, 0.0, 0.0]), np.zeros(4))
    man = load_dynamics(_path("manipulandum.xml"), "pinocchio")  # slide joints only: u does not depend on q
    with pytest.raises(ValueError, match="q must be finite"):
        man.inverse_dynamics_np(np.array([np.nan, 0.0]), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="v must be finite"):
        fast.numpy_terms(np.zeros(4), np.zeros(4), np.array([0.0, np.inf, 0.0, 0.0]))
    with pytest.raises(ValueError, match="not differentiable"):
        fast.inertia(torch.zeros(4, dtype=F64, requires_grad=True))
    with pytest.raises(ValueError, match="backend"):
        load_dynamics(_path("exo_arm.xml"), backend="rbdl")
    with pytest.raises(ValueError, match="xml"):
        load_dynamics("no such file.xml")
    damped = STRESS.replace('armature="0.01"', 'armature="0.01" damping="0.3"')
    ball = STRESS.replace('type="slide" axis="0.2 0.9 -0.1"', 'type="ball"')
    for b in BACKENDS:
        with pytest.raises(ValueError, match="damping"):
            load_dynamics(damped, backend=b)
        with pytest.raises(ValueError, match="ball"):
            load_dynamics(ball, backend=b)
