"""Paper 2 Sec. IV evaluation on one LASA shape: fit the GP-SSM and the three Lyapunov functions,
simulate the stabilised models from every demonstration's start, measure Delta_rep, t_train and
t_test (100 x 100 grid)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from torch import Tensor

from rehyb_torch.stable.control import StabilisedModel
from rehyb_torch.stable.data import load_lasa_shape, pairs_from_trajectories, thin_trajectories
from rehyb_torch.stable.gpssm import GPSSM
from rehyb_torch.stable.lyapunov import LyapunovFunction, NonparametricLyapunov, SOSLyapunov, WSAQFLyapunov
from rehyb_torch.stable.metrics import area_between_curves, truncate_at_ball

__all__ = ["METHODS", "MethodResult", "ShapeResult", "make_lyapunov", "evaluate_shape", "grid_box"]

METHODS = ("wsaqf", "sos", "np")


def make_lyapunov(
    method: str, regulariser: float = 1e-14, lengthscale_bounds: tuple[float, float] = (0.25, 1.25)
) -> LyapunovFunction:
    """A fresh Lyapunov function: ``"wsaqf"`` (L = 3), ``"sos"`` (degree 2) or ``"np"``."""
    if method == "wsaqf":
        return WSAQFLyapunov(2, num_terms=3)
    if method == "sos":
        return SOSLyapunov(2)
    if method == "np":
        return NonparametricLyapunov(2, regulariser=regulariser, lengthscale_bounds=lengthscale_bounds)
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")


@dataclass
class MethodResult:
    """Per-method results on one shape.

    ``areas``: Delta_rep per demonstration, the demonstration truncated at its first state inside
    the target ball (where the simulation stops too); ``areas_full``: against the whole
    demonstration down to the origin (adds a method-independent tail area).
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

    @property
    def delta_rep(self) -> float:
        """Mean area over the demonstrations of the shape."""
        return float(sum(self.areas) / len(self.areas))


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


def grid_box(demos: Tensor, margin: float = 0.1) -> tuple[Tensor, Tensor]:
    """Bounding box ``(lower [2], upper [2])`` of the demonstrations, widened by ``margin``."""
    flat = demos.reshape(-1, demos.shape[-1])
    lo, hi = flat.min(0).values, flat.max(0).values
    pad = margin * (hi - lo)
    return lo - pad, hi + pad


def evaluate_shape(
    name: str,
    methods: tuple[str, ...] = METHODS,
    downsample: int = 10,
    min_separation: float = 0.5,
    target_radius: float = 10.0,
    max_steps: int = 1000,
    grid: int = 100,
    single_samples: int = 20,
    rho: float = 0.01,
    regulariser: float = 1e-14,
    seed: int = 0,
    lengthscale_factors: tuple[float, float] = (0.5, 2.5),
    time_grid: bool = True,
) -> ShapeResult:
    """Run the paper 2 Sec. IV protocol on LASA shape ``name``.

    t_test is the wall time of the batched control solve over the ``grid x grid`` box divided by the
    number of grid points with a non-trivial control; ``t_test_single_ms`` is the mean latency of
    solving ``single_samples`` of those points one at a time. The GP length-scales are bounded to
    ``lengthscale_factors * min_separation`` (keeps the noise-free kernel matrices well conditioned,
    see docs/stable.md); ``time_grid=False`` skips the grid timing (``t_test`` is then NaN).
    """
    bounds = (lengthscale_factors[0] * min_separation, lengthscale_factors[1] * min_separation)
    shape = load_lasa_shape(name, downsample)
    demos = shape.demos
    thinned = thin_trajectories(demos, min_separation)
    x_k, x_k1 = pairs_from_trajectories(thinned)
    t0 = time.perf_counter()
    nominal = GPSSM(2, regulariser=regulariser, lengthscale_bounds=bounds).fit(x_k, x_k1)
    t_gp = time.perf_counter() - t0
    with torch.no_grad():
        rep_err = float((nominal(x_k) - x_k1).abs().max())
    res = ShapeResult(name, demos, thinned, nominal, rep_err, t_gp)
    lo, hi = grid_box(demos)
    gx = torch.linspace(float(lo[0]), float(hi[0]), grid, dtype=torch.float64)
    gy = torch.linspace(float(lo[1]), float(hi[1]), grid, dtype=torch.float64)
    G = torch.stack(torch.meshgrid(gx, gy, indexing="xy"), -1).reshape(-1, 2)
    gen = torch.Generator().manual_seed(seed)
    for method in methods:
        V = make_lyapunov(method, regulariser, bounds)
        if method == "np":
            V.fit(x_k, x_k1)
        else:
            V.fit(x_k, x_k1, generator=gen)
        with torch.no_grad():
            violations = int((V(x_k1) >= V(x_k)).sum())
        model = StabilisedModel(nominal, V, x_k, rho=rho)
        trajs, conv = model.simulate(demos[:, 0], target_radius, max_steps)
        areas = [area_between_curves(truncate_at_ball(demos[i], target_radius), trajs[i]) for i in range(demos.shape[0])]
        areas_full = [area_between_curves(demos[i], trajs[i]) for i in range(demos.shape[0])]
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
        res.methods[method] = MethodResult(
            areas=areas,
            areas_full=areas_full,
            converged=[bool(c) for c in conv],
            t_train_s=V.train_seconds,
            t_test_ms=t_test,
            t_test_single_ms=t_single,
            nontrivial_grid=n_nt,
            infeasible_grid=n_inf,
            violations=violations,
            trajectories=trajs,
            model=model,
        )
    return res
