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

Part 3 -- paper 3 constants: beta of eq. (11) (as printed over R^d it is infinite; on the
reference's bounding box, the smallest Omega Theorem 3 needs), the certified Lipschitz constant
of the aggregated mean (8) with the gating ramps and whether condition (21) holds with it (next to
the "empirical" slope used for theta), T_s with Delta_T rounded to divide T_p (Theorem 2's
assumption) and with the bare Lemma 2 interval, the no-learning error and the size of the
unknown dynamics f along the reference.

Part 4 -- transport and faults. ``--transport simulated`` (default): a fault run on a synthetic
stream with :class:`FaultyLink` on both links (drop, duplicate, reorder, delay, a 2 s outage).
``--transport zmq``: the store server runs as a separate process on 127.0.0.1; the Table I
low-bandwidth closed loop runs over it (shaped by a token bucket + delay queue) and is compared
with the in-process run of the same seed; request round trips (p50/p99), raw wire throughput
(samples/s, unshaped) and a fault run through a fault-injecting proxy with a server kill/restart.

Ends with one JSON line ``{"bench": "networked", ...}``. Timings are wall-clock, single-threaded
torch, on a shared 2-core machine; the load average is printed with them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

SETTINGS = ["low_bandwidth", "medium_bandwidth", "high_bandwidth", "large_delay", "state_noise", "unconstrained", "no_learning"]
NETWORKED = SETTINGS[:5]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizon", type=float, default=40.0, help="simulated seconds per setting (default 40)")
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--n-test", type=int, default=300, help="held-out states for the peer RMSE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--transport", choices=["simulated", "zmq"], default="simulated",
                    help="simulated channel only (default), or also run over the ZeroMQ store server (Part 4)")
    ap.add_argument("--zmq-horizon", type=float, default=12.0, help="simulated seconds of the closed loop over ZeroMQ (default 12)")
    ap.add_argument("--no-lemma2", action="store_true", help="skip the Delta_T = Lemma 2 bound runs of Part 3")
    return ap


if __name__ == "__main__":
    build_parser().parse_args()  # answers --help (and rejects bad arguments) before the heavy imports below

import numpy as np
import torch


def fault_run(transport: str, seconds: float = 10.0, seed: int = 0) -> dict:
    """Synthetic stream (2-D circle, period 3 s, 10 ms ticks) under injected faults; audit at the end."""
    import os
    import tempfile

    from rehyb_torch.networked import (
        FaultyLink,
        GPHyper,
        NetworkConfig,
        NetworkedLoGGP,
        ShapedLink,
        SimulatedLink,
    )

    B, TD, P, DT = 2000.0, 0.05, 3.0, 0.01
    hyp = GPHyper((0.5, 0.5), 1.0, 0.05)
    cfg = NetworkConfig(m_bar=300, bandwidth=B, delay=TD, n_bar=20, period=P, n_s=50, stop_rule="none", seed=seed)

    def xref(ts):
        w = 2 * math.pi / P
        return torch.stack([torch.cos(w * ts), torch.sin(w * ts)], -1).to(torch.float64)

    gen = torch.Generator().manual_seed(seed)
    extra: dict = {}
    ctx = []
    if transport == "zmq":
        from rehyb_torch.networked.remote import (
            FaultProxy,
            MessageCodec,
            ServerProcess,
            ZmqClient,
            ZmqLink,
            ZmqRemoteStore,
        )

        tmp = tempfile.mkdtemp(prefix="rehyb-net-")
        srv = ServerProcess(os.path.join(tmp, "cloud.sqlite")).start()
        proxy = FaultProxy(srv.endpoint, drop=0.02, duplicate=0.04, reorder=0.04, delay=0.04, delay_s=0.02, seed=seed).start()
        ctx = [proxy, srv]
        codec = MessageCodec(20, 2, 1, hyp)
        client = ZmqClient(proxy.endpoint, timeout_s=0.1, retries=2)
        links = (ShapedLink(ZmqLink(client, "up", codec), B, TD), ShapedLink(ZmqLink(client, "down", codec), B, TD))
        model = NetworkedLoGGP(hyp, 1, cfg, reference=xref, theta_const=0.15, L_ref=2.1, links=links,
                               remote=ZmqRemoteStore(client, codec))
    else:
        links = tuple(FaultyLink(SimulatedLink(B, TD), drop=0.1, duplicate=0.1, reorder=0.1, delay=0.1, delay_s=0.2,
                                 outages=[(4.0, 6.0)], seed=seed + i) for i in range(2))
        model = NetworkedLoGGP(hyp, 1, cfg, reference=xref, theta_const=0.15, L_ref=2.1, links=links)
    n_steps = int(seconds / DT)
    refused_during_outage = 0
    try:
        k = 0
        t_wall_end = time.monotonic() + 120.0
        while k < n_steps or (model.local.outbox or model._cloud_outbox or model.suspended):
            if time.monotonic() > t_wall_end:
                break
            t = k * DT
            if transport == "zmq" and k == int(0.4 * n_steps):
                client.reconnect()
            if transport == "zmq" and k == int(0.5 * n_steps):
                srv.kill()
                extra["kill_at"] = t
            if transport == "zmq" and k == int(0.6 * n_steps):
                srv.restart()
            if k == int(0.8 * n_steps):
                for fl in (proxy,) if transport == "zmq" else links:
                    fl.p = {q: 0.0 for q in fl.p}
            info = model.tick(t)
            w = 2 * math.pi / P
            x = torch.tensor([math.cos(w * t), math.sin(w * t)], dtype=torch.float64) + 0.05 * torch.randn(2, generator=gen, dtype=torch.float64)
            y = (torch.sin(x[0]) + torch.cos(x[1])).reshape(1)
            model.predict(x)
            if k < n_steps:
                ok = model.observe(x, y, t)
                refused_during_outage += int((not ok) and not info["link_ok"])
            k += 1
        a = model.audit()
        if transport == "zmq":
            counts = dict(proxy.counts)
            counts["server_restarts"] = srv.restarts
        else:
            counts = {q: sum(fl.counts[q] for fl in links) for q in ("dropped", "duplicated", "reordered", "delayed", "refused")}
            counts["server_restarts"] = 0
        counts.update(lost_samples=a["lost_samples"], duplicated_samples=a["duplicated_samples"], n_samples=model.n_samples,
                      settled=not (model.local.outbox or model._cloud_outbox), refused_while_link_down=refused_during_outage,
                      retransmissions=model.counters["retransmissions"], duplicates_ignored=model.counters["duplicates_ignored"],
                      sim_seconds=k * DT)
        return counts
    finally:
        for c in ctx:
            c.stop()


def zmq_part(setup, horizon: float, seed: int) -> dict:
    """Closed loop over the server process vs in-process; round trips; raw wire throughput."""
    import os
    import tempfile

    from rehyb_torch.networked import GPHyper, Message, SampleBuffer, ShapedLink
    from rehyb_torch.networked.experiment import TABLE_I, run_setting
    from rehyb_torch.networked.remote import (
        MessageCodec,
        ServerProcess,
        ZmqClient,
        ZmqLink,
        ZmqRemoteStore,
    )

    tmp = tempfile.mkdtemp(prefix="rehyb-net-")
    out: dict = {}
    with ServerProcess(os.path.join(tmp, "cloud.sqlite")) as srv:
        hyp = GPHyper(setup.lengthscales, 1.0, 0.05)
        codec = MessageCodec(100, 2 * setup.n_joints, setup.n_joints, hyp)
        client = ZmqClient(srv.endpoint, timeout_s=10.0)
        s = TABLE_I["low_bandwidth"]
        links = (ShapedLink(ZmqLink(client, "up", codec), s["bandwidth"], s["delay"]),
                 ShapedLink(ZmqLink(client, "down", codec), s["bandwidth"], s["delay"]))
        t0 = time.time()
        r_z, m_z = run_setting(setup, "low_bandwidth", horizon, seed=seed, check_agreement_every=0,
                               model_kw={"links": links, "remote": ZmqRemoteStore(client, codec)})
        out["wall_s_zmq"] = time.time() - t0
        t0 = time.time()
        r_i, m_i = run_setting(setup, "low_bandwidth", horizon, seed=seed, check_agreement_every=0)
        out["wall_s_in_process"] = time.time() - t0
        lat = np.asarray(client.latency_s) * 1e3
        out.update(closed_loop_identical=bool(np.array_equal(r_z.err, r_i.err)),
                   err_last_6s_zmq=r_z.summary["err_last_period_mean"], err_last_6s_in_process=r_i.summary["err_last_period_mean"],
                   T_s_zmq=r_z.summary["T_s"], T_s_in_process=r_i.summary["T_s"], requests=client.requests,
                   commits=m_z.remote.commits, uploaded_samples=m_z.stats.uploaded_samples,
                   lost_samples=r_z.summary["lost_samples"], duplicated_samples=r_z.summary["duplicated_samples"],
                   roundtrip_ms_p50=float(np.percentile(lat, 50)), roundtrip_ms_p99=float(np.percentile(lat, 99)))
        # raw wire throughput: one upload of 40 full leaves (4000 samples) posted and fetched, 5 times
        leaves = {lid: l for lid, l in list(m_i.all_leaves().items())[:40]}
        msg = Message("upload", leaves, SampleBuffer(), meta={"interval": 0}, msg_id=10**6)
        link = ZmqLink(client, "up", codec)
        n = msg.num_samples
        t0 = time.perf_counter()
        for i in range(5):
            msg.msg_id = 10**6 + i
            link.send(msg, 0.0)
            got = link.poll(0.0)
            assert len(got) == 1 and got[0].num_samples == n
        out["samples_per_s"] = 5 * n / (time.perf_counter() - t0)
        out["throughput_message_samples"] = n
        client.close()
    return out




def main(argv: list[str] | None = None) -> None:
    ap = build_parser()
    args = ap.parse_args(argv)
    import os
    torch.set_num_threads(1)
    from rehyb_torch.loggp import LoGGP
    from rehyb_torch.networked import GPHyper, NetworkConfig, NetworkedLoGGP
    from rehyb_torch.networked.experiment import MujocoPlant, exo_setup, run_setting

    names = [s for s in args.settings.split(",") if s]
    from rehyb_envs.exo_arm import exo_arm_task

    setup = exo_setup(*exo_arm_task(args.horizon), seed=args.seed)
    rows = {}
    models = {}
    unc_model = None
    for name in names:
        t0 = time.time()
        res, model = run_setting(setup, name, args.horizon, seed=args.seed)
        res.summary["wall_s"] = time.time() - t0
        rows[name] = res.summary
        models[name] = model
        if name == "unconstrained":
            unc_model = model
        print(f"# {name}: {res.summary['wall_s']:.1f} s wall, load {os.getloadavg()}", file=sys.stderr)
    lemma2 = {}
    if not args.no_lemma2:
        from rehyb_torch.networked import NetworkConfig as _Cfg
        from rehyb_torch.networked.experiment import TABLE_I as _T1

        for name in [n for n in names if n in NETWORKED]:
            st = _T1[name]
            c = _Cfg(m_bar=4000, bandwidth=st["bandwidth"], delay=st["delay"])
            if name in rows and abs(c.resolved_interval()[0] - _Cfg(**{**c.__dict__, "interval_mode": "lemma2"}).resolved_interval()[0]) < 1e-12:
                lemma2[name] = {"T_s": rows[name]["T_s"], "interval_s": rows[name]["interval_s"], "same_run": True}
                continue  # the Lemma 2 bound already divides T_p: the same run
            res, _ = run_setting(setup, name, args.horizon, seed=args.seed, interval_mode="lemma2", check_agreement_every=0)
            lemma2[name] = {"T_s": res.summary["T_s"], "interval_s": res.summary["interval_s"]}
            print(f"# {name} (lemma2): T_s = {res.summary['T_s']}", file=sys.stderr)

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
            ("loggp", lambda x, y: theirs.update(x, y), lambda x: theirs.predict(x)[0]),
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
        for label in ("networked_tree", "loggp"):
            o = out[label]
            print(f"{label:16s} {o['update_ms_mean']:10.3f} {o['update_ms_p99']:8.3f} {o['predict_ms_mean']:11.3f} {o['rmse_f']:8.4f}")

    # ---------------- Part 3: paper 3 constants
    from rehyb_torch.gp.bounds import beta as beta_eq11
    from rehyb_torch.networked import (
        certified_mean_lipschitz,
        reference_box_width,
    )
    from rehyb_torch.networked.experiment import MujocoPlant as _Plant
    from rehyb_torch.networked.experiment import StateReference

    paper3: dict = {}
    ref_name = next((n for n in names if n in NETWORKED), None)
    if ref_name is not None:
        m = models[ref_name]
        ts = torch.linspace(0.0, 6.0, 601, dtype=torch.float64) + min(args.horizon, 12.0) - 6.0
        xr = StateReference(setup.reference)(ts)
        w = reference_box_width(xr)
        n_leaves = len(m.tree.leaf_ids())
        beta = {"printed_over_Rd": "infinite (max over R^d of ||x - x'||_inf)", "omega": "bounding box of x_ref over one period",
                "w": w, "d": 8, "n_leaves": n_leaves, "delta": 0.01, "rho": 1e-4,
                "value": beta_eq11(8, w, 1e-4, 0.01, n_leaves),
                "value_default_domain_w10": beta_eq11(8, 10.0, 1e-4, 0.01, n_leaves)}
        cert = certified_mean_lipschitz(m.tree, m.all_leaves(), m.hyp)
        bnd = m.bound
        lq = 1.0  # lambda_min(Q), Q = I
        rhs = lambda L: lq / (2.0 * (bnd.L_f + L))
        emp = max((d["L_mu"] for d in m.stats.theorem3), default=float("nan"))
        paper3 = {"setting": ref_name, "beta": beta, "lipschitz_certified": cert["L_mu_certified"],
                  "lipschitz_leaf_rkhs_only": cert["leaf_rkhs"], "lipschitz_ramp_term": cert["ramp_term"],
                  "lipschitz_empirical_max": emp, "L_f": bnd.L_f, "pd_norm": bnd.pd_norm,
                  "condition_21_holds": bool(bnd.pd_norm < rhs(cert["L_mu_certified"])),
                  "condition_21_holds_leaf_rkhs_only": bool(bnd.pd_norm < rhs(cert["leaf_rkhs"])),
                  "condition_21_holds_empirical": bool(bnd.pd_norm < rhs(emp)),
                  "tracking_bound_is_guarantee": bool(bnd.pd_norm < rhs(cert["L_mu_certified"]))}
        q0, qd0, _ = setup.reference(0.0)
        pl = _Plant(setup.xml_path, q0, qd0)
        f_ref = np.stack([pl.f_at(x[:4].numpy(), x[4:].numpy()) for x in xr])
        fn = np.linalg.norm(f_ref, axis=1)
        paper3["f_along_reference"] = {"rms_norm": float(np.sqrt((fn**2).mean())), "max_norm": float(fn.max()), "unit": "rad/s^2"}
        if "no_learning" in rows:
            paper3["no_learning_err_rad"] = rows["no_learning"]["err_last_period_mean"]
            paper3["no_learning_err_paper_rad"] = 2e-2
            # error of law (19) with mu = 0: e'' + (k_c + lam) e' + k_c lam e = -f  ->  |e| ~ |f| / (k_c lam) at low frequency
            paper3["no_learning_err_predicted_static_rad"] = float(np.sqrt((fn**2).mean())) / (setup.k_c * setup.lam)
        print("\nPart 3: paper 3 constants")
        print(f"  beta eq. (11): printed over R^d -> infinite; on Omega = reference box (w = {w:.3f}, |L| = {n_leaves}, "
              f"delta = 0.01, rho = 1e-4): {beta['value']:.1f}  (domain width 10: {beta['value_default_domain_w10']:.1f})")
        print(f"  L_mu of eq. (8): certified {cert['L_mu_certified']:.3e} (leaf RKHS part {cert['leaf_rkhs']:.3e}, ramps "
              f"{cert['ramp_term']:.3e}); empirical max {emp:.1f}; L_f = {bnd.L_f:.1f}, ||P B|| = {bnd.pd_norm:.2e}")
        print(f"  condition (21): certified {paper3['condition_21_holds']}, leaf-RKHS only {paper3['condition_21_holds_leaf_rkhs_only']}, "
              f"empirical {paper3['condition_21_holds_empirical']}")
        if "f_along_reference" in paper3:
            fr = paper3["f_along_reference"]
            print(f"  unknown dynamics along the reference: RMS ||f|| = {fr['rms_norm']:.2f}, max {fr['max_norm']:.2f} rad/s^2; "
                  f"no-learning error {paper3.get('no_learning_err_rad', float('nan')):.3e} rad (paper ~2e-2)")
    t2 = [rows[n].get("T_s") for n in NETWORKED if n in rows]
    tl = [lemma2[n]["T_s"] for n in NETWORKED if n in lemma2]
    print("  T_s [s]  setting: Theorem 2 (Delta_T divides T_p) / Lemma 2 bound / paper")
    for n in NETWORKED:
        if n in rows:
            print(f"    {n:18s} {rows[n].get('T_s')} (dT {rows[n].get('interval_s'):.3g}) / "
                  f"{lemma2.get(n, {}).get('T_s', '-')} (dT {lemma2.get(n, {}).get('interval_s', float('nan')):.3g}) / {rows[n].get('T_s_paper')}")

    # ---------------- Part 4: transport and faults
    zmq_res: dict = {}
    if args.transport == "zmq":
        zmq_res = zmq_part(setup, args.zmq_horizon, args.seed)
        print(f"\nPart 4: ZeroMQ store server (separate process, 127.0.0.1), low bandwidth, {args.zmq_horizon:g} s")
        print(f"  closed loop identical to in-process: {zmq_res['closed_loop_identical']} "
              f"(err {zmq_res['err_last_6s_zmq']:.3e} vs {zmq_res['err_last_6s_in_process']:.3e} rad); "
              f"wall {zmq_res['wall_s_zmq']:.1f} vs {zmq_res['wall_s_in_process']:.1f} s; load {os.getloadavg()}")
        print(f"  round trip p50 {zmq_res['roundtrip_ms_p50']:.3f} ms, p99 {zmq_res['roundtrip_ms_p99']:.3f} ms over "
              f"{zmq_res['requests']} requests; raw wire {zmq_res['samples_per_s']:.0f} samples/s")
    faults = fault_run(args.transport, seed=args.seed)
    print(f"  fault run ({args.transport}): {faults}")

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
        "transport": args.transport,
        "roundtrip_ms_p50": zmq_res.get("roundtrip_ms_p50"),
        "roundtrip_ms_p99": zmq_res.get("roundtrip_ms_p99"),
        "samples_per_s": zmq_res.get("samples_per_s"),
        "zmq": zmq_res,
        "faults": {k: faults[k] for k in ("dropped", "duplicated", "reordered", "delayed", "server_restarts",
                                          "lost_samples", "duplicated_samples", "settled")},
        "beta": paper3.get("beta"),
        "lipschitz_certified": paper3.get("lipschitz_certified"),
        "condition_21_holds": paper3.get("condition_21_holds"),
        "t_s_theorem2": t2,
        "t_s_lemma2": tl,
        "t_s_paper": [rows[n].get("T_s_paper") for n in NETWORKED if n in rows],
        "paper3": paper3,
        "loadavg": list(os.getloadavg()),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
