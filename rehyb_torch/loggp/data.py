"""Streaming inverse-dynamics residual of a planar two-link arm (test/benchmark data).

Inputs ``x = (q1, q2, qd1, qd2, qdd1, qdd2, phase) in R^7``; targets ``y in R^2`` are the residual
``u_true(q, qd, qdd) - u_nominal(q, qd, qdd) + tau_h`` between the true arm
(:class:`~rehyb_torch.dynamics.planar_two_link.PlanarTwoLink`, uniform rods with perturbed
masses) and the nominal model (unit masses), plus a smooth phase- and posture-dependent human
torque ``tau_h`` -- the quantity a LoG-GP learns in paper 1 Sec. IV-A.  ``phase = (t mod T_p)/T_p``.

The reference is a sum of sines per joint (analytic velocities/accelerations), sampled at
``rate`` Hz: consecutive samples are close, as in a control loop.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from rehyb_torch.dynamics.planar_two_link import PlanarTwoLink, PlanarTwoLinkParams

__all__ = ["TwoLinkResidualStream"]


class TwoLinkResidualStream:
    """Deterministic (seeded) generator of ``(X [n, 7], Y [n, 2])`` samples.

    Args:
        seed: seeds the explicit ``torch.Generator`` that draws the sine frequencies/phases and
            the measurement noise.
        period: T_p of the task phase [s].
        noise_std: std of additive Gaussian measurement noise on the targets of
            :meth:`stream` / :meth:`random` (``noisy=True``) [N m].
        dtype: output dtype.
    """

    def __init__(self, seed: int = 0, period: float = 10.0, noise_std: float = 0.05, dtype: torch.dtype = torch.float64) -> None:
        g = torch.Generator().manual_seed(seed)
        self.noise_std = float(noise_std)
        self._noise_gen = torch.Generator().manual_seed(seed + 7919)
        self.dtype = dtype
        self.period = float(period)
        # 3 sines per joint: amplitudes [rad], angular frequencies [rad/s], phases
        self.amp = torch.tensor([[0.6, 0.3, 0.15], [0.5, 0.25, 0.12]], dtype=torch.float64)
        self.omega = 2 * math.pi * (0.08 + 0.35 * torch.rand(2, 3, generator=g, dtype=torch.float64))
        self.phi = 2 * math.pi * torch.rand(2, 3, generator=g, dtype=torch.float64)
        self.offset = torch.tensor([0.3, 0.8], dtype=torch.float64)
        base = PlanarTwoLinkParams.uniform_rods(gravity="-y")
        self.nominal = PlanarTwoLink(base)
        self.true = PlanarTwoLink(
            PlanarTwoLinkParams(1.25, 0.8, 1.0, 1.0, 0.55, 0.45, 1.25 / 12, 0.8 / 12 * 1.1, 10.0, "-y")
        )

    def at(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """Samples at times ``t`` ``[n]`` -> ``(X [n, 7], Y [n, 2])``."""
        t = t.to(torch.float64).reshape(-1, 1, 1)
        arg = self.omega * t + self.phi  # [n, 2, 3]
        q = self.offset + (self.amp * torch.sin(arg)).sum(-1)
        qd = (self.amp * self.omega * torch.cos(arg)).sum(-1)
        qdd = -(self.amp * self.omega**2 * torch.sin(arg)).sum(-1)
        phase = torch.remainder(t.reshape(-1), self.period) / self.period
        res = self.true.inverse_dynamics(q, qd, qdd) - self.nominal.inverse_dynamics(q, qd, qdd)
        s = torch.sin(2 * math.pi * phase)
        tau_h = torch.stack([0.8 * s * torch.cos(q[:, 0]) - 0.3 * qd[:, 0], 0.4 * s * torch.sin(q[:, 1]) - 0.2 * qd[:, 1]], -1)
        X = torch.cat([q, qd, qdd, phase[:, None]], -1)
        return X.to(self.dtype), (res + tau_h).to(self.dtype)

    def _noisy(self, Y: Tensor) -> Tensor:
        e = torch.randn(Y.shape, generator=self._noise_gen, dtype=torch.float64) * self.noise_std
        return Y + e.to(Y.dtype)

    def stream(self, n: int, rate: float = 200.0, t0: float = 0.0, noisy: bool = True) -> tuple[Tensor, Tensor]:
        """``n`` consecutive samples at ``rate`` Hz from ``t0`` (noisy targets by default)."""
        X, Y = self.at(t0 + torch.arange(n, dtype=torch.float64) / rate)
        return X, (self._noisy(Y) if noisy else Y)

    def random(self, n: int, t_max: float, seed: int = 1, noisy: bool = False) -> tuple[Tensor, Tensor]:
        """``n`` samples at uniformly random times in ``[0, t_max]`` (held-out points, noise-free
        targets by default)."""
        g = torch.Generator().manual_seed(seed)
        X, Y = self.at(torch.rand(n, generator=g, dtype=torch.float64) * t_max)
        return X, (self._noisy(Y) if noisy else Y)
