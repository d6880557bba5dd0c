"""Property-based (hypothesis): finite outliers streamed between normal samples never make the online
residual learner (paper 1 eqs. (10)-(13)) raise on a normal sample, are rejected as documented
(``ValueError``, counted in ``num_rejected``, model and acceleration filter untouched), and leave the
feedforward at normal states exactly that of the clean stream, within a bound computed from the
normal labels. Signed zeros in the normal samples change nothing. (The FES map's own outlier
properties are in ``tests/fes/test_fes_outliers.py``.)"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rehyb_torch.control.online_learning import OnlineResidualLearner
from rehyb_torch.dynamics import PlanarTwoLink, PlanarTwoLinkParams

T64 = torch.float64
N = 40
DYN = PlanarTwoLink(PlanarTwoLinkParams.uniform_rods(m=1.3, l=0.7, g=9.81, gravity="-y"))


def _patient(q: np.ndarray, qd: np.ndarray, t: float) -> np.ndarray:
    """Smooth patient torque (the label the learner should recover), |y| <= ~5 N m."""
    return np.array([-3.0 * q[0] - 0.8 * qd[0] + 0.02 * t, 2.0 * math.sin(2 * q[1]) - 0.5 * qd[1]])


def _stream() -> list[tuple[np.ndarray, ...]]:
    """``N`` normal ticks ``(q, qd, qdd, t, u)``; exact zeros in qd and qdd (at rest, constant speed)."""
    rng = np.random.default_rng(0)
    out = []
    for k in range(N):
        q, qd, qdd = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), rng.uniform(-2, 2, 2)
        if k % 4 == 0:
            qd[:] = 0.0
        if k % 3 == 0:
            qdd[1] = 0.0
        with torch.no_grad():
            uhat = DYN.inverse_dynamics(torch.from_numpy(q), torch.from_numpy(qd), torch.from_numpy(qdd)).numpy()
        out.append((q, qd, qdd, 0.02 * k, uhat + _patient(q, qd, 0.02 * k)))
    return out


STREAM = _stream()
Y_MAX = float(np.max(np.abs([_patient(q, qd, t) for q, qd, _, t, _ in STREAM])))
PROBES = [(q, qd, qdd, t) for q, qd, qdd, t, _ in STREAM[::5]]  # normal states


def _learner() -> OnlineResidualLearner:
    # the defaults under test: target_limit 1e4, input_limit 1000 length scales, filtered acceleration,
    # LoG-GP with RPROP; small N_bar so that the stream splits leaves
    return OnlineResidualLearner(DYN, 2, n_bar=12, seed=3)


def _neg_zero(v: np.ndarray) -> np.ndarray:
    return np.where(v == 0.0, -0.0, v)


# a finite outlier outside the documented plausible range: (tick, field, coordinate, magnitude, sign)
# u: |y| = |u - u_hat| > target_limit = 1e4; q, qd: scaled input > 1000; qdd: measured acceleration > 1000
HUGE = st.one_of(st.floats(min_value=2e4, max_value=1e308, allow_nan=False, allow_infinity=False),
                 st.sampled_from([1e300, 1.7e308, 2e4, 1e30]))
OUTLIER = st.tuples(st.integers(0, N - 1), st.sampled_from(["u", "q", "qd", "qdd"]), st.integers(0, 1), HUGE,
                    st.sampled_from([-1.0, 1.0]))


def _run(learner: OnlineResidualLearner, outliers: list, signed_zero: bool) -> list[torch.Tensor]:
    at: dict[int, list] = {}
    for k, field, j, mag, sign in outliers:
        at.setdefault(k, []).append((field, j, mag * sign))
    for k, (q, qd, qdd, t, u) in enumerate(STREAM):
        for field, j, v in at.get(k, []):
            bad = {"q": q.copy(), "qd": qd.copy(), "qdd": qdd.copy(), "u": u.copy()}
            bad[field][j] = v
            rejected_before = int(learner.num_rejected)
            with pytest.raises(ValueError, match="plausible"):
                learner.observe(bad["q"], bad["qd"], bad["qdd"], t, bad["u"], qdd_ref=qdd)
            assert int(learner.num_rejected) == rejected_before + 1
        if signed_zero:
            q, qd, qdd, t = _neg_zero(q), _neg_zero(qd), _neg_zero(qdd), -0.0 if t == 0.0 else t
        learner.observe(q, qd, qdd, t, u, qdd_ref=qdd)  # a normal sample never raises
        learner.feedforward(q, qd, t, qdd)
    return [learner.feedforward(q, qd, t, qdd) for q, qd, qdd, t in PROBES]


CLEAN: list[torch.Tensor] = []


def _clean() -> list[torch.Tensor]:
    if not CLEAN:
        CLEAN.extend(_run(_learner(), [], False))
    return CLEAN


@settings(max_examples=15, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(outliers=st.lists(OUTLIER, min_size=1, max_size=8), signed_zero=st.booleans())
def test_outliers_between_normal_samples_are_rejected_and_never_poison(outliers, signed_zero):
    learner = _learner()
    got = _run(learner, outliers, signed_zero)
    assert int(learner.num_rejected) == len(outliers) and int(learner.num_updates) == N
    for a, b in zip(got, _clean()):
        assert bool(torch.isfinite(a).all())
        assert torch.equal(a, b)  # exactly the clean stream's feedforward
        assert float(a.abs().max()) <= 2.0 * Y_MAX  # the bound computed from the normal labels


def test_acceleration_spike_inside_the_filter_range_cannot_lock_the_learner_out():
    """A spike below the label limit but outside the acceleration range used to be learned and push
    the filter state out of the input range, after which every tick raised; now it is rejected."""
    learner = OnlineResidualLearner(DYN, 2, n_bar=12, target_limit=None)
    q, qd, qdd, t, u = STREAM[0]
    learner.observe(q, qd, qdd, t, u)
    state = learner.accel_state.clone()
    with pytest.raises(ValueError, match="qdd .*plausible input range"):
        learner.observe(q, qd, np.array([0.0, 5e4]), 0.02, u)
    assert torch.equal(learner.accel_state, state)  # the filter is untouched
    for k, (q, qd, qdd, t, u) in enumerate(STREAM[1:10], start=1):
        learner.observe(q, qd, qdd, t, u)
        assert bool(torch.isfinite(learner.feedforward(q, qd, t)).all())
    assert int(learner.num_rejected) == 1 and int(learner.num_updates) == 10


def test_default_label_limit_is_documented_and_configurable():
    learner = OnlineResidualLearner(DYN, 2, n_bar=12)
    assert learner.target_limit == 1e4
    q, qd, qdd, t, u = STREAM[1]
    with pytest.raises(ValueError, match="plausible range"):
        learner.observe(q, qd, qdd, t, u + np.array([2e4, 0.0]))
    loose = OnlineResidualLearner(DYN, 2, n_bar=12, target_limit=None)  # no limit, on request
    loose.observe(q, qd, qdd, t, u + np.array([2e4, 0.0]))
    assert int(loose.num_updates) == 1


def test_time_beyond_the_input_range_is_normal_in_a_long_session():
    """t grows monotonically (unit time scale: 1000 length scales = 16.7 min): an hour-long session
    is not an outlier; time is only required to be finite and >= 0."""
    learner = OnlineResidualLearner(DYN, 2, n_bar=12)
    for k, (q, qd, qdd, _, u) in enumerate(STREAM):
        t = 900.0 + 70.0 * k  # up to 3630 s
        learner.observe(q, qd, qdd, t, u)
        assert bool(torch.isfinite(learner.feedforward(q, qd, t)).all())
    assert int(learner.num_rejected) == 0 and int(learner.num_updates) == N
    with pytest.raises(ValueError, match="finite scalar time"):
        learner.observe(q, qd, qdd, math.inf, u)
