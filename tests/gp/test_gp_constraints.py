"""Bounded hyperparameters (``rehyb_torch.gp.constraints``) against closed forms, and the models
that read their hyperparameters through them."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from rehyb_torch.gp import ExactGP, SEARDKernel
from rehyb_torch.gp.constraints import Interval, Positive, register_constraint


def test_positive_and_interval_are_inverse_pairs() -> None:
    raw = torch.linspace(-8, 8, 33, dtype=torch.float64)
    pos = Positive()
    torch.testing.assert_close(pos.transform(raw), torch.exp(raw))
    torch.testing.assert_close(pos.inverse_transform(pos.transform(raw)), raw)
    assert pos.inverse_transform(2.0) == math.log(2.0)
    iv = Interval(0.25, 1.25)
    v = iv.transform(raw)
    torch.testing.assert_close(v, 0.25 + 1.0 / (1.0 + torch.exp(-raw)))  # closed-form sigmoid
    assert bool(((v > 0.25) & (v < 1.25)).all())
    torch.testing.assert_close(iv.inverse_transform(v), raw, rtol=1e-9, atol=1e-9)
    assert iv.inverse_transform(0.75) == pytest.approx(0.0, abs=1e-15)  # the midpoint is raw 0
    assert math.isfinite(float(iv.inverse_transform(torch.tensor(1.25, dtype=torch.float64))))  # clamped


def test_bad_constraints_raise_value_error_naming_the_argument() -> None:
    with pytest.raises(ValueError, match="bounds"):
        Interval(1.0, 1.0)
    with pytest.raises(ValueError, match="bounds"):
        Interval(0.0, math.inf)
    with pytest.raises(ValueError, match="inside the bounds"):
        Interval(0.0, 1.0).inverse_transform(1.5)
    m = nn.Module()
    m.raw_x = nn.Parameter(torch.zeros(2))
    with pytest.raises(ValueError, match="param_name"):
        register_constraint(m, "raw_y", Positive())
    with pytest.raises(ValueError, match="constraint"):
        register_constraint(m, "raw_x", object())  # type: ignore[arg-type]
    register_constraint(m, "raw_x", Interval(-1.0, 1.0))
    assert isinstance(m.raw_x_constraint, Interval) and list(m.state_dict()) == ["raw_x"]  # adds no state


def test_models_read_their_hyperparameters_through_the_constraints() -> None:
    from rehyb_torch.stable.gpssm import GPSSM
    from rehyb_torch.stable.lyapunov import NonparametricLyapunov

    k = SEARDKernel(2, lengthscale=[0.5, 2.0], signal_std=1.5)
    assert isinstance(k.raw_log_lengthscale_constraint, Positive)
    torch.testing.assert_close(k.lengthscale, torch.tensor([0.5, 2.0], dtype=torch.float64))
    gp = ExactGP(2, noise_std=0.3)
    torch.testing.assert_close(gp.noise_std, torch.full((1,), 0.3, dtype=torch.float64))
    for model, lo, hi in ((GPSSM(2, lengthscale=0.6, lengthscale_bounds=(0.25, 1.25)), 0.25, 1.25),
                          (NonparametricLyapunov(2, lengthscale=3.0, lengthscale_bounds=(0.5, 10.0)), 0.5, 10.0)):
        c = model.raw_lengthscale_constraint
        assert (c.lo, c.hi) == (lo, hi)
        with torch.no_grad():
            model.raw_lengthscale.fill_(50.0)  # an optimiser running away stays inside the bounds
        assert bool((model.lengthscale <= hi).all()) and bool((model.lengthscale > lo).all())
