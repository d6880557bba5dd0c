"""Bad input raises a clear ValueError and leaves a fitted model unchanged."""

from __future__ import annotations

import pytest
import torch

from rehyb_torch.gp import ExactGP, SEARDKernel

D64 = torch.float64


@pytest.fixture()
def fitted():
    g = torch.Generator().manual_seed(0)
    X = torch.rand(20, 2, generator=g, dtype=D64)
    Y = torch.randn(20, 2, generator=g, dtype=D64)
    gp = ExactGP(2, 2, noise_std=0.2).set_data(X, Y)
    Xs = torch.rand(7, 2, generator=g, dtype=D64)
    return gp, Xs


def _snapshot(gp, Xs):
    m, v = gp.predict(Xs)
    return {k: t.clone() for k, t in gp.state_dict().items()}, m.clone(), v.clone()


def _unchanged(gp, Xs, snap):
    sd, m, v = snap
    for k, t in gp.state_dict().items():
        assert torch.equal(t, sd[k]), k
    m2, v2 = gp.predict(Xs)
    assert torch.equal(m, m2) and torch.equal(v, v2)


BAD_DATA = [
    ("nan in X", lambda X, Y: (X.index_put((torch.tensor([3]), torch.tensor([1])), torch.tensor(float("nan"), dtype=D64)), Y), r"X contains NaN or inf"),
    ("inf in Y", lambda X, Y: (X, Y.index_put((torch.tensor([0]), torch.tensor([0])), torch.tensor(float("inf"), dtype=D64))), r"Y contains NaN or inf"),
    ("wrong d", lambda X, Y: (X[:, :1], Y), r"X must have shape \[n, 2\]"),
    ("N mismatch", lambda X, Y: (X, Y[:-1]), r"Y must have shape \[20, 2\]"),
    ("wrong p", lambda X, Y: (X, Y[:, :1]), r"Y must have shape \[20, 2\]"),
    ("empty", lambda X, Y: (X[:0], Y[:0]), r"X must have at least 1 rows"),
    ("not a tensor", lambda X, Y: (X.tolist(), Y), r"X must be a torch.Tensor"),
    ("int dtype", lambda X, Y: (X.long(), Y), r"floating point"),
]


@pytest.mark.parametrize("label,make,msg", BAD_DATA, ids=[b[0] for b in BAD_DATA])
def test_bad_set_data_raises_and_keeps_model(fitted, label, make, msg):
    gp, Xs = fitted
    snap = _snapshot(gp, Xs)
    g = torch.Generator().manual_seed(5)
    X = torch.rand(20, 2, generator=g, dtype=D64)
    Y = torch.randn(20, 2, generator=g, dtype=D64)
    Xb, Yb = make(X, Y)
    with pytest.raises(ValueError, match=msg):
        gp.set_data(Xb, Yb)
    _unchanged(gp, Xs, snap)


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf")])
def test_non_positive_hyperparameters_rejected(fitted, value):
    gp, Xs = fitted
    snap = _snapshot(gp, Xs)
    with pytest.raises(ValueError, match="lengthscale must be finite and strictly positive"):
        gp.kernel.lengthscale = torch.tensor([[1.0, value], [1.0, 1.0]])
    with pytest.raises(ValueError, match="signal_std must be finite and strictly positive"):
        gp.kernel.signal_std = value
    with pytest.raises(ValueError, match="noise_std must be finite and strictly positive"):
        gp.noise_std = value
    _unchanged(gp, Xs, snap)
    with pytest.raises(ValueError, match="noise_std must be a scalar or of shape \\[2\\]"):
        gp.noise_std = torch.tensor([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="lengthscale"):
        SEARDKernel(2, lengthscale=-1.0)
    _unchanged(gp, Xs, snap)


def test_bad_predict_inputs(fitted):
    gp, Xs = fitted
    with pytest.raises(ValueError, match=r"Xs must have shape \[n, 2\]"):
        gp.predict(torch.zeros(4, 3, dtype=D64))
    with pytest.raises(ValueError, match="Xs contains NaN or inf"):
        gp.predict(torch.tensor([[0.0, float("nan")]], dtype=D64))
    with pytest.raises(ValueError, match="no training data"):
        ExactGP(2).predict(torch.zeros(1, 2, dtype=D64))
    with pytest.raises(ValueError, match="no training data"):
        ExactGP(2).log_marginal_likelihood()


def test_constructor_validation():
    with pytest.raises(ValueError, match="input_dim"):
        ExactGP(0)
    with pytest.raises(ValueError, match="output_dim"):
        ExactGP(2, 0)
    with pytest.raises(ValueError, match="batch_shape"):
        ExactGP(2, 2, kernel=SEARDKernel(2, batch_shape=(3,)))
    with pytest.raises(ValueError, match="mean must be"):
        ExactGP(2, mean=3.0)


def test_bad_mean_output_shape_rejected(fitted):
    gp, Xs = fitted
    snap = _snapshot(gp, Xs)
    gp2 = ExactGP(2, 2, mean=lambda x: x[:, :1])
    with pytest.raises(ValueError, match=r"mean function must return shape \[20, 2\]"):
        gp2.set_data(gp.train_X, gp.train_Y)
    _unchanged(gp, Xs, snap)


def test_bad_state_dict_rejected(fitted):
    gp, Xs = fitted
    snap = _snapshot(gp, Xs)
    sd = dict(gp.state_dict())
    sd["train_X"] = torch.full((20, 2), float("nan"), dtype=D64)
    with pytest.raises(ValueError, match="train_X"):
        gp.load_state_dict(sd)
    _unchanged(gp, Xs, snap)
