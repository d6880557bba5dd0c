#!/usr/bin/env python
"""Reproduce paper 4 Sec. VI (L-GP on the two-link arm): Figs. 1-3, baselines, table, raw data.

Models compared on the same 25-point data set (q on a 5 x 5 grid in [-1, 1]^2, qd = (-1, 1),
qdd = 1, torque noise 0.1 Nm, acceleration noise pi/180 rad/s^2):

* ``L-GP``: paper preset (Sec. VI-A fixed/learned hyperparameter split), input-noise compensation
  eqs. (22)-(23) (paper form).
* ``nominal``: the erroneous prior model alone (masses and lengths scaled by 1 + (-1)^n / 2).
* ``indep-GP (residual)``: one SE-ARD GP per joint on (q, qd, qdd), residual on the nominal model.
* ``indep-GP (no prior)``: the same without the nominal mean.
* ``DeLaN-style``: Cholesky-factor network for M and network potential anchored on the nominal
  model, torque by eq. (17), Adam on the torque MSE (``--delan-steps``).
* ``L-GP (excited data)`` (extra, not in the paper): same q grid, but qd, qdd drawn uniformly in
  [-1, 1]^2 per point, to separate data-design effects from the method.

Metrics: held-out torque RMSE on sinusoidal trajectories inside and outside the training box,
relative eigenvalue errors of M_hat on [-pi/2, pi/2]^2, min eigenvalue of M_hat there, tracking
error of PD vs PD + model feedforward (Fig. 1), energy drift of the unforced L-GP system (Fig. 3).

Outputs in ``--out`` (default ``results/lgp``): ``summary.md``, ``results.json``, ``runs.csv`` (every tracking run, per
tick), ``fig1_tracking.png``, ``fig2_eigen.png``, ``fig3_energy.png`` (and ``fig2b_``/``fig3b_`` for the excited-data
L-GP), ``eigen_grid.csv``, ``free_trajectories.csv``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from pathlib import Path

A_D = math.pi / 2


def _load() -> None:
    """Heavy imports, after argparse (``--help`` answers without loading torch / matplotlib)."""
    global plt, np, torch, tqdm, DT, LagrangianGP, TwoLinkPrior, ZeroPrior, make_paper_dataset, paper_true_arm
    global sinusoid_reference, DeLaNBaseline, IndependentJointGP, NominalModel
    global RK4Env, ZeroTorque, run_episode, state_trajectory
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import torch
    from tqdm import tqdm

    from rehyb_torch.control import run_episode
    from rehyb_torch.lagrangian import (
        LagrangianGP,
        RK4Env,
        TwoLinkPrior,
        ZeroPrior,
        ZeroTorque,
        make_paper_dataset,
        paper_true_arm,
        sinusoid_reference,
        state_trajectory,
    )
    from rehyb_torch.lagrangian.baselines import DeLaNBaseline, IndependentJointGP, NominalModel

    DT = torch.float64


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/lgp", help="output folder")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="data-noise seeds for the table (mean +- std)")
    p.add_argument("--fig-seed", type=int, default=None, help="seed used for the figures (default: first of --seeds)")
    p.add_argument("--t-end", type=float, default=10.0, help="simulated seconds (Figs. 1, 3)")
    p.add_argument("--dt", type=float, default=5e-3, help="RK4 step [s]")
    p.add_argument("--grid", type=int, default=41, help="grid points per axis on [-pi/2, pi/2]^2 (Fig. 2)")
    p.add_argument("--fit-steps", type=int, default=60, help="L-BFGS iterations for the LML fits")
    p.add_argument("--threads", type=int, default=1, help="threads for the library's hot paths (the script's own code runs on one)")
    p.add_argument("--delan-steps", type=int, default=300, help="Adam steps of the DeLaN-style baseline (0: skip it)")
    p.add_argument("--pd-samples", type=int, default=200, help="posterior data draws for Theorem 1's PD probability")
    return p.parse_args(argv)


# ----------------------------------------------------------------------------- data and models
def excited_dataset(gen: torch.Generator) -> dict[str, torch.Tensor]:
    d = make_paper_dataset(gen)
    D = d["q"].shape[0]
    qd = 2 * torch.rand(D, 2, generator=gen, dtype=DT) - 1
    qdd_true = 2 * torch.rand(D, 2, generator=gen, dtype=DT) - 1
    tau = paper_true_arm().inverse_dynamics(d["q"], qd, qdd_true) + 0.1 * torch.randn(D, 2, generator=gen, dtype=DT)
    qdd = qdd_true + (math.pi / 180) * torch.randn(D, 2, generator=gen, dtype=DT)
    return {"q": d["q"], "qd": qd, "qdd": qdd, "tau": tau}


def build_models(seed: int, fit_steps: int, delan_steps: int = 0) -> tuple[dict[str, object], dict[str, torch.Tensor], dict[str, float]]:
    gen = torch.Generator().manual_seed(seed)
    data = make_paper_dataset(gen)
    args = (data["q"], data["qd"], data["qdd"], data["tau"])
    timing: dict[str, float] = {}
    models: dict[str, object] = {}
    t0 = time.perf_counter()
    lgp = LagrangianGP.paper_preset(TwoLinkPrior.paper_nominal())
    lgp.set_data(*args)
    lgp.fit(steps=fit_steps)
    timing["L-GP"] = time.perf_counter() - t0
    models["L-GP"] = lgp
    models["nominal"] = NominalModel(TwoLinkPrior.paper_nominal())
    t0 = time.perf_counter()
    models["indep-GP (residual)"] = IndependentJointGP(TwoLinkPrior.paper_nominal()).set_data(*args, fit_steps=fit_steps)
    timing["indep-GP (residual)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    models["indep-GP (no prior)"] = IndependentJointGP(ZeroPrior(2)).set_data(*args, fit_steps=fit_steps)
    timing["indep-GP (no prior)"] = time.perf_counter() - t0
    if delan_steps > 0:
        t0 = time.perf_counter()
        dl = DeLaNBaseline(TwoLinkPrior.paper_nominal(), generator=torch.Generator().manual_seed(seed))
        dl.fit(*args, steps=delan_steps)
        timing["DeLaN-style"] = time.perf_counter() - t0
        models["DeLaN-style"] = dl
    ex = excited_dataset(torch.Generator().manual_seed(1000 + seed))
    t0 = time.perf_counter()
    lx = LagrangianGP.paper_preset(TwoLinkPrior.paper_nominal())
    lx.set_data(ex["q"], ex["qd"], ex["qdd"], ex["tau"])
    lx.fit(steps=fit_steps)
    timing["L-GP (excited data)"] = time.perf_counter() - t0
    models["L-GP (excited data)"] = lx
    return models, data, timing


# ----------------------------------------------------------------------------- metrics
def test_trajectories() -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Sinusoids q_n(t) = a_n sin(w_n t + p_n), t in [0, 2 pi]: one inside, three leaving [-1, 1]^2."""
    t = torch.linspace(0, 2 * math.pi, 400, dtype=DT)
    specs = {
        "in-box (a=0.8)": ((0.8, 0.8), (1.0, 1.3), (0.0, 0.5)),
        "Fig.1 ref (a=pi/2)": ((A_D, A_D), (1.0, 1.0), (0.0, 0.0)),
        "out (a=pi/2, mixed)": ((A_D, A_D), (1.0, 1.5), (0.0, 1.0)),
        "out (a=2.0/1.2)": ((2.0, 1.2), (0.7, 1.1), (0.3, 0.0)),
    }
    out = {}
    for name, (a, w, p) in specs.items():
        a_, w_, p_ = (torch.tensor(v, dtype=DT) for v in (a, w, p))
        arg = t[:, None] * w_ + p_
        out[name] = (a_ * torch.sin(arg), a_ * w_ * torch.cos(arg), -a_ * w_ * w_ * torch.sin(arg))
    return out


def torque_rmse(model, trajs) -> dict[str, float]:
    arm = paper_true_arm()
    res = {}
    for name, (q, qd, qdd) in trajs.items():
        tau = arm.inverse_dynamics(q, qd, qdd)
        with torch.no_grad():
            pred = model.predict_torque(q, qd, qdd)
        res[name] = float(((pred - tau) ** 2).mean().sqrt())
    return res


def eigen_metrics(model, grid_n: int) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    ax = torch.linspace(-A_D, A_D, grid_n, dtype=DT)
    G = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    ev_t = torch.linalg.eigvalsh(paper_true_arm().inertia(G))
    with torch.no_grad():
        M = model.inertia(G)
    ev = torch.linalg.eigvalsh(M)
    rel = (ev - ev_t) / ev_t * 100.0
    m = {
        "lam_max_relerr_mean_pct": float(rel[:, 1].abs().mean()),
        "lam_max_relerr_max_pct": float(rel[:, 1].abs().max()),
        "lam_min_relerr_mean_pct": float(rel[:, 0].abs().mean()),
        "lam_min_relerr_max_pct": float(rel[:, 0].abs().max()),
        "min_eig_M_hat": float(ev[:, 0].min()),
        "pd_fraction": float((ev[:, 0] > 0).double().mean()),
    }
    raw = {"q1": G[:, 0].numpy(), "q2": G[:, 1].numpy(), "lmin": ev[:, 0].numpy(), "lmax": ev[:, 1].numpy(),
           "lmin_true": ev_t[:, 0].numpy(), "lmax_true": ev_t[:, 1].numpy()}
    return m, raw


class PDFeedforwardPolicy:
    """PD on a tabulated reference plus a tabulated feedforward (Fig. 1's controllers; a
    ``rehyb_torch.control.Policy``), sampled at
    ``t_k = k dt`` and held over the step: ``u_k = K_p (q_ref,k - q_k) + K_d (qd_ref,k - qd_k) + ff_k``
    with scalar gains; ``q_ref, qd_ref, ff`` are ``[K + 1, n]`` tables over ``t_k`` (``ff = None``:
    plain PD). ``act(obs = [q, qd], info)`` reads ``k = round(info["time"] / dt)``."""

    def __init__(self, kp: float, kd: float, q_ref: torch.Tensor, qd_ref: torch.Tensor, ff: torch.Tensor | None, dt: float) -> None:
        if q_ref.shape != qd_ref.shape or q_ref.dim() != 2 or (ff is not None and ff.shape != q_ref.shape):
            raise ValueError(f"q_ref, qd_ref (and ff) must be [K + 1, n] tables of one shape, got {tuple(q_ref.shape)}, "
                             f"{tuple(qd_ref.shape)}, {None if ff is None else tuple(ff.shape)}")
        self.kp, self.kd, self.dt = float(kp), float(kd), float(dt)
        self.q_ref, self.qd_ref = q_ref, qd_ref
        self.ff = torch.zeros_like(q_ref) if ff is None else ff

    def reset(self, seed: int | None = None) -> None:
        """Stateless: nothing to reset."""

    def act(self, obs: torch.Tensor, info: dict) -> torch.Tensor:
        k, n = int(round(float(info["time"]) / self.dt)), self.q_ref.shape[1]
        return self.kp * (self.q_ref[k] - obs[:n]) + self.kd * (self.qd_ref[k] - obs[n:]) + self.ff[k]


def _run(env: RK4Env, policy: object, desc: str) -> object:
    """One episode on the one closed-loop driver, with a progress bar per control step."""
    with tqdm(total=env.n_steps, desc=desc, leave=False) as bar:
        return run_episode(env, policy, seed=None, keep_trace=True, callback=lambda tr: bar.update(1))


def tracking(model, t_end: float, dt: float, desc: str) -> dict[str, np.ndarray]:
    """Fig. 1: PD (Kp = Kd = 10 I) + model feedforward tau_hat(q_d, qd_d, qdd_d) on the true arm
    (``model=None``: plain PD), from the equilibrium; a sampled-data controller (torque held over
    each RK4 step ``dt``). Returns time series."""
    arm = paper_true_arm()
    kp = kd = 10.0
    tk = torch.arange(int(round(t_end / dt)) + 1, dtype=DT) * dt  # control instants t_k = k dt
    qr, qdr, qddr = sinusoid_reference(tk, A_D)
    if model is None:
        ff = None
    else:
        with torch.no_grad():
            ff = model.predict_torque(qr, qdr, qddr)
    env = RK4Env(arm.forward_dynamics, torch.zeros(4, dtype=DT), dt, t_end)
    res = _run(env, PDFeedforwardPolicy(kp, kd, qr, qdr, ff, dt), desc)
    if res.terminated:
        raise ValueError(res.final_info["failure_reason"])
    t, X = state_trajectory(res, dt)
    qr_, qdr_, _ = sinusoid_reference(t, A_D)
    e = (qr_ - X[:, :2]).norm(dim=-1)
    ed = (qdr_ - X[:, 2:]).norm(dim=-1)
    return {"t": t.numpy(), "q1": X[:, 0].numpy(), "q2": X[:, 1].numpy(), "qd1": X[:, 2].numpy(), "qd2": X[:, 3].numpy(),
            "e": e.numpy(), "ed": ed.numpy(), "q1_ref": qr_[:, 0].numpy(), "q2_ref": qr_[:, 1].numpy()}


def free_runs(model: LagrangianGP, t_end: float, dt: float) -> dict[float, dict[str, np.ndarray] | str]:
    """Fig. 3: unforced L-GP dynamics (43) from q(0) = a0 1, qd(0) = 0; energy (44) along them."""
    arm = paper_true_arm()
    out: dict[float, dict[str, np.ndarray] | str] = {}

    def accel(q: torch.Tensor, v: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if float(torch.cat([q, v]).abs().max()) > 20.0:
            raise ValueError("state left |x| <= 20 (unstable L-GP dynamics)")
        return model.forward_dynamics(q[None], v[None], u[None])[0]

    for a0 in (0.1, 0.5, 1.0):
        x0 = torch.tensor([a0, a0, 0.0, 0.0], dtype=DT)
        res = _run(RK4Env(accel, x0, dt, t_end), ZeroTorque(2, DT), f"free a0={a0}")
        t, X = state_trajectory(res, dt)
        if X.shape[0] < 3:
            out[a0] = f"stopped at t = {float(t[-1]):.3f} s (M_hat singular / blow-up)"
            continue
        with torch.no_grad():
            E_hat = model.energy(X[:, :2], X[:, 2:])
        E_true = arm.kinetic_energy(X[:, :2], X[:, 2:]) + arm.potential(X[:, :2])
        lmin = torch.linalg.eigvalsh(model.inertia(X[:, :2]))[:, 0]
        out[a0] = {"t_stop": float(t[-1]), "t": t.numpy(), "q1": X[:, 0].numpy(), "q2": X[:, 1].numpy(), "E_hat": E_hat.numpy(),
                   "E_true": E_true.numpy(), "lmin": lmin.numpy()}
    return out


# ----------------------------------------------------------------------------- figures
def fig1(path: Path, runs: dict[str, dict[str, np.ndarray]], data: dict[str, torch.Tensor]) -> None:
    arm = paper_true_arm()
    fig, axs = plt.subplots(2, 2, figsize=(11, 8))
    styles = {"PD": dict(ls="--", color="goldenrod"), "PD + L-GP": dict(ls="-", color="tab:blue"),
              "PD + nominal": dict(ls=":", color="tab:green"), "PD + indep-GP (residual)": dict(ls="-.", color="tab:purple")}
    r0 = next(iter(runs.values()))
    ref = arm.forward_kinematics(torch.tensor(np.stack([r0["q1_ref"], r0["q2_ref"]], -1)))
    axs[0, 0].plot(ref[:, 0], ref[:, 1], "r--", lw=2, label="reference")
    for name, r in runs.items():
        ee = arm.forward_kinematics(torch.tensor(np.stack([r["q1"], r["q2"]], -1)))
        axs[0, 0].plot(ee[:, 0], ee[:, 1], label=name, **styles.get(name, {}))
        axs[0, 1].plot(r["q1"], r["qd1"], label=name, **styles.get(name, {}))
        axs[1, 0].plot(r["t"], r["e"], label=name, **styles.get(name, {}))
        axs[1, 1].plot(r["t"], r["ed"], label=name, **styles.get(name, {}))
    axs[0, 1].plot(r0["q1_ref"], A_D * np.cos(r0["t"]), "r--", lw=1, label="reference")
    axs[0, 1].plot(data["q"][:, 0], data["qd"][:, 0], "x", color="purple", ms=8, label="training data")
    axs[0, 0].set(xlabel="x [m]", ylabel="y [m]", title="end effector (gravity along +x)")
    axs[0, 1].set(xlabel="q1 [rad]", ylabel="qd1 [rad/s]", title="joint 1 state space")
    axs[1, 0].set(xlabel="t [s]", ylabel="||e|| [rad]", title="position tracking error")
    axs[1, 1].set(xlabel="t [s]", ylabel="||e_dot|| [rad/s]", title="velocity tracking error")
    for a in axs.flat:
        a.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=8)
    axs[0, 0].set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig2(path: Path, raw: dict[str, np.ndarray], n: int) -> None:
    fig = plt.figure(figsize=(11, 8))
    Q1, Q2 = raw["q1"].reshape(n, n), raw["q2"].reshape(n, n)
    for k, (key, title) in enumerate((("lmax", "max eigenvalue of M_hat"), ("lmin", "min eigenvalue of M_hat"))):
        ax = fig.add_subplot(2, 2, k + 1, projection="3d")
        ax.plot_surface(Q1, Q2, raw[key].reshape(n, n), cmap="viridis", alpha=0.9)
        ax.plot_wireframe(Q1, Q2, raw[key + "_true"].reshape(n, n), color="k", lw=0.3, rstride=4, cstride=4)
        ax.set(xlabel="q1", ylabel="q2", title=title + " (wire: true)")
        ax2 = fig.add_subplot(2, 2, k + 3)
        rel = (raw[key] - raw[key + "_true"]) / raw[key + "_true"] * 100
        im = ax2.imshow(rel.reshape(n, n).T, origin="lower", extent=[-A_D, A_D, -A_D, A_D], cmap="coolwarm",
                        vmin=-np.abs(rel).max(), vmax=np.abs(rel).max())
        fig.colorbar(im, ax=ax2, label="relative error [%]")
        ax2.add_patch(plt.Rectangle((-1, -1), 2, 2, fill=False, ls="--", color="k"))
        ax2.set(xlabel="q1", ylabel="q2", title=f"{title}: relative error (box: training data)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig3(path: Path, model: LagrangianGP, runs: dict, n: int = 61) -> None:
    arm = paper_true_arm()
    ax_ = torch.linspace(-A_D, A_D, n, dtype=DT)
    G = torch.stack(torch.meshgrid(ax_, ax_, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        V = model.potential(G).reshape(n, n).numpy()
    Vt = arm.potential(G).reshape(n, n).numpy()
    fig, axs = plt.subplots(2, 2, figsize=(11, 8))
    ext = [-A_D, A_D, -A_D, A_D]
    im = axs[0, 0].imshow(V.T, origin="lower", extent=ext, cmap="viridis")
    fig.colorbar(im, ax=axs[0, 0], label="V_hat [J]")
    colors = {0.1: "red", 0.5: "goldenrod", 1.0: "purple"}
    for a0, r in runs.items():
        if isinstance(r, str):
            continue
        axs[0, 0].plot(r["q1"], r["q2"], color=colors[a0], lw=1, label=f"a0={a0}")
        axs[0, 1].plot(r["t"], r["E_hat"], color=colors[a0], label=f"E_hat, a0={a0}")
        axs[1, 1].plot(r["t"], (r["E_hat"] - r["E_hat"][0]) / abs(r["E_hat"][0]) * 1000, color=colors[a0], label=f"drift a0={a0}")
        axs[1, 1].plot(r["t"], (r["E_hat"] - r["E_true"]) / np.abs(r["E_true"]) * 1000, color=colors[a0], ls=":", label=f"vs true E, a0={a0}")
    axs[0, 0].set(xlabel="q1", ylabel="q2", title="potential estimate and free L-GP trajectories")
    axs[0, 0].legend(fontsize=8)
    axs[0, 1].set(xlabel="t [s]", ylabel="E_hat [J]", title="energy of the unforced L-GP system (eq. (44))")
    im = axs[1, 0].imshow((V - Vt).T, origin="lower", extent=ext, cmap="coolwarm")
    fig.colorbar(im, ax=axs[1, 0], label="V_hat - V [J]")
    axs[1, 0].set(xlabel="q1", ylabel="q2", title="signed potential error")
    axs[1, 1].set(xlabel="t [s]", ylabel="[permille]", title="energy: drift (solid) and error vs true E (dotted)")
    axs[1, 1].legend(fontsize=7)
    for a in axs.flat:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    _load()
    from rehyb_torch.threads import experiment_threads

    experiment_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig_seed = args.seeds[0] if args.fig_seed is None else args.fig_seed
    seeds = list(dict.fromkeys(args.seeds + [fig_seed]))
    trajs = test_trajectories()
    per_seed: dict[int, dict] = {}
    fig_models = fig_data = None
    for seed in tqdm(seeds, desc="seeds"):
        models, data, timing = build_models(seed, args.fit_steps, args.delan_steps)
        rec: dict[str, dict] = {}
        for name, m in models.items():
            r = {"rmse": torque_rmse(m, trajs)}
            r["eig"], raw = eigen_metrics(m, args.grid)
            r["fit_s"] = timing.get(name, 0.0)
            if isinstance(m, LagrangianGP):
                r["lml"] = float(m.log_marginal_likelihood())
                r["pd_certified_fraction"] = float((m.pd_lower_bound(torch.tensor(np.stack([raw["q1"], raw["q2"]], -1))) > 0).double().mean())
                # Theorem 1, eq. (36): Pr{M_hat PD} by Monte-Carlo over the posterior (data draws), 41^2 grid
                ax = torch.linspace(-math.pi / 2, math.pi / 2, 41, dtype=DT)
                g41 = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
                joint, pw = m.pd_probability(g41, args.pd_samples, torch.Generator().manual_seed(10_000 + seed))
                r["pd_probability_grid"] = joint
                r["pd_probability_pointwise_min"] = float(pw.min())
            rec[name] = r
            if seed == fig_seed and name == "L-GP":
                raw_lgp = raw
            if seed == fig_seed and name == "L-GP (excited data)":
                raw_lgp_x = raw
        trk = {"PD": tracking(None, args.t_end, args.dt, f"PD s{seed}")}
        for name in ("L-GP", "nominal", "indep-GP (residual)"):
            trk[f"PD + {name}"] = tracking(models[name], args.t_end, args.dt, f"{name} s{seed}")
        for name, r in trk.items():
            rec.setdefault("_tracking", {})[name] = {"rms_e": float(np.sqrt(np.mean(r["e"] ** 2))), "max_e": float(r["e"].max()),
                                                    "rms_ed": float(np.sqrt(np.mean(r["ed"] ** 2)))}
        per_seed[seed] = rec
        if seed == fig_seed:
            fig_models, fig_data, fig_trk = models, data, trk
    assert fig_models is not None and fig_data is not None
    # figures for the figure seed
    fig1(out / "fig1_tracking.png", fig_trk, fig_data)
    fig2(out / "fig2_eigen.png", raw_lgp, args.grid)
    fig2(out / "fig2b_eigen_excited.png", raw_lgp_x, args.grid)
    runs = free_runs(fig_models["L-GP"], args.t_end, args.dt)  # type: ignore[arg-type]
    fig3(out / "fig3_energy.png", fig_models["L-GP"], runs)  # type: ignore[arg-type]
    runs_x = free_runs(fig_models["L-GP (excited data)"], args.t_end, args.dt)  # type: ignore[arg-type]
    fig3(out / "fig3b_energy_excited.png", fig_models["L-GP (excited data)"], runs_x)  # type: ignore[arg-type]
    # raw data
    with open(out / "runs.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["controller", "t", "q1", "q2", "qd1", "qd2", "q1_ref", "q2_ref", "e", "ed"])
        for name, r in fig_trk.items():
            for i in range(len(r["t"])):
                w.writerow([name] + [f"{r[k][i]:.6g}" for k in ("t", "q1", "q2", "qd1", "qd2", "q1_ref", "q2_ref", "e", "ed")])
    with open(out / "eigen_grid.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        keys = list(raw_lgp)
        w.writerow(keys)
        for i in range(len(raw_lgp["q1"])):
            w.writerow([f"{raw_lgp[k][i]:.6g}" for k in keys])
    drift: dict[str, dict] = {"L-GP": {}, "L-GP (excited data)": {}}
    with open(out / "free_trajectories.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["model", "a0", "t", "q1", "q2", "E_hat", "E_true", "lambda_min_M_hat"])
        for mname, rr in (("L-GP", runs), ("L-GP (excited data)", runs_x)):
            for a0, r in rr.items():
                if isinstance(r, str):
                    drift[mname][str(a0)] = r
                    continue
                inside = r["lmin"] > 0
                k_in = int(np.argmin(inside)) if not inside.all() else len(inside)  # first step outside Xi
                seg = slice(0, max(k_in, 1))
                drift[mname][str(a0)] = {
                    "t_end": r["t_stop"],
                    "t_inside_xi": float(r["t"][k_in - 1]) if k_in > 0 else 0.0,
                    "drift_inside_xi": float(np.abs(r["E_hat"][seg] - r["E_hat"][0]).max() / abs(r["E_hat"][0])) if k_in > 0 else None,
                    "drift": float(np.abs(r["E_hat"] - r["E_hat"][0]).max() / abs(r["E_hat"][0])),
                    "min_lambda_min_along_run": float(r["lmin"].min()),
                    "max_abs_q": float(np.abs(np.stack([r["q1"], r["q2"]])).max()),
                }
                for i in range(len(r["t"])):
                    w.writerow([mname, a0] + [f"{r[k][i]:.8g}" for k in ("t", "q1", "q2", "E_hat", "E_true", "lmin")])
    # aggregate table
    names = list(per_seed[fig_seed].keys())
    names = [n for n in names if not n.startswith("_")]

    def agg(fn) -> tuple[float, float]:
        v = np.array([fn(per_seed[s]) for s in args.seeds])
        return float(v.mean()), float(v.std())

    out_names = [k for k in trajs if k != "in-box (a=0.8)"]
    rows = []
    for n in names:
        rin = agg(lambda r: r[n]["rmse"]["in-box (a=0.8)"])
        rout = agg(lambda r: float(np.mean([r[n]["rmse"][k] for k in out_names])))
        lmax = agg(lambda r: r[n]["eig"]["lam_max_relerr_mean_pct"])
        lmin = agg(lambda r: r[n]["eig"]["lam_min_relerr_mean_pct"])
        mine = agg(lambda r: r[n]["eig"]["min_eig_M_hat"])
        pdf = agg(lambda r: r[n]["eig"]["pd_fraction"])
        rows.append((n, rin, rout, lmax, lmin, mine, pdf))
    trk_rows = []
    for c in per_seed[fig_seed]["_tracking"]:
        trk_rows.append((c, agg(lambda r: r["_tracking"][c]["rms_e"]), agg(lambda r: r["_tracking"][c]["max_e"])))
    fmt = lambda ms: f"{ms[0]:.3g} ± {ms[1]:.2g}"  # noqa: E731
    md = [
        "# L-GP on the two-link arm (paper 4 Sec. VI)",
        "",
        f"Seeds {args.seeds} (mean ± std over data-noise draws); figures from seed {fig_seed}. "
        f"RK4 dt = {args.dt} s, {args.t_end} s. Eigenvalue grid {args.grid}x{args.grid} on [-pi/2, pi/2]^2.",
        "",
        "| model | torque RMSE in box [Nm] | torque RMSE out of box [Nm] | λmax rel. err. mean [%] | λmin rel. err. mean [%] | min λ(M̂) on grid | PD fraction |",
        "|---|---|---|---|---|---|---|",
    ]
    for n, rin, rout, lmax, lmin, mine, pdf in rows:
        md.append(f"| {n} | {fmt(rin)} | {fmt(rout)} | {fmt(lmax)} | {fmt(lmin)} | {fmt(mine)} | {fmt(pdf)} |")
    md += ["", "Per seed, L-GP min λ(M̂) on the grid: " + ", ".join(
        f"seed {sd}: {per_seed[sd]['L-GP']['eig']['min_eig_M_hat']:.3f} (PD fraction {per_seed[sd]['L-GP']['eig']['pd_fraction']:.2f})" for sd in args.seeds)]
    md += ["", "True min eigenvalue of M on the grid: "
           f"{float(torch.linalg.eigvalsh(paper_true_arm().inertia(torch.zeros(1, 2, dtype=DT)))[0, 0]):.3f} (at q2 = 0).",
           "", "| controller (Fig. 1) | RMS ‖e‖ [rad] | max ‖e‖ [rad] |", "|---|---|---|"]
    for c, rms, mx in trk_rows:
        md.append(f"| {c} | {fmt(rms)} | {fmt(mx)} |")
    md += ["", f"Free runs of the unforced L-GP system (43), seed {fig_seed}, RK4 dt = {args.dt} s, {args.t_end} s "
           "(drift = max |E_hat(t) - E_hat(0)| / |E_hat(0)|; min λmin(M̂) along the run; max |q|):", ""]
    for mname, dd in drift.items():
        parts = []
        for k, v in dd.items():
            early = not isinstance(v, str) and v["t_end"] < args.t_end - 1.5 * args.dt
            parts.append(f"a0={k}: {v}" if isinstance(v, str) else
                         ("STOPPED EARLY (left |x| <= 20 or M̂ singular), " if early else "")
                         + f"a0={k}: ran to t={v['t_end']:.2f} s of {args.t_end} s, inside Xi (M̂ > 0) until t={v['t_inside_xi']:.2f} s, drift there "
                         + (f"{v['drift_inside_xi']:.2e}" if v["drift_inside_xi"] is not None else "n/a (starts outside Xi)")
                         + f", drift whole run {v['drift']:.2e}, min λmin {v['min_lambda_min_along_run']:.3f}, max|q| {v['max_abs_q']:.2f}")
        md.append(f"- {mname}: " + "; ".join(parts))
    md.append("")
    md += [f"Theorem 1 (eq. (36)) by Monte-Carlo over the posterior ({args.pd_samples} data draws from the posterior "
           "predictive, M̂ recomputed per draw), probability that M̂ is PD on the whole 41² grid of [-pi/2, pi/2]²: " + "; ".join(
               f"{n}: " + ", ".join(f"seed {sd} {per_seed[sd][n]['pd_probability_grid']:.3f}" for sd in args.seeds)
               for n in names if "pd_probability_grid" in per_seed[fig_seed][n]), ""]
    lg = per_seed[fig_seed]["L-GP"]
    md += [f"L-GP (seed {fig_seed}) fit time {lg['fit_s']:.2f} s, LML {lg['lml']:.2f}, Theorem-1 certified PD fraction of the grid {lg['pd_certified_fraction']:.3f}."]
    (out / "summary.md").write_text("\n".join(md) + "\n")
    metrics = {"seeds": args.seeds, "fig_seed": fig_seed, "per_seed": {str(k): v for k, v in per_seed.items()}, "free_run_energy_drift": drift,
               "args": vars(args)}
    (out / "results.json").write_text(json.dumps(metrics, indent=1))
    print("\n".join(md))
    return metrics


if __name__ == "__main__":
    main()
