"""Benchmark of the rehyb environments and dynamics models.

Measures, in one run and on one core (``torch.set_num_threads(1)``):

* ``mujoco_steps_per_s``: raw ``mujoco.mj_step`` device steps per second for each env's model;
* ``env_steps_per_s``: ``gymnasium.make(id)`` control steps per second with a zero action (the
  full env: participant, reference, reward, info, wrappers), bare ``env.step`` calls;
* ``policy_env_steps_per_s``: the same with the model-based policy in the loop (CTC+PD on the
  manipulandum and the two-link arm, feedback linearisation on the exo arm);
* ``manipulandum_realtime_factor``: simulated seconds per wall-clock second of the manipulandum
  env at 200 Hz control with the CTC+PD policy (Table I tuned gains) and the surrogate participant
  over a full five-lap run (target >= 20);
* ``dynamics_evals_per_s``: batched inverse-dynamics evaluations ``u_hat = H qdd + C qd + g``
  (paper 1 eq. (11)) per second of ``ChainDynamics`` (C by Christoffel symbols, dH/dq by autograd
  and by the analytic screw derivatives), side by side with the closed-form ``PlanarTwoLink`` peer
  and a MuJoCo ``mj_rne`` loop peer (one state per call).

Clock: the machine is shared, so by default every rate is measured in *process CPU time*
(``time.process_time``; one core: torch and the env are single-threaded here), which removes the
time the process waits for a core; the real-time factor is additionally reported in wall-clock
time (``manipulandum_realtime_factor_wall``), together with the load average. ``--clock wall``
measures all rates in wall-clock time instead.

Usage: ``python benchmarks/envs.py [--quick] [--batch 1024] [--clock cpu|wall]``. Ends stdout with
one JSON line ``{"bench": "envs", ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps (CI smoke run)")
    ap.add_argument("--batch", type=int, default=1024, help="batch size of the dynamics evaluations")
    ap.add_argument("--clock", choices=["cpu", "wall"], default="cpu", help="clock of the rates (default: process CPU time)")
    return ap


if __name__ == "__main__":
    build_parser().parse_args()  # answers --help (and rejects bad arguments) before the heavy imports below

import gymnasium as gym
import mujoco
import numpy as np
import torch

import rehyb_envs
from rehyb_envs.base import ASSETS
from rehyb_envs.two_link_arm import TWO_LINK_PARAMS
from rehyb_torch.control import CTCPD, GAINS_TABLE_I, FeedbackLinearization, ObsPolicy, run_episode
from rehyb_torch.dynamics import ChainDynamics, PlanarTwoLink

CLOCK = time.process_time


def _rate(fn, min_time: float) -> float:
    """Calls of ``fn`` per second (repeated until ``min_time`` seconds have passed)."""
    fn()
    n, t0 = 0, CLOCK()
    while True:
        fn()
        n += 1
        dt = CLOCK() - t0
        if dt >= min_time:
            return n / dt


def bench_mujoco(env_id: str, n: int) -> float:
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    m, d = env.model, env.data
    t0 = CLOCK()
    mujoco.mj_step(m, d, nstep=n)
    return n / (CLOCK() - t0)


class _TimedPolicy(ObsPolicy):
    """:class:`ObsPolicy` that reads the clocks once, after the first env reset (the timing starts there)."""

    starts: tuple[float, float] | None = None

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        if self.starts is None:
            self.starts = (time.process_time(), time.perf_counter())

    def elapsed(self) -> tuple[float, float]:
        """``(CPU seconds, wall seconds)`` since the first reset."""
        return time.process_time() - self.starts[0], time.perf_counter() - self.starts[1]  # type: ignore[index]


def bench_env(env_id: str, n: int, policy: str | None) -> float:
    """Control steps per second of the env itself: ``n`` bare ``env.step`` calls (a new episode
    whenever one ends), the action a zero or the controller's ``act(obs)``.  The experiments'
    closed loop (:func:`rehyb_torch.control.run_episode`) is timed by :func:`manipulandum_rtf`."""
    env = gym.make(env_id)
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    ctrl = None
    if policy == "ctc":
        g = GAINS_TABLE_I["tuned"]
        ctrl = CTCPD(u.dynamics, g.kp, g.kd, u_max=u.u_max)
    elif policy == "fl":
        ctrl = FeedbackLinearization(u.dynamics, 400.0, 1.0, u_max=u.u_max)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    steps, t0 = 0, CLOCK()
    while steps < n:
        obs, _, term, trunc, _ = env.step(ctrl.act(obs) if ctrl is not None else zero)
        steps += 1
        if term or trunc:
            obs, _ = env.reset(seed=steps)
    return steps / (CLOCK() - t0)


def manipulandum_rtf() -> tuple[float, float, float, bool]:
    """(CPU-time RTF, wall-clock RTF, simulated seconds, failure) of one full five-lap run (reset not timed)."""
    env = gym.make("rehyb/Manipulandum-v0", control_rate=200.0)
    u = env.unwrapped
    g = GAINS_TABLE_I["tuned"]
    pol = _TimedPolicy(CTCPD(u.dynamics, g.kp, g.kd, u_max=u.u_max))
    res = run_episode(env, pol, seed=0)
    cpu, wall = pol.elapsed()
    return u.time / cpu, u.time / wall, u.time, bool(res.final_info["failure"])


def bench_dynamics(batch: int, min_time: float) -> dict[str, float]:
    gen = torch.Generator().manual_seed(0)
    out: dict[str, float] = {}
    for name in ("manipulandum", "two_link_arm", "exo_arm"):
        path = os.path.join(ASSETS, f"{name}.xml")
        dyn = ChainDynamics.from_xml_path(path)
        q, qd, qdd = (torch.randn(batch, dyn.dof, generator=gen, dtype=torch.float64) for _ in range(3))
        with torch.no_grad():
            out[f"ChainDynamics(autograd C)/{name}"] = batch * _rate(lambda: dyn.inverse_dynamics(q, qd, qdd), min_time)
            out[f"ChainDynamics(analytic C)/{name}"] = batch * _rate(
                lambda: dyn.inverse_dynamics(q, qd, qdd, "analytic"), min_time)
        m = mujoco.MjModel.from_xml_path(path)
        d = mujoco.MjData(m)
        qn, qdn, qddn = q.numpy(), qd.numpy(), qdd.numpy()
        res = np.zeros(m.nv)
        k = min(batch, 256)

        def rne_loop() -> None:
            for i in range(k):
                d.qpos[:], d.qvel[:], d.qacc[:] = qn[i], qdn[i], qddn[i]
                mujoco.mj_kinematics(m, d)
                mujoco.mj_comPos(m, d)
                mujoco.mj_comVel(m, d)
                mujoco.mj_rne(m, d, 1, res)

        out[f"mujoco_rne_loop/{name}"] = k * _rate(rne_loop, min_time)
    oracle = PlanarTwoLink(TWO_LINK_PARAMS)
    q, qd, qdd = (torch.randn(batch, 2, generator=gen, dtype=torch.float64) for _ in range(3))
    out["PlanarTwoLink_closed_form/two_link_arm"] = batch * _rate(lambda: oracle.inverse_dynamics(q, qd, qdd), min_time)
    return out


def main() -> None:
    ap = build_parser()
    args = ap.parse_args()
    global CLOCK
    CLOCK = time.process_time if args.clock == "cpu" else time.perf_counter
    torch.set_num_threads(1)
    n_env = 2000 if args.quick else 10000
    n_mj = 20000 if args.quick else 200000
    min_time = 0.5 if args.quick else 2.0

    ids = list(rehyb_envs.ENV_IDS)
    policies = {"rehyb/Manipulandum-v0": "ctc", "rehyb/TwoLinkArm-v0": "ctc", "rehyb/ExoArm4-v0": "fl"}
    mj, env_rate, pol_rate = {}, {}, {}
    for i in ids:
        mj[i] = bench_mujoco(i, n_mj)
        env_rate[i] = bench_env(i, n_env, None)
        if i in policies:
            pol_rate[i] = bench_env(i, n_env, policies[i])
    rtf, rtf_wall, sim_time, failed = manipulandum_rtf()
    dyn = bench_dynamics(args.batch, min_time)

    print(f"rehyb envs benchmark  ({platform.processor() or platform.machine()}, torch threads 1, "
          f"rates per second of {args.clock} time, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    print(f"{'env':26s} {'mj_step/s':>12s} {'env steps/s':>12s} {'+policy steps/s':>16s} {'control Hz':>11s}")
    for i in ids:
        hz = float(getattr(gym.make(i).unwrapped, "control_rate", float("nan")))
        pr = f"{pol_rate[i]:16.0f}" if i in pol_rate else f"{'-':>16s}"
        print(f"{i:26s} {mj[i]:12.0f} {env_rate[i]:12.0f} {pr} {hz:11.0f}")
    print(f"\nmanipulandum at 200 Hz, CTC+PD (tuned), surrogate participant: {sim_time:.1f} s simulated, "
          f"real-time factor {rtf:.1f} per CPU second on one core (target >= 20), {rtf_wall:.1f} per wall "
          f"second under the current load, failure={failed}")
    print(f"\n{'dynamics model (batch %d)' % args.batch:48s} {'evals/s':>12s}")
    for k, v in dyn.items():
        print(f"{k:48s} {v:12.0f}")
    print(json.dumps({
        "bench": "envs",
        "manipulandum_realtime_factor": round(rtf, 2),
        "manipulandum_realtime_factor_wall": round(rtf_wall, 2),
        "clock": args.clock,
        "env_steps_per_s": {k: round(v, 1) for k, v in env_rate.items()},
        "policy_env_steps_per_s": {k: round(v, 1) for k, v in pol_rate.items()},
        "mujoco_steps_per_s": {k: round(v, 1) for k, v in mj.items()},
        "dynamics_evals_per_s": {k: round(v, 1) for k, v in dyn.items()},
        "batch": args.batch,
        "quick": bool(args.quick),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }))


if __name__ == "__main__":
    main()
