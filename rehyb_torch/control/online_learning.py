"""Online residual learner: the personalised feedforward of paper 1 Sec. IV.

Paper 1 ("Personalized Rehabilitation Robotics based on Online Learning Control") models physical
human-robot interaction as eq. (1), ``H(q) qdd + C(q, qd) qd + g(q) + f_i(x) = u`` with the
measurement vector ``x = [q, qd, qdd, t]`` of length ``3 d + 1``. The unknown patient torque is
observed without a force sensor through eqs. (10)-(11):

    y = f_i(x) = u - u_hat(x),      u_hat(x) = H(q) qdd + C(q, qd) qd + g(q),

sampled at the control rate ``1 / tau`` (eq. (12)), one LoG-GP per output dimension, and its
prediction ``mu(x)`` is added as feedforward to CTC + PD, eq. (13):

    u = u_CTC(q, qd, q_ref, qd_ref, qdd_ref) + u_PD(e, ed) + mu(x).

Design decisions (the reasons and the measurements behind them: ``docs/study.md``):

* **One acceleration signal for training and query (no covariate shift).** The label of eq. (11)
  needs the acceleration the applied ``u`` produced, ``qdd_k = (qd_{k+1} - qd_k) / tau``, known one
  tick later; the GP *input* must be known when ``u`` is chosen and be the same quantity at
  training and query time. The acceleration entry ``a_k`` of ``x_k`` is therefore one of:

  - ``accel_feature="filtered"`` (default): a causal first-order low-pass (cut-off
    ``accel_cutoff_hz``; ``None``: the raw last measurement) of the measured accelerations up to
    the interval that *ended* at tick ``k``. The pair ``(x_k, y_k)`` carries the filter state of
    tick ``k`` (before the label's own interval is added), the query at ``k + 1`` the state of
    ``k + 1``: the same signal, one tick apart, as eq. (12) samples it.
  - ``accel_feature="reference"``: ``qdd_ref_k`` at training and query time (noise free).

  The label always uses the measured acceleration of the interval, so eq. (10) holds exactly.
* **How ``t`` enters.** ``t`` is the time since the start of the run [s] (within-run changes such as
  fatigue, paper 1 Remark 1). Inputs are divided by fixed per-dimension ``input_scale`` (a-priori
  length scales in physical units), so one initial length scale (1) fits all dimensions.
* **Predict-then-update.** :meth:`OnlineResidualLearner.step` first adds the training pair of the
  previous tick, then predicts at the current tick (one update and one prediction per tick, both
  timed).
* **Plausible range.** Bad measurements (wrong shape, NaN or inf anywhere, a non-finite ``y``)
  raise ``ValueError`` naming the argument. Finite outliers are rejected too, so one sample can
  never poison the model: a label with ``|y_j| > target_limit`` (default 1e4 in the units of ``u``;
  the study passes the actuator force limit), a scaled input with ``|x_j| > input_limit`` (default
  1000 length scales; the time entry only needs to be finite and >= 0), or a measured ``qdd``
  outside that input range (scaled like the acceleration entry, so the filter, a convex
  combination of accepted accelerations, stays inside it). A rejected sample raises
  ``ValueError``, is counted in ``num_rejected`` and leaves the model and the filter untouched.
"""

from __future__ import annotations

import math
import time
from typing import Any, Literal, Protocol

import numpy as np
import torch
from torch import Tensor, nn

from rehyb_torch.gp._state import TransactionalLoad
from rehyb_torch.gp.transforms import AffineInput
from rehyb_torch.threads import scoped

__all__ = ["InverseDynamics", "OnlineResidualLearner", "hyper_at_bound_fraction", "make_loggp",
           "split_fraction_per_input"]


class InverseDynamics(Protocol):
    """Anything with ``inverse_dynamics(q [..., d], qd [..., d], qdd [..., d]) -> [..., d]`` (eq. (11))."""

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor: ...


def make_loggp(dof: int, *, n_bar: int = 100, lengthscale: float = 1.0, signal_std: float = 1.0, noise_std: float = 0.1,
               hyper_update: str | None = "rprop", seed: int = 0, dtype: torch.dtype = torch.float64,
               **kwargs: Any) -> nn.Module:
    """A LoG-GP (paper 1 Sec. III-B) for the residual: input ``3 dof + 1``, output ``dof``.

    One independent GP per output dimension, as in Sec. IV-A, is what the LoG-GP's batched
    outputs implement; RPROP hyperparameter steps (eq. (8)) by default, as in Sec. V-B.
    """
    from rehyb_torch.loggp import LoGGP

    return LoGGP(3 * dof + 1, dof, n_bar=n_bar, lengthscale=lengthscale, signal_std=signal_std, noise_std=noise_std,
                 hyper_update=hyper_update, seed=seed, dtype=dtype, **kwargs)


def split_fraction_per_input(model: Any) -> list[float]:
    """Fraction of a LoG-GP's splits that fall on each input dimension: ``[d_x]`` (NaN before any split).

    Reads the tree of :class:`rehyb_torch.loggp.LoGGP` (``split_dim`` of the internal nodes).
    """
    n_nodes = int(model.meta[0])
    child = model.child[:n_nodes, 0]
    dims = model.split_dim[:n_nodes][child >= 0]
    d = int(model.input_dim)
    if dims.numel() == 0:
        return [float("nan")] * d
    counts = torch.bincount(dims.to(torch.int64), minlength=d).to(torch.float64)
    return (counts / counts.sum()).tolist()


def hyper_at_bound_fraction(model: Any, rel_tol: float = 1e-6) -> dict[str, float]:
    """Fraction of the leaf hyperparameters of a LoG-GP that sit at a bound of their box.

    Over all leaves and outputs: length scales ``[S, p, d]``, signal std ``[S, p]`` and noise std
    ``[S, p]`` (log values compared with ``theta_lo`` / ``theta_hi`` ``[p, d + 2]``; a value within
    ``rel_tol`` (in log units) of a bound counts). Returns the fractions at the lower, the upper and
    any bound, overall and per kind (``lengthscale``, ``signal``, ``noise``).
    """
    slots = [int(s) for s in model.node_slot[: int(model.meta[0])].tolist() if s >= 0]
    d = int(model.input_dim)
    th = torch.cat([model.log_ls[slots], model.log_sf[slots][..., None], model.log_sn[slots][..., None]], -1)  # [L, p, d+2]
    lo, hi = model.theta_lo.to(th.dtype), model.theta_hi.to(th.dtype)
    at_lo, at_hi = th <= lo + rel_tol, th >= hi - rel_tol
    out: dict[str, float] = {}
    for name, sl in (("all", slice(None)), ("lengthscale", slice(0, d)), ("signal", slice(d, d + 1)),
                     ("noise", slice(d + 1, d + 2))):
        n = max(th[..., sl].numel(), 1)
        out[f"{name}_lower"] = float(at_lo[..., sl].sum()) / n
        out[f"{name}_upper"] = float(at_hi[..., sl].sum()) / n
        out[name] = float((at_lo[..., sl] | at_hi[..., sl]).sum()) / n
    return out


class OnlineResidualLearner(TransactionalLoad, nn.Module):
    """Learns ``f_i(x) = u - u_hat(x)`` online (eqs. (10)-(12)) and serves it as feedforward (eq. (13)).

    Args:
        dynamics: known robot model providing ``inverse_dynamics`` (Assumption 1, eq. (11)).
        dof: number of joints ``d``.
        model: regression model with ``update(x [d_x], y [d])`` and ``predict(x [d_x]) -> (mean
            [d], var [d])`` (the LoG-GP contract); ``None`` builds :func:`make_loggp`.
        input_transform: the scaling of ``x`` before it reaches the GP, an
            :class:`~rehyb_torch.gp.transforms.AffineInput` of dimension ``3 d + 1`` (the GP sees
            ``(x - offset) / scale``); default: built from ``input_scale`` / ``input_offset``.
        input_scale: shorthand, ``[3 d + 1]`` positive scales of the default transform (ones).
        input_offset: shorthand, ``[3 d + 1]`` offsets of the default transform (zeros).
        accel_feature: ``"filtered"`` (default) or ``"reference"``: the acceleration entry of
            ``x`` at training *and* query time (module docstring).
        accel_cutoff_hz: cut-off of the causal first-order low-pass of the measured acceleration
            (``"filtered"``); ``None``: the raw last measured acceleration.
        control_period: ``tau`` [s] of the loop (the filter's sample time).
        feedforward_limit: optional ``[d]`` or scalar bound on ``|mu|`` (a safety clamp; ``None``
            leaves the prediction untouched).
        clamp_to_observed: also bound ``|mu_j|`` by the largest ``|y_j|`` learned so far (buffer
            ``label_max``): paper 1's safety argument ("the magnitude of LoG-GP predictions is
            restricted through the observed torques, which are applied by the patient") enforced
            rather than assumed; a GP mean can overshoot its data where the kernel matrix is
            ill-conditioned.
        target_limit: plausible bound on ``|y_j|`` (default 1e4 in the units of ``u``; ``None``:
            none); larger labels are rejected.
        input_limit: bound on the scaled inputs ``|x_j|`` other than time and on the scaled
            measured acceleration (``None``: none); farther samples are rejected.
        dtype: floating dtype of buffers and GP inputs (float64 recommended).

    Buffers: ``feedforward_limit``, ``accel_state`` ``[d]``, ``num_updates``, ``num_rejected``
    (all part of the ``state_dict``); the input transform (``input_transform.scale``,
    ``input_transform.offset``) and the model (when it is an ``nn.Module``) are registered
    submodules.  Checkpoints of the earlier layout (``input_scale``, ``input_offset`` as own
    buffers) load. ``load_state_dict`` is transactional and validated
    (the learner's buffers and the model's, CRC-32 included): on any failure nothing changes.
    ``feedforward_limit`` is ``inf`` where unbounded (the only non-finite value a checkpoint may hold).
    """

    _state_checksum = True
    _nonfinite_ok = ("feedforward_limit",)
    _renamed_state = {"input_scale": "input_transform.scale", "input_offset": "input_transform.offset"}

    def __init__(self, dynamics: InverseDynamics, dof: int, model: Any | None = None, *,
                 input_transform: AffineInput | None = None, input_scale: Tensor | None = None,
                 input_offset: Tensor | None = None,
                 accel_feature: Literal["filtered", "reference"] = "filtered", accel_cutoff_hz: float | None = 5.0,
                 control_period: float = 0.005, feedforward_limit: float | Tensor | None = None,
                 clamp_to_observed: bool = False, target_limit: float | None = 1e4, input_limit: float | None = 1e3,
                 dtype: torch.dtype = torch.float64, **model_kwargs: Any) -> None:
        super().__init__()
        if not isinstance(dof, int) or dof < 1:
            raise ValueError(f"dof must be a positive int, got {dof!r}")
        if accel_feature not in ("filtered", "reference"):
            raise ValueError(f"accel_feature must be 'filtered' or 'reference', got {accel_feature!r}")
        if accel_cutoff_hz is not None and not (math.isfinite(accel_cutoff_hz) and accel_cutoff_hz > 0):
            raise ValueError(f"accel_cutoff_hz must be None or a finite rate > 0 [Hz], got {accel_cutoff_hz!r}")
        if not (math.isfinite(control_period) and control_period > 0):
            raise ValueError(f"control_period must be a finite time > 0 [s], got {control_period!r}")
        for name, v in (("target_limit", target_limit), ("input_limit", input_limit)):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be None or finite and > 0, got {v!r}")
        if not hasattr(dynamics, "inverse_dynamics"):
            raise ValueError("dynamics must provide inverse_dynamics(q, qd, qdd) (paper 1 eq. (11))")
        self.dynamics = dynamics
        self.dof = dof
        self.input_dim = 3 * dof + 1
        self.accel_feature = accel_feature
        self.accel_cutoff_hz = accel_cutoff_hz
        # first-order low-pass y <- y + alpha (x - y), alpha = 1 - exp(-2 pi f_c tau) (exact ZOH discretisation)
        self._alpha = 1.0 if accel_cutoff_hz is None else 1.0 - math.exp(-2.0 * math.pi * accel_cutoff_hz * control_period)
        self.target_limit = target_limit
        self.input_limit = input_limit
        if model is None:
            model = make_loggp(dof, dtype=dtype, **model_kwargs)
        for name in ("update", "predict"):
            if not callable(getattr(model, name, None)):
                raise ValueError(f"model must provide {name}(), got {type(model).__name__}")
        self.model = model  # registered as submodule if it is an nn.Module
        if input_transform is None:
            input_transform = AffineInput(self.input_dim, input_scale, input_offset, dtype=dtype)
        elif input_scale is not None or input_offset is not None:
            raise ValueError("give input_transform or the shorthand input_scale / input_offset, not both")
        elif not isinstance(input_transform, AffineInput) or input_transform.dim != self.input_dim:
            raise ValueError(f"input_transform must be an AffineInput of dimension {self.input_dim}, got {input_transform!r}")
        self.input_transform = input_transform
        if feedforward_limit is None:
            self.register_buffer("feedforward_limit", torch.full((dof,), float("inf"), dtype=dtype))
        else:
            lim = torch.as_tensor(feedforward_limit, dtype=dtype).expand(dof).clone()
            if not bool(torch.isfinite(lim).all()) or not bool((lim > 0).all()):
                raise ValueError(f"feedforward_limit must be finite and positive (scalar or [{dof}]), got {lim.tolist()}")
            self.register_buffer("feedforward_limit", lim)
        self.clamp_to_observed = bool(clamp_to_observed)
        self.register_buffer("label_max", torch.zeros(dof, dtype=dtype))
        self.register_buffer("accel_state", torch.zeros(dof, dtype=dtype))
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("num_rejected", torch.zeros((), dtype=torch.long))
        self.last_update_s = 0.0
        self.last_predict_s = 0.0

    @property
    def input_scale(self) -> Tensor:
        """``[3 d + 1]`` scales of :attr:`input_transform`."""
        return self.input_transform.scale

    @property
    def input_offset(self) -> Tensor:
        """``[3 d + 1]`` offsets of :attr:`input_transform`."""
        return self.input_transform.offset

    @property
    def dtype_(self) -> torch.dtype:
        """Floating dtype of the buffers and GP inputs (follows ``.to()``)."""
        return self.feedforward_limit.dtype

    def _validate_loaded(self) -> None:
        """A loaded learner needs limits > 0 (or inf) and counts >= 0 (the transform checks its scales)."""
        if bool(self.feedforward_limit.isnan().any()) or not bool((self.feedforward_limit > 0).all()):
            raise ValueError(f"loaded feedforward_limit must be > 0 (inf: unbounded), got {self.feedforward_limit.tolist()}")
        if bool((self.label_max < 0).any()) or int(self.num_updates) < 0 or int(self.num_rejected) < 0:
            raise ValueError("loaded label_max, num_updates and num_rejected must be >= 0")

    # ------------------------------------------------------------------ helpers
    def _vec(self, name: str, v: Any, n: int | None = None) -> Tensor:
        n = self.dof if n is None else n
        if (v.is_complex() if isinstance(v, Tensor) else np.iscomplexobj(v)):
            raise ValueError(f"{name} must be real, got a complex value")
        t = torch.as_tensor(v, dtype=self.dtype_, device=self.feedforward_limit.device)
        if t.shape != (n,):
            raise ValueError(f"{name} must have shape [{n}], got {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite (no NaN/inf), got {t.tolist()}")
        return t

    def _time(self, t: Any) -> Tensor:
        tt = torch.as_tensor(t, dtype=self.dtype_, device=self.feedforward_limit.device).reshape(-1)
        if tt.shape != (1,) or not bool(torch.isfinite(tt).all()) or float(tt) < 0:
            raise ValueError(f"t must be a finite scalar time >= 0 [s] since the start of the run, got {t!r}")
        return tt

    def reset_run(self) -> None:
        """Start of a run (device at rest): the acceleration filter restarts at 0; the model is kept."""
        self.accel_state.zero_()

    def accel_input(self, qdd_ref: Any = None) -> Tensor:
        """The acceleration entry of ``x`` now: the filter state or ``qdd_ref`` ``[d]``."""
        if self.accel_feature == "reference":
            if qdd_ref is None:
                raise ValueError("qdd_ref is required with accel_feature='reference'")
            return self._vec("qdd_ref", qdd_ref)
        return self.accel_state.clone()

    def features(self, q: Any, qd: Any, accel: Any, t: Any) -> Tensor:
        """Scaled measurement ``(x - offset) / scale`` with ``x = [q, qd, a, t]`` (eq. (1)): ``[3 d + 1]``.

        ``accel`` is the acceleration entry (see :meth:`accel_input`).
        """
        x = torch.cat([self._vec("q", q), self._vec("qd", qd), self._vec("accel", accel), self._time(t)])
        x = self.input_transform(x)
        if self.input_limit is not None and bool((x[:-1].abs() > self.input_limit).any()):  # t grows over a session
            raise ValueError(f"x is outside the plausible input range (|x_j| <= {self.input_limit:g} length scales): "
                             f"{x.tolist()}")
        return x

    def _check_measured_accel(self, qdd: Any) -> Tensor:
        """The measured ``qdd`` ``[d]``, finite and inside the plausible input range of the acceleration entry."""
        a = self._vec("qdd", qdd)
        if self.input_limit is not None:
            sl = slice(2 * self.dof, 3 * self.dof)
            if bool((self.input_transform(a, sl).abs() > self.input_limit).any()):
                raise ValueError(f"qdd (measured acceleration) {a.tolist()} is outside the plausible input range "
                                 f"(|qdd_j - offset_j| / scale_j <= {self.input_limit:g} length scales)")
        return a

    def residual(self, q: Any, qd: Any, qdd: Any, u: Any) -> Tensor:
        """Training target ``y = u - u_hat(x)`` of eqs. (10)-(11) with the measured ``qdd``: ``[d]``."""
        qt, qdt, qddt, ut = self._vec("q", q), self._vec("qd", qd), self._vec("qdd", qdd), self._vec("u", u)
        with torch.no_grad():
            uhat = self.dynamics.inverse_dynamics(qt, qdt, qddt)
        uhat = torch.as_tensor(uhat, dtype=self.dtype_, device=ut.device).reshape(self.dof)
        y = ut - uhat
        if not bool(torch.isfinite(y).all()):
            raise ValueError(f"y = u - u_hat(x) is not finite ({y.tolist()}); check u and the dynamics")
        if self.target_limit is not None and bool((y.abs() > self.target_limit).any()):
            raise ValueError(f"y = u - u_hat(x) = {y.tolist()} is outside the plausible range |y_j| <= {self.target_limit:g}")
        return y

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    @scoped(0)  # per-tick: one thread (rehyb_torch.threads)
    def observe(self, q: Any, qd: Any, qdd: Any, t: Any, u: Any, qdd_ref: Any = None) -> Tensor:
        """Add one training pair of eq. (12) and advance the acceleration filter.

        ``q, qd, t``: state and time when ``u`` was chosen; ``u`` the applied (saturated) force;
        ``qdd`` the mean acceleration it produced over the interval (label, eq. (11));
        ``qdd_ref`` the reference acceleration of that tick (needed by ``accel_feature="reference"``).
        The input is ``x = [q, qd, a, t]`` with ``a`` as known when ``u`` was chosen. Returns ``y``
        ``[d]``. Raises ``ValueError`` (model and filter unchanged) on bad or implausible input.
        """
        try:
            x = self.features(q, qd, self.accel_input(qdd_ref), t)
            a = self._check_measured_accel(qdd)
            y = self.residual(q, qd, qdd, u)
        except ValueError:
            self.num_rejected += 1
            raise
        t0 = time.perf_counter()
        self.model.update(x, y)
        self.last_update_s = time.perf_counter() - t0
        self.num_updates += 1
        self.accel_state += self._alpha * (a - self.accel_state)
        torch.maximum(self.label_max, y.abs(), out=self.label_max)
        return y

    @torch.no_grad()
    @scoped(0)  # per-tick: one thread (rehyb_torch.threads)
    def feedforward(self, q: Any, qd: Any, t: Any, qdd_ref: Any = None) -> Tensor:
        """LoG-GP mean ``mu(x)`` concatenated over outputs (Sec. IV-A), the last term of eq. (13): ``[d]``.

        Queried at ``x = [q, qd, a, t]`` with the same acceleration signal the model was trained
        on. Before any update the prior mean 0 is returned.
        """
        x = self.features(q, qd, self.accel_input(qdd_ref), t)
        if int(self.num_updates) == 0:
            self.last_predict_s = 0.0
            return torch.zeros(self.dof, dtype=self.dtype_, device=self.feedforward_limit.device)
        t0 = time.perf_counter()
        mean, _ = self.model.predict(x)
        self.last_predict_s = time.perf_counter() - t0
        mean = torch.as_tensor(mean, dtype=self.dtype_, device=self.feedforward_limit.device).reshape(self.dof)
        if not bool(torch.isfinite(mean).all()):
            raise RuntimeError(f"model prediction is not finite: {mean.tolist()}")
        lim = torch.minimum(self.feedforward_limit, self.label_max) if self.clamp_to_observed else self.feedforward_limit
        return torch.maximum(torch.minimum(mean, lim), -lim)

    @torch.no_grad()
    @scoped(0)  # per-tick: one thread (rehyb_torch.threads)
    def step(self, q: Any, qd: Any, qdd_ref: Any, t: Any, *,
             prev: tuple[Any, Any, Any, Any, Any, Any] | None = None) -> Tensor:
        """Predict-then-update tick of the 200 Hz loop: learn from ``prev``, then predict now.

        Args:
            q, qd: current measured state ``[d]``; qdd_ref: reference acceleration ``[d]``;
            t: time since the start of the run [s].
            prev: ``(q, qd, qdd_measured, t, u_applied, qdd_ref)`` of the previous tick, or ``None``.
        Returns the feedforward ``mu(x)`` ``[d]``. A rejected ``prev`` raises ``ValueError``.
        """
        if prev is not None:
            self.observe(*prev)
        return self.feedforward(q, qd, t, qdd_ref)

    def forward(self, q: Tensor, qd: Tensor, t: Tensor, qdd_ref: Tensor | None = None) -> Tensor:
        """Alias of :meth:`feedforward` so the learner can be used as a module: ``[d]``."""
        return self.feedforward(q, qd, t, qdd_ref)
