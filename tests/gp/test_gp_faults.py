"""Exact GP under faults: conditioning (loud jitter), overflowing likelihood, transactional and
validated loading, deep copy and pickle. Oracles: the exact duplicate reduction in numpy, numpy
closed forms, bit-for-bit comparison with the state before a rejected load."""

from __future__ import annotations

import copy
import io
import math
import pickle
import warnings

import numpy as np
import pytest
import torch

from rehyb_torch.gp import ExactGP, NumericalWarning, fit_hyperparameters
from rehyb_torch.gp.numerics import pivot_condition, solve_cholesky

D64 = torch.float64


def _duplicated(seed: int = 0, n_unique: int = 30, reps: int = 50):
    g = torch.Generator().manual_seed(seed)
    U = torch.rand(n_unique, 2, generator=g, dtype=D64) * 4 - 2
    X = U.repeat(reps, 1)  # 1,500 inputs, every one duplicated 50 times
    Y = torch.sin(X[:, :1]) + 0.3 * X[:, 1:] + 1e-7 * torch.randn(X.shape[0], 1, generator=g, dtype=D64)
    Xs = torch.rand(20, 2, generator=g, dtype=D64) * 4 - 2
    return U, X, Y, Xs


def _reduced_oracle(U, Y, Xs, reps, ls, noise_var):
    """Exact identity: m duplicates of x with noise s^2 act like one observation of their mean with
    noise s^2 / m. The reduced 30 x 30 system is well conditioned (solved in numpy)."""
    u, x, xs = U.numpy(), U.numpy(), Xs.numpy()
    ybar = Y.numpy().reshape(reps, -1, 1).mean(0)

    def k(a, b):
        return np.exp(-0.5 * (((a[:, None] - b[None]) / ls) ** 2).sum(-1))

    Kt = k(u, x) + noise_var / reps * np.eye(len(u))
    assert np.linalg.cond(Kt) < 1e10
    return k(xs, u) @ np.linalg.solve(Kt, ybar)


def test_duplicated_inputs_tiny_noise_predict_like_the_oracle_and_jitter_is_loud():
    U, X, Y, Xs = _duplicated()
    oracle = _reduced_oracle(U, Y, Xs, 50, 0.7, 1e-14)
    gp = ExactGP(2, 1, noise_std=1e-7)
    gp.kernel.lengthscale = 0.7
    with pytest.warns(NumericalWarning, match="jitter"):
        gp.set_data(X, Y)
    assert gp.jitter_events == 1 and 0 < gp.jitter_added.item() < 1e-10
    err = np.abs(gp.predict(Xs)[0].numpy() - oracle).max()
    assert err < 1e-7
    # the plain factor exists but is not trustworthy: without the check the error is much larger
    raw = ExactGP(2, 1, noise_std=1e-7, max_condition=math.inf)
    raw.kernel.lengthscale = 0.7
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no jitter, no warning
        raw.set_data(X, Y)
    assert raw.jitter_added.item() == 0
    assert np.abs(raw.predict(Xs)[0].numpy() - oracle).max() > 10 * err


def test_pivot_condition_is_a_lower_bound_of_the_condition_number():
    g = torch.Generator().manual_seed(1)
    for scale in (1e-2, 1e-6, 1e-10):
        B = torch.randn(40, 40, generator=g, dtype=D64)
        A = B @ B.T + scale * torch.eye(40, dtype=D64)
        L = torch.linalg.cholesky(A)
        ratio = float(pivot_condition(L, A.diagonal()))
        assert 1.0 <= ratio <= float(torch.linalg.cond(A)) * (1 + 1e-8)
        r = torch.randn(40, generator=g, dtype=D64)
        np.testing.assert_allclose(solve_cholesky(L, r).numpy(), np.linalg.solve(A.numpy(), r.numpy()), rtol=1e-6 / scale * 1e-6)


def test_add_data_of_duplicates_goes_through_the_condition_check():
    U, X, Y, Xs = _duplicated()
    gp = ExactGP(2, 1, noise_std=1e-7)
    gp.kernel.lengthscale = 0.7
    gp.set_data(X[:30], Y[:30])  # unique points: well conditioned, no jitter
    assert gp.jitter_added.item() == 0 and gp.jitter_events == 0
    with pytest.warns(NumericalWarning):
        gp.add_data(X[30:], Y[30:])
    oracle = _reduced_oracle(U, Y, Xs, 50, 0.7, 1e-14)
    assert np.abs(gp.predict(Xs)[0].numpy() - oracle).max() < 1e-7


def test_max_condition_validated():
    with pytest.raises(ValueError, match="max_condition"):
        ExactGP(2, 1, max_condition=0.5)
    with pytest.raises(ValueError, match="max_condition"):
        ExactGP(2, 1, max_condition=float("nan"))


def test_huge_finite_targets_predict_but_the_likelihood_raises_clearly():
    g = torch.Generator().manual_seed(0)
    X = torch.rand(20, 1, generator=g, dtype=D64)
    Y = 1e200 * (1 + torch.rand(20, 1, generator=g, dtype=D64))
    gp = ExactGP(1, 1, noise_std=0.1).set_data(X, Y)
    mean, var = gp.predict(X)
    assert torch.isfinite(mean).all() and torch.isfinite(var).all()
    with pytest.raises(ValueError, match="standardise Y"):
        gp.log_marginal_likelihood()
    with pytest.raises(ValueError, match="standardise Y"):
        gp.lml_and_grad()
    before = [p.detach().clone() for p in gp.parameters()]
    with pytest.raises(ValueError, match="standardise Y"):
        fit_hyperparameters(gp, "adam", steps=3)
    assert all(torch.equal(a, b) for a, b in zip(before, gp.parameters()))
    # scaled back to ordinary magnitudes the same data give a finite likelihood
    assert torch.isfinite(ExactGP(1, 1, noise_std=0.1).set_data(X, Y / 1e200).log_marginal_likelihood()).all()


# ---------------------------------------------------------------------------------- loading
def _fitted(seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(30, 3, generator=g, dtype=D64)
    Y = torch.stack([torch.sin(3 * X[:, 0]), X[:, 1] * X[:, 2]], -1)
    gp = ExactGP(3, 2, noise_std=0.1)
    gp.kernel.lengthscale = torch.tensor([[0.5, 0.7, 0.9], [1.0, 0.6, 0.8]], dtype=D64)
    gp.set_data(X, Y)
    return gp, torch.rand(7, 3, generator=g, dtype=D64)


def _frozen(gp):
    return {k: v.clone() for k, v in gp.state_dict().items()}


def _identical(gp, sd, Xs, pred):
    now = gp.state_dict()
    assert now.keys() == sd.keys()
    for k in sd:
        assert now[k].shape == sd[k].shape and torch.equal(now[k], sd[k]), k
    m, v = gp.predict(Xs)
    assert torch.equal(m, pred[0]) and torch.equal(v, pred[1])


def _bad_checkpoints(good):
    nanX = dict(good)
    nanX["train_X"] = good["train_X"].clone()
    nanX["train_X"][3, 1] = float("nan")
    allnan = dict(good)
    allnan["train_Y"] = torch.full_like(good["train_Y"], float("nan"))
    inf_param = dict(good)
    inf_param["kernel.raw_log_lengthscale"] = torch.full_like(good["kernel.raw_log_lengthscale"], float("inf"))
    rows = dict(good)
    rows["train_Y"] = good["train_Y"][:-1]
    shape = dict(good)
    shape["kernel.raw_log_lengthscale"] = torch.zeros(5, dtype=D64)
    missing = {k: v for k, v in good.items() if k != "raw_log_noise_std"}
    # finite raw parameter, but sigma_f^2 = exp(2 * 400) overflows: the model cannot factorise
    npd = dict(good)
    npd["kernel.raw_log_signal_std"] = torch.full_like(good["kernel.raw_log_signal_std"], 400.0)
    return {"nan_X": nanX, "all_nan_Y": allnan, "inf_param": inf_param, "rows": rows, "shape": shape,
            "missing": missing, "no_factor": npd}


@pytest.mark.parametrize("case", ["nan_X", "all_nan_Y", "inf_param", "rows", "shape", "missing", "no_factor"])
def test_failed_load_leaves_the_model_bit_identical(case):
    gp, Xs = _fitted()
    other, _ = _fitted(seed=5)
    good = {k: v.clone() for k, v in other.state_dict().items()}
    good["train_X"] = torch.cat([good["train_X"], good["train_X"][:4] + 0.5])  # a different size
    good["train_Y"] = torch.cat([good["train_Y"], good["train_Y"][:4]])
    del good["checksum"]  # edited by hand: loads like a checkpoint written before checksums existed
    bad = _bad_checkpoints(good)[case]
    sd, pred = _frozen(gp), gp.predict(Xs)
    with pytest.raises((ValueError, RuntimeError)):
        gp.load_state_dict(bad)
    _identical(gp, sd, Xs, pred)
    # and the good checkpoint still loads afterwards, reproducing the other model
    gp.load_state_dict(good)
    ref = ExactGP(3, 2)
    ref.load_state_dict(good)
    assert gp.num_data == 34 and torch.equal(gp.predict(Xs)[0], ref.predict(Xs)[0])


def test_flipped_bytes_that_stay_finite_are_rejected_by_the_checksum():
    """4 KiB of flipped low mantissa bytes: every value stays finite and the GP still factorises,
    so only the checksum can tell; the load is refused and the model stays bit-identical."""
    gp, Xs = _fitted()
    src = ExactGP(3, 2, noise_std=0.1)
    src.kernel.lengthscale = torch.tensor([0.5, 0.7, 0.9], dtype=D64)
    g = torch.Generator().manual_seed(8)
    X = torch.rand(400, 3, generator=g, dtype=D64)
    src.set_data(X, torch.stack([X[:, 0], X[:, 1] * X[:, 2]], -1))
    good = src.state_dict()
    for key in ("train_X", "kernel.raw_log_lengthscale"):
        bad = {k: v.clone() for k, v in good.items()}
        raw = bad[key].view(-1).view(torch.uint8).view(-1, 8)
        raw[: 512, :4] ^= 0x5A  # the four low mantissa bytes of up to 512 values
        assert torch.isfinite(bad[key]).all() and not torch.equal(bad[key], good[key])
        plain = ExactGP(3, 2)  # without the checksum the corrupted model would load and predict differently
        plain.load_state_dict({k: v for k, v in bad.items() if k != "checksum"})
        mu = plain.predict(Xs)[0]
        assert torch.isfinite(mu).all() and not torch.equal(mu, src.predict(Xs)[0])
        sd, pred = _frozen(gp), gp.predict(Xs)
        with pytest.raises(ValueError, match="checksum"):
            gp.load_state_dict(bad)
        _identical(gp, sd, Xs, pred)
    gp.load_state_dict(good)  # the intact checkpoint loads, as a submodule too
    assert torch.equal(gp.predict(Xs)[0], src.predict(Xs)[0])
    from rehyb_torch.gp import UniformErrorBound

    b1 = UniformErrorBound(src, [0, 0, 0], [1, 1, 1], delta=0.05, lipschitz_f=1.0)
    b2 = UniformErrorBound(_fitted(seed=2)[0], [0, 0, 0], [1, 1, 1], delta=0.05, lipschitz_f=1.0)
    sd = b1.state_dict()
    b2.load_state_dict(sd)
    torch.testing.assert_close(b2(Xs), b1(Xs), rtol=0, atol=0)
    sd["gp.train_Y"].view(-1).view(torch.uint8)[0] ^= 0x01
    with pytest.raises(ValueError, match="checksum"):
        b2.load_state_dict(sd)


def test_checkpoint_round_trip_weights_only_deepcopy_and_pickle():
    gp, Xs = _fitted()
    m, v = gp.predict(Xs)
    buf = io.BytesIO()
    torch.save(gp.state_dict(), buf)
    buf.seek(0)
    fresh = ExactGP(3, 2)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    for clone in (fresh, copy.deepcopy(gp), pickle.loads(pickle.dumps(gp))):
        m2, v2 = clone.predict(Xs)
        assert torch.equal(m2, m) and torch.equal(v2, v)
    c = copy.deepcopy(gp)
    c.add_data(Xs[:2], m[:2])  # independent copies
    assert gp.num_data == 30 and c.num_data == 32


def test_rprop_state_kernel_and_bound_loads_are_transactional_and_copyable():
    from rehyb_torch.gp import RPROPState, SEARDKernel, UniformErrorBound

    st = RPROPState((2, 3))
    st.step(torch.zeros(2, 3, dtype=D64), torch.ones(2, 3, dtype=D64))
    gp, Xs = _fitted()
    bound = UniformErrorBound(gp, [0, 0, 0], [1, 1, 1], delta=0.05, lipschitz_f=1.0)
    kern = SEARDKernel(3, lengthscale=[0.5, 1.0, 2.0])
    eta = bound(Xs)
    bad_cases = [
        (st, {"prev_grad": torch.zeros(2, 3, dtype=D64), "step_size": torch.full((2, 3), -1.0, dtype=D64)}),
        (st, {"prev_grad": torch.zeros(2, 3, dtype=D64), "step_size": torch.zeros(3, 2, dtype=D64)}),
        (st, {"prev_grad": torch.full((2, 3), float("nan"), dtype=D64), "step_size": torch.ones(2, 3, dtype=D64)}),
        (kern, {"raw_log_lengthscale": torch.zeros(3, dtype=D64)}),  # missing key (strict)
        (bound, {**bound.state_dict(), "lower": torch.ones(3, dtype=D64), "upper": torch.zeros(3, dtype=D64)}),
        (bound, {**bound.state_dict(), "gp.train_Y": torch.full((30, 2), float("inf"), dtype=D64)}),
    ]
    for mod, bad in bad_cases:
        before = {k: v.clone() for k, v in mod.state_dict().items()}
        with pytest.raises((ValueError, RuntimeError)):
            mod.load_state_dict(bad)
        after = mod.state_dict()
        assert all(torch.equal(before[k], after[k]) for k in before), type(mod).__name__
    assert torch.equal(bound(Xs), eta)
    for mod in (st, kern, bound):
        for clone in (copy.deepcopy(mod), pickle.loads(pickle.dumps(mod))):
            assert all(torch.equal(a, b) for a, b in zip(mod.state_dict().values(), clone.state_dict().values()))
    assert torch.equal(pickle.loads(pickle.dumps(bound))(Xs), eta)
    # a valid checkpoint of another bound loads and recomputes the constants
    other = UniformErrorBound(_fitted(seed=3)[0], [0, 0, 0], [2, 2, 2], delta=0.05, lipschitz_f=1.0)
    bound.load_state_dict(other.state_dict())
    torch.testing.assert_close(bound(Xs), other(Xs), rtol=0, atol=0)
