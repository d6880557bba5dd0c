"""Robot-side client of the remote store service (:mod:`rehyb_torch.networked.server`).

* :class:`ZmqClient` -- request/reply over a ZeroMQ DEALER socket with request ids (stale or
  duplicated replies are discarded), a per-request timeout, reconnect-and-retry ("lazy pirate")
  and a cool-down after repeated failures, during which requests fail fast with
  :class:`~rehyb_torch.networked.store.TransportError` (a 1 kHz control loop never blocks long).
* :class:`ZmqLink` -- a :class:`~rehyb_torch.networked.store.Transport` through the server's
  mailboxes: ``send`` posts the serialised message, ``poll`` fetches what arrived. It delivers
  immediately; wrap it in :class:`~rehyb_torch.networked.store.ShapedLink` to impose B and T_d.
* :class:`ZmqRemoteStore` -- the cloud's :class:`~rehyb_torch.networked.store.RemoteStore` whose
  every commit is made durable in the server's SQLite file before the cloud acknowledges anything.
* :class:`MessageCodec` -- tensor-only wire format (``torch.save`` bytes read back with
  ``weights_only=True``; leaves carry their Cholesky factor so a transfer is bit-identical and
  every received factor is checked against its data).
* :class:`FaultProxy` -- a ROUTER/DEALER proxy thread between client and server that drops,
  duplicates, reorders and delays frames with a seeded generator (tests, benchmark).
* :class:`ServerProcess` -- start / kill / restart the server as a child process (tests, benchmark).

Only loopback endpoints are used by the tests and the benchmark.
"""

from __future__ import annotations

import io
import json
import os
import random
import socket
import subprocess
import sys
import threading
import time
import uuid
from typing import Any, Self

import torch

from rehyb_torch.loggp.leaf import GPHyper, LeafGP
from rehyb_torch.networked.store import Message, RemoteStore, TransportError

__all__ = ["FaultProxy", "MessageCodec", "ServerProcess", "ZmqClient", "ZmqLink", "ZmqRemoteStore", "free_port"]


def _dumps(obj: object) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _loads(b: bytes) -> Any:
    return torch.load(io.BytesIO(b), weights_only=True)


class MessageCodec:
    """Encode/decode messages and leaf records for leaves of ``n_bar`` samples, ``d`` inputs, ``p`` outputs."""

    def __init__(self, n_bar: int, d: int, p: int, hyp: GPHyper, dtype: torch.dtype = torch.float64) -> None:
        self.n_bar, self.d, self.p, self.hyp, self.dtype = int(n_bar), int(d), int(p), hyp, dtype
        if hyp.input_dim != self.d:
            raise ValueError(f"d ({self.d}) must equal hyp.input_dim ({hyp.input_dim})")

    def leaf(self, rec: dict[str, torch.Tensor]) -> LeafGP:
        return LeafGP.from_dict(rec, self.n_bar, self.hyp, self.p, self.dtype)

    def encode_leaf(self, leaf: LeafGP) -> bytes:
        return _dumps(leaf.to_dict(full=True))

    def decode_leaf(self, b: bytes) -> LeafGP:
        return self.leaf(_loads(b))

    def encode(self, msg: Message) -> bytes:
        from rehyb_torch.networked.scheme import _msg_to_dict

        return _dumps(_msg_to_dict(msg))

    def decode(self, b: bytes) -> Message:
        from rehyb_torch.networked.scheme import _buf_from, _msg_from

        return _msg_from(_loads(b), self.leaf, lambda d: _buf_from(d, self.d, self.p, self.dtype))


class ZmqClient:
    """Reliable request/reply to the store server (see module docstring).

    ``timeout_s`` per attempt, ``retries`` extra attempts (each on a fresh socket), then a
    cool-down of ``cooldown_s`` (doubling up to ``max_cooldown_s``) in which requests fail fast.
    Counters: ``requests``, ``timeouts``, ``reconnects``, ``stale_replies``, ``failures``.
    """

    def __init__(self, endpoint: str, timeout_s: float = 0.3, retries: int = 1, cooldown_s: float = 0.2,
                 max_cooldown_s: float = 1.0) -> None:
        import zmq

        if not endpoint.startswith(("tcp://", "ipc://", "inproc://")):
            raise ValueError(f"endpoint must be a ZeroMQ address such as tcp://127.0.0.1:5555, got {endpoint!r}")
        if not (timeout_s > 0) or retries < 0:
            raise ValueError(f"need timeout_s > 0 and retries >= 0, got {timeout_s}, {retries}")
        self.endpoint = endpoint
        self.timeout_s, self.retries = float(timeout_s), int(retries)
        self.cooldown_s, self.max_cooldown_s = float(cooldown_s), float(max_cooldown_s)
        self._zmq = zmq
        self._sock: Any = None
        self._rid = 0
        self._down_until = 0.0
        self._cool = self.cooldown_s
        self.requests = self.timeouts = self.reconnects = self.stale_replies = self.failures = 0
        self.latency_s: list[float] = []
        self._connect()

    def _connect(self) -> None:
        if self._sock is not None:
            self._sock.close(0)
        self._sock = self._zmq.Context.instance().socket(self._zmq.DEALER)
        self._sock.setsockopt(self._zmq.LINGER, 0)
        self._sock.connect(self.endpoint)

    def reconnect(self) -> None:
        """Drop the connection and open a new one (a client reconnect)."""
        self.reconnects += 1
        self._connect()

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close(0)
            self._sock = None

    def __getstate__(self) -> dict[str, object]:
        st = {k: v for k, v in self.__dict__.items() if k not in ("_sock", "_zmq")}
        return st

    def __setstate__(self, st: dict[str, object]) -> None:
        import zmq

        self.__dict__.update(st)
        self._zmq, self._sock = zmq, None
        self._connect()

    def request(self, op: str, header: dict[str, object] | None = None, blobs: list[bytes] | tuple[bytes, ...] = ()) -> tuple[dict[str, Any], list[bytes]]:
        now = time.monotonic()
        if now < self._down_until:
            raise TransportError(f"store server {self.endpoint} unreachable (cooling down)")
        self.requests += 1
        self._rid += 1
        rid = self._rid.to_bytes(8, "big")
        frames = [b"", rid, op.encode(), json.dumps(header or {}).encode(), *blobs]
        for attempt in range(self.retries + 1):
            t0 = time.monotonic()
            self._sock.send_multipart(frames, copy=False)
            deadline = t0 + self.timeout_s
            while True:
                left = deadline - time.monotonic()
                if left <= 0 or not self._sock.poll(max(1, int(left * 1000))):
                    break
                rep = self._sock.recv_multipart()
                cut = rep.index(b"") if b"" in rep else -1
                body = rep[cut + 1:]
                if len(body) < 3 or body[0] != rid:
                    self.stale_replies += 1  # a duplicated or late reply to an earlier request
                    continue
                self.latency_s.append(time.monotonic() - t0)
                self._cool = self.cooldown_s
                h = json.loads(body[2] or b"{}")
                if body[1] != b"ok":
                    raise RuntimeError(f"store server error on {op!r}: {h.get('error')}")
                return h, list(body[3:])
            self.timeouts += 1
            self.reconnect()
        self.failures += 1
        self._down_until = time.monotonic() + self._cool
        self._cool = min(2 * self._cool, self.max_cooldown_s)
        raise TransportError(f"store server {self.endpoint} did not answer {op!r} after {self.retries + 1} attempts")


class ZmqLink:
    """One direction (``channel``: ``"up"`` or ``"down"``) of the link through the server mailboxes.

    Immediate: a message posted is returned by the next :meth:`poll`. Raises
    :class:`TransportError` when the server cannot be reached.
    """

    def __init__(self, client: ZmqClient, channel: str, codec: MessageCodec) -> None:
        if channel not in ("up", "down"):
            raise ValueError(f"channel must be 'up' or 'down', got {channel!r}")
        self.client, self.channel, self.codec = client, channel, codec
        self.posted = self.fetched = 0

    def send(self, msg: Message, now: float) -> float:
        key = f"{msg.kind}{msg.msg_id}" if msg.kind != "ack" else f"ack-{uuid.uuid4().hex}"
        if msg.arrives_at < now:
            msg = msg.copy()
            msg.arrives_at = now
        self.client.request("post", {"channel": self.channel, "key": key}, [self.codec.encode(msg)])
        self.posted += 1
        return now

    def poll(self, now: float) -> list[Message]:
        _, blobs = self.client.request("fetch", {"channel": self.channel})
        self.fetched += len(blobs)
        return [self.codec.decode(b) for b in blobs]

    def in_transit(self) -> list[Message]:
        return []  # messages waiting in the server mailbox are copies; the senders' outboxes own the data


class ZmqRemoteStore(RemoteStore):
    """Cloud store whose commits are persisted by the server (one SQLite transaction each).

    ``leaves`` is the cloud's in-memory working set; :meth:`commit` writes the changed leaf records
    and the cloud state through to the server and raises :class:`TransportError` if it cannot
    (the scheme then rolls the change back and does not acknowledge). :meth:`load` reads the
    durable state back (a restarted cloud, or a check that nothing was lost).
    """

    can_fail = True

    def __init__(self, client: ZmqClient, codec: MessageCodec) -> None:
        super().__init__()
        self.client, self.codec = client, codec
        self.duplicate_commits = 0

    def commit(self, op_id: str, upserts: dict[int, LeafGP], deletes: list[int], state: dict[str, object]) -> None:
        lids = sorted(upserts)
        blobs = [self.codec.encode_leaf(upserts[l]) for l in lids] + [_dumps(state)]
        h, _ = self.client.request("commit", {"op": op_id, "upsert": lids, "delete": [int(d) for d in deletes]}, blobs)
        if not h.get("applied", False):
            self.duplicate_commits += 1
        self.commits += 1

    def load(self) -> tuple[dict[int, LeafGP], dict[str, object] | None]:
        """(leaf records, cloud state) as persisted by the server."""
        h, blobs = self.client.request("load", {})
        lids = list(h["lids"])
        leaves = {int(l): self.codec.decode_leaf(b) for l, b in zip(lids, blobs[: len(lids)])}
        state = _loads(blobs[len(lids)]) if h.get("state") else None
        return leaves, state

    def __getstate__(self) -> dict[str, object]:
        return dict(self.__dict__)


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerProcess:
    """The store server as a child process on a loopback port: ``start``, ``kill`` (SIGKILL), ``restart``."""

    def __init__(self, db_path: str, port: int | None = None, start_timeout_s: float = 30.0) -> None:
        self.db_path = db_path
        self.port = port if port is not None else free_port()
        self.endpoint = f"tcp://127.0.0.1:{self.port}"
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen[str] | None = None
        self.restarts = 0

    def start(self) -> ServerProcess:
        env = dict(os.environ, OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen([sys.executable, "-m", "rehyb_torch.networked.server", "--db", self.db_path,
                                      "--bind", self.endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=env)
        t_end = time.monotonic() + self.start_timeout_s
        assert self.proc.stdout is not None
        line = ""
        while time.monotonic() < t_end:
            line = self.proc.stdout.readline()
            if "ready" in line or self.proc.poll() is not None:
                break
        if "ready" not in line:
            err = self.proc.stderr.read() if self.proc.poll() is not None and self.proc.stderr else ""
            self.stop()
            raise RuntimeError(f"store server did not start on {self.endpoint}: {err[-500:]}")
        return self

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.proc = None

    def restart(self) -> None:
        self.kill()
        self.restarts += 1
        self.start()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self.proc is not None:
            for f in (self.proc.stdout, self.proc.stderr):
                if f is not None:
                    f.close()
        self.proc = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class FaultProxy:
    """A ROUTER/DEALER proxy thread on ``127.0.0.1:port`` in front of ``backend`` that injects faults.

    Each frame set (request or reply) is, with probabilities from a seeded generator, dropped,
    duplicated, delayed by ``delay_s`` (wall clock) or held back until the next one in the same
    direction has passed (reordered). Counters: ``dropped``, ``duplicated``, ``delayed``, ``reordered``.
    """

    def __init__(self, backend: str, drop: float = 0.0, duplicate: float = 0.0, reorder: float = 0.0,
                 delay: float = 0.0, delay_s: float = 0.05, seed: int = 0, port: int | None = None) -> None:
        import zmq

        for name, v in (("drop", drop), ("duplicate", duplicate), ("reorder", reorder), ("delay", delay)):
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
        self.backend = backend
        self.port = port if port is not None else free_port()
        self.endpoint = f"tcp://127.0.0.1:{self.port}"
        self.p = {"drop": drop, "duplicate": duplicate, "reorder": reorder, "delay": delay}
        self.delay_s = float(delay_s)
        self._rng = random.Random(seed)
        self._zmq = zmq
        self._stop = threading.Event()
        self.dropped = self.duplicated = self.delayed = self.reordered = 0
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def counts(self) -> dict[str, int]:
        return {"dropped": self.dropped, "duplicated": self.duplicated, "reordered": self.reordered, "delayed": self.delayed}

    def start(self) -> FaultProxy:
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("fault proxy did not start")
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        zmq = self._zmq
        ctx = zmq.Context.instance()
        front = ctx.socket(zmq.ROUTER)
        front.setsockopt(zmq.LINGER, 0)
        front.bind(self.endpoint)
        back = ctx.socket(zmq.DEALER)
        back.setsockopt(zmq.LINGER, 0)
        back.connect(self.backend)
        poller = zmq.Poller()
        poller.register(front, zmq.POLLIN)
        poller.register(back, zmq.POLLIN)
        held: list[tuple[float, Any, list[bytes]]] = []
        behind: dict[int, list[bytes] | None] = {id(front): None, id(back): None}
        self._ready.set()

        def forward(out: Any, frames: list[bytes]) -> None:
            r = self._rng.random()
            p = self.p
            if r < p["drop"]:
                self.dropped += 1
                return
            r -= p["drop"]
            if r < p["duplicate"]:
                self.duplicated += 1
                out.send_multipart(frames)
                out.send_multipart(frames)
                return
            r -= p["duplicate"]
            if r < p["delay"]:
                self.delayed += 1
                held.append((time.monotonic() + self.delay_s, out, frames))
                return
            r -= p["delay"]
            if r < p["reorder"] and behind[id(out)] is None:
                self.reordered += 1
                behind[id(out)] = frames
                return
            out.send_multipart(frames)
            if behind[id(out)] is not None:
                out.send_multipart(behind[id(out)])  # type: ignore[arg-type]
                behind[id(out)] = None

        try:
            while not self._stop.is_set():
                events = dict(poller.poll(5))
                if front in events:
                    forward(back, front.recv_multipart())
                if back in events:
                    forward(front, back.recv_multipart())
                now = time.monotonic()
                for item in [h for h in held if h[0] <= now]:
                    held.remove(item)
                    item[1].send_multipart(item[2])
        finally:
            front.close(0)
            back.close(0)
