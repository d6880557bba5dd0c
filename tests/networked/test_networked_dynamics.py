"""The networked experiment's controller model: M(q) of the plant's MJCF by the Pinocchio fast path.

Oracles: MuJoCo's own ``mj_fullM`` at the simulated state (``MujocoPlant.mass``) and a closed loop
driven by MuJoCo's mass matrix instead (``load_dynamics(xml, "mujoco")``); a wrong model (M scaled)
is the negative control.
"""

from __future__ import annotations

import numpy as np
import pytest

from rehyb_torch.dynamics import load_dynamics
from rehyb_torch.networked.experiment import MujocoPlant, run_closed_loop


@pytest.fixture(scope="module")
def exo():
    from rehyb_envs.base import ASSETS
    from rehyb_envs.exo_arm import ellipse_reference

    return f"{ASSETS}/exo_arm.xml", ellipse_reference(period=6.0, repetitions=2)


def _plant(xml, ref) -> MujocoPlant:
    q0, qd0, _ = ref(0.0)
    return MujocoPlant(xml, q0, qd0)


class _Recorder:
    """Pinocchio M(q) next to the simulator's own M at the plant's current state, per call."""

    def __init__(self, xml: str, plant: MujocoPlant) -> None:
        self.fast, self.plant, self.dof, self.pairs = load_dynamics(xml, "pinocchio"), plant, plant.n, []

    def inertia_np(self, q: np.ndarray) -> np.ndarray:
        M = self.fast.inertia_np(q)
        assert np.array_equal(q, self.plant.data.qpos)  # evaluated at the plant's angle
        self.pairs.append((M, self.plant.mass()))
        return M


def test_controller_mass_matrix_is_the_mjcf_model_and_matches_mujoco(exo) -> None:
    xml, ref = exo
    plant = _plant(xml, ref)
    rec = _Recorder(xml, plant)
    run_closed_loop("rec", plant, ref, None, horizon=0.5, dynamics=rec)
    assert len(rec.pairs) == 500
    for M, M_mj in rec.pairs:
        assert np.abs(M - M_mj).max() <= 1e-10 * np.abs(M_mj).max()
    # the default (Pinocchio) and MuJoCo's mass matrix give the same closed loop
    fast = run_closed_loop("pin", _plant(xml, ref), ref, None, horizon=1.0)
    mj = run_closed_loop("mj", _plant(xml, ref), ref, None, horizon=1.0, dynamics=load_dynamics(xml, "mujoco"))
    np.testing.assert_allclose(fast.err, mj.err, rtol=1e-9, atol=1e-12)
    assert fast.err.max() < 0.05  # feedback linearisation tracks without learning

    class Scaled:
        dof, inner = 4, load_dynamics(xml, "pinocchio")

        def inertia_np(self, q):
            return 1.5 * self.inner.inertia_np(q)

    wrong = run_closed_loop("wrong", _plant(xml, ref), ref, None, horizon=1.0, dynamics=Scaled())
    assert np.abs(wrong.err - fast.err).max() > 1e-4  # the model matters


def test_controller_model_must_fit_the_plant(exo) -> None:
    xml, ref = exo
    from rehyb_envs.base import ASSETS

    with pytest.raises(ValueError, match="dynamics must provide inertia_np"):
        run_closed_loop("x", _plant(xml, ref), ref, None, horizon=0.01, dynamics=load_dynamics(f"{ASSETS}/two_link_arm.xml"))
    with pytest.raises(ValueError, match="dynamics must provide inertia_np"):
        run_closed_loop("x", _plant(xml, ref), ref, None, horizon=0.01, dynamics=object())
