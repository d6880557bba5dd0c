"""Hyperparameter fitting by maximising the log marginal likelihood (paper 1 eqs. (3), (7), (8)).

* :func:`fit_hyperparameters` runs L-BFGS, Adam or RPROP on ``-sum_p log p(y_p | X, theta) / N``
  using the analytic gradient eq. (7) (one Cholesky + one ``cholesky_inverse`` per evaluation).
  A step that makes the Gram matrix non positive definite or the objective non-finite is rejected:
  the best parameters seen are always restored at the end, so a fit never loses what was learned.
* :func:`rprop_step` / :class:`RPROPState` implement the sign-based RPROP update used for the
  online hyperparameter adaptation of paper 1 eq. (8) (one step per added sample, per local model):
  ``eta+ = 1.2``, ``eta- = 0.5``, initial step 0.1, step bounds ``[1e-6, 50]``. It is the "Rprop-"
  variant (no weight backtracking; after a sign change the gradient is treated as 0), the same rule
  as :class:`torch.optim.Rprop`, but functional, batched over any leading dimensions (e.g. over many
  local models at once) and ascending the likelihood. The LoG-GP's per-leaf step
  (``LoGGP._hyper_step``) is the in-place numpy form of :func:`rprop_step` with the same constants
  (:data:`RPROP_ETA_PLUS`, :data:`RPROP_ETA_MINUS`); the tests check that both give the same step.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor, nn

from ._state import TransactionalLoad
from .exact import ExactGP

__all__ = ["fit_hyperparameters", "FitResult", "minimise", "rprop_step", "RPROPState", "RPROP_ETA_PLUS", "RPROP_ETA_MINUS"]

#: RPROP step growth / shrink factors (the LoG-GP Simulink block's values, eq. (8)).
RPROP_ETA_PLUS, RPROP_ETA_MINUS = 1.2, 0.5


def rprop_step(theta: Tensor, grad: Tensor, prev_grad: Tensor, step_size: Tensor, *, eta_plus: float = RPROP_ETA_PLUS,
               eta_minus: float = RPROP_ETA_MINUS, step_min: float = 1e-6, step_max: float = 50.0,
               maximize: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """One RPROP update, elementwise and batched (paper 1 eq. (8) with ``psi`` = RPROP).

    For each element: if ``grad * prev_grad > 0`` the step grows by ``eta_plus``; if ``< 0`` it
    shrinks by ``eta_minus`` and the gradient is set to 0 (no move this step); the step is clipped to
    ``[step_min, step_max]`` and ``theta`` moves by ``sign(grad) * step`` (uphill when ``maximize``).

    Args:
        theta, grad, prev_grad, step_size: tensors of one common shape ``[...]``.

    Returns:
        ``(theta_new, prev_grad_new, step_size_new)``, all ``[...]`` (new tensors; inputs untouched).
    """
    if not (eta_plus > 1.0 and 0.0 < eta_minus < 1.0):
        raise ValueError(f"need eta_plus > 1 and 0 < eta_minus < 1, got eta_plus={eta_plus}, eta_minus={eta_minus}")
    if not (0.0 < step_min <= step_max):
        raise ValueError(f"need 0 < step_min <= step_max, got step_min={step_min}, step_max={step_max}")
    if not torch.isfinite(grad).all():
        raise ValueError("grad contains NaN or inf; RPROP step rejected (theta unchanged)")
    g = grad if maximize else -grad
    prod = g * prev_grad
    factor = torch.where(prod > 0, torch.full_like(step_size, eta_plus), torch.ones_like(step_size))
    factor = torch.where(prod < 0, torch.full_like(step_size, eta_minus), factor)
    new_step = (step_size * factor).clamp(step_min, step_max)
    g = torch.where(prod < 0, torch.zeros_like(g), g)
    theta_new = theta + torch.sign(g) * new_step
    return theta_new, g, new_step


class RPROPState(TransactionalLoad, nn.Module):
    """State of an online RPROP ascent for a parameter tensor of shape ``[...]`` (state_dict-able).

    Buffers ``prev_grad [...]`` and ``step_size [...]``. ``step(theta, grad)`` returns the updated
    ``theta`` and advances the state. Defaults follow the LoG-GP Simulink block: ``eta+ = 1.2``,
    ``eta- = 0.5``, initial step 0.1, step bounds ``[1e-6, 50]``.
    """

    prev_grad: Tensor
    step_size: Tensor

    def __init__(self, shape: torch.Size | tuple[int, ...], step_init: float = 0.1, eta_plus: float = RPROP_ETA_PLUS,
                 eta_minus: float = RPROP_ETA_MINUS, step_min: float = 1e-6, step_max: float = 50.0,
                 dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> None:
        super().__init__()
        if not (step_min <= step_init <= step_max):
            raise ValueError(f"step_init must lie in [step_min, step_max] = [{step_min}, {step_max}], got {step_init}")
        self.eta_plus, self.eta_minus = float(eta_plus), float(eta_minus)
        self.step_min, self.step_max = float(step_min), float(step_max)
        self.step_init = float(step_init)
        self.register_buffer("prev_grad", torch.zeros(shape, dtype=dtype, device=device))
        self.register_buffer("step_size", torch.full(shape, float(step_init), dtype=dtype, device=device))

    def _validate_loaded(self) -> None:
        if self.prev_grad.shape != self.step_size.shape:
            raise ValueError(f"RPROPState: prev_grad {tuple(self.prev_grad.shape)} and step_size "
                             f"{tuple(self.step_size.shape)} must have the same shape")
        if not bool((self.step_size > 0).all()):
            raise ValueError("RPROPState: loaded step_size must be > 0")

    def reset(self, mask: Tensor | None = None) -> None:
        """Reset the state (all elements, or where ``mask [...]`` is True)."""
        if mask is None:
            self.prev_grad.zero_()
            self.step_size.fill_(self.step_init)
        else:
            self.prev_grad[mask] = 0.0
            self.step_size[mask] = self.step_init

    def step(self, theta: Tensor, grad: Tensor, maximize: bool = True) -> Tensor:
        """Return ``theta`` after one RPROP step along ``grad`` (ascent by default); updates state."""
        if grad.shape != self.prev_grad.shape or theta.shape != self.prev_grad.shape:
            raise ValueError(
                f"theta and grad must have shape {tuple(self.prev_grad.shape)}, got {tuple(theta.shape)} and {tuple(grad.shape)}"
            )
        new, g, s = rprop_step(
            theta, grad, self.prev_grad, self.step_size, eta_plus=self.eta_plus, eta_minus=self.eta_minus,
            step_min=self.step_min, step_max=self.step_max, maximize=maximize,
        )
        self.prev_grad.copy_(g)
        self.step_size.copy_(s)
        return new


class _Adam:
    """Adam (Kingma & Ba 2015) with bias correction, the same update as ``torch.optim.Adam``
    defaults (``betas = (0.9, 0.999)``, ``eps = 1e-8``), kept local so that a fit does not pay
    ``torch.optim``'s one-off import cost (about 2 s on the first ``step``)."""

    def __init__(self, params: list[nn.Parameter], lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params = params
        self.param_groups = [{"lr": float(lr)}]
        self.b1, self.b2, self.eps = betas[0], betas[1], eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = 0

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        lr = self.param_groups[0]["lr"]
        c1 = 1.0 - self.b1**self.t
        c2 = 1.0 - self.b2**self.t
        for p, m, v in zip(self.params, self.m, self.v):
            if p.grad is None:
                continue
            g = p.grad
            m.mul_(self.b1).add_(g, alpha=1.0 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1.0 - self.b2)
            denom = (v / c2).sqrt_().add_(self.eps)
            p.addcdiv_(m, denom, value=-lr / c1)


@dataclass
class FitResult:
    """Outcome of :func:`fit_hyperparameters`.

    ``history``: objective ``sum_p log p(y_p)`` after each accepted evaluation;
    ``best_lml``: the value of the restored (best) parameters; ``rejected``: number of rejected
    evaluations (non-PD Gram matrix or non-finite objective).
    """

    best_lml: float
    initial_lml: float
    steps: int
    evaluations: int
    rejected: int
    seconds: float
    history: list[float] = field(default_factory=list)


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def minimise(params: Sequence[Tensor], loss_fn: Callable[[], Tensor], method: Literal["lbfgs", "adam"] = "lbfgs",
             steps: int = 100, lr: float | None = None, *, weight_decay: float = 0.0, stop_at: float | None = None,
             failures: tuple[type[BaseException], ...] = (), restore_nonfinite: bool = False) -> list[float]:
    """Minimise the scalar ``loss_fn()`` (differentiable by autograd) over ``params``, in place.

    The one optimiser loop of the library's autograd fits: the Lagrangian GP's marginal
    likelihood, the GP-SSM's eq. (10), the Lyapunov candidates' eqs. (18) and (23) and the DeLaN
    baseline's torque error (the exact GP's :func:`fit_hyperparameters` runs on the analytic
    gradient eq. (7) instead).

    Args:
        params: the tensors to optimise (``requires_grad``).
        loss_fn: recomputes the loss from the current ``params``.
        method: ``"lbfgs"``: one :class:`torch.optim.LBFGS` step of ``steps`` iterations with a
            strong-Wolfe line search (``lr`` default 1); ``"adam"``: ``steps`` :class:`torch.optim.Adam`
            steps (``lr`` default 0.05, ``weight_decay``).
        stop_at: Adam stops before a step once the loss equals this value (e.g. 0 for a hinge loss
            that is already satisfied).
        failures: exceptions of ``loss_fn`` taken as an infinite loss without a gradient instead
            of ending the fit, e.g. a Cholesky failure at a trial point (with
            ``restore_nonfinite``, a run that then ends non-finite returns to its start).
        restore_nonfinite: if a parameter ends non-finite, every parameter goes back to its start.

    Returns:
        the losses evaluated (Adam: one per step; L-BFGS: one per closure call).
    """
    if method not in ("lbfgs", "adam"):
        raise ValueError(f"method must be 'lbfgs' or 'adam', got {method!r}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps must be a non-negative int, got {steps!r}")
    if lr is not None and not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be finite and > 0, got {lr!r}")
    params = list(params)
    start = [p.detach().clone() for p in params] if restore_nonfinite else []
    history: list[float] = []
    if steps == 0:
        return history
    if method == "lbfgs":
        opt: torch.optim.Optimizer = torch.optim.LBFGS(params, lr=1.0 if lr is None else lr, max_iter=steps,
                                                       line_search_fn="strong_wolfe")

        def closure() -> Tensor:
            opt.zero_grad()
            try:
                loss = loss_fn()
            except failures:
                history.append(math.inf)
                return torch.tensor(math.inf, dtype=params[0].dtype)
            loss.backward()
            history.append(float(loss.detach()))
            return loss

        opt.step(closure)  # type: ignore[arg-type]
    else:
        opt = torch.optim.Adam(params, lr=0.05 if lr is None else lr, weight_decay=weight_decay)
        for _ in range(steps):
            opt.zero_grad()
            loss = loss_fn()
            if stop_at is not None and loss.item() == stop_at:
                break
            loss.backward()
            opt.step()
            history.append(float(loss.detach()))
    if restore_nonfinite and not all(bool(torch.isfinite(p).all()) for p in params):
        with torch.no_grad():
            for p, s0 in zip(params, start):
                p.copy_(s0)
    return history


def _flat_params(gp: ExactGP) -> list[tuple[str, nn.Parameter]]:
    return [(n, p) for n, p in gp.named_parameters() if p.requires_grad]


def fit_hyperparameters(gp: ExactGP, method: Literal["lbfgs", "adam", "rprop"] = "lbfgs", steps: int = 100,
                        lr: float | None = None, min_noise_std: float = 1e-6, max_abs_log: float = 25.0,
                        tol: float = 1e-9, progress: bool = False) -> FitResult:
    """Maximise the log marginal likelihood eq. (3) of ``gp`` over its hyperparameters.

    Args:
        gp: an :class:`ExactGP` with data (``set_data``). Its kernel, noise and mean parameters with
            ``requires_grad`` are optimised in place (in the model dtype, float64 by default).
        method: ``"lbfgs"`` (strong-Wolfe line search, ``steps`` iterations), ``"adam"`` (``steps``
            steps, default ``lr = 0.05``) or ``"rprop"`` (``steps`` full-batch RPROP steps, initial
            step ``lr``, default 0.1).
        steps: number of optimiser iterations.
        lr: learning rate / initial step (method specific default when ``None``).
        min_noise_std: lower clamp on ``sigma_on`` after each step (keeps the problem well posed).
        max_abs_log: clamp of every ``raw_log_*`` parameter of kernel and noise to
            ``[-max_abs_log, max_abs_log]`` (stops irrelevant length scales running to overflow).
        tol: L-BFGS gradient/objective tolerance.
        progress: show a tqdm bar.

    The objective is ``-sum_p log p(y_p) / N`` with the analytic gradient eq. (7). The best
    parameters seen (by likelihood) are restored at the end, and the cached factorisation refreshed.

    Returns:
        :class:`FitResult`.
    """
    if method not in ("lbfgs", "adam", "rprop"):
        raise ValueError(f"method must be 'lbfgs', 'adam' or 'rprop', got {method!r}")
    if not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps must be a non-negative int, got {steps!r}")
    if gp.num_data == 0:
        raise ValueError("fit_hyperparameters needs data: call gp.set_data(X [N, d], Y [N, p]) first")
    if lr is not None and not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be finite and > 0, got {lr}")
    named = _flat_params(gp)
    params = [p for _, p in named]
    n = gp.num_data
    log_min_noise = math.log(min_noise_std)
    t0 = time.perf_counter()
    state = {"best": -math.inf, "best_params": [p.detach().clone() for p in params], "evals": 0, "rejected": 0}
    history: list[float] = []

    def evaluate() -> float:
        """Set ``.grad`` to the gradient of the loss; return the loss (inf when rejected)."""
        state["evals"] += 1
        try:
            lml, grads = gp.lml_and_grad()
            total = float(lml.sum())
            if not math.isfinite(total) or not all(torch.isfinite(grads[nm]).all() for nm, _ in named):
                raise ValueError("non-finite objective or gradient")
        except ValueError as e:
            state["last_error"] = str(e)
            state["rejected"] += 1
            for p in params:
                p.grad = torch.zeros_like(p)
            return math.inf
        for nm, p in named:
            p.grad = (-grads[nm] / n).to(p.dtype)
        history.append(total)
        if total > state["best"]:
            state["best"] = total
            state["best_params"] = [p.detach().clone() for p in params]
        return -total / n

    initial = evaluate()
    if not math.isfinite(initial):
        raise ValueError("the initial hyperparameters give a non positive-definite Gram matrix or non-finite LML: "
                         f"{state.get('last_error', '')}")
    initial_lml = -initial * n

    log_params = [p for nm, p in named if nm.split(".")[-1].startswith("raw_log_") and not nm.startswith("mean.")]

    def clamp_noise() -> None:
        with torch.no_grad():
            for p in log_params:
                p.clamp_(-max_abs_log, max_abs_log)
            gp.raw_log_noise_std.clamp_(min=log_min_noise)

    def restore_best() -> None:
        with torch.no_grad():
            for p, b in zip(params, state["best_params"]):
                p.copy_(b)

    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, desc=f"fit ({method})", leave=False)
    else:
        bar = _NoBar()
    done = 0
    if method == "lbfgs" and steps > 0:
        opt = torch.optim.LBFGS(
            params, lr=1.0 if lr is None else lr, max_iter=steps, tolerance_grad=tol, tolerance_change=tol,
            history_size=20, line_search_fn="strong_wolfe",
        )

        def closure() -> Tensor:
            clamp_noise()
            loss = evaluate()
            bar.update(0)
            return torch.tensor(loss if math.isfinite(loss) else 1e300, dtype=torch.float64)

        opt.step(closure)
        done = int(opt.state[opt._params[0]].get("n_iter", steps))
        bar.update(done)
    elif steps > 0:  # adam / rprop: a rejected step goes back to the best point with a halved step
        if method == "adam":
            opt = _Adam(params, lr=0.05 if lr is None else lr)
            step = opt.step

            def halve() -> None:
                for g in opt.param_groups:
                    g["lr"] *= 0.5
        else:
            rstate = [RPROPState(p.shape, step_init=0.1 if lr is None else lr, dtype=p.dtype, device=p.device)
                      for p in params]

            def step() -> None:
                with torch.no_grad():
                    for p, s in zip(params, rstate):
                        p.copy_(s.step(p.detach(), -p.grad))  # p.grad holds the loss gradient

            def halve() -> None:
                for s in rstate:
                    s.step_size.mul_(0.5)
                    s.prev_grad.zero_()
        for _ in range(steps):
            step()
            clamp_noise()
            loss = evaluate()
            done += 1
            bar.update(1)
            if not math.isfinite(loss):
                restore_best()
                halve()
                evaluate()
    bar.close()
    restore_best()
    for p in params:
        p.grad = None
    gp.refresh()
    return FitResult(
        best_lml=float(state["best"]), initial_lml=float(initial_lml), steps=done, evaluations=int(state["evals"]),
        rejected=int(state["rejected"]), seconds=time.perf_counter() - t0, history=history,
    )
