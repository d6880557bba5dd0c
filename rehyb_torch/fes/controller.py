"""FES elbow controllers: CTC + PD through a stimulation map (fixed or online-learned), and PID.

All controllers share the stimulator safety layer of :class:`StimulationSafety`: the command is
clamped to ``[0, stim_max]`` and its change per tick to ``rate_limit * dt``; a non-finite
measurement is rejected (no learning, stimulation held and decayed toward zero) and reported.

:class:`MapController`:

1. desired joint torque by computed torque + PD on the elbow reference, paper eqs. (14)-(15):
   ``tau_d = H qdd_ref + C qd_ref + g(q) - K_p e - K_d e_dot`` with ``e = q - q_ref``;
2. the stimulation map (a :class:`~rehyb_torch.fes.calibration.RecruitmentCurveMap` kept fixed,
   or an :class:`~rehyb_torch.fes.stim_map.OnlineStimulationMap` learned every tick) is inverted
   at the current state for the *effective* stimulation ``I*`` (the activation-filtered level,
   see below) that produces ``tau_d``;
3. activation compensation: the muscle follows ``I`` through a first-order lag of nominal time
   constant ``T_a``; the command makes the filtered level ``I_f`` reach ``I*`` with the faster
   time constant ``T_c``: ``I = I_f + (I* - I_f) (1 - e^{-dt/T_c}) / (1 - e^{-dt/T_a})``;
4. safety: where the online map's error bound (paper 3 eqs. (9)-(12)) at ``I*`` exceeds
   ``eta_max`` the map is not trusted and the controller falls back to a conservative
   stimulation: the effective level is held at what the muscle currently receives (``I_f``, a
   level the map has data for) and may only creep toward ``I*`` at ``fallback_rate`` mA/s, never
   above ``fallback_cap``; no activation lead is applied. ``fallback=True`` is reported in the
   controller's info. (A constant stimulation gives a stable posture of the elbow below 90 deg;
   the creep keeps collecting data next to known levels until the bound is small again.)

Learning (online map only), paper eqs. (10)-(12): the torque produced over the last interval is
estimated from the measured motion by the known inverse dynamics,
``tau_hat = H(q) qdd + C qd + g(q)``, and the sample ``((q, qd, I_f, t), tau_hat)`` is added to
the map every tick.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn

from rehyb_torch.fes.calibration import RecruitmentCurveMap
from rehyb_torch.fes.elbow import check_elbow_dynamics, elbow_inverse_dynamics
from rehyb_torch.gp._state import TransactionalLoad

__all__ = ["StimulationSafety", "MapController", "PIDStimController", "parse_observation"]

OBS_DIM = 7  # [q, qd, q_ref, qd_ref, qdd_ref, t, stim_prev] (rehyb/FESElbow-v0 layout)


def parse_observation(obs: Any, qdd: Any) -> tuple[Tensor, bool]:
    """Observation ``[7]`` + measured acceleration -> float64 tensor ``[8]`` and a finite flag.

    Raises ``ValueError`` on a wrong shape; a non-finite value is *not* an error (it is a sensor
    fault the controller must survive) and is reported through the flag.
    """
    o = torch.as_tensor(obs, dtype=torch.float64).reshape(-1)
    if o.shape[0] != OBS_DIM:
        raise ValueError(f"obs must have shape [{OBS_DIM}] (q, qd, q_ref, qd_ref, qdd_ref, t, stim_prev), got {tuple(o.shape)}")
    a = torch.as_tensor(qdd, dtype=torch.float64).reshape(-1)
    if a.shape[0] != 1:
        raise ValueError(f"qdd must be a scalar measured acceleration, got shape {tuple(a.shape)}")
    x = torch.cat([o, a])
    return x, bool(torch.isfinite(x).all())


class StimulationSafety(TransactionalLoad, nn.Module):
    """Stimulator bounds and rate limit: ``I in [0, stim_max]``, ``|I - I_prev| <= rate_limit dt``.

    Buffers: ``stim_max`` [mA], ``rate_limit`` [mA/s], ``dt`` [s], ``stim_prev`` [mA].
    """

    def _validate_loaded(self) -> None:
        """A loaded safety layer must have positive limits and a last command within them."""
        for name in ("stim_max", "rate_limit", "dt"):
            if not float(getattr(self, name)) > 0.0:
                raise ValueError(f"loaded {name} must be > 0, got {float(getattr(self, name))}")
        if not 0.0 <= float(self.stim_prev) <= float(self.stim_max):
            raise ValueError(f"loaded stim_prev must lie in [0, stim_max = {float(self.stim_max)}], got {float(self.stim_prev)}")

    def __init__(self, stim_max: float, rate_limit: float, dt: float) -> None:
        super().__init__()
        for name, v in (("stim_max", stim_max), ("rate_limit", rate_limit), ("dt", dt)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a positive finite number, got {v}")
        self.register_buffer("stim_max", torch.tensor(float(stim_max), dtype=torch.float64))
        self.register_buffer("rate_limit", torch.tensor(float(rate_limit), dtype=torch.float64))
        self.register_buffer("dt", torch.tensor(float(dt), dtype=torch.float64))
        self.register_buffer("stim_prev", torch.tensor(0.0, dtype=torch.float64))

    def reset(self) -> None:
        self.stim_prev.zero_()

    def forward(self, stim: Tensor, cap: float | None = None) -> Tensor:
        """Clamp ``stim`` (scalar) to the bounds (and ``cap``), then rate-limit; stores it."""
        hi = self.stim_max if cap is None else torch.minimum(self.stim_max, torch.tensor(cap, dtype=torch.float64))
        s = torch.nan_to_num(stim.to(torch.float64), nan=0.0).clamp(torch.zeros(()), hi)
        step = self.rate_limit * self.dt
        s = torch.minimum(torch.maximum(s, self.stim_prev - step), self.stim_prev + step).clamp(min=0.0)
        self.stim_prev.copy_(s)
        return s


class MapController(TransactionalLoad, nn.Module):
    """CTC + PD -> desired torque -> stimulation map inverse -> activation compensation -> safety.

    Args:
        dynamics: known 1-DoF elbow model (paper eq. (11)): the env's MJCF through
            :func:`rehyb_torch.dynamics.load_dynamics` (``FESElbowEnv.dynamics``, Pinocchio fast path),
            or any 1-DoF model of that interface (evaluated by :func:`elbow_inverse_dynamics`).
        stim_map: fixed :class:`RecruitmentCurveMap` or an ``OnlineStimulationMap``.
        calibration: the session-start calibration map used as the conservative fallback.
        kp, kd: PD gains [N m/rad], [N m s/rad] (paper eq. (15)).
        dt: control period [s]; stim_max [mA]; rate_limit [mA/s].
        T_a: nominal activation time constant [s]; T_c: desired closed activation time constant [s].
        eta_max: error-bound threshold [N m] above which the map counts as uncertain.
        fallback_cap: maximum stimulation during fallback [mA].
        fallback_rate: creep rate of the effective stimulation toward ``I*`` during fallback [mA/s].
        learn: update the (online) map every tick.
        qdd_limit: plausible measured acceleration ``|qdd| <= qdd_limit`` [rad/s^2] (default 200,
            several times what the FES-driven forearm reaches); a larger finite value is an outlier
            (e.g. an IMU spike): it is not learned (``info["outlier_rejected"]``, ``n_outliers``) and
            the tick is controlled with the current map.
        q_range, qd_limit: plausible angle [rad] and ``|qd|`` [rad/s]; a finite measurement outside
            them is handled like a sensor fault (no learning, stimulation held and decayed,
            ``measurement_rejected``).

    ``load_state_dict`` is transactional and validated (CRC-32 included); ``stim_eff_prev`` is NaN
    until the first tick (a sentinel, the only non-finite value a checkpoint may hold).
    """

    _state_checksum = True
    _nonfinite_ok = ("stim_eff_prev",)

    def __init__(self, dynamics: Any, stim_map: nn.Module, calibration: RecruitmentCurveMap, kp: float = 6.0,
                 kd: float = 0.8, dt: float = 0.02, stim_max: float = 60.0, rate_limit: float = 150.0,
                 T_a: float = 0.26, T_c: float = 0.08, eta_max: float = 1.0, fallback_cap: float = 50.0,
                 fallback_rate: float = 5.0, learn: bool = True, qdd_limit: float = 200.0,
                 q_range: tuple[float, float] = (-0.5, 3.1), qd_limit: float = 10.0) -> None:
        super().__init__()
        for name, v in (("kp", kp), ("kd", kd), ("eta_max", eta_max), ("fallback_cap", fallback_cap),
                        ("fallback_rate", fallback_rate)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        for name, v in (("qdd_limit", qdd_limit), ("qd_limit", qd_limit)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a positive finite number, got {v}")
        if len(q_range) != 2 or not all(math.isfinite(v) for v in q_range) or not q_range[0] < q_range[1]:
            raise ValueError(f"q_range must be two finite angles (lo < hi) [rad], got {q_range}")
        self.qdd_limit, self.qd_limit, self.q_range = float(qdd_limit), float(qd_limit), (float(q_range[0]), float(q_range[1]))
        for name, v in (("T_a", T_a), ("T_c", T_c)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a positive finite number [s], got {v}")
        check_elbow_dynamics(dynamics)
        self.dynamics = dynamics
        self.stim_map = stim_map
        self.calibration = calibration
        self.safety = StimulationSafety(stim_max, rate_limit, dt)
        self.kp, self.kd, self.eta_max, self.fallback_cap, self.learn = kp, kd, eta_max, fallback_cap, learn
        self.fallback_step = fallback_rate * dt
        self.decay = math.exp(-dt / T_a)
        self.lead = (1.0 - math.exp(-dt / T_c)) / (1.0 - self.decay)
        self.register_buffer("stim_filt", torch.tensor(0.0, dtype=torch.float64))
        self.register_buffer("stim_eff_prev", torch.tensor(float("nan"), dtype=torch.float64))
        self.register_buffer("n_fallback", torch.tensor(0, dtype=torch.int64))
        self.register_buffer("n_rejected", torch.tensor(0, dtype=torch.int64))
        self.register_buffer("n_ticks", torch.tensor(0, dtype=torch.int64))
        self.register_buffer("n_outliers", torch.tensor(0, dtype=torch.int64))

    @property
    def online(self) -> bool:
        return hasattr(self.stim_map, "update") and hasattr(self.stim_map, "invert")

    def reset_filter(self, stim_filt: float = 0.0, stim_prev: float = 0.0) -> None:
        """Set the activation-proxy filter and the safety layer's last command (e.g. after calibration)."""
        self.stim_filt.fill_(float(stim_filt))
        self.safety.stim_prev.fill_(float(stim_prev))

    def _advance_filter(self, stim_applied: Tensor) -> None:
        # effective (activation-domain) stimulation: first-order lag of the command, floored at the
        # calibrated threshold (below threshold the recruitment is zero, Veltink)
        th = self.calibration.threshold
        s = torch.maximum(stim_applied, th)
        self.stim_filt.copy_(s + (self.stim_filt - s) * self.decay)

    @torch.no_grad()
    def step(self, obs: Any, qdd: Any) -> tuple[float, dict[str, Any]]:
        """One control tick: observation ``[7]`` and measured acceleration -> stimulation [mA], info."""
        x, ok = parse_observation(obs, qdd)
        self.n_ticks += 1
        # the filter follows what the stimulator actually applied over the last interval
        applied = x[6] if bool(torch.isfinite(x[6])) else self.safety.stim_prev
        self._advance_filter(applied.clamp(min=0.0))
        info: dict[str, Any] = {"fallback": False, "measurement_rejected": False, "eta": float("nan"),
                                "tau_des": float("nan"), "stim_eff": float("nan"), "learned": False,
                                "outlier_rejected": False}
        if ok and not (self.q_range[0] <= float(x[0]) <= self.q_range[1] and abs(float(x[1])) <= self.qd_limit):
            ok = False  # implausible finite angle / velocity: treated as a sensor fault
            info["outlier_rejected"] = True
            self.n_outliers += 1
        if not ok:
            # sensor fault: no learning, no model-based command; hold and decay the stimulation
            self.n_rejected += 1
            info["measurement_rejected"] = True
            info["fallback"] = True
            self.n_fallback += 1
            s = self.safety(self.safety.stim_prev * 0.9, cap=self.fallback_cap)
            return float(s), info
        q, qd, q_ref, qd_ref, qdd_ref, t, _, a = x.unbind()
        if self.online and self.learn:
            if abs(float(a)) > self.qdd_limit:
                info["outlier_rejected"] = True  # implausible acceleration: not learned
                self.n_outliers += 1
            else:
                tau_hat = elbow_inverse_dynamics(self.dynamics, q, qd, a)  # paper eqs. (10)-(12)
                learned = self.stim_map.update(q, qd, self.stim_filt.clone(), t, tau_hat)
                info["learned"] = learned is not False
                if learned is False:
                    info["outlier_rejected"] = True
                    self.n_outliers += 1
        # paper eqs. (14)-(15)
        tau_d = elbow_inverse_dynamics(self.dynamics, q, qd_ref, qdd_ref) - self.kp * (q - q_ref) - self.kd * (qd - qd_ref)
        info["tau_des"] = float(tau_d)
        cap: float | None = None
        if self.online:
            warm = float(self.stim_eff_prev) if bool(torch.isfinite(self.stim_eff_prev)) else None
            s_eff, eta = self.stim_map.invert(q, qd, t, tau_d, stim_hi=float(self.safety.stim_max), warm_start=warm)
            info["eta"] = float(eta)
            if float(eta) > self.eta_max:
                s_eff = self.calibration.inverse(q, qd, tau_d)
                info["fallback"] = True
                self.n_fallback += 1
                cap = self.fallback_cap
        else:
            s_eff = self.stim_map.inverse(q, qd, tau_d)
        s_eff = s_eff.clamp(0.0, float(self.safety.stim_max))
        info["stim_eff"] = float(s_eff)
        self.stim_eff_prev.copy_(s_eff)
        cmd = self.stim_filt + (s_eff - self.stim_filt) * self.lead
        s = self.safety(cmd, cap=cap)
        return float(s), info

    def map_torque(self, q: Tensor, qd: Tensor, stim: Tensor, t: Tensor) -> Tensor:
        """The controller's current stimulation-to-torque model at ``[M]`` points (for evaluation)."""
        if self.online:
            return self.stim_map.predict(q, qd, stim, t)[0]
        return self.stim_map(q, qd, stim)


class PIDStimController(TransactionalLoad, nn.Module):
    """Model-free PID on the elbow angle: ``I = I_bias + K_p e + K_i int e + K_d e_dot``, ``e = q_ref - q``.

    Anti-windup by conditional integration (the integrator freezes while the output saturates).
    Same safety layer (bounds, rate limit, sensor-fault hold) as :class:`MapController`.
    Gains in mA/rad, mA/(rad s), mA s/rad; the defaults come from a grid search on the nominal
    patient (60 s session, best full-session RMSE among stable settings; twice the gains oscillate).
    ``load_state_dict`` is transactional and validated (CRC-32 included).
    """

    _state_checksum = True

    def __init__(self, kp: float = 100.0, ki: float = 1200.0, kd: float = 40.0, bias: float = 25.0, dt: float = 0.02,
                 stim_max: float = 60.0, rate_limit: float = 150.0) -> None:
        super().__init__()
        for name, v in (("kp", kp), ("ki", ki), ("kd", kd), ("bias", bias)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        self.kp, self.ki, self.kd, self.bias, self.dt = kp, ki, kd, bias, dt
        self.safety = StimulationSafety(stim_max, rate_limit, dt)
        self.register_buffer("integral", torch.tensor(0.0, dtype=torch.float64))
        self.register_buffer("n_rejected", torch.tensor(0, dtype=torch.int64))
        self.register_buffer("n_fallback", torch.tensor(0, dtype=torch.int64))

    def reset_filter(self, stim_filt: float = 0.0, stim_prev: float = 0.0) -> None:
        self.safety.stim_prev.fill_(float(stim_prev))

    @torch.no_grad()
    def step(self, obs: Any, qdd: Any) -> tuple[float, dict[str, Any]]:
        x, ok = parse_observation(obs, qdd)
        info: dict[str, Any] = {"fallback": not ok, "measurement_rejected": not ok, "eta": float("nan"),
                                "tau_des": float("nan"), "stim_eff": float("nan"), "learned": False}
        if not ok:
            self.n_rejected += 1
            self.n_fallback += 1
            return float(self.safety(self.safety.stim_prev * 0.9)), info
        q, qd, q_ref, qd_ref = x[0], x[1], x[2], x[3]
        e, ed = q_ref - q, qd_ref - qd
        u = self.bias + self.kp * e + self.ki * self.integral + self.kd * ed
        saturated = (u >= self.safety.stim_max and e > 0) or (u <= 0 and e < 0)
        if not saturated:
            self.integral += e * self.dt
        return float(self.safety(u)), info
