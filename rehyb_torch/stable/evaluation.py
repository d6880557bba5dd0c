"""Paper 2 Sec. IV evaluation on one LASA shape: fit the GP-SSM and the three Lyapunov functions,
simulate the stabilised models from every demonstration's start and from a ring of perturbed
starts off the data, measure Delta_rep, the converged fraction, the time to reach the target ball,
t_train and t_test (100 x 100 grid).

Two protocols (:data:`PROTOCOLS`):

- ``"paper"`` (default): 20 points per demonstration (the paper's density: its release had 150-250
  samples downsampled by 10), the paper's zero prior mean, length-scales fitted by eqs. (10) / (18)
  from a data-derived start within wide bounds and only capped where the noise-free model would
  stop reproducing its training trajectories (Lemmas 1 and 2), no thinning, and Delta_rep against
  the full-resolution demonstrations.
- ``"dense"``: the earlier variant: 100 points per demonstration (factor 10 on today's 1000-sample
  release), thinning at 0.5, length-scales bounded to [0.25, 1.25], prior mean ``m(x) = x``, and
  Delta_rep against the downsampled demonstrations truncated at the target ball.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import torch
from torch import Tensor

from rehyb_torch.stable.control import StabilisedModel
from rehyb_torch.stable.data import (
    LasaShape,
    load_lasa_shape,
    pairs_from_trajectories,
    perturbed_starts,
    thin_trajectories,
)
from rehyb_torch.stable.gpssm import GPSSM
from rehyb_torch.stable.lyapunov import LyapunovFunction, NonparametricLyapunov, SOSLyapunov, WSAQFLyapunov
from rehyb_torch.stable.metrics import area_between_curves, steps_to_ball, truncate_at_ball
from rehyb_torch.threads import scoped

__all__ = ["METHODS", "Protocol", "PROTOCOLS", "get_protocol", "MethodResult", "ShapeResult", "make_lyapunov",
           "evaluate_shape", "grid_box"]

METHODS = ("wsaqf", "sos", "np")


@dataclass(frozen=True)
class Protocol:
    """Data and model settings of one evaluation protocol.

    Attributes:
        name: protocol name.
        downsample: keep every ``downsample``-th sample of the 1000-sample demonstrations.
        min_separation: thinning distance of the training states (data units, ``0``: none).
        prior_mean: GP-SSM prior mean, ``"zero"`` (paper) or ``"identity"``.
        lengthscale_bounds: ``(lo, hi)`` of the length-scales of the GP-SSM and V_NP (data units).
        lengthscale_init: start of the eqs. (10) / (18) fits: ``"mid"`` (middle of the bounds) or
            ``"step"`` (the median step length ``|x_{k+1} - x_k|`` of the training pairs).
        max_reproduction_error: Lemma 1 cap of the GP-SSM length-scales (``None``: no cap).
        max_rollout_error: with the cap, largest allowed distance of the nominal rollouts from their
            training chains (data units).
        max_bellman_residual: Lemma 2 cap of the V_NP length-scales (``None``: no cap).
        reference: what Delta_rep compares a reproduction with: ``"full"`` (the full-resolution
            demonstration, all 1000 samples down to the origin) or ``"truncated"`` (the downsampled
            demonstration up to its first state inside the target ball).
        regulariser: diagonal regulariser of K_i and kappa (paper: 1e-14).
    """

    name: str
    downsample: int
    min_separation: float
    prior_mean: str
    lengthscale_bounds: tuple[float, float]
    lengthscale_init: str = "mid"
    max_reproduction_error: float | None = None
    max_rollout_error: float | None = None
    max_bellman_residual: float | None = None
    reference: str = "full"
    regulariser: float = 1e-14


PROTOCOLS: dict[str, Protocol] = {
    "paper": Protocol(name="paper", downsample=50, min_separation=0.0, prior_mean="zero",
                      lengthscale_bounds=(0.01, 1000.0), lengthscale_init="step", max_reproduction_error=1e-6,
                      max_rollout_error=1e-3, max_bellman_residual=1e-6, reference="full"),
    "dense": Protocol(name="dense", downsample=10, min_separation=0.5, prior_mean="identity",
                      lengthscale_bounds=(0.25, 1.25), lengthscale_init="mid", reference="truncated"),
}


def get_protocol(protocol: str | Protocol) -> Protocol:
    """``PROTOCOLS[protocol]`` for a name, the object itself for a :class:`Protocol`."""
    if isinstance(protocol, Protocol):
        return protocol
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {sorted(PROTOCOLS)} or a Protocol, got {protocol!r}")
    return PROTOCOLS[protocol]


def make_lyapunov(method: str, regulariser: float = 1e-14, lengthscale_bounds: tuple[float, float] = (0.25, 1.25),
                  lengthscale: float | None = None, max_bellman_residual: float | None = None) -> LyapunovFunction:
    """A fresh Lyapunov function: ``"wsaqf"`` (L = 3), ``"sos"`` (degree 2) or ``"np"``."""
    if method == "wsaqf":
        return WSAQFLyapunov(2, num_terms=3)
    if method == "sos":
        return SOSLyapunov(2)
    if method == "np":
        return NonparametricLyapunov(2, regulariser=regulariser, lengthscale_bounds=lengthscale_bounds,
                                     lengthscale=lengthscale, max_bellman_residual=max_bellman_residual)
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")


@dataclass
class MethodResult:
    """Per-method results on one shape.

    ``areas``: Delta_rep per demonstration against the protocol's reference (``Protocol.reference``);
    ``areas_full``: against the downsampled demonstration down to the origin;
    ``areas_fullres``: against the full-resolution demonstration down to the origin (the same
    reference in both protocols). ``perturbed_steps``: steps to reach the target ball from each
    perturbed start (``None``: not within ``max_steps``); ``perturbed_converged``: reached it.
    """

    areas: list[float]
    areas_full: list[float]
    converged: list[bool]
    t_train_s: float
    t_test_ms: float
    t_test_single_ms: float
    nontrivial_grid: int
    infeasible_grid: int
    violations: int
    trajectories: list[Tensor]
    model: StabilisedModel
    areas_fullres: list[float] = field(default_factory=list)
    steps: list[int | None] = field(default_factory=list)
    perturbed_steps: list[int | None] = field(default_factory=list)
    perturbed_trajectories: list[Tensor] = field(default_factory=list)

    @property
    def delta_rep(self) -> float:
        """Mean area over the demonstrations of the shape."""
        return float(sum(self.areas) / len(self.areas))

    @property
    def converged_fraction(self) -> float:
        """Fraction of the reproductions from the demonstrations' starts that reach the ball."""
        return float(sum(self.converged)) / len(self.converged) if self.converged else float("nan")

    @property
    def perturbed_converged_fraction(self) -> float:
        """Fraction of the perturbed starts whose rollout reaches the target ball."""
        n = len(self.perturbed_steps)
        return float(sum(s is not None for s in self.perturbed_steps)) / n if n else float("nan")

    @property
    def perturbed_median_steps(self) -> float:
        """Median steps to the target ball over the converged perturbed starts (NaN if none)."""
        ok = sorted(s for s in self.perturbed_steps if s is not None)
        if not ok:
            return float("nan")
        m = len(ok) // 2
        return float(ok[m]) if len(ok) % 2 else 0.5 * (ok[m - 1] + ok[m])


@dataclass
class ShapeResult:
    """Results of :func:`evaluate_shape`."""

    name: str
    demos: Tensor
    thinned: list[Tensor]
    nominal: GPSSM
    max_reproduction_error: float
    t_gpssm_s: float
    methods: dict[str, MethodResult] = field(default_factory=dict)
    protocol: Protocol = PROTOCOLS["paper"]
    shape: LasaShape | None = None
    perturbed_starts: Tensor | None = None
    demo_steps: list[int | None] = field(default_factory=list)

    @property
    def step_seconds(self) -> float:
        """Recorded duration of one step of the downsampled demonstrations (s)."""
        return self.shape.step_seconds if self.shape is not None else float("nan")


def grid_box(demos: Tensor, margin: float = 0.1) -> tuple[Tensor, Tensor]:
    """Bounding box ``(lower [2], upper [2])`` of the demonstrations, widened by ``margin``."""
    flat = demos.reshape(-1, demos.shape[-1])
    lo, hi = flat.min(0).values, flat.max(0).values
    pad = margin * (hi - lo)
    return lo - pad, hi + pad


@scoped(0)  # one shape: fits of a few hundred points and many small rollout steps (measured 1.2x slower on 2 threads idle)
def evaluate_shape(name: str, methods: tuple[str, ...] = METHODS, protocol: str | Protocol = "paper",
                   target_radius: float = 10.0, max_steps: int = 1000, grid: int = 100, single_samples: int = 20,
                   rho: float = 0.01, seed: int = 0, time_grid: bool = True, perturbed: int = 2,
                   perturbed_fractions: tuple[float, ...] = (0.05, 0.2), **overrides) -> ShapeResult:
    """Run the paper 2 Sec. IV protocol on LASA shape ``name``.

    Args:
        protocol: ``"paper"`` (default), ``"dense"`` or a :class:`Protocol`; keyword ``overrides``
            replace its fields (e.g. ``min_separation=1.0``).
        perturbed: perturbed starts per ring (:func:`~rehyb_torch.stable.data.perturbed_starts`:
            rings of radius ``f ||s||``, ``f`` in ``perturbed_fractions``, around every
            demonstration start ``s``, points inside the target ball dropped); ``0`` skips them.

    t_test is the wall time of the batched control solve over the ``grid x grid`` box divided by the
    number of grid points with a non-trivial control; ``t_test_single_ms`` is the mean latency of
    solving ``single_samples`` of those points one at a time; ``time_grid=False`` skips the grid
    timing (``t_test`` is then NaN).
    """
    proto = dataclasses.replace(get_protocol(protocol), **overrides) if overrides else get_protocol(protocol)
    if proto.reference not in ("full", "truncated"):
        raise ValueError(f"protocol.reference must be 'full' or 'truncated', got {proto.reference!r}")
    if proto.lengthscale_init not in ("mid", "step"):
        raise ValueError(f"protocol.lengthscale_init must be 'mid' or 'step', got {proto.lengthscale_init!r}")
    bounds = proto.lengthscale_bounds
    shape = load_lasa_shape(name, proto.downsample)
    demos = shape.demos
    thinned = thin_trajectories(demos, proto.min_separation)
    x_k, x_k1 = pairs_from_trajectories(thinned)
    ls0 = None
    if proto.lengthscale_init == "step":
        ls0 = float((x_k1 - x_k).norm(dim=-1).median())
        ls0 = min(max(ls0, 1.01 * bounds[0]), 0.99 * bounds[1])
    t0 = time.perf_counter()
    nominal = GPSSM(2, regulariser=proto.regulariser, lengthscale_bounds=bounds, lengthscale=ls0,
                    prior_mean=proto.prior_mean, max_reproduction_error=proto.max_reproduction_error,
                    max_rollout_error=proto.max_rollout_error).fit(x_k, x_k1)
    t_gp = time.perf_counter() - t0
    with torch.no_grad():
        rep_err = float((nominal(x_k) - x_k1).abs().max())
    res = ShapeResult(name, demos, thinned, nominal, rep_err, t_gp, protocol=proto, shape=shape)
    res.demo_steps = [steps_to_ball(d, target_radius) for d in demos]
    starts_off = None
    if perturbed > 0:
        starts_off, _ = perturbed_starts(demos[:, 0], tuple(perturbed_fractions), perturbed, min_norm=target_radius)
        res.perturbed_starts = starts_off
    lo, hi = grid_box(demos)
    gx = torch.linspace(float(lo[0]), float(hi[0]), grid, dtype=torch.float64)
    gy = torch.linspace(float(lo[1]), float(hi[1]), grid, dtype=torch.float64)
    G = torch.stack(torch.meshgrid(gx, gy, indexing="xy"), -1).reshape(-1, 2)
    gen = torch.Generator().manual_seed(seed)
    D = demos.shape[0]
    for method in methods:
        V = make_lyapunov(method, proto.regulariser, bounds, ls0, proto.max_bellman_residual)
        if method == "np":
            V.fit(x_k, x_k1)
        else:
            V.fit(x_k, x_k1, generator=gen)
        with torch.no_grad():
            violations = int((V(x_k1) >= V(x_k)).sum())
        model = StabilisedModel(nominal, V, x_k, rho=rho)
        # two batches: the batched solver's stopping rule is shared within a batch, so the
        # demonstrations' rollouts must not depend on which perturbed starts run beside them
        trajs, _ = model.simulate(demos[:, 0], target_radius, max_steps)
        p_trajs = model.simulate(starts_off, target_radius, max_steps)[0] if starts_off is not None else []
        conv = [steps_to_ball(t, target_radius) is not None for t in trajs]
        if proto.reference == "full":
            areas = [area_between_curves(shape.full[i], trajs[i]) for i in range(D)]
        else:
            areas = [area_between_curves(truncate_at_ball(demos[i], target_radius), trajs[i]) for i in range(D)]
        areas_full = [area_between_curves(demos[i], trajs[i]) for i in range(D)]
        areas_fullres = areas if proto.reference == "full" else [area_between_curves(shape.full[i], trajs[i]) for i in range(D)]
        t_test, t_single, n_nt, n_inf = float("nan"), float("nan"), 0, 0
        idx = torch.zeros(0, dtype=torch.long)
        if time_grid:
            t1 = time.perf_counter()
            u, info = model.control(G)
            t_grid = time.perf_counter() - t1
            n_nt = int(info.nontrivial.sum())
            n_inf = int((~info.feasible).sum())
            t_test = 1e3 * t_grid / max(n_nt, 1)
            idx = info.nontrivial.nonzero().squeeze(-1)[:single_samples]
        if idx.numel():
            t2 = time.perf_counter()
            for i in idx.tolist():
                model.control(G[i : i + 1])
            t_single = 1e3 * (time.perf_counter() - t2) / idx.numel()
        res.methods[method] = MethodResult(areas=areas, areas_full=areas_full, converged=conv,
                                           t_train_s=V.train_seconds, t_test_ms=t_test, t_test_single_ms=t_single,
                                           nontrivial_grid=n_nt, infeasible_grid=n_inf, violations=violations,
                                           trajectories=trajs, model=model, areas_fullres=areas_fullres,
                                           steps=[steps_to_ball(t, target_radius) for t in trajs],
                                           perturbed_steps=[steps_to_ball(t, target_radius) for t in p_trajs],
                                           perturbed_trajectories=p_trajs)
    return res
