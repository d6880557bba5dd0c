"""``rehyb_torch.gp.optim.minimise``, the one optimiser loop of the autograd fits (L-GP, GP-SSM,
Lyapunov candidates, DeLaN): against closed forms and against the plain torch.optim loops it
replaced (bit for bit)."""

from __future__ import annotations

import math

import pytest
import torch

from rehyb_torch.gp.optim import minimise

F64 = torch.float64


def _quadratic() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    A = torch.randn(4, 4, generator=g, dtype=F64)
    A = A @ A.T + 4 * torch.eye(4, dtype=F64)
    b = torch.randn(4, generator=g, dtype=F64)
    return A, b, torch.linalg.solve(A, b)  # minimiser of x^T A x / 2 - b^T x


def test_lbfgs_reaches_the_closed_form_minimum_and_records_its_evaluations() -> None:
    A, b, x_star = _quadratic()
    x = torch.zeros(4, dtype=F64, requires_grad=True)
    hist = minimise([x], lambda: 0.5 * x @ A @ x - b @ x, "lbfgs", 50)
    assert torch.allclose(x.detach(), x_star, atol=1e-6)
    assert len(hist) >= 2 and hist[-1] == pytest.approx(float(-0.5 * b @ x_star), abs=1e-10)


def test_adam_equals_the_plain_torch_loop_bit_for_bit_and_stops_at_a_satisfied_hinge() -> None:
    A, b, _ = _quadratic()
    x = torch.zeros(4, dtype=F64, requires_grad=True)
    hist = minimise([x], lambda: 0.5 * x @ A @ x - b @ x, "adam", 25, 0.1, weight_decay=1e-3)
    ref = torch.zeros(4, dtype=F64, requires_grad=True)
    opt = torch.optim.Adam([ref], lr=0.1, weight_decay=1e-3)
    ref_hist = []
    for _ in range(25):
        opt.zero_grad()
        loss = 0.5 * ref @ A @ ref - b @ ref
        loss.backward()
        opt.step()
        ref_hist.append(float(loss))
    assert torch.equal(x.detach(), ref.detach()) and hist == ref_hist
    # a hinge that is already 0: no step at all
    y = torch.tensor([2.0], dtype=F64, requires_grad=True)
    assert minimise([y], lambda: torch.relu(1.0 - y).sum(), "adam", 10, stop_at=0.0) == []
    assert float(y) == 2.0


def test_failures_count_as_an_infinite_loss_and_a_nonfinite_end_restores_the_start() -> None:
    x = torch.tensor([0.5], dtype=F64, requires_grad=True)

    def loss() -> torch.Tensor:
        if float(x) > 1.0:  # a trial point where, say, a Cholesky fails
            raise torch.linalg.LinAlgError("not positive definite")
        return (x - 3.0).pow(2).sum()

    hist = minimise([x], loss, "lbfgs", 20, failures=(torch.linalg.LinAlgError,), restore_nonfinite=True)
    assert math.inf in hist  # the failed trial counted as an infinite loss, no exception
    assert math.isfinite(float(x)) and (float(x) == 0.5 or float(x) <= 1.0)  # never left at a failed or NaN point
    with pytest.raises(torch.linalg.LinAlgError):
        minimise([x], loss, "lbfgs", 20)  # not listed: the error propagates
    z = torch.tensor([1.0], dtype=F64, requires_grad=True)
    minimise([z], lambda: torch.sqrt(z).sum(), "adam", 3, lr=10.0, restore_nonfinite=True)
    assert float(z) == 1.0  # the second step took sqrt(negative): NaN gradient, NaN parameter; back to the start
    assert minimise([z], lambda: z.sum(), "lbfgs", 0) == [] and float(z) == 1.0


@pytest.mark.parametrize("kw, match", [({"method": "sgd"}, "method"), ({"steps": -1}, "steps"), ({"steps": 2.0}, "steps"),
                                       ({"lr": 0.0}, "lr"), ({"lr": math.nan}, "lr")])
def test_bad_arguments_name_themselves(kw: dict[str, object], match: str) -> None:
    x = torch.zeros(1, dtype=F64, requires_grad=True)
    args = {"method": "adam", "steps": 2, "lr": None, **kw}
    with pytest.raises(ValueError, match=match):
        minimise([x], lambda: x.sum(), **args)  # type: ignore[arg-type]
