#!/usr/bin/env python
"""Benchmark of the networked LoG-GP (paper 3 Sec. V) on the 4-DoF human-exoskeleton arm.

Part 1 -- closed loop: the five Table I settings, the unconstrained LoG-GP and no learning
(feedback-linearising law (19), MuJoCo at 1 kHz, 100 Hz data); reports T_s next to the paper's,
the largest local memory (must stay <= M_bar), lost/duplicated samples, the Theorem 1 agreement
fraction and the tracking error.

Part 2 -- peers side by side on the same recorded data stream (the unconstrained run's samples in
measurement order): this package's movable-leaf tree (``NetworkedLoGGP``, M_bar = inf) against
the LoG-GP of ``rehyb_torch.loggp`` (gPoE aggregation, fixed hyperparameters, same N_bar,
length scales and noise): mean update and prediction time per sample and the RMSE of the mean
against the true f(x) = M^{-1}(qfrc_passive - qfrc_bias) at held-out states near the reference.

Ends with one JSON line ``{"bench": "networked", ...}``. Timings are wall-clock, single-threaded
torch, on a shared 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
import torch

SETTINGS = ["low_bandwidth", "medium_bandwidth", "high_bandwidth", "large_delay", "state_noise", "unconstrained", "no_learning"]




def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizon", type=float, default=40.0, help="simulated seconds per setting (default 40)")
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--n-test", type=int, default=300, help="held-out states for the peer RMSE")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from rehyb_torch.loggp import LoGGP
    from rehyb_torch.networked import GPHyper, NetworkConfig, NetworkedLoGGP
    from rehyb_torch.networked.experiment import MujocoPlant, exo_setup, run_setting

    names = [s for s in args.settings.split(",") if s]
    from rehyb_envs.exo_arm import exo_arm_task

    setup = exo_setup(*exo_arm_task(args.horizon), seed=args.seed)
    rows = {}
    unc_model = None
    for name in names:
        t0 = time.time()
        res, model = run_setting(setup, name, args.horizon, seed=args.seed)
        res.summary["wall_s"] = time.time() - t0
        rows[name] = res.summary
        if name == "unconstrained":
            unc_model = model
        print(f"# {name}: {res.summary['wall_s']:.1f} s wall", file=sys.stderr)

    print(f"\nPart 1: closed loop, horizon {args.horizon:g} s, M_bar = 4000 (paper T_s: 44.67, 60.04, never, 30.81, 43.13 s)")
    print(f"{'setting':18s} {'dT[s]':>6s} {'T_s[s]':>8s} {'paper':>7s} {'max_loc':>8s} {'lost':>5s} {'agree':>7s} {'err[rad]':>9s} {'upd[ms]':>8s}")
    for name, s in rows.items():
        ts = s.get("T_s")
        tsp = s.get("T_s_paper")
        print(f"{name:18s} {s.get('interval_s', float('nan')):6.3g} {('never' if ts is None else f'{ts:.2f}') if 'T_s' in s else '-':>8s} "
              f"{('never' if name == 'high_bandwidth' else (f'{tsp:.2f}' if tsp else '-')):>7s} {s.get('max_local_samples', 0):8d} "
              f"{s.get('lost_samples', 0):5d} {s.get('agree_fraction', float('nan')):7.4f} {s['err_last_period_mean']:9.2e} "
              f"{s.get('update_ms_mean', float('nan')):8.3f}")

    peer = {}
    if unc_model is not None:
        # recorded stream in measurement order
        leaves = unc_model.all_leaves()
        X = torch.cat([l.X[: l.n] for l in leaves.values()])
        Y = torch.cat([l.Y[: l.n] for l in leaves.values()])
        ids = torch.cat([l.ids[: l.n] for l in leaves.values()])
        order = torch.argsort(ids)
        X, Y = X[order], Y[order]
        g = torch.Generator().manual_seed(args.seed + 7)
        q0, qd0, _ = setup.reference(0.0)
        plant = MujocoPlant(setup.xml_path, q0, qd0)
        ts = torch.rand(args.n_test, generator=g, dtype=torch.float64) * min(args.horizon, 30.0)
        qr, qdr, _ = setup.reference.sample(ts.numpy())
        Xt = torch.as_tensor(np.concatenate([qr, qdr], 1)) + 0.01 * torch.randn(args.n_test, 8, generator=g, dtype=torch.float64)
        Ft = torch.as_tensor(np.stack([plant.f_at(x[:4].numpy(), x[4:].numpy()) for x in Xt]))
        hyp = GPHyper(setup.lengthscales, 1.0, 0.05)
        ours = NetworkedLoGGP(hyp, 4, NetworkConfig(m_bar=math.inf, n_bar=100, seed=args.seed))
        theirs = LoGGP(8, 4, n_bar=100, overlap_ratio=0.01, lengthscale=list(setup.lengthscales), signal_std=1.0,
                       noise_std=0.05, hyper_update=None, aggregation="gpoe", seed=args.seed, split_metric="raw")
        out = {}
        for label, upd, pred in [
            ("networked_tree", lambda x, y: ours.observe(x, y, 0.0), lambda x: ours.predict(x)[0]),
            ("loggp_issue3", lambda x, y: theirs.update(x, y), lambda x: theirs.predict(x)[0]),
        ]:
            tu, tp = [], []
            for i in range(X.shape[0]):
                t0 = time.perf_counter()
                upd(X[i], Y[i])
                tu.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                pred(X[i])
                tp.append(time.perf_counter() - t0)
            mu = torch.stack([pred(x) for x in Xt])
            out[label] = {"update_ms_mean": 1e3 * float(np.mean(tu)), "update_ms_p99": 1e3 * float(np.percentile(tu, 99)),
                          "predict_ms_mean": 1e3 * float(np.mean(tp)),
                          "rmse_f": float((mu - Ft).pow(2).mean().sqrt())}
        out["n_stream"] = int(X.shape[0])
        out["f_rms"] = float(Ft.pow(2).mean().sqrt())
        peer = out
        print(f"\nPart 2: peers on the same {X.shape[0]}-sample stream (8 inputs, 4 outputs), RMS of f = {out['f_rms']:.3f}")
        print(f"{'model':16s} {'update[ms]':>10s} {'upd p99':>8s} {'predict[ms]':>11s} {'RMSE f':>8s}")
        for label in ("networked_tree", "loggp_issue3"):
            o = out[label]
            print(f"{label:16s} {o['update_ms_mean']:10.3f} {o['update_ms_p99']:8.3f} {o['predict_ms_mean']:11.3f} {o['rmse_f']:8.4f}")

    learn = [s for n, s in rows.items() if "T_s" in s]
    networked = [s for n, s in rows.items() if n in SETTINGS[:5]]
    result = {
        "bench": "networked",
        "horizon_s": args.horizon,
        "T_s": {n: rows[n].get("T_s") for n in rows if n in SETTINGS[:5]},
        "T_s_paper": {n: rows[n].get("T_s_paper") for n in rows if n in SETTINGS[:5]},
        "update_ms_mean": float(np.mean([s["update_ms_mean"] for s in learn])) if learn else None,
        "predict_ms_mean": float(np.mean([s["predict_ms_mean"] for s in learn])) if learn else None,
        "max_local_samples": max((s["max_local_samples"] for s in networked), default=None),
        "m_bar": 4000,
        "lost_samples": int(sum(s["lost_samples"] for s in learn)),
        "duplicated_samples": int(sum(s["duplicated_samples"] for s in learn)),
        "agree_fraction": min((s["agree_fraction"] for s in networked), default=None),
        "err_last_6s": {n: rows[n]["err_last_period_mean"] for n in rows},
        "peers": peer,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
