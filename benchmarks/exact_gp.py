"""Exact GP benchmark: rehyb_torch.gp vs GPyTorch on the same data, same optimiser, same steps.

Default: n = 2000 training points in d = 7 dimensions (smooth synthetic function + noise), 30 Adam
steps (lr 0.05) from identical initial hyperparameters, prediction (mean + latent variance) on
1000 fresh test points per repetition. GPyTorch runs in two modes: exact Cholesky
(``max_cholesky_size(10**9)``, the same maths as ours; reported as ``gpytorch_*``) and its default
settings (CG / Lanczos above 800 points; reported as ``gpytorch_default_*``). Accuracy: GPyTorch
(Cholesky mode) is loaded with our fitted hyperparameters and its posterior mean and variance are
compared with ours.

scikit-learn's ``GaussianProcessRegressor`` runs with the kernel fixed at our fitted hyperparameters
(``optimizer=None``): its ``fit`` is one factorisation, compared with our ``set_data``, and both
predict mean and standard deviation (and must agree).

Every library runs once per thread count (default 1 and 2, side by side; torch intra-op threads
and the OpenBLAS pools of numpy/scipy set to it); the table reports the count and the 1-minute load
average. Wall-clock and process CPU times are both reported: on a shared machine the CPU time (one
thread) is the less load-sensitive measure. Ends stdout with one JSON line
``{"bench": "exact_gp", ...}`` (top-level numbers from the first thread count, all in ``by_threads``).

    python benchmarks/exact_gp.py [--n 2000] [--d 7] [--steps 30] [--threads 1 2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--d", type=int, default=7)
    ap.add_argument("--steps", type=int, default=30, help="Adam steps for both libraries")
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--m", type=int, default=1000, help="test points per prediction call")
    ap.add_argument("--reps", type=int, default=3, help="prediction calls (first one is warm-up)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                    help="thread counts run side by side (torch intra-op and OpenBLAS, all libraries)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-gpytorch-default", action="store_true", help="skip GPyTorch's default CG mode")
    return ap


if __name__ == "__main__":
    build_parser().parse_args()  # answers --help (and rejects bad arguments) before the heavy imports below

import torch

from rehyb_torch.gp import ExactGP, fit_hyperparameters

D64 = torch.float64


def make_data(n: int, d: int, m: int, reps: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(d, generator=g, dtype=D64) / math.sqrt(d)
    relevance = torch.linspace(1.5, 0.1, d, dtype=D64)

    def f(x: torch.Tensor) -> torch.Tensor:
        return torch.sin(2.0 * x @ w) + 0.5 * torch.cos((x * relevance).sum(-1)) + 0.3 * x[:, 0] * x[:, 1]

    X = torch.rand(n, d, generator=g, dtype=D64) * 4 - 2
    y = f(X) + 0.1 * torch.randn(n, generator=g, dtype=D64)
    tests = [torch.rand(m, d, generator=g, dtype=D64) * 4 - 2 for _ in range(reps)]
    return X, y, tests, f


def ours_fit(X, y, steps, lr):
    gp = ExactGP(X.shape[1], 1, noise_std=0.1)
    gp.kernel.lengthscale = 1.0
    gp.kernel.signal_std = 1.0
    t0, c0 = time.perf_counter(), time.process_time()
    gp.set_data(X, y)
    res = fit_hyperparameters(gp, method="adam", steps=steps, lr=lr)
    return gp, time.perf_counter() - t0, time.process_time() - c0, res.best_lml


def gpytorch_model(X, y):
    import gpytorch

    class Model(gpytorch.models.ExactGP):
        def __init__(self, x, t, lik):
            super().__init__(x, t, lik)
            self.mean_module = gpytorch.means.ZeroMean()
            self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[1]))

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    model = Model(X, y, lik).double()
    model.covar_module.base_kernel.lengthscale = torch.ones(X.shape[1], dtype=D64)
    model.covar_module.outputscale = torch.tensor(1.0, dtype=D64)  # sigma_f^2
    lik.noise = torch.tensor(0.01, dtype=D64)  # sigma_on^2
    return model, lik


def gpytorch_fit(X, y, steps, lr, exact: bool, seed: int = 0):
    import gpytorch

    model, lik = gpytorch_model(X, y)
    ctx = gpytorch.settings.max_cholesky_size(10**9) if exact else gpytorch.settings.max_cholesky_size(800)
    torch.manual_seed(seed)  # GPyTorch's default mode draws random probe vectors from the global RNG
    t0, c0 = time.perf_counter(), time.process_time()
    with ctx:
        model.train(), lik.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
        opt = torch.optim.Adam(model.parameters(), lr=lr)
        for _ in range(steps):
            opt.zero_grad()
            loss = -mll(model(X), y)
            loss.backward()
            opt.step()
        with torch.no_grad():
            lml = (mll(model(X), y) * X.shape[0]).item()
    return model, lik, time.perf_counter() - t0, time.process_time() - c0, lml


def time_ours_predict(gp, tests):
    gp.predict(tests[0])  # warm-up (cache already built by the fit)
    t0, c0 = time.perf_counter(), time.process_time()
    for Xs in tests[1:]:
        gp.predict(Xs)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    m = sum(t.shape[0] for t in tests[1:])
    return dt / m * 1e6, dc / m * 1e6


def time_ours_predict_mean(gp, tests):
    gp.predict_mean(tests[0])
    t0 = time.perf_counter()
    for Xs in tests[1:]:
        gp.predict_mean(Xs)
    return (time.perf_counter() - t0) / sum(t.shape[0] for t in tests[1:]) * 1e6


def time_gpytorch_predict_mean(model, lik, tests):
    import gpytorch

    model.eval(), lik.eval()
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**9):
        _ = model(tests[0]).mean
        t0 = time.perf_counter()
        for Xs in tests[1:]:
            _ = model(Xs).mean  # GPyTorch evaluates the covariance lazily: mean only
        dt = time.perf_counter() - t0
    return dt / sum(t.shape[0] for t in tests[1:]) * 1e6


def time_gpytorch_predict(model, lik, tests, exact: bool):
    import gpytorch

    ctx = gpytorch.settings.max_cholesky_size(10**9) if exact else gpytorch.settings.max_cholesky_size(800)
    model.eval(), lik.eval()
    with torch.no_grad(), ctx:
        out = model(tests[0])  # warm-up: builds GPyTorch's prediction caches
        _ = out.mean, out.variance
        t0, c0 = time.perf_counter(), time.process_time()
        for Xs in tests[1:]:
            out = model(Xs)
            _ = out.mean, out.variance
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
    m = sum(t.shape[0] for t in tests[1:])
    return dt / m * 1e6, dc / m * 1e6


def sklearn_fixed(X, y, tests, lengthscale, signal_std, noise_std):
    """scikit-learn GaussianProcessRegressor with the kernel fixed (``optimizer=None``): ``fit`` is one
    Cholesky factorisation, comparable with our ``set_data``; predict returns mean and std."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    Xn, yn = X.numpy(), y.numpy()
    kern = ConstantKernel(signal_std**2, "fixed") * RBF(lengthscale, "fixed")
    gpr = GaussianProcessRegressor(kern, alpha=noise_std**2, optimizer=None, normalize_y=False)
    t0 = time.perf_counter()
    gpr.fit(Xn, yn)
    fit_s = time.perf_counter() - t0
    gpr.predict(tests[0].numpy(), return_std=True)
    t0 = time.perf_counter()
    for Xs in tests[1:]:
        m, sd = gpr.predict(Xs.numpy(), return_std=True)
    pred_us = (time.perf_counter() - t0) / sum(t.shape[0] for t in tests[1:]) * 1e6
    return fit_s, pred_us, m, sd


def ours_fixed(X, y, tests, lengthscale, signal_std, noise_std):
    """Our comparable step: ``set_data`` (one factorisation) + predict (mean and variance)."""
    gp = ExactGP(X.shape[1], 1, noise_std=noise_std)
    gp.kernel.lengthscale = torch.as_tensor(lengthscale, dtype=D64)
    gp.kernel.signal_std = signal_std
    t0 = time.perf_counter()
    gp.set_data(X, y)
    fit_s = time.perf_counter() - t0
    pred_us, _ = time_ours_predict(gp, tests)
    m, v = gp.predict(tests[-1])
    return fit_s, pred_us, m[:, 0].numpy(), v[:, 0].sqrt().numpy()


def run_one(args, threads: int, X, y, tests, f) -> dict:
    import gpytorch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    with threadpool_limits(limits=threads, user_api="blas"):
        load_before = os.getloadavg()[0]
        gp, fit_s, fit_c, lml = ours_fit(X, y, args.steps, args.lr)
        pred_us, pred_c = time_ours_predict(gp, tests)
        mean_us = time_ours_predict_mean(gp, tests)
        gmodel, glik, g_fit_s, g_fit_c, g_lml = gpytorch_fit(X, y, args.steps, args.lr, exact=True, seed=args.seed)
        g_pred_us, g_pred_c = time_gpytorch_predict(gmodel, glik, tests, exact=True)
        g_mean_us = time_gpytorch_predict_mean(gmodel, glik, tests)
        if not args.skip_gpytorch_default:
            dmodel, dlik, d_fit_s, d_fit_c, d_lml = gpytorch_fit(X, y, args.steps, args.lr, exact=False, seed=args.seed)
            d_pred_us, d_pred_c = time_gpytorch_predict(dmodel, dlik, tests, exact=False)
        else:
            d_fit_s = d_fit_c = d_lml = d_pred_us = d_pred_c = None
        # fixed hyperparameters (our fitted ones): one factorisation + predict, ours vs scikit-learn
        ls = gp.kernel.lengthscale.detach()[0].numpy().copy()
        sf, sn = float(gp.kernel.signal_std.detach()[0]), float(gp.noise_std.detach()[0])
        o_fit_s, o_pred_us, o_m, o_sd = ours_fixed(X, y, tests, ls, sf, sn)
        s_fit_s, s_pred_us, s_m, s_sd = sklearn_fixed(X, y, tests, ls, sf, sn)
        load_after = os.getloadavg()[0]

    # accuracy: GPyTorch (exact mode) with our fitted hyperparameters
    cmodel, clik = gpytorch_model(X, y)
    cmodel.covar_module.base_kernel.lengthscale = gp.kernel.lengthscale.detach()[0]
    cmodel.covar_module.outputscale = gp.kernel.signal_std.detach()[0] ** 2
    clik.noise = gp.noise_std.detach()[0] ** 2
    cmodel.eval(), clik.eval()
    Xs = tests[-1]
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**9):
        out = cmodel(Xs)
        g_mean, g_var = out.mean, out.variance
    mean, var = gp.predict(Xs)
    mean_diff = (mean[:, 0].detach() - g_mean).abs().max().item()
    var_diff = (var[:, 0].detach() - g_var).abs().max().item()
    rmse = ((mean[:, 0].detach() - f(Xs)) ** 2).mean().sqrt().item()
    sk_mean_diff = float(abs(o_m - s_m).max())
    sk_std_diff = float(abs(o_sd - s_sd).max())

    rows = [
        ("rehyb_torch.gp (analytic eq. 7)", fit_s, fit_c, pred_us, pred_c, lml),
        ("GPyTorch, Cholesky", g_fit_s, g_fit_c, g_pred_us, g_pred_c, g_lml),
        ("GPyTorch, default (CG/Lanczos)", d_fit_s, d_fit_c, d_pred_us, d_pred_c, d_lml),
    ]
    print(f"--- threads={threads} (torch intra-op and OpenBLAS), 1-min load average {load_before:.2f} -> {load_after:.2f}")
    print(f"{'library':34s} {'fit wall [s]':>12s} {'fit CPU [s]':>11s} {'pred wall [us/pt]':>17s} "
          f"{'pred CPU [us/pt]':>16s} {'final LML':>10s}")
    for name, a, a2, b, b2, c in rows:
        if a is None:
            print(f"{name:34s} {'skipped':>12s}")
            continue
        print(f"{name:34s} {a:12.2f} {a2:11.2f} {b:17.1f} {b2:16.1f} {c:10.2f}")
    print(f"ours/GPyTorch(Cholesky): fit wall {fit_s / g_fit_s:.2f}, CPU {fit_c / g_fit_c:.2f}; "
          f"predict wall {pred_us / g_pred_us:.2f}, CPU {pred_c / g_pred_c:.2f}")
    if d_fit_s is not None:
        print(f"ours/GPyTorch(default): fit wall {fit_s / d_fit_s:.2f}, CPU {fit_c / d_fit_c:.2f}; "
              f"predict wall {pred_us / d_pred_us:.3f}, CPU {pred_c / d_pred_c:.3f}")
    print(f"mean-only prediction [us/pt]: ours {mean_us:.1f}, GPyTorch {g_mean_us:.1f}")
    print(f"fixed kernel, one factorisation + mean/std prediction: ours set_data {o_fit_s:.3f} s, predict {o_pred_us:.1f} us/pt; "
          f"scikit-learn (optimizer=None) fit {s_fit_s:.3f} s, predict {s_pred_us:.1f} us/pt; "
          f"max|mean diff| {sk_mean_diff:.1e}, max|std diff| {sk_std_diff:.1e}")
    print(f"same hyperparameters: max|mean diff| vs GPyTorch = {mean_diff:.2e}, max|var diff| = {var_diff:.2e}; "
          f"test RMSE vs noise-free f = {rmse:.4f}")
    return {
        "threads": threads,
        "fit_s": round(fit_s, 4), "predict_us_per_point": round(pred_us, 3),
        "gpytorch_fit_s": round(g_fit_s, 4), "gpytorch_predict_us_per_point": round(g_pred_us, 3),
        "predict_mean_us_per_point": round(mean_us, 3), "gpytorch_predict_mean_us_per_point": round(g_mean_us, 3),
        "fit_cpu_s": round(fit_c, 4), "predict_cpu_us_per_point": round(pred_c, 3),
        "gpytorch_fit_cpu_s": round(g_fit_c, 4), "gpytorch_predict_cpu_us_per_point": round(g_pred_c, 3),
        "gpytorch_default_fit_cpu_s": None if d_fit_c is None else round(d_fit_c, 4),
        "gpytorch_default_predict_cpu_us_per_point": None if d_pred_c is None else round(d_pred_c, 3),
        "gpytorch_default_fit_s": None if d_fit_s is None else round(d_fit_s, 4),
        "gpytorch_default_predict_us_per_point": None if d_pred_us is None else round(d_pred_us, 3),
        "fixed_set_data_s": round(o_fit_s, 4), "fixed_predict_us_per_point": round(o_pred_us, 3),
        "sklearn_fixed_fit_s": round(s_fit_s, 4), "sklearn_fixed_predict_us_per_point": round(s_pred_us, 3),
        "max_abs_mean_diff_vs_sklearn": sk_mean_diff, "max_abs_std_diff_vs_sklearn": sk_std_diff,
        "max_abs_mean_diff_vs_gpytorch": mean_diff, "max_abs_var_diff_vs_gpytorch": var_diff,
        "final_lml": round(lml, 4), "gpytorch_final_lml": round(g_lml, 4),
        "gpytorch_default_final_lml": None if d_lml is None else round(d_lml, 4), "test_rmse": round(rmse, 6),
        "load_avg_1min_before": round(load_before, 2), "load_avg_1min_after": round(load_after, 2),
    }


def main() -> None:
    ap = build_parser()
    args = ap.parse_args()
    import gpytorch
    import sklearn

    X, y, tests, f = make_data(args.n, args.d, args.m, args.reps, args.seed)
    print(f"exact GP benchmark: n={args.n}, d={args.d}, {args.steps} Adam steps (lr {args.lr}), "
          f"{args.m} test points x {args.reps - 1} timed calls, threads {args.threads}, float64, "
          f"CPUs {sorted(os.sched_getaffinity(0))}, 1-min load average {os.getloadavg()[0]:.2f} (shared machine)")
    # untimed warm-up of every library (one-off import / first-call costs)
    torch.set_num_threads(1)
    ours_fit(X[:50], y[:50], 2, args.lr)
    gpytorch_fit(X[:50], y[:50], 2, args.lr, exact=True)
    gpytorch_fit(X[:900], y[:900], 1, args.lr, exact=False)
    sklearn_fixed(X[:50], y[:50], [t[:10] for t in tests[:2]], [1.0] * args.d, 1.0, 0.1)
    by = {str(t): run_one(args, t, X, y, tests, f) for t in args.threads}
    first = by[str(args.threads[0])]
    if len(args.threads) > 1:
        t1, t2 = str(args.threads[0]), str(args.threads[-1])
        print(f"fit wall {t2}/{t1} threads: ours {by[t2]['fit_s'] / by[t1]['fit_s']:.2f}, GPyTorch (Cholesky) "
              f"{by[t2]['gpytorch_fit_s'] / by[t1]['gpytorch_fit_s']:.2f}, scikit-learn fixed-kernel fit "
              f"{by[t2]['sklearn_fixed_fit_s'] / by[t1]['sklearn_fixed_fit_s']:.2f}")
    out_json = {
        "bench": "exact_gp", "n": args.n, "d": args.d, "steps": args.steps, **first,
        "threads": args.threads, "by_threads": by,
        "gpytorch_version": gpytorch.__version__, "sklearn_version": sklearn.__version__, "torch_version": torch.__version__,
    }
    print(json.dumps(out_json))


if __name__ == "__main__":
    main()
