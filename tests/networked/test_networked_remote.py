"""The remote store as a real service: a server process (ZeroMQ, SQLite) on 127.0.0.1.

Every test starts its own server on a free loopback port, bounds its time and stops the process.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest
import torch

from rehyb_torch.networked import NetworkConfig, ShapedLink
from rehyb_torch.networked.remote import (
    FaultProxy,
    MessageCodec,
    ServerProcess,
    ZmqClient,
    ZmqLink,
    ZmqRemoteStore,
)

pytest.importorskip("zmq")

from test_networked_faults import (
    PERIOD,
    TD,
    B,
    Circle,
    assert_unchanged,
    audit,
    drive,
    leaf_view,
)


@pytest.fixture
def server(tmp_path):
    srv = ServerProcess(str(tmp_path / "cloud.sqlite")).start()
    yield srv
    srv.stop()


def zmq_model(endpoint, seed=0, **client_kw):
    from rehyb_torch.networked import GPHyper, NetworkedLoGGP

    hyp = GPHyper((0.5, 0.5), 1.0, 0.05)
    codec = MessageCodec(20, 2, 1, hyp)
    client = ZmqClient(endpoint, **client_kw)
    up = ShapedLink(ZmqLink(client, "up", codec), B, TD)
    down = ShapedLink(ZmqLink(client, "down", codec), B, TD)
    cfg = NetworkConfig(m_bar=300, bandwidth=B, delay=TD, n_bar=20, period=PERIOD, n_s=50, stop_rule="none", seed=seed)
    model = NetworkedLoGGP(hyp, 1, cfg, reference=Circle(), theta_const=0.15, L_ref=2.1, links=(up, down),
                           remote=ZmqRemoteStore(client, codec))
    return model, client


def test_server_persists_commits_across_kill_and_is_idempotent(server):
    from rehyb_torch.loggp.leaf import LeafGP
    from rehyb_torch.networked import GPHyper

    hyp = GPHyper((0.5, 0.5), 1.0, 0.05)
    codec = MessageCodec(20, 2, 1, hyp)
    client = ZmqClient(server.endpoint)
    store = ZmqRemoteStore(client, codec)
    gen = torch.Generator().manual_seed(0)
    leaves = {}
    for lid in (3, 7):
        leaf = LeafGP.empty(20, 2, 1)
        for i in range(12):
            leaf.add(torch.randn(2, generator=gen, dtype=torch.float64), torch.randn(1, generator=gen, dtype=torch.float64), 100 * lid + i, hyp)
        leaves[lid] = leaf
    store.commit("op1", leaves, [], {"applied": [0, 1], "note": "x"})
    store.commit("op1", {3: LeafGP.empty(20, 2, 1)}, [7], {"applied": []})  # a retried op id: not applied twice
    assert store.duplicate_commits == 1
    server.kill()  # SIGKILL: no clean shutdown
    with pytest.raises(ConnectionError):
        store.commit("op2", {}, [], {})
    server.restart()
    time.sleep(client.max_cooldown_s)
    got, state = store.load()
    assert sorted(got) == [3, 7] and state == {"applied": [0, 1], "note": "x"}
    for lid, leaf in leaves.items():  # bit-identical records, factor included
        for a, b in zip(leaf.to_dict(full=True).values(), got[lid].to_dict(full=True).values()):
            assert torch.equal(a, b)
    client.close()


def test_cli_help_is_fast():
    import subprocess
    import sys

    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "rehyb_torch.networked.server", "--help"], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0 and "--db" in out.stdout and "--bind" in out.stdout
    assert time.monotonic() - t0 < 30


def _settle(model, k, wall_s=40.0):
    """Tick (no data) until every transfer is acknowledged; bounded in wall time."""
    t_end = time.monotonic() + wall_s
    gen = torch.Generator().manual_seed(5)
    k0 = k
    while time.monotonic() < t_end:
        drive(model, k, k + 1, {}, gen, learn=False)
        k += 1
        if k - k0 > 200 and not model.local.outbox and not model._cloud_outbox and not model.suspended:
            return k
    raise AssertionError("not settled within the wall-time bound")


def test_scheme_over_the_wire_exactly_once_under_proxy_faults_reconnect_and_server_restart(server):
    with FaultProxy(server.endpoint, drop=0.01, duplicate=0.04, reorder=0.01, delay=0.04, delay_s=0.01, seed=1) as proxy:
        model, client = zmq_model(proxy.endpoint, timeout_s=0.05, retries=2)
        log, gen = {}, torch.Generator().manual_seed(0)
        drive(model, 0, 200, log, gen)  # 2 s over the faulty wire
        client.reconnect()  # the client drops its connection
        drive(model, 200, 250, log, gen)
        assert model.stats.uploaded_samples > 0 and model.remote.commits > 0, (model.counters, proxy.counts)
        n_before = model.n_samples
        before = leaf_view(model)
        server.kill()  # the server dies ...
        infos = drive(model, 250, 330, log, gen)
        assert any(not i["link_ok"] for i in infos) and model.learning  # learning suspended, not stopped
        assert model.counters["refused_link"] > 0
        server.restart()  # ... and comes back on the same database
        for side in (proxy,):
            side.p = {k: 0.0 for k in side.p}
        k = _settle(model, 330)
        audit(model, log)
        assert_unchanged(model, before, new_from=n_before)  # recovered with nothing lost or doubled
        t_wall = time.monotonic() + 20
        while time.monotonic() < t_wall and model.n_samples < n_before + 60:  # learning resumes
            drive(model, k, k + 20, log, gen)
            k += 20
        assert model.n_samples >= n_before + 60
        k = _settle(model, k)
        audit(model, log)
        # the server's durable copy is the cloud's working set, bit for bit
        durable, state = model.remote.load()
        assert sorted(durable) == sorted(model.remote.leaves)
        for lid, leaf in model.remote.leaves.items():
            assert torch.equal(durable[lid].X[: leaf.n], leaf.X[: leaf.n]) and torch.equal(durable[lid].L, leaf.L)
        assert state is not None and sorted(state["applied"]) == sorted(model._cloud_applied)
        faults = {**proxy.counts, "server_restarts": server.restarts}
        assert faults["dropped"] > 0 and faults["duplicated"] > 0 and faults["server_restarts"] == 1
        assert client.stale_replies + client.timeouts > 0
        client.close()


def test_closed_loop_with_server_process_equals_in_process(server):
    """Sec. V closed loop (two-link arm, 2 s): same seed, same B and T_d -> identical tracking error."""
    from test_networked_scheme import LS, REF, _plant

    from rehyb_torch.networked import GPHyper
    from rehyb_torch.networked.experiment import (
        make_model,
        reference_lipschitz,
        run_closed_loop,
    )

    L_ref = reference_lipschitz(REF, 0.0, PERIOD)
    cfg = NetworkConfig(m_bar=600, bandwidth=2000, delay=0.05, n_bar=25, period=3.0, n_s=100, m_growth=100, seed=1)
    inproc = make_model(2, cfg, REF, LS, None, L_ref)
    inproc.theta_const = 0.03
    r0 = run_closed_loop("in-process", _plant(), REF, inproc, horizon=2.0)
    hyp = GPHyper(LS, 1.0, 0.05)
    codec = MessageCodec(25, 4, 2, hyp)
    client = ZmqClient(server.endpoint, timeout_s=5.0)
    links = (ShapedLink(ZmqLink(client, "up", codec), 2000, 0.05), ShapedLink(ZmqLink(client, "down", codec), 2000, 0.05))
    wired = make_model(2, cfg, REF, LS, None, L_ref, links=links, remote=ZmqRemoteStore(client, codec))
    wired.theta_const = 0.03
    r1 = run_closed_loop("zmq", _plant(), REF, wired, horizon=2.0)
    assert inproc.stats.uploaded_samples > 50 and inproc.stats.downloaded_samples > 0
    assert wired.stats.uploaded_samples == inproc.stats.uploaded_samples
    assert wired.remote.commits > 0 and client.requests > 1000  # the data really went through the server
    np.testing.assert_array_equal(r1.err, r0.err)
    assert r1.summary["lost_samples"] == 0 and r1.summary["duplicated_samples"] == 0
    assert inproc.counters["timeouts"] == 0 and wired.counters["timeouts"] == 0
    client.close()
    assert math.isfinite(r0.summary["err_mean"]) and os.path.exists(server.db_path)


def test_server_answers_malformed_requests_with_an_error_and_keeps_serving(server):
    import zmq

    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(server.endpoint)
    try:
        for body in ([b"r1", b"commit", b"{not json"], [b"r2", b"nope", b"{}"], [b"r3", b"post", b'{"channel": "up"}']):
            sock.send_multipart([b"", *body])
            assert sock.poll(10000), "server did not answer"
            rep = sock.recv_multipart()
            assert rep[1] == body[0] and rep[2] == b"err"
        client = ZmqClient(server.endpoint)
        h, _ = client.request("ping")
        assert h["pong"] is True
        with pytest.raises(RuntimeError, match="unknown op"):
            client.request("drop_tables")
        client.close()
    finally:
        sock.close(0)
