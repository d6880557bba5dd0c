"""LoG-GP vs exact GP on the 7-D inverse-dynamics residual of a two-link arm (same data)."""

from __future__ import annotations

import torch

from rehyb_torch.gp import ExactGP
from rehyb_torch.loggp import LoGGP
from rehyb_torch.loggp.data import TwoLinkResidualStream

# Hyperparameters from an L-BFGS fit of the exact GP's LML (rehyb_torch.gp.fit_hyperparameters)
# on 300 samples of TwoLinkResidualStream(seed=0); `python benchmarks/loggp.py` redoes this fit
# live.  Both models below use the same values, so the comparison isolates the local models.
LS = torch.tensor(
    [[2.6774, 1.4268, 9.4754, 5.2534, 20.1816, 31.3402, 0.5890], [2.8698, 1.6838, 6.7877, 38.9525, 35.5457, 52.2241, 0.7453]],
    dtype=torch.float64,
)
SF = torch.tensor([3.5557, 3.3163], dtype=torch.float64)
SN = torch.tensor([0.0474, 0.0512], dtype=torch.float64)


def _nmse(mu: torch.Tensor, y: torch.Tensor) -> float:
    return float((((mu - y) ** 2).mean(0) / y.var(0)).mean())


def test_two_link_residual_nmse_within_twice_exact_gp() -> None:
    gen = TwoLinkResidualStream(seed=0)
    n, rate = 2000, 200.0
    X, Y = gen.stream(n, rate=rate)  # noisy torque measurements, 10 s of a 200 Hz control loop
    Xt, Yt_noisy = gen.random(400, t_max=n / rate, seed=5, noisy=True)  # held-out measurements
    Xt2, Yt_true = gen.random(400, t_max=n / rate, seed=5, noisy=False)
    assert torch.equal(Xt, Xt2)
    gp = ExactGP(7, 2, noise_std=SN)
    gp.kernel.set_hyperparameters(LS, SF)
    gp.set_data(X, Y)
    m = LoGGP(7, 2, n_bar=100, overlap_ratio=0.1, lengthscale=LS, signal_std=SF, noise_std=SN, aggregation="gpoe")
    m.update(X, Y)
    assert m.num_leaves >= 15  # a real tree, not one big leaf
    mu_gp = gp.predict(Xt)[0]
    mu_lg = m.predict(Xt)[0]
    # standard held-out nMSE (measured targets): at most twice the exact GP's
    e_gp, e_lg = _nmse(mu_gp, Yt_noisy), _nmse(mu_lg, Yt_noisy)
    assert e_lg <= 2.0 * e_gp, (e_lg, e_gp)
    # against the noise-free residual the exact GP's advantage is larger (it pools all 2000
    # samples with long length scales): measured ratio ~2.5-4 (docs/loggp.md); guard at 6
    f_gp, f_lg = _nmse(mu_gp, Yt_true), _nmse(mu_lg, Yt_true)
    assert f_lg <= 6.0 * f_gp, (f_lg, f_gp)
    assert f_lg < 1e-3  # and both are accurate in absolute terms
