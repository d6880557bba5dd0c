"""The shared model contract (tests/contract/model_contract.py) run over every model of the package.

One class per model, small sizes. Each factory's ``seed`` changes the training data, so a partial
or silent load would show up as changed predictions.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch
from model_contract import F32, F64, ModelContract

from rehyb_torch.control.online_learning import OnlineResidualLearner
from rehyb_torch.dynamics.planar_two_link import PlanarTwoLink, PlanarTwoLinkParams
from rehyb_torch.fes import OnlineStimulationMap, RecruitmentCurveMap
from rehyb_torch.fes.controller import MapController, PIDStimController
from rehyb_torch.fes.elbow import ElbowDynamics
from rehyb_torch.gp import ExactGP
from rehyb_torch.lagrangian.model import LagrangianGP
from rehyb_torch.loggp import LoGGP
from rehyb_torch.networked import GPHyper, NetworkConfig, NetworkedLoGGP
from rehyb_torch.networked.scheme import _digest
from rehyb_torch.stable.control import StabilisedModel
from rehyb_torch.stable.gpssm import GPSSM
from rehyb_torch.stable.lyapunov import NonparametricLyapunov, SOSLyapunov, WSAQFLyapunov

NAN = float("nan")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _xy(n: int, seed: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    X = torch.rand(n, 2, generator=_gen(seed), dtype=F64) * 4 - 2
    Y = (torch.sin(X[:, 0]) + torch.cos(X[:, 1])).unsqueeze(-1)
    return X.to(dtype), Y.to(dtype)


def _probes(dtype: torch.dtype) -> torch.Tensor:
    return torch.linspace(-1.5, 1.5, 14, dtype=F64).reshape(7, 2).to(dtype)


# ------------------------------------------------------------------------------ GP floor
class TestExactGP(ModelContract):
    checksummed = False  # hand-edited checkpoints (other data sizes) are a documented use

    def make_model(self, dtype, seed=0):
        X, Y = _xy(20, seed, dtype)
        return ExactGP(2, 1, dtype=dtype).set_data(X, Y)

    def make_fresh(self, dtype):
        return ExactGP(2, 1, dtype=dtype)

    def make_inputs(self, model):
        return (_probes(model.dtype),)

    def update(self, model):
        X, Y = _xy(3, 7, model.dtype)
        model.add_data(X, Y)

    def bad_calls(self, model):
        X, Y = _xy(5, 3, model.dtype)
        Xn = X.clone()
        Xn[1, 0] = NAN
        return [
            ("X", lambda m: m.set_data(Xn, Y)),
            ("Y", lambda m: m.set_data(X, torch.full_like(Y, math.inf))),
            ("Xn", lambda m: m.add_data(X[:, :1], Y)),
            ("Xs", lambda m: m.predict(Xn)),
        ]

    def inconsistent(self, sd):
        # finite, but sigma_f^2 = exp(800) overflows: the loaded GP does not factorise
        # (edited by hand, so without its checksum, as docs/gp.md says)
        edited = {k: v for k, v in sd.items() if k != "checksum"}
        return {"no_factor": ({**edited, "kernel.raw_log_signal_std": torch.full_like(sd["kernel.raw_log_signal_std"], 400.0)},
                              "factorise")}


class TestLoGGP(ModelContract):
    def make_model(self, dtype, seed=0):
        m = LoGGP(2, 1, n_bar=10, dtype=dtype)
        X, Y = _xy(60, seed, dtype)
        m.update(X, Y)
        return m

    def make_fresh(self, dtype):
        return LoGGP(2, 1, n_bar=10, dtype=dtype)

    def make_inputs(self, model):
        return (_probes(model.X.dtype),)

    def update(self, model):
        model.update(*_xy(5, 7, model.X.dtype))

    def bad_calls(self, model):
        X, Y = _xy(4, 3, model.X.dtype)
        Xn = X.clone()
        Xn[2, 1] = math.inf
        return [
            ("x", lambda m: m.update(Xn, Y)),
            ("y", lambda m: m.update(X, torch.full_like(Y, NAN))),
            ("x", lambda m: m.update(X[:, :1], Y)),
            ("x", lambda m: m.predict(Xn)),
        ]


# ------------------------------------------------------------------------------ networked
class _Circle:
    def __call__(self, ts):
        w = 2 * math.pi / 3.0
        return torch.stack([torch.cos(w * ts), torch.sin(w * ts)], -1).to(F64)


class TestNetworkedLoGGP(ModelContract):
    # the leaves are plain tensors held by the scheme's stores, outside the module tree; .to(dtype)
    # re-decodes them at the new dtype (NetworkedLoGGP._apply)

    def _make(self, dtype):
        cfg = NetworkConfig(m_bar=300, bandwidth=2000.0, delay=0.05, n_bar=20, period=3.0, n_s=50, stop_rule="none", seed=0)
        return NetworkedLoGGP(GPHyper((0.5, 0.5), 1.0, 0.05), 1, cfg, reference=_Circle(), theta_const=0.15,
                              L_ref=2.1, dtype=dtype)

    def _drive(self, m, k0, k1, seed):
        g = _gen(seed)
        for k in range(k0, k1):
            t = 0.01 * k
            m.tick(t)
            w = 2 * math.pi / 3.0
            x = torch.tensor([math.cos(w * t), math.sin(w * t)], dtype=F64) + 0.05 * torch.randn(2, generator=g, dtype=F64)
            y = (torch.sin(x[0]) + torch.cos(x[1])).reshape(1)
            m.observe(x.to(m.dtype), y.to(m.dtype), t)

    def make_model(self, dtype, seed=0):
        m = self._make(dtype)
        self._drive(m, 0, 90 + 20 * seed, seed)
        return m

    def make_fresh(self, dtype):
        return self._make(dtype)

    def make_inputs(self, model):
        a = torch.tensor([0.3, 1.2, 2.0], dtype=F64)  # on the reference circle, where the data are
        return tuple(torch.stack([a.cos(), a.sin()], -1).to(model.dtype))

    def predict(self, model, inputs):
        outs = [model.predict(x) for x in inputs]
        return torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs])

    def update(self, model):
        k = round(model._t_last / 0.01) + 1
        self._drive(model, k, k + 5, 3)

    def test_to_dtype_with_transfers_in_the_links(self):
        """``.to(float32)`` while uploads/downloads are in flight: those arrive in float64 and are
        converted on receipt; afterwards every leaf at every owner is float32, no sample is lost or
        duplicated, and the model keeps learning (its predictions stay within float32 rounding of
        the float64 twin's)."""
        m32, m64 = self.make_model(F64), self.make_model(F64)
        k = round(m32._t_last / 0.01) + 1
        in_flight = [msg for link in (m32.up, m32.down) for msg in link.in_transit()]
        m32.to(F32)
        for m in (m32, m64):
            self._drive(m, k, k + 400, 5)
        assert in_flight, "the scenario must have transfers in the links at the .to() call"
        assert {lf.X.dtype for lf in m32.all_leaves().values()} == {F32}
        assert m32.audit() == {"lost_samples": 0, "duplicated_samples": 0}
        assert m32.n_samples == m64.n_samples
        a32, a64 = self.predict(m32, self.make_inputs(m32)), self.predict(m64, self.make_inputs(m64))
        torch.testing.assert_close(a32[0].double(), a64[0], rtol=1e-3, atol=1e-3)

    def bad_calls(self, model):
        x = torch.zeros(2, dtype=model.dtype)
        y = torch.zeros(1, dtype=model.dtype)
        return [
            ("x", lambda m: m.predict(torch.tensor([NAN, 0.0], dtype=m.dtype))),
            ("x", lambda m: m.observe(torch.zeros(3, dtype=m.dtype), y, 2.0)),
            ("finite", lambda m: m.tick(math.inf)),
            ("backwards", lambda m: m.tick(0.0)),
            ("finite", lambda m: m.observe(x, y, NAN)),
        ]

    def corruptions(self, sd):
        def redigest(s):
            ex = s["_extra_state"]
            ex["digest"] = _digest({k: v for k, v in ex.items() if k != "digest"})
            return s

        lid = next(iter(sd["_extra_state"]["resident"]))
        flipped = copy.deepcopy(sd)
        flipped["_extra_state"]["resident"][lid]["X"].view(torch.uint8)[3] ^= 0xFF
        nan = copy.deepcopy(sd)
        nan["_extra_state"]["resident"][lid]["Y"][:] = NAN
        shape = copy.deepcopy(sd)
        shape["_extra_state"]["resident"][lid]["X"] = torch.zeros(3, 5, dtype=F64)
        return {
            "flipped_bytes": (flipped, "digest"),
            "nan": (redigest(nan), "finite"),
            "shape": (redigest(shape), "shape|X"),
            "missing": ({k: v for k, v in sd.items() if k != "_extra_state"}, "_extra_state"),
        }



# ------------------------------------------------------------------------------ residual learner
def _arm() -> PlanarTwoLink:
    return PlanarTwoLink(PlanarTwoLinkParams.uniform_rods(m=1.3, l=0.7, g=9.81, gravity="-y"))


class TestOnlineResidualLearner(ModelContract):
    changes_on_reject = ("num_rejected",)

    def _make(self, dtype):
        return OnlineResidualLearner(_arm(), 2, n_bar=15, dtype=dtype, input_limit=1e3)

    def _stream(self, m, n, seed):
        g = _gen(seed)
        for k in range(n):
            q, qd, qdd = (torch.randn(2, generator=g, dtype=F64) * 0.5 for _ in range(3))
            u = torch.tensor([-3.0 * float(q[0]), 2.0 * math.sin(2 * float(q[1]))], dtype=F64) + 0.1 * qd
            m.observe(q.to(m.dtype_), qd.to(m.dtype_), qdd.to(m.dtype_), 0.01 * k, u.to(m.dtype_))

    def make_model(self, dtype, seed=0):
        m = self._make(dtype)
        self._stream(m, 40, seed)
        return m

    def make_fresh(self, dtype):
        return self._make(dtype)

    def make_inputs(self, model):
        P = _probes(model.dtype_)
        return tuple((P[i], P[i + 1], 0.2) for i in range(0, 6, 2))

    def predict(self, model, inputs):
        return (torch.stack([model.feedforward(q, qd, t) for q, qd, t in inputs]),)

    def update(self, model):
        self._stream(model, 3, 11)

    def bad_calls(self, model):
        z = torch.zeros(2, dtype=model.dtype_)
        n = torch.tensor([NAN, 0.0], dtype=model.dtype_)
        return [
            ("q", lambda m: m.observe(n, z, z, 0.5, z)),
            ("u", lambda m: m.observe(z, z, z, 0.5, torch.zeros(3, dtype=m.dtype_))),
            ("qdd", lambda m: m.observe(z, z, n, 0.5, z)),
            ("t", lambda m: m.observe(z, z, z, -1.0, z)),
            ("qd", lambda m: m.feedforward(z, n, 0.5)),
        ]

    def inconsistent(self, sd):
        # the LoG-GP submodule loads (buffers, generator, routing lists) before the learner's own
        # check rejects the negative scale: all of it must be rolled back
        return {"scale": ({**sd, "input_transform.scale": -sd["input_transform.scale"]}, "scale"),
                "limit": ({**sd, "feedforward_limit": torch.zeros_like(sd["feedforward_limit"])}, "feedforward_limit")}


# ------------------------------------------------------------------------------ Lagrangian GP
class TestLagrangianGP(ModelContract):
    rtol32, atol32 = 1e-2, 1e-3

    def make_model(self, dtype, seed=0):
        g = _gen(seed)
        q, qd, qdd = (torch.randn(6, 2, generator=g, dtype=F64) for _ in range(3))
        tau = torch.stack([torch.sin(q[:, 0]) + 0.5 * qdd[:, 0], 0.3 * torch.sin(q[:, 1]) + 0.2 * qdd[:, 1]], -1)
        m = LagrangianGP(2, dtype=dtype, kinetic_lengthscale=1.5, gravity_lengthscale=1.5)
        return m.set_data(q.to(dtype), qd.to(dtype), qdd.to(dtype), tau.to(dtype))

    def make_fresh(self, dtype):
        return LagrangianGP(2, dtype=dtype, kinetic_lengthscale=1.5, gravity_lengthscale=1.5)

    def make_inputs(self, model):
        P = _probes(model.raw_chol_T.dtype)
        return P[:4], P[1:5] * 0.5, P[2:6]

    def predict(self, model, inputs):
        q, qd, qdd = inputs
        return model.predict_torque(q, qd, qdd), model.potential(q)

    def update(self, model):
        q = torch.zeros(3, 2, dtype=model.raw_chol_T.dtype) + 0.3
        model.set_data(q, q, q, q)

    def bad_calls(self, model):
        z = torch.zeros(4, 2, dtype=model.raw_chol_T.dtype)
        n = z.clone()
        n[1, 1] = NAN
        return [
            ("q", lambda m: m.set_data(n, z, z, z)),
            ("tau", lambda m: m.set_data(z, z, z, z[:3])),
            ("qd", lambda m: m.predict_torque(z, n, z)),
            ("q", lambda m: m.predict_torque(torch.zeros(4, 3, dtype=z.dtype), z, z)),
        ]

    def inconsistent(self, sd):
        return {"rows": ({**sd, "Y": sd["Y"][:-1]}, "rows"),
                "factor": ({**sd, "chol": sd["chol"][:-1, :-1]}, "chol"),
                "not_a_factor": ({**sd, "chol": -sd["chol"]}, "Cholesky")}


# ------------------------------------------------------------------------------ stable GP DS
def _pairs(seed: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Three chains of a contracting, non-normal spiral toward the origin, ``x_{k+1} = A x_k``
    (``|A| > 1``: ``|x|^2`` is not a Lyapunov function of it, so the candidates have to learn)."""
    A = torch.tensor([[0.85, 0.5], [-0.1, 0.8]], dtype=F64)
    x = torch.randn(3, 2, generator=_gen(seed), dtype=F64)
    x = 1.5 * x / x.norm(dim=-1, keepdim=True)
    xs = [x]
    for _ in range(8):
        xs.append(xs[-1] @ A.T)
    T = torch.stack(xs, 1)  # [3, 9, 2]
    return T[:, :-1].reshape(-1, 2).to(dtype), T[:, 1:].reshape(-1, 2).to(dtype)


class _StableInputs:
    rtol32, atol32 = 1e-3, 1e-3

    def make_inputs(self, model):
        dtype = next(iter(model.buffers())).dtype if not hasattr(model, "scale") else model.scale.dtype
        return (_probes(dtype) * 0.8,)

    def predict(self, model, inputs):
        with torch.no_grad():
            return (model(*inputs),)


class TestGPSSM(_StableInputs, ModelContract):
    def make_model(self, dtype, seed=0):
        return GPSSM(2, dtype=dtype, regulariser=1e-6).fit(*_pairs(seed, dtype), optimise=False)

    def make_fresh(self, dtype):
        return GPSSM(2, dtype=dtype, regulariser=1e-6)

    def update(self, model):
        model.fit(*_pairs(5, model.X.dtype), optimise=False)

    def bad_calls(self, model):
        xk, xk1 = _pairs(0, model.X.dtype)
        n = xk1.clone()
        n[0, 0] = NAN
        return [
            ("x_k1", lambda m: m.fit(xk, n)),
            ("same shape", lambda m: m.fit(xk, xk1[:4])),
            ("x must have shape", lambda m: m(torch.zeros(3, 3, dtype=xk.dtype))),
        ]

    def inconsistent(self, sd):
        return {"points": ({**sd, "alpha": sd["alpha"][:, :-1]}, "same number")}


class _LyapunovContract(_StableInputs):
    def bad_calls(self, model):
        xk, xk1 = _pairs(0, model.scale.dtype)
        n = xk1.clone()
        n[0, 0] = math.inf
        return [
            ("x_k1", lambda m: m.fit(xk, n)),
            ("x_k", lambda m: m.fit(xk[:, :1], xk1)),
            ("x must have shape", lambda m: m(torch.zeros(3, 3, dtype=xk.dtype))),
        ]


class TestNonparametricLyapunov(_LyapunovContract, ModelContract):
    rtol32, atol32 = 1e-2, 1e-2  # eq. (14) solved in float32 with a 1e-6 regulariser

    def make_model(self, dtype, seed=0):
        return NonparametricLyapunov(2, dtype=dtype, regulariser=1e-6).fit(*_pairs(seed, dtype), optimise=False)

    def make_fresh(self, dtype):
        return NonparametricLyapunov(2, dtype=dtype, regulariser=1e-6)

    def update(self, model):
        model.fit(*_pairs(5, model.scale.dtype), optimise=False)

    def inconsistent(self, sd):
        return {"centres": ({**sd, "w": sd["w"][:-1]}, "same number")}


class TestWSAQFLyapunov(_LyapunovContract, ModelContract):
    rtol32, atol32 = 1e-2, 1e-2  # 8 Adam steps in float32 vs float64 drift apart slightly

    def make_model(self, dtype, seed=0):
        return WSAQFLyapunov(dtype=dtype).fit(*_pairs(seed, dtype), steps=8, restarts=1, generator=_gen(seed))

    def make_fresh(self, dtype):
        return WSAQFLyapunov(dtype=dtype)

    def update(self, model):
        model.fit(*_pairs(5, model.scale.dtype), steps=3, restarts=1, generator=_gen(5))


class TestSOSLyapunov(_LyapunovContract, ModelContract):
    rtol32, atol32 = 1e-2, 1e-2

    def make_model(self, dtype, seed=0):
        return SOSLyapunov(dtype=dtype).fit(*_pairs(seed, dtype), steps=8, restarts=1, generator=_gen(seed))

    def make_fresh(self, dtype):
        return SOSLyapunov(dtype=dtype)

    def update(self, model):
        model.fit(*_pairs(5, model.scale.dtype), steps=3, restarts=1, generator=_gen(5))


class TestStabilisedModel(_StableInputs, ModelContract):
    rtol32, atol32 = 1e-2, 1e-2  # an SQP solution: float32 stops at a nearby point

    def make_model(self, dtype, seed=0):
        xk, xk1 = _pairs(seed, dtype)
        nominal = GPSSM(2, dtype=dtype, regulariser=1e-6).fit(xk, xk1, optimise=False)
        V = NonparametricLyapunov(2, dtype=dtype, regulariser=1e-6).fit(xk, xk1, optimise=False)
        return StabilisedModel(nominal, V, xk)

    def make_inputs(self, model):
        return (_probes(model.candidates.dtype) * 0.8,)

    def bad_calls(self, model):
        return [("x must have shape", lambda m: m.control(torch.zeros(3, dtype=m.candidates.dtype)))]

    def inconsistent(self, sd):
        return {"candidates": ({**sd, "candidate_values": sd["candidate_values"][:-1]}, "same number"),
                "nominal": ({**sd, "nominal.Y": sd["nominal.Y"][:-1]}, "same number")}


# ------------------------------------------------------------------------------ FES
def _cal(seed: int = 0) -> RecruitmentCurveMap:
    g = _gen(seed)
    stim = torch.linspace(15.0, 48.0, 12, dtype=F64)
    q = torch.rand(12, generator=g, dtype=F64) * 1.4
    tau = (0.08 + 0.01 * seed) * torch.relu(stim - 22.0) + 0.1 + 0.5 * q
    return RecruitmentCurveMap().fit(stim, q, tau, grid=67, posture_term=True)


def _fes_probe():
    q = torch.tensor([0.4, 0.9, 1.3], dtype=F64)
    return q, 0.1 * q, torch.tensor([25.0, 32.0, 40.0], dtype=F64), torch.tensor([0.5, 1.0, 1.5], dtype=F64)


class TestRecruitmentCurveMap(ModelContract):
    dtypes = (F64,)  # the stimulation pipeline computes in float64 by design
    checksummed = False  # five scalars, covered by the CRC-32 of the map or controller around it

    def make_model(self, dtype, seed=0):
        return _cal(seed)

    def make_fresh(self, dtype):
        return RecruitmentCurveMap()

    def make_inputs(self, model):
        return _fes_probe()[:3]

    def predict(self, model, inputs):
        return (model(*inputs),)

    def bad_calls(self, model):
        s = torch.linspace(15.0, 48.0, 6, dtype=F64)
        n = s.clone()
        n[2] = NAN
        return [("finite", lambda m: m.fit(n, s * 0, s)), ("stim|N", lambda m: m.fit(s[:2], s[:2] * 0, s[:2]))]


class TestOnlineStimulationMap(ModelContract):
    dtypes = (F64,)
    changes_on_reject = ("n_rejected",)

    def _stream(self, m, n, seed):
        g = _gen(seed)
        for k in range(n):
            t = 0.02 * k
            q = 0.6 + 0.4 * math.sin(0.7 * t + seed)
            stim = 25.0 + 15.0 * float(torch.rand((), generator=g, dtype=F64))
            tau = float(m.calibration(torch.tensor(q, dtype=F64), torch.tensor(0.0, dtype=F64), torch.tensor(stim, dtype=F64)))
            m.update(q, 0.1, stim, t, tau + 0.2 * math.sin(q) - 0.002 * t)

    def make_model(self, dtype, seed=0):
        m = OnlineStimulationMap(_cal(seed), n_bar=15)
        self._stream(m, 40, seed)
        return m

    def make_fresh(self, dtype):
        return OnlineStimulationMap(RecruitmentCurveMap(), n_bar=15)

    def make_inputs(self, model):
        return _fes_probe()

    def update(self, model):
        self._stream(model, 3, 9)

    def bad_calls(self, model):
        return [
            ("finite", lambda m: m.update(NAN, 0.0, 30.0, 1.0, 0.5)),
            ("finite", lambda m: m.update(0.5, 0.0, 30.0, 1.0, math.inf)),
            ("scalar", lambda m: m.update(torch.zeros(2), 0.0, 30.0, 1.0, 0.5)),
        ]


def _obs(k: int, seed: int) -> list[float]:
    t = 0.02 * k
    return [0.6 + 0.1 * math.sin(t + seed), 0.1, 0.6, 0.0, 0.0, t, 30.0 + 0.1 * k]


class _Stepped:
    """Controllers: the 'prediction' is the next stimulation command, taken on a copy."""

    dtypes = (F64,)

    def make_inputs(self, model):
        return (_obs(41, 0), 0.2)

    def predict(self, model, inputs):
        c = copy.deepcopy(model)
        stim, _ = c.step(*inputs)
        return (torch.tensor(stim, dtype=F64),)

    def update(self, model):
        model.step(_obs(45, 0), 0.3)

    def bad_calls(self, model):
        return [("obs must have shape", lambda m: m.step([0.5, 0.0], 0.0))]


class TestMapController(_Stepped, ModelContract):
    nonfinite_keys = ("stim_eff_prev",)

    def _make(self, cal):
        return MapController(ElbowDynamics(), OnlineStimulationMap(cal, n_bar=15), cal, dt=0.02)

    def make_model(self, dtype, seed=0):
        c = self._make(_cal(seed))
        c.reset_filter(30.0, 30.0)
        for k in range(40):
            c.step(_obs(k, seed), 0.3)
        return c

    def make_fresh(self, dtype):
        return self._make(RecruitmentCurveMap())

    def inconsistent(self, sd):
        # the map and its LoG-GP load, then the safety layer's check rejects the limits
        return {"stim_max": ({**sd, "safety.stim_max": -sd["safety.stim_max"]}, "stim_max"),
                "stim_prev": ({**sd, "safety.stim_prev": sd["safety.stim_max"] + 1.0}, "stim_prev")}


class TestPIDStimController(_Stepped, ModelContract):
    def make_model(self, dtype, seed=0):
        c = PIDStimController()
        for k in range(20 + 10 * seed):
            c.step(_obs(k, seed), 0.0)
        return c

    def make_fresh(self, dtype):
        return PIDStimController()
