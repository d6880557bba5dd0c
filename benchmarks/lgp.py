#!/usr/bin/env python
"""Benchmark of the L-GP (paper 4): fit time, single / batched torque query, energy drift, PD check.

Measured side by side in one run (same process, same threads):

* ``L-GP analytic``: the default query path (precomputed posterior weights, eqs. (26)-(27), (40), (42)).
* ``L-GP torch.func``: the reference path (cross-covariances of eqs. (19)-(21) by jacfwd/jvp/vmap).
* ``indep-GP``: :class:`rehyb_torch.gp.ExactGP` per joint on (q, qd, qdd) (the paper's criticised baseline).
* ``GPyTorch indep-GP``: the same model in GPyTorch (batch of 2 independent exact GPs), as an
  external peer for the baseline's cost.
* ``nominal``: closed-form rigid-body model (lower bound of any model-based query).

Times are wall-clock medians of repeated calls (``time.perf_counter``) plus the process CPU time per
call (``time.process_time``), which is less sensitive to other jobs sharing the cores.
Physics figures, paper protocol beside the excited-data variant:

* ``paper_protocol``: the Sec. VI-A data (25 grid positions, qd = (-1, 1), qdd = 1, seed ``--seed``):
  min eig of M_hat on a 101^2 grid of [-pi/2, pi/2]^2, Theorem 1's probability that M_hat is PD on
  the whole (41^2) grid by Monte-Carlo over the posterior (``LagrangianGP.pd_probability``), and the
  energy drift of the free runs of Fig. 3; runs that stop early are listed in ``note``;
* ``paper_protocol_reference_links``: the same with the link geometry of the authors' reference
  (CoM at l/2, I = m l^2/3) instead of point masses;
* ``excited_data`` (not the paper's): the same 25 positions with varied qd, qdd; the top-level
  ``energy_drift_rel`` is this variant's (its runs stay inside Xi).

The last stdout line is one JSON object ``{"bench": "lgp", ...}``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0, help="data-noise seed")
    p.add_argument("--reps", type=int, default=200, help="calls per timing block (single query)")
    p.add_argument("--t-end", type=float, default=5.0, help="free-run length for the energy drift [s]")
    p.add_argument("--dt", type=float, default=2e-3, help="RK4 step of the free runs [s]")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--no-gpytorch", action="store_true", help="skip the GPyTorch peer")
    p.add_argument("--mc", type=int, default=300, help="posterior data draws for Theorem 1's PD probability")
    return p


if __name__ == "__main__":
    build_parser().parse_args()  # answers --help (and rejects bad arguments) before the heavy imports below

import torch

from rehyb_torch.control import run_episode
from rehyb_torch.lagrangian import (
    LagrangianGP,
    RK4Env,
    TwoLinkPrior,
    ZeroTorque,
    make_paper_dataset,
    paper_true_arm,
    state_trajectory,
)
from rehyb_torch.lagrangian.baselines import IndependentJointGP, NominalModel

DT = torch.float64


def timeit(fn, reps: int, repeat: int = 5) -> tuple[float, float]:
    """Median wall seconds per call over ``repeat`` blocks of ``reps`` calls, and CPU seconds per call."""
    fn()
    walls, cpus = [], []
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(reps):
            fn()
        walls.append((time.perf_counter() - t0) / reps)
        cpus.append((time.process_time() - c0) / reps)
    return statistics.median(walls), statistics.median(cpus)


def energy_drift(model: LagrangianGP, t_end: float, dt: float) -> tuple[float, bool, list[float]]:
    """Max relative drift of E_hat (eq. (44)) over unforced runs of eq. (43) from q(0) = a0 1,
    a0 in {0.1, 0.5, 1}; also whether all runs stayed where M_hat > 0 (domain Xi of Cor. 2).
    A run that cannot be completed counts as ``inf`` (see :func:`free_runs` for the details)."""
    runs = free_runs(model, t_end, dt)
    drifts = [r["drift_rel"] if r["completed"] else float("inf") for r in runs]
    return max(drifts), all(r["inside_xi"] for r in runs), drifts


def free_runs(model: LagrangianGP, t_end: float, dt: float) -> list[dict]:
    """Unforced RK4 runs of eq. (43) from q(0) = a0 1, qd(0) = 0, a0 in {0.1, 0.5, 1} (Fig. 3).

    A run stops early where eq. (43) is undefined (M_hat singular) or the state is no longer finite
    or leaves |x| <= 20; such a run is *reported*, not dropped: ``completed``, ``t_stop_s``, the
    reason, the drift ``max |E_hat(t) - E_hat(0)| / |E_hat(0)|`` over the part that was simulated,
    and ``inside_xi`` (M_hat > 0 along the simulated part, Corollary 2's domain).
    """
    out = []

    def accel(q: torch.Tensor, v: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if float(torch.cat([q, v]).abs().max()) > 20.0:
            raise ValueError("left |x| <= 20")
        return model.forward_dynamics(q[None], v[None], u[None])[0]

    for a0 in (0.1, 0.5, 1.0):
        x0 = torch.tensor([a0, a0, 0.0, 0.0], dtype=DT)
        res = run_episode(RK4Env(accel, x0, dt, t_end), ZeroTorque(2, DT), seed=None, keep_trace=True)
        reason = res.final_info["failure_reason"] or ""
        t, X = state_trajectory(res, dt)
        with torch.no_grad():
            E = model.energy(X[:, :2], X[:, 2:])
            lmin = torch.linalg.eigvalsh(model.inertia(X[:, :2]))[:, 0]
        completed = not reason and len(t) == round(t_end / dt) + 1
        out.append({"a0": a0, "completed": completed, "t_stop_s": float(t[-1]), "reason": reason or None,
                    "drift_rel": float((E - E[0]).abs().max() / E[0].abs()), "inside_xi": bool((lmin > 0).all()),
                    "min_eig_along_run": float(lmin.min())})
    return out


def paper_protocol(data: dict, links: str, t_end: float, dt: float, n_mc: int, seed: int) -> tuple[dict, dict]:
    """Sec. VI-A protocol figures of one model: min eig of M_hat on the 101^2 grid of [-pi/2, pi/2]^2,
    Theorem 1's Monte-Carlo probability that M_hat is PD on the grid (41^2 points), free runs."""
    lgp = LagrangianGP.paper_preset(TwoLinkPrior.paper_nominal(links=links))
    lgp.set_data(data["q"], data["qd"], data["qdd"], data["tau"])
    lgp.fit(steps=60)
    mine, argq = lgp.min_eig_on_grid([-math.pi / 2] * 2, [math.pi / 2] * 2, n=101)
    ax = torch.linspace(-math.pi / 2, math.pi / 2, 41, dtype=DT)
    grid = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    joint, pw = lgp.pd_probability(grid, n_mc, torch.Generator().manual_seed(10_000 + seed))
    with torch.no_grad():
        frac = float((torch.linalg.eigvalsh(lgp.inertia(grid))[:, 0] > 0).to(DT).mean())
    true_min = float(torch.linalg.eigvalsh(paper_true_arm(links).inertia(grid))[:, 0].min())
    runs = free_runs(lgp, t_end, dt)
    stopped = [r for r in runs if not r["completed"]]
    note = None
    if stopped:
        note = "; ".join(f"a0={r['a0']}: stopped at t={r['t_stop_s']:.2f} s of {t_end} s ({r['reason']}), "
                         f"min eig(M_hat) along the run {r['min_eig_along_run']:.3f}" for r in stopped)
        note = "free runs stopped early, energy_drift_rel is over the simulated part only: " + note
    rec = {
        "links": links,
        "min_eig_M_hat_on_grid": round(mine, 5),
        "argmin_q": [round(v, 4) for v in argq.tolist()],
        "min_eig_true_on_grid": round(true_min, 5),
        "pd_fraction_of_grid_posterior_mean": round(frac, 4),
        "pd_probability": round(joint, 4),
        "pd_probability_pointwise_min": round(float(pw.min()), 4),
        "pd_probability_pointwise_mean": round(float(pw.mean()), 4),
        "pd_probability_samples": n_mc,
        "energy_drift_rel": float(f"{max(r['drift_rel'] for r in runs):.3e}"),
        "energy_drift_rel_per_a0": [float(f"{r['drift_rel']:.3e}") for r in runs],
        "free_runs_completed": [r["completed"] for r in runs],
        "free_run_t_stop_s": [round(r["t_stop_s"], 3) for r in runs],
        "inside_xi": all(r["inside_xi"] for r in runs),
        "note": note,
    }
    return rec, {"model": lgp, "runs": runs}


def gpytorch_peer(X: torch.Tensor, Y: torch.Tensor, steps: int):
    import gpytorch

    class Batch(gpytorch.models.ExactGP):
        def __init__(self, x, y, lik):
            super().__init__(x, y, lik)
            self.mean_module = gpytorch.means.ZeroMean(batch_shape=torch.Size([2]))
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=6, batch_shape=torch.Size([2])), batch_shape=torch.Size([2])
            )

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    lik = gpytorch.likelihoods.GaussianLikelihood(batch_shape=torch.Size([2])).double()
    lik.noise = 0.01
    lik.raw_noise.requires_grad_(False)
    Xb = X.expand(2, *X.shape)
    model = Batch(Xb, Y.T.contiguous(), lik).double()
    t0 = time.perf_counter()
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
    for _ in range(steps):
        opt.zero_grad()
        loss = -mll(model(Xb), Y.T.contiguous()).sum()
        loss.backward()
        opt.step()
    model.eval()
    with gpytorch.settings.max_cholesky_size(10**9), torch.no_grad():
        model(X[:1].expand(2, 1, 6))  # builds the prediction cache
    fit_s = time.perf_counter() - t0

    def pred(x: torch.Tensor) -> torch.Tensor:
        with gpytorch.settings.fast_pred_var(False), gpytorch.settings.max_cholesky_size(10**9), torch.no_grad():
            return model(x.expand(2, *x.shape)).mean

    return fit_s, pred


def main() -> None:
    p = build_parser()
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    data = make_paper_dataset(torch.Generator().manual_seed(args.seed))
    d = (data["q"], data["qd"], data["qdd"], data["tau"])
    t0 = time.perf_counter()
    lgp = LagrangianGP.paper_preset(TwoLinkPrior.paper_nominal())
    lgp.set_data(*d)
    t_set = time.perf_counter() - t0
    info = lgp.fit(steps=60)
    fit_s = time.perf_counter() - t0
    # same fit again in the warm process (torch.func dispatch caches built): the steady-state cost
    t0 = time.perf_counter()
    lgp_w = LagrangianGP.paper_preset(TwoLinkPrior.paper_nominal())
    lgp_w.set_data(*d)
    lgp_w.fit(steps=60)
    fit_warm_s = time.perf_counter() - t0
    del lgp_w

    g = torch.Generator().manual_seed(123)
    x1 = [torch.randn(1, 2, generator=g, dtype=DT) for _ in range(3)]
    xb = [torch.randn(1000, 2, generator=g, dtype=DT) for _ in range(3)]
    rows = []

    def bench(name: str, f1, fb, fit: float | None, reps1: int | None = None, repsb: int | None = None) -> tuple[float, float, float]:
        w1, c1 = timeit(lambda: f1(*x1), reps1 or args.reps)
        wb, cb = timeit(lambda: fb(*xb), repsb or max(1, args.reps // 50), repeat=3)
        rows.append((name, fit, w1 * 1e6, c1 * 1e6, wb * 1e3, cb * 1e3))
        return w1, c1, wb

    with torch.no_grad():
        w1, c1, wb = bench("L-GP analytic", lgp.predict_torque, lgp.predict_torque, fit_s)
        bench("L-GP torch.func", lambda a, b, c: lgp.predict_torque(a, b, c, method="autograd"),
              lambda a, b, c: lgp.predict_torque(a[:100], b[:100], c[:100], method="autograd"), None, reps1=5, repsb=1)
    rows[-1] = (rows[-1][0] + " (batch 100 x10)", *rows[-1][1:4], rows[-1][4] * 10, rows[-1][5] * 10)
    t0 = time.perf_counter()
    ind = IndependentJointGP(TwoLinkPrior.paper_nominal()).set_data(*d, fit_steps=60)
    t_ind = time.perf_counter() - t0
    with torch.no_grad():
        bench("indep-GP (rehyb gp)", ind.predict_torque, ind.predict_torque, t_ind)
        nom = NominalModel(TwoLinkPrior.paper_nominal())
        bench("nominal (closed form)", nom.predict_torque, nom.predict_torque, None)
    if not args.no_gpytorch:
        X = torch.cat([data["q"], data["qd"], data["qdd"]], -1)
        resid = data["tau"] - TwoLinkPrior.paper_nominal().inverse_dynamics(data["q"], data["qd"], data["qdd"])
        fit_g, pred = gpytorch_peer(X, resid, 100)
        bench("indep-GP (GPyTorch, Adam 100)", lambda a, b, c: pred(torch.cat([a, b, c], -1)),
              lambda a, b, c: pred(torch.cat([a, b, c], -1)), fit_g)

    # physics checks
    mine, argq = lgp.min_eig_on_grid([-math.pi / 2] * 2, [math.pi / 2] * 2, n=101)
    print("timing done", flush=True)
    t0 = time.perf_counter()
    pp, _ = paper_protocol(data, "point", args.t_end, args.dt, args.mc, args.seed)
    drift_paper = pp["energy_drift_rel"] if all(pp["free_runs_completed"]) else float("inf")
    inside_paper = pp["inside_xi"]
    drifts_paper = pp["energy_drift_rel_per_a0"]
    data_ref = make_paper_dataset(torch.Generator().manual_seed(args.seed), links="reference")
    pp_ref, _ = paper_protocol(data_ref, "reference", args.t_end, args.dt, args.mc, args.seed)
    # a PD (informative-data) model for the conservation number inside Xi
    gx = torch.Generator().manual_seed(1000 + args.seed)
    qd = 2 * torch.rand(25, 2, generator=gx, dtype=DT) - 1
    qdd = 2 * torch.rand(25, 2, generator=gx, dtype=DT) - 1
    tau = paper_true_arm().inverse_dynamics(data["q"], qd, qdd) + 0.1 * torch.randn(25, 2, generator=gx, dtype=DT)
    lx = LagrangianGP.paper_preset(TwoLinkPrior.paper_nominal())
    lx.set_data(data["q"], qd, qdd, tau)
    lx.fit(steps=60)
    drift_x, inside_x, drifts_x = energy_drift(lx, args.t_end, args.dt)
    mine_x, _ = lx.min_eig_on_grid([-math.pi / 2] * 2, [math.pi / 2] * 2, n=101)
    t_drift = time.perf_counter() - t0

    print(f"threads={torch.get_num_threads()}  seed={args.seed}  (timings on a shared 2-core machine)")
    print(f"L-GP set_data {t_set:.2f} s, set_data + LML fit {fit_s:.2f} s cold process (torch.func warm-up), "
          f"{fit_warm_s:.2f} s warm (LML {info['lml_start']:.1f} -> {info['lml_end']:.1f})")
    print(f"{'model':38s} {'fit [s]':>8s} {'1 query wall [us]':>18s} {'1 query cpu [us]':>17s} {'1000 wall [ms]':>15s} {'1000 cpu [ms]':>14s}")
    for name, fit, a, b, c, e in rows:
        fs = f"{fit:8.2f}" if fit is not None else f"{'-':>8s}"
        print(f"{name:38s} {fs} {a:18.1f} {b:17.1f} {c:15.2f} {e:14.2f}")
    print(f"min eig M_hat on 101^2 grid of [-pi/2, pi/2]^2: paper data {mine:.4f} at q={argq.tolist()}, excited data {mine_x:.4f} (true 0.172)")
    print(f"energy drift max_t |E(t)-E(0)|/|E(0)|, {args.t_end} s, RK4 dt={args.dt}: paper data {[f'{v:.2e}' for v in drifts_paper]} "
          f"(inside Xi: {inside_paper}); excited data {[f'{v:.2e}' for v in drifts_x]} (inside Xi: {inside_x}); {t_drift:.1f} s")
    for name, rec in (("paper protocol (Sec. VI-A data, point-mass links)", pp),
                      ("paper protocol, links as in the authors' reference (lc = l/2, I = m l^2/3)", pp_ref)):
        print(f"{name}: min eig M_hat on grid {rec['min_eig_M_hat_on_grid']:.4f} (true {rec['min_eig_true_on_grid']:.4f}), "
              f"posterior-mean M_hat PD on {100 * rec['pd_fraction_of_grid_posterior_mean']:.1f} % of the 41^2 grid, "
              f"Theorem 1 Pr{{M_hat PD on the whole grid}} = {rec['pd_probability']:.3f} "
              f"(pointwise min {rec['pd_probability_pointwise_min']:.3f}, {rec['pd_probability_samples']} posterior data draws); "
              f"free runs completed {rec['free_runs_completed']}, stop t {rec['free_run_t_stop_s']} s, "
              f"drift {rec['energy_drift_rel_per_a0']}")
        if rec["note"]:
            print(f"  NOTE: {rec['note']}")
    out = {
        "bench": "lgp",
        "fit_s": round(fit_s, 3),
        "fit_warm_s": round(fit_warm_s, 3),
        "tau_predict_us": round(w1 * 1e6, 1),
        "tau_predict_cpu_us": round(c1 * 1e6, 1),
        "tau_predict_batch1000_ms": round(wb * 1e3, 3),
        "energy_drift_rel": float(f"{drift_x:.3e}"),  # excited-data variant (see "paper_protocol")
        "energy_drift_rel_inside_xi": inside_x,
        "energy_drift_rel_paper_data": float(f"{drift_paper:.3e}") if math.isfinite(drift_paper) else None,
        "paper_data_inside_xi": inside_paper,
        "min_eig_M_hat_on_grid": round(mine, 5),
        "min_eig_M_hat_on_grid_excited": round(mine_x, 5),
        "paper_protocol": {k: pp[k] for k in ("min_eig_M_hat_on_grid", "pd_probability", "energy_drift_rel", "note",
                                                  "pd_probability_pointwise_min", "pd_fraction_of_grid_posterior_mean",
                                                  "free_runs_completed", "free_run_t_stop_s", "energy_drift_rel_per_a0",
                                                  "min_eig_true_on_grid", "links")},
        "paper_protocol_reference_links": {k: pp_ref[k] for k in ("min_eig_M_hat_on_grid", "pd_probability",
                                                                  "energy_drift_rel", "note", "free_runs_completed",
                                                                  "min_eig_true_on_grid", "links")},
        "excited_data": {"min_eig_M_hat_on_grid": round(mine_x, 5), "energy_drift_rel": float(f"{drift_x:.3e}"),
                         "inside_xi": inside_x},
        "threads": torch.get_num_threads(),
        "seed": args.seed,
        "loadavg": [round(v, 2) for v in os.getloadavg()],
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
