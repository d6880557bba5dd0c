"""Thread pools under contention: 1 vs 2 threads, idle vs one core kept busy by a second process.

For each condition ("idle": no helper process; "loaded": this script spawns
``python -c 'while True: pass'`` pinned to one CPU of its affinity mask and kills it afterwards) and
each thread count ``t`` in (1, 2) -- set the way a user would, ``torch.set_num_threads(t)`` and
the OpenBLAS pools of numpy/scipy limited to ``t`` -- it times three public paths:

* ``exact_gp_fit_s``: ``ExactGP.set_data`` + ``fit_hyperparameters(method="adam")``, n = 2000,
  d = 7, float64 (the eq. (7) gradient: one Cholesky and one ``cholesky_inverse`` per step);
* ``loggp_tick_us_p99``: LoG-GP predict + update (one RPROP step per update) per sample of a
  7-D stream with 2 outputs, 99th percentile;
* ``lgp_predict_us``: Lagrangian-GP ``predict_torque`` of one state of the two-link arm (minimum over
  5 blocks of the median call).

The library's hot paths choose their own thread count inside ``rehyb_torch.threads.hot_path``
(automatic by default); the table also shows the count they chose. Per condition the blocks run
1, 2, 1, ..., 1 (``--reps`` 2-thread blocks idle, ``--loaded-rounds`` loaded; the median per setting
is reported, ratios and verdicts as in the experiments section, in ``"core_stats"``). The
machine may be shared: the 1-minute load average and the number of other runnable tasks are
printed for every block. ``--forced`` adds one fit with the hot-path count forced to 2 under load
(``rehyb_torch.num_threads(2)``), i.e. the behaviour without the automatic choice.

Experiments section (``"experiments"`` in the JSON): every other public fit / predict / update path
and a short fixed workload of every experiment, timed in *fresh subprocesses* started the way a
user would start them: ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` / ``OPENBLAS_NUM_THREADS`` = ``t``,
``torch.set_num_threads(t)``, and ``--threads t`` for the scripts that have that option
(``train/lasa.py``, ``train/lgp.py``, ``train/networked.py``); the library's hot paths stay
automatic unless ``--hot-path-match`` also sets ``REHYB_TORCH_NUM_THREADS=t``. Paths (sizes in
``SIZES``): exact GP predict (n = 2000, 1000 test points, mean and variance) and one LML + gradient
evaluation; LoG-GP stream of 400 updates (RPROP) and a batch predict of 20000 points; the networked
LoG-GP scheme (tick + predict + observe per sample, local budget, simulated links); Lagrangian-GP fit
(5 L-BFGS steps) and batch torque prediction; the stable GP dynamical system on LASA ``Sshape``
(GP-SSM fit, WSAQF fit, rollouts of up to 300 steps); the FES online stimulation map (update +
predict per sample); the residual learner's predict-then-update step (LoG-GP); an SB3 MLP policy
through ``LoadedPolicy``. Experiments (their ``main(argv)`` in-process, arguments in
``EXPERIMENTS``): ``train/study.py`` (one participant, GP controller, one test run),
``train/fes.py`` (20 s online session), ``train/lasa.py`` (``Sshape``, all three methods, 20 x 20
grid), ``train/networked.py`` (2 s of the low-bandwidth setting), ``train/lgp.py`` (one seed, 1 s
runs, 5 fit steps).

Design of the comparison: one child runs a group of items (the library paths, or the experiments;
``--per-item``: one item). A child's value per library path is the median of ``--calls`` timed
calls after one untimed warm-up; an experiment runs once per child, as a user runs it. Per group,
idle, the children alternate ``1, 2, 1, 2, ..., 1`` (``--rounds`` R two-thread children bracketed
by R + 1 one-thread children), then the same with the busy process (``--loaded-rounds``). Each
2-thread child is compared with the geometric mean of the two 1-thread children around it (a
drift of the machine cancels); the ratio is the exponential of the mean log ratio over the R
brackets, with one-sided 95 % Student-t bounds. The noise floor of an item is the same estimator
on a comparison whose truth is 1 (each inner 1-thread child against its two 1-thread neighbours).
Idle rule "2 threads not slower than 1": upper bound <= 1 + max(``--tolerance`` (0.05), noise
floor - 1), where a margin above 0.10 passes nothing. Verdicts: ``faster`` (upper bound < 1), ``not_slower``, ``slower`` (lower bound above
1 + margin) or ``inconclusive``. A trace child per thread count runs each item once under a torch
dispatch mode that records ``torch.get_num_threads()`` at every aten op; ``same_code_path`` is
true when no op that could use the pool (BLAS / LAPACK, or a non-view output of at least 32768
elements) ran on more than one thread at either count. ``--quick``: smaller sizes, R = 2 idle /
1 loaded, 3 calls per child (verdicts mostly ``inconclusive``: too few rounds for tight bounds).

Ends stdout with one JSON line ``{"bench": "threads", ...}``: the three metrics above (the
issue's keys), ``"worst_ratio_2_over_1_idle"`` / ``"_loaded"`` (those metrics), ``"experiments":
{name: {"1": s, "2": s, "1_loaded": s, "2_loaded": s}}`` (median over children), ``"ratios":
{name: {"idle", "idle_upper", "noise_idle", "verdict_idle", "loaded", "same_code_path"}}``,
``"idle_not_slower_all"`` (every item ``faster`` or ``not_slower``), ``"idle_ratio_upper_ci_max"``,
``"noise_floor_max"``, ``"idle_<verdict>_items"``, ``"same_code_path_items"``,
``"worst_ratio_2_over_1_idle_all"`` / ``"_loaded_all"`` (point estimates over everything),
``"experiments_detail"`` (bounds, per-child sequences, traces, load per child) and ``"loadavg"``
(start and end, 1/5/15 min).

    python benchmarks/threads.py [--quick] [--only NAMES|none] [--no-core] [--rounds 5] [--loaded-rounds 2]
                                 [--calls 4] [--per-item] [--no-trace] [--tolerance 0.05] [--n 2000]
                                 [--steps 5] [--ticks 2000] [--reps 5] [--forced] [--hot-path-match]
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any


def _busy_process(cpu: int) -> subprocess.Popen:
    code = f"import os\nos.sched_setaffinity(0, {{{cpu}}})\nwhile True:\n    pass\n"
    return subprocess.Popen([sys.executable, "-c", code])


def op_table(n: int, reps: int, thread_counts: list[int]) -> dict[str, dict[str, list[float]]]:
    """Median / max [ms] of single LAPACK-backed ops at ``n`` under a pinned busy process."""
    import numpy as np
    import torch

    g = torch.Generator().manual_seed(0)
    X = torch.rand(n, 7, generator=g, dtype=torch.float64)
    K = torch.exp(-0.5 * torch.cdist(X, X) ** 2) + 0.01 * torch.eye(n, dtype=torch.float64)
    L = torch.linalg.cholesky(K)
    b = torch.randn(n, 1, generator=g, dtype=torch.float64)
    eye = torch.eye(n, dtype=torch.float64)

    def trsv2() -> None:
        v = torch.linalg.solve_triangular(L, b, upper=False)
        torch.linalg.solve_triangular(L.mT, v, upper=True)

    def trsm_product() -> None:
        li = torch.linalg.solve_triangular(L, eye, upper=False)
        li.mT @ li

    ops = {
        "cholesky_inverse (potri)": lambda: torch.cholesky_inverse(L),
        "cholesky_solve 1 rhs (potrs)": lambda: torch.cholesky_solve(b, L),
        "2 x solve_triangular 1 rhs (trsv)": trsv2,
        "cholesky (potrf)": lambda: torch.linalg.cholesky(K),
        "solve_triangular(L, I) + product": trsm_product,
    }
    out: dict[str, dict[str, list[float]]] = {}
    proc = _busy_process(max(os.sched_getaffinity(0)))
    try:
        time.sleep(0.5)
        for t in thread_counts:
            torch.set_num_threads(t)
            acc: dict[str, list[float]] = {k: [] for k in ops}
            for _ in range(reps):
                for k, f in ops.items():
                    t0 = time.perf_counter()
                    f()
                    acc[k].append(time.perf_counter() - t0)
            for k, v in acc.items():
                out.setdefault(k, {})[str(t)] = [round(float(np.median(v)) * 1e3, 1), round(max(v) * 1e3, 1)]
    finally:
        proc.kill()
        proc.wait()
    return out


# ---------------------------------------------------------------------------------------------
# "experiments" section: every public fit / predict / update path and every experiment, each timed
# in a fresh subprocess per thread count, idle and with one core busy.
# ---------------------------------------------------------------------------------------------
ROOT = Path(__file__).resolve().parents[1]

# sizes per scale: "default" (the full run), "quick" (--quick), "tiny" (the test). A library path's call is
# kept short (about 0.05-0.5 s on one core) so that every child can time several calls.
SIZES: dict[str, dict[str, int]] = {
    "default": {"n": 2000, "nq": 1000, "lml": 1, "ticks": 400, "nq_loggp": 20000, "net": 400, "lgp_fit": 5,
                "lgp_batch": 1000, "stable_steps": 300, "fes": 200, "res": 200, "sb3": 300},
    "quick": {"n": 1000, "nq": 1000, "lml": 1, "ticks": 300, "nq_loggp": 5000, "net": 300, "lgp_fit": 3,
              "lgp_batch": 300, "stable_steps": 200, "fes": 150, "res": 150, "sb3": 200},
    "tiny": {"n": 200, "nq": 200, "lml": 1, "ticks": 100, "nq_loggp": 200, "net": 100, "lgp_fit": 2,
             "lgp_batch": 20, "stable_steps": 100, "fes": 50, "res": 50, "sb3": 50},
}


def _w_exact_gp(s: dict[str, int], what: str) -> Callable[[], object]:
    import torch

    from rehyb_torch.gp import ExactGP

    g = torch.Generator().manual_seed(0)
    X = torch.rand(s["n"], 7, generator=g, dtype=torch.float64) * 4 - 2
    y = torch.sin(X.sum(-1)) + 0.1 * torch.randn(s["n"], generator=g, dtype=torch.float64)
    Xs = torch.rand(s["nq"], 7, generator=g, dtype=torch.float64) * 4 - 2
    gp = ExactGP(7, 1, noise_std=0.1).set_data(X, y)
    if what == "predict":
        return lambda: gp.predict(Xs)
    return lambda: [gp.lml_and_grad() for _ in range(s["lml"])]


def _loggp_stream(n: int) -> tuple[Any, Any]:
    import torch

    g = torch.Generator().manual_seed(1)
    X = torch.rand(n, 7, generator=g, dtype=torch.float64) * 2 - 1
    Y = torch.stack([torch.sin(3 * X[:, 0]) * X[:, 1], torch.cos(2 * X[:, 2]) + X[:, 3]], -1)
    return X, Y + 0.05 * torch.randn(Y.shape, generator=g, dtype=torch.float64)


def _w_loggp(s: dict[str, int], what: str) -> Callable[[], object]:
    import torch

    from rehyb_torch.loggp import LoGGP

    X, Y = _loggp_stream(s["ticks"])
    Xq = torch.rand(s["nq_loggp"], 7, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 2 - 1

    def make() -> Any:
        return LoGGP(7, 2, n_bar=100, overlap_ratio=0.1, lengthscale=0.5, hyper_update="rprop", seed=0)

    if what == "update":
        def run() -> None:
            m = make()
            for i in range(X.shape[0]):
                m.update(X[i], Y[i])
        return run
    m = make()
    for i in range(X.shape[0]):
        m.update(X[i], Y[i])
    return lambda: m.predict(Xq)


class _Ellipse:
    """Joint-space ellipse reference x_ref(ts [J]) -> [J, 4] = (q, qd) of two joints, period 3 s."""

    def __call__(self, ts: Any) -> Any:
        import torch

        w = 2 * math.pi / 3.0
        ph = ts.to(torch.float64)[:, None] * w + torch.tensor([0.0, math.pi / 2], dtype=torch.float64)
        a = torch.tensor([0.25, 0.2], dtype=torch.float64)
        return torch.cat([torch.tensor([0.4, 0.9], dtype=torch.float64) + a * torch.sin(ph), a * w * torch.cos(ph)], 1)


def _w_networked(s: dict[str, int]) -> Callable[[], object]:
    """Networked LoG-GP scheme (local budget, simulated links): tick + predict + observe per 10 ms sample."""
    import torch

    from rehyb_torch.networked import GPHyper, NetworkConfig, NetworkedLoGGP

    g = torch.Generator().manual_seed(3)
    n = s["net"]
    ref = _Ellipse()
    t = torch.arange(n, dtype=torch.float64) * 0.01
    X = ref(t) + 0.01 * torch.randn(n, 4, generator=g, dtype=torch.float64)
    Y = torch.stack([torch.sin(2 * X[:, 0]) - 0.3 * X[:, 2], torch.cos(X[:, 1]) * X[:, 3]], 1)
    cfg = NetworkConfig(m_bar=max(250, n // 3), bandwidth=2000, delay=0.05, n_bar=25, period=3.0, n_s=200, m_growth=100,
                        seed=1, check_invariants=False)

    def run() -> None:
        m = NetworkedLoGGP(GPHyper((1.0, 1.0, 3.0, 3.0), 1.0, 0.05), 2, cfg, reference=ref, theta_const=0.03, L_ref=1.0)
        for i in range(n):
            ti = float(t[i])
            m.tick(ti)
            m.predict(X[i])
            m.observe(X[i], Y[i], ti)
    return run


def _w_lgp(s: dict[str, int], what: str) -> Callable[[], object]:
    import torch

    from rehyb_torch.lagrangian import LagrangianGP, TwoLinkPrior, make_paper_dataset

    data = make_paper_dataset(torch.Generator().manual_seed(0))

    def model() -> Any:
        m = LagrangianGP.paper_preset(TwoLinkPrior.paper_nominal())
        return m.set_data(data["q"], data["qd"], data["qdd"], data["tau"])

    if what == "fit":
        return lambda: model().fit(steps=s["lgp_fit"])
    m = model()
    g = torch.Generator().manual_seed(4)
    q, qd, qdd = (torch.randn(s["lgp_batch"], 2, generator=g, dtype=torch.float64) for _ in range(3))

    def run() -> None:
        with torch.no_grad():
            for _ in range(5):
                m.predict_torque(q, qd, qdd)
    return run


def _w_stable(s: dict[str, int]) -> Callable[[], object]:
    from rehyb_torch.stable import evaluate_shape

    return lambda: evaluate_shape("Sshape", methods=("wsaqf",), time_grid=False, perturbed=0, max_steps=s["stable_steps"])


def _w_fes_map(s: dict[str, int]) -> Callable[[], object]:
    import torch

    from rehyb_torch.fes import OnlineStimulationMap, RecruitmentCurveMap

    T64 = torch.float64
    I0 = torch.linspace(15.0, 48.0, 12, dtype=T64)
    q0 = torch.linspace(0.1, 1.3, 12, dtype=T64)
    cal = RecruitmentCurveMap().fit(I0, q0, 0.12 * torch.relu(I0 - 25.0) + 0.2, grid=331)
    n = s["fes"]
    g = torch.Generator().manual_seed(5)
    t = torch.linspace(0.0, 40.0, n, dtype=T64)
    q = 0.95 - 0.6 * torch.cos(2 * torch.pi * t / 6.0)
    qd = 0.6 * (2 * torch.pi / 6.0) * torch.sin(2 * torch.pi * t / 6.0)
    I = 30.0 + 12.0 * torch.rand(n, generator=g, dtype=T64)
    tau = 0.08 * torch.exp(-t / 60.0) * torch.relu(I - 22.0) - 0.1 * qd + 0.1 + 0.5 * q

    def run() -> None:
        m = OnlineStimulationMap(cal)
        for k in range(n):
            m.update(q[k], qd[k], I[k], t[k], tau[k])
            m.predict(q[k], qd[k], I[k], t[k])
    return run


def _w_residual(s: dict[str, int]) -> Callable[[], object]:
    from rehyb_torch.control.online_learning import OnlineResidualLearner, make_loggp
    from rehyb_torch.dynamics import PlanarTwoLink, PlanarTwoLinkParams

    dyn = PlanarTwoLink(PlanarTwoLinkParams.uniform_rods(m=1.3, l=0.7, g=9.81, gravity="-y"))
    n = s["res"]

    def run() -> None:
        L = OnlineResidualLearner(dyn, 2, make_loggp(2), accel_feature="reference")
        prev = None
        for k in range(n):
            tk = k * 0.005
            q = [0.5 * math.sin(tk), 0.4 * math.cos(0.7 * tk)]
            qd = [0.5 * math.cos(tk), -0.28 * math.sin(0.7 * tk)]
            qdd = [-0.5 * math.sin(tk), -0.196 * math.cos(0.7 * tk)]
            mu = L.step(q, qd, qdd, tk, prev=prev)
            u = [float(mu[0]) + 2.0 * q[0], float(mu[1]) - 1.5 * math.sin(q[1])]
            prev = (q, qd, qdd, tk, u, qdd)
    return run


def _w_sb3(s: dict[str, int]) -> Callable[[], object]:
    """An SB3 MLP policy as the study runs it: through :class:`rehyb_envs.rl.LoadedPolicy` (tracking
    features, then ``predict``), one observation per call."""
    import numpy as np
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy

    from rehyb_envs.rl import LoadedPolicy
    from rehyb_envs.wrappers import tracking_features

    dof = 2
    n_feat = int(np.asarray(tracking_features(np.zeros(5 * dof + 1), dof)).shape[-1])
    obs_space = spaces.Box(-np.inf, np.inf, (n_feat,), np.float32)
    pol = ActorCriticPolicy(obs_space, spaces.Box(-1.0, 1.0, (dof,), np.float32), lambda _: 3e-4)
    lp = LoadedPolicy(pol, {"residual_scale": 1.0, "residual": False}, None, None, -np.ones(dof), np.ones(dof), dof)
    obs = np.random.default_rng(0).normal(size=(s["sb3"], 5 * dof + 1))

    def run() -> None:
        for o in obs:
            lp.act(o)
    return run


def _train_main(script: str) -> Callable[[list[str]], object]:
    spec = importlib.util.spec_from_file_location(f"_rehyb_train_{script}", ROOT / "train" / f"{script}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def _w_experiment(script: str, argv: list[str], out: str, threads_flag: bool) -> Callable[..., object]:
    main = _train_main(script)

    def run(threads: int) -> None:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            main([*argv, "--out", out, *(["--threads", str(threads)] if threads_flag else [])])
    return run


# experiment name -> (script, argv per scale, has --threads); one run of a few seconds per child
EXPERIMENTS: dict[str, tuple[str, dict[str, list[str]], bool]] = {
    "exp_study": ("study", {sc: ["--participants", "1", "--repetitions", "1", "--test-runs", "1", "--train-runs", "0",
                                 "--controllers", "gp", "--no-surrogate", "--no-adaptation", "--workers", "1",
                                 "--no-progress"] for sc in SIZES}, False),
    "exp_fes": ("fes", {sc: ["--duration", "20", "--controllers", "online"] for sc in SIZES}, False),
    "exp_lasa": ("lasa", {sc: ["--shapes", "Sshape", "--no-plots", "--perturbed", "0", "--t-test-shapes", "Sshape",
                               "--grid", g] for sc, g in (("default", "20"), ("quick", "10"), ("tiny", "10"))}, True),
    "exp_networked": ("networked", {sc: ["--horizon", h, "--settings", "low_bandwidth"]
                                    for sc, h in (("default", "2"), ("quick", "1"), ("tiny", "1"))}, True),
    "exp_lgp": ("lgp", {sc: ["--seeds", "0", "--t-end", te, "--grid", "11", "--fit-steps", fs, "--delan-steps", "0",
                             "--pd-samples", "10"] for sc, te, fs in (("default", "1", "5"), ("quick", "0.5", "2"),
                                                                     ("tiny", "0.5", "2"))}, True),
}

PATHS: dict[str, Callable[[dict[str, int]], Callable[[], object]]] = {
    "exact_gp_predict": lambda s: _w_exact_gp(s, "predict"),
    "exact_gp_lml_grad": lambda s: _w_exact_gp(s, "lml_grad"),
    "loggp_update": lambda s: _w_loggp(s, "update"),
    "loggp_predict_batch": lambda s: _w_loggp(s, "predict"),
    "networked_step": _w_networked,
    "lgp_fit": lambda s: _w_lgp(s, "fit"),
    "lgp_predict_batch": lambda s: _w_lgp(s, "predict"),
    "stable_ds_fit_rollout": _w_stable,
    "fes_map_update_predict": _w_fes_map,
    "residual_learner_step": _w_residual,
    "sb3_policy_predict": _w_sb3,
}
ALL_ITEMS = (*PATHS, *EXPERIMENTS)


# ---------------------------------------------------------------------------------------------
# statistics of the idle comparison (pure functions: no torch, tested on synthetic timings)
# ---------------------------------------------------------------------------------------------
CONFIDENCE = 0.95
"""One-sided confidence level of the bounds on a ratio."""
IDLE_TOLERANCE = 0.05
"""Smallest margin of the idle rule "not slower": a 2/1 upper bound up to 1.05 passes even when
the item's 1-vs-1 noise floor is below 5 %."""
IDLE_MAX_MARGIN = 0.10
"""Largest margin the noise floor may set: an item whose 1-vs-1 noise floor exceeds 1.10 is not
resolved well enough on that run to be called "not slower" (it can still be "faster" or "slower")."""


def _t_quantile(p: float, df: int) -> float:
    from scipy.stats import t as student_t

    return float(student_t.ppf(p, df))


def log_ratio_summary(x: Sequence[float], confidence: float = CONFIDENCE) -> dict[str, Any]:
    """Ratio ``exp(mean(x))`` of per-round log ratios ``x`` with one-sided Student-t bounds.

    ``lower`` / ``upper`` are each a one-sided ``confidence`` bound (``nan``-free: with fewer than
    two values they are 0 and ``inf``). ``p_above_1``: one-sided p-value of the paired t-test of
    ``mean(x) > 0`` (ratio above 1), ``nan`` with fewer than two values.
    """
    import numpy as np

    v = np.asarray(list(x), dtype=float)
    n = int(v.size)
    if n == 0:
        return {"ratio": math.nan, "lower": 0.0, "upper": math.inf, "n": 0, "p_above_1": math.nan}
    m = float(v.mean())
    if n < 2:
        return {"ratio": math.exp(m), "lower": 0.0, "upper": math.inf, "n": n, "p_above_1": math.nan}
    se = float(v.std(ddof=1)) / math.sqrt(n)
    h = _t_quantile(confidence, n - 1) * se
    if se > 0:
        from scipy.stats import t as student_t

        p = float(student_t.sf(m / se, n - 1))
    else:
        p = 0.0 if m > 0 else (1.0 if m < 0 else 0.5)
    return {"ratio": math.exp(m), "lower": math.exp(m - h), "upper": math.exp(m + h), "n": n, "p_above_1": p}


def bracket_comparison(ref: Sequence[float], test: Sequence[float], confidence: float = CONFIDENCE) -> dict[str, Any]:
    """Compare per-child times run in the order ``ref[0], test[0], ref[1], test[1], ..., ref[R]``.

    Each ``test[r]`` is set against the geometric mean of the two reference children around it,
    ``d_r = log test[r] - (log ref[r] + log ref[r+1]) / 2`` (a linear drift of the machine cancels),
    and the ratio is ``exp(mean d)`` with its one-sided bounds (:func:`log_ratio_summary`).

    The noise floor is the same estimator on a comparison whose true ratio is 1: each inner
    reference child against the geometric mean of its two reference neighbours,
    ``e_r = log ref[r] - (log ref[r-1] + log ref[r+1]) / 2`` for ``r = 1 .. R-1``. With
    independent children of equal spread, ``e_r`` and ``d_r`` have the same variance
    (1.5 times that of one child's log time). ``noise`` is ``max(q, 1/q)`` of its ratio ``q``.
    """
    import numpy as np

    la = np.log(np.asarray(list(ref), dtype=float))
    lb = np.log(np.asarray(list(test), dtype=float))
    if la.size != lb.size + 1 or lb.size < 1:
        raise ValueError(f"need R >= 1 test children and R + 1 reference children, got {lb.size} and {la.size}")
    d = lb - 0.5 * (la[:-1] + la[1:])
    e = la[1:-1] - 0.5 * (la[:-2] + la[2:])
    r = log_ratio_summary(d, confidence)
    q = log_ratio_summary(e, confidence)
    noise = max(q["ratio"], 1.0 / q["ratio"]) if e.size else math.nan
    return {**r, "noise": noise, "noise_lower": q["lower"], "noise_upper": q["upper"], "rounds": int(lb.size)}


def idle_verdict(cmp: dict[str, Any], tolerance: float = IDLE_TOLERANCE,
                 max_margin: float = IDLE_MAX_MARGIN) -> tuple[str, float]:
    """Verdict of the idle rule "2 threads not slower than 1" on a :func:`bracket_comparison`.

    ``margin = max(tolerance, noise - 1)`` (the item's 1-vs-1 noise floor, at least ``tolerance``).
    Returns ``(verdict, margin)`` with verdict ``"faster"`` (upper bound < 1), ``"not_slower"``
    (upper bound <= 1 + margin, and margin <= ``max_margin``: a noisier run resolves nothing),
    ``"slower"`` (lower bound > 1 + margin: slower beyond the noise, at the confidence level) or
    ``"inconclusive"`` (otherwise).
    """
    noise = cmp.get("noise", math.nan)
    margin = max(tolerance, noise - 1.0) if math.isfinite(noise) else tolerance
    if cmp["upper"] < 1.0:
        return "faster", margin
    if cmp["upper"] <= 1.0 + margin and margin <= max_margin + 1e-12:
        return "not_slower", margin
    if cmp["lower"] > 1.0 + margin:
        return "slower", margin
    return "inconclusive", margin


# ---------------------------------------------------------------------------------------------
# structural check: the torch thread count each op of an item ran with
# ---------------------------------------------------------------------------------------------
GRAIN_SIZE = 32768
"""torch's ``at::internal::GRAIN_SIZE``: elementwise / reduction ops below it never fork the pool."""
_BLAS_LAPACK_OPS = ("mm", "bmm", "addmm", "addbmm", "baddbmm", "mv", "addmv", "dot", "matmul", "linalg_", "cholesky",
                    "triangular_solve", "lu", "geqrf", "ormqr", "svd", "eig", "potr", "inverse", "solve", "lstsq", "_convolution")


def _could_use_pool(name: str, out: Any, is_view: bool = False) -> bool:
    """Whether an aten op may run on more than one thread: every BLAS / LAPACK op, and any op that
    is not a view with a tensor output of at least :data:`GRAIN_SIZE` elements."""
    import torch

    base = name.split("::")[-1].split(".")[0]
    if is_view or base in ("detach", "alias", "lift_fresh", "_local_scalar_dense", "_unsafe_view", "_reshape_alias"):
        return False
    if any(base == k or base.startswith(k) for k in _BLAS_LAPACK_OPS):
        return True
    outs = out if isinstance(out, (tuple, list)) else (out,)
    return any(isinstance(o, torch.Tensor) and o.numel() >= GRAIN_SIZE for o in outs)


def trace_threads(fn: Callable[[], object]) -> dict[str, Any]:
    """Run ``fn`` once under a torch dispatch mode recording ``torch.get_num_threads()`` at every
    aten op; return op counts per thread count, for all ops and for those that could use the pool."""
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode

    all_ops: dict[int, int] = {}
    pool_ops: dict[int, int] = {}
    examples: dict[str, int] = {}

    class _Trace(TorchDispatchMode):
        def __torch_dispatch__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
            out = func(*args, **(kwargs or {}))
            n = torch.get_num_threads()
            all_ops[n] = all_ops.get(n, 0) + 1
            name = func._schema.name
            if _could_use_pool(name, out, bool(getattr(func, "is_view", False))):
                pool_ops[n] = pool_ops.get(n, 0) + 1
                if n > 1:
                    examples[name] = examples.get(name, 0) + 1
            return out

    with _Trace():
        fn()
    top = dict(sorted(examples.items(), key=lambda kv: -kv[1])[:5])
    return {"ops": {str(k): v for k, v in sorted(all_ops.items())},
            "pool_ops": {str(k): v for k, v in sorted(pool_ops.items())},
            "pool_ops_multi_thread": sum(v for k, v in pool_ops.items() if k > 1), "multi_thread_examples": top}


# ---------------------------------------------------------------------------------------------
# children: one fresh process per (group of items, thread count, position in the sequence)
# ---------------------------------------------------------------------------------------------
def _child_env(threads: int, hot_path_match: bool) -> dict[str, str]:
    """Environment of a child: the thread count set the way a user sets it in the shell."""
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[k] = str(threads)
    if hot_path_match:
        env["REHYB_TORCH_NUM_THREADS"] = str(threads)
    env["PYTHONHASHSEED"] = "0"  # the same set / dict orders in every child
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    return env


def child_main(names: list[str], threads: int, calls: int, scale: str, trace: bool = False) -> dict[str, Any]:
    """Run in a fresh process: set up each item (untimed) and time it.

    Library paths: one untimed warm-up call, then ``calls`` timed calls (the child's value is
    their median). Experiments: one run, as a user starts it (first-call costs included, the
    same at every thread count). ``trace=True``: no timing, one call (after the warm-up) under
    :func:`trace_threads` instead.
    """
    import statistics
    import tempfile
    import warnings

    import torch
    from threadpoolctl import threadpool_limits

    from rehyb_torch import threads as rt

    warnings.simplefilter("ignore")
    s = SIZES[scale]
    out: dict[str, Any] = {"times": {}, "median": {}, "cpu_s": {}, "hot_path_threads": {}, "trace": {},
                           "load_avg_1min": round(os.getloadavg()[0], 2), "other_runnable_tasks": rt.other_runnable_tasks()}
    with tempfile.TemporaryDirectory(prefix="rehyb_threads_") as tmp:
        for name in names:
            # as a user would start this item alone: an earlier item (an experiment) may have changed these
            torch.set_num_threads(threads)
            rt.set_thread_budget(None)
            threadpool_limits(limits=threads, user_api="blas")
            if name in PATHS:
                run: Callable[[], object] = PATHS[name](s)
                run()  # warm-up, untimed
                n_calls = min(calls, MAX_CALLS.get(name, calls))
            else:
                script, argv, flag = EXPERIMENTS[name]
                g = _w_experiment(script, argv[scale], os.path.join(tmp, name), flag)
                run = lambda g=g: g(threads)
                n_calls = 1
            if trace:
                torch.set_num_threads(threads)
                out["trace"][name] = trace_threads(run)
                continue
            ts, cs = [], []
            for _ in range(n_calls):
                torch.set_num_threads(threads)
                c0, t0 = time.process_time(), time.perf_counter()
                run()
                ts.append(time.perf_counter() - t0)
                cs.append(time.process_time() - c0)
            out["times"][name] = ts
            out["median"][name] = statistics.median(ts)
            out["cpu_s"][name] = cs
            out["hot_path_threads"][name] = rt.last_choice()
    return out


def _spawn_child(names: list[str], threads: int, calls: int, scale: str, hot_path_match: bool,
                 timeout: float, trace: bool = False) -> dict[str, Any]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", ",".join(names), "--child-threads", str(threads),
           "--child-reps", str(calls), "--scale", scale, *(["--child-trace"] if trace else [])]
    p = subprocess.run(cmd, env=_child_env(threads, hot_path_match), capture_output=True, text=True, timeout=timeout,
                       check=False, cwd=str(ROOT))
    if p.returncode != 0:
        raise RuntimeError(f"child {names} threads={threads} failed (rc {p.returncode}):\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


# calls per child of a library path (after one warm-up) and rounds per scale
CALLS = {"default": 4, "quick": 3, "tiny": 2}
MAX_CALLS = {"stable_ds_fit_rollout": 2}  # about 2 s per call on one core
ROUNDS = {"default": (5, 2), "quick": (2, 1), "tiny": (2, 1)}  # (idle, loaded)


def run_experiments(
    items: Sequence[str] = ALL_ITEMS,
    thread_counts: Sequence[int] = (1, 2),
    scale: str = "default",
    rounds: int | None = None,
    loaded_rounds: int | None = None,
    calls: int | None = None,
    group: bool = True,
    trace: bool = True,
    hot_path_match: bool = False,
    tolerance: float = IDLE_TOLERANCE,
    busy_cpu: int | None = None,
    timeout: float = 900.0,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Time every item of ``items`` (keys of ``PATHS`` / ``EXPERIMENTS``) at two thread counts,
    idle and with one core busy, each child a fresh subprocess.

    Per group of items (``group=True``: the library paths in one child, the experiments in another;
    else one child per item) and condition, the children alternate between the thread counts,
    ``lo, hi, lo, hi, ..., lo`` (``rounds`` ``hi`` children bracketed by ``rounds + 1`` ``lo``
    children; idle first, then ``loaded_rounds`` the same way with the busy process), and
    :func:`bracket_comparison` turns the per-child medians into a ratio with confidence bounds and
    the 1-vs-1 noise floor. ``trace=True`` adds one untimed child per thread count that runs each
    item once under :func:`trace_threads` (``same_code_path``: no op that could use the pool ran on
    more than one thread at either count).

    Returns ``{"experiments": {name: {"1": s, "2": s, "1_loaded": s, "2_loaded": s}}`` (the median
    over children of the per-child value), ``"stats": {name: {...}}`` (ratios, bounds, noise,
    verdict, same_code_path), ``"blocks"``, ``"hot_path_threads"``, ``"all_runs"``, ``"trace"``.
    """
    import statistics

    bad = [n for n in items if n not in PATHS and n not in EXPERIMENTS]
    if bad:
        raise ValueError(f"unknown items {bad}; choose from {list(ALL_ITEMS)}")
    r_idle, r_loaded = ROUNDS[scale]
    r_idle = r_idle if rounds is None else rounds
    r_loaded = r_loaded if loaded_rounds is None else loaded_rounds
    calls = CALLS[scale] if calls is None else calls
    if busy_cpu is None:
        busy_cpu = max(os.sched_getaffinity(0))
    lo, hi = min(thread_counts), max(thread_counts)
    if group:
        batches = [b for b in ([n for n in items if n in PATHS], [n for n in items if n in EXPERIMENTS]) if b]
    else:
        batches = [[n] for n in items]
    # per item and key ("1", "2", "1_loaded", "2_loaded"): per-child values in run order
    seq: dict[str, dict[str, list[float]]] = {n: {} for n in items}
    all_runs: dict[str, dict[str, list[list[float]]]] = {n: {} for n in items}
    chosen: dict[str, dict[str, list[int]]] = {n: {} for n in items}
    traces: dict[str, dict[str, Any]] = {n: {} for n in items}
    blocks: list[dict[str, Any]] = []
    for batch in batches:
        for cond, nr in (("idle", r_idle), ("loaded", r_loaded)):
            if nr < 1:
                continue
            sfx = "" if cond == "idle" else "_loaded"
            proc = _busy_process(busy_cpu) if cond == "loaded" else None
            try:
                time.sleep(0.5 if proc else 0.05)
                for i in range(2 * nr + 1):
                    t = lo if i % 2 == 0 else hi
                    key = f"{t}{sfx}"
                    t0 = time.perf_counter()
                    r = _spawn_child(batch, t, calls, scale, hot_path_match, timeout)
                    wall = time.perf_counter() - t0
                    for n in batch:
                        seq[n].setdefault(key, []).append(r["median"][n])
                        all_runs[n].setdefault(key, []).append([round(x, 5) for x in r["times"][n]])
                        chosen[n].setdefault(key, []).append(r["hot_path_threads"][n])
                    blocks.append({"items": batch, "condition": key, "position": i, "load_avg_1min": r["load_avg_1min"],
                                   "other_runnable_tasks": r["other_runnable_tasks"], "child_wall_s": round(wall, 1)})
                    log(f"  {cond:6s} child {i + 1}/{2 * nr + 1} threads={t}: "
                        + ", ".join(f"{n} {r['median'][n]:.3f} s" for n in batch)
                        + f" | load {r['load_avg_1min']:.2f}, other runnable {r['other_runnable_tasks']}, child {wall:.0f} s")
                if trace and cond == "idle":
                    for t in (lo, hi):
                        t0 = time.perf_counter()
                        r = _spawn_child(batch, t, calls, scale, hot_path_match, timeout, trace=True)
                        for n in batch:
                            traces[n][str(t)] = r["trace"][n]
                        log(f"  trace  threads={t}: " + ", ".join(
                            f"{n} {r['trace'][n]['pool_ops_multi_thread']} multi-thread pool ops" for n in batch)
                            + f" | child {time.perf_counter() - t0:.0f} s")
            finally:
                if proc is not None:
                    proc.kill()
                    proc.wait()
    best = {n: {k: round(statistics.median(v), 5) for k, v in d.items()} for n, d in seq.items()}
    stats: dict[str, dict[str, Any]] = {}
    for n, d in seq.items():
        st: dict[str, Any] = {}
        for cond, sfx in (("idle", ""), ("loaded", "_loaded")):
            a, b = d.get(f"{lo}{sfx}"), d.get(f"{hi}{sfx}")
            if a and b:
                c = bracket_comparison(a, b)
                st[cond] = {k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v) for k, v in c.items()}
        if "idle" in st:
            verdict, margin = idle_verdict(st["idle"], tolerance)
            st["idle"]["verdict"], st["idle"]["margin"] = verdict, round(margin, 4)
        if traces[n]:
            st["same_code_path"] = all(tr["pool_ops_multi_thread"] == 0 for tr in traces[n].values())
        stats[n] = st
    return {"experiments": best, "stats": stats, "blocks": blocks, "hot_path_threads": chosen, "all_runs": all_runs,
            "sequence": {n: {k: [round(x, 5) for x in v] for k, v in d.items()} for n, d in seq.items()},
            "trace": traces, "rounds": {"idle": r_idle, "loaded": r_loaded}, "calls": calls}


def _json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by ``None`` (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def _fmt(x: float, spec: str) -> str:
    return format(x, spec) if math.isfinite(x) else "inf".rjust(len(format(1.0, spec)))


def print_table(res: dict[str, Any], thread_counts: Sequence[int], log: Callable[[str], None] = print) -> None:
    """One row per item: medians, the idle ratio with its upper bound, the noise floor, the verdict,
    the loaded ratio, and whether the traced code path was the same."""
    lo, hi = str(min(thread_counts)), str(max(thread_counts))
    log(f"{'item [s]':24s} {lo + ' idle':>8s} {hi + ' idle':>8s} {'ratio':>6s} {'upper':>6s} {'noise':>6s} "
        f"{'verdict':>12s} {lo + ' load':>8s} {hi + ' load':>8s} {'ratio':>6s} {'same path':>9s}")
    for n, d in res["experiments"].items():
        st = res["stats"].get(n, {})
        i, ld = st.get("idle", {}), st.get("loaded", {})
        log(f"{n:24s} {d.get(lo, math.nan):8.3f} {d.get(hi, math.nan):8.3f} {i.get('ratio', math.nan):6.2f} "
            f"{_fmt(i.get('upper', math.nan), '6.2f')} {i.get('noise', math.nan):6.2f} {i.get('verdict', '-'):>12s} "
            f"{d.get(lo + '_loaded', math.nan):8.3f} {d.get(hi + '_loaded', math.nan):8.3f} {ld.get('ratio', math.nan):6.2f} "
            f"{str(st.get('same_code_path', '-')):>9s}")

def core_section(args: argparse.Namespace) -> dict[str, Any]:
    """The exact GP fit / LoG-GP tick / L-GP predict section (in this process, interleaved rounds)."""
    import warnings

    import numpy as np
    import torch
    from threadpoolctl import threadpool_limits

    import rehyb_torch
    from rehyb_torch import threads as rt
    from rehyb_torch.gp import ExactGP, fit_hyperparameters
    from rehyb_torch.lagrangian import LagrangianGP, TwoLinkPrior, make_paper_dataset
    from rehyb_torch.loggp import LoGGP

    warnings.simplefilter("ignore")
    D64 = torch.float64
    g = torch.Generator().manual_seed(args.seed)
    w = torch.randn(args.d, generator=g, dtype=D64) / math.sqrt(args.d)
    X = torch.rand(args.n, args.d, generator=g, dtype=D64) * 4 - 2
    y = torch.sin(2.0 * X @ w) + 0.3 * X[:, 0] * X[:, 1] + 0.1 * torch.randn(args.n, generator=g, dtype=D64)
    Xl = torch.rand(args.ticks, 7, generator=g, dtype=D64) * 2 - 1
    Yl = torch.stack([torch.sin(3 * Xl[:, 0]) * Xl[:, 1], torch.cos(2 * Xl[:, 2]) + Xl[:, 3]], -1)
    Yl = Yl + 0.05 * torch.randn(Yl.shape, generator=g, dtype=D64)
    data = make_paper_dataset(torch.Generator().manual_seed(args.seed))
    lgp = LagrangianGP.paper_preset(TwoLinkPrior.paper_nominal())
    lgp.set_data(data["q"], data["qd"], data["qdd"], data["tau"])
    xq = [torch.randn(1, 2, generator=g, dtype=D64) for _ in range(3)]

    def exact_fit() -> tuple[float, int]:
        gp = ExactGP(args.d, 1, noise_std=0.1)
        t0 = time.perf_counter()
        gp.set_data(X, y)
        fit_hyperparameters(gp, method="adam", steps=args.steps, lr=0.05)
        return time.perf_counter() - t0, rt.last_choice()

    def loggp_ticks() -> float:
        m = LoGGP(7, 2, n_bar=100, overlap_ratio=0.1, lengthscale=0.5, hyper_update="rprop", seed=args.seed)
        ts = np.empty(args.ticks)
        for i in range(args.ticks):
            x, yy = Xl[i], Yl[i]
            t0 = time.perf_counter()
            m.predict(x.unsqueeze(0))
            m.update(x, yy)
            ts[i] = time.perf_counter() - t0
        return float(np.percentile(ts[min(200, args.ticks // 10):], 99) * 1e6)

    def lgp_predict() -> float:
        """Minimum over 5 blocks of the median single-call time (robust to bursts of load)."""
        meds = []
        with torch.no_grad():
            lgp.predict_torque(*xq)
            for _ in range(5):
                ts = []
                for _ in range(max(1, args.lgp_calls // 5)):
                    t0 = time.perf_counter()
                    lgp.predict_torque(*xq)
                    ts.append(time.perf_counter() - t0)
                meds.append(float(np.median(ts)))
        return min(meds) * 1e6

    cpus = sorted(os.sched_getaffinity(0))
    busy_cpu = cpus[-1]
    print(f"threads benchmark: torch {torch.__version__}, CPUs in affinity mask {cpus}, os.cpu_count()={os.cpu_count()}, "
          f"busy helper pinned to CPU {busy_cpu} when loaded; hot-path thread setting "
          f"{rehyb_torch.get_num_threads() or 'auto'}; 1-min load average at start {os.getloadavg()[0]:.2f}", flush=True)
    # warm-up (imports, first-call costs), untimed
    torch.set_num_threads(1)
    ExactGP(args.d, 1).set_data(X[:100], y[:100])
    lgp_predict()

    res: dict[str, dict[str, list[float]]] = {"exact_gp_fit_s": {}, "loggp_tick_us_p99": {}, "lgp_predict_us": {}}
    chosen: dict[str, list[int]] = {}
    blocks = []
    forced: dict[str, float] = {}
    lo_t, hi_t = min(args.threads), max(args.threads)
    loaded_rounds = args.loaded_rounds if args.loaded_rounds is not None else (1 if args.quick else 2)
    for cond, nr in (("idle", args.reps), ("loaded", loaded_rounds)):
        proc = _busy_process(busy_cpu) if cond == "loaded" else None
        try:
            time.sleep(0.5 if proc else 0.1)
            for pos in range(2 * nr + 1):  # 1, 2, 1, 2, ..., 1 (see bracket_comparison)
                t = lo_t if pos % 2 == 0 else hi_t
                key = f"{t}" if cond == "idle" else f"{t}_loaded"
                torch.set_num_threads(t)
                others = [rt.other_runnable_tasks() for _ in range(5)]
                load = os.getloadavg()[0]
                with threadpool_limits(limits=t, user_api="blas"):
                    fit_s, ch = exact_fit()
                    tick = loggp_ticks()
                    pred = lgp_predict()
                res["exact_gp_fit_s"].setdefault(key, []).append(fit_s)
                res["loggp_tick_us_p99"].setdefault(key, []).append(tick)
                res["lgp_predict_us"].setdefault(key, []).append(pred)
                chosen.setdefault(key, []).append(ch)
                blocks.append({"position": pos, "condition": key, "load_avg_1min": round(load, 2),
                               "other_runnable_tasks_mean": round(sum(others) / len(others), 2)})
                print(f"{cond:6s} block {pos + 1}/{2 * nr + 1} threads={t}: exact fit {fit_s:7.2f} s (hot path chose {ch}), "
                      f"LoG-GP tick p99 {tick:8.0f} us, L-GP predict {pred:7.0f} us | load {load:.2f}, "
                      f"other runnable tasks {sum(others) / len(others):.1f}", flush=True)
            if cond == "loaded" and args.forced:
                torch.set_num_threads(hi_t)
                with rehyb_torch.num_threads(hi_t), threadpool_limits(limits=hi_t, user_api="blas"):
                    fs, _ = exact_fit()
                forced[f"{hi_t}_loaded"] = round(fs, 3)
                print(f"forced hot-path count {hi_t}, loaded: exact fit {fs:.2f} s (load {os.getloadavg()[0]:.2f})", flush=True)
        finally:
            if proc is not None:
                proc.kill()
                proc.wait()
    torch.set_num_threads(hi_t)

    best = {m: {k: float(np.median(v)) for k, v in d.items()} for m, d in res.items()}
    lo, hi = str(lo_t), str(hi_t)
    core_stats: dict[str, dict[str, Any]] = {}
    for m, d in res.items():
        st = {}
        for cond, sfx in (("idle", ""), ("loaded", "_loaded")):
            if d.get(lo + sfx) and d.get(hi + sfx):
                c = bracket_comparison(d[lo + sfx], d[hi + sfx])
                st[cond] = {k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v) for k, v in c.items()}
        if "idle" in st:
            st["idle"]["verdict"], margin = idle_verdict(st["idle"], args.tolerance)
            st["idle"]["margin"] = round(margin, 4)
        core_stats[m] = st

    def worst(cond: str) -> float:
        return max(core_stats[m][cond]["ratio"] for m in core_stats)

    print()
    print(f"{'metric':22s} " + " ".join(f"{k:>12s}" for k in best["exact_gp_fit_s"]))
    for m, d in best.items():
        print(f"{m:22s} " + " ".join(f"{v:12.3f}" if m.endswith("_s") else f"{v:12.1f}" for v in d.values()))
    w_idle, w_loaded = worst("idle"), worst("loaded")
    for m, st in core_stats.items():
        i = st["idle"]
        print(f"{m:22s} idle 2/1 {i['ratio']:.2f} (upper {_fmt(i['upper'], '.2f')}, noise {i['noise']:.2f}): "
              f"{i['verdict']}; loaded 2/1 {st['loaded']['ratio']:.2f}")
    print(f"worst ratio {hi}/{lo} threads: idle {w_idle:.2f}, one core busy {w_loaded:.2f} "
          f"(targets: idle <= 1 within noise, loaded <= 1.5)")
    out = {
        "bench": "threads",
        **{m: {k: round(v, 4 if m.endswith("_s") else 1) for k, v in d.items()} for m, d in best.items()},
        "worst_ratio_2_over_1_idle": round(w_idle, 3),
        "worst_ratio_2_over_1_loaded": round(w_loaded, 3),
        "core_stats": core_stats,
        "threads": args.threads, "cpus": len(cpus), "busy_cpu": busy_cpu,
        "hot_path_threads_chosen_exact_fit": {k: v for k, v in chosen.items()},
        "exact_gp_fit_s_forced": forced or None,
        "all_runs": res, "blocks": blocks,
        "n": args.n, "d": args.d, "steps": args.steps, "ticks": args.ticks, "rounds": args.reps,
        "loaded_rounds": loaded_rounds,
        "load_avg_1min_end": round(os.getloadavg()[0], 2), "torch_version": torch.__version__,
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="short run (an estimated 6-8 min on 2 idle cores; 21 min at load 3-5): smaller sizes, 2 idle "
                         "rounds and 1 loaded round in both sections, 3 calls per child")
    ap.add_argument("--n", type=int, default=None, help="exact GP training points (default 2000, quick 1000)")
    ap.add_argument("--d", type=int, default=7)
    ap.add_argument("--steps", type=int, default=None, help="Adam steps of the exact GP fit (default 5, quick 3)")
    ap.add_argument("--ticks", type=int, default=None, help="LoG-GP stream length (default 2000, quick 500)")
    ap.add_argument("--lgp-calls", type=int, default=None, help="L-GP predictions per block (default 300, quick 100)")
    ap.add_argument("--reps", type=int, default=None,
                    help="idle rounds of the in-process section: blocks 1,2,1,...,1 with this many 2-thread blocks "
                         "(default 5, quick 2; --loaded-rounds for the loaded ones)")
    ap.add_argument("--only", default=None,
                    help="comma-separated subset of the experiments section: " + ",".join(ALL_ITEMS) + " ('none': skip it)")
    ap.add_argument("--no-core", action="store_true", help="skip the exact GP fit / LoG-GP tick / L-GP predict section")
    ap.add_argument("--rounds", type=int, default=None,
                    help="idle rounds of the experiments section: children 1,2,1,2,...,1 with this many 2-thread "
                         "children (default 5, quick 2)")
    ap.add_argument("--loaded-rounds", type=int, default=None, help="the same with a core busy (default 2, quick 1)")
    ap.add_argument("--calls", type=int, default=None,
                    help="timed calls per child of a library path after one warm-up, median used (default 4, quick 3; the stable DS path at most 2); "
                         "an experiment runs once per child")
    ap.add_argument("--per-item", action="store_true", help="one child per item instead of one per group (paths / experiments)")
    ap.add_argument("--no-trace", action="store_true", help="skip the per-op thread-count trace (same_code_path)")
    ap.add_argument("--tolerance", type=float, default=IDLE_TOLERANCE,
                    help=f"smallest margin of the idle rule (default {IDLE_TOLERANCE})")
    ap.add_argument("--scale", choices=tuple(SIZES), default=None, help="workload sizes of the experiments section")
    ap.add_argument("--hot-path-match", action="store_true",
                    help=f"children also set {'REHYB_TORCH_NUM_THREADS'} to the thread count (no automatic choice)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-threads", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--child-reps", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--child-trace", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--forced", action="store_true", help="also a fit with the hot-path count forced to max(threads), loaded")
    ap.add_argument("--ops", action="store_true",
                    help="only time single ops (potri, potrs, trsv, potrf, trsm) at --n under a busy process, "
                         "also in a child process with OMP_WAIT_POLICY=PASSIVE")
    ap.add_argument("--op-reps", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child_main(args.child.split(","), args.child_threads, args.child_reps, args.scale or "default",
                                    trace=args.child_trace)))
        return
    q = args.quick
    for k, dflt, quick in (("n", 2000, 1000), ("steps", 5, 3), ("ticks", 2000, 500), ("lgp_calls", 300, 100), ("reps", 5, 2)):
        if getattr(args, k) is None:
            setattr(args, k, quick if q else dflt)
    scale = args.scale or ("quick" if q else "default")
    if args.only is None:
        items: list[str] = list(ALL_ITEMS)
    elif args.only.strip().lower() == "none":
        items = []
    else:
        items = [x.strip() for x in args.only.split(",") if x.strip()]
        bad = [x for x in items if x not in ALL_ITEMS]
        if bad:
            raise SystemExit(f"--only: unknown {bad}; choose from {list(ALL_ITEMS)}")

    if args.ops:
        if os.environ.get("_REHYB_OPS_CHILD"):
            print(json.dumps(op_table(args.n, args.op_reps, args.threads)))
            return
        load0 = os.getloadavg()[0]
        spin = op_table(args.n, args.op_reps, args.threads)
        env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", _REHYB_OPS_CHILD="1")
        child = subprocess.run([sys.executable, __file__, "--ops", "--n", str(args.n), "--op-reps", str(args.op_reps),
                                "--threads", *map(str, args.threads)], env=env, capture_output=True, text=True, check=True)
        passive = json.loads(child.stdout.strip().splitlines()[-1])
        print(f"single ops at n={args.n}, float64, busy process pinned to one CPU; median / max [ms] over "
              f"{args.op_reps} calls; load average {load0:.2f} -> {os.getloadavg()[0]:.2f}")
        hi = str(max(args.threads))
        print(f"{'op':36s} " + " ".join(f"{t + ' thr':>16s}" for t in map(str, args.threads)) + f" {hi + ' thr PASSIVE':>18s}")
        for k, d in spin.items():
            print(f"{k:36s} " + " ".join(f"{d[t][0]:8.1f}/{d[t][1]:<7.1f}" for t in map(str, args.threads))
                  + f" {passive[k][hi][0]:9.1f}/{passive[k][hi][1]:<8.1f}")
        print(json.dumps({"bench": "threads", "mode": "ops", "n": args.n, "ops_ms_loaded": spin,
                          "ops_ms_loaded_passive_wait": passive, "load_avg_1min_start": round(load0, 2),
                          "load_avg_1min_end": round(os.getloadavg()[0], 2)}))
        return

    load_start = [round(x, 2) for x in os.getloadavg()]
    out: dict[str, Any] = {"bench": "threads"}
    if not args.no_core:
        out.update(core_section(args))
    w_idle_all = [out[k] for k in ("worst_ratio_2_over_1_idle",) if k in out]
    w_loaded_all = [out[k] for k in ("worst_ratio_2_over_1_loaded",) if k in out]
    if items:
        r_idle, r_loaded = ROUNDS[scale]
        r_idle = r_idle if args.rounds is None else args.rounds
        r_loaded = r_loaded if args.loaded_rounds is None else args.loaded_rounds
        calls = args.calls or CALLS[scale]
        print(f"\nexperiments section: {len(items)} paths / experiments, scale {scale!r}, a fresh child per "
              f"{'item' if args.per_item else 'group'} and thread count (OMP/MKL/OPENBLAS_NUM_THREADS and "
              f"torch.set_num_threads set to it{', REHYB_TORCH_NUM_THREADS too' if args.hot_path_match else ''}); "
              f"children 1,2,...,1 with {r_idle} idle / {r_loaded} loaded 2-thread children; median of {calls} calls "
              f"(paths) / one run (experiments) per child; load average {os.getloadavg()[0]:.2f}", flush=True)
        res = run_experiments(items, args.threads, scale=scale, rounds=r_idle, loaded_rounds=r_loaded, calls=calls,
                              group=not args.per_item, trace=not args.no_trace, hot_path_match=args.hot_path_match,
                              tolerance=args.tolerance, log=lambda m: print(m, flush=True))
        print()
        print_table(res, args.threads)
        st = res["stats"]
        out["experiments"] = res["experiments"]
        ratios = {n: {"idle": s_["idle"]["ratio"], "idle_upper": s_["idle"]["upper"], "noise_idle": s_["idle"]["noise"],
                      "verdict_idle": s_["idle"]["verdict"], "loaded": s_["loaded"]["ratio"] if "loaded" in s_ else None,
                      "same_code_path": s_.get("same_code_path")} for n, s_ in st.items() if "idle" in s_}
        out["ratios"] = ratios
        w_idle_all += [r["idle"] for r in ratios.values()]
        w_loaded_all += [r["loaded"] for r in ratios.values() if r["loaded"] is not None]
        out["same_code_path_items"] = sorted(n for n, r in ratios.items() if r["same_code_path"])
        out["experiments_detail"] = {"scale": scale, "sizes": SIZES[scale], "stats": st, "rounds": res["rounds"],
                                     "calls": res["calls"], "confidence": CONFIDENCE, "tolerance": args.tolerance,
                                     "hot_path_threads": res["hot_path_threads"], "blocks": res["blocks"],
                                     "sequence": res["sequence"], "all_runs": res["all_runs"], "trace": res["trace"],
                                     "hot_path_match": args.hot_path_match,
                                     "argv": {n: EXPERIMENTS[n][1][scale] for n in items if n in EXPERIMENTS}}
    # the idle rule over every item and every in-process metric
    idle = {m: st["idle"] for m, st in out.get("core_stats", {}).items() if "idle" in st}
    idle.update({n: st["idle"] for n, st in out.get("experiments_detail", {}).get("stats", {}).items() if "idle" in st})
    if idle:
        uppers = [v["upper"] for v in idle.values()]
        noise = [v["noise"] for v in idle.values() if isinstance(v["noise"], float) and math.isfinite(v["noise"])]
        out["idle_not_slower_all"] = all(v["verdict"] in ("faster", "not_slower") for v in idle.values())
        out["idle_ratio_upper_ci_max"] = round(max(uppers), 3) if all(math.isfinite(u) for u in uppers) else math.inf
        out["noise_floor_max"] = round(max(noise), 3) if noise else None
        for v in ("slower", "inconclusive", "not_slower", "faster"):
            out[f"idle_{v}_items"] = sorted(n for n, r in idle.items() if r["verdict"] == v)
        print(f"idle rule (2 threads not slower than 1: one-sided {CONFIDENCE:.0%} upper bound of the 2/1 ratio "
              f"<= 1 + max({args.tolerance}, noise floor - 1), margin at most {IDLE_MAX_MARGIN}) over {len(idle)} items and metrics: all pass "
              f"{out['idle_not_slower_all']}; slower {out['idle_slower_items']}, inconclusive "
              f"{out['idle_inconclusive_items']}; same code path at both counts: {out.get('same_code_path_items')}")
    out["worst_ratio_2_over_1_idle_all"] = round(max(w_idle_all), 3) if w_idle_all else None  # point estimates
    out["worst_ratio_2_over_1_loaded_all"] = round(max(w_loaded_all), 3) if w_loaded_all else None
    out["loadavg"] = {"start": load_start, "end": [round(x, 2) for x in os.getloadavg()]}
    out["quick"] = bool(args.quick)
    import torch

    out.setdefault("threads", args.threads)
    out.setdefault("torch_version", torch.__version__)
    print(f"worst ratio {max(args.threads)}/{min(args.threads)} threads over everything: idle "
          f"{out['worst_ratio_2_over_1_idle_all']}, one core busy {out['worst_ratio_2_over_1_loaded_all']} "
          f"(targets: idle <= 1 within noise, loaded <= 1.5); load average {out['loadavg']}")
    print(json.dumps(_json_safe(out), allow_nan=False))


if __name__ == "__main__":
    main()
