"""Session-start recruitment-curve calibration of the stimulation-to-torque map.

The classical clinical procedure: at the start of the therapy session the stimulation is raised in
a staircase and the steady joint torque at each level is measured (here estimated from the held
posture through the known elbow inverse dynamics, paper eq. (11)). A piecewise-linear recruitment
curve (Veltink et al. 1992: zero below threshold, linear above) plus a linear passive term is fitted:

    f_cal(q, qd, I) = A relu(I - theta) + c0 + c1 q            [N m]

``theta`` by a grid search, ``(A, c0[, c1])`` by linear least squares at each grid point (A > 0);
by default ``c1 = 0`` (the classical torque-vs-stimulation recruitment curve, see :meth:`fit`).
This map is the fixed-calibration baseline and the prior mean of the online map.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from rehyb_torch.gp._state import TransactionalLoad

__all__ = ["RecruitmentCurveMap", "staircase_levels"]


def staircase_levels(start: float = 15.0, step: float = 3.0, stop: float = 51.0) -> list[float]:
    """Stimulation levels [mA] of the calibration staircase: ``start, start + step, ... <= stop``."""
    if not (math.isfinite(start) and math.isfinite(step) and math.isfinite(stop)) or step <= 0 or start < 0:
        raise ValueError(f"staircase needs finite start >= 0 and step > 0, got {start}, {step}, {stop}")
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    return [start + k * step for k in range(max(n, 1))]


class RecruitmentCurveMap(TransactionalLoad, nn.Module):
    """Fixed recruitment-curve map ``f_cal(q, qd, I) = A relu(I - theta) + c0 + c1 q``.

    Buffers (float64 scalars): ``gain`` A [N m / mA], ``threshold`` theta [mA], ``c0`` [N m],
    ``c1`` [N m / rad]; ``fitted`` (bool). ``qd`` is accepted for interface parity and unused.
    Loads are transactional and validated (finite scalars of the right kind); inside an
    :class:`~rehyb_torch.fes.OnlineStimulationMap` or a controller the CRC-32 of the enclosing
    checkpoint covers it too (its own ``state_dict`` stays five scalars).
    """

    def __init__(self, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        self.register_buffer("gain", torch.tensor(0.1, dtype=dtype))
        self.register_buffer("threshold", torch.tensor(20.0, dtype=dtype))
        self.register_buffer("c0", torch.tensor(0.0, dtype=dtype))
        self.register_buffer("c1", torch.tensor(0.0, dtype=dtype))
        self.register_buffer("fitted", torch.tensor(False))

    @torch.no_grad()
    def fit(
        self, stim: Tensor, q: Tensor, tau: Tensor, grid: int = 241, posture_term: bool = False
    ) -> "RecruitmentCurveMap":
        """Least-squares fit to calibration samples ``stim, q, tau: [N]`` (N >= 4, finite).

        ``posture_term=False`` (default) fits the classical recruitment curve ``A relu(I - theta) + c0``
        (c1 = 0): on a staircase the equilibrium angle rises with the stimulation, so ``q`` and
        ``relu(I - theta)`` are nearly collinear and a free ``c1`` absorbs the recruitment slope.

        Raises ``ValueError`` (map unchanged) on wrong shapes, non-finite values, too few samples
        or no sample above threshold.
        """
        tensors = {"stim": stim, "q": q, "tau": tau}
        n = None
        for name, t in tensors.items():
            if not isinstance(t, Tensor) or t.ndim != 1:
                raise ValueError(f"{name} must be a 1-D tensor [N], got {getattr(t, 'shape', type(t))}")
            if n is None:
                n = t.shape[0]
            elif t.shape[0] != n:
                raise ValueError(f"stim, q and tau must have the same length N, got {stim.shape}, {q.shape}, {tau.shape}")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} must be finite (no NaN/inf)")
        assert n is not None
        if n < 4:
            raise ValueError(f"need at least 4 calibration samples, got N={n}")
        dt = self.gain.dtype
        I, qq, y = stim.to(dt), q.to(dt), tau.to(dt)
        best = (math.inf, None)
        lo, hi = float(I.min()), float(I.max())
        for th in torch.linspace(lo, hi, grid, dtype=dt):
            r = torch.relu(I - th)
            if int((r > 0).sum()) < 2:
                continue
            X = torch.stack([r, torch.ones_like(I), qq], dim=-1)
            if posture_term:
                sol = torch.linalg.lstsq(X, y[:, None]).solution[:, 0]
            else:
                sol = torch.cat([torch.linalg.lstsq(X[:, :2], y[:, None]).solution[:, 0], torch.zeros(1, dtype=dt)])
            if sol[0] <= 0:
                continue
            sse = float(((X @ sol - y) ** 2).sum())
            if sse < best[0]:
                best = (sse, (sol, th))
        if best[1] is None:
            raise ValueError("calibration found no positive recruitment slope: stim levels do not reach threshold")
        sol, th = best[1]
        self.gain.copy_(sol[0])
        self.c0.copy_(sol[1])
        self.c1.copy_(sol[2])
        self.threshold.copy_(th)
        self.fitted.fill_(True)
        return self

    def forward(self, q: Tensor, qd: Tensor, stim: Tensor) -> Tensor:
        """Predicted joint torque [N m]; broadcasts ``q, qd, stim`` of shapes ``[...]``."""
        del qd
        return self.gain * torch.relu(stim - self.threshold) + self.c0 + self.c1 * q

    def inverse(self, q: Tensor, qd: Tensor, tau: Tensor) -> Tensor:
        """Smallest stimulation [mA] producing ``tau`` (threshold when ``tau`` is below passive)."""
        del qd
        return self.threshold + torch.relu(tau - self.c0 - self.c1 * q) / self.gain
