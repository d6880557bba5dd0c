"""Benchmark: paper 2 Table I on LASA, WSAQF vs SOS vs NP control Lyapunov functions side by side,
under the paper protocol and the dense variant.

    python benchmarks/lasa.py            # default: 3 shapes (Sshape, CShape, Multi_Models_1), both protocols
    python benchmarks/lasa.py --all      # all 30 shapes
    python benchmarks/lasa.py --protocols paper --no-grid   # paper protocol only, no t_test grid

Protocols (rehyb_torch.stable.evaluation.PROTOCOLS): "paper" = 20 points per demonstration, zero
prior mean, length-scales from eqs. (10)/(18) capped only where the noise-free model stops
reproducing its training trajectories, Delta_rep against the full-resolution demonstrations;
"dense" = 100 points per demonstration, thinning 0.5, length-scales in [0.25, 1.25], prior mean
m(x) = x, Delta_rep against the downsampled demonstrations truncated at the target ball.

Per shape: fit the GP-SSM once, fit each Lyapunov function, simulate the stabilised model from every
demonstration's start (stop at ||x|| <= 10 or 1000 steps) and, under the paper protocol (both with
--dense-perturbed), from perturbed starts (rings of 5 % and 20 % of ||s|| around every start s,
2 points per ring), t_train = Lyapunov fit time, t_test = batched control solve over a 100 x 100
grid / number of non-trivial grid points (plus a single-point latency, and on the S shape the same
single-point problems solved with scipy SLSQP as a solver peer).
Prints a table, ends stdout with one JSON line {"bench": "lasa", ...}: the top-level keys are the
dense protocol (as before), "results" holds one entry per protocol ({"protocol": "paper", ...}).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

DEFAULT = ("Sshape", "CShape", "Multi_Models_1")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--all", action="store_true", help="all 30 shapes (default: a 3-shape subset)")
    p.add_argument("--shapes", default=",".join(DEFAULT))
    p.add_argument("--protocols", default="paper,dense", help="comma-separated: paper, dense")
    p.add_argument("--no-grid", action="store_true", help="skip the 100 x 100 t_test grid timing")
    p.add_argument("--dense-perturbed", action="store_true", help="perturbed starts under the dense protocol too (slow)")
    p.add_argument("--threads", type=int, default=1)
    return p


if __name__ == "__main__":
    build_parser().parse_args()  # answers --help (and rejects bad arguments) before the heavy imports below

import numpy as np
import torch

from rehyb_torch.stable.control import StabilisedModel
from rehyb_torch.stable.data import lasa_names, single_pattern_names
from rehyb_torch.stable.evaluation import METHODS, evaluate_shape, grid_box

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


def run_protocol(protocol: str, names: list[str], time_grid: bool, perturbed: int) -> dict:
    """Evaluate ``names`` under ``protocol``; returns the per-protocol JSON block."""
    t0 = time.perf_counter()
    per: dict[str, dict] = {}
    slsqp_ms = float("nan")
    for name in names:
        ts = time.perf_counter()
        res = evaluate_shape(name, protocol=protocol, time_grid=time_grid, perturbed=perturbed)
        per[name] = {
            m: {
                "delta_rep": r.delta_rep,
                "delta_rep_fullres": float(np.mean(r.areas_fullres)),
                "t_train_s": r.t_train_s,
                "t_test_ms": r.t_test_ms,
                "t_test_single_ms": r.t_test_single_ms,
                "converged": r.converged_fraction,
                "perturbed_converged": r.perturbed_converged_fraction,
                "perturbed_n": len(r.perturbed_steps),
                "perturbed_steps": [s for s in r.perturbed_steps if s is not None],
                "violations": r.violations,
            }
            for m, r in res.methods.items()
        }
        per[name]["_step_s"] = res.step_seconds
        per[name]["_rep_err"] = res.max_reproduction_error
        if name == "Sshape" and time_grid:
            slsqp_ms = slsqp_latency(res.methods["np"].model, res.demos)
        print(f"# {protocol} {name}: {time.perf_counter() - ts:.1f} s, load {os.getloadavg()[0]:.1f}", file=sys.stderr)
    wall = time.perf_counter() - t0

    def mean(key: str, m: str, subset: list[str]) -> float:
        v = [per[n][m][key] for n in subset if n in per and not math.isnan(per[n][m][key])]
        return float(np.mean(v)) if v else float("nan")

    singles = [n for n in names if n in single_pattern_names()]
    d_all = {m: mean("delta_rep", m, names) for m in METHODS}
    out = {
        "protocol": protocol,
        "delta_rep_S": {m: per["Sshape"][m]["delta_rep"] for m in METHODS} if "Sshape" in per else {},
        "delta_rep_all": d_all,
        "delta_rep_single_patterns": {m: mean("delta_rep", m, singles) for m in METHODS},
        "delta_rep_fullres_all": {m: mean("delta_rep_fullres", m, names) for m in METHODS},
        "t_train_s": {m: mean("t_train_s", m, names) for m in METHODS},
        "t_test_ms": {m: mean("t_test_ms", m, names) for m in METHODS},
        "t_test_single_ms": {m: mean("t_test_single_ms", m, names) for m in METHODS},
        "t_test_single_slsqp_ms_S_np": slsqp_ms,
        "converged_fraction": {m: mean("converged", m, names) for m in METHODS},
        "violating_pairs_total": {m: int(sum(per[n][m]["violations"] for n in names)) for m in METHODS},
        "max_reproduction_error": float(max(per[n]["_rep_err"] for n in names)),
        "wall_s": wall,
        "loadavg_end": list(os.getloadavg()),
    }
    if perturbed > 0:
        pc, steps, secs, npert = {}, {}, {}, {}
        for m in METHODS:
            tot = sum(per[n][m]["perturbed_n"] for n in names)
            ok = [(s, s * per[n]["_step_s"]) for n in names for s in per[n][m]["perturbed_steps"]]
            npert[m] = tot
            pc[m] = len(ok) / tot if tot else float("nan")
            steps[m] = float(np.median([a for a, _ in ok])) if ok else float("nan")
            secs[m] = float(np.median([b for _, b in ok])) if ok else float("nan")
        out.update(
            perturbed_converged_fraction=pc,
            perturbed_starts=npert,
            perturbed_median_steps_to_ball=steps,
            perturbed_median_seconds_to_ball=secs,
        )
    out["ratios"] = {
        "np/sos": {
            "S": out["delta_rep_S"]["np"] / out["delta_rep_S"]["sos"] if out["delta_rep_S"] else math.nan,
            "all": d_all["np"] / d_all["sos"],
        },
        "np/wsaqf": {
            "S": out["delta_rep_S"]["np"] / out["delta_rep_S"]["wsaqf"] if out["delta_rep_S"] else math.nan,
            "all": d_all["np"] / d_all["wsaqf"],
        },
    }
    return out


def main(argv: list[str] | None = None) -> dict:
    p = build_parser()
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = lasa_names() if args.all else [s for s in args.shapes.split(",") if s]
    protocols = [s for s in args.protocols.split(",") if s]
    for pr in protocols:
        if pr not in ("paper", "dense"):
            raise SystemExit(f"unknown protocol {pr!r}")
    t0 = time.perf_counter()
    results = []
    for pr in protocols:
        pert = 2 if (pr == "paper" or args.dense_perturbed) else 0
        results.append(run_protocol(pr, names, not args.no_grid, pert))
    wall = time.perf_counter() - t0
    subset_note = "all 30 shapes" if len(names) == 30 else f"SUBSET of {len(names)} shapes ({', '.join(names)}); --all for 30"
    print(f"LASA benchmark, {subset_note}; shared 2-core CPU, load {os.getloadavg()}, torch threads={args.threads}")
    for r in results:
        print(f"\nprotocol {r['protocol']} ({r['wall_s']:.0f} s)")
        print(
            f"{'method':8s} {'dRep S':>9s} {'dRep all':>9s} {'dRep 1pat':>9s} {'fullres':>9s} {'t_train s':>9s} "
            f"{'t_test ms':>9s} {'single ms':>9s} {'conv':>5s} {'pert':>5s} {'p steps':>7s}"
        )
        for m in METHODS:
            print(
                f"{m:8s} {r['delta_rep_S'].get(m, math.nan):9.2f} {r['delta_rep_all'][m]:9.2f} "
                f"{r['delta_rep_single_patterns'][m]:9.2f} {r['delta_rep_fullres_all'][m]:9.2f} {r['t_train_s'][m]:9.3f} "
                f"{r['t_test_ms'][m]:9.3f} {r['t_test_single_ms'][m]:9.2f} {r['converged_fraction'][m]:5.2f} "
                f"{r.get('perturbed_converged_fraction', {}).get(m, math.nan):5.2f} "
                f"{r.get('perturbed_median_steps_to_ball', {}).get(m, math.nan):7.1f}"
            )
        for k, v in r["ratios"].items():
            print(f"{k}: S {v['S']:.3f} (paper {PAPER_RATIO[k]['S']:.3f}), all {v['all']:.3f} (paper {PAPER_RATIO[k]['all']:.3f})")
        print(f"max GP-SSM reproduction error {r['max_reproduction_error']:.1e}; SLSQP single-point latency on S shape (NP): {r['t_test_single_slsqp_ms_S_np']:.2f} ms")
    out: dict = {"bench": "lasa"}
    dense = next((r for r in results if r["protocol"] == "dense"), None)
    if dense is not None:  # top-level keys as before: the dense protocol
        out.update({k: v for k, v in dense.items() if k != "protocol"})
    out.update(
        {
            "shapes": len(names),
            "shape_names": names,
            "subset": len(names) != 30,
            "paper_ratios": PAPER_RATIO,
            "results": results,
            "wall_s": wall,
        }
    )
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
