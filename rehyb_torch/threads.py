"""One place that sets and scopes the thread pools used by rehyb_torch's hot paths.

Why: torch's CPU build runs its intra-op work and MKL's LAPACK on a GNU OpenMP pool whose idle
threads *spin* at every barrier. When another process keeps a core busy, a two-thread region has
one of its threads descheduled, and the other burns its time slice waiting for it; LAPACK routines
with many short parallel regions (``potri`` behind ``torch.cholesky_inverse``, ``potrs`` behind
``torch.cholesky_solve``, ``trsv``) then run 10-60x slower than on one thread (measured on the
2-core development machine, see ``docs/gp.md``, section "Threads", and ``docs/threads.md``). Level-3 kernels (``potrf``,
``trsm``, ``gemm``) only lose their parallel speed-up. One thread never collapses.

What: every hot path of the library (exact-GP fit / predict / update, the LoG-GP's small-matrix
BLAS, the networked scheme's tick / predict / observe, the Lagrangian-GP fit and predict, the
stable GP dynamical system's fits, control and rollouts; functions use the :func:`scoped`
decorator) runs inside :func:`hot_path`, which sets torch's intra-op pool
(torch + MKL + OpenMP) and the OpenBLAS pools of numpy/scipy to a chosen count and restores them
on exit. The count is

* the user's override, if set: :func:`set_num_threads` (process wide), the :func:`num_threads`
  context manager (scoped), or the environment variable ``REHYB_TORCH_NUM_THREADS`` (an int or
  ``auto``); an override is used as given (no heuristics);
* otherwise (``auto``): ``min(torch.get_num_threads(), work cap, free cores)`` where the work cap
  allows one thread per ``MIN_FLOPS_PER_THREAD`` floating point operations of the call, and the
  free cores are the CPUs of this process's affinity mask minus the tasks of *other* processes that
  are runnable right now (``/proc/loadavg`` field 4 minus this process's running threads, read in
  about 10 us per call). So an idle machine gets every thread the user allowed, a machine with a
  busy core gets one thread per free core, and small calls stay on one thread.

Inside a container ``/proc/loadavg`` counts the host's tasks; the heuristic then errs towards one
thread (never slower than one thread, possibly slower than a parallel fit on an idle host); set an
override there.

``BlasThreadLimit`` (moved here from the LoG-GP backend) limits only the OpenBLAS pools of
numpy/scipy, through their ctypes entry points (about 1 us per use).
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import torch

__all__ = [
    "ENV_VAR",
    "MIN_FLOPS_PER_THREAD",
    "BlasThreadLimit",
    "set_num_threads",
    "get_num_threads",
    "num_threads",
    "hot_path",
    "scoped",
    "choose_threads",
    "free_cores",
    "FREE_CORES_TTL_S",
    "other_runnable_tasks",
    "last_choice",
    "set_thread_budget",
    "get_thread_budget",
    "experiment_threads",
]

ENV_VAR = "REHYB_TORCH_NUM_THREADS"
MIN_FLOPS_PER_THREAD = 5e7
"""Work (floating point operations) per extra thread below which a call stays on fewer threads.

5e7 flop is about 1.5 ms on one core at 30 GFlop/s, well above the 5-20 us cost of an OpenMP
fork/join, so splitting such a call can pay; smaller calls gain nothing from threads."""

F = TypeVar("F", bound=Callable[..., Any])

_lock = threading.RLock()
_override: int | None = None  # set_num_threads / num_threads; None: env var, else auto
_budget: int | None = None  # set_thread_budget / experiment_threads; None: torch.get_num_threads()
_tls = threading.local()  # hot-path nesting depth per Python thread
_last: dict[str, int] = {"threads": 0}


def _check_n(n: Any, name: str = "n") -> int | None:
    if n is None or (isinstance(n, str) and n.strip().lower() == "auto"):
        return None
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"{name} must be a positive int, None or 'auto', got {n!r}")
    return int(n)


def set_num_threads(n: int | str | None) -> None:
    """Set the thread count of rehyb_torch's hot paths for this process.

    Args:
        n: a positive int (used as given), or ``None`` / ``"auto"`` to return to the default
            (the ``REHYB_TORCH_NUM_THREADS`` environment variable if set, else the automatic choice).

    Unlike :func:`torch.set_num_threads` this does not change the pools outside the library's hot
    paths.
    """
    global _override
    v = _check_n(n)
    with _lock:
        _override = v


def _env_threads() -> int | None:
    raw = os.environ.get(ENV_VAR)
    if raw is None or raw.strip() == "":
        return None
    try:
        return _check_n(raw if raw.strip().lower() == "auto" else int(raw), ENV_VAR)
    except (TypeError, ValueError):
        raise ValueError(f"environment variable {ENV_VAR} must be a positive int or 'auto', got {raw!r}") from None


def get_num_threads() -> int | None:
    """The configured hot-path thread count: an int (override or env var) or ``None`` (automatic)."""
    with _lock:
        if _override is not None:
            return _override
    return _env_threads()


@contextlib.contextmanager
def num_threads(n: int | str | None) -> Iterator[None]:
    """Scope :func:`set_num_threads` to a ``with`` block (restored on exit, also on error)."""
    global _override
    v = _check_n(n)
    with _lock:
        old = _override
        _override = v
    try:
        yield
    finally:
        with _lock:
            _override = old


def _affinity_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def _own_running_threads() -> int:
    """Threads of this process in state R (running/runnable), from ``/proc/self/task/*/stat``."""
    n = 0
    try:
        for tid in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{tid}/stat", "rb") as f:
                    s = f.read()
            except OSError:
                continue
            # the state is the first field after the parenthesised command name
            if s[s.rfind(b")") + 2: s.rfind(b")") + 3] == b"R":
                n += 1
    except OSError:  # pragma: no cover - no procfs
        return 1
    return max(n, 1)


def other_runnable_tasks() -> int:
    """Runnable tasks of *other* processes right now (``/proc/loadavg`` field 4 minus our own).

    Returns 0 where procfs is unavailable (then only the affinity mask limits the count).
    """
    try:
        with open("/proc/loadavg", "rb") as f:
            running = int(f.read().split()[3].split(b"/")[0])
    except (OSError, ValueError, IndexError):  # pragma: no cover - non-Linux
        return 0
    return max(0, running - _own_running_threads())


FREE_CORES_TTL_S = 0.05
"""How long a :func:`free_cores` reading is reused by the automatic choice (seconds)."""
_free_cache: list[float] = [-1.0, 1.0]  # [time of reading, value]


def free_cores(max_age: float = 0.0) -> int:
    """CPUs of this process's affinity mask not taken by other runnable tasks (at least 1).

    Args:
        max_age: reuse a reading younger than this many seconds (the procfs scan of this
            process's threads costs 50-250 us; :func:`choose_threads` uses ``FREE_CORES_TTL_S``).
    """
    now = time.monotonic()
    if max_age > 0 and now - _free_cache[0] < max_age:
        return int(_free_cache[1])
    v = max(1, _affinity_cores() - other_runnable_tasks())
    _free_cache[0], _free_cache[1] = now, float(v)
    return v


def set_thread_budget(n: int | None) -> None:
    """Most threads the automatic choice may give an outermost hot path (``None``: the default,
    :func:`torch.get_num_threads` at the call).

    With a budget, torch's own pool can stay at one thread for everything outside the hot paths
    (see :func:`experiment_threads`) while a hot path that is big enough still gets up to ``n``
    threads. Nested hot paths stay capped by the enclosing one. An override
    (:func:`set_num_threads`, ``REHYB_TORCH_NUM_THREADS``) is used as given, budget or not.
    """
    global _budget
    v = _check_n(n, "n")
    with _lock:
        _budget = v


def get_thread_budget() -> int | None:
    """The budget of :func:`set_thread_budget` (``None``: none set)."""
    return _budget


def experiment_threads(n: int) -> None:
    """Thread policy of an experiment script run with ``--threads n`` (process wide).

    The script's own code (simulation, MuJoCo/numpy glue, small torch ops) runs on **one**
    thread: torch's pool and the OpenBLAS pools of numpy/scipy are set to 1, since such code only
    pays the fork/join and spin-wait cost of a second thread. The library's hot paths then get up
    to ``n`` threads from the automatic choice (work estimate and free cores), through
    :func:`set_thread_budget`. So ``--threads 2`` can only change the scoped calls where a
    second thread was judged to pay.

    Args:
        n: the user's thread count (>= 1).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    set_thread_budget(n)
    torch.set_num_threads(1)
    for _get, set_ in BlasThreadLimit._get_fns():
        set_(1)


def choose_threads(flops: float | None = None, requested: int | None = None) -> int:
    """Thread count for one hot-path call of about ``flops`` floating point operations.

    Args:
        flops: work estimate of the call (``None``: no work cap).
        requested: upper bound (default :func:`torch.get_num_threads`).

    Returns the override if one is configured (see :func:`get_num_threads`), else
    ``min(requested, flops / MIN_FLOPS_PER_THREAD, free_cores())``, at least 1, where
    ``requested`` defaults to the budget (:func:`set_thread_budget`) for an outermost hot path
    and to :func:`torch.get_num_threads` otherwise.
    """
    cfg = get_num_threads()
    if cfg is not None:
        return cfg
    if requested is None:
        outer = _budget is not None and getattr(_tls, "depth", 0) == 0
        requested = _budget if outer else torch.get_num_threads()
    n = int(requested)
    if flops is not None:
        n = min(n, max(1, int(flops // MIN_FLOPS_PER_THREAD)))
    if n > 1:
        n = min(n, free_cores(FREE_CORES_TTL_S))
    return max(1, n)


def last_choice() -> int:
    """Thread count chosen by the most recent :func:`hot_path` entry (0 before the first)."""
    return _last["threads"]


class BlasThreadLimit:
    """Context manager limiting the OpenBLAS pools of numpy/scipy to ``threads`` (``None``: no-op).

    The libraries are found once with ``threadpoolctl`` (nothing is limited when it is missing);
    the ``openblas_get/set_num_threads`` entry points are then called directly through ctypes
    (about 1 us per use; threadpoolctl's own per-call symbol lookup costs about 100 us). Pools
    with an OpenMP threading layer go through threadpoolctl's controller. Re-entrant: each
    ``__enter__`` saves the counts it found and ``__exit__`` restores them.
    """

    _shared_fns: list[tuple[Any, Any]] | None = None

    def __init__(self, threads: int | None = 1) -> None:
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads must be a positive int or None, got {threads!r}")
        self.threads = threads
        self._saved: list[list[int]] = []

    @classmethod
    def _get_fns(cls) -> list[tuple[Any, Any]]:
        if cls._shared_fns is None:
            fns: list[tuple[Any, Any]] = []
            try:
                from threadpoolctl import ThreadpoolController

                for lib in ThreadpoolController().lib_controllers:
                    if lib.user_api != "blas":
                        continue
                    try:
                        if lib.internal_api != "openblas" or getattr(lib, "threading_layer", "") == "openmp":
                            raise AttributeError
                        prefix, suffix = lib._find_affixes()
                        get = getattr(lib.dynlib, f"{prefix}openblas_get_num_threads{suffix}")
                        set_ = getattr(lib.dynlib, f"{prefix}openblas_set_num_threads{suffix}")
                        fns.append((get, set_))
                    except Exception:
                        fns.append((lib.get_num_threads, lib.set_num_threads))
            except Exception:  # pragma: no cover - threadpoolctl missing
                fns = []
            cls._shared_fns = fns
        return cls._shared_fns

    def __enter__(self) -> "BlasThreadLimit":
        old: list[int] = []
        if self.threads is not None:
            for get, set_ in self._get_fns():
                n = int(get())
                old.append(n)
                if n != self.threads:
                    set_(self.threads)
        self._saved.append(old)
        return self

    def __exit__(self, *exc: Any) -> None:
        old = self._saved.pop() if self._saved else []
        if self.threads is None:
            return
        for (get, set_), n in zip(self._get_fns(), old):
            if n != self.threads:
                set_(n)


class _HotPath:
    """Context manager behind :func:`hot_path` (a class: about 3 us per use, no generator)."""

    __slots__ = ("n", "old", "blas")

    def __init__(self, n: int, blas: bool) -> None:
        self.n = n
        self.old = 0
        self.blas = BlasThreadLimit(n if blas else None)

    def __enter__(self) -> int:
        _last["threads"] = self.n
        _tls.depth = getattr(_tls, "depth", 0) + 1
        self.old = torch.get_num_threads()
        if self.n != self.old:
            torch.set_num_threads(self.n)
        self.blas.__enter__()
        return self.n

    def __exit__(self, *exc: object) -> None:
        _tls.depth = getattr(_tls, "depth", 1) - 1
        self.blas.__exit__()
        if self.n != self.old:
            torch.set_num_threads(self.old)


def hot_path(flops: float | None = None, threads: int | None = None, blas: bool = True) -> _HotPath:
    """Context manager running a block with torch's intra-op pool (torch, MKL, OpenMP) and the
    OpenBLAS pools of numpy/scipy at one thread count.

    Args:
        flops: work estimate used by the automatic choice (see :func:`choose_threads`).
        threads: force this count (else :func:`choose_threads`).
        blas: also set the OpenBLAS pools of numpy/scipy (``False`` for torch-only code: saves
            about 2-7 us per use).

    ``with hot_path(flops) as n:`` binds the count. Everything is restored on exit (also on error);
    nesting is allowed (in automatic mode an inner block never gets more threads than the outer
    one set, since the choice is capped by :func:`torch.get_num_threads`).
    """
    if threads is None:
        n = choose_threads(flops)
    else:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be a positive int, got {threads!r}")
        n = threads
    return _HotPath(n, blas)


def scoped(flops: float | Callable[..., float | None] | None = None, blas: bool = False) -> Callable[[F], F]:
    """Decorator: run a function or method inside :func:`hot_path`.

    Args:
        flops: work estimate of one call, a number or a function of the call's arguments
            (``None``: no work cap, only the free cores limit the count).
        blas: also set the OpenBLAS pools of numpy/scipy.

    Used on the library's public fit / predict / update / simulate entry points whose torch ops
    are large enough to fork torch's intra-op pool (elementwise ops over more than about 32k
    elements, LAPACK calls): with a core taken by another process they then run on one thread
    instead of spin-waiting for a descheduled one. Nested scopes never raise the count.
    """

    def deco(fn: F) -> F:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            f = flops(*args, **kwargs) if callable(flops) else flops
            with hot_path(f, blas=blas):
                return fn(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return deco
