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
  direction, eq. (5)), with optional seeded jitter on the delay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from rehyb_torch.networked.tree import LeafGP

__all__ = [
    "MemoryBudgetError",
    "SampleBuffer",
    "Message",
    "Transport",
    "SimulatedLink",
    "LocalStore",
    "RemoteStore",
]


class MemoryBudgetError(RuntimeError):
    """Raised when an operation would exceed the local budget M_bar (nothing was changed)."""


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


@dataclass
class Message:
    """One transfer. ``leaves`` maps leaf id -> :class:`LeafGP`; ``samples`` holds loose samples.

    ``kind`` is ``"upload"`` (local -> cloud) or ``"download"`` (cloud -> local); ``meta`` carries
    small control data (e.g. the set of leaves the local side must retain) not counted as samples.
    """

    kind: str
    leaves: dict[int, LeafGP]
    samples: SampleBuffer
    meta: dict[str, object] = field(default_factory=dict)
    sent_at: float = 0.0
    arrives_at: float = 0.0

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
        self._queue.append(msg)
        return msg.arrives_at

    def poll(self, now: float) -> list[Message]:
        ready = [m for m in self._queue if m.arrives_at <= now + 1e-12]
        if ready:
            self._queue = [m for m in self._queue if m.arrives_at > now + 1e-12]
            ready.sort(key=lambda m: m.arrives_at)
        return ready

    def in_transit(self) -> list[Message]:
        return list(self._queue)


class LocalStore:
    """Local memory with hard budget ``M_bar`` samples, eq. (4).

    ``resident`` leaves are usable for prediction and updates (eq. (13)); ``pending`` are samples
    whose leaf is not resident (they wait for the next upload); ``outgoing`` counts samples of
    sent uploads until delivery; ``reserved`` counts announced downloads until they arrive.
    """

    def __init__(self, capacity: float) -> None:
        if not (capacity >= 1):
            raise ValueError(f"capacity (M_bar) must be >= 1 sample or math.inf, got {capacity}")
        self.capacity = capacity
        self.resident: dict[int, LeafGP] = {}
        self.pending = SampleBuffer()
        self.outgoing = 0
        self.reserved = 0

    @property
    def resident_samples(self) -> int:
        return sum(l.n for l in self.resident.values())

    @property
    def used(self) -> int:
        """Samples occupying local memory now (resident + pending + outgoing + reserved)."""
        return self.resident_samples + len(self.pending) + self.outgoing + self.reserved

    def free(self) -> float:
        return self.capacity - self.used

    def require(self, n: int) -> None:
        """Raise :class:`MemoryBudgetError` unless ``n`` more samples fit."""
        if self.used + n > self.capacity:
            raise MemoryBudgetError(f"local memory budget M_bar={self.capacity} exceeded: used {self.used} + {n}")


class RemoteStore:
    """Cloud memory: all leaves not held locally and loose samples received from the local side."""

    def __init__(self) -> None:
        self.leaves: dict[int, LeafGP] = {}

    @property
    def num_samples(self) -> int:
        return sum(l.n for l in self.leaves.values())
