"""Benchmark of the rigid-body dynamics paths of ``rehyb_torch.dynamics`` on one thread.

Inverse dynamics ``u = H(q) qdd + C(q, qd) qd + g(q)`` (paper 1 eq. (11)) of an MJCF model
(default: the 4-DoF exoskeleton arm ``envs/assets/exo_arm.xml``), all measured in the same run:

* fast path: ``load_dynamics(xml, "pinocchio").inverse_dynamics_np`` (one state, numpy) against
  Pinocchio's own ``pin.rnea`` and MuJoCo's own ``mj_kinematics + mj_comPos + mj_comVel + mj_rne``
  on the same state;
* torch path: ``load_dynamics(xml, "torch")`` (batched RNEA in torch) for one state ``[d]`` and for a
  batch ``[1000, d]``, against a Python loop of ``pin.rnea`` over the same 1000 states; the old
  pytorch-kinematics ``ChainDynamics`` is timed beside it;
* accuracy: the largest relative difference ``max |u - u_pin| / max(|u_pin|, 1)`` over the 1000
  states between every path and Pinocchio's own MJCF parser (``pin.buildModelFromMJCF``, with the
  MJCF gravity).

Times are the best of ``--repeat`` repeats (each ``--number`` calls) per call, in wall-clock time
by default (``--clock cpu``: process CPU time, which removes the waits for a core on a shared
machine); the load average is printed beside them. One thread: ``torch.set_num_threads(1)``.

Usage: ``python benchmarks/dynamics.py [--model exo_arm] [--clock wall|cpu] [--repeat 7]``.
Ends stdout with one JSON line ``{"bench": "dynamics", ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="exo_arm", help="MJCF model name in envs/assets (default exo_arm)")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall", help="timer (default wall)")
    ap.add_argument("--repeat", type=int, default=7, help="repeats per timing; the best is reported (default 7)")
    ap.add_argument("--batch", type=int, default=1000, help="batch size of the torch path (default 1000)")
    args = ap.parse_args()

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import mujoco
    import numpy as np
    import pinocchio as pin
    import torch

    from rehyb_envs.base import ASSETS
    from rehyb_torch.dynamics import ChainDynamics, load_dynamics

    torch.set_num_threads(1)
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    path = os.path.join(ASSETS, f"{args.model}.xml")
    if not os.path.isfile(path):
        raise SystemExit(f"--model: no MJCF file {path}")

    def per_call_us(fn, number: int) -> tuple[float, float]:
        """(best, median) over the repeats of the time per call in microseconds."""
        fn()
        ts = []
        for _ in range(args.repeat):
            t0 = clock()
            for _ in range(number):
                fn()
            ts.append((clock() - t0) / number * 1e6)
        return min(ts), statistics.median(ts)

    fast = load_dynamics(path, "pinocchio")
    mjd = load_dynamics(path, "mujoco")
    tr = load_dynamics(path, "torch")
    chain = ChainDynamics.from_xml_path(path)
    d, B = fast.dof, args.batch
    gen = torch.Generator().manual_seed(0)
    Q, QD, QDD = (torch.randn(B, d, generator=gen, dtype=torch.float64) * s for s in (1.0, 2.0, 3.0))
    Qn, QDn, QDDn = (np.ascontiguousarray(x.numpy()) for x in (Q, QD, QDD))
    q, qd, qdd = Qn[0].copy(), QDn[0].copy(), QDDn[0].copy()
    tq, tqd, tqdd = Q[0].clone(), QD[0].clone(), QDD[0].clone()

    # Pinocchio's own model of the file (its MJCF parser), with the MJCF gravity it ignores
    m = mujoco.MjModel.from_xml_path(path)
    pm = pin.buildModelFromMJCF(path)
    pm.gravity = pin.Motion(m.opt.gravity.copy(), np.zeros(3))
    pdata = pm.createData()
    mdata = mujoco.MjData(m)
    rne_out = np.zeros(d)

    def mujoco_own() -> None:
        mdata.qpos[:], mdata.qvel[:], mdata.qacc[:] = q, qd, qdd
        mujoco.mj_kinematics(m, mdata)
        mujoco.mj_comPos(m, mdata)
        mujoco.mj_comVel(m, mdata)
        mujoco.mj_rne(m, mdata, 1, rne_out)

    def pin_loop() -> None:
        for i in range(B):
            pin.rnea(pm, pdata, Qn[i], QDn[i], QDDn[i])

    n_fast = 20000
    t = {}
    t["pinocchio pin.rnea (own)"] = per_call_us(lambda: pin.rnea(pm, pdata, q, qd, qdd), n_fast)
    t["fast path: PinocchioDynamics.inverse_dynamics_np"] = per_call_us(
        lambda: fast.inverse_dynamics_np(q, qd, qdd), n_fast)
    t["mujoco mj_kinematics+comPos+comVel+rne (own)"] = per_call_us(mujoco_own, n_fast)
    t["MujocoDynamics.inverse_dynamics_np"] = per_call_us(lambda: mjd.inverse_dynamics_np(q, qd, qdd), n_fast)
    t["CTCPD tick terms: PinocchioDynamics.numpy_terms(q, qd, v)"] = per_call_us(
        lambda: fast.numpy_terms(q, qd, qdd), 5000)
    t["CTCPD tick terms: ChainDynamics.numpy_terms (MuJoCo inside)"] = per_call_us(
        lambda: chain.numpy_terms(q, qd, qdd), 5000)
    t["PinocchioDynamics.inverse_dynamics (torch [d] in/out)"] = per_call_us(
        lambda: fast.inverse_dynamics(tq, tqd, tqdd), 2000)
    with torch.no_grad():
        t["torch path: RigidBodyDynamics.inverse_dynamics [d], no_grad"] = per_call_us(
            lambda: tr.inverse_dynamics(tq, tqd, tqdd), 1000)
        t["torch path: RigidBodyDynamics.inertia (CRBA) [d]"] = per_call_us(lambda: tr.inertia(tq), 1000)
        t["torch path: RigidBodyDynamics.coriolis [d]"] = per_call_us(lambda: tr.coriolis(tq, tqd), 500)
        t["torch path: RigidBodyDynamics.gravity [d]"] = per_call_us(lambda: tr.gravity(tq), 1000)
        t[f"torch path: inverse_dynamics batch {B}"] = per_call_us(lambda: tr.inverse_dynamics(Q, QD, QDD), 20)
        t[f"torch path: inertia (CRBA) batch {B}"] = per_call_us(lambda: tr.inertia(Q), 20)
        t["ChainDynamics.inverse_dynamics [d] (analytic C)"] = per_call_us(
            lambda: chain.inverse_dynamics(tq, tqd, tqdd, "analytic"), 50)
        t[f"ChainDynamics.inverse_dynamics batch {B} (analytic C)"] = per_call_us(
            lambda: chain.inverse_dynamics(Q, QD, QDD, "analytic"), 2)
    tq_g = tq.clone().requires_grad_(True)
    t["torch path: inverse_dynamics [d], grad enabled + backward"] = per_call_us(
        lambda: tr.inverse_dynamics(tq_g, tqd, tqdd).sum().backward(), 300)
    t[f"pinocchio pin.rnea loop over {B} states"] = per_call_us(pin_loop, 5)

    # accuracy over the batch against Pinocchio's own model
    ref = np.stack([pin.rnea(pm, pdata, Qn[i], QDn[i], QDDn[i]) for i in range(B)])
    scale = np.maximum(np.abs(ref).max(-1), 1.0)

    def rel(u: np.ndarray) -> float:
        return float((np.abs(u - ref).max(-1) / scale).max())

    with torch.no_grad():
        diffs = {
            "fast path (PinocchioDynamics)": rel(np.stack([fast.inverse_dynamics_np(Qn[i], QDn[i], QDDn[i])
                                                           for i in range(B)])),
            "MujocoDynamics": rel(np.stack([mjd.inverse_dynamics_np(Qn[i], QDn[i], QDDn[i]) for i in range(B)])),
            "torch path (RigidBodyDynamics)": rel(tr.inverse_dynamics(Q, QD, QDD).numpy()),
            "ChainDynamics (analytic C)": rel(chain.inverse_dynamics(Q, QD, QDD, "analytic").numpy()),
        }

    load = os.getloadavg()
    print(f"rehyb dynamics benchmark: {args.model} (d = {d}), {platform.processor() or platform.machine()}, "
          f"one thread, {args.clock} clock, best of {args.repeat} repeats; load average "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    print(f"{'inverse dynamics (one call)':62s} {'best':>11s} {'median':>11s}")
    for k, (best, med) in t.items():
        unit, f = ("ms", 1e-3) if ("batch" in k or "loop" in k) else ("us", 1.0)
        print(f"{k:62s} {best * f:8.2f} {unit} {med * f:8.2f} {unit}")
    pin_us = t["pinocchio pin.rnea (own)"][0]
    fast_us = t["fast path: PinocchioDynamics.inverse_dynamics_np"][0]
    tb = t[f"torch path: inverse_dynamics batch {B}"][0] / 1e3
    pl = t[f"pinocchio pin.rnea loop over {B} states"][0] / 1e3
    ts = t["torch path: RigidBodyDynamics.inverse_dynamics [d], no_grad"][0]
    print(f"\nfast path / Pinocchio's own time: {fast_us / pin_us:.2f}x (target <= 3)")
    print(f"torch path batch {B} / Pinocchio loop: {tb / pl:.2f}x (target <= 10); torch single call {ts:.0f} us "
          f"(target < 200)")
    print(f"\n{'max relative difference vs Pinocchio (own parser), ' + str(B) + ' states':62s}")
    for k, v in diffs.items():
        print(f"{k:62s} {v:11.1e}")
    print(json.dumps({
        "bench": "dynamics",
        "model": args.model,
        "fast_path": {"inverse_dynamics_us": round(fast_us, 3), "pinocchio_us": round(pin_us, 3),
                      "mujoco_us": round(t["mujoco mj_kinematics+comPos+comVel+rne (own)"][0], 3)},
        "torch_path": {"inverse_dynamics_us": round(ts, 1), "batch1000_ms": round(tb, 3),
                       "pinocchio_batch1000_ms": round(pl, 3)},
        "max_rel_diff_vs_pinocchio": max(diffs.values()),
        "clock": args.clock,
        "batch": B,
        "load_average_1min": round(load[0], 2),
    }))


if __name__ == "__main__":
    main()
