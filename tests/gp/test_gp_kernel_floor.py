"""The one SE-ARD kernel (``rehyb_torch.gp.kernels.se_ard_kernel``) against a numpy closed form,
and every specialised copy of it (module, LoG-GP numpy hot path, networked leaf fast path)
against the function."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rehyb_torch.gp import SEARDKernel
from rehyb_torch.gp.kernels import se_ard_kernel


def _np_k(A: np.ndarray, B: np.ndarray, ls: np.ndarray, sf2: float) -> np.ndarray:
    return sf2 * np.exp(-0.5 * (((A[:, None, :] - B[None]) / ls) ** 2).sum(-1))


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("grad", [False, True])
def test_se_ard_kernel_matches_numpy(exact: bool, grad: bool) -> None:
    g = torch.Generator().manual_seed(0)
    a = torch.randn(30, 3, generator=g, dtype=torch.float64) * 2
    b = torch.randn(20, 3, generator=g, dtype=torch.float64) * 2 + 1
    ls = torch.tensor([0.4, 1.1, 2.5], dtype=torch.float64)
    with torch.set_grad_enabled(grad):
        K = se_ard_kernel(a, b, ls, 1.7, exact_diagonal=exact)
        K2 = se_ard_kernel(a, b, ls, log_signal_var=torch.tensor(1.7, dtype=torch.float64).log(), exact_diagonal=exact)
    ref = _np_k(a.numpy(), b.numpy(), ls.numpy(), 1.7)
    np.testing.assert_allclose(K.detach().numpy(), ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(K2.detach().numpy(), ref, rtol=1e-12, atol=1e-14)
    if exact:  # explicit differences: the diagonal is sigma_f^2 to the last bit
        assert bool((se_ard_kernel(a, a, ls, 1.7, exact_diagonal=True).diagonal() == 1.7).all())


def test_se_ard_kernel_batched_hyperparameters_and_large_blocks() -> None:
    g = torch.Generator().manual_seed(1)
    a = torch.randn(1100, 2, generator=g, dtype=torch.float64)
    b = torch.randn(1000, 2, generator=g, dtype=torch.float64)
    ls = torch.tensor([[0.7, 1.9], [1.3, 0.5]], dtype=torch.float64)  # two hyperparameter sets
    sf2 = torch.tensor([2.0, 0.5], dtype=torch.float64)
    big = se_ard_kernel(a, b, ls, sf2, exact_diagonal=True)  # > 2^20 entries: expansion path
    small = torch.cat([se_ard_kernel(a[i : i + 100], b, ls, sf2, exact_diagonal=True) for i in range(0, 1100, 100)], -2)
    assert big.shape == (2, 1100, 1000)
    assert (big - small).abs().max() < 1e-12
    for j in range(2):
        ref = _np_k(a[:50].numpy(), b[:40].numpy(), ls[j].numpy(), float(sf2[j]))
        np.testing.assert_allclose(big[j, :50, :40].numpy(), ref, rtol=1e-11, atol=1e-13)


def test_se_ard_kernel_needs_exactly_one_signal_argument() -> None:
    x = torch.zeros(2, 1, dtype=torch.float64)
    ls = torch.ones(1, dtype=torch.float64)
    with pytest.raises(ValueError, match="signal_var"):
        se_ard_kernel(x, x, ls)
    with pytest.raises(ValueError, match="signal_var"):
        se_ard_kernel(x, x, ls, 1.0, log_signal_var=torch.zeros(()))


@pytest.mark.parametrize("grad", [False, True])
def test_module_is_the_function(grad: bool) -> None:
    k = SEARDKernel(3, lengthscale=[[0.5, 0.8, 1.5], [1.0, 2.0, 0.3]], signal_std=[1.3, 0.6], batch_shape=(2,))
    g = torch.Generator().manual_seed(2)
    x1 = torch.randn(15, 3, generator=g, dtype=torch.float64)
    x2 = torch.randn(9, 3, generator=g, dtype=torch.float64)
    with torch.set_grad_enabled(grad):
        K = k(x1, x2)
    ref = se_ard_kernel(x1, x2, k.lengthscale.detach(), k.signal_std.detach() ** 2)
    torch.testing.assert_close(K.detach(), ref, rtol=1e-13, atol=1e-15)


def test_loggp_numpy_hot_path_is_the_same_kernel() -> None:
    from rehyb_torch.loggp import LoGGP

    ls = np.array([[0.5, 0.7, 0.9], [0.4, 0.6, 1.1]])
    sf = np.array([1.2, 0.8])
    m = LoGGP(3, 2, n_bar=50, lengthscale=torch.tensor(ls), signal_std=torch.tensor(sf), noise_std=0.1, backend="numpy")
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (20, 3))
    m.update(torch.tensor(X), torch.tensor(rng.standard_normal((20, 2))))
    Xt = torch.tensor(X)
    for i in range(2):
        ref = se_ard_kernel(Xt, Xt, torch.tensor(ls[i]), float(sf[i]) ** 2).numpy()
        np.testing.assert_allclose(m._kmat(X.copy(), 1.0 / ls[i], float(sf[i]) ** 2), ref, rtol=1e-12, atol=1e-14)
    x = rng.uniform(-1, 1, 3)
    kv = m._kvec(0, 20, x.copy())  # [p, n]: k(X_s, x) for each output
    for i in range(2):
        ref = se_ard_kernel(torch.tensor(x)[None], Xt, torch.tensor(ls[i]), float(sf[i]) ** 2)[0].numpy()
        np.testing.assert_allclose(kv[i], ref, rtol=1e-12, atol=1e-14)


def test_networked_leaf_fast_path_is_the_same_kernel() -> None:
    from rehyb_torch.loggp.leaf import GPHyper, LeafGP

    hyp = GPHyper((0.7, 1.3, 2.0), signal_std=1.2, noise_std=0.1)
    g = torch.Generator().manual_seed(3)
    X = torch.rand(25, 3, generator=g, dtype=torch.float64) * 3
    leaf = LeafGP.empty(40, 3, 1)
    for j in range(25):
        leaf.add(X[j], X[j, :1], j, hyp)
    x = torch.rand(3, generator=g, dtype=torch.float64) * 3
    v = leaf._solve_k(x, hyp)
    k_fast = leaf.L[:25, :25] @ v
    k_ref = se_ard_kernel(X, x[None], torch.tensor(hyp.lengthscale, dtype=torch.float64), hyp.signal_std**2)[:, 0]
    torch.testing.assert_close(k_fast, k_ref, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(hyp.kernel(X, X), se_ard_kernel(X, X, torch.tensor(hyp.lengthscale, dtype=torch.float64), 1.44), rtol=1e-13, atol=1e-15)
