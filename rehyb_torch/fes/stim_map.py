"""Online-learned stimulation map of the FES elbow, a LoG-GP on a calibration prior.

The patient's map from (state, stimulation) to joint torque has no viable analytical model and
drifts with fatigue during a session (paper Sec. 2, Table 2: "FES stimulation mapping": low
amplitudes, time-varying, short calibration -> safety, real-time, data efficiency). We learn

    tau(q, qd, I, t) = f_cal(q, qd, I) + r(q, qd, I, t),     r ~ LoG-GP (paper 1 Sec. III-B)

* ``f_cal`` is the session-start recruitment-curve calibration (prior mean, paper eq. (4) with
  m(x) = f_cal); the LoG-GP learns the residual ``r`` from every control tick's sample
  ``y = tau_hat - f_cal`` where ``tau_hat = H qdd + g(q)`` comes from the measured motion (paper
  eqs. (10)-(12)).
* ``I`` is the *effective* (activation-filtered) stimulation, so that the map is static.
* Time is an input (paper 1 Remark 1: behavioural changes of the human, here fatigue, are modelled
  through time dependency): samples older than a few time lengthscales stop informing the
  prediction at the current time, and the LoG-GP's splits retire stale leaves.
* The inverse map at a state comes from the learned forward map: a warm-started secant step per
  control tick (three GP queries), or, as a reference, a batched grid search for the smallest
  stimulation reaching the desired torque on the monotone envelope (:meth:`invert`).
* The uniform error bound of paper 3 eqs. (9)-(12) (``LoGGP.error_bound``) at the chosen
  stimulation tells the controller whether to trust the map.

Inputs are scaled by ``input_scale`` (rad, rad/s, mA, s per unit) before entering the GP. The
scale decides along which input the LoG-GP splits a full leaf (the widest one in scaled units):
the defaults make the elbow angle and time the usual split directions (leaves partition the
trajectory and retire old data), rarely the stimulation or the velocity, which would cut the
data of one posture apart. Default lengthscales in physical units: 0.5 rad, 3 rad/s, 15 mA, 30 s
(the residual is smooth and nearly linear in I; force-velocity is a weak effect; fatigue acts
over tens of seconds).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn

from rehyb_torch.fes.calibration import RecruitmentCurveMap
from rehyb_torch.gp._state import TransactionalLoad
from rehyb_torch.gp.transforms import AffineInput
from rehyb_torch.loggp import LoGGP
from rehyb_torch.threads import scoped

__all__ = ["OnlineStimulationMap"]


def _scalar(v: Any, name: str) -> Tensor:
    t = torch.as_tensor(v, dtype=torch.float64).reshape(-1)
    if t.numel() != 1:
        raise ValueError(f"{name} must be a scalar, got shape {tuple(torch.as_tensor(v).shape)}")
    return t[0]


class OnlineStimulationMap(TransactionalLoad, nn.Module):
    """Calibration prior + LoG-GP residual in ``(q, qd, I, t)``; learned every tick, invertible.

    Args:
        calibration: fitted :class:`RecruitmentCurveMap` (prior mean).
        input_scale: ``[4]`` units of (q [rad], qd [rad/s], I [mA], t [s]) per GP input unit: the
            scales of the map's :class:`~rehyb_torch.gp.transforms.AffineInput` (submodule
            ``input_transform``; checkpoints with the earlier own ``input_scale`` buffer load).
        lower, upper: ``[4]`` physical input box (for the error bound, paper 3 eq. (11)).
        stim_grid: number of stimulation candidates for the inversion.
        delta: error-bound confidence parameter (bound holds with probability >= 1 - delta).
        bound_tau: grid constant rho = tau of the bound's covering argument (paper 3 eqs. (11)-(12));
            small values trade a slowly growing beta for a vanishing continuity term.
        n_bar, lengthscale, signal_std, noise_std, hyper_update, overlap_ratio, seed:
            forwarded to :class:`rehyb_torch.loggp.LoGGP` (lengthscale in scaled units).
        tau_limit: plausible torque range ``|tau| <= tau_limit`` [N m] of a learned sample (default
            20 N m: several times an elbow flexor's FES torque plus the forearm's gravity torque).
        plausible_margin: a sample's (q, qd, I, t) must lie in the input box ``[lower, upper]``
            widened by this fraction of its width on each side (so ``upper`` must cover the session
            length). Samples outside the plausible range are *outliers*:
            :meth:`update` refuses them (returns False, counted in ``n_outliers``), the map is unchanged.

    ``load_state_dict`` is transactional and validated (every buffer of the map, the calibration
    and the LoG-GP checked, CRC-32 included); on any failure the map is left bit-identical.
    """

    _state_checksum = True
    _renamed_state = {"input_scale": "input_transform.scale"}

    def __init__(self, calibration: RecruitmentCurveMap,
                 input_scale: tuple[float, float, float, float] = (0.5, 5.0, 40.0, 20.0),
                 lower: tuple[float, float, float, float] = (0.0, -5.0, 0.0, 0.0),
                 upper: tuple[float, float, float, float] = (2.6, 5.0, 60.0, 600.0), stim_grid: int = 33,
                 delta: float = 0.01, bound_tau: float = 1e-8, n_bar: int = 300,
                 lengthscale: float | tuple[float, ...] = (1.0, 0.6, 0.375, 1.5), signal_std: float = 0.5,
                 noise_std: float = 0.02, hyper_update: str | None = None, overlap_ratio: float = 0.2, seed: int = 0,
                 tau_limit: float = 20.0, plausible_margin: float = 0.2) -> None:
        super().__init__()
        if not (math.isfinite(tau_limit) and tau_limit > 0.0):
            raise ValueError(f"tau_limit must be a positive finite torque [N m], got {tau_limit}")
        if not (math.isfinite(plausible_margin) and plausible_margin >= 0.0):
            raise ValueError(f"plausible_margin must be a finite fraction >= 0, got {plausible_margin}")
        scale = torch.as_tensor(input_scale, dtype=torch.float64)
        lo = torch.as_tensor(lower, dtype=torch.float64)
        hi = torch.as_tensor(upper, dtype=torch.float64)
        for name, v in (("input_scale", scale), ("lower", lo), ("upper", hi)):
            if v.shape != (4,) or not bool(torch.isfinite(v).all()):
                raise ValueError(f"{name} must be 4 finite numbers (q, qd, I, t), got {v.tolist()}")
        if bool((scale <= 0).any()):
            raise ValueError(f"input_scale must be > 0, got {scale.tolist()}")
        if bool((hi <= lo).any()):
            raise ValueError(f"upper must exceed lower in every input, got {lo.tolist()} / {hi.tolist()}")
        if not (isinstance(stim_grid, int) and stim_grid >= 3):
            raise ValueError(f"stim_grid must be an int >= 3, got {stim_grid!r}")
        if not 0.0 < delta < 1.0:
            raise ValueError(f"delta must be in (0, 1), got {delta}")
        self.calibration = calibration
        self.input_transform = AffineInput(4, scale, dtype=torch.float64)
        self.register_buffer("lower", lo / scale)
        self.register_buffer("upper", hi / scale)
        self.stim_grid = stim_grid
        self.delta = float(delta)
        if not (math.isfinite(bound_tau) and bound_tau > 0.0):
            raise ValueError(f"bound_tau must be a positive finite number, got {bound_tau}")
        self.bound_tau = float(bound_tau)
        self.gp = LoGGP(4, 1, n_bar=n_bar, overlap_ratio=overlap_ratio, lengthscale=lengthscale,
                        signal_std=signal_std, noise_std=noise_std, hyper_update=hyper_update,  # type: ignore[arg-type]
                        aggregation="moe", seed=seed, dtype=torch.float64)
        self.register_buffer("n_rejected", torch.tensor(0, dtype=torch.int64))
        self.register_buffer("n_outliers", torch.tensor(0, dtype=torch.int64))
        self.register_buffer("tau_limit", torch.tensor(float(tau_limit), dtype=torch.float64))
        width = hi - lo
        self.register_buffer("plausible_lower", lo - plausible_margin * width)
        self.register_buffer("plausible_upper", hi + plausible_margin * width)

    def _upgrade_state(self, state_dict: dict[str, Any], prefix: str) -> bool:
        """Earlier layout: an own ``input_scale`` buffer and no offset (it was 0)."""
        changed = super()._upgrade_state(state_dict, prefix)
        key = prefix + "input_transform.offset"
        if changed and key not in state_dict:
            state_dict[key] = torch.zeros_like(state_dict[prefix + "input_transform.scale"])
        return changed

    @property
    def input_scale(self) -> Tensor:
        """``[4]`` scales of :attr:`input_transform` (q [rad], qd [rad/s], I [mA], t [s] per unit)."""
        return self.input_transform.scale

    @property
    def num_samples(self) -> int:
        return int(self.gp.num_samples)

    def _features(self, q: Tensor, qd: Tensor, stim: Tensor, t: Tensor) -> Tensor:
        q, qd, stim, t = torch.broadcast_tensors(*(torch.as_tensor(v, dtype=torch.float64) for v in (q, qd, stim, t)))
        return self.input_transform(torch.stack([q, qd, stim, t], dim=-1).reshape(-1, 4))

    def is_plausible(self, q: Tensor, qd: Tensor, stim: Tensor, t: Tensor, tau: Tensor) -> bool:
        """Whether a finite sample lies in the documented plausible range (``tau_limit``, ``plausible_margin``)."""
        x = torch.stack([q, qd, stim, t])
        return bool((x >= self.plausible_lower).all() and (x <= self.plausible_upper).all() and tau.abs() <= self.tau_limit)

    @torch.no_grad()
    @scoped(0)  # per-tick scalar work: one thread (a second one only forks and spins)
    def update(self, q: Any, qd: Any, stim: Any, t: Any, tau: Any) -> bool:
        """Add one measured sample (scalars): torque ``tau`` [N m] at (q, qd, effective I, t).

        Returns True if the sample was learned, False if it is a finite *outlier* outside the
        plausible range (see the class doc; counted in ``n_outliers``, the map unchanged: one wild
        sample never enters the model). Raises ``ValueError`` (map unchanged) if any value is
        NaN/inf or not a scalar.
        """
        vals = [_scalar(v, n) for v, n in ((q, "q"), (qd, "qd"), (stim, "stim"), (t, "t"), (tau, "tau"))]
        if not all(bool(torch.isfinite(v)) for v in vals):
            self.n_rejected += 1
            raise ValueError("OnlineStimulationMap.update: q, qd, stim, t and tau must be finite (sample rejected)")
        q_, qd_, s_, t_, tau_ = vals
        if not self.is_plausible(q_, qd_, s_, t_, tau_):
            self.n_outliers += 1
            return False
        r = tau_ - self.calibration(q_, qd_, s_)
        self.gp.update(self._features(q_, qd_, s_, t_)[0], r.reshape(1))
        return True

    @torch.no_grad()
    @scoped(0)  # per-tick scalar work: one thread (a second one only forks and spins)
    def predict(self, q: Tensor, qd: Tensor, stim: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """Learned torque and its latent std at broadcast inputs ``[M]``: ``([M], [M])``."""
        q, qd, stim, t = torch.broadcast_tensors(*(torch.as_tensor(v, dtype=torch.float64) for v in (q, qd, stim, t)))
        z = self._features(q, qd, stim, t)
        mean, var = self.gp.predict(z)
        prior = self.calibration(q.reshape(-1), qd.reshape(-1), stim.reshape(-1))
        return prior + mean[:, 0], var[:, 0].clamp(min=0.0).sqrt()

    @torch.no_grad()
    def error_bound(self, q: Tensor, qd: Tensor, stim: Tensor, t: Tensor) -> Tensor:
        """Uniform error bound eta [N m] of the learned map (paper 3 eqs. (10)-(12)): ``[M]``."""
        z = self._features(q, qd, stim, t)
        eta = self.gp.error_bound(z, self.lower, self.upper, self.delta, tau=self.bound_tau)
        return torch.as_tensor(eta, dtype=torch.float64).reshape(z.shape[0], -1)[:, 0]

    @torch.no_grad()
    @scoped(0)  # per-tick scalar work: one thread (a second one only forks and spins)
    def invert(self, q: Tensor, qd: Tensor, t: Tensor, tau: Tensor, stim_lo: float | None = None, stim_hi: float = 60.0,
               warm_start: float | None = None, method: str = "secant") -> tuple[Tensor, Tensor]:
        """Smallest effective stimulation [mA] whose learned torque reaches ``tau`` (scalars).

        Returns ``(I*, eta(I*))``, ``I*`` in ``[stim_lo, stim_hi]`` (default lower end: the
        calibrated threshold minus 10 %).

        ``method="grid"``: ``stim_grid`` candidates in one batched prediction, smallest crossing of
        the monotone (running-max) envelope, linear interpolation; ``tau`` above the envelope's
        maximum gives ``stim_hi``. ``method="secant"`` (control loop, 3 GP queries): one secant
        step of the learned map from ``warm_start`` (the previous tick's solution) with a finite-
        difference slope, floored at 30 % of the calibrated recruitment gain (the map is
        increasing in I above threshold); consecutive ticks refine it like Newton iterations.
        """
        lo = float(self.calibration.threshold) * 0.9 if stim_lo is None else float(stim_lo)
        if not (math.isfinite(lo) and math.isfinite(stim_hi) and stim_hi > lo):
            raise ValueError(f"need finite stim_lo < stim_hi, got {lo}, {stim_hi}")
        tau_v = float(tau)
        if method == "grid":
            grid = torch.linspace(lo, stim_hi, self.stim_grid, dtype=torch.float64)
            f, _ = self.predict(q, qd, grid, t)
            env = torch.cummax(f, dim=0).values
            if tau_v <= float(env[0]):
                s = grid[0]
            elif tau_v >= float(env[-1]):
                s = grid[-1]
            else:
                k = int(torch.searchsorted(env, torch.tensor([tau_v], dtype=torch.float64))[0])
                k = max(1, min(k, self.stim_grid - 1))
                f0, f1 = float(env[k - 1]), float(env[k])
                w = 0.0 if f1 <= f0 else (tau_v - f0) / (f1 - f0)
                s = grid[k - 1] + w * (grid[k] - grid[k - 1])
        elif method == "secant":
            if warm_start is None or not math.isfinite(warm_start):
                warm_start = float(self.calibration.inverse(torch.as_tensor(q), torch.as_tensor(qd), torch.as_tensor(tau_v)))
            s0 = min(max(float(warm_start), lo), stim_hi - 1.0)
            h = 1.0
            f, _ = self.predict(q, qd, torch.tensor([s0, s0 + h], dtype=torch.float64), t)
            slope = max((float(f[1]) - float(f[0])) / h, 0.3 * float(self.calibration.gain))
            s_new = s0 + (tau_v - float(f[0])) / slope
            s = torch.tensor(min(max(s_new, lo), stim_hi), dtype=torch.float64)
        else:
            raise ValueError(f"method must be 'grid' or 'secant', got {method!r}")
        eta = self.error_bound(q, qd, s, t)[0]
        return s, eta
