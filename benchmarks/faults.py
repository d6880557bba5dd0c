#!/usr/bin/env python
"""Faults, outliers and broken checkpoints: every fault scenario of the robustness requirements, measured.

Each scenario is a small function that injects one fault the way a user (or a device next to a
patient) meets it and returns one or more rows ``{"name", "passed", ...measured numbers}``:

1. networked LoG-GP under transport faults (dropped uploads, dropped downloads, duplicates,
   delays, reordering, a remote that is down for seconds, the ZeroMQ service behind a
   fault-injecting proxy with a server kill): an independent audit counts lost and duplicated
   samples (every accepted id held exactly once with the very (x, y) it was accepted with);
2. checkpoints of the networked model at arbitrary moments (transfers in flight, pending samples,
   outboxes) and of a model stopped by Theorem 2;
3. time inputs: ``tick(inf)``, ``tick(1e9)``, ``tick(nan)``, a clock running backwards, each
   under a watchdog, must raise at once and leave the model unchanged;
4. controllers on NaN / inf / huge observations, a NaN feedforward and invalid ``u_max`` on every
   env's dynamics (CTC + PD with and without learned feedforward, feedback linearisation, the FES
   map controller and PID): every action returned is finite and within its saturation;
5. online learners (residual learner, FES stimulation map and its controller) fed outliers
   (u = 1e300, huge accelerations, wild angles) between normal samples;
6. LoG-GP splits on values 1e200 apart and with length scale 1e-160, and an injected failing
   factorisation (the split must be all-or-nothing);
7. the exact GP on 1,500 duplicated inputs with noise std 1e-7 against the exact duplicate
   reduction (a well-conditioned 30 x 30 numpy solve), and its LML at targets of 1e200;
8. corrupted checkpoints (4 KiB of flipped bytes, an all-NaN buffer, a looping tree pointer) of
   every model: rejected, and the model bit-identical afterwards; deep copy and pickle;
9. latency cliffs: one prediction at a point holding 1e5 samples, eq. (6) continuity there and
   at split boundaries, tree depth and update median on a monotone time input (40k samples);
10. envs: ``reset`` with a NaN option, an unknown option, actions of 1.7e308, complex actions and
    NaN actions, on every registered env id.

Prints a table, then ends stdout with one JSON line ``{"bench": "faults", ...}``; the counts
(``lost_samples``, ``duplicated_samples``, ``nonfinite_actions``,
``state_changed_on_rejected_load``) are sums of what the scenarios measured. ``failed`` names the
scenarios that did not pass. Single-threaded torch; timings are wall-clock on a shared machine
(the load average is printed with them).
"""

from __future__ import annotations

import argparse
import copy
import io
import json
import math
import os
import pickle
import signal
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from typing import Any, Self


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--dense-n", type=int, default=100_000, help="samples at one point (dense-point cliff)")
    ap.add_argument("--monotone-n", type=int, default=40_000, help="samples of the monotone time input")
    ap.add_argument("--zmq-seconds", type=float, default=6.0, help="simulated seconds of the ZeroMQ fault run")
    ap.add_argument("--no-zmq", action="store_true", help="skip the ZeroMQ service scenario")
    ap.add_argument("--only", default=None, help="run the scenario functions whose name contains this")
    return ap


if __name__ == "__main__":
    build_parser().parse_args()  # answers --help (and rejects bad arguments) before the heavy imports below

import numpy as np
import torch

F64 = torch.float64
Row = dict[str, Any]
SCENARIOS: list[Callable[[argparse.Namespace], Iterator[Row]]] = []
COUNTS = ("lost_samples", "duplicated_samples", "nonfinite_actions", "state_changed_on_rejected_load")


def scenario(fn: Callable[[argparse.Namespace], Iterator[Row]]) -> Callable[[argparse.Namespace], Iterator[Row]]:
    SCENARIOS.append(fn)
    return fn


class Watchdog:
    """SIGALRM after ``seconds``: a call that never returns (the old ``tick(inf)``) fails its scenario."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def __enter__(self) -> Self:
        def fire(*_: object) -> None:
            raise TimeoutError(f"did not return within {self.seconds:g} s")

        self._old = signal.signal(signal.SIGALRM, fire)
        signal.setitimer(signal.ITIMER_REAL, self.seconds)
        return self

    def __exit__(self, *exc: object) -> None:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, self._old)


def raises(fn: Callable[[], Any], exc: type[BaseException] | tuple[type[BaseException], ...] = ValueError) -> bool:
    try:
        fn()
    except exc:
        return True
    return False


# ==================================================================================== networked
NET_B, NET_TD, NET_P, NET_DT = 2000.0, 0.05, 3.0, 0.01


class Circle:
    """Reference x_ref(ts [J]) -> [J, 2] on the unit circle, period 3 s (picklable)."""

    def __call__(self, ts: torch.Tensor) -> torch.Tensor:
        w = 2 * math.pi / NET_P
        return torch.stack([torch.cos(w * ts), torch.sin(w * ts)], -1).to(F64)


def net_model(links: Any = None, m_bar: float = 300, stop_rule: str = "none", m_growth: int | None = None, remote: Any = None) -> Any:
    from rehyb_torch.networked import GPHyper, NetworkConfig, NetworkedLoGGP

    cfg = NetworkConfig(m_bar=m_bar, bandwidth=NET_B, delay=NET_TD, n_bar=20, period=NET_P, n_s=50, stop_rule=stop_rule, m_growth=m_growth)
    return NetworkedLoGGP(GPHyper((0.5, 0.5), 1.0, 0.05), 1, cfg, reference=Circle(), theta_const=0.15, L_ref=2.1, links=links, remote=remote)


def faulty_pair(seed: int, up: dict[str, Any] | None = None, down: dict[str, Any] | None = None) -> tuple[Any, Any]:
    """Uplink and downlink, each a :class:`FaultyLink` around a simulated link (``None``: no faults)."""
    from rehyb_torch.networked import FaultyLink, SimulatedLink

    return (FaultyLink(SimulatedLink(NET_B, NET_TD), seed=seed, **(up or {})),
            FaultyLink(SimulatedLink(NET_B, NET_TD), seed=seed + 100, **(down or {})))


def net_sample(k: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    w = 2 * math.pi / NET_P
    t = k * NET_DT
    x = torch.tensor([math.cos(w * t), math.sin(w * t)], dtype=F64) + 0.05 * torch.randn(2, generator=gen, dtype=F64)
    return x, (torch.sin(x[0]) + torch.cos(x[1])).reshape(1) + 0.05 * torch.randn(1, generator=gen, dtype=F64)


def net_drive(model: Any, k0: int, k1: int, log: dict[int, tuple[torch.Tensor, torch.Tensor]], gen: torch.Generator,
              learn: bool = True) -> dict[str, int]:
    """Ticks k0..k1-1 (10 ms): tick, predict, observe; ``log`` gets every accepted sample."""
    bad = {"link_not_ok_ticks": 0, "nonfinite_predictions": 0}
    for k in range(k0, k1):
        t = k * NET_DT
        info = model.tick(t)
        bad["link_not_ok_ticks"] += int(not info["link_ok"])
        x, y = net_sample(k, gen)
        mu, var = model.predict(x)
        bad["nonfinite_predictions"] += int(not (bool(torch.isfinite(mu).all()) and math.isfinite(float(var))))
        if learn and model.observe(x, y, t):
            log[model.n_samples - 1] = (x, y)
    return bad


def net_settle(model: Any, k0: int, max_seconds: float = 20.0) -> int:
    """Fault-free ticks without data until every transfer is acknowledged; returns the tick reached."""
    gen = torch.Generator().manual_seed(99)
    k = k0
    while k < k0 + int(max_seconds / NET_DT):
        net_drive(model, k, k + 1, {}, gen, learn=False)
        k += 1
        if k - k0 > 200 and not model.local.outbox and not model._cloud_outbox and not model.suspended:
            break
    return k


def net_audit(model: Any, log: dict[int, tuple[torch.Tensor, torch.Tensor]]) -> dict[str, int]:
    """Independent audit: every accepted id held exactly once, with the (x, y) it was accepted with."""
    held: dict[int, list[tuple[torch.Tensor, torch.Tensor]]] = {}
    for leaf in model.all_leaves().values():
        for i in range(leaf.n):
            held.setdefault(int(leaf.ids[i]), []).append((leaf.X[i], leaf.Y[i]))
    transit, staged = model._owned_messages()
    for buf in [model.local.pending, model._parked] + [m.samples for m in transit + staged]:
        for x, y, sid in zip(buf.X, buf.Y, buf.ids):
            held.setdefault(int(sid), []).append((x, y))
    accepted = set(log) | set(range(model.n_samples))
    lost = sum(1 for sid in accepted if sid not in held)
    dup = sum(len(v) - 1 for v in held.values())
    altered = sum(1 for sid, (x, y) in log.items() if sid in held and not (torch.equal(held[sid][0][0], x) and torch.equal(held[sid][0][1], y)))
    own = model.audit()
    return {"lost_samples": lost, "duplicated_samples": dup, "altered_samples": altered, "accepted": len(log),
            "model_audit_lost": own["lost_samples"], "model_audit_dup": own["duplicated_samples"]}


def _faults_off(*links: Any) -> None:
    for link in links:
        link.p = {k: 0.0 for k in link.p}


def _net_fault_row(name: str, up: dict[str, Any] | None, down: dict[str, Any] | None, seed: int, counter: str) -> Row:
    links = faulty_pair(seed, up, down)
    model = net_model(links=links)
    log: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    gen = torch.Generator().manual_seed(seed)
    bad = net_drive(model, 0, 300, log, gen)  # 3 s of learning under faults
    more = net_drive(model, 300, 600, log, gen, learn=False)  # faults go on, no new data
    _faults_off(*links)
    net_settle(model, 600)
    a = net_audit(model, log)
    injected = sum(link.counts[counter] for link in links)
    settled = not (model.local.outbox or model._cloud_outbox)
    ok = (a["lost_samples"] == 0 and a["duplicated_samples"] == 0 and a["altered_samples"] == 0 and injected > 0 and settled
          and a["model_audit_lost"] == 0 and a["model_audit_dup"] == 0 and bad["nonfinite_predictions"] + more["nonfinite_predictions"] == 0
          and model.stats.uploaded_samples > 0 and model.stats.downloaded_samples > 0)
    return {"name": name, "passed": ok, "lost_samples": a["lost_samples"], "duplicated_samples": a["duplicated_samples"],
            "altered": a["altered_samples"], counter: injected, "accepted": a["accepted"],
            "retransmissions": model.counters["retransmissions"], "duplicates_ignored": model.counters["duplicates_ignored"],
            "invariant_checks": model.counters["invariant_checks"], "settled": settled}


@scenario
def net_transport_faults(args: argparse.Namespace) -> Iterator[Row]:
    """Each injected fault alone, on one link or both, then recovery and audit."""
    yield _net_fault_row("net_drop_upload", {"drop": 0.35}, None, 1, "dropped")
    yield _net_fault_row("net_drop_download", None, {"drop": 0.35}, 2, "dropped")
    yield _net_fault_row("net_duplicate", {"duplicate": 0.5}, {"duplicate": 0.5}, 3, "duplicated")
    yield _net_fault_row("net_delay", {"delay": 0.5, "delay_s": 0.3}, {"delay": 0.5, "delay_s": 0.3}, 4, "delayed")
    yield _net_fault_row("net_reorder", {"reorder": 0.5}, {"reorder": 0.5}, 5, "reordered")
    every = {"drop": 0.2, "duplicate": 0.2, "reorder": 0.2, "delay": 0.2, "delay_s": 0.2}
    yield _net_fault_row("net_all_faults", every, every, 6, "dropped")


@scenario
def net_remote_down(args: argparse.Namespace) -> Iterator[Row]:
    """The remote is unreachable for 2 s (and, separately, for 5 s)."""
    for name, (t0, t1), seed in (("net_remote_down_2s", (3.0, 5.0), 7), ("net_remote_down_5s", (2.0, 7.0), 8)):
        links = faulty_pair(seed, {"outages": [(t0, t1)]}, {"outages": [(t0, t1)]})
        model = net_model(links=links)
        log: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        gen = torch.Generator().manual_seed(seed)
        bad = net_drive(model, 0, int((t1 + 4.0) / NET_DT), log, gen)
        resumed = model.learning and not model.suspended
        net_settle(model, int((t1 + 4.0) / NET_DT))
        a = net_audit(model, log)
        refused = sum(link.refused for link in links)
        ok = (a["lost_samples"] == 0 and a["duplicated_samples"] == 0 and a["altered_samples"] == 0 and refused > 0
              and bad["link_not_ok_ticks"] > 0 and resumed and model.counters["send_errors"] > 0)
        yield {"name": name, "passed": ok, "lost_samples": a["lost_samples"], "duplicated_samples": a["duplicated_samples"],
               "sends_refused": refused, "ticks_flagged_link_down": bad["link_not_ok_ticks"],
               "refused_while_down": model.counters["refused_link"], "resumed": resumed, "accepted": a["accepted"]}


def _roundtrip(model: Any, fresh: Any) -> Any:
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    return fresh


@scenario
def net_checkpoints(args: argparse.Namespace) -> Iterator[Row]:
    """Save/load at arbitrary moments (incl. mid-transfer), stopped model, schedule."""
    links = faulty_pair(11, {"drop": 0.2, "duplicate": 0.2}, {"drop": 0.2, "duplicate": 0.2})
    model = net_model(links=links)
    log: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    gen = torch.Generator().manual_seed(11)
    fixed = {57, 133, 190, 241, 302, 377, 610}
    mid = mismatches = pending_seen = reloads = with_pending = last = 0
    probe = torch.tensor([0.3, 0.9], dtype=F64)
    k = 0
    for k in range(900):
        net_drive(model, k, k + 1, log, gen)
        has_pending = len(model.local.pending) > 0
        if not (k in fixed or (has_pending and with_pending < 4 and k - last > 40)):
            continue
        last, reloads = k, reloads + 1
        with_pending += int(has_pending)
        mid += int(bool(model.local.outbox or model._cloud_outbox or model.up.in_transit() or model.down.in_transit()))
        pending_seen += len(model.local.pending)
        fresh = _roundtrip(model, net_model(links=faulty_pair(100 + k, {"drop": 0.2, "duplicate": 0.2}, {"drop": 0.2, "duplicate": 0.2})))
        same = (fresh.sample_locations() == model.sample_locations() and len(fresh.local.pending) == len(model.local.pending)
                and (fresh._j, fresh._next_boundary, fresh.n_samples, fresh.learning) == (model._j, model._next_boundary, model.n_samples, model.learning)
                and sorted(fresh.local.outbox) == sorted(model.local.outbox)
                and torch.equal(fresh.predict(probe)[0], model.predict(probe)[0]))
        mismatches += int(not same)
        model = fresh  # go on with the reloaded copy: its outboxes resend what the old links held
    k += 1
    net_drive(model, k, k + 200, log, gen)
    _faults_off(model.up, model.down)
    net_settle(model, k + 200)
    a = net_audit(model, log)
    ok = a["lost_samples"] == a["duplicated_samples"] == a["altered_samples"] == mismatches == 0 and mid > 0 and with_pending > 0
    yield {"name": "net_save_load_any_moment", "passed": ok,
           "lost_samples": a["lost_samples"], "duplicated_samples": a["duplicated_samples"], "reloads": reloads, "reloads_mid_transfer": mid,
           "reloads_with_pending": with_pending,
           "pending_at_saves": pending_seen, "state_mismatches": mismatches, "accepted": a["accepted"]}
    # a model stopped by Theorem 2 stays stopped after reload, at the same schedule position
    m = net_model(m_bar=600, stop_rule="theorem2", m_growth=120)
    log2: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    g2 = torch.Generator().manual_seed(12)
    net_drive(m, 0, 1500, log2, g2)
    fresh = _roundtrip(m, net_model(m_bar=600, stop_rule="theorem2", m_growth=120))
    same = (fresh.learning, fresh.stop_time, fresh._j, fresh._next_boundary) == (m.learning, m.stop_time, m._j, m._next_boundary)
    fresh.tick(15.0)
    x, y = net_sample(1500, g2)
    refused = fresh.observe(x, y, 15.0) is False
    ok = (not m.learning) and same and refused
    yield {"name": "net_stopped_model_reload", "passed": ok, "stop_reason": m.stop_reason, "stop_time": m.stop_time,
           "schedule_restored": same, "refuses_after_reload": refused}


@scenario
def net_zmq_service(args: argparse.Namespace) -> Iterator[Row]:
    """Over the real transport: ZeroMQ server process, fault-injecting proxy, server kill/restart."""
    if args.no_zmq:
        return
    import shutil
    import tempfile

    from rehyb_torch.networked import GPHyper, ShapedLink
    from rehyb_torch.networked.remote import (
        FaultProxy,
        MessageCodec,
        ServerProcess,
        ZmqClient,
        ZmqLink,
        ZmqRemoteStore,
    )

    tmp = tempfile.mkdtemp(prefix="rehyb-faults-")
    srv = ServerProcess(os.path.join(tmp, "cloud.sqlite")).start()
    proxy = FaultProxy(srv.endpoint, drop=0.02, duplicate=0.04, reorder=0.04, delay=0.04, delay_s=0.02, seed=0).start()
    try:
        codec = MessageCodec(20, 2, 1, GPHyper((0.5, 0.5), 1.0, 0.05))
        client = ZmqClient(proxy.endpoint, timeout_s=0.1, retries=2)
        links = (ShapedLink(ZmqLink(client, "up", codec), NET_B, NET_TD), ShapedLink(ZmqLink(client, "down", codec), NET_B, NET_TD))
        model = net_model(links=links, remote=ZmqRemoteStore(client, codec))
        log: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        gen = torch.Generator().manual_seed(13)
        n = int(args.zmq_seconds / NET_DT)
        k = 0
        for k in range(n):
            if k == int(0.4 * n):
                srv.kill()
            if k == int(0.55 * n):
                srv.restart()
            if k == int(0.8 * n):
                proxy.p = {q: 0.0 for q in proxy.p}
            net_drive(model, k, k + 1, log, gen)
        deadline = time.monotonic() + 60.0
        k += 1
        while (model.local.outbox or model._cloud_outbox or model.suspended) and time.monotonic() < deadline:
            net_drive(model, k, k + 1, log, gen, learn=False)
            k += 1
        a = net_audit(model, log)
        counts = dict(proxy.counts)
        settled = not (model.local.outbox or model._cloud_outbox)
        yield {"name": "net_zmq_proxy_server_kill", "passed": a["lost_samples"] == a["duplicated_samples"] == a["altered_samples"] == 0 and settled,
               "lost_samples": a["lost_samples"], "duplicated_samples": a["duplicated_samples"], "accepted": a["accepted"],
               "server_restarts": srv.restarts, "settled": settled, **{f"proxy_{q}": v for q, v in counts.items()}}
    finally:
        proxy.stop()
        srv.stop()
        shutil.rmtree(tmp, ignore_errors=True)


@scenario
def net_time_inputs(args: argparse.Namespace) -> Iterator[Row]:
    """Bad clocks raise at once (watchdog 5 s) and leave the model unchanged."""
    from rehyb_torch.networked.scheme import _digest

    model = net_model()
    log: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    net_drive(model, 0, 50, log, torch.Generator().manual_seed(14))
    x, y = net_sample(50, torch.Generator().manual_seed(15))
    cases = {"time_tick_inf": lambda: model.tick(math.inf), "time_tick_1e9": lambda: model.tick(1e9),
             "time_tick_nan": lambda: model.tick(math.nan), "time_clock_backwards": lambda: model.tick(0.1),
             "time_observe_backwards": lambda: model.observe(x, y, 0.2), "time_observe_nan": lambda: model.observe(x, y, math.nan)}
    for name, call in cases.items():
        before = _digest(model.get_extra_state())
        t0 = time.perf_counter()
        err = ""
        try:
            with Watchdog(5.0):
                call()
            rejected = False
        except ValueError as e:
            rejected, err = True, str(e)[:60]
        except TimeoutError as e:
            rejected, err = False, str(e)
        ms = (time.perf_counter() - t0) * 1e3
        unchanged = _digest(model.get_extra_state()) == before
        yield {"name": name, "passed": rejected and unchanged, "rejected": rejected, "ms": round(ms, 3), "unchanged": unchanged,
               "state_changed_on_rejected_load": 0, "error": err}


# ================================================================================= controllers
def _obs_battery(dof: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Observations ``[B, 5 d + 1]``: crafted faults plus random rows mixing plausible and wild values."""
    n = 5 * dof + 1
    rows = [np.full(n, np.nan), np.full(n, np.inf), np.full(n, -np.inf), np.full(n, 1.7e308), np.full(n, -1e308), np.full(n, 1e6), np.full(n, -1e6)]
    for block in range(5):
        for v in (np.nan, np.inf, 1e160, -1e160, 1e300, 5e-324, -0.0):
            r = np.zeros(n)
            r[block * dof:(block + 1) * dof] = v
            rows.append(r)
    pool = np.array([np.nan, np.inf, -np.inf, 1e160, -1e160, 1e308, 1e6, -1e6 + 1, 0.0, -0.0, 5e-324])
    for _ in range(150):
        r = rng.normal(0.0, 1.0, n) * rng.choice([1e-3, 1.0, 10.0, 1e3, 1e5])
        mask = rng.random(n) < 0.2
        r[mask] = rng.choice(pool, int(mask.sum()))
        rows.append(r)
    obs = np.stack(rows)
    plausible = np.isfinite(obs).all(1) & (np.abs(obs) <= 1e6).all(1)
    return obs, plausible


class _LinearFF:
    """Stand-in learned model: ``predict(x) -> (x @ W, 1)`` or a constant ``value``."""

    def __init__(self, n_in: int, dof: int, value: float | None = None) -> None:
        self.W = torch.randn(n_in, dof, generator=torch.Generator().manual_seed(n_in), dtype=F64)
        self.value = value

    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m = x @ self.W
        if self.value is not None:
            m = torch.full_like(m, self.value)
        return m, torch.ones_like(m)


@scenario
def controllers(args: argparse.Namespace) -> Iterator[Row]:
    """Every action finite and saturated, or a clear ValueError; invalid limits rejected."""
    import gymnasium as gym

    import rehyb_envs  # noqa: F401
    from rehyb_torch.control import (
        CTCPD,
        GAINS_TABLE_I,
        FeedbackLinearization,
        saturate,
    )

    rng = np.random.default_rng(0)
    g = GAINS_TABLE_I["tuned"]
    for env_id in ("rehyb/Manipulandum-v0", "rehyb/TwoLinkArm-v0", "rehyb/ExoArm4-v0"):
        env = gym.make(env_id).unwrapped
        dyn, d, um = env.dynamics, env.dof, np.asarray(env.u_max, dtype=np.float64)
        ctrls = {"ctc": CTCPD(dyn, g.kp, g.kd, u_max=um), "ctc_ff": CTCPD(dyn, g.kp, g.kd, feedforward=_LinearFF(3 * d, d), u_max=um),
                 "fl": FeedbackLinearization(dyn, 400.0, 1.0, u_max=um),
                 "fl_model": FeedbackLinearization(dyn, 400.0, 1.0, model=_LinearFF(2 * d, d), u_max=um)}
        obs, plausible = _obs_battery(d, rng)
        nonfinite = out_of_range = rejected_plausible = raised = calls = 0
        for c in ctrls.values():
            for o, p in zip(obs, plausible):
                calls += 1
                try:
                    u = np.asarray(c.act(o), dtype=np.float64)
                except ValueError:
                    raised += 1
                    rejected_plausible += int(p)
                    continue
                nonfinite += int(not np.isfinite(u).all())
                out_of_range += int(bool(np.isfinite(u).all()) and not (np.abs(u) <= um).all())
        # NaN / inf feedforward must raise; a huge finite one is clipped
        ff_passed = 0
        for value in (math.nan, math.inf, -math.inf, 1e300):
            for c in (CTCPD(dyn, g.kp, g.kd, feedforward=_LinearFF(3 * d, d, value), u_max=um),
                      FeedbackLinearization(dyn, 400.0, 1.0, model=_LinearFF(2 * d, d, value), u_max=um)):
                calls += 1
                try:
                    u = np.asarray(c.act(np.zeros(5 * d + 1)), dtype=np.float64)
                except ValueError:
                    continue
                ff_passed += int(not math.isfinite(value))
                nonfinite += int(not np.isfinite(u).all())
                out_of_range += int(bool(np.isfinite(u).all()) and not (np.abs(u) <= um).all())
        # invalid limits
        accepted_bad_limits = 0
        for bad in (-1.0, 0.0, math.nan, math.inf, [1.0] * (d - 1) + [-2.0], "x"):
            accepted_bad_limits += int(not raises(lambda b=bad, dy=dyn: CTCPD(dy, g.kp, g.kd, u_max=b)))
            accepted_bad_limits += int(not raises(lambda b=bad, dy=dyn: FeedbackLinearization(dy, 400.0, 1.0, u_max=b)))
        sat_nan = raises(lambda d=d, um=um: saturate(torch.full((d,), math.nan, dtype=F64), torch.as_tensor(um)))
        ok = nonfinite == out_of_range == rejected_plausible == ff_passed == accepted_bad_limits == 0 and sat_nan
        yield {"name": f"controllers_{env_id.split('/')[1].split('-')[0]}", "passed": ok, "calls": calls, "raised": raised,
               "nonfinite_actions": nonfinite + out_of_range, "nonfinite": nonfinite, "beyond_saturation": out_of_range,
               "plausible_rejected": rejected_plausible, "nonfinite_ff_passed": ff_passed, "bad_limits_accepted": accepted_bad_limits,
               "saturate_rejects_nan": sat_nan}
    # FES: the map controller and the PID on sensor faults must command finite stimulation in [0, stim_max]
    from rehyb_torch.fes import (
        ElbowDynamics,
        MapController,
        OnlineStimulationMap,
        PIDStimController,
    )

    cal = _fes_calibration()
    fes = {"fes_map": MapController(ElbowDynamics(), OnlineStimulationMap(cal, upper=(2.6, 5.0, 60.0, 30.0)), cal, dt=0.02),
           "fes_pid": PIDStimController(dt=0.02)}
    nonfinite = raised = calls = 0
    for c in fes.values():
        for k in range(120):
            obs, a = _fes_tick(k)
            if k % 3 == 1:
                j = int(rng.integers(0, 7))
                obs[j] = float(rng.choice([np.nan, np.inf, -np.inf, 1e300, -1e160]))
            if k % 7 == 3:
                a = float(rng.choice([np.nan, 1e300, -1e8]))
            calls += 1
            try:
                s, _ = c.step(obs, a)
            except ValueError:
                raised += 1
                continue
            nonfinite += int(not (math.isfinite(s) and 0.0 <= s <= 60.0))
    yield {"name": "controllers_FESElbow", "passed": nonfinite == 0 and raised == 0, "calls": calls, "raised": raised,
           "nonfinite_actions": nonfinite}


# ================================================================================ learner outliers
def _fes_calibration() -> Any:
    from rehyb_torch.fes import RecruitmentCurveMap

    current = torch.linspace(15.0, 48.0, 12, dtype=F64)
    q = torch.linspace(0.1, 1.3, 12, dtype=F64)
    return RecruitmentCurveMap().fit(current, q, 0.08 * torch.relu(current - 22.0) + 0.1, grid=331)


def _fes_tick(k: int) -> tuple[list[float], float]:
    t = 0.02 * k
    q = 0.95 - 0.6 * math.cos(2 * math.pi * t / 6.0)
    qd = 0.6 * (2 * math.pi / 6.0) * math.sin(2 * math.pi * t / 6.0)
    return [q, qd, q + 0.01, qd, 0.0, t, 30.0 + 5.0 * math.sin(t)], 0.2 * math.sin(3 * t)


def _two_link() -> Any:
    from rehyb_torch.dynamics import PlanarTwoLink, PlanarTwoLinkParams

    return PlanarTwoLink(PlanarTwoLinkParams.uniform_rods(m=1.3, l=0.7, g=9.81, gravity="-y"))


def _patient(q: np.ndarray, qd: np.ndarray, t: float) -> np.ndarray:
    return np.array([-3.0 * q[0] - 0.8 * qd[0] + 0.05 * t, 2.0 * math.sin(2 * q[1]) - 0.5 * qd[1]])


@scenario
def learner_outliers(args: argparse.Namespace) -> Iterator[Row]:
    """Outliers between normal samples never poison or break the online learners."""
    from rehyb_torch.control.online_learning import OnlineResidualLearner

    dyn = _two_link()
    rng = np.random.default_rng(1)
    normal = []
    for k in range(300):
        q, qd, qdd = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
        with torch.no_grad():
            u = dyn.inverse_dynamics(torch.from_numpy(q), torch.from_numpy(qd), torch.from_numpy(qdd)).numpy() + _patient(q, qd, 0.01 * k)
        normal.append((q, qd, qdd, 0.01 * k, u))
    y_max = float(np.max(np.abs([_patient(q, qd, t) for q, qd, _, t, _ in normal])))
    bound = 2.0 * y_max  # predictions at normal states within twice the largest normal label

    def outliers(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, t: float, u: np.ndarray) -> list[tuple[Any, ...]]:
        return [(q, qd, qdd, t, np.array([1e300, 0.0])), (q, qd, qdd, t, np.array([-1e300, 1e300])),
                (q, qd, qdd, t, np.array([3e30, -1e20])), (q, qd, np.array([1e300, 0.0]), t, u),
                (q, qd, np.array([0.0, 4e4]), t, u), (q, qd, np.array([-1e6, 1e6]), t, u),
                (np.array([1e6, 0.0]), qd, qdd, t, u), (q, np.array([0.0, -1e200]), qdd, t, u)]

    for tag, kw in (("default", {}), ("fixed_hyper", {"hyper_update": None})):
        learner = OnlineResidualLearner(dyn, 2, accel_feature="filtered", n_bar=30, **kw)
        raised_normal = learned_outliers = raised_ff = 0
        n_out = 0
        worst = 0.0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            for k, (q, qd, qdd, t, u) in enumerate(normal):
                if k % 25 == 10:
                    for bad in outliers(q, qd, qdd, t, u):
                        n_out += 1
                        before = int(learner.num_updates)
                        try:
                            learner.observe(*bad, qdd_ref=qdd)
                        except ValueError:
                            pass
                        learned_outliers += int(learner.num_updates) - before
                try:
                    learner.observe(q, qd, qdd, t, u, qdd_ref=qdd)
                except (ValueError, RuntimeError):
                    raised_normal += 1
                if k % 5 == 0:
                    try:
                        mu = learner.feedforward(q, qd, t, qdd)
                        worst = max(worst, float(mu.abs().max()))
                    except (ValueError, RuntimeError):
                        raised_ff += 1
        ok = raised_normal == raised_ff == learned_outliers == 0 and worst <= bound
        yield {"name": f"residual_learner_outliers_{tag}", "passed": ok, "outliers": n_out, "outliers_learned": learned_outliers,
               "normal_raised": raised_normal, "feedforward_raised": raised_ff, "max_abs_ff_normal": round(worst, 4),
               "bound": round(bound, 4), "rejected": int(learner.num_rejected)}
    # time is a monotone input: a normal one-hour session (one sample per second) must never be refused
    learner = OnlineResidualLearner(dyn, 2, accel_feature="reference", n_bar=30, hyper_update=None)
    raised, first = 0, None
    for k in range(3600):
        q, qd, qdd, _, u = normal[k % len(normal)]
        try:
            learner.observe(q, qd, qdd, float(k), u, qdd_ref=qdd)
            learner.feedforward(q, qd, float(k), qdd)
        except (ValueError, RuntimeError):
            raised += 1
            first = float(k) if first is None else first
    yield {"name": "residual_learner_one_hour_session", "passed": raised == 0, "ticks": 3600, "ticks_raised": raised,
           "first_raise_at_s": first if first is not None else "-"}
    # the FES map: wild samples are refused; the controller keeps working after a huge acceleration
    from rehyb_torch.fes import ElbowDynamics, MapController, OnlineStimulationMap

    cal = _fes_calibration()
    m = OnlineStimulationMap(cal, upper=(2.6, 5.0, 60.0, 30.0))
    learned_bad = raised = 0
    for k in range(60):
        obs, _ = _fes_tick(k)
        q, qd, t, stim = obs[0], obs[1], obs[5], obs[6]
        tau = 0.08 * max(stim - 22.0, 0.0) + 0.1 + 0.5 * q
        if k % 10 == 5:
            for bad in ((q, qd, stim, t, 1e300), (q, qd, 1e200, t, tau), (1e6, qd, stim, t, tau), (q, -1e300, stim, t, tau)):
                learned_bad += int(m.update(*bad) is not False)
        try:
            m.update(q, qd, stim, t, tau)
        except ValueError:
            raised += 1
    p, _ = m.predict(torch.tensor([0.5, 1.0]), 0.0, 35.0, 1.0)
    yield {"name": "fes_map_outliers", "passed": learned_bad == raised == 0 and bool(torch.isfinite(p).all()) and float(p.abs().max()) < 5.0,
           "outliers_learned": learned_bad, "normal_raised": raised, "n_outliers": int(m.n_outliers), "max_abs_pred": round(float(p.abs().max()), 4)}
    ctrl = MapController(ElbowDynamics(), OnlineStimulationMap(cal, upper=(2.6, 5.0, 60.0, 30.0)), cal, dt=0.02)
    raised = bad_out = 0
    for k in range(70):
        obs, a = _fes_tick(k)
        try:
            s, _ = ctrl.step(obs, 1e300 if k == 5 else a)
            bad_out += int(not (math.isfinite(s) and 0.0 <= s <= 60.0))
        except (ValueError, RuntimeError):
            raised += 1
    yield {"name": "fes_controller_acceleration_spike", "passed": raised == bad_out == 0, "ticks_raised_after_spike": raised,
           "nonfinite_actions": bad_out, "n_outliers": int(ctrl.n_outliers)}


# ==================================================================================== LoG-GP splits
def _loggp_counts_ok(m: Any) -> bool:
    return sum(int(m.export_leaf(leaf)["X"].shape[0]) for leaf in m.leaf_ids()) == m.num_samples


@scenario
def loggp_splits(args: argparse.Namespace) -> Iterator[Row]:
    """Splits on extreme finite inputs complete (or refuse the sample) atomically."""
    from rehyb_torch.loggp import LoGGP

    g = torch.Generator().manual_seed(0)
    X = torch.randn(60, 2, generator=g, dtype=F64)
    X[::2, 0] += 1e200
    Y = torch.randn(60, 1, generator=g, dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m = LoGGP(2, 1, n_bar=10, overlap_ratio=0.1, noise_std=0.1)
        m.update(X, Y)
        mu, var = m.predict(X)
    ok = m.num_samples + m.num_refused == 60 and _loggp_counts_ok(m) and bool(torch.isfinite(mu).all() and torch.isfinite(var).all())
    yield {"name": "loggp_split_values_1e200_apart", "passed": ok, "samples": m.num_samples, "refused": m.num_refused, "leaves": m.num_leaves}
    X = torch.randn(45, 3, generator=g, dtype=F64)
    Y = torch.randn(45, 2, generator=g, dtype=F64)
    sf, sn = 1.3, 0.4
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m = LoGGP(3, 2, n_bar=8, overlap_ratio=0.1, lengthscale=1e-160, signal_std=sf, noise_std=sn)
        m.update(X, Y)
        err = 0.0
        for leaf in m.leaf_ids():  # closed form: K = (sf^2 + sn^2) I, mean at a training point sf^2 / (sf^2 + sn^2) y
            e = m.export_leaf(leaf)
            mu_l, _ = m.predict(e["X"], leaves=[leaf])
            err = max(err, float((mu_l - sf**2 / (sf**2 + sn**2) * e["Y"]).abs().max()))
    ok = m.num_samples + m.num_refused == 45 and _loggp_counts_ok(m) and err < 1e-10
    yield {"name": "loggp_split_lengthscale_1e-160", "passed": ok, "samples": m.num_samples, "refused": m.num_refused,
           "leaves": m.num_leaves, "max_err_vs_closed_form": err}
    # injected failure: every factorisation fails during the split -> refused, state bit-identical
    X = torch.randn(10, 2, generator=g, dtype=F64)
    m = LoGGP(2, 1, n_bar=10, overlap_ratio=0.1)
    m.update(X, torch.randn(10, 1, generator=g, dtype=F64))
    before = {k: v.clone() for k, v in m.state_dict().items() if k not in ("meta", "checksum")}
    real = m._be.cholesky, m._be.trial_factor
    m._be.cholesky = lambda K: None  # every factorisation the split can use fails
    m._be.trial_factor = lambda K, y: None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            m.update(X[0] + 0.1, torch.zeros(1, dtype=F64))
    finally:
        m._be.cholesky, m._be.trial_factor = real
    after = {k: v for k, v in m.state_dict().items() if k not in ("meta", "checksum")}
    same = before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    yield {"name": "loggp_split_failure_is_atomic", "passed": same and m.num_refused == 1 and m.num_samples == 10,
           "refused": m.num_refused, "state_unchanged": same, "state_changed_on_rejected_load": 0}


# ======================================================================================= exact GP
@scenario
def exact_gp(args: argparse.Namespace) -> Iterator[Row]:
    """Duplicated inputs with noise 1e-7 against the exact duplicate reduction; LML at 1e200."""
    from rehyb_torch.gp import ExactGP, NumericalWarning

    g = torch.Generator().manual_seed(0)
    reps = 50
    U = torch.rand(30, 2, generator=g, dtype=F64) * 4 - 2
    X = U.repeat(reps, 1)  # 1,500 inputs, each duplicated 50 times
    Y = torch.sin(X[:, :1]) + 0.3 * X[:, 1:] + 1e-7 * torch.randn(X.shape[0], 1, generator=g, dtype=F64)
    Xs = torch.rand(20, 2, generator=g, dtype=F64) * 4 - 2
    ls, s2 = 0.7, 1e-14

    def k(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.exp(-0.5 * (((a[:, None] - b[None]) / ls) ** 2).sum(-1))

    # m duplicates with noise s^2 act exactly like one observation of their mean with noise s^2 / m
    u = U.numpy()
    Kt = k(u, u) + s2 / reps * np.eye(30)
    oracle = k(Xs.numpy(), u) @ np.linalg.solve(Kt, Y.numpy().reshape(reps, 30, 1).mean(0))
    gp = ExactGP(2, 1, noise_std=1e-7)
    gp.kernel.lengthscale = ls
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        gp.set_data(X, Y)
    loud = any(issubclass(x.category, NumericalWarning) for x in w) and gp.jitter_events >= 1
    err = float(np.abs(gp.predict(Xs)[0].numpy() - oracle).max())
    yield {"name": "exact_gp_duplicates_noise_1e-7", "passed": err < 1e-6 and loud, "max_err_vs_oracle": err,
           "oracle_cond": float(np.linalg.cond(Kt)), "jitter_added": float(gp.jitter_added), "jitter_warned": loud}
    Xb = torch.rand(20, 1, generator=g, dtype=F64)
    Yb = 1e200 * (1 + torch.rand(20, 1, generator=g, dtype=F64))
    gp = ExactGP(1, 1, noise_std=0.1).set_data(Xb, Yb)
    mean, var = gp.predict(Xb)
    try:
        lml = gp.log_marginal_likelihood()
        outcome = "finite" if bool(torch.isfinite(lml).all()) else "nonfinite"
    except ValueError:
        outcome = "ValueError"
    ok = outcome in ("finite", "ValueError") and bool(torch.isfinite(mean).all() and torch.isfinite(var).all())
    yield {"name": "exact_gp_lml_targets_1e200", "passed": ok, "lml": outcome, "predict_finite": bool(torch.isfinite(mean).all())}


# ==================================================================================== checkpoints
def _sd_clone(m: torch.nn.Module) -> dict[str, Any]:
    return {k: (v.detach().clone(memory_format=torch.contiguous_format) if isinstance(v, torch.Tensor) else copy.deepcopy(v))
            for k, v in m.state_dict().items()}


def _fingerprint(m: torch.nn.Module) -> Any:
    """Bit-exact view of a model's state (the networked model's extra state by its digest)."""
    return _fingerprint_sd(m.state_dict())


def _fingerprint_sd(sd: dict[str, Any]) -> Any:
    from rehyb_torch.networked.scheme import _digest

    out = {}
    for k, v in sd.items():
        if isinstance(v, torch.Tensor):
            out[k] = (v.dtype, tuple(v.shape), v.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes() if v.numel() else b"")
        else:
            out[k] = _digest(v)
    return out


def _largest_float(sd: dict[str, Any]) -> str:
    keys = [k for k, v in sd.items() if isinstance(v, torch.Tensor) and v.is_floating_point() and v.numel() > 0]
    return max(keys, key=lambda k: sd[k].numel())


def _flip(t: torch.Tensor, nbytes: int = 4096, finite: bool = False) -> None:
    """XOR 0x5A over the first ``nbytes`` bytes of ``t`` (in place); ``finite``: only the four low
    mantissa bytes of each float64 in those bytes, so every value stays finite and close (only a
    checksum can tell)."""
    raw = t.view(-1).view(torch.uint8)
    n = min(nbytes, raw.numel())
    if finite and t.dtype == torch.float64:
        raw[:n].view(-1, 8)[:, :4] ^= 0x5A
    else:
        raw[:n] ^= 0x5A


def _flips(get: Callable[[dict[str, Any]], torch.Tensor]) -> dict[str, Callable[[dict[str, Any], torch.nn.Module], dict[str, Any]]]:
    """The two flipped-bytes corruptions of the tensor ``get(sd)``."""

    def flipped(sd: dict[str, Any], src: torch.nn.Module) -> dict[str, Any]:
        _flip(get(sd))
        return sd

    def flipped_finite(sd: dict[str, Any], src: torch.nn.Module) -> dict[str, Any]:
        _flip(get(sd), finite=True)
        return sd

    return {"flipped_4KiB": flipped, "flipped_4KiB_finite": flipped_finite}


class _Model:
    """One model kind: ``make(seed)`` -> trained model, ``probe(m)`` -> a prediction to compare."""

    def __init__(self, name: str, make: Callable[[int], torch.nn.Module], probe: Callable[[torch.nn.Module], torch.Tensor],
                 corrupt: dict[str, Callable[[dict[str, Any], torch.nn.Module], dict[str, Any]]]) -> None:
        self.name, self.make, self.probe, self.corrupt = name, make, probe, corrupt


def _generic_corruptions() -> dict[str, Callable[[dict[str, Any], torch.nn.Module], dict[str, Any]]]:
    def nan_buffer(sd: dict[str, Any], src: torch.nn.Module) -> dict[str, Any]:
        sd[_largest_float(sd)].fill_(math.nan)
        return sd

    return {**_flips(lambda sd: sd[_largest_float(sd)]), "nan_buffer": nan_buffer}


def _loggp_kind() -> _Model:
    from rehyb_torch.loggp import LoGGP

    def make(seed: int) -> torch.nn.Module:
        g = torch.Generator().manual_seed(seed)
        X = torch.randn(150, 3, generator=g, dtype=F64)
        m = LoGGP(3, 2, n_bar=20, overlap_ratio=0.2, hyper_update="rprop", seed=seed)
        m.update(X, torch.stack([X[:, 0].sin(), X[:, 1] * X[:, 2]], 1))
        return m

    def loop(sd: dict[str, Any], src: torch.nn.Module) -> dict[str, Any]:
        inner = int(torch.nonzero(sd["child"][:, 0] >= 0)[-1])
        sd["child"][inner, 0] = 0  # points back at the root
        sd["checksum"] = torch.tensor([src._crc(sd[k]) for k in src._checksum_names()], dtype=torch.int64)  # resealed
        return sd

    def nan_buffer(sd: dict[str, Any], src: torch.nn.Module) -> dict[str, Any]:
        sd["Y"].fill_(math.nan)
        sd["checksum"] = torch.tensor([src._crc(sd[k]) for k in src._checksum_names()], dtype=torch.int64)
        return sd

    xq = torch.randn(9, 3, generator=torch.Generator().manual_seed(99), dtype=F64)
    return _Model("loggp", make, lambda m: m.predict(xq)[0], {**_flips(lambda sd: sd["X"]), "nan_buffer": nan_buffer, "looping_pointer": loop})


def _exact_kind() -> _Model:
    from rehyb_torch.gp import ExactGP

    def make(seed: int) -> torch.nn.Module:
        g = torch.Generator().manual_seed(seed)
        X = torch.rand(400, 3, generator=g, dtype=F64)
        gp = ExactGP(3, 2, noise_std=0.1)
        gp.set_data(X, torch.stack([torch.sin(3 * X[:, 0]), X[:, 1] * X[:, 2]], -1))
        return gp

    xq = torch.rand(7, 3, generator=torch.Generator().manual_seed(98), dtype=F64)
    return _Model("exact_gp", make, lambda m: m.predict(xq)[0], _generic_corruptions())


def _net_kind() -> _Model:
    from rehyb_torch.networked.scheme import _digest

    def make(seed: int) -> torch.nn.Module:
        m = net_model()
        net_drive(m, 0, 120 + 60 * seed, {}, torch.Generator().manual_seed(seed))
        return m

    def reseal(sd: dict[str, Any]) -> dict[str, Any]:
        ex = sd["_extra_state"]
        ex["digest"] = _digest({k: v for k, v in ex.items() if k != "digest"})
        return sd

    def leaf_rec(sd: dict[str, Any]) -> dict[str, Any]:
        res = sd["_extra_state"]["resident"] or sd["_extra_state"]["remote"]
        return res[max(res, key=lambda k: res[k]["X"].numel())]

    def nan_buffer(sd: dict[str, Any], src: torch.nn.Module) -> dict[str, Any]:
        leaf_rec(sd)["Y"].fill_(math.nan)
        return reseal(sd)

    def loop(sd: dict[str, Any], src: torch.nn.Module) -> dict[str, Any]:
        tr = sd["_extra_state"]["tree"]
        tr["left"][1] = 0
        tr["right"][1] = 0
        return reseal(sd)

    x = torch.tensor([0.4, 0.8], dtype=F64)
    return _Model("networked", make, lambda m: m.predict(x)[0], {**_flips(lambda sd: leaf_rec(sd)["X"]), "nan_buffer": nan_buffer, "looping_pointer": loop})


def _learner_kind() -> _Model:
    from rehyb_torch.control.online_learning import OnlineResidualLearner

    dyn = _two_link()

    def make(seed: int) -> torch.nn.Module:
        rng = np.random.default_rng(seed)
        L = OnlineResidualLearner(dyn, 2, accel_feature="reference", n_bar=20, seed=seed)
        for k in range(120):
            q, qd, qdd = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
            with torch.no_grad():
                u = dyn.inverse_dynamics(torch.from_numpy(q), torch.from_numpy(qd), torch.from_numpy(qdd)).numpy() + _patient(q, qd, 0.01 * k)
            L.observe(q, qd, qdd, 0.01 * k, u, qdd_ref=qdd)
        return L

    def nan_buffer(sd: dict[str, Any], src: torch.nn.Module) -> dict[str, Any]:
        sd["input_transform.scale"].fill_(math.nan)
        return sd

    return _Model("residual_learner", make, lambda m: m.feedforward([0.2, -0.1], [0.1, 0.0], 0.5, [0.0, 0.1]),
                  {**_flips(lambda sd: sd["model.X"]), "nan_buffer": nan_buffer})


def _fes_kind() -> _Model:
    from rehyb_torch.fes import OnlineStimulationMap

    cal = _fes_calibration()

    def make(seed: int) -> torch.nn.Module:
        m = OnlineStimulationMap(cal, upper=(2.6, 5.0, 60.0, 30.0), n_bar=20, seed=seed)
        for k in range(80 + 20 * seed):
            obs, _ = _fes_tick(k)
            m.update(obs[0], obs[1], obs[6], obs[5], 0.08 * max(obs[6] - 22.0, 0.0) + 0.1 + 0.5 * obs[0])
        return m

    def nan_buffer(sd: dict[str, Any], src: torch.nn.Module) -> dict[str, Any]:
        sd["input_transform.scale"].fill_(math.nan)
        return sd

    return _Model("fes_map", make, lambda m: m.predict(torch.tensor([0.5, 1.0], dtype=F64), 0.0, 35.0, 1.0)[0],
                  {**_flips(lambda sd: sd["gp.X"]), "nan_buffer": nan_buffer})


def _lgp_kind() -> _Model:
    from rehyb_torch.lagrangian import LagrangianGP, TwoLinkPrior, paper_true_arm

    def make(seed: int) -> torch.nn.Module:
        g = torch.Generator().manual_seed(seed)
        q = 2 * torch.rand(12 + seed, 2, generator=g, dtype=F64) - 1
        qd, qdd = torch.randn(12 + seed, 2, generator=g, dtype=F64), torch.randn(12 + seed, 2, generator=g, dtype=F64)
        tau = paper_true_arm().inverse_dynamics(q, qd, qdd)
        m = LagrangianGP(2, TwoLinkPrior.paper_nominal(), kinetic_lengthscale=[1.3, 1.7], gravity_std=3.0, gravity_lengthscale=[1.2, 1.5])
        return m.set_data(q, qd, qdd, tau)

    z = torch.full((1, 2), 0.2, dtype=F64)
    return _Model("lagrangian_gp", make, lambda m: m.predict_torque(z, z, z), _generic_corruptions())


def _gpssm_kind() -> _Model:
    from rehyb_torch.stable.gpssm import GPSSM

    def make(seed: int) -> torch.nn.Module:
        g = torch.Generator().manual_seed(seed)
        X = torch.randn(40 + seed, 2, generator=g, dtype=F64) * 10
        return GPSSM(2).fit(X, 0.9 * X, optimise=False)

    x = torch.randn(5, 2, generator=torch.Generator().manual_seed(97), dtype=F64) * 10

    def probe(m: torch.nn.Module) -> torch.Tensor:
        with torch.no_grad():
            return m(x)

    return _Model("gpssm", make, probe, _generic_corruptions())


MODEL_KINDS = (_loggp_kind, _exact_kind, _net_kind, _learner_kind, _fes_kind, _lgp_kind, _gpssm_kind)


def _probe(kind: _Model, m: torch.nn.Module) -> torch.Tensor:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.as_tensor(kind.probe(m)).detach().clone()


@scenario
def checkpoints(args: argparse.Namespace) -> Iterator[Row]:
    """Corrupted checkpoints are rejected and the model is bit-identical; deep copy / pickle."""
    for factory in MODEL_KINDS:
        try:
            kind = factory()
            src, tgt_proto = kind.make(0), kind.make(1)
        except Exception as e:  # noqa: BLE001 -- a model that cannot even be built here is a failed row, not a crash
            yield {"name": f"checkpoint_{factory.__name__}", "passed": False, "error": f"{type(e).__name__}: {e}"[:120]}
            continue
        for case, corrupt in kind.corrupt.items():
            tgt = copy.deepcopy(tgt_proto)
            fp, pred = _fingerprint(tgt), _probe(kind, tgt)
            clean = _fingerprint(src)
            bad = corrupt(_sd_clone(src), src)
            keys = ",".join(k for k, v in _fingerprint_sd(bad).items() if clean.get(k) != v)
            err, after = "", ""
            try:
                with Watchdog(30.0):
                    tgt.load_state_dict(bad)
                rejected = False
                try:  # accepted: what the corrupted model now predicts
                    p = _probe(kind, tgt)
                    after = "nonfinite" if not bool(torch.isfinite(p).all()) else ("changed" if not torch.equal(p, _probe(kind, src)) else "same as source")
                except Exception as e:  # noqa: BLE001 -- whatever the corrupted model does is reported
                    after = f"raises {type(e).__name__}"
            except (ValueError, RuntimeError, KeyError) as e:
                rejected, err = True, f"{type(e).__name__}: {str(e)[:70]}"
            except TimeoutError as e:
                rejected, err = False, str(e)
            same = _fingerprint(tgt) == fp and torch.equal(_probe(kind, tgt), pred) if rejected else False
            changed = int(rejected and not same)
            row = {"name": f"checkpoint_{kind.name}_{case}", "passed": rejected and not changed, "corrupted": keys, "rejected": rejected,
                   "state_changed_on_rejected_load": changed}
            row.update({"error": err} if rejected else {"prediction_after_load": after})
            yield row
        # a clean checkpoint still loads (bit for bit), deep copy and pickle reproduce the model
        tgt = copy.deepcopy(tgt_proto)
        tgt.load_state_dict(_sd_clone(src))
        p0 = _probe(kind, src)
        loads = torch.equal(_probe(kind, tgt), p0)
        clones_ok = True
        err = ""
        for how, clone in (("deepcopy", copy.deepcopy), ("pickle", lambda m: pickle.loads(pickle.dumps(m)))):
            try:
                c = clone(src)
                clones_ok &= torch.equal(_probe(kind, c), p0) and _fingerprint(c) == _fingerprint(src)
            except Exception as e:  # noqa: BLE001 -- a model that cannot be copied is a failed row
                clones_ok, err = False, f"{how}: {type(e).__name__}: {str(e)[:60]}"
        yield {"name": f"copy_pickle_{kind.name}", "passed": loads and clones_ok, "clean_load_reproduces": loads,
               "deepcopy_pickle_identical": clones_ok, "error": err}


# ===================================================================================== latency cliffs
def _probe_point(m: Any, x0: Any) -> tuple[list[float], list[float], int, float, dict[float, float]]:
    """20 single predictions at ``x0`` [ms], interleaved with 10 over all leaves (so both see the
    same load), the number of leaves aggregated there, the mean there and its largest change
    within +-eps for eps = 1e-9 and 1e-12 (eq. (6) continuity)."""
    K = m.max_active_leaves
    ts, ts_all = [], []
    for i in range(20):
        t0 = time.perf_counter()
        m.predict(x0)
        ts.append((time.perf_counter() - t0) * 1e3)
        if i % 2 == 0:
            m.max_active_leaves = None
            t0 = time.perf_counter()
            m.predict(x0)
            ts_all.append((time.perf_counter() - t0) * 1e3)
            m.max_active_leaves = K
    used = len(m._pred_weights(x0.numpy()))
    mu = float(m.predict(x0)[0])
    jumps = {eps: max(abs(float(m.predict(x0 + eps)[0]) - mu), abs(float(m.predict(x0 - eps)[0]) - mu)) for eps in (1e-9, 1e-12)}
    return ts, ts_all, used, mu, jumps


@scenario
def latency_cliffs(args: argparse.Namespace) -> Iterator[Row]:
    """Dense point (1e5 samples) latency and continuity, split-boundary continuity, monotone time input."""
    from rehyb_torch.loggp import LoGGP
    from rehyb_torch.loggp._backend import BlasThreadLimit

    with BlasThreadLimit(1):
        x0 = torch.tensor([0.3, -0.2], dtype=F64)
        Yd = 1.0 + 0.1 * torch.randn(args.dense_n, 1, generator=torch.Generator().manual_seed(0), dtype=F64)
        md = LoGGP(2, 1, n_bar=100, overlap_ratio=0.3, noise_std=0.1)  # default max_active_leaves
        t0 = time.perf_counter()
        md.update(x0.expand(args.dense_n, 2), Yd)
        build_s = time.perf_counter() - t0
        K = md.max_active_leaves
        ts, ts_all, used, mu_c, jumps = _probe_point(md, x0)
        med, med_all = float(np.median(ts)), float(np.median(ts_all))
        # bounded: at most K leaf GPs evaluated; if more than K leaves overlap x0, cheaper than all of them
        n_active = len(md.active_leaves(x0))
        yield {"name": "dense_point_1e5_latency", "passed": used <= K and (n_active <= K or med < med_all), "samples": md.num_samples,
               "discarded": md.num_discarded, "leaves": md.num_leaves,
               "active_leaves": n_active, "leaves_aggregated": used, "K": K, "max_predict_ms": round(max(ts), 3),
               "median_predict_ms": round(med, 3), "median_predict_ms_all_leaves": round(med_all, 2), "build_s": round(build_s, 2)}
        # eq. (6) continuity at the dense point: the change within eps must vanish as eps does
        across = abs(float(md.predict(x0 + 1e-9)[0]) - float(md.predict(x0 - 1e-9)[0]))
        yield {"name": "dense_point_1e5_continuity", "passed": jumps[1e-9] < 1e-6 and jumps[1e-12] < 1e-6,
               "mean_jump_1e-9": jumps[1e-9], "mean_jump_1e-12": jumps[1e-12], "jump_across_x0_2e-9": across, "mean": round(mu_c, 6)}
        # many leaves overlapping one point: 1e5 samples in a ball of radius ~1e-6 with wide ramps
        # (exact duplicates no longer split, so this is the case where the top-K bound bites)
        gb = torch.Generator().manual_seed(1)
        Xb = x0 + 1e-6 * torch.randn(args.dense_n, 2, generator=gb, dtype=F64)
        mb = LoGGP(2, 1, n_bar=100, overlap_ratio=1.0, noise_std=0.1)
        t0 = time.perf_counter()
        mb.update(Xb, Yd)
        build_b = time.perf_counter() - t0
        Kb = mb.max_active_leaves
        tb, tb_all, used_b, _mu_b, jb = _probe_point(mb, x0)
        act_b = len(mb.active_leaves(x0))
        yield {"name": "dense_ball_1e5_latency", "passed": used_b <= Kb and act_b > Kb and float(np.median(tb)) < float(np.median(tb_all)),
               "samples": mb.num_samples, "leaves": mb.num_leaves, "active_leaves": act_b, "leaves_aggregated": used_b, "K": Kb,
               "max_predict_ms": round(max(tb), 3), "median_predict_ms": round(float(np.median(tb)), 3),
               "median_predict_ms_all_leaves": round(float(np.median(tb_all)), 2), "build_s": round(build_b, 2)}
        # eq. (6) ramps about 1e-6 wide: the mean may move at that scale, but must vanish with the step (Lipschitz)
        yield {"name": "dense_ball_1e5_continuity", "passed": jb[1e-12] <= 1e-2 * jb[1e-9] + 1e-9,
               "mean_jump_1e-9": jb[1e-9], "mean_jump_1e-12": jb[1e-12]}
        # continuity at split boundaries with a truncation that bites (K = 2)
        g = torch.Generator().manual_seed(4)
        X = torch.rand(400, 2, generator=g, dtype=F64) * 4 - 2
        m = LoGGP(2, 1, n_bar=15, overlap_ratio=0.4, lengthscale=0.7, noise_std=0.05, max_active_leaves=2)
        m.update(X, torch.sin(X[:, :1] * 2) * torch.cos(X[:, 1:]))
        worst, n_edges = 0.0, 0
        for k, i in enumerate(i for i in range(int(m.meta[0])) if int(m.child[i, 0]) >= 0):
            j, s, o = int(m.split_dim[i]), float(m.split_val[i]), float(m.overlap[i])
            for c in (s - o / 2, s, s + o / 2):
                x = X[k % X.shape[0]].clone()
                x[j] = c
                lo, hi = x.clone(), x.clone()
                lo[j] -= 1e-9
                hi[j] += 1e-9
                worst = max(worst, float((m.predict(hi)[0] - m.predict(lo)[0]).abs().max()))
                n_edges += 1
        yield {"name": "split_boundary_continuity", "passed": worst < 1e-6, "edges": n_edges, "max_jump_1e-9": worst}
        # a monotone input (time at 200 Hz plus a periodic coordinate), 40k samples, one update each
        n = args.monotone_n
        t = (torch.arange(n, dtype=F64) / 200.0)[:, None]
        Xm = torch.cat([t, torch.sin(0.7 * t)], 1)
        Ym = torch.sin(t) * torch.cos(0.3 * t)
        mm = LoGGP(2, 1, n_bar=100, overlap_ratio=0.3, lengthscale=[1.0, 0.5], noise_std=0.05)
        rows_x, rows_y = list(Xm.unbind(0)), list(Ym.unbind(0))
        tu = np.empty(n)
        for k in range(n):
            t0 = time.perf_counter_ns()
            mm.update(rows_x[k], rows_y[k])
            tu[k] = (time.perf_counter_ns() - t0) * 1e-3
        depth = max(mm.leaf_depths().values())
        nl = mm.num_leaves
        yield {"name": "monotone_time_40k", "passed": depth <= 3 * math.log2(max(nl, 2)), "samples": n, "leaves": nl,
               "tree_depth": depth, "depth_limit_3log2_leaves": round(3 * math.log2(max(nl, 2)), 1),
               "update_us_median": round(float(np.median(tu)), 2), "update_us_p99": round(float(np.percentile(tu, 99)), 1)}


# ============================================================================================ envs
ENV_SHORT = {"rehyb/Manipulandum-v0": {"repetitions": 1, "lap_time": 10.0}, "rehyb/TwoLinkArm-v0": {"duration": 1.0},
             "rehyb/ExoArm4-v0": {"repetitions": 1, "control_rate": 100.0}, "rehyb/FESElbow-v0": {"session_duration": 4.0}}


@scenario
def envs(args: argparse.Namespace) -> Iterator[Row]:
    """Options validated before the simulation is touched; huge actions clipped; complex and NaN rejected."""
    import gymnasium as gym

    import rehyb_envs

    for env_id in rehyb_envs.ENV_IDS:
        kw = ENV_SHORT.get(env_id, {})
        a, b = gym.make(env_id, **kw), gym.make(env_id, **kw)
        a.reset(seed=7)
        b.reset(seed=7)
        a.action_space.seed(3)
        acts = [a.action_space.sample() for _ in range(6)]
        for act in acts[:3]:
            a.step(act)
            b.step(act)
        shape = a.action_space.shape
        d = shape[0]
        bad_opts = {"nan_option": {"q0": np.full(d, np.nan)}, "unknown_option": {"bogus": 1}, "complex_option": {"q0": np.zeros(d) + 0j}}
        if env_id == "rehyb/FESElbow-v0":
            bad_opts["nan_option"] = {"q0": math.nan}
        opts_accepted = [k for k, o in bad_opts.items() if not raises(lambda o=o, a=a: a.reset(seed=11, options=o))]
        bad_acts = {"complex": np.full(shape, 1.0 + 1.0j), "nan": np.full(shape, np.nan), "inf": np.full(shape, np.inf)}
        acts_accepted = [k for k, u in bad_acts.items() if not raises(lambda u=u, a=a: a.step(u))]
        lockstep = True
        for act in acts[3:]:  # the rejected calls changed nothing: a and b stay in lockstep
            s1, s2 = a.step(act), b.step(act)
            lockstep &= bool(np.array_equal(s1[0], s2[0]) and s1[1] == s2[1])
        s1 = a.step(np.full(shape, 1.7e308))
        s2 = b.step(b.action_space.high)
        clipped = bool(s1[4].get("action_clipped", False)) and bool(np.array_equal(s1[0], s2[0]))
        finite_obs = bool(np.isfinite(s1[0]).all())
        ok = not opts_accepted and not acts_accepted and lockstep and clipped and finite_obs
        yield {"name": f"env_{env_id.split('/')[1].split('-')[0]}", "passed": ok, "bad_options_accepted": ",".join(opts_accepted) or "-",
               "bad_actions_accepted": ",".join(acts_accepted) or "-", "unchanged_after_rejects": lockstep,
               "huge_action_clipped": clipped, "nonfinite_actions": len(acts_accepted)}


# ============================================================================================= main
def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = build_parser()
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows: list[Row] = []
    t_all = time.perf_counter()
    for fn in SCENARIOS:
        if args.only and args.only not in fn.__name__:
            continue
        t0 = time.perf_counter()
        it = fn(args)
        while True:
            try:
                row = next(it)
            except StopIteration:
                break
            except Exception as e:  # noqa: BLE001 -- an unexpected exception fails the scenario (and is shown)
                rows.append({"name": fn.__name__, "passed": False, "error": f"{type(e).__name__}: {str(e)[:100]}"})
                break
            rows.append(row)
        print(f"# {fn.__name__}: {time.perf_counter() - t0:.1f} s, load {os.getloadavg()[0]:.2f}", file=sys.stderr, flush=True)
    print(f"Fault scenarios ({len(rows)}), torch threads {torch.get_num_threads()}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} (shared machine), {time.perf_counter() - t_all:.0f} s")
    print("| scenario | passed | measured |")
    print("|---|---|---|")
    for r in rows:
        meas = ", ".join(f"{k}={_fmt(v)}" for k, v in r.items() if k not in ("name", "passed"))
        print(f"| {r['name']} | {'yes' if r['passed'] else 'NO'} | {meas} |")

    def pick(name: str, key: str) -> Any:
        return next((r[key] for r in rows if r["name"] == name and key in r), None)

    out: dict[str, Any] = {"bench": "faults", "scenarios": len(rows)}
    for c in COUNTS:
        out[c] = int(sum(int(r.get(c, 0)) for r in rows))
    dense = [v for v in (pick("dense_point_1e5_latency", "max_predict_ms"), pick("dense_ball_1e5_latency", "max_predict_ms")) if v is not None]
    out["max_predict_ms_dense_point"] = max(dense) if dense else None  # None: --only left the scenarios out
    out["tree_depth_monotone_40k"] = pick("monotone_time_40k", "tree_depth")
    out["update_us_median_monotone_40k"] = pick("monotone_time_40k", "update_us_median")
    out["loadavg"] = [round(v, 2) for v in os.getloadavg()]
    out["threads"] = torch.get_num_threads()
    out["failed"] = [r["name"] for r in rows if not r["passed"]]
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
