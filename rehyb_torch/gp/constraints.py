"""Bounded hyperparameters: an unconstrained ``raw_*`` parameter plus a constraint transform.

The pattern of GPyTorch's ``register_constraint``: a model stores an unconstrained
``nn.Parameter`` (``raw_log_lengthscale``, ``raw_lengthscale``, ...) that optimisers move freely,
registers a constraint for it, and reads the hyperparameter as ``constraint.transform(raw)``.
Setting a value goes through ``constraint.inverse_transform(value)``. The constraints hold no
tensors, so they add nothing to a ``state_dict``.

* :class:`Positive` - ``value = exp(raw)`` (``raw = log value``): length scales, signal and noise
  standard deviations of :class:`~rehyb_torch.gp.SEARDKernel` and :class:`~rehyb_torch.gp.ExactGP`.
* :class:`Interval` - ``value = lo + (hi - lo) sigmoid(raw)``: the length scales of the GP-SSM and
  of V_NP (paper 2 Sec. IV-A), which are kept inside ``lengthscale_bounds``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["Interval", "Positive", "register_constraint"]


class Positive:
    """``value = exp(raw) > 0``; ``inverse_transform(value) = log(value)``."""

    def transform(self, raw: Tensor) -> Tensor:
        return raw.exp()

    def inverse_transform(self, value: Tensor | float) -> Tensor | float:
        if isinstance(value, Tensor):
            return value.log()
        return math.log(value)

    def __repr__(self) -> str:
        return "Positive()"


class Interval:
    """``value = lo + (hi - lo) sigmoid(raw)`` in the open interval ``(lo, hi)``.

    Args:
        lo, hi: finite bounds with ``lo < hi``; ``ValueError`` naming ``bounds`` otherwise.

    ``inverse_transform(value) = log(u / (1 - u))`` with ``u = (value - lo) / (hi - lo)``; tensor
    values are clamped to ``u in [1e-12, 1 - 1e-12]`` (a value on a bound maps to a finite raw).
    """

    def __init__(self, lo: float, hi: float) -> None:
        lo, hi = float(lo), float(hi)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"bounds must be finite with lo < hi, got ({lo}, {hi})")
        self.lo, self.hi = lo, hi

    def transform(self, raw: Tensor) -> Tensor:
        return self.lo + (self.hi - self.lo) * torch.sigmoid(raw)

    def inverse_transform(self, value: Tensor | float) -> Tensor | float:
        if isinstance(value, Tensor):
            u = ((value - self.lo) / (self.hi - self.lo)).clamp(1e-12, 1 - 1e-12)
            return torch.log(u / (1 - u))
        u = (float(value) - self.lo) / (self.hi - self.lo)
        if not (0.0 < u < 1.0):
            raise ValueError(f"value must lie inside the bounds ({self.lo}, {self.hi}), got {value}")
        return math.log(u / (1 - u))

    def __repr__(self) -> str:
        return f"Interval({self.lo}, {self.hi})"


def register_constraint(module: nn.Module, param_name: str, constraint: Positive | Interval) -> None:
    """Attach ``constraint`` to the raw parameter ``param_name`` of ``module`` as
    ``module.<param_name>_constraint`` (GPyTorch's naming); the parameter must exist."""
    if param_name not in module._parameters:
        raise ValueError(f"param_name: {type(module).__name__} has no parameter {param_name!r}")
    if not isinstance(constraint, (Positive, Interval)):
        raise ValueError(f"constraint must be a Positive or Interval, got {type(constraint).__name__}")  # noqa: TRY004
    object.__setattr__(module, f"{param_name}_constraint", constraint)
