"""Fast smoke tests of the LoG-GP public API (full checks in the other test_loggp_* files)."""

import numpy as np
import torch

from rehyb_torch.loggp import LoGGP


def test_update_predict_shapes_and_leaves() -> None:
    g = torch.Generator().manual_seed(0)
    X = torch.rand(300, 3, generator=g, dtype=torch.float64)
    Y = torch.stack([torch.sin(4 * X[:, 0]), X[:, 1] ** 2], 1)
    m = LoGGP(3, 2, n_bar=40, lengthscale=0.3, noise_std=0.05, seed=1)
    m.update(X, Y)
    assert m.num_samples == 300 and m.num_leaves >= 300 // 40
    mean, var = m.predict(X[:7])
    assert mean.shape == (7, 2) and var.shape == (7, 2)
    mu1, v1 = m.predict(X[0])
    assert mu1.shape == (2,) and torch.allclose(mu1, mean[0], atol=1e-12)
    assert (var >= 0).all()
    assert np.abs((mean - Y[:7]).numpy()).max() < 0.2
    leaves = m.active_leaves(X[0])
    assert leaves and set(leaves) <= set(m.leaf_ids())


def test_empty_model_and_empty_query() -> None:
    m = LoGGP(2, 1, n_bar=10, signal_std=2.0)
    mu, var = m.predict(torch.zeros(2, dtype=torch.float64))
    assert mu.item() == 0.0 and abs(var.item() - 4.0) < 1e-12  # prior
    e_mu, e_var = m.predict(torch.zeros(0, 2, dtype=torch.float64))
    assert e_mu.shape == (0, 1) and e_var.shape == (0, 1)
    mb, vb = m.predict(torch.zeros(6, 2, dtype=torch.float64))
    assert torch.all(mb == 0) and torch.allclose(vb, torch.full((6, 1), 4.0, dtype=torch.float64))
