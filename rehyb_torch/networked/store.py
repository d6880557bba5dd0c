"""Data stores and the transmission channel of the networked LoG-GP (paper 3 Sec. II, eqs. (4)-(5)).

* :class:`LocalStore` -- the memory of the resource-constrained system with a *hard* budget of
  ``M_bar`` samples, eq. (4). It counts resident leaves, samples waiting for upload, outgoing
  transfers until they are delivered and incoming transfers from the moment they are announced
  (the double-buffer layout of Fig. 3). Any operation that would exceed the budget raises
  :class:`MemoryBudgetError` and changes nothing.
* :class:`RemoteStore` -- the cloud memory (unbounded).
* :class:`Transport` -- the narrow interface between the learning code and the network: ``send``
  a :class:`Message`, ``poll`` for delivered messages, ``in_transit`` for accounting. A real
  networked backend implements these three methods; nothing else in the package touches the link.
* :class:`SimulatedLink` -- the default backend: a transfer of ``|D|`` samples sent at ``t`` is
  delivered at ``t_start + |D| / B + T_d`` where ``t_start = max(t, link busy until)`` (FIFO per
  direction, eq. (5)), with optional seeded jitter on the delay. It carries *copies*: the sender
  keeps its own copy until the transfer is acknowledged (write-before-change).
* :class:`TokenBucket` / :class:`ShapedLink` -- the shaping layer that imposes B and T_d on any
  immediate transport (e.g. the ZeroMQ link of :mod:`rehyb_torch.networked.remote`): a token
  bucket (rate B samples/s, burst 0 by default, which is eq. (5) exactly) and a delay queue.
* :class:`FaultyLink` -- a fault-injecting wrapper (drop, duplicate, reorder, delay, outages)
  with an explicit seeded generator, for testing the exactly-once accounting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from rehyb_torch.loggp.leaf import LeafGP

__all__ = [
    "FaultyLink",
    "LocalStore",
    "MemoryBudgetError",
    "Message",
    "RemoteStore",
    "SampleBuffer",
    "ShapedLink",
    "SimulatedLink",
    "TokenBucket",
    "Transport",
    "TransportError",
]


class MemoryBudgetError(RuntimeError):
    """Raised when an operation would exceed the local budget M_bar (nothing was changed)."""


class TransportError(ConnectionError):
    """Raised by a :class:`Transport` or remote store when the peer cannot be reached (nothing was changed)."""


@dataclass
class SampleBuffer:
    """Raw samples not yet inserted into a leaf: ``X [n, d]``, ``Y [n, p]``, ``ids [n]``, target leaf ids ``leaf [n]``."""

    X: list[Tensor] = field(default_factory=list)
    Y: list[Tensor] = field(default_factory=list)
    ids: list[int] = field(default_factory=list)
    leaf: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.ids)

    def append(self, x: Tensor, y: Tensor, sid: int, leaf_id: int) -> None:
        self.X.append(x)
        self.Y.append(y)
        self.ids.append(sid)
        self.leaf.append(leaf_id)

    def copy(self) -> SampleBuffer:
        """Independent copy (the sample tensors are never written in place, so they are shared)."""
        return SampleBuffer(list(self.X), list(self.Y), list(self.ids), list(self.leaf))


@dataclass
class Message:
    """One transfer. ``leaves`` maps leaf id -> :class:`LeafGP`; ``samples`` holds loose samples.

    ``kind`` is ``"upload"`` (local -> cloud), ``"download"`` (cloud -> local) or ``"ack"``
    (either way, no samples; ``meta["acks"]`` lists acknowledged message ids); ``meta`` carries
    small control data (e.g. the set of leaves the local side must retain) not counted as samples.
    ``msg_id`` is unique per direction; receivers de-duplicate by it (exactly-once).
    """

    kind: str
    leaves: dict[int, LeafGP]
    samples: SampleBuffer
    meta: dict[str, object] = field(default_factory=dict)
    sent_at: float = 0.0
    arrives_at: float = 0.0
    msg_id: int = -1

    def copy(self) -> Message:
        """Deep copy of the payload (leaves cloned): what a wire transfer delivers."""
        return Message(self.kind, {k: v.clone() for k, v in self.leaves.items()}, self.samples.copy(),
                       dict(self.meta), self.sent_at, self.arrives_at, self.msg_id)

    @property
    def num_samples(self) -> int:
        return sum(l.n for l in self.leaves.values()) + len(self.samples)

    def sample_ids(self) -> list[int]:
        out: list[int] = list(self.samples.ids)
        for leaf in self.leaves.values():
            out.extend(int(i) for i in leaf.ids[: leaf.n])
        return out


@runtime_checkable
class Transport(Protocol):
    """The whole network interface used by the learning code (one direction of a link)."""

    def send(self, msg: Message, now: float) -> float:
        """Queue ``msg`` at time ``now``; return its (expected) delivery time."""
        ...

    def poll(self, now: float) -> list[Message]:
        """Messages delivered at or before ``now`` (each returned once, in delivery order)."""
        ...

    def in_transit(self) -> list[Message]:
        """Messages sent but not yet returned by :meth:`poll`."""
        ...


class SimulatedLink:
    """Simulated channel direction with bandwidth ``B`` [samples/s] and delay ``T_d`` [s], eq. (5).

    Transfers are serialised (FIFO): transmission of ``|D|`` samples occupies the link for
    ``|D| / B`` seconds, after which the message arrives ``T_d`` (plus optional jitter drawn from
    ``|N(0, jitter_std^2)|`` with an explicit generator) later. Deterministic under a seed.
    """

    def __init__(self, bandwidth: float, delay: float, jitter_std: float = 0.0, seed: int = 0) -> None:
        if not (bandwidth > 0):
            raise ValueError(f"bandwidth must be > 0 samples/s (math.inf allowed), got {bandwidth}")
        if not (delay >= 0 and math.isfinite(delay)):
            raise ValueError(f"delay must be finite and >= 0 s, got {delay}")
        if not (jitter_std >= 0 and math.isfinite(jitter_std)):
            raise ValueError(f"jitter_std must be finite and >= 0 s, got {jitter_std}")
        self.bandwidth = float(bandwidth)
        self.delay = float(delay)
        self.jitter_std = float(jitter_std)
        self._gen = torch.Generator().manual_seed(int(seed))
        self._busy_until = -math.inf
        self._queue: list[Message] = []

    def send(self, msg: Message, now: float) -> float:
        start = max(now, self._busy_until)
        self._busy_until = start + msg.num_samples / self.bandwidth
        jit = 0.0
        if self.jitter_std > 0:
            jit = abs(float(torch.randn((), generator=self._gen, dtype=torch.float64))) * self.jitter_std
        msg.sent_at = now
        msg.arrives_at = self._busy_until + self.delay + jit
        self._queue.append(msg.copy())  # the link carries a copy; the sender keeps its own until acked
        return msg.arrives_at

    def poll(self, now: float) -> list[Message]:
        ready = [m for m in self._queue if m.arrives_at <= now + 1e-12]
        if ready:
            self._queue = [m for m in self._queue if m.arrives_at > now + 1e-12]
            ready.sort(key=lambda m: m.arrives_at)
        return ready

    def in_transit(self) -> list[Message]:
        return list(self._queue)


class TokenBucket:
    """Token bucket of rate ``B`` samples/s and ``burst`` samples of credit (FIFO).

    :meth:`depart` returns the time a transfer of ``n`` samples offered at ``now`` has left the
    sender. With ``burst = 0`` this is ``max(now, previous departure) + n / B``: eq. (5) exactly.
    """

    def __init__(self, bandwidth: float, burst: float = 0.0) -> None:
        if not (bandwidth > 0):
            raise ValueError(f"bandwidth must be > 0 samples/s (math.inf allowed), got {bandwidth}")
        if not (burst >= 0 and math.isfinite(burst)):
            raise ValueError(f"burst must be finite and >= 0 samples, got {burst}")
        self.rate = float(bandwidth)
        self.burst = float(burst)
        self._last = -math.inf
        self._tokens = float(burst)

    def depart(self, n: int, now: float) -> float:
        t0 = max(now, self._last)
        refill = self.rate * (t0 - self._last) if math.isfinite(self._last) else math.inf
        tokens = min(self.burst, self._tokens + refill)
        need = n - tokens
        if need <= 0:
            done, self._tokens = t0, tokens - n
        else:
            done, self._tokens = t0 + need / self.rate, 0.0
        self._last = done
        return done


class ShapedLink:
    """Shaping layer: token bucket (B) + delay queue (T_d) in front of an *immediate* transport.

    ``inner`` delivers what it is sent at its next :meth:`poll` (e.g. the ZeroMQ mailbox link); a
    message sent here is held until ``departure + T_d`` (in the caller's clock ``now``: simulated
    time, or ``time.monotonic()`` in a deployment) and then handed to ``inner``. With the same B,
    T_d the delivery times equal :class:`SimulatedLink`'s. A failing hand-over (peer unreachable)
    loses that copy (counted in ``wire_errors``); the sender's retransmission recovers it.
    """

    def __init__(self, inner: Transport, bandwidth: float, delay: float, burst: float = 0.0) -> None:
        if not (delay >= 0 and math.isfinite(delay)):
            raise ValueError(f"delay must be finite and >= 0 s, got {delay}")
        self.inner = inner
        self.bucket = TokenBucket(bandwidth, burst)
        self.delay = float(delay)
        self._queue: list[Message] = []
        self.wire_errors = 0

    def send(self, msg: Message, now: float) -> float:
        cp = msg.copy()
        cp.sent_at = now
        cp.arrives_at = self.bucket.depart(cp.num_samples, now) + self.delay
        msg.sent_at, msg.arrives_at = now, cp.arrives_at
        self._queue.append(cp)
        return cp.arrives_at

    def poll(self, now: float) -> list[Message]:
        while self._queue and self._queue[0].arrives_at <= now + 1e-12:
            m = self._queue.pop(0)
            try:
                self.inner.send(m, m.arrives_at)
            except TransportError:
                self.wire_errors += 1
        try:
            return self.inner.poll(now)
        except TransportError:
            self.wire_errors += 1
            return []

    def in_transit(self) -> list[Message]:
        return list(self._queue) + list(self.inner.in_transit())


class FaultyLink:
    """Fault-injecting wrapper around a :class:`Transport` (tests and the fault benchmark).

    Per message, with an explicit seeded generator: ``drop`` (lost), ``duplicate`` (delivered
    twice), ``reorder`` (held back until after the next delivered message), ``delay`` (held
    ``delay_s`` longer). ``outages`` is a list of ``(t0, t1)`` windows in which :meth:`send` raises
    :class:`TransportError` and everything the link would deliver is lost. Counters: ``dropped``,
    ``duplicated``, ``reordered``, ``delayed``, ``refused``.
    """

    def __init__(self, inner: Transport, drop: float = 0.0, duplicate: float = 0.0, reorder: float = 0.0,
                 delay: float = 0.0, delay_s: float = 0.0, outages: list[tuple[float, float]] | None = None,
                 seed: int = 0) -> None:
        for name, v in (("drop", drop), ("duplicate", duplicate), ("reorder", reorder), ("delay", delay)):
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
        if not (delay_s >= 0 and math.isfinite(delay_s)):
            raise ValueError(f"delay_s must be finite and >= 0 s, got {delay_s}")
        self.inner = inner
        self.p = {"drop": drop, "duplicate": duplicate, "reorder": reorder, "delay": delay}
        self.delay_s = float(delay_s)
        self.outages = [(float(a), float(b)) for a, b in (outages or [])]
        self._gen = torch.Generator().manual_seed(int(seed))
        self._held: list[tuple[float, Message]] = []  # (release time, message)
        self._behind: list[Message] = []  # reordered: released after the next delivery
        self.dropped = self.duplicated = self.reordered = self.delayed = self.refused = 0

    def _u(self) -> float:
        return float(torch.rand((), generator=self._gen, dtype=torch.float64))

    def down(self, now: float) -> bool:
        return any(a <= now < b for a, b in self.outages)

    def send(self, msg: Message, now: float) -> float:
        if self.down(now):
            self.refused += 1
            raise TransportError(f"link down at t={now:.3f} s")
        if self._u() < self.p["drop"]:
            self.dropped += 1
            return now
        arr = self.inner.send(msg, now)
        if self._u() < self.p["duplicate"]:
            self.duplicated += 1
            self.inner.send(msg, now)
        return arr

    def poll(self, now: float) -> list[Message]:
        got = self.inner.poll(now)
        if self.down(now):
            self.dropped += len(got) + len(self._held) + len(self._behind)
            self._held, self._behind = [], []
            return []
        out: list[Message] = []
        for m in got:
            if self._u() < self.p["delay"]:
                self.delayed += 1
                self._held.append((now + self.delay_s, m))
            elif self._u() < self.p["reorder"]:
                self.reordered += 1
                self._behind.append(m)
            else:
                out.append(m)
        due = [m for t, m in self._held if t <= now + 1e-12]
        self._held = [(t, m) for t, m in self._held if t > now + 1e-12]
        out.extend(due)
        if out and self._behind:
            out.extend(self._behind)
            self._behind = []
        return out

    def in_transit(self) -> list[Message]:
        return list(self.inner.in_transit()) + [m for _, m in self._held] + list(self._behind)

    @property
    def counts(self) -> dict[str, int]:
        return {"dropped": self.dropped, "duplicated": self.duplicated, "reordered": self.reordered,
                "delayed": self.delayed, "refused": self.refused}


class LocalStore:
    """Local memory with hard budget ``M_bar`` samples, eq. (4).

    ``resident`` leaves are usable for prediction and updates (eq. (13)); ``pending`` are samples
    whose leaf is not resident (they wait for the next upload); ``outbox`` holds every sent upload
    until it is acknowledged (its samples stay in local memory: write-before-change);
    ``reserved_by`` counts announced downloads (per message id) until they become resident.
    """

    def __init__(self, capacity: float) -> None:
        if not (capacity >= 1):
            raise ValueError(f"capacity (M_bar) must be >= 1 sample or math.inf, got {capacity}")
        self.capacity = capacity
        self.resident: dict[int, LeafGP] = {}
        self.pending = SampleBuffer()
        self.outbox: dict[int, Message] = {}
        self.reserved_by: dict[int, int] = {}

    @property
    def outgoing(self) -> int:
        """Samples of sent, not yet acknowledged uploads."""
        return sum(m.num_samples for m in self.outbox.values())

    @property
    def reserved(self) -> int:
        return sum(self.reserved_by.values())

    @property
    def resident_samples(self) -> int:
        return sum(l.n for l in self.resident.values())

    @property
    def used(self) -> int:
        """Samples occupying local memory now (resident + pending + unacknowledged + reserved)."""
        return self.resident_samples + len(self.pending) + self.outgoing + self.reserved

    def free(self) -> float:
        return self.capacity - self.used

    def require(self, n: int) -> None:
        """Raise :class:`MemoryBudgetError` unless ``n`` more samples fit."""
        if self.used + n > self.capacity:
            raise MemoryBudgetError(f"local memory budget M_bar={self.capacity} exceeded: used {self.used} + {n}")


class RemoteStore:
    """Cloud memory: all leaves not held locally (``leaves``), plus the cloud's durable bookkeeping.

    The cloud works on this in-memory working set and calls :meth:`commit` after every change,
    *before* acknowledging anything (write-before-change). This in-process store cannot fail;
    :class:`rehyb_torch.networked.remote.ZmqRemoteStore` persists each commit in a separate server
    process (SQLite) and raises :class:`TransportError` when it cannot, after which the cloud rolls
    the change back (``can_fail`` is True there).
    """

    can_fail = False

    def __init__(self) -> None:
        self.leaves: dict[int, LeafGP] = {}
        self.commits = 0

    @property
    def num_samples(self) -> int:
        return sum(l.n for l in self.leaves.values())

    def commit(self, op_id: str, upserts: dict[int, LeafGP], deletes: list[int], state: dict[str, object]) -> None:
        """Make a change durable: leaf records ``upserts`` / ``deletes`` and the cloud ``state``
        (parked samples, applied upload ids, download outbox, tree). In-process: nothing to do."""
        self.commits += 1
