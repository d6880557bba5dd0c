"""Benchmark: paper 2 Table I on LASA, WSAQF vs SOS vs NP control Lyapunov functions side by side.

    python benchmarks/lasa.py            # default: 3 shapes (Sshape, CShape, Multi_Models_1)
    python benchmarks/lasa.py --all      # all 30 shapes

Per shape: fit the GP-SSM once, fit each Lyapunov function, simulate the stabilised model from every
demonstration's start (stop at ||x|| <= 10 or 1000 steps), Delta_rep = area between demo (truncated
at the target ball) and reproduction, t_train = Lyapunov fit time, t_test = batched control solve
over a 100 x 100 grid / number of non-trivial grid points (plus a single-point latency, and on the
S shape the same single-point problems solved with scipy SLSQP as a solver peer).
Prints a table, ends stdout with one JSON line {"bench": "lasa", ...}.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from rehyb_torch.stable.control import StabilisedModel  # noqa: E402
from rehyb_torch.stable.data import lasa_names, single_pattern_names  # noqa: E402
from rehyb_torch.stable.evaluation import METHODS, evaluate_shape, grid_box  # noqa: E402

DEFAULT = ("Sshape", "CShape", "Multi_Models_1")
PAPER_RATIO = {"np/sos": {"S": 280.99 / 6107, "all": 415.6 / 1819.8}, "np/wsaqf": {"S": 280.99 / 14276, "all": 415.6 / 2377}}


def slsqp_latency(model: StabilisedModel, demos: torch.Tensor, n: int = 20) -> float:
    """Mean per-point latency (ms) of the SLSQP reference solver on ``n`` non-trivial grid points."""
    lo, hi = grid_box(demos)
    g = torch.Generator().manual_seed(0)
    pts = lo + (hi - lo) * torch.rand(400, 2, generator=g, dtype=torch.float64)
    _, info = model.control(pts)
    idx = info.nontrivial.nonzero().squeeze(-1)[:n]
    ref = StabilisedModel(model.nominal, model.lyapunov, model.candidates[1:], rho=model.rho, solver="slsqp")
    t0 = time.perf_counter()
    for i in idx.tolist():
        ref.control(pts[i : i + 1])
    return 1e3 * (time.perf_counter() - t0) / max(idx.numel(), 1)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--all", action="store_true", help="all 30 shapes (default: a 3-shape subset)")
    p.add_argument("--shapes", default=",".join(DEFAULT))
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = lasa_names() if args.all else [s for s in args.shapes.split(",") if s]
    t0 = time.perf_counter()
    per: dict[str, dict] = {}
    slsqp_ms = float("nan")
    for name in names:
        ts = time.perf_counter()
        res = evaluate_shape(name)
        per[name] = {
            m: {
                "delta_rep": r.delta_rep,
                "t_train_s": r.t_train_s,
                "t_test_ms": r.t_test_ms,
                "t_test_single_ms": r.t_test_single_ms,
                "converged": float(np.mean(r.converged)),
            }
            for m, r in res.methods.items()
        }
        if name == "Sshape":
            slsqp_ms = slsqp_latency(res.methods["np"].model, res.demos)
        print(f"# {name}: {time.perf_counter() - ts:.1f} s", file=sys.stderr)
    wall = time.perf_counter() - t0

    def mean(key: str, m: str, subset: list[str]) -> float:
        v = [per[n][m][key] for n in subset if n in per and not math.isnan(per[n][m][key])]
        return float(np.mean(v)) if v else float("nan")

    singles = [n for n in names if n in single_pattern_names()]
    d_s = {m: per["Sshape"][m]["delta_rep"] for m in METHODS} if "Sshape" in per else {}
    d_all = {m: mean("delta_rep", m, names) for m in METHODS}
    d_single = {m: mean("delta_rep", m, singles) for m in METHODS}
    t_train = {m: mean("t_train_s", m, names) for m in METHODS}
    t_test = {m: mean("t_test_ms", m, names) for m in METHODS}
    t_single = {m: mean("t_test_single_ms", m, names) for m in METHODS}
    conv = {m: mean("converged", m, names) for m in METHODS}
    ratios = {
        "np/sos": {"S": d_s.get("np", math.nan) / d_s.get("sos", math.nan) if d_s else math.nan, "all": d_all["np"] / d_all["sos"]},
        "np/wsaqf": {"S": d_s.get("np", math.nan) / d_s.get("wsaqf", math.nan) if d_s else math.nan, "all": d_all["np"] / d_all["wsaqf"]},
    }
    subset_note = "all 30 shapes" if len(names) == 30 else f"SUBSET of {len(names)} shapes ({', '.join(names)}); --all for 30"
    print(f"LASA benchmark, {subset_note}; shared 2-core CPU under load, torch threads={args.threads}")
    print(f"{'method':8s} {'dRep S':>9s} {'dRep all':>9s} {'dRep 1pat':>9s} {'t_train s':>9s} {'t_test ms':>9s} {'single ms':>9s} {'conv':>5s}")
    for m in METHODS:
        print(
            f"{m:8s} {d_s.get(m, math.nan):9.2f} {d_all[m]:9.2f} {d_single[m]:9.2f} {t_train[m]:9.3f} "
            f"{t_test[m]:9.3f} {t_single[m]:9.2f} {conv[m]:5.2f}"
        )
    for k, v in ratios.items():
        print(f"{k}: S {v['S']:.3f} (paper {PAPER_RATIO[k]['S']:.3f}), all {v['all']:.3f} (paper {PAPER_RATIO[k]['all']:.3f})")
    print(f"SLSQP single-point latency on S shape (NP): {slsqp_ms:.2f} ms; wall {wall:.0f} s")
    out = {
        "bench": "lasa",
        "delta_rep_S": d_s,
        "delta_rep_all": d_all,
        "delta_rep_single_patterns": d_single,
        "t_train_s": t_train,
        "t_test_ms": t_test,
        "t_test_single_ms": t_single,
        "t_test_single_slsqp_ms_S_np": slsqp_ms,
        "shapes": len(names),
        "shape_names": names,
        "subset": len(names) != 30,
        "converged_fraction": conv,
        "ratios": ratios,
        "paper_ratios": PAPER_RATIO,
        "wall_s": wall,
    }
    print(json.dumps(_finite(out), allow_nan=False))
    return out


def _finite(o):
    """NaN / inf -> None so the JSON line is strict JSON."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_finite(v) for v in o]
    return o


if __name__ == "__main__":
    main()
