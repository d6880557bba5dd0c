#!/usr/bin/env python
"""LoG-GP streaming benchmark: update/predict latency and accuracy at control-loop rates.

Streams the 7-D inverse-dynamics residual of a planar two-link arm
(:class:`rehyb_torch.loggp.data.TwoLinkResidualStream`, 2 targets, 200 Hz) through a
predict-then-update loop, one sample per tick, in a single Python process, and measures

* ``update_us_*`` / ``predict_us_*``: per-call wall time with fixed hyperparameters;
* ``update_us_*_hyp``: with one RPROP step of the leaf's LML per update (eqs. (7)-(8));
  ``*_hyp_spread``: the same schedule with every step spread over two updates
  (``HyperAdaptation(spread=True)``);
* ``update_us_mean_at_1k`` vs ``update_us_mean_at_n``: mean update in a 1,000-sample window
  around N = 1,000 and at the end of the stream (flatness in N);
* ``nmse``: LoG-GP (all n samples) on held-out noise-free targets; ``nmse_exact_gp_subset``: an
  exact GP (``rehyb_torch.gp.ExactGP``, same hyperparameters) on the largest random subset of the
  stream that fits in a few seconds, scored on the same points;
* ``gpytorch_fantasy_update_us_at_5k``: GPyTorch ``get_fantasy_model`` one-sample update of an
  exact GP with 5,000 points (one output), measured in the same run;
* ``bytes_per_sample``: bytes of all LoG-GP buffers (capacity included) per stored sample;
* ``prequential_nmse`` / ``prequential_nmse_window_gp``: predict at x_k, then update with
  (x_k, y_k), nMSE against the noise-free targets over the last ``--preq-last`` samples of a
  stream of another system (default: the gravity residual of gymnasium's 7-DoF pusher arm,
  :class:`rehyb_torch.loggp.data.MujocoResidualStream`), LoG-GP against a sliding-window exact
  GP of N_bar samples with the same hyperparameters; ``heldout_nmse_window_gp`` /
  ``heldout_nmse_prequential_stream``: both on held-out points of the whole stream;
* ``update_us_max_hyp`` / ``update_us_max``: the longest single update with / without RPROP
  (splits and capacity growth included; nothing is preallocated); ``gc_us_*``: time Python's
  cyclic garbage collector ran inside the longest update (``gc.callbacks``);
* ``rprop_streams`` / ``rprop_own_stream``: held-out nMSE with RPROP vs fixed hyperparameters on
  every MuJoCo stream (pusher, exo_arm, two_link_arm, seed 10) and on the benchmark's own stream,
  each the mean over ``--rprop-tree-seeds`` seeds of the tree's random routing (paired; one seed
  alone varies by 2-4 %), ``rprop_no_worse_all_streams``: RPROP <= fixed on all of them;
  ``rprop_spread_*``: the same with every step spread over two updates;
* ``tree_depth_monotone_40k`` / ``update_us_median_monotone_40k``: a time input growing
  monotonically (40k samples), ``max_predict_ms_dense_point``: one prediction at a point holding
  ``--dense-n`` samples (at most ``max_active_leaves = 16`` leaves aggregated);
* ``ref_cholesky100_us``: a fixed reference (100 x 100 Cholesky) measured in the same run, and
  ratios of the main timings to it, for comparisons across a shared machine's load.

Defaults (aggregation gPoE, overlap 0.3, at most 6 leaves per prediction, RPROP cycling over the
outputs with a Gaussian prior of std 0.1 on the log-hyperparameters, a step kept only if it
raises the leaf's log posterior, on every 2nd sample of leaves holding at least N_bar / 2, each
leaf's sigma_n kept at its fitted value) were chosen on
development streams of other systems and seeds (see docs/loggp.md).

Hyperparameters for every model come from an L-BFGS fit of the exact GP's LML on 300 stream
samples.  Timings include Python overhead, input validation and conversion of torch inputs.
``--long`` streams 1,000,000 samples (fixed hyperparameters) and reports latency and memory per
100k window.  Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import resource
import sys
import time


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--n", type=int, default=100_000, help="stream length (fixed hyperparameters)")
    ap.add_argument("--n-hyp", type=int, default=20_000, help="stream length with the RPROP step on")
    ap.add_argument("--n-bar", type=int, default=100, help="max samples per leaf")
    ap.add_argument("--overlap", type=float, default=0.3, help="overlap ratio o_n / extent (chosen on development streams, docs/loggp.md)")
    ap.add_argument("--aggregation", default="gpoe", choices=("moe", "gpoe"), help="aggregation of the leaf predictions")
    ap.add_argument("--max-active-leaves", type=int, default=6, help="K: at most K leaves aggregated per prediction (continuous truncation)")
    ap.add_argument("--hyper-outputs", default="cycle", choices=("all", "cycle"), help="RPROP: step all outputs or one per update")
    ap.add_argument("--hyper-every", type=int, default=2, help="RPROP: step on every k-th sample added to a leaf (chosen on development streams, docs/loggp.md)")
    ap.add_argument("--hyper-min-samples", type=int, default=None, help="RPROP: no step on leaves with fewer samples (default n_bar / 2, chosen on development streams, docs/loggp.md)")
    ap.add_argument("--hyper-accept", default="improve", choices=("always", "improve"), help="RPROP: keep a step only if it raises the leaf's log posterior (improve)")
    ap.add_argument("--hyper-learn-noise", type=int, default=0, choices=(0, 1), help="RPROP: 1 steps each leaf's sigma_n too, 0 keeps it at the fitted value (chosen on development streams, docs/loggp.md)")
    ap.add_argument("--rprop-systems", default="pusher,exo_arm,two_link_arm", help="systems of the RPROP-vs-fixed rows: MujocoResidualStream models or two_link_7d (TwoLinkResidualStream)")
    ap.add_argument("--rprop-seed", type=int, default=10, help="seed of those streams (settings were chosen on seeds 0-1)")
    ap.add_argument("--rprop-n", type=int, default=10_000, help="samples per RPROP-vs-fixed stream")
    ap.add_argument("--rprop-tree-seeds", type=int, default=3, help="tree seeds averaged in every RPROP-vs-fixed row (paired)")
    ap.add_argument("--hyper-prior-std", type=float, default=0.1, help="RPROP: std of the Gaussian prior on the log-hyperparameters around the fitted values (<= 0: none; chosen on development streams, docs/loggp.md)")
    ap.add_argument("--preq-system", default="pusher", help="MujocoResidualStream system of the prequential section")
    ap.add_argument("--preq-seed", type=int, default=10, help="seed of that stream (development used seeds 0-1 of other systems)")
    ap.add_argument("--preq-n", type=int, default=20_000, help="prequential stream length")
    ap.add_argument("--preq-last", type=int, default=10_000, help="prequential nMSE over the last samples")
    ap.add_argument("--monotone-n", type=int, default=40_000, help="samples of the monotone (time) input stream")
    ap.add_argument("--dense-n", type=int, default=100_000, help="samples at one point")
    ap.add_argument("--only", choices=("prequential", "cliffs", "rprop"), default=None, help="run one section only (prints its JSON); rprop: held-out nMSE fixed vs RPROP on the prequential stream")
    ap.add_argument("--tick-repeats", type=int, default=3, help="rounds of the fixed / RPROP / spread loops on the n-hyp stream (rotated order); "
                    "the tick p99s are the median over the rounds (one round's p99 moves 10-30 %% with the machine's state)")
    ap.add_argument("--rate", type=float, default=200.0, help="sample rate of the stream [Hz]")
    ap.add_argument("--n-test", type=int, default=2000, help="held-out points")
    ap.add_argument("--exact-subset", type=int, default=4000, help="exact-GP subset size")
    ap.add_argument("--fantasy-n", type=int, default=5000, help="GPyTorch fantasy model size (0: skip)")
    ap.add_argument("--fantasy-reps", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--long", action="store_true", help="also stream 1,000,000 samples (memory/latency per 100k)")
    ap.add_argument("--long-n", type=int, default=1_000_000)
    ap.add_argument("--no-progress", action="store_true")
    return ap


if __name__ == "__main__":
    build_parser().parse_args()  # answers --help (and rejects bad arguments) before the heavy imports below

import numpy as np
import torch

from rehyb_torch.gp import ExactGP
from rehyb_torch.gp.optim import fit_hyperparameters
from rehyb_torch.loggp import HyperAdaptation, LoGGP
from rehyb_torch.loggp._backend import BlasThreadLimit
from rehyb_torch.loggp.data import MujocoResidualStream, TwoLinkResidualStream

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    tqdm = None


def _bar(it, total: int, desc: str, enable: bool):  # type: ignore[no-untyped-def]
    if enable and tqdm is not None:
        return tqdm(it, total=total, desc=desc, file=sys.stderr, mininterval=1.0, leave=False)
    return it


def nmse(mu: torch.Tensor, y: torch.Tensor) -> float:
    """Mean over outputs of MSE / Var(y)."""
    return float((((mu - y) ** 2).mean(0) / y.var(0)).mean())


CPU: dict[str, tuple[np.ndarray, np.ndarray]] = {}
GC: dict[str, np.ndarray] = {}  # per update: time [us] the cyclic garbage collector ran inside it


class _GcClock:
    """Time spent in Python's cyclic garbage collector (``gc.callbacks``)."""

    def __init__(self) -> None:
        self.total_ns = 0
        self._t0 = 0

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter_ns()
        else:
            self.total_ns += time.perf_counter_ns() - self._t0


def stream_loop(m: LoGGP, X: torch.Tensor, Y: torch.Tensor, progress: bool, desc: str) -> tuple[np.ndarray, np.ndarray]:
    """Predict-then-update, one sample per tick; returns per-call wall times [us].

    The per-call thread CPU times [us] of predict and update are stored in ``CPU[desc]``
    (wall - CPU is time the process was descheduled by other load on the machine)."""
    n = X.shape[0]
    t_pred = np.empty(n)
    t_upd = np.empty(n)
    c_pred = np.empty(n)
    c_upd = np.empty(n)
    rows_x = list(X.unbind(0))
    rows_y = list(Y.unbind(0))
    g_upd = np.zeros(n)
    clock = time.perf_counter_ns
    cpu = time.thread_time_ns
    gcc = _GcClock()
    gc.callbacks.append(gcc)
    try:
        for j in _bar(range(n), n, desc, progress):
            x, y = rows_x[j], rows_y[j]
            c0 = cpu()
            t0 = clock()
            m.predict(x)
            t1 = clock()
            c1 = cpu()
            g0 = gcc.total_ns
            m.update(x, y)
            t2 = clock()
            c2 = cpu()
            t_pred[j] = (t1 - t0) * 1e-3
            t_upd[j] = (t2 - t1) * 1e-3
            c_pred[j] = (c1 - c0) * 1e-3
            c_upd[j] = (c2 - c1) * 1e-3
            g_upd[j] = (gcc.total_ns - g0) * 1e-3
    finally:
        gc.callbacks.remove(gcc)
    CPU[desc] = (c_pred, c_upd)
    GC[desc] = g_upd
    return t_pred, t_upd


def buffer_bytes(m: torch.nn.Module) -> int:
    return sum(t.numel() * t.element_size() for t in m.buffers())


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def gpytorch_fantasy(X: torch.Tensor, y: torch.Tensor, ls: torch.Tensor, sf: float, sn: float, x_new: torch.Tensor, y_new: torch.Tensor, reps: int) -> tuple[float, float]:
    """Median wall time [us] of get_fantasy_model (one sample) and of fantasy + one prediction."""
    import gpytorch

    class Model(gpytorch.models.ExactGP):
        def __init__(self, x: torch.Tensor, yy: torch.Tensor, lik: gpytorch.likelihoods.GaussianLikelihood) -> None:
            super().__init__(x, yy, lik)
            self.mean_module = gpytorch.means.ZeroMean()
            self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=X.shape[1]))

        def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    model = Model(X, y, lik).double()
    model.covar_module.base_kernel.lengthscale = ls
    model.covar_module.outputscale = torch.tensor(sf**2, dtype=torch.float64)  # variance
    lik.noise = torch.tensor(sn**2, dtype=torch.float64)  # variance
    model.eval()
    lik.eval()
    t_f, t_fp = [], []
    with torch.no_grad():
        model(x_new[:1])  # builds the prediction caches (required before get_fantasy_model)
        for r in range(reps):
            t0 = time.perf_counter()
            fm = model.get_fantasy_model(x_new[r : r + 1], y_new[r : r + 1])
            t1 = time.perf_counter()
            _ = fm(x_new[r + 1 : r + 2]).mean
            t2 = time.perf_counter()
            t_f.append((t1 - t0) * 1e6)
            t_fp.append((t2 - t0) * 1e6)
    return float(np.median(t_f)), float(np.median(t_fp))


def fit_hyp(X: torch.Tensor, Y: torch.Tensor, seed: int, n: int = 300) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact-GP LML fit (L-BFGS) on ``n`` random samples of a stream: (lengthscale, sf, sn)."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(X.shape[0], generator=g)[:n]
    gp = ExactGP(X.shape[1], Y.shape[1], noise_std=0.1)
    gp.kernel.set_hyperparameters(lengthscale=X.std(0).clamp_min(1e-3), signal_std=Y.std(0))
    gp.set_data(X[idx], Y[idx])
    fit_hyperparameters(gp, "lbfgs", steps=30)
    return gp.kernel.lengthscale.detach().clone(), gp.kernel.signal_std.detach().clone(), gp.noise_std.detach().clone()


def _se(A: np.ndarray, B: np.ndarray, ls: np.ndarray, sf2: float) -> np.ndarray:
    U, V = A / ls, B / ls
    D = (U * U).sum(1)[:, None] + (V * V).sum(1)[None, :] - 2.0 * U @ V.T
    return sf2 * np.exp(-0.5 * np.maximum(D, 0.0))


def window_gp_prequential(X: torch.Tensor, Y: torch.Tensor, ls: torch.Tensor, sf: torch.Tensor, sn: torch.Tensor, w: int, start: int) -> np.ndarray:
    """Sliding-window exact GP: the mean at x_k from the ``w`` samples before k (k >= start)."""
    import scipy.linalg as sl

    Xn, Yn = X.numpy(), Y.numpy()
    n, p = Yn.shape
    mu = np.zeros((n - start, p))
    for k in range(start, n):
        lo = max(0, k - w)
        for i in range(p):
            lsi, sf2, sn2 = ls[i].numpy(), float(sf[i]) ** 2, float(sn[i]) ** 2
            K = _se(Xn[lo:k], Xn[lo:k], lsi, sf2)
            K.flat[:: k - lo + 1] += sn2
            c = sl.cho_factor(K, lower=True, check_finite=False)
            mu[k - start, i] = _se(Xn[k : k + 1], Xn[lo:k], lsi, sf2)[0] @ sl.cho_solve(c, Yn[lo:k, i], check_finite=False)
    return mu


def window_gp_predict(X: torch.Tensor, Y: torch.Tensor, ls: torch.Tensor, sf: torch.Tensor, sn: torch.Tensor, Xq: torch.Tensor) -> np.ndarray:
    """Exact GP on the window ``X, Y`` at ``Xq``."""
    out = []
    for i in range(Y.shape[1]):
        lsi, sf2, sn2 = ls[i].numpy(), float(sf[i]) ** 2, float(sn[i]) ** 2
        K = _se(X.numpy(), X.numpy(), lsi, sf2) + sn2 * np.eye(X.shape[0])
        out.append(_se(Xq.numpy(), X.numpy(), lsi, sf2) @ np.linalg.solve(K, Y[:, i].numpy()))
    return np.stack(out, 1)


def loggp_prequential(m: LoGGP, X: torch.Tensor, Y: torch.Tensor, start: int, n_active: list[int] | None = None) -> np.ndarray:
    """Predict at x_k, then update with (x_k, y_k); returns the means for k >= start (and, if
    ``n_active`` is a list, appends the number of leaves with positive weight at each x_k)."""
    rows_x, rows_y = list(X.unbind(0)), list(Y.unbind(0))
    mu = np.zeros((X.shape[0] - start, Y.shape[1]))
    for k in range(X.shape[0]):
        if k >= start:
            mu[k - start] = m.predict(rows_x[k])[0].numpy()
            if n_active is not None:
                n_active.append(len(m.active_leaves(rows_x[k])))
        m.update(rows_x[k], rows_y[k])
    return mu


def nmse_np(mu: np.ndarray, y: torch.Tensor) -> float:
    yy = y.numpy()
    return float((((mu - yy) ** 2).mean(0) / yy.var(0, ddof=1)).mean())


def prequential_section(args: argparse.Namespace, progress: bool) -> dict[str, object]:
    """Prequential (predict-then-update) and held-out accuracy on a stream of another system:
    LoG-GP (benchmark settings and the paper-1 MoE / overlap 0.1 settings) against a
    sliding-window exact GP of N_bar samples, same hyperparameters."""
    gen = MujocoResidualStream(args.preq_system, seed=args.preq_seed)
    n, last = args.preq_n, min(args.preq_last, args.preq_n)
    X, Y = gen.stream(n, rate=args.rate)
    Yc = gen.at(torch.arange(n, dtype=torch.float64) / args.rate)[1]  # noise-free targets
    ls, sf, sn = fit_hyp(X, Y, args.seed)
    Xt, Yt = gen.random(args.n_test, t_max=n / args.rate, seed=args.preq_seed + 1)
    start = n - last
    out: dict[str, object] = {"system": args.preq_system, "seed": args.preq_seed, "n": n, "scored_last": last, "input_dim": gen.input_dim, "outputs": gen.output_dim}
    configs = {"": {"aggregation": args.aggregation, "overlap_ratio": args.overlap, "max_active_leaves": args.max_active_leaves}, "_moe_overlap0.1": {"aggregation": "moe", "overlap_ratio": 0.1}}
    with BlasThreadLimit(1):
        for tag, cfg in configs.items():
            m = LoGGP(gen.input_dim, gen.output_dim, n_bar=args.n_bar, lengthscale=ls, signal_std=sf, noise_std=sn, seed=args.seed, **cfg)  # type: ignore[arg-type]
            t0 = time.perf_counter()
            nact: list[int] = []
            mu = loggp_prequential(m, X, Y, start, nact)
            out["loggp_s" + tag] = time.perf_counter() - t0
            out["prequential_nmse" + tag] = nmse_np(mu, Yc[start:])
            # diagnosis: error where one leaf is active vs where several overlap x_k (eq. (9) mixes)
            na = np.asarray(nact)
            yy = Yc[start:].numpy()
            se = (((mu - yy) ** 2) / yy.var(0, ddof=1)).mean(1)
            out["frac_steps_multi_leaf" + tag] = float((na > 1).mean())
            out["prequential_nmse_one_leaf" + tag] = float(se[na == 1].mean()) if (na == 1).any() else float("nan")
            out["prequential_nmse_multi_leaf" + tag] = float(se[na > 1].mean()) if (na > 1).any() else float("nan")
            out["heldout_nmse" + tag] = nmse_np(m.predict(Xt)[0].numpy(), Yt)
        t0 = time.perf_counter()
        mw = window_gp_prequential(X, Y, ls, sf, sn, args.n_bar, start)
        out["window_gp_s"] = time.perf_counter() - t0
    out["prequential_nmse_window_gp"] = nmse_np(mw, Yc[start:])
    out["heldout_nmse_window_gp"] = nmse_np(window_gp_predict(X[-args.n_bar :], Y[-args.n_bar :], ls, sf, sn, Xt), Yt)
    out["noise_nmse"] = float((gen.noise_std**2 / Yc[start:].var(0)).mean())
    return out


def _min_samples(args: argparse.Namespace) -> int:
    """``--hyper-min-samples``, by default half a full leaf."""
    return int(args.hyper_min_samples) if args.hyper_min_samples is not None else max(2, args.n_bar // 2)


def hyper_kwargs(args: argparse.Namespace, spread: bool = False) -> dict[str, object]:
    """LoGGP keyword arguments of the benchmark's RPROP schedule (``spread``: each step spread
    over two updates)."""
    return {
        "hyper_update": "rprop",
        "adaptation": HyperAdaptation(
            outputs=args.hyper_outputs, every=args.hyper_every, min_samples=_min_samples(args),
            prior_std=args.hyper_prior_std if args.hyper_prior_std > 0 else None, accept=args.hyper_accept, spread=spread,
            learn_noise=bool(args.hyper_learn_noise)),
    }


def _rprop_rows(args: argparse.Namespace, X: torch.Tensor, Y: torch.Tensor, Xt: torch.Tensor, Yt: torch.Tensor,
                base: dict[str, object], timed: bool) -> dict[str, object]:
    """Held-out nMSE of fixed hyperparameters vs the RPROP schedule on one stream, over
    ``--rprop-tree-seeds`` seeds of the tree's Bernoulli draws (paired: both models use the same
    seed).  The tree itself is random (eq. (6)), and with fixed hyperparameters alone the nMSE
    varies by 2-4 % between seeds, so one seed cannot tell a 1 % difference."""
    row: dict[str, object] = {"n": int(X.shape[0]), "input_dim": int(X.shape[1])}
    vals: dict[str, list[float]] = {"fixed": [], "rprop": [], "rprop_spread": []}
    tmax = {"fixed": 0.0, "rprop": 0.0, "rprop_spread": 0.0}
    cmax = dict(tmax)  # the same in thread CPU time (wall - CPU: descheduled by other load)
    with BlasThreadLimit(1):
        for r in range(args.rprop_tree_seeds):
            for tag, kw in (("fixed", {}), ("rprop", hyper_kwargs(args)), ("rprop_spread", hyper_kwargs(args, spread=True))):
                m = LoGGP(X.shape[1], Y.shape[1], **{**base, "seed": int(base["seed"]) + r}, **kw)  # type: ignore[arg-type]
                if timed and r == 0:
                    rows_x, rows_y = list(X.unbind(0)), list(Y.unbind(0))
                    for k in range(X.shape[0]):
                        c0 = time.thread_time_ns()
                        t0 = time.perf_counter_ns()
                        m.update(rows_x[k], rows_y[k])
                        tmax[tag] = max(tmax[tag], (time.perf_counter_ns() - t0) * 1e-3)
                        cmax[tag] = max(cmax[tag], (time.thread_time_ns() - c0) * 1e-3)
                else:
                    m.update(X, Y)
                vals[tag].append(nmse_np(m.predict(Xt)[0].numpy(), Yt))
    ratios = np.asarray(vals["rprop"]) / np.asarray(vals["fixed"])
    row["heldout_nmse_fixed"] = float(np.mean(vals["fixed"]))
    row["heldout_nmse_rprop"] = float(np.mean(vals["rprop"]))
    row["rprop_over_fixed"] = row["heldout_nmse_rprop"] / row["heldout_nmse_fixed"]  # type: ignore[operator]
    row["rprop_over_fixed_per_seed"] = [float(v) for v in ratios]
    # the same schedule with each step spread over two updates (the control-rate setting)
    row["heldout_nmse_rprop_spread"] = float(np.mean(vals["rprop_spread"]))
    row["rprop_spread_over_fixed"] = row["heldout_nmse_rprop_spread"] / row["heldout_nmse_fixed"]  # type: ignore[operator]
    row["rprop_spread_over_fixed_per_seed"] = [float(v) for v in np.asarray(vals["rprop_spread"]) / np.asarray(vals["fixed"])]
    row["tree_seeds"] = args.rprop_tree_seeds
    if timed:
        row["update_us_max_fixed"], row["update_us_max_rprop"] = tmax["fixed"], tmax["rprop"]
        row["update_us_max_rprop_spread"] = tmax["rprop_spread"]
        for tag, v in cmax.items():
            row[f"cpu_us_update_max_{tag}"] = v
    return row


def rprop_section(args: argparse.Namespace) -> dict[str, object]:
    """Held-out nMSE with fixed hyperparameters vs the benchmark's RPROP schedule, one row per
    stream (``--rprop-systems``, seed ``--rprop-seed``, ``--rprop-n`` samples): same fitted
    initial values, same settings otherwise, averaged over ``--rprop-tree-seeds`` tree seeds
    (paired).  A system is a MuJoCo model of :class:`MujocoResidualStream` or ``two_link_7d``, the
    benchmark's own kind of stream (:class:`TwoLinkResidualStream`, held-out points drawn with
    seed + 2 as for its own stream).  Also the longest single update of each run's first seed
    (capacity growth included: no slots are preallocated)."""
    rows: dict[str, dict[str, object]] = {}
    for system in args.rprop_systems.split(","):
        own = system == "two_link_7d"
        gen = TwoLinkResidualStream(seed=args.rprop_seed) if own else MujocoResidualStream(system, seed=args.rprop_seed)
        n = args.rprop_n
        X, Y = gen.stream(n, rate=args.rate)
        ls, sf, sn = fit_hyp(X, Y, args.seed)
        Xt, Yt = gen.random(args.n_test, t_max=n / args.rate, seed=args.rprop_seed + (2 if own else 1))
        base = {"n_bar": args.n_bar, "overlap_ratio": args.overlap, "aggregation": args.aggregation, "lengthscale": ls, "signal_std": sf, "noise_std": sn, "seed": args.seed, "max_active_leaves": args.max_active_leaves}
        rows[system] = {"seed": args.rprop_seed, **_rprop_rows(args, X, Y, Xt, Yt, base, timed=True)}
    return {"streams": rows}


def cliff_section(args: argparse.Namespace) -> dict[str, object]:
    """Latency cliffs: a monotone input (time, 40k samples) and many samples at one point."""
    out: dict[str, object] = {}
    n = args.monotone_n
    t = (torch.arange(n, dtype=torch.float64) / args.rate)[:, None]
    Xm = torch.cat([t, torch.sin(0.7 * t)], 1)
    Ym = torch.sin(t) * torch.cos(0.3 * t)
    with BlasThreadLimit(1):
        for tag, bal in (("", True), ("_unbalanced", False)):
            m = LoGGP(2, 1, n_bar=args.n_bar, overlap_ratio=args.overlap, lengthscale=[1.0, 0.5], noise_std=0.05, balance=bal)
            rows_x, rows_y = list(Xm.unbind(0)), list(Ym.unbind(0))
            tu = np.empty(n)
            for k in range(n):
                t0 = time.perf_counter_ns()
                m.update(rows_x[k], rows_y[k])
                tu[k] = (time.perf_counter_ns() - t0) * 1e-3
            out["tree_depth_monotone_40k" + tag] = max(m.leaf_depths().values())
            out["update_us_median_monotone_40k" + tag] = float(np.median(tu))
            out["leaves_monotone_40k" + tag] = m.num_leaves
        x0 = torch.tensor([0.3, -0.2], dtype=torch.float64)
        Yd = 1.0 + 0.1 * torch.randn(args.dense_n, 1, generator=torch.Generator().manual_seed(args.seed), dtype=torch.float64)
        for tag, k_max in (("", 16), ("_all_leaves", None)):
            md = LoGGP(2, 1, n_bar=args.n_bar, overlap_ratio=args.overlap, noise_std=0.1, max_active_leaves=k_max, seed=args.seed)
            md.update(x0.expand(args.dense_n, 2), Yd)
            ts = []
            for _ in range(20):
                t0 = time.perf_counter()
                md.predict(x0)
                ts.append((time.perf_counter() - t0) * 1e3)
            out["max_predict_ms_dense_point" + tag] = float(max(ts))
            out["median_predict_ms_dense_point" + tag] = float(np.median(ts))
            if not tag:
                out["active_leaves_dense_point"] = len(md.active_leaves(x0))
                mu_c = float(md.predict(x0)[0])
                out["dense_point_mean_jump_1e-9"] = max(abs(float(md.predict(x0 + e)[0]) - mu_c) for e in (1e-9, -1e-9))
    return out


def reference_op_us(reps: int = 200) -> float:
    """Fixed reference measured in the same run: median wall time of a 100 x 100 Cholesky
    (numpy, one BLAS thread) [us] -- divide timings by it to compare runs on a shared machine."""
    A = np.random.default_rng(0).standard_normal((100, 100))
    K = A @ A.T + 100 * np.eye(100)
    ts = []
    with BlasThreadLimit(1):
        for _ in range(reps):
            t0 = time.perf_counter_ns()
            np.linalg.cholesky(K)
            ts.append((time.perf_counter_ns() - t0) * 1e-3)
    return float(np.median(ts))


def main(argv: list[str] | None = None) -> dict[str, object]:
    ap = build_parser()
    args = ap.parse_args(argv)
    prog = not args.no_progress
    if args.only is not None:
        part = {"prequential": prequential_section, "cliffs": lambda a, _p: cliff_section(a), "rprop": lambda a, _p: rprop_section(a)}[args.only](args, prog)
        part = {"bench": "loggp", "section": args.only, **part, "load_avg_1min": float(os.getloadavg()[0])}
        for k, v in part.items():
            print(f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |")
        print(json.dumps(part))
        return part
    torch.manual_seed(args.seed)
    gen = TwoLinkResidualStream(seed=args.seed)
    X, Y = gen.stream(args.n, rate=args.rate)
    t_max = args.n / args.rate
    Xt, Yt = gen.random(args.n_test, t_max=t_max, seed=args.seed + 1)

    # hyperparameters: exact-GP LML fit on 300 random stream samples
    g = torch.Generator().manual_seed(args.seed)
    idx = torch.randperm(args.n, generator=g)
    t0 = time.perf_counter()
    hp_gp = ExactGP(7, 2, noise_std=0.1)
    hp_gp.kernel.set_hyperparameters(lengthscale=X.std(0).clamp_min(1e-3), signal_std=Y.std(0))
    hp_gp.set_data(X[idx[:300]], Y[idx[:300]])
    fit_hyperparameters(hp_gp, "lbfgs", steps=30)
    t_hp = time.perf_counter() - t0
    ls = hp_gp.kernel.lengthscale.detach().clone()
    sf = hp_gp.kernel.signal_std.detach().clone()
    sn = hp_gp.noise_std.detach().clone()

    kw = {"n_bar": args.n_bar, "overlap_ratio": args.overlap, "lengthscale": ls, "signal_std": sf, "noise_std": sn, "seed": args.seed, "aggregation": args.aggregation, "max_active_leaves": args.max_active_leaves}
    # no preallocation: the capacity grows incrementally (a few slots copied per update)
    hkw = hyper_kwargs(args)
    ref_us_start = reference_op_us()
    blas1 = BlasThreadLimit(1)  # small-matrix BLAS on one thread for the LoG-GP loops
    with blas1:
        m = LoGGP(7, 2, **kw)  # type: ignore[arg-type]
        tp, tu = stream_loop(m, X, Y, prog, "loggp")
        w = 1000
        at_1k = float(tu[500 : 500 + w].mean()) if args.n >= 1500 else float(tu.mean())
        at_n = float(tu[-w:].mean())
        mu_cfg, _ = m.predict(Xt)
        mu_moe, _ = m.predict(Xt, aggregation="moe")
        mu_gpoe, _ = m.predict(Xt, aggregation="gpoe")
        t0 = time.perf_counter()
        m.predict(Xt)
        t_batch = (time.perf_counter() - t0) * 1e6 / args.n_test
        # clustered queries (a 10 s window of the trajectory, as in the active-model sampling
        # around a reference of paper 3 Algorithm 1, or a plot of one motion)
        t_w = max(t_max - 10.0, 0.0)
        Xw = gen.at(t_w + torch.rand(args.n_test, generator=torch.Generator().manual_seed(9), dtype=torch.float64) * min(10.0, t_max))[0]
        t0 = time.perf_counter()
        m.predict(Xw)
        t_batch_w = (time.perf_counter() - t0) * 1e6 / args.n_test
        n_hyp = min(args.n_hyp, args.n)
        mh = LoGGP(7, 2, **kw, **hkw)  # type: ignore[arg-type]
        tph, tuh = stream_loop(mh, X[:n_hyp], Y[:n_hyp], prog, "loggp+rprop")
        Xt_h, Yt_h = gen.random(args.n_test, t_max=n_hyp / args.rate, seed=args.seed + 2)
        nmse_hyp = nmse(mh.predict(Xt_h)[0], Yt_h)
        # the same schedule with each step spread over two updates (adaptation.spread)
        mhs = LoGGP(7, 2, **kw, **hyper_kwargs(args, spread=True))  # type: ignore[arg-type]
        tphs, tuhs = stream_loop(mhs, X[:n_hyp], Y[:n_hyp], prog, "loggp+rprop spread")
        nmse_hyp_spread = nmse(mhs.predict(Xt_h)[0], Yt_h)
        kw1 = dict(kw, lengthscale=ls[0], signal_std=sf[0], noise_std=sn[0])
        m1 = LoGGP(7, 1, **kw1, **hkw)  # type: ignore[arg-type]
        tph1, tuh1 = stream_loop(m1, X[:n_hyp], Y[:n_hyp, :1], prog, "loggp+rprop 1 output")
        m_fix_h = LoGGP(7, 2, **kw)  # type: ignore[arg-type]
        m_fix_h.update(X[:n_hyp], Y[:n_hyp])
        nmse_fix_h = nmse(m_fix_h.predict(Xt_h)[0], Yt_h)
        # more rounds of the three loops on the same n_hyp samples (fresh models, same results),
        # in rotated order: the tick p99 of one 20k-sample loop moves with the machine's state
        # over those seconds, the median over rounds much less
        rounds: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"rprop": [(tph, tuh)], "spread": [(tphs, tuhs)], "fixed": []}
        cfgs = {"rprop": hkw, "spread": hyper_kwargs(args, spread=True), "fixed": {}}
        order = ["fixed", "rprop", "spread"]
        for r in range(max(1, args.tick_repeats)):
            for tag in order[r % 3 :] + order[: r % 3]:
                if r == 0 and tag != "fixed":
                    continue  # round 1's RPROP and spread loops are the ones above
                mr = LoGGP(7, 2, **kw, **cfgs[tag])  # type: ignore[arg-type]
                rounds[tag].append(stream_loop(mr, X[:n_hyp], Y[:n_hyp], prog, f"round {r + 1} {tag}"))
    p99r = {tag: [float(np.percentile(a + b, 99)) for a, b in v] for tag, v in rounds.items()}
    # the same comparison averaged over tree seeds (the timed models above are seed args.seed)
    own_row = _rprop_rows(args, X[:n_hyp], Y[:n_hyp], Xt_h, Yt_h, kw, timed=False)

    # exact GP on a random subset (peer, same hyperparameters)
    ns = min(args.exact_subset, args.n)
    t0 = time.perf_counter()
    gp = ExactGP(7, 2, noise_std=sn)
    gp.kernel.set_hyperparameters(ls, sf)
    gp.set_data(X[idx[:ns]], Y[idx[:ns]])
    mu_ex, _ = gp.predict(Xt)
    t_exact = time.perf_counter() - t0
    # same-data check: LoG-GP and exact GP on the first n_same stream samples
    n_same = min(2000, args.n)
    with blas1:
        m_same = LoGGP(7, 2, **kw)  # type: ignore[arg-type]
        m_same.update(X[:n_same], Y[:n_same])
    gp_same2 = ExactGP(7, 2, noise_std=sn)
    gp_same2.kernel.set_hyperparameters(ls, sf)
    gp_same2.set_data(X[:n_same], Y[:n_same])
    Xs_t, Ys_t = gen.random(args.n_test, t_max=n_same / args.rate, seed=args.seed + 3)
    Xs_tn, Ys_tn = gen.random(args.n_test, t_max=n_same / args.rate, seed=args.seed + 3, noisy=True)
    same = {
        "n": n_same,
        "loggp_moe": nmse(m_same.predict(Xs_t)[0], Ys_t),
        "loggp_gpoe": nmse(m_same.predict(Xs_t, aggregation="gpoe")[0], Ys_t),
        "exact": nmse(gp_same2.predict(Xs_t)[0], Ys_t),
        "loggp_moe_noisy": nmse(m_same.predict(Xs_tn)[0], Ys_tn),
        "loggp_gpoe_noisy": nmse(m_same.predict(Xs_tn, aggregation="gpoe")[0], Ys_tn),
        "exact_noisy": nmse(gp_same2.predict(Xs_tn)[0], Ys_tn),
    }

    fant = (float("nan"), float("nan"))
    if args.fantasy_n > 0:
        nf = min(args.fantasy_n, args.n)
        xf = X[idx[nf : nf + args.fantasy_reps + 1]]
        yf = Y[idx[nf : nf + args.fantasy_reps + 1], 0]
        fant = gpytorch_fantasy(X[idx[:nf]], Y[idx[:nf], 0].contiguous(), ls[0], float(sf[0]), float(sn[0]), xf, yf, args.fantasy_reps)

    res: dict[str, object] = {
        "bench": "loggp",
        "n": args.n,
        "n_bar": args.n_bar,
        "outputs": 2,
        "input_dim": 7,
        "update_us_mean": float(tu.mean()),
        "update_us_p99": float(np.percentile(tu, 99)),
        "update_us_max": float(tu.max()),
        "update_us_mean_hyp": float(tuh.mean()),
        "update_us_p99_hyp": float(np.percentile(tuh, 99)),
        "update_us_max_hyp": float(tuh.max()),
        "cpu_us_update_max": float(CPU["loggp"][1].max()),
        "gc_us_in_longest_update": float(GC["loggp"][int(np.argmax(tu))]),
        "gc_us_in_longest_update_hyp": float(GC["loggp+rprop"][int(np.argmax(tuh))]),
        "cpu_us_update_max_hyp_without_gc": float((CPU["loggp+rprop"][1] - GC["loggp+rprop"]).max()),
        "cpu_us_update_max_without_gc": float((CPU["loggp"][1] - GC["loggp"]).max()),
        "gc_us_in_longest_update_hyp_spread": float(GC["loggp+rprop spread"][int(np.argmax(tuhs))]),
        "gc_us_max_in_an_update": float(max(GC["loggp"].max(), GC["loggp+rprop"].max(), GC["loggp+rprop spread"].max())),
        "cpu_us_update_max_hyp": float(CPU["loggp+rprop"][1].max()),
        "cpu_us_update_p99_hyp": float(np.percentile(CPU["loggp+rprop"][1], 99)),
        "tick_us_p99_hyp": float(np.median(p99r["rprop"])),
        "tick_us_p99_hyp_spread": float(np.median(p99r["spread"])),
        "tick_us_p99_fixed_at_n_hyp": float(np.median(p99r["fixed"])),
        "tick_us_p99_rounds": {"rprop": p99r["rprop"], "rprop_spread": p99r["spread"], "fixed": p99r["fixed"]},
        "update_us_max_rounds": {tag: max(float(b.max()) for _, b in v) for tag, v in rounds.items()},
        "update_us_max_hyp_spread": float(tuhs.max()),
        "cpu_us_tick_p99_hyp_spread": float(np.percentile(CPU["loggp+rprop spread"][0] + CPU["loggp+rprop spread"][1], 99)),
        "cpu_us_update_max_hyp_spread": float(CPU["loggp+rprop spread"][1].max()),
        "tick_us_p99_fixed": float(np.percentile(tp + tu, 99)),
        "cpu_us_tick_p99_fixed": float(np.percentile(CPU["loggp"][0] + CPU["loggp"][1], 99)),
        "update_us_mean_hyp_1out": float(tuh1.mean()),
        "update_us_p99_hyp_1out": float(np.percentile(tuh1, 99)),
        "tick_us_p99_hyp_1out": float(np.percentile(tph1 + tuh1, 99)),
        "cpu_us_update_mean": float(CPU["loggp"][1].mean()),
        "cpu_us_update_p99": float(np.percentile(CPU["loggp"][1], 99)),
        "cpu_us_predict_mean": float(CPU["loggp"][0].mean()),
        "cpu_us_predict_p99": float(np.percentile(CPU["loggp"][0], 99)),
        "cpu_us_update_mean_hyp": float(CPU["loggp+rprop"][1].mean()),
        "cpu_us_tick_p99_hyp": float(np.percentile(CPU["loggp+rprop"][0] + CPU["loggp+rprop"][1], 99)),
        "cpu_us_update_mean_hyp_1out": float(CPU["loggp+rprop 1 output"][1].mean()),
        "cpu_us_tick_p99_hyp_1out": float(np.percentile(CPU["loggp+rprop 1 output"][0] + CPU["loggp+rprop 1 output"][1], 99)),
        "cpu_us_update_mean_at_1k": float(CPU["loggp"][1][500 : 500 + w].mean()),
        "cpu_us_update_mean_at_n": float(CPU["loggp"][1][-w:].mean()),
        "update_us_median_at_1k": float(np.median(tu[500 : 500 + w])),
        "update_us_median_at_n": float(np.median(tu[-w:])),
        "load_avg_1min": float(os.getloadavg()[0]),
        "n_hyp": n_hyp,
        "predict_us_mean": float(tp.mean()),
        "predict_us_p99": float(np.percentile(tp, 99)),
        "predict_batch_us_per_point": t_batch,
        "predict_batch_us_per_point_window": t_batch_w,
        "update_us_mean_at_1k": at_1k,
        "update_us_mean_at_n": at_n,
        "flatness_ratio": at_n / at_1k,
        "flatness_ratio_cpu": float(CPU["loggp"][1][-w:].mean() / CPU["loggp"][1][500 : 500 + w].mean()),
        "nmse": nmse(mu_cfg, Yt),
        "nmse_moe": nmse(mu_moe, Yt),
        "nmse_gpoe": nmse(mu_gpoe, Yt),
        "nmse_exact_gp_subset": nmse(mu_ex, Yt),
        "exact_gp_subset_n": ns,
        "exact_gp_subset_s": t_exact,
        "nmse_hyp_at_n_hyp": nmse_hyp,
        "nmse_fixed_at_n_hyp": nmse_fix_h,
        "nmse_hyp_spread_at_n_hyp": nmse_hyp_spread,
        "same_data": same,
        "gpytorch_fantasy_update_us_at_5k": fant[0],
        "gpytorch_fantasy_update_predict_us_at_5k": fant[1],
        "bytes_per_sample": buffer_bytes(m) / m.num_samples,
        "leaves": m.num_leaves,
        "hyperparameter_fit_s": t_hp,
    }

    rp = rprop_section(args)
    res["rprop_streams"] = rp["streams"]
    res["rprop_own_stream"] = own_row
    res["rprop_over_fixed_max"] = max([float(own_row["rprop_over_fixed"])] + [float(r["rprop_over_fixed"]) for r in rp["streams"].values()])  # type: ignore[union-attr, arg-type]
    res["rprop_no_worse_all_streams"] = bool(res["rprop_over_fixed_max"] <= 1.0)  # type: ignore[operator]
    res["rprop_spread_over_fixed_max"] = max([float(own_row["rprop_spread_over_fixed"])] + [float(r["rprop_spread_over_fixed"]) for r in rp["streams"].values()])  # type: ignore[union-attr, arg-type]
    res["rprop_spread_no_worse_all_streams"] = bool(res["rprop_spread_over_fixed_max"] <= 1.0)  # type: ignore[operator]
    res["cpu_us_update_max_all_streams"] = max([float(v[1].max()) for v in CPU.values()] + [float(r[f"cpu_us_update_max_{k}"]) for r in rp["streams"].values() for k in ("fixed", "rprop", "rprop_spread")])  # type: ignore[union-attr]
    res["update_us_max_all_streams"] = max([float(tu.max())] + list(res["update_us_max_rounds"].values()) + [float(r[k]) for r in rp["streams"].values() for k in ("update_us_max_fixed", "update_us_max_rprop", "update_us_max_rprop_spread")])  # type: ignore[union-attr]
    res["capacity_final"] = {"fixed": m.capacity, "rprop": mh.capacity}
    pq = prequential_section(args, prog)
    for k in ("prequential_nmse", "prequential_nmse_window_gp", "heldout_nmse_window_gp"):
        res[k] = pq[k]
    res["heldout_nmse_prequential_stream"] = pq["heldout_nmse"]
    res["prequential"] = pq
    res.update(cliff_section(args))
    ref_us_end = reference_op_us()
    res["ref_cholesky100_us"] = 0.5 * (ref_us_start + ref_us_end)
    res["tick_p99_hyp_over_ref"] = res["tick_us_p99_hyp"] / res["ref_cholesky100_us"]  # type: ignore[operator]
    res["update_mean_over_ref"] = res["update_us_mean"] / res["ref_cholesky100_us"]  # type: ignore[operator]
    res["settings"] = {"aggregation": args.aggregation, "overlap": args.overlap, "hyper_outputs": args.hyper_outputs, "hyper_every": args.hyper_every, "hyper_min_samples": _min_samples(args), "hyper_prior_std": args.hyper_prior_std, "hyper_accept": args.hyper_accept, "hyper_learn_noise": bool(args.hyper_learn_noise), "max_active_leaves": args.max_active_leaves}
    res["threads"] = {"blas": 1, "torch": torch.get_num_threads()}
    res["load_avg_1min_end"] = float(os.getloadavg()[0])

    if args.long:
        with blas1:
            ml = LoGGP(7, 2, **kw)  # type: ignore[arg-type]
            chunk = 100_000
            rows = []
            rss0 = rss_mib()
            for c in range(math.ceil(args.long_n / chunk)):
                Xc, Yc = gen.stream(min(chunk, args.long_n - c * chunk), rate=args.rate, t0=c * chunk / args.rate)
                tpc, tuc = stream_loop(ml, Xc, Yc, prog, f"long {c + 1}")
                cpc, cuc = CPU[f"long {c + 1}"]
                rows.append(
                    {
                        "n": ml.num_samples,
                        "update_us_mean": float(tuc.mean()),
                        "update_us_median": float(np.median(tuc)),
                        "update_us_p99": float(np.percentile(tuc, 99)),
                        "predict_us_mean": float(tpc.mean()),
                        "cpu_us_update_mean": float(cuc.mean()),
                        "cpu_us_predict_mean": float(cpc.mean()),
                        "active_leaves_mean": float(np.mean([len(ml.active_leaves(x)) for x in Xc[::500]])),
                        "depth_mean": float(np.mean(list(ml.leaf_depths().values())[::50])),
                        "bytes_per_sample": buffer_bytes(ml) / ml.num_samples,
                        "rss_mib": rss_mib() - rss0,
                        "leaves": ml.num_leaves,
                    }
                )
            Xl, Yl = gen.random(args.n_test, t_max=args.long_n / args.rate, seed=args.seed + 4)
            res["long"] = {"windows": rows, "nmse": nmse(ml.predict(Xl)[0], Yl)}

    print("| quantity | value |")
    print("|---|---|")
    for k, v in res.items():
        if isinstance(v, (dict, list)):
            continue
        print(f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |")
    print(f"\nload average (1, 5, 15 min) at the end: {os.getloadavg()}")
    print("\nprequential (predict at x_k, then update), stream of another system:")
    for k, v in pq.items():
        print(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
    print(f"\nheld-out nMSE, fixed hyperparameters vs RPROP, mean over {args.rprop_tree_seeds} tree seeds (paired):")
    print("| stream | fixed | RPROP | RPROP / fixed | RPROP spread / fixed | longest update fixed / RPROP / spread [us] |")
    print("|---|---|---|---|---|---|")
    print(f"| two-link 7-D (benchmark stream, {n_hyp}) | {own_row['heldout_nmse_fixed']:.3e} | {own_row['heldout_nmse_rprop']:.3e} | {own_row['rprop_over_fixed']:.3f} "
          f"| {own_row['rprop_spread_over_fixed']:.3f} | |")
    for k, r in rp["streams"].items():  # type: ignore[union-attr]
        print(f"| {k} seed {r['seed']} ({r['n']}) | {r['heldout_nmse_fixed']:.3e} | {r['heldout_nmse_rprop']:.3e} | {r['rprop_over_fixed']:.3f} | {r['rprop_spread_over_fixed']:.3f} "
              f"| {r['update_us_max_fixed']:.0f} / {r['update_us_max_rprop']:.0f} / {r['update_us_max_rprop_spread']:.0f} |")
    print("\nsame data (held-out noise-free / noisy targets):")
    for k, v in same.items():
        print(f"  {k}: {v:.4g}")
    if "long" in res:
        print("\n| n | update mean / median / p99 us (wall) | update CPU us | predict wall / CPU us | active leaves | depth | bytes/sample | RSS growth MiB | leaves |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in res["long"]["windows"]:  # type: ignore[index]
            print(
                f"| {r['n']} | {r['update_us_mean']:.1f} / {r['update_us_median']:.1f} / {r['update_us_p99']:.1f} | {r['cpu_us_update_mean']:.1f} "
                f"| {r['predict_us_mean']:.1f} / {r['cpu_us_predict_mean']:.1f} | {r['active_leaves_mean']:.2f} | {r['depth_mean']:.1f} "
                f"| {r['bytes_per_sample']:.0f} | {r['rss_mib']:.0f} | {r['leaves']} |"
            )
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
