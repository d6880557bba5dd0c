"""Online residual learner: the personalised feedforward of paper 1 Sec. IV.

Paper 1 (``../shared/papers/rehyb-d5.4-gp-system-identification.txt``) models physical
human-robot interaction as eq. (1), ``H(q) qdd + C(q, qd) qd + g(q) + f_i(x) = u`` with the
measurement vector ``x = [q, qd, qdd, t]`` of length ``3 d + 1``. The unknown patient torque is
observed without a force sensor through eqs. (10)-(11):

    y = f_i(x) = u - u_hat(x),      u_hat(x) = H(q) qdd + C(q, qd) qd + g(q),

sampled at the control rate ``1 / tau`` (eq. (12)), one LoG-GP per output dimension, and its
prediction ``mu(x)`` is added as feedforward to CTC + PD, eq. (13):

    u = u_CTC(q, qd, q_ref, qd_ref, qdd_ref) + u_PD(e, ed) + mu(x).

Design decisions (documented in ``docs/study.md``):

* **Which ``qdd`` at prediction time.** Training pairs use the *measured* acceleration of the
  tick that followed the applied ``u`` (it is only known afterwards). At prediction time the
  acceleration the controller is about to produce is not known yet, so the feedforward is
  queried at the *reference* acceleration ``qdd_ref``: it is the patient torque the device must
  compensate along the desired motion, and equals the measured one once tracking is good.
  ``prediction_accel="measured"`` (the last measured acceleration) is offered as the causal
  alternative.
* **How ``t`` enters.** ``t`` is the time since the start of the current run in seconds, so one
  model learned over several runs of one participant sees the same ``t`` range in each run and
  represents within-run changes such as fatigue (paper 1 Remark 1). Inputs are affinely scaled by
  fixed, user-given per-dimension ``input_scale`` (e.g. the reference amplitudes and the run
  duration) before they reach the GP, so that one initial length scale fits all dimensions.
* **Predict-then-update.** :meth:`OnlineResidualLearner.step` first adds the training pair of the
  previous tick, then predicts at the current tick, so a 200 Hz loop costs one update and one
  prediction per tick; both are timed.

Bad measurements (wrong shape, NaN or inf anywhere, including a non-finite ``y``) raise
``ValueError`` naming the argument; the model is left untouched.
"""

from __future__ import annotations

import time
from typing import Any, Literal, Protocol

import torch
from torch import Tensor, nn

__all__ = ["InverseDynamics", "OnlineResidualLearner", "make_loggp"]


class InverseDynamics(Protocol):
    """Anything with ``inverse_dynamics(q [..., d], qd [..., d], qdd [..., d]) -> [..., d]`` (eq. (11))."""

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor: ...


def make_loggp(
    dof: int,
    *,
    n_bar: int = 100,
    lengthscale: float = 1.0,
    signal_std: float = 1.0,
    noise_std: float = 0.1,
    hyper_update: str | None = "rprop",
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    **kwargs: Any,
) -> nn.Module:
    """A LoG-GP (paper 1 Sec. III-B) for the residual: input ``3 dof + 1``, output ``dof``.

    One independent GP per output dimension, as in Sec. IV-A, is what the LoG-GP's batched
    outputs implement; RPROP hyperparameter steps (eq. (8)) by default, as in Sec. V-B.
    """
    from rehyb_torch.loggp import LoGGP

    return LoGGP(
        3 * dof + 1,
        dof,
        n_bar=n_bar,
        lengthscale=lengthscale,
        signal_std=signal_std,
        noise_std=noise_std,
        hyper_update=hyper_update,
        seed=seed,
        dtype=dtype,
        **kwargs,
    )


class OnlineResidualLearner(nn.Module):
    """Learns ``f_i(x) = u - u_hat(x)`` online (eqs. (10)-(12)) and serves it as feedforward (eq. (13)).

    Args:
        dynamics: known robot model providing ``inverse_dynamics`` (Assumption 1, eq. (11)).
        dof: number of joints ``d``.
        model: regression model with ``update(x [d_x], y [d])`` and ``predict(x [d_x]) -> (mean
            [d], var [d])`` (the LoG-GP contract); ``None`` builds :func:`make_loggp`.
        input_scale: ``[3 d + 1]`` positive scales; the GP sees ``(x - input_offset) / input_scale``.
        input_offset: ``[3 d + 1]`` offsets (default zeros).
        prediction_accel: ``"reference"`` (default, ``qdd_ref``) or ``"measured"`` (last measured
            acceleration) as the acceleration entry of the query point.
        feedforward_limit: optional ``[d]`` or scalar bound on ``|mu|`` (a safety clamp; ``None``
            leaves the prediction untouched).
        dtype: floating dtype of buffers and GP inputs (float64 recommended).

    Buffers: ``input_scale``, ``input_offset``, ``num_updates``, ``num_rejected`` (all part of the
    ``state_dict``); the model is a registered submodule when it is an ``nn.Module``.
    """

    def __init__(
        self,
        dynamics: InverseDynamics,
        dof: int,
        model: Any | None = None,
        *,
        input_scale: Tensor | None = None,
        input_offset: Tensor | None = None,
        prediction_accel: Literal["reference", "measured"] = "reference",
        feedforward_limit: float | Tensor | None = None,
        dtype: torch.dtype = torch.float64,
        **model_kwargs: Any,
    ) -> None:
        super().__init__()
        if not isinstance(dof, int) or dof < 1:
            raise ValueError(f"dof must be a positive int, got {dof!r}")
        if prediction_accel not in ("reference", "measured"):
            raise ValueError(f"prediction_accel must be 'reference' or 'measured', got {prediction_accel!r}")
        if not hasattr(dynamics, "inverse_dynamics"):
            raise ValueError("dynamics must provide inverse_dynamics(q, qd, qdd) (paper 1 eq. (11))")
        self.dynamics = dynamics
        self.dof = dof
        self.input_dim = 3 * dof + 1
        self.prediction_accel = prediction_accel
        self.dtype_ = dtype
        if model is None:
            model = make_loggp(dof, dtype=dtype, **model_kwargs)
        for name in ("update", "predict"):
            if not callable(getattr(model, name, None)):
                raise ValueError(f"model must provide {name}(), got {type(model).__name__}")
        self.model = model  # registered as submodule if it is an nn.Module
        scale = torch.ones(self.input_dim, dtype=dtype) if input_scale is None else torch.as_tensor(input_scale, dtype=dtype).clone()
        offset = torch.zeros(self.input_dim, dtype=dtype) if input_offset is None else torch.as_tensor(input_offset, dtype=dtype).clone()
        if scale.shape != (self.input_dim,) or not bool(torch.isfinite(scale).all()) or not bool((scale > 0).all()):
            raise ValueError(f"input_scale must be a finite positive tensor of shape [{self.input_dim}], got {tuple(scale.shape)}")
        if offset.shape != (self.input_dim,) or not bool(torch.isfinite(offset).all()):
            raise ValueError(f"input_offset must be a finite tensor of shape [{self.input_dim}], got {tuple(offset.shape)}")
        self.register_buffer("input_scale", scale)
        self.register_buffer("input_offset", offset)
        if feedforward_limit is None:
            self.register_buffer("feedforward_limit", torch.full((dof,), float("inf"), dtype=dtype))
        else:
            lim = torch.as_tensor(feedforward_limit, dtype=dtype).expand(dof).clone()
            if not bool((lim > 0).all()):
                raise ValueError(f"feedforward_limit must be positive (scalar or [{dof}]), got {lim.tolist()}")
            self.register_buffer("feedforward_limit", lim)
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("num_rejected", torch.zeros((), dtype=torch.long))
        self._pending: tuple[Tensor, Tensor] | None = None
        self.last_update_s = 0.0
        self.last_predict_s = 0.0

    # ------------------------------------------------------------------ helpers
    def _vec(self, name: str, v: Any, n: int | None = None) -> Tensor:
        n = self.dof if n is None else n
        t = torch.as_tensor(v, dtype=self.dtype_, device=self.input_scale.device)
        if t.shape != (n,):
            raise ValueError(f"{name} must have shape [{n}], got {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite (no NaN/inf), got {t.tolist()}")
        return t

    def _time(self, t: Any) -> Tensor:
        tt = torch.as_tensor(t, dtype=self.dtype_, device=self.input_scale.device).reshape(-1)
        if tt.shape != (1,) or not bool(torch.isfinite(tt).all()) or float(tt) < 0:
            raise ValueError(f"t must be a finite scalar time >= 0 [s] since the start of the run, got {t!r}")
        return tt

    def features(self, q: Any, qd: Any, qdd: Any, t: Any) -> Tensor:
        """Scaled measurement ``(x - offset) / scale`` with ``x = [q, qd, qdd, t]`` (eq. (1)): ``[3 d + 1]``."""
        x = torch.cat([self._vec("q", q), self._vec("qd", qd), self._vec("qdd", qdd), self._time(t)])
        return (x - self.input_offset) / self.input_scale

    def residual(self, q: Any, qd: Any, qdd: Any, u: Any) -> Tensor:
        """Training target ``y = u - u_hat(x)`` of eqs. (10)-(11): ``[d]``."""
        qt, qdt, qddt, ut = self._vec("q", q), self._vec("qd", qd), self._vec("qdd", qdd), self._vec("u", u)
        with torch.no_grad():
            uhat = self.dynamics.inverse_dynamics(qt, qdt, qddt)
        uhat = torch.as_tensor(uhat, dtype=self.dtype_, device=ut.device).reshape(self.dof)
        y = ut - uhat
        if not bool(torch.isfinite(y).all()):
            raise ValueError(f"y = u - u_hat(x) is not finite ({y.tolist()}); check u and the dynamics")
        return y

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    def observe(self, q: Any, qd: Any, qdd: Any, t: Any, u: Any) -> Tensor:
        """Add one training pair of eq. (12): ``x = [q, qd, qdd_measured, t]``, ``y = u - u_hat(x)``.

        ``u`` is the torque that was applied (after any saturation), ``qdd`` the acceleration it
        produced. Returns ``y`` ``[d]``. Raises ``ValueError`` (model unchanged) on bad input.
        """
        try:
            x = self.features(q, qd, qdd, t)
            y = self.residual(q, qd, qdd, u)
        except ValueError:
            self.num_rejected += 1
            raise
        t0 = time.perf_counter()
        self.model.update(x, y)
        self.last_update_s = time.perf_counter() - t0
        self.num_updates += 1
        return y

    @torch.no_grad()
    def feedforward(self, q: Any, qd: Any, qdd: Any, t: Any) -> Tensor:
        """LoG-GP mean ``mu(x)`` concatenated over outputs (Sec. IV-A), the last term of eq. (13): ``[d]``.

        ``qdd`` is the acceleration entry of the query (``qdd_ref`` under the default
        ``prediction_accel="reference"``). Before any update the prior mean 0 is returned.
        """
        x = self.features(q, qd, qdd, t)
        if int(self.num_updates) == 0:
            self.last_predict_s = 0.0
            return torch.zeros(self.dof, dtype=self.dtype_, device=self.input_scale.device)
        t0 = time.perf_counter()
        mean, _ = self.model.predict(x)
        self.last_predict_s = time.perf_counter() - t0
        mean = torch.as_tensor(mean, dtype=self.dtype_, device=self.input_scale.device).reshape(self.dof)
        if not bool(torch.isfinite(mean).all()):
            raise RuntimeError(f"model prediction is not finite: {mean.tolist()}")
        return torch.maximum(torch.minimum(mean, self.feedforward_limit), -self.feedforward_limit)

    @torch.no_grad()
    def step(
        self,
        q: Any,
        qd: Any,
        qdd_ref: Any,
        t: Any,
        *,
        prev: tuple[Any, Any, Any, Any, Any] | None = None,
        qdd_measured_last: Any | None = None,
    ) -> Tensor:
        """Predict-then-update tick of the 200 Hz loop: learn from ``prev``, then predict now.

        Args:
            q, qd: current measured state ``[d]``; qdd_ref: reference acceleration ``[d]``;
            t: time since the start of the run [s].
            prev: ``(q, qd, qdd_measured, t, u_applied)`` of the previous tick, or ``None``.
            qdd_measured_last: last measured acceleration ``[d]`` (used only under
                ``prediction_accel="measured"``; defaults to ``prev``'s).
        Returns the feedforward ``mu(x)`` ``[d]``. A rejected ``prev`` raises ``ValueError``.
        """
        if prev is not None:
            self.observe(*prev)
        if self.prediction_accel == "reference":
            acc = qdd_ref
        else:
            acc = qdd_measured_last if qdd_measured_last is not None else (prev[2] if prev is not None else qdd_ref)
        return self.feedforward(q, qd, acc, t)

    def forward(self, q: Tensor, qd: Tensor, qdd: Tensor, t: Tensor) -> Tensor:
        """Alias of :meth:`feedforward` so the learner can be used as a module: ``[d]``."""
        return self.feedforward(q, qd, qdd, t)
