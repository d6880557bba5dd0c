"""Locally growing random trees of Gaussian processes (LoG-GP).

Paper references are to the D5.4 deliverable "GP-based system identification" and its papers:
paper 1 Sec. III-B (tree construction steps 1)-5), routing eq. (6), online hyperparameters
eqs. (7)-(8), mixture of experts eq. (9)) and paper 3 Sec. III-B/C (generalized product of experts
eq. (8), error bound eqs. (10)-(12), restricted prediction eq. (13)).

Design (see ``docs/loggp.md``):

* **Shared tree, p targets.** One routing tree for all ``p`` outputs (one Bernoulli path per
  sample), but every output has its own hyperparameters, Cholesky factor and ``L^{-1} y`` per
  leaf, so a shared tree with ``p`` outputs is the same model as ``p`` LoG-GPs that happen to
  share their random splits (paper 1 Sec. IV-A uses one LoG-GP per target; the tree only depends
  on the inputs, so sharing it costs nothing in accuracy and saves ``p - 1`` traversals/splits).
* **Preallocated slots.** Leaf data live in buffers ``X [S, N_bar, d]``, ``Y [S, N_bar, p]``,
  ``L [S, p, N_bar, N_bar]`` (lower Cholesky factor of ``K + sigma_n^2 I``) and
  ``z [S, p, N_bar] = L^{-1} y``; the tree in integer/float arrays (split dim, split value,
  overlap width, children, parent, node -> slot).  On a split the left child reuses the parent's
  slot and the right child takes a new one.  Capacity grows by 25% ahead of need, a few slots
  copied per update (bounded work per update; memory proportional to the stored samples).
* **Rank-one growth.** A new sample extends the leaf's factor by one row
  ``[l^T, sqrt(c - l^T l)]`` with ``l = L^{-1} k(X, x)`` and ``z`` by one entry: O(n^2), no
  refactorisation.  Predictions only need ``v = L^{-1} k(X, x)``: ``mu = v^T z``,
  ``sigma^2 = k(x, x) - v^T v`` (eqs. (4)-(5) of paper 1) -- ``alpha`` is never formed.
* **Hyperparameters** are per leaf and per output, stored as logarithms
  ``theta~ = [log l_1..log l_d, log sigma_f, log sigma_n]``; children inherit the parent's values
  (and RPROP step sizes) at a split and evolve independently afterwards.
"""

from __future__ import annotations

import ctypes
import heapq
import math
import mmap
import sys
import warnings
import zlib
from collections.abc import Iterable, Sequence
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn

from ..gp import bounds as gp_bounds
from ..gp.optim import RPROP_ETA_MINUS, RPROP_ETA_PLUS
from ._backend import BlasThreadLimit, NumpyBackend, TorchBackend

__all__ = ["LoGGP"]

_SLOT_BUFFERS = ("X", "Y", "L", "z", "count", "log_ls", "log_sf", "log_sn", "rp_step", "rp_prev", "slot_node")
_NODE_BUFFERS = ("split_dim", "split_val", "overlap", "child", "parent", "node_slot")
_POOL = 1024

# RPROP constants of the authors' Simulink block (see docs/loggp.md); _hyper_step is the in-place
# numpy form of rehyb_torch.gp.optim.rprop_step
_ETA_PLUS, _ETA_MINUS = RPROP_ETA_PLUS, RPROP_ETA_MINUS


def _as_float_tuple(v: Any, n: int, name: str) -> list[float]:
    t = torch.as_tensor(v, dtype=torch.float64).reshape(-1)
    if t.numel() == 1:
        t = t.expand(n)
    if t.numel() != n:
        raise ValueError(f"{name} must be a scalar or have {n} entries, got shape {tuple(torch.as_tensor(v).shape)}")
    if not bool(torch.isfinite(t).all()) or bool((t <= 0).any()):
        raise ValueError(f"{name} must be finite and > 0, got {t.tolist()}")
    return t.tolist()


def _libc_madvise() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        f = libc.madvise
    except (OSError, AttributeError):  # pragma: no cover
        return None
    f.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    f.restype = ctypes.c_int
    return f


_MADVISE = _libc_madvise()
_MADV_DONTNEED = 4  # Linux
_PAGE = mmap.PAGESIZE


def _page_span(t: Tensor) -> tuple[int, int] | None:
    """Page-aligned inner address range of a large CPU tensor's memory (its first and last page
    excluded: they may hold the allocator's bookkeeping), or None (small, not CPU, no madvise)."""
    if _MADVISE is None or t.device.type != "cpu":
        return None
    nbytes = t.numel() * t.element_size()
    if nbytes < (4 << 20):
        return None
    p = t.data_ptr()
    lo = (p // _PAGE + 2) * _PAGE
    hi = ((p + nbytes) // _PAGE - 1) * _PAGE
    return (lo, hi) if hi > lo else None


def _madvise_dontneed(lo: int, hi: int) -> None:
    """Return the pages of ``[lo, hi)`` (memory that is about to be freed) to the OS."""
    _MADVISE(lo, hi - lo, _MADV_DONTNEED)


class _SplitFailed(Exception):
    """Internal: a split could not be completed (the tree was left unchanged)."""


class LoGGP(nn.Module):
    """Locally growing random tree of GPs with rank-one leaf updates (paper 1 Sec. III-B).

    Args:
        input_dim: d, input dimension.
        output_dim: p, number of targets (shared tree, per-output leaf GPs).
        n_bar: N_bar, maximum number of samples per leaf.
        overlap_ratio: o_n / (extent of the leaf data along the split dimension), eq. (6).
        max_leaves: cap on the number of leaves (None: unbounded).  When reached, a sample that
            routes into a full leaf is discarded (counted in ``num_discarded``).
        lengthscale: initial l_i, scalar, ``[d]`` or ``[p, d]``.
        signal_std: initial sigma_f, scalar or ``[p]``.
        noise_std: initial sigma_n, scalar or ``[p]``.
        hyper_update: ``"rprop"`` (paper's choice), ``"sgd"`` (steepest ascent, eq. (8) with
            psi = identity and step ``lr``) or None (fixed hyperparameters).
        aggregation: ``"moe"`` (eq. (9)) or ``"gpoe"`` (paper 3 eq. (8)).
        seed: seed of the explicit ``torch.Generator`` used for the Bernoulli routing draws.
        dtype: floating dtype of all buffers (float64 recommended).
        device: device of the buffers.
        backend: ``"auto"`` (numpy/BLAS on CPU, torch elsewhere), ``"numpy"`` or ``"torch"``.
        lr: step width Delta_t for ``hyper_update="sgd"``.
        rprop_init_step: initial RPROP step Delta_0 (in log-hyperparameter space).
        rprop_step_bounds: ``(min, max)`` RPROP step sizes (log space).  The authors' Simulink
            block bounds its steps to [1e-6, 50]; in log space 50 is meaningless, so the default
            upper bound is 0.2 (a factor e^0.2 = 1.22 per update at most).
        noise_min: lower bound on sigma_n during adaptation (keeps K + sigma_n^2 I well conditioned).
        hyper_range: ``(lo, hi)`` multiplicative box around the initial values within which
            adapted lengthscales, sigma_f and sigma_n stay (per-sample LML steps on a leaf with a
            handful of points would otherwise run to degenerate values).
        initial_slots: initial slot capacity.  It grows by 25% (at least 16 slots) ahead of need:
            new buffers are filled a few slots per update while the old ones stay the state, so
            no update copies the whole model (see ``docs/loggp.md``, Storage).
        split_metric: how "largest spread" is measured when choosing the split dimension:
            ``"lengthscale"`` (extent divided by the leaf's length scale, i.e. in the kernel's
            own metric; default) or ``"raw"`` (extent in input units, as in the authors' code).
        blas_threads: BLAS threads inside ``update``/``predict``/``error_bound`` (restored on
            return, ~1.5 us); None leaves the process setting alone.  Default 1: a multithreaded
            BLAS is many times slower on these small matrices (see ``BlasThreadLimit``).
        max_active_leaves: K, the most leaves a prediction aggregates.  The K leaves of largest
            weight omega_l(x) enter with ``omega_l - omega_(K+1)`` (the (K+1)-th largest weight
            subtracted), so the prediction stays continuous in x while its cost is bounded when
            many leaves overlap one point.  None: all leaves with omega_l(x) > 0.
        balance: keep the tree shallow on monotone inputs (e.g. time) by weight-preserving
            rotations after a split (the leaf weights of eq. (9) are unchanged).
        hyper_every: make the hyperparameter step of eq. (8) on every ``hyper_every``-th sample
            added to a leaf (1: every update, the paper's rule).
        hyper_outputs: ``"all"`` steps every output at each step; ``"cycle"`` steps one output per
            step, cycling through them (the O(N_bar^3) work of one update is one output's).
        hyper_min_samples: no hyperparameter step on leaves with fewer samples.
        hyper_prior_std: tau; if set, the step ascends the log posterior of eq. (3) plus a
            Gaussian prior N(theta~_0, tau^2) on every log-hyperparameter around its initial
            value (gradient (7) minus (theta~ - theta~_0) / tau^2): a leaf of ~N_bar correlated
            trajectory samples then adapts without drifting away from well-fitted values.
        hyper_accept: ``"always"`` takes every step of eq. (8); ``"improve"`` keeps a step only if
            it raises the leaf's objective (LML (3), plus the prior's log density with
            ``hyper_prior_std``) on the leaf's data -- computed from the new factor at no extra
            O(n^3) cost -- and otherwise keeps the old values and halves the RPROP steps.
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int = 1,
        n_bar: int = 100,
        overlap_ratio: float = 0.01,
        max_leaves: int | None = None,
        lengthscale: float | Sequence[float] | Tensor = 1.0,
        signal_std: float | Sequence[float] | Tensor = 1.0,
        noise_std: float | Sequence[float] | Tensor = 0.1,
        hyper_update: Literal["rprop", "sgd"] | None = None,
        aggregation: Literal["moe", "gpoe"] = "moe",
        seed: int = 0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        backend: Literal["auto", "numpy", "torch"] = "auto",
        lr: float = 1e-3,
        rprop_init_step: float = 0.02,
        rprop_step_bounds: tuple[float, float] = (1e-6, 0.2),
        noise_min: float = 1e-3,
        hyper_range: tuple[float, float] = (0.1, 10.0),
        initial_slots: int = 16,
        blas_threads: int | None = 1,
        split_metric: Literal["lengthscale", "raw"] = "lengthscale",
        max_active_leaves: int | None = 16,
        balance: bool = True,
        hyper_every: int = 1,
        hyper_outputs: Literal["all", "cycle"] = "all",
        hyper_min_samples: int = 2,
        hyper_prior_std: float | None = None,
        hyper_accept: Literal["always", "improve"] = "always",
        hyper_spread: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(input_dim, int) or input_dim < 1:
            raise ValueError(f"input_dim must be an int >= 1, got {input_dim!r}")
        if not isinstance(output_dim, int) or output_dim < 1:
            raise ValueError(f"output_dim must be an int >= 1, got {output_dim!r}")
        if not isinstance(n_bar, int) or n_bar < 2:
            raise ValueError(f"n_bar must be an int >= 2, got {n_bar!r}")
        if not (math.isfinite(overlap_ratio) and overlap_ratio >= 0):
            raise ValueError(f"overlap_ratio must be finite and >= 0, got {overlap_ratio!r}")
        if max_leaves is not None and (not isinstance(max_leaves, int) or max_leaves < 1):
            raise ValueError(f"max_leaves must be None or an int >= 1, got {max_leaves!r}")
        if hyper_update not in (None, "rprop", "sgd"):
            raise ValueError(f"hyper_update must be 'rprop', 'sgd' or None, got {hyper_update!r}")
        if aggregation not in ("moe", "gpoe"):
            raise ValueError(f"aggregation must be 'moe' or 'gpoe', got {aggregation!r}")
        if dtype not in (torch.float64, torch.float32):
            raise ValueError(f"dtype must be torch.float64 or torch.float32, got {dtype}")
        if backend not in ("auto", "numpy", "torch"):
            raise ValueError(f"backend must be 'auto', 'numpy' or 'torch', got {backend!r}")
        if not (noise_min > 0 and 0 < hyper_range[0] <= 1.0 <= hyper_range[1]):
            raise ValueError(f"need noise_min > 0 and 0 < hyper_range[0] <= 1 <= hyper_range[1], got {noise_min}, {hyper_range}")
        if not (0 < rprop_step_bounds[0] <= rprop_init_step <= rprop_step_bounds[1]):
            raise ValueError(f"need 0 < rprop_step_bounds[0] <= rprop_init_step <= rprop_step_bounds[1], got {rprop_step_bounds}, {rprop_init_step}")
        d, p = input_dim, output_dim
        self.input_dim, self.output_dim, self.n_bar = d, p, n_bar
        self.overlap_ratio = float(overlap_ratio)
        self.max_leaves = max_leaves
        self.hyper_update = hyper_update
        self.aggregation = aggregation
        self.backend_name = backend
        self.lr = float(lr)
        self.rprop_init_step = float(rprop_init_step)
        self.noise_min = float(noise_min)
        self.hyper_range = (float(hyper_range[0]), float(hyper_range[1]))
        self.rprop_step_bounds = (float(rprop_step_bounds[0]), float(rprop_step_bounds[1]))
        self.seed = int(seed)
        self._blas = BlasThreadLimit(blas_threads)
        if split_metric not in ("lengthscale", "raw"):
            raise ValueError(f"split_metric must be 'lengthscale' or 'raw', got {split_metric!r}")
        self.split_metric = split_metric
        if max_active_leaves is not None and (not isinstance(max_active_leaves, int) or isinstance(max_active_leaves, bool) or max_active_leaves < 1):
            raise ValueError(f"max_active_leaves must be None or an int >= 1, got {max_active_leaves!r}")
        self.max_active_leaves = max_active_leaves
        self.balance = bool(balance)
        if not isinstance(hyper_every, int) or hyper_every < 1:
            raise ValueError(f"hyper_every must be an int >= 1, got {hyper_every!r}")
        if hyper_outputs not in ("all", "cycle"):
            raise ValueError(f"hyper_outputs must be 'all' or 'cycle', got {hyper_outputs!r}")
        if not isinstance(hyper_min_samples, int) or not (2 <= hyper_min_samples <= n_bar):
            raise ValueError(f"hyper_min_samples must be an int in [2, n_bar={n_bar}], got {hyper_min_samples!r}")
        self.hyper_every = hyper_every
        self.hyper_outputs = hyper_outputs
        self.hyper_min_samples = hyper_min_samples
        if hyper_prior_std is not None and not (math.isfinite(hyper_prior_std) and hyper_prior_std > 0):
            raise ValueError(f"hyper_prior_std must be None or finite and > 0, got {hyper_prior_std!r}")
        self.hyper_prior_std = None if hyper_prior_std is None else float(hyper_prior_std)
        if hyper_accept not in ("always", "improve"):
            raise ValueError(f"hyper_accept must be 'always' or 'improve', got {hyper_accept!r}")
        self.hyper_accept = hyper_accept
        self.hyper_spread = bool(hyper_spread)

        ls = torch.as_tensor(lengthscale, dtype=torch.float64)
        if ls.numel() == 1:
            ls = ls.reshape(1, 1).expand(p, d)
        elif ls.shape == (d,):
            ls = ls.reshape(1, d).expand(p, d)
        elif ls.shape != (p, d):
            raise ValueError(f"lengthscale must be a scalar, [d]={d} or [p, d]=[{p}, {d}], got {tuple(ls.shape)}")
        if not bool(torch.isfinite(ls).all()) or bool((ls <= 0).any()):
            raise ValueError("lengthscale must be finite and > 0")
        sf = torch.tensor(_as_float_tuple(signal_std, p, "signal_std"), dtype=torch.float64)
        sn = torch.tensor(_as_float_tuple(noise_std, p, "noise_std"), dtype=torch.float64)
        self.register_buffer("init_log_ls", ls.log().clone().to(dtype))
        self.register_buffer("init_log_sf", sf.log().to(dtype))
        self.register_buffer("init_log_sn", sn.log().to(dtype))
        # box for the adapted log-hyperparameters theta~ = [log l, log sigma_f, log sigma_n]
        r_lo, r_hi = math.log(float(hyper_range[0])), math.log(float(hyper_range[1]))
        th0 = torch.cat([ls.log(), sf.log()[:, None], sn.log()[:, None]], 1)  # [p, d + 2]
        th_lo = th0 + r_lo
        th_lo[:, d + 1] = torch.clamp_min(th_lo[:, d + 1], math.log(float(noise_min)))
        self.register_buffer("theta_lo", th_lo.to(dtype))
        self.register_buffer("theta_hi", (th0 + r_hi).to(dtype))

        S = max(1, int(initial_slots) if max_leaves is None else min(int(initial_slots), max_leaves))
        dev = torch.device(device) if device is not None else torch.device("cpu")
        self._alloc(S, dtype, dev)
        # n_nodes, n_slots, N, discarded, refused, growth target capacity (0: none), growth progress,
        # pending hyperparameter step (slot + 1, 0: none), its output, its leaf node
        self.register_buffer("meta", torch.zeros(10, dtype=torch.int64, device=dev))
        # pending step of hyper_spread: proposed theta~, RPROP step sizes, effective gradient
        self.register_buffer("hyper_pend", torch.zeros(3, d + 2, dtype=dtype, device=dev))
        gen = torch.Generator(device="cpu")
        gen.manual_seed(self.seed)
        self._gen = gen
        self.register_buffer("rng_state", gen.get_state().clone())
        self.register_buffer("rng_pool", torch.rand(_POOL, generator=gen, dtype=torch.float64))
        self.register_buffer("rng_idx", torch.zeros(1, dtype=torch.int64))
        self.register_buffer("checksum", torch.zeros(0, dtype=torch.int64))
        self.checksum = torch.zeros(len(self._buffers) - 1, dtype=torch.int64, device=dev)
        self._refresh()
        # root node = leaf 0 in slot 0
        a = self._a
        a["meta"][0] = 1
        a["meta"][1] = 1
        self._init_slot(0, 0)
        self._rebuild_lists()
        self.register_load_state_dict_post_hook(LoGGP._post_load)

    # ------------------------------------------------------------------------------------------
    # storage
    # ------------------------------------------------------------------------------------------
    def _slot_shapes(self, S: int) -> dict[str, tuple[tuple[int, ...], torch.dtype | None]]:
        d, p, nb = self.input_dim, self.output_dim, self.n_bar
        i64 = torch.int64
        return {
            "X": ((S, nb, d), None),
            "Y": ((S, nb, p), None),
            "L": ((S, p, nb, nb), None),
            "z": ((S, p, nb), None),
            "count": ((S,), i64),
            "log_ls": ((S, p, d), None),
            "log_sf": ((S, p), None),
            "log_sn": ((S, p), None),
            "rp_step": ((S, p, d + 2), None),
            "rp_prev": ((S, p, d + 2), None),
            "slot_node": ((S,), i64),
            # derived caches
            "inv_ls": ((S, p, d), None),
            "sf2": ((S, p), None),
            "sn2": ((S, p), None),
            "nhil2": ((S, p, d), None),
        }

    def _node_shapes(self, S: int) -> dict[str, tuple[tuple[int, ...], torch.dtype | None]]:
        Nn = 2 * S
        i64 = torch.int64
        return {
            "split_dim": ((Nn,), i64),
            "split_val": ((Nn,), None),
            "overlap": ((Nn,), None),
            "child": ((Nn, 2), i64),
            "parent": ((Nn,), i64),
            "node_slot": ((Nn,), i64),
        }

    def _alloc(self, S: int, dtype: torch.dtype, dev: torch.device) -> None:
        for name, (shape, dt) in {**self._slot_shapes(S), **self._node_shapes(S)}.items():
            fill = -1 if name in ("child", "parent", "node_slot", "slot_node") else 0
            t = torch.full(shape, fill, dtype=dt or dtype, device=dev)
            # the derived caches (1/l, sigma_f^2, sigma_n^2) are saved too, so a loaded model
            # reproduces predictions bit for bit
            self.register_buffer(name, t)

    @property
    def capacity(self) -> int:
        """Number of preallocated leaf slots S."""
        return int(self.X.shape[0])

    def _grow(self, new_S: int) -> None:
        """Reallocate all slot/node buffers to capacity ``new_S`` (copying the used part)."""
        old_S = self.capacity
        shapes = {**self._slot_shapes(new_S), **self._node_shapes(new_S)}
        for name, (shape, dt) in shapes.items():
            old = getattr(self, name)
            fill = -1 if name in ("child", "parent", "node_slot", "slot_node") else 0
            t = torch.full(shape, fill, dtype=old.dtype, device=old.device)
            n_old = old.shape[0]
            t[:n_old].copy_(old)
            self._buffers[name] = t
            del old
        del old_S
        self._refresh()
        if hasattr(self, "_cnt"):
            self._cnt.extend([0] * (new_S - len(self._cnt)))

    def _refresh(self) -> None:
        """(Re)create the backend views after allocation, ``.to()`` or loading."""
        names = (*self._slot_shapes(1), *self._node_shapes(1), "meta", "hyper_pend", "rng_pool", "rng_idx", "init_log_ls", "init_log_sf", "init_log_sn", "theta_lo", "theta_hi")
        use_numpy = self.X.device.type == "cpu" and self.backend_name in ("auto", "numpy")
        if self.backend_name == "numpy" and self.X.device.type != "cpu":
            raise ValueError("backend='numpy' needs the buffers on the CPU")
        if use_numpy:
            self._a = {n: getattr(self, n).numpy() for n in names}
            self._be: NumpyBackend | TorchBackend = NumpyBackend(self._a)
            # tree arrays read as numpy views (cheap scalar access)
            self._t = self._a
        else:
            self._a = {n: getattr(self, n) for n in names}
            self._be = TorchBackend(self._a)
            self._t = self._a
        self._xp = self._be.xp
        # single-slot cache of the noise-free kernel matrix (see _hyper_step); not saved
        self._kf_cache = self._be.zeros(self.output_dim, self.n_bar, self.n_bar)
        self._kf = [-1, 0]  # [slot, n] of the cache (a plain list: no nn.Module __setattr__)
        self._kf_ok = [False] * self.output_dim  # per output: cache row valid for [slot, n]
        # predict-then-update cache (see _leaves_at_np); _version counts changes of the model
        # (a plain dict: nn.Module.__setattr__ costs ~10 us per attribute write)
        st = self.__dict__.get("_st")
        self.__dict__["_st"] = {"ver": (st["ver"] + 1) if st else 0, "pc": None, "touched": []}
        # buffers replaced by the last capacity growth, released a slice per update
        if "_release" not in self.__dict__:
            self.__dict__["_release"] = []
        self.__dict__["_mig"] = None
        if "meta" in self._buffers and int(self._a["meta"][5]):
            self._grow_alloc()  # mid-growth after loading, copying or moving: rebuild its buffers
        # Python-float copies of theta~_0 and of the box per output (the step rule runs on floats)
        th0 = torch.cat([self.init_log_ls, self.init_log_sf[:, None], self.init_log_sn[:, None]], 1)
        self._th0 = th0.double().cpu().tolist()
        self._th_lo = self.theta_lo.double().cpu().tolist()
        self._th_hi = self.theta_hi.double().cpu().tolist()

    def _apply(self, fn: Any, recurse: bool = True) -> LoGGP:  # type: ignore[override]
        old = self.X.dtype if "X" in self._buffers else None
        super()._apply(fn, recurse)
        if "X" in self._buffers:
            self._refresh()
            if hasattr(self, "_cnt"):
                self._rebuild_lists()  # the routing mirrors must hold the (possibly rounded) buffer values
            if old is not None and self.X.dtype.is_floating_point and torch.finfo(self.X.dtype).eps < torch.finfo(old).eps:
                # to a higher precision: caches and factors are recomputed in it, so the model (and
                # its checkpoints) are as consistent as one trained in that precision
                self._sync_derived(slice(None))
                if hasattr(self, "_cnt"):
                    with self._blas:
                        for s in range(len(self._cnt)):
                            self._refactor(s)
        return self

    def _sync_derived(self, s: int | slice) -> None:
        with np.errstate(over="ignore"):  # 1/l^2 may overflow to inf for l ~ 1e-160 (handled)
            self._sync_derived_impl(s)

    def _sync_derived_impl(self, s: int | slice) -> None:
        a, xp = self._a, self._xp
        self._st["ver"] += 1
        a["inv_ls"][s] = xp.exp(-a["log_ls"][s])
        a["sf2"][s] = xp.exp(2.0 * a["log_sf"][s])
        a["sn2"][s] = xp.exp(2.0 * a["log_sn"][s])
        a["nhil2"][s] = -0.5 * a["inv_ls"][s] * a["inv_ls"][s]

    def _init_slot(self, s: int, node: int) -> None:
        a = self._a
        a["count"][s] = 0
        a["log_ls"][s] = self._be.asarray(self.init_log_ls.cpu().numpy() if self._be.is_numpy else self.init_log_ls)
        a["log_sf"][s] = self._be.asarray(self.init_log_sf.cpu().numpy() if self._be.is_numpy else self.init_log_sf)
        a["log_sn"][s] = self._be.asarray(self.init_log_sn.cpu().numpy() if self._be.is_numpy else self.init_log_sn)
        a["rp_step"][s] = self.rprop_init_step
        a["rp_prev"][s] = 0.0
        a["slot_node"][s] = node
        a["node_slot"][node] = s
        a["child"][node] = -1
        self._sync_derived(s)
        if hasattr(self, "_cnt"):
            self._cnt[s] = 0
            self._ns[node] = s

    # ------------------------------------------------------------------------------------------
    # state dict
    # ------------------------------------------------------------------------------------------
    # its _load_from_state_dict validates the whole checkpoint itself (capacity-dependent shapes,
    # checksum, tree pointers): the generic pre-check of rehyb_torch.gp._state skips it
    _state_validated_by_module = True

    def _checksum_names(self) -> list[str]:
        return [k for k in self._buffers if k != "checksum"]

    @staticmethod
    def _crc(t: Tensor) -> int:
        arr = t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy()
        return zlib.crc32(arr) & 0x7FFFFFFF

    def _save_to_state_dict(self, destination: Any, prefix: str, keep_vars: bool) -> None:
        self.rng_state.copy_(self._gen.get_state())
        # CRC-32 of every buffer: a checkpoint with flipped bytes is rejected at load
        self.checksum.copy_(torch.tensor([self._crc(self._buffers[k]) for k in self._checksum_names()], dtype=torch.int64))
        super()._save_to_state_dict(destination, prefix, keep_vars)

    def _load_from_state_dict(self, state_dict: Any, prefix: str, local_metadata: Any, strict: bool, missing_keys: list[str], unexpected_keys: list[str], error_msgs: list[str]) -> None:
        """Transactional load: every buffer of the checkpoint is validated (names, dtypes, shapes,
        finiteness, checksum, counters, tree pointers consistent and acyclic, factors consistent
        with the targets) before anything is replaced; on any failure a ``ValueError`` is raised
        and the model is bit-identical to before."""
        new = self._validated_state(state_dict, prefix)
        with torch.no_grad():
            for k, t in new.items():
                self._buffers[k] = t
        self._gen.set_state(self.rng_state.cpu().clone())
        self._refresh()
        self._rebuild_lists()
        for k in state_dict:
            if k.startswith(prefix) and k[len(prefix) :] not in self._buffers and "." not in k[len(prefix) :]:
                unexpected_keys.append(k)

    def _validated_state(self, state_dict: Any, prefix: str) -> dict[str, Tensor]:
        """Checked copies (model dtype/device) of the buffers in ``state_dict``; raises ValueError."""
        d, p, nb = self.input_dim, self.output_dim, self.n_bar
        names = list(self._buffers)
        got: dict[str, Tensor] = {}
        for k in names:
            key = prefix + k
            if key not in state_dict:
                if k == "checksum":  # checkpoints written before checksums existed
                    continue
                if k == "hyper_pend":  # written before hyper_spread existed: nothing pending
                    got[k] = torch.zeros_like(self._buffers[k])
                    continue
                raise ValueError(f"state_dict is not a complete LoGGP checkpoint: missing {key!r}")
            v = state_dict[key]
            if not isinstance(v, Tensor):
                raise ValueError(f"state_dict[{key!r}] must be a tensor, got {type(v).__name__}")  # noqa: TRY004 - the project's bad-input contract is ValueError
            got[k] = v.detach()
        if "meta" in got and got["meta"].numel() in (4, 5):  # older checkpoints: no refused counter / growth / pending step
            got["meta"] = torch.cat([got["meta"].reshape(-1), got["meta"].new_zeros(10 - got["meta"].numel())])
        if "checksum" in got:
            ref = got["checksum"].reshape(-1).tolist()
            cks = [k for k in names if k != "checksum" and prefix + k in state_dict]
            if len(ref) != len(cks):
                raise ValueError(f"corrupted LoGGP checkpoint: checksum has {len(ref)} entries, expected {len(cks)}")
            raw = {k: state_dict[prefix + k] for k in cks}
            bad = [k for k, c in zip(cks, ref) if self._crc(raw[k]) != c]
            if bad:
                raise ValueError(f"corrupted LoGGP checkpoint: checksum mismatch in {bad[:5]}")
        X = got["X"]
        if X.ndim != 3 or tuple(X.shape[1:]) != (nb, d) or got["Y"].ndim != 3 or tuple(got["Y"].shape[2:]) != (p,):
            raise ValueError(
                f"state_dict is for n_bar={X.shape[1] if X.ndim == 3 else '?'}, input_dim={X.shape[2] if X.ndim == 3 else '?'}, "
                f"output_dim={got['Y'].shape[2] if got['Y'].ndim == 3 else '?'}; this model has n_bar={nb}, input_dim={d}, output_dim={p}"
            )
        S = int(X.shape[0])
        if S < 1:
            raise ValueError("corrupted LoGGP checkpoint: zero slot capacity")
        shapes = {**self._slot_shapes(S), **self._node_shapes(S)}
        fixed = {"meta": (10,), "hyper_pend": (3, d + 2), "rng_idx": (1,), "rng_pool": (_POOL,), "init_log_ls": (p, d), "init_log_sf": (p,), "init_log_sn": (p,), "theta_lo": (p, d + 2), "theta_hi": (p, d + 2), "checksum": (len(names) - 1,), "rng_state": tuple(self.rng_state.shape)}
        dev = self.X.device
        out: dict[str, Tensor] = {}
        for k, v in got.items():
            shp = shapes[k][0] if k in shapes else fixed[k]
            if tuple(v.shape) != tuple(shp):
                raise ValueError(f"corrupted LoGGP checkpoint: {prefix + k} has shape {tuple(v.shape)}, expected {tuple(shp)}")
            want = self._buffers[k].dtype
            if want.is_floating_point:
                if not v.dtype.is_floating_point:
                    raise ValueError(f"corrupted LoGGP checkpoint: {prefix + k} must be floating, got {v.dtype}")
                if not bool(torch.isfinite(v).all()):
                    raise ValueError(f"corrupted LoGGP checkpoint: {prefix + k} contains NaN or inf")
                out[k] = v.to(device=dev, dtype=want).clone()
            else:
                if v.dtype.is_floating_point or v.dtype.is_complex or v.dtype == torch.bool:
                    raise ValueError(f"corrupted LoGGP checkpoint: {prefix + k} must be an integer tensor, got {v.dtype}")
                out[k] = v.to(device=dev if k != "rng_state" else v.device, dtype=want).clone()
        try:
            torch.Generator().set_state(out["rng_state"].cpu())
        except Exception as e:
            raise ValueError(f"corrupted LoGGP checkpoint: invalid rng_state ({e})") from e
        # tolerances follow the precision the checkpoint was computed in
        self._check_tree(out, S, both64=got["X"].dtype == torch.float64 and self.X.dtype == torch.float64)
        return out

    def _check_tree(self, b: dict[str, Tensor], S: int, both64: bool = True) -> None:
        """Counters, pointers (acyclic, consistent), counts, caches and factors of a checkpoint."""
        nb, d = self.n_bar, self.input_dim
        meta = b["meta"].cpu().tolist()
        nn_, ns, N, disc, refu, g_target, g_next, pend_s, pend_i, pend_node = meta
        if pend_s != 0 and not (1 <= pend_s <= ns and 0 <= pend_i < self.output_dim and 0 <= pend_node < nn_):
            raise ValueError(f"corrupted LoGGP checkpoint: inconsistent pending hyperparameter step meta={meta}")
        if g_target != 0 and not (S < g_target and 0 <= g_next < g_target and (self.max_leaves is None or g_target <= self.max_leaves)):
            raise ValueError(f"corrupted LoGGP checkpoint: inconsistent growth state meta={meta} for capacity {S}")
        if not (1 <= nn_ <= 2 * S and nn_ % 2 == 1 and ns == (nn_ + 1) // 2 and ns <= S and N >= 0 and disc >= 0 and refu >= 0):
            raise ValueError(f"corrupted LoGGP checkpoint: inconsistent counters meta={meta} for capacity {S}")
        ri = int(b["rng_idx"][0])
        if not 0 <= ri <= _POOL:
            raise ValueError(f"corrupted LoGGP checkpoint: rng_idx={ri} outside [0, {_POOL}]")
        ch = b["child"][:nn_].cpu().tolist()
        par = b["parent"][:nn_].cpu().tolist()
        nslot = b["node_slot"][:nn_].cpu().tolist()
        slot_node = b["slot_node"][:ns].cpu().tolist()
        sdim = b["split_dim"][:nn_].cpu().tolist()
        ov = b["overlap"][:nn_].cpu().tolist()
        cnt = b["count"][:ns].cpu().tolist()
        seen = [False] * nn_
        stack = [0]
        leaves = []
        while stack:
            v = stack.pop()
            if seen[v]:
                raise ValueError(f"corrupted LoGGP checkpoint: tree pointers form a cycle or a shared child at node {v}")
            seen[v] = True
            lc, rc = ch[v]
            if lc < 0 and rc < 0:
                leaves.append(v)
                continue
            if not (0 < lc < nn_ and 0 < rc < nn_ and lc != rc):
                raise ValueError(f"corrupted LoGGP checkpoint: node {v} has invalid children {ch[v]}")
            if par[lc] != v or par[rc] != v:
                raise ValueError(f"corrupted LoGGP checkpoint: parent pointers of the children of node {v} are inconsistent")
            if not (0 <= sdim[v] < d) or not ov[v] >= 0.0 or nslot[v] != -1:
                raise ValueError(f"corrupted LoGGP checkpoint: inner node {v} has split_dim={sdim[v]}, overlap={ov[v]}, slot={nslot[v]}")
            stack.append(lc)
            stack.append(rc)
        if not all(seen):
            raise ValueError("corrupted LoGGP checkpoint: nodes unreachable from the root")
        if len(leaves) != ns:
            raise ValueError(f"corrupted LoGGP checkpoint: {len(leaves)} leaves but {ns} slots in use")
        used = set()
        for v in leaves:
            sl = nslot[v]
            if not (0 <= sl < ns) or sl in used or slot_node[sl] != v:
                raise ValueError(f"corrupted LoGGP checkpoint: leaf {v} has an invalid slot {sl}")
            used.add(sl)
        if any(not (0 <= c <= nb) for c in cnt) or sum(cnt) != N:
            raise ValueError(f"corrupted LoGGP checkpoint: leaf counts outside [0, n_bar] or not summing to N={N}")
        # derived caches must match the log-hyperparameters
        ls, sf, sn = b["log_ls"][:ns], b["log_sf"][:ns], b["log_sn"][:ns]
        tol = 1e-10 if both64 else 1e-5
        for name, ref in (("inv_ls", torch.exp(-ls)), ("sf2", torch.exp(2 * sf)), ("sn2", torch.exp(2 * sn)), ("nhil2", -0.5 * torch.exp(-2 * ls))):
            if not torch.allclose(b[name][:ns], ref, rtol=tol, atol=0.0):
                raise ValueError(f"corrupted LoGGP checkpoint: {name} does not match the log-hyperparameters")
        # factors: positive diagonal, L[0, 0]^2 = sigma_f^2 + sigma_n^2 and L z = y per leaf
        Lf, z, Y = b["L"][:ns], b["z"][:ns], b["Y"][:ns]
        n_t = b["count"][:ns].to(Lf.device)
        ar = torch.arange(nb, device=Lf.device)
        mask = (ar[None, :] < n_t[:, None]).to(Lf.dtype)  # [ns, nb]
        diag = torch.diagonal(Lf, dim1=-2, dim2=-1)  # [ns, p, nb]
        if bool(((diag <= 0) & (mask[:, None, :] > 0)).any()):
            raise ValueError("corrupted LoGGP checkpoint: a Cholesky factor has a non-positive diagonal")
        has = n_t > 0
        if bool(has.any()):
            l00 = Lf[has][:, :, 0, 0] ** 2
            if not torch.allclose(l00, (b["sf2"][:ns] + b["sn2"][:ns])[has], rtol=max(tol, 1e-8), atol=0.0):
                raise ValueError("corrupted LoGGP checkpoint: factors do not match the hyperparameters")
        Lm = torch.tril(Lf) * mask[:, None, :, None] * mask[:, None, None, :]
        zm = z * mask[:, None, :]
        lhs = (Lm @ zm.unsqueeze(-1)).squeeze(-1)  # [ns, p, nb]
        rhs = Y.transpose(1, 2) * mask[:, None, :]
        scale = Y.abs().amax() + 1.0
        if bool(((lhs - rhs).abs() > (1e-6 if tol < 1e-9 else 1e-2) * scale).any()):
            raise ValueError("corrupted LoGGP checkpoint: factors L and z do not reproduce the targets Y")

    # ------------------------------------------------------------------------------------------
    # copy / pickle: the numpy views, the generator and ctypes handles are rebuilt
    # ------------------------------------------------------------------------------------------
    _TRANSIENT = ("_a", "_be", "_t", "_xp", "_gen", "_kf_cache", "_kf", "_kf_ok", "_th0", "_th_lo", "_th_hi", "_st", "_mig", "_release", "_cl", "_cr", "_sd", "_sv", "_ov", "_ns", "_cnt", "_par", "_nl", "_blas")

    def __getstate__(self) -> dict[str, Any]:
        self.rng_state.copy_(self._gen.get_state())
        st = {k: v for k, v in self.__dict__.items() if k not in self._TRANSIENT}
        st["_blas_threads"] = self._blas.threads
        return st

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        threads = state.pop("_blas_threads", 1)
        super().__setstate__(state)
        self._blas = BlasThreadLimit(threads)
        self._gen = torch.Generator(device="cpu")
        self._gen.set_state(self.rng_state.cpu().clone())
        self._refresh()
        self._rebuild_lists()

    @staticmethod
    def _post_load(module: LoGGP, incompatible: Any) -> None:
        module._gen.set_state(module.rng_state.cpu().clone())
        module._refresh()
        module._rebuild_lists()

    # ------------------------------------------------------------------------------------------
    # random numbers (explicit torch.Generator, pooled)
    # ------------------------------------------------------------------------------------------
    def _uniform(self) -> float:
        a = self._a
        i = int(a["rng_idx"][0])
        if i >= _POOL:
            self.rng_pool.copy_(torch.rand(_POOL, generator=self._gen, dtype=torch.float64))
            i = 0
        a["rng_idx"][0] = i + 1
        return float(a["rng_pool"][i])

    def _uniforms(self, k: int) -> np.ndarray:
        """``k`` draws of :meth:`_uniform` at once (same values, same pool state afterwards)."""
        a = self._a
        out = np.empty(k)
        got = 0
        while got < k:
            i = int(a["rng_idx"][0])
            if i >= _POOL:
                self.rng_pool.copy_(torch.rand(_POOL, generator=self._gen, dtype=torch.float64))
                i = 0
            take = min(k - got, _POOL - i)
            pool = a["rng_pool"] if self._be.is_numpy else a["rng_pool"].cpu().numpy()
            out[got : got + take] = pool[i : i + take]
            a["rng_idx"][0] = i + take
            got += take
        return out

    # ------------------------------------------------------------------------------------------
    # counters
    # ------------------------------------------------------------------------------------------
    @property
    def num_samples(self) -> int:
        """Number of samples stored in the tree."""
        return int(self._a["meta"][2])

    @property
    def num_discarded(self) -> int:
        """Samples dropped: the new one when ``max_leaves`` was reached, or the oldest one of a
        full leaf whose inputs all equal the new input (that leaf keeps its ``n_bar`` most recent
        samples instead of splitting identical inputs)."""
        return int(self._a["meta"][3])

    @property
    def num_refused(self) -> int:
        """Samples refused because the split they triggered could not complete (model unchanged)."""
        return int(self._a["meta"][4])

    @property
    def num_leaves(self) -> int:
        return (int(self._a["meta"][0]) + 1) // 2

    def leaf_ids(self) -> list[int]:
        """Ids (node indices) of all leaves, ascending."""
        return [i for i, c in enumerate(self._cl) if c < 0]

    def leaf_depths(self) -> dict[int, int]:
        """Depth of every leaf (edges from the root), keyed by leaf id; ``max(...values())`` is the tree depth."""
        par = self.parent.tolist()
        out: dict[int, int] = {}
        for leaf in self.leaf_ids():
            d, n = 0, leaf
            while n > 0:
                n, d = par[n], d + 1
            out[leaf] = d
        return out

    # ------------------------------------------------------------------------------------------
    # input validation
    # ------------------------------------------------------------------------------------------
    def _to_array(self, v: Any, name: str) -> Any:
        if isinstance(v, Tensor):
            if v.is_complex() or v.dtype == torch.bool:
                raise ValueError(f"{name} must be a real floating tensor, got dtype {v.dtype}")
            v = v.detach()
            if self._be.is_numpy:
                return v.to(device="cpu", dtype=self.X.dtype).numpy()
            return v.to(device=self.X.device, dtype=self.X.dtype)
        try:
            arr = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name} must be numeric, got {type(v).__name__}") from e
        return self._be.asarray(arr)

    def _check_x(self, x: Any, name: str = "x") -> tuple[Any, bool]:
        xa = self._to_array(x, name)
        d = self.input_dim
        single = xa.ndim == 1
        if single:
            xa = xa.reshape(1, -1)
        if xa.ndim != 2 or xa.shape[1] != d:
            raise ValueError(f"{name} must have shape [{d}] or [M, {d}], got {tuple(xa.shape) if not single else (xa.shape[1],)}")
        if not self._be.all_finite(xa):
            raise ValueError(f"{name} contains NaN or inf")
        return xa, single

    def _check_xy(self, x: Any, y: Any) -> tuple[Any, Any]:
        xa, single = self._check_x(x, "x")
        ya = self._to_array(y, "y")
        B, p = xa.shape[0], self.output_dim
        if single:
            if ya.ndim == 0 and p == 1:
                ya = ya.reshape(1)
            if tuple(ya.shape) != (p,):
                raise ValueError(f"y must have shape [{p}] for a single x, got {tuple(ya.shape)}")
            ya = ya.reshape(1, p)
        else:
            if ya.ndim == 1 and p == 1 and ya.shape[0] == B:
                ya = ya.reshape(B, 1)
            if tuple(ya.shape) != (B, p):
                raise ValueError(f"y must have shape [B, {p}] = [{B}, {p}] to match x, got {tuple(ya.shape)}")
        if not self._be.all_finite(ya):
            raise ValueError("y contains NaN or inf")
        return xa, ya

    # ------------------------------------------------------------------------------------------
    # routing, eq. (6)
    # ------------------------------------------------------------------------------------------
    def _rebuild_lists(self) -> None:
        """Python-list mirrors of the tree arrays and leaf counts (fast scalar access for routing;
        the buffers stay the saved state and are written alongside at every change)."""
        nn_ = int(self.meta[0])
        ch = self.child[:nn_].cpu().tolist()
        self._cl = [c[0] for c in ch]
        self._cr = [c[1] for c in ch]
        self._sd = self.split_dim[:nn_].cpu().tolist()
        self._sv = self.split_val[:nn_].cpu().tolist()
        self._ov = self.overlap[:nn_].cpu().tolist()
        self._ns = self.node_slot[:nn_].cpu().tolist()
        self._cnt = self.count.cpu().tolist()
        self._par = self.parent[:nn_].cpu().tolist()
        if nn_:
            self._par[0] = -1
        # leaves per subtree (post-order from the root; node ids are not topologically ordered
        # after rotations)
        nl = [0] * nn_
        order, stack = [], [0] if nn_ else []
        while stack:
            nd = stack.pop()
            order.append(nd)
            if self._cl[nd] >= 0:
                stack.append(self._cl[nd])
                stack.append(self._cr[nd])
        for nd in reversed(order):
            nl[nd] = 1 if self._cl[nd] < 0 else nl[self._cl[nd]] + nl[self._cr[nd]]
        self._nl = nl

    def _prob_right(self, node: int, xj: float) -> float:
        """p_n(x) of eq. (6): continuous ramp clamp(0.5 + (x_j - s)/o, 0, 1) toward the right child."""
        s = self._sv[node]
        o = self._ov[node]
        if o > 0.0:
            v = 0.5 + (xj - s) / o
            return 0.0 if v <= 0.0 else (min(1.0, v))
        return 1.0 if xj > s else (0.0 if xj < s else 0.5)

    def _route_from(self, node: int, x: Any) -> int:
        """Step 1): descend by Bernoulli draws from p_n(x) until a leaf is reached."""
        cl, cr, sd, sv, ov = self._cl, self._cr, self._sd, self._sv, self._ov
        while True:
            left = cl[node]
            if left < 0:
                return node
            o = ov[node]
            xj = float(x[sd[node]])
            if o > 0.0:
                pr = 0.5 + (xj - sv[node]) / o
            else:
                s_ = sv[node]
                pr = 1.0 if xj > s_ else (0.0 if xj < s_ else 0.5)
            if pr >= 1.0:
                node = cr[node]
            elif pr <= 0.0:
                node = left
            else:
                node = cr[node] if self._uniform() < pr else left

    def _leaf_weights(self, x: Any, leaves: set[int] | None = None) -> list[tuple[int, float]]:
        """Leaves with positive weight w_m(x) = product of p_n along the path (eq. (9))."""
        cl, cr, sd = self._cl, self._cr, self._sd
        out: list[tuple[int, float]] = []
        stack = [(0, 1.0)]
        while stack:
            node, w = stack.pop()
            left = cl[node]
            if left < 0:
                if leaves is None or node in leaves:
                    out.append((node, w))
                continue
            pr = self._prob_right(node, float(x[sd[node]]))
            if pr < 1.0:
                stack.append((left, w * (1.0 - pr)))
            if pr > 0.0:
                stack.append((cr[node], w * pr))
        return out

    def _pred_weights(self, x: Any, leaves: set[int] | None = None) -> list[tuple[int, float]]:
        """Aggregation weights of a prediction at ``x``: all of :meth:`_leaf_weights`, or with
        ``max_active_leaves = K`` the K largest, each minus the (K+1)-th largest weight.

        Best-first descent: a node's path weight bounds every leaf below it, so the leaves come
        out in decreasing weight (ties by node id) and the search stops at the (K+1)-th.  The
        subtraction makes a leaf's weight reach 0 exactly where it drops out of the top K, so the
        aggregate stays continuous in x.  If the K+1 largest weights all tie (duplicate-input
        leaves), the K first keep their weights.
        """
        K = self.max_active_leaves
        if K is None:
            return self._leaf_weights(x, leaves)
        cl, cr, sd = self._cl, self._cr, self._sd
        heap: list[tuple[float, int]] = [(-1.0, 0)]
        out: list[tuple[int, float]] = []
        pop, push = heapq.heappop, heapq.heappush
        cap = 4 * K + 32
        while heap:
            if len(heap) > cap:
                # many leaves overlap x (e.g. duplicate inputs): finish with the vectorised
                # routing of this one query (ties broken by node id, as in the batched path)
                xq = np.asarray(x if self._be.is_numpy else x.cpu().numpy(), dtype=np.float64).reshape(1, -1)
                _, Nd, W = self._route_batch(xq, leaves)
                return list(zip(Nd.tolist(), W.tolist()))
            nw, node = pop(heap)
            left = cl[node]
            if left < 0:
                if leaves is None or node in leaves:
                    out.append((node, -nw))
                    if len(out) > K:
                        break
                continue
            pr = self._prob_right(node, float(x[sd[node]]))
            if pr < 1.0:
                push(heap, (nw * (1.0 - pr), left))
            if pr > 0.0:
                push(heap, (nw * pr, cr[node]))
        if len(out) <= K:
            return out
        t = out[K][1]
        top = [(leaf, w - t) for leaf, w in out[:K] if w > t]
        return top if top else out[:K]

    def active_leaves(self, x: Any) -> list[int]:
        """Set A_x = {l : omega_l(x) > 0} (paper 3 Sec. III-C, Algorithm 1 line 6), sorted ids.

        Args:
            x: ``[d]`` query point.
        """
        xa, single = self._check_x(x, "x")
        if not single and xa.shape[0] != 1:
            raise ValueError(f"x must have shape [{self.input_dim}], got {tuple(xa.shape)}")
        return sorted(leaf for leaf, _ in self._leaf_weights(xa[0]))

    def leaf_weights(self, x: Any) -> dict[int, float]:
        """``{leaf_id: omega_l(x)}`` for the leaves with positive weight at ``x`` ``[d]``."""
        xa, single = self._check_x(x, "x")
        if not single and xa.shape[0] != 1:
            raise ValueError(f"x must have shape [{self.input_dim}], got {tuple(xa.shape)}")
        return dict(self._leaf_weights(xa[0]))

    # ------------------------------------------------------------------------------------------
    # kernel (eq. (2)) and leaf math
    # ------------------------------------------------------------------------------------------
    def _kvec(self, s: int, n: int, x: Any) -> Any:
        """k(X_s, x) for all outputs: ``[p, n]``."""
        a, xp = self._a, self._xp
        diff = a["X"][s, :n] - x  # [n, d]
        diff *= diff
        r = a["nhil2"][s] @ diff.T  # [p, n] = -1/2 sum_j (x_j - x'_j)^2 / l_j^2 (one GEMM)
        if xp.isnan(r).any():  # overflow (inf * 0): exact elementwise form, no NaN possible
            r = self._sqdist_safe(a["X"][s, :n], x[None, :], a["inv_ls"][s])[:, :, 0]
        r = xp.exp(r)
        r *= a["sf2"][s][:, None]
        return r

    def _kmat(self, Xs: Any, inv_ls: Any, sf2: float, centred: bool = False) -> Any:
        """Noise-free kernel matrix ``[n, n]`` of eq. (2) for one output.

        In-place numpy fast path of :func:`rehyb_torch.gp.kernels.se_ard_kernel` (as are
        :meth:`_kvec` and :meth:`_leaf_batch`); ``tests/gp/test_gp_kernel_floor.py`` checks that
        they agree.

        ``exp(u_a.u_b - |u_a|^2/2 - |u_b|^2/2)`` with ``u = (x - mean) / l`` (one GEMM, in-place
        elementwise ops, the exponent clamped at 0).
        """
        xp = self._xp
        U = (Xs if centred else Xs - Xs.mean(0)) * inv_ls
        hsq = 0.5 * (U * U).sum(1)
        G = U @ U.T
        G -= hsq[:, None]
        G -= hsq[None, :]
        G = self._be.clamp_max_(G, 0.0)
        if xp.isnan(G).any():  # overflow of the expanded square: exact elementwise form
            G = self._sqdist_safe(Xs, Xs, inv_ls[None, :])[0]
        G = xp.exp(G, out=G)
        G *= sf2
        return G

    def _sqdist_safe(self, A: Any, B: Any, inv_ls: Any) -> Any:
        """``-1/2 sum_j ((a_j - b_j) / l_j)^2`` as ``[p, n_a, n_b]`` by explicit differences.

        Slow path for inputs whose expanded squares overflow (values ~1e200 apart, length scales
        ~1e-160): every term is a square of a finite difference (at worst +inf), so the result is
        in [-inf, 0] and ``exp`` gives a kernel value in [0, 1] -- never NaN.
        """
        with np.errstate(over="ignore", invalid="ignore"):
            D = A[:, None, :] - B[None, :, :]  # [n_a, n_b, d] (inf only for |a - b| > 1.8e308)
            D = D[None] * inv_ls[:, None, None, :]  # [p, n_a, n_b, d]
            D = D * D
            r = -0.5 * D.sum(-1)
        if self._be.is_numpy:
            r = np.where(np.isnan(r), -np.inf, r)
        else:
            r = torch.nan_to_num(r, nan=-math.inf)
        return r

    def _leaf_batch(self, s: int, n: int, Xq: Any) -> tuple[Any, Any]:
        """Mean and latent variance ``[p, m]`` of leaf slot ``s`` (n > 0) at ``Xq`` ``[m, d]``.

        All outputs at once: ``r[i] = -1/2 sum_j (q_j - x_j)^2 / l_ij^2`` by expanding the square
        around the leaf's data mean (three GEMMs), then one ``dtrsm`` per output.
        """
        a, be, xp = self._a, self._be, self._xp
        Xs = a["X"][s, :n]
        c = Xs.mean(0)
        Q = Xq - c
        Xc = Xs - c
        w = a["nhil2"][s]  # [p, d], = -1/(2 l^2)
        r = (Q[None, :, :] * w[:, None, :]) @ Xc.T  # [p, m, n]
        r *= -2.0
        r += ((Q * Q) @ w.T).T[:, :, None]
        r += ((Xc * Xc) @ w.T).T[:, None, :]
        r = be.clamp_max_(r, 0.0)
        if xp.isnan(r).any():
            r = self._sqdist_safe(Xq, Xs, a["inv_ls"][s])
        r = xp.exp(r, out=r) if be.is_numpy else xp.exp(r)
        r *= a["sf2"][s][:, None, None]
        V = r
        for i in range(self.output_dim):
            be.solve_rows_(s, i, n, V[i])
        mu = (V * a["z"][s, :, None, :n]).sum(-1)
        vv = a["sf2"][s][:, None] - (V * V).sum(-1)
        return mu, vv

    def _refactor(self, s: int) -> bool:
        """Cholesky of slot ``s`` from scratch for every output (O(n^3)); False if not PD
        (then nothing was written)."""
        a, be = self._a, self._be
        self._st["ver"] += 1
        if self._kf[0] == s:
            self._kf[0] = -1
        n = self._cnt[s]
        if n == 0:
            return True
        f = self._factor_rows(s, a["X"][s, :n], a["Y"][s, :n])
        if f is None:
            return False
        for i, (Lc, zi) in enumerate(f):
            be.commit_factor(s, i, n, Lc)
            a["z"][s, i, :n] = zi
        return True

    def _add_to_slot(self, s: int, x: Any, y: Any) -> None:
        """Step 5): rank-one extension of the leaf's Cholesky factors and of z = L^{-1} y.

        With ``v = L^{-1} k(X, x)`` and ``c = k(x, x) + sigma_n^2`` the new row of ``L`` is
        ``[v^T, sqrt(c - v^T v)]`` and the new entry of ``z`` is ``(y - v^T z) / sqrt(c - v^T v)``:
        O(n^2) per output, no refactorisation.  All outputs are handled in one vectorised pass.
        """
        a, be, xp = self._a, self._be, self._xp
        n = self._cnt[s]
        L, z = a["L"], a["z"]
        c = a["sf2"][s] + a["sn2"][s]  # [p]
        if n == 0:
            dd = xp.sqrt(c)
            L[s, :, 0, :] = 0.0
            L[s, :, 0, 0] = dd
            z[s, :, 0] = y / dd
        else:
            pc = self._st["pc"]
            if pc is not None and pc[1] == self._st["ver"] and s in pc[2] and np.array_equal(pc[0], x):
                # the prediction just made at this x already solved v = L^{-1} k for this leaf
                j = pc[2][s]
                k, V = pc[3][j, :, :n], pc[4][j, :, :n]
            else:
                k, V = self._kvec(s, n, x), None  # [p, n]
            kf = self._kf
            if kf[0] == s and kf[1] == n:
                kc = self._kf_cache
                kc[:, n, :n] = k
                kc[:, :n, n] = k
                kc[:, n, n] = a["sf2"][s]
                kf[1] = n + 1
            if V is None:
                V = be.solve_all(s, n, k)  # [p, n] (in place on k)
            d2 = c - (V * V).sum(1)
            dd = xp.sqrt(be.maximum(d2, 1e-12 * c))
            L[s, :, n, :n] = V
            L[s, :, n, n] = dd
            L[s, :, n, n + 1 :] = 0.0  # keep the strict upper triangle zero (stale slot data)
            z[s, :, n] = (y - (V * z[s, :, :n]).sum(1)) / dd
        a["X"][s, n] = x
        a["Y"][s, n] = y
        a["count"][s] = n + 1
        self._cnt[s] = n + 1
        self._st["ver"] += 1

    # ------------------------------------------------------------------------------------------
    # splitting, steps 3)-4)
    # ------------------------------------------------------------------------------------------
    def _new_slot(self) -> int:
        a = self._a
        S = int(a["meta"][1])
        if S >= self.capacity:  # only if the incremental growth could not keep up
            if int(a["meta"][5]):
                self._grow_finish()
            else:
                new_S = self.capacity + max(16, self.capacity // 4)
                if self.max_leaves is not None:
                    new_S = min(new_S, self.max_leaves)
                self._grow(new_S)
            a = self._a
        a["meta"][1] = S + 1
        if not int(a["meta"][5]) and self.capacity - (S + 1) < self._grow_reserve() and (self.max_leaves is None or self.capacity < self.max_leaves):
            self._grow_begin()
        return S

    # ------------------------------------------------------------------------------------------
    # incremental capacity growth (bounded work per update)
    # ------------------------------------------------------------------------------------------
    def _grow_reserve(self) -> int:
        """Free slots left when a growth starts: one eighth of the capacity (at least 2)."""
        return max(2, self.capacity // 8)

    def _slot_bytes(self) -> int:
        item = self.X.element_size()
        return sum(math.prod(shape[1:]) * (item if dt is None else 8) for shape, dt in self._slot_shapes(1).values())

    def _grow_rate(self) -> int:
        """Slots copied (or initialised) per update during a growth: ~256 KiB of buffers, and
        enough to finish while the reserve lasts (a split needs ~N_bar/2 samples; factor 2 margin)."""
        target = int(self._a["meta"][5])
        need = math.ceil(target / (self._grow_reserve() * max(1, self.n_bar // 4)))
        return max(1, (1 << 18) // max(1, self._slot_bytes()), need)

    def _grow_begin(self) -> None:
        """Start growing the capacity by 25% (at least 16 slots): the new buffers are filled
        slot by slot over the following updates (:meth:`_grow_step`) while the old ones stay
        the model's state; the switch copies only the small node arrays."""
        new_S = self.capacity + max(16, self.capacity // 4)
        if self.max_leaves is not None:
            new_S = min(new_S, self.max_leaves)
        if new_S <= self.capacity:
            return
        self._a["meta"][5] = new_S
        self._a["meta"][6] = 0
        self._grow_alloc()

    def _grow_alloc(self) -> None:
        """(Re)create the shadow buffers of a growth in progress and bring them to its progress
        ``meta[6]`` (used after loading, copying or moving a model mid-growth)."""
        new_S = int(self._a["meta"][5])
        bufs = {}
        for name, (shape, _dt) in self._slot_shapes(new_S).items():
            old = self._buffers[name]
            bufs[name] = torch.empty(shape, dtype=old.dtype, device=old.device)
        views = {k: (v.numpy() if self._be.is_numpy else v) for k, v in bufs.items()}
        self.__dict__["_mig"] = {"bufs": bufs, "views": views}
        self._grow_units(0, int(self._a["meta"][6]))

    def _grow_units(self, lo: int, hi: int) -> None:
        """Growth units ``[lo, hi)``: unit ``u < S`` copies slot ``u`` into the new buffers,
        ``u >= S`` initialises the new slot ``u``."""
        S = self.capacity
        new, a = self._mig["views"], self._a
        c_hi = min(hi, S)
        if c_hi > lo:
            for name in new:
                new[name][lo:c_hi] = a[name][lo:c_hi]
        f_lo = max(lo, S)
        if hi > f_lo:
            for name in new:
                new[name][f_lo:hi] = -1 if name == "slot_node" else 0

    def _grow_step(self, touched: Iterable[int], progress: bool = True) -> None:
        """Keep the copied slots of a growth in progress up to date (``touched``: slots changed
        since the last call) and, with ``progress``, copy the next :meth:`_grow_rate` slots;
        switch to the new buffers when all are done.  Also releases the memory of the buffers
        replaced by the last growth, a slice per update."""
        a = self._a
        target = int(a["meta"][5])
        if target:
            nxt = int(a["meta"][6])
            lim = min(nxt, self.capacity)
            for s in set(touched):
                if s < lim:
                    self._grow_units(s, s + 1)
            if progress:
                hi = min(nxt + self._grow_rate(), target)
                self._grow_units(nxt, hi)
                a["meta"][6] = hi
                if hi >= target:
                    self._grow_switch()
        if progress and self._release:
            self._release_step()

    def _grow_finish(self) -> None:
        """Complete a growth in progress at once (also before ``import_leaf``)."""
        a = self._a
        target, nxt = int(a["meta"][5]), int(a["meta"][6])
        if not target:
            return
        self._grow_units(nxt, target)
        self._grow_switch()

    def _grow_switch(self) -> None:
        old_S = self.capacity
        new_S = int(self._a["meta"][5])
        bufs = self._mig["bufs"]
        for name, (shape, _dt) in self._node_shapes(new_S).items():
            old = self._buffers[name]
            t = torch.full(shape, -1 if name in ("child", "parent", "node_slot") else 0, dtype=old.dtype, device=old.device)
            t[: old.shape[0]].copy_(old)
            bufs[name] = t
        released = []
        for name, t in bufs.items():
            old = self._buffers[name]
            span = _page_span(old)
            if span is not None:  # large CPU buffer: released a slice per update
                released.append([old, span[0], span[1]])
            self._buffers[name] = t
        self._a["meta"][5] = 0
        self._a["meta"][6] = 0
        self.__dict__["_mig"] = None
        kf = (self._kf_cache, list(self._kf), list(self._kf_ok))
        self._refresh()
        self._kf_cache, self._kf[:], self._kf_ok[:] = kf[0], kf[1], kf[2]  # the K_f cache stays valid
        self._cnt.extend([0] * (new_S - old_S))
        self._release.extend(released)

    def _release_step(self) -> None:
        """Give the pages of a replaced buffer back to the OS a slice (1 MiB) at a time, so that
        freeing hundreds of MiB at once (~10 ms) never falls into one update."""
        ent = self._release[0]
        _t, lo, hi = ent
        if lo >= hi:
            self._release.pop(0)  # the rest (first and last page) is freed with the tensor
            return
        b = min(lo + (1 << 20), hi)
        _madvise_dontneed(lo, b)
        ent[1] = b

    def _factor_rows(self, s: int, Xs: Any, Ys: Any, Kb: Any = None) -> list[tuple[Any, Any]] | None:
        """Cholesky factors and ``z = L^{-1} y`` per output of data ``Xs [m, d]``, ``Ys [m, p]``
        under the hyperparameters of slot ``s`` -- computed into temporaries, nothing is written
        (commit with ``backend.commit_factor``).  The kernel matrices of all outputs are built
        in one batched pass (:meth:`_kmat_batch`).  None if a kernel matrix is not positive
        definite or a result is not finite."""
        a, be = self._a, self._be
        m, p = Xs.shape[0], self.output_dim
        if m == 0:
            return [(None, None)] * p
        if Kb is None:  # else: the noise-free kernel matrices [p, m, m] are given (a scratch copy)
            Kb = self._kmat_batch(Xs - Xs.mean(0), a["inv_ls"][s], a["sf2"][s])
        out = []
        for i in range(p):
            K = Kb[i]
            be.add_diag_(K, float(a["sn2"][s, i]))
            f = be.trial_factor(K, Ys[:, i])
            if f is None:
                return None
            out.append(f)
        return out

    def _kmat_batch(self, Xc: Any, inv_ls: Any, sf2: Any) -> Any:
        """Noise-free kernel matrices ``[p, m, m]`` of eq. (2) for all outputs at once
        (``Xc [m, d]`` centred inputs, ``inv_ls [p, d]``, ``sf2 [p]``); same formula as
        :meth:`_kmat`, one batched GEMM."""
        xp = self._xp
        U = Xc[None, :, :] * inv_ls[:, None, :]  # [p, m, d]
        hsq = 0.5 * (U * U).sum(-1)  # [p, m]
        G = U @ U.swapaxes(-1, -2)
        G -= hsq[:, :, None]
        G -= hsq[:, None, :]
        G = self._be.clamp_max_(G, 0.0)
        if xp.isnan(G).any():  # overflow of the expanded square: exact elementwise form
            G = self._sqdist_safe(Xc, Xc, inv_ls)
        G = xp.exp(G, out=G) if self._be.is_numpy else xp.exp(G)
        G *= sf2[:, None, None]
        return G

    def _rng_snapshot(self, k: int = _POOL + 1) -> tuple[int, Any, Tensor | None]:
        """State needed to undo ``k`` draws: the pool index, plus the pool and the generator
        state only if the draws will refill the pool."""
        i = int(self._a["rng_idx"][0])
        if i + k <= _POOL:
            return i, None, None
        return i, self._be.copy(self._a["rng_pool"]), self._gen.get_state()

    def _rng_restore(self, snap: tuple[int, Any, Tensor | None]) -> None:
        self._a["rng_idx"][0] = snap[0]
        if snap[2] is not None:
            self._a["rng_pool"][:] = snap[1]
            self._gen.set_state(snap[2])

    def _split(self, leaf: int) -> bool:
        """Split a full leaf along the dimension of largest spread at the data mean (step 3)).

        Atomic: the cut, the Bernoulli redistribution (eq. (6)) and both children's factors are
        computed into temporaries first; only when everything succeeded is the tree changed.
        Returns False (tree, counters and random stream exactly as before) when the cap
        ``max_leaves`` is reached; raises :class:`_SplitFailed` (tree unchanged) when a child's
        kernel matrix cannot be factorised.
        """
        a, be = self._a, self._be
        if self.max_leaves is not None and self.num_leaves >= self.max_leaves:
            return False
        s = self._ns[leaf]
        n = self._cnt[s]
        Xs = be.copy(a["X"][s, :n])
        Ys = be.copy(a["Y"][s, :n])
        with np.errstate(over="ignore", invalid="ignore"):
            ext = be.colmax(Xs) - be.colmin(Xs)
            inv_l = a["inv_ls"][s].mean(0)
            if self.split_metric == "lengthscale":
                # spread in units of the leaf's (output-averaged) length scales
                j = int((ext * inv_l).argmax())
            else:
                j = int(ext.argmax())
        e = float(ext[j])
        col = Xs[:, j]
        lo_j, hi_j = float(col.min()), float(col.max())
        if not math.isfinite(e):  # extent overflows (values ~1e308 apart): cut at the midpoint
            sv = 0.5 * lo_j + 0.5 * hi_j
            e = float(np.finfo(np.float64).max)
        elif e == 0.0:
            sv = lo_j
        else:
            # mean of the column without overflow (scaled by the extent)
            sv = min(max(lo_j + e * float(((col - lo_j) / e).mean()), lo_j), hi_j)
        # overlap width; a zero extent (duplicate inputs) gets overlap_ratio * l_j, so eq. (6)
        # stays a continuous ramp (p = 1/2 exactly at the common value: a fair random halving)
        o = self.overlap_ratio * e
        if o == 0.0 and self.overlap_ratio > 0.0:
            o = self.overlap_ratio / float(inv_l[j])
        if not math.isfinite(o):
            o = float(np.finfo(np.float64).max)
        # eq. (6), vectorised: a uniform is drawn only inside the ramp, in sample order
        cv = np.asarray(col if be.is_numpy else col.cpu().numpy(), dtype=np.float64)
        if o > 0.0:
            with np.errstate(over="ignore", invalid="ignore"):
                pr = 0.5 + (cv - sv) / o
            right = pr >= 1.0
            inside = (pr > 0.0) & ~right
        else:
            right = cv > sv
            inside = cv == sv
            pr = np.full(n, 0.5)
        k = int(inside.sum())
        snap = self._rng_snapshot(k)
        if k:
            right[inside] = self._uniforms(k) < pr[inside]
        li, ri = np.flatnonzero(~right).tolist(), np.flatnonzero(right).tolist()
        parts = []
        # the parent's noise-free K_f, if cached (RPROP: the leaf being split is usually the one
        # just stepped), gives the children's kernel matrices as sub-blocks (same hyperparameters)
        kf = self._kf
        cached = kf[0] == s and kf[1] == n and all(self._kf_ok)
        for idx in (li, ri):
            ii = np.asarray(idx, dtype=np.int64) if be.is_numpy else torch.as_tensor(idx, dtype=torch.int64, device=Xs.device)
            Xc, Yc = Xs[ii], Ys[ii]
            Kb = None
            if cached and len(idx):
                Kb = self._kf_cache[:, ii][:, :, ii]
            f = self._factor_rows(s, Xc, Yc, Kb)  # both children inherit the parent's hyperparameters
            if f is None:
                self._rng_restore(snap)
                raise _SplitFailed("the kernel matrix of a child leaf is not positive definite")
            parts.append((Xc, Yc, f))
        # ---- commit (nothing below can fail) --------------------------------------------------
        self._st["ver"] += 1
        s2 = self._new_slot()
        a, be = self._a, self._be
        self._st["touched"] += [s, s2]
        nn_ = int(a["meta"][0])
        lnode, rnode = nn_, nn_ + 1
        a["meta"][0] = nn_ + 2
        a["split_dim"][leaf] = j
        a["split_val"][leaf] = sv
        a["overlap"][leaf] = o
        self._sd[leaf], self._sv[leaf], self._ov[leaf] = j, sv, o
        a["child"][leaf, 0] = lnode
        a["child"][leaf, 1] = rnode
        a["node_slot"][leaf] = -1
        a["parent"][lnode] = leaf
        a["parent"][rnode] = leaf
        a["child"][lnode] = -1
        a["child"][rnode] = -1
        self._cl[leaf], self._cr[leaf], self._ns[leaf] = lnode, rnode, -1
        for lst, v in ((self._cl, -1), (self._cr, -1), (self._sd, 0), (self._sv, 0.0), (self._ov, 0.0), (self._ns, -1), (self._nl, 1), (self._par, leaf)):
            lst.extend((v, v))
        # hyperparameters and RPROP state inherited from the parent
        for name in ("log_ls", "log_sf", "log_sn", "rp_step", "rp_prev", "inv_ls", "sf2", "sn2", "nhil2"):
            a[name][s2] = a[name][s]
        if self._kf[0] in (s, s2):
            self._kf[0] = -1
        for slot, node, (Xc, Yc, f) in ((s, lnode, parts[0]), (s2, rnode, parts[1])):
            m = Xc.shape[0]
            if m:
                a["X"][slot, :m] = Xc
                a["Y"][slot, :m] = Yc
                for i, (Lc, zi) in enumerate(f):
                    be.commit_factor(slot, i, m, Lc)
                    a["z"][slot, i, :m] = zi
            a["count"][slot] = m
            self._cnt[slot] = m
            a["slot_node"][slot] = node
            a["node_slot"][node] = slot
            self._ns[node] = slot
        # leaf counts on the path, then rebalance (monotone inputs would otherwise grow a chain)
        nd = leaf
        while nd >= 0:
            self._nl[nd] += 1
            nd = self._par[nd]
        if self.balance:
            self._rebalance(leaf)
        return True

    # ------------------------------------------------------------------------------------------
    # balancing by weight-preserving rotations (monotone inputs such as time)
    # ------------------------------------------------------------------------------------------
    def _ramps_disjoint(self, lo_node: int, hi_node: int) -> bool:
        """True if the ramp of eq. (6) at ``lo_node`` lies entirely below the one at ``hi_node``
        (same split dimension): then ``p_lo = 1`` wherever ``p_hi > 0``."""
        return self._sd[lo_node] == self._sd[hi_node] and self._sv[hi_node] - 0.5 * self._ov[hi_node] >= self._sv[lo_node] + 0.5 * self._ov[lo_node]

    def _set_node(self, nd: int, j: int, sv: float, o: float, left: int, right: int) -> None:
        a = self._a
        a["split_dim"][nd], a["split_val"][nd], a["overlap"][nd] = j, sv, o
        a["child"][nd, 0], a["child"][nd, 1] = left, right
        a["parent"][left] = nd
        a["parent"][right] = nd
        self._sd[nd], self._sv[nd], self._ov[nd], self._cl[nd], self._cr[nd] = j, sv, o, left, right
        self._par[left] = nd
        self._par[right] = nd
        self._nl[nd] = self._nl[left] + self._nl[right]

    def _rotate_left(self, A: int) -> None:
        """``A(X, R(B, C)) -> A(R(X, B), C)``: A takes R's cut, R takes A's (node ids of the
        leaves and of A are kept).  Every leaf weight of eq. (9) is unchanged when the two ramps
        are disjoint (checked by the caller)."""
        R = self._cr[A]
        X, B, C = self._cl[A], self._cl[R], self._cr[R]
        jA, sA, oA = self._sd[A], self._sv[A], self._ov[A]
        jR, sR, oR = self._sd[R], self._sv[R], self._ov[R]
        self._set_node(R, jA, sA, oA, X, B)
        self._set_node(A, jR, sR, oR, R, C)

    def _rotate_right(self, A: int) -> None:
        """``A(Lc(Y, B), Z) -> A(Y, Lc(B, Z))`` (mirror of :meth:`_rotate_left`)."""
        Lc = self._cl[A]
        Y, B, Z = self._cl[Lc], self._cr[Lc], self._cr[A]
        jA, sA, oA = self._sd[A], self._sv[A], self._ov[A]
        jL, sL, oL = self._sd[Lc], self._sv[Lc], self._ov[Lc]
        self._set_node(Lc, jA, sA, oA, B, Z)
        self._set_node(A, jL, sL, oL, Y, Lc)

    def _rebalance(self, node: int) -> None:
        """Walk from ``node`` to the root; where one side holds more than twice the leaves of the
        other (+1) and a single rotation is weight-preserving (same split dimension, disjoint
        ramps, the outer grandchild at least as large as the inner one), rotate.  On a monotone
        input the splits all happen at the end of a chain; this keeps the depth logarithmic."""
        cl, cr, nl = self._cl, self._cr, self._nl
        nd = node
        while nd >= 0:
            for _ in range(4):
                L, R = cl[nd], cr[nd]
                if L < 0:
                    break
                if nl[R] > 2 * nl[L] + 1 and cl[R] >= 0 and nl[cr[R]] >= nl[cl[R]] and self._ramps_disjoint(nd, R):
                    self._rotate_left(nd)
                elif nl[L] > 2 * nl[R] + 1 and cl[L] >= 0 and nl[cl[L]] >= nl[cr[L]] and self._ramps_disjoint(L, nd):
                    self._rotate_right(nd)
                else:
                    break
            nd = self._par[nd]

    # ------------------------------------------------------------------------------------------
    # online hyperparameters, eqs. (7)-(8)
    # ------------------------------------------------------------------------------------------
    def _lml_grad(self, s: int, i: int, Kf: Any = None, Xc: Any = None) -> Any:
        """Gradient of eq. (3) w.r.t. theta~ = [log l, log sigma_f, log sigma_n] via eq. (7).

        With ``W = alpha alpha^T - K~^{-1}`` and ``A = W o K_f``:
        ``d/d log l_j = sum_a rowsum(A)_a u_aj^2 - u_j^T A u_j`` (``u = x / l``),
        ``d/d log sigma_f = sum(A)``, ``d/d log sigma_n = sigma_n^2 tr(W)``.
        ``Kf`` (noise-free kernel matrix ``[n, n]`` at the current hyperparameters) is computed
        if not given.  Returns ``grad [d + 2]``.
        """
        a, be = self._a, self._be
        n = self._cnt[s]
        Xs = a["X"][s, :n]
        inv_ls = a["inv_ls"][s, i]
        sf2, sn2 = float(a["sf2"][s, i]), float(a["sn2"][s, i])
        Kinv = be.chol_inverse_slot(s, i, n)
        alpha = be.solve_t(s, i, n, a["z"][s, i, :n])
        if Xc is None:
            Xc = Xs - Xs.mean(0)
        U = Xc * inv_ls
        if Kf is None:
            Kf = self._kmat(Xc, inv_ls, sf2, centred=True)
        tr_w = float(alpha @ alpha) - float(Kinv.diagonal().sum())  # tr(W)
        A = alpha[:, None] * alpha[None, :]
        A -= Kinv  # W = alpha alpha^T - K~^{-1}
        A *= Kf  # A = W o K_f (in place)
        rs = A.sum(1)
        g = be.zeros(self.input_dim + 2)
        g[: self.input_dim] = rs @ (U * U) - (U * (A @ U)).sum(0)
        g[self.input_dim] = rs.sum()
        g[self.input_dim + 1] = sn2 * tr_w
        return g

    def _hyper_step(self, s: int, outputs: list[int] | None = None) -> bool:
        """One RPROP (iRprop-) or steepest-ascent step of the leaf's LML per output, eq. (8).

        Every stepped output (all, or ``outputs``) is handled on its own: gradient (7) (plus the
        prior's, see ``hyper_prior_std``), the step rule and box, then the leaf is refactorised
        with the new values.  An output whose gradient is not finite, whose new kernel matrix is
        not positive definite or -- with ``hyper_accept="improve"`` -- whose step does not raise
        the leaf's log posterior keeps its old hyperparameters and factor (and halves its RPROP
        steps).  A step that changes no hyperparameter (sign changes of every component, or the
        box) refactorises nothing.  Returns True if a step was accepted for all of them.
        """
        n = self._cnt[s]
        if n < 2:
            return False
        self._st["ver"] += 1
        a = self._a
        Xs = a["X"][s, :n]
        Xc = Xs - Xs.mean(0)
        kf, kok = self._kf, self._kf_ok
        hit = kf[0] == s and kf[1] == n
        if not hit:
            kf[0], kf[1] = s, n
            for i in range(self.output_dim):
                kok[i] = False
        ok = True
        for i in range(self.output_dim) if outputs is None else outputs:
            Kf = self._kf_cache[i, :n, :n] if (hit and kok[i]) else None
            ok = self._hyper_step_one(s, i, n, Xc, Kf) and ok
        return ok

    def _log_posterior(self, i: int, n: int, theta: list[float], z: Any, half_logdet: float) -> float:
        """Objective of the step for output ``i``: LML (3) ``-z^T z / 2 - sum log L_aa - n/2 log 2 pi``
        plus, with ``hyper_prior_std = tau``, ``-|theta~ - theta~_0|^2 / (2 tau^2)``."""
        v = -0.5 * float((z * z).sum()) - half_logdet - 0.5 * n * math.log(2.0 * math.pi)
        tau = self.hyper_prior_std
        if tau is not None:
            v -= 0.5 * sum((t - t0) ** 2 for t, t0 in zip(theta, self._th0[i])) / tau**2
        return v

    def _hyper_step_one(self, s: int, i: int, n: int, Xc: Any, Kf: Any) -> bool:
        """The step of :meth:`_hyper_step` for output ``i`` of slot ``s`` (``n`` samples, centred
        inputs ``Xc [n, d]``, cached noise-free kernel matrix ``Kf [n, n]`` or None).

        The step rule runs on the ``d + 2`` log-hyperparameters as Python floats (no small-array
        overhead); the O(n^3) work is one ``potri`` (in eq. (7)), one kernel matrix and one
        ``potrf``.
        """
        r = self._hyper_propose(s, i, Kf, Xc)
        if isinstance(r, bool):
            return r
        return self._hyper_apply(s, i, n, Xc, *r)

    def _hyper_propose(self, s: int, i: int, Kf: Any, Xc: Any) -> bool | tuple[list[float], list[float], list[float] | None, list[float] | None]:
        """Gradient (7) (+ prior) and the step rule of eq. (8) for output ``i`` of slot ``s``.

        Returns a bool if the step is already complete (False: gradient not finite, steps
        halved; True: nothing moves), else ``(theta, new, step, g_eff)`` (the last two None for
        steepest ascent) for :meth:`_hyper_apply`.
        """
        a = self._a
        d = self.input_dim
        smin, smax = self.rprop_step_bounds
        G = self._lml_grad(s, i, Kf, Xc).tolist()
        th = [*a["log_ls"][s, i].tolist(), float(a["log_sf"][s, i]), float(a["log_sn"][s, i])]
        tau = self.hyper_prior_std
        if tau is not None:  # MAP: Gaussian prior around the initial values
            it2 = 1.0 / tau**2
            G = [g - (t - t0) * it2 for g, t, t0 in zip(G, th, self._th0[i])]
        rprop = self.hyper_update == "rprop"
        if not all(math.isfinite(g) for g in G):
            self._hyper_keep(s, i, False, None, None)
            return False
        lo, hi = self._th_lo[i], self._th_hi[i]
        new: list[float] = []
        st: list[float] | None = None
        g_eff: list[float] | None = None
        if rprop:
            prev = a["rp_prev"][s, i].tolist()
            st = a["rp_step"][s, i].tolist()
            g_eff = []
            for k in range(d + 2):
                pk = G[k] * prev[k]
                sk = st[k] * (_ETA_PLUS if pk > 0 else (_ETA_MINUS if pk < 0 else 1.0))
                sk = min(max(sk, smin), smax)
                gk = 0.0 if pk < 0 else G[k]  # iRprop-: no step (and no memory) after a sign change
                t = th[k] + (sk if gk > 0 else (-sk if gk < 0 else 0.0))
                new.append(min(max(t, lo[k]), hi[k]))
                st[k] = sk
                g_eff.append(gk)
        else:
            lr = self.lr
            for k in range(d + 2):
                t = th[k] + lr * G[k]
                new.append(min(max(t, lo[k]), hi[k]))
        if new == th:  # nothing moves (sign changes, box): the factor stays valid
            self._hyper_keep(s, i, True, st, g_eff)
            return True
        return th, new, st, g_eff

    def _hyper_keep(self, s: int, i: int, accepted: bool, st: list[float] | None, g_eff: list[float] | None) -> bool:
        """RPROP bookkeeping of a finished step: the new step sizes and gradient if accepted,
        else halved steps and no gradient memory."""
        if self.hyper_update == "rprop":
            a, be = self._a, self._be
            if accepted:
                a["rp_step"][s, i] = be.asarray(st)
                a["rp_prev"][s, i] = be.asarray(g_eff)
            else:
                a["rp_step"][s, i] = be.clamp_min(a["rp_step"][s, i] * _ETA_MINUS, self.rprop_step_bounds[0])
                a["rp_prev"][s, i] = 0.0
        return accepted

    def _hyper_apply(self, s: int, i: int, n: int, Xc: Any, th: list[float], new: list[float], st: list[float] | None, g_eff: list[float] | None) -> bool:
        """Refactorise output ``i`` of slot ``s`` (``n`` samples) at the proposed ``new``
        log-hyperparameters, test acceptance (``hyper_accept``) and commit."""
        a, be, xp = self._a, self._be, self._xp
        d = self.input_dim
        self._st["ver"] += 1
        inv_ls = xp.exp(-be.asarray(new[:d]))
        sf2 = math.exp(2.0 * new[d])
        sn2 = math.exp(2.0 * new[d + 1])
        Kf_new = self._kmat(Xc, inv_ls, sf2, centred=True)
        K = be.copy(Kf_new)
        be.add_diag_(K, sn2)
        f = be.trial_factor(K, a["Y"][s, :n, i])
        if f is None:
            return self._hyper_keep(s, i, False, st, g_eff)
        Lc, z = f
        if self.hyper_accept == "improve":
            old = self._log_posterior(i, n, th, a["z"][s, i, :n], be.half_logdet(a["L"][s, i, :n, :n]))
            if not self._log_posterior(i, n, new, z, be.half_logdet(Lc)) > old:
                return self._hyper_keep(s, i, False, st, g_eff)
        # noise-free K of this leaf at its new hyperparameters: the next rank-one add extends
        # it by the kernel row it computes anyway, so the next step needs no kernel matrix
        kf = self._kf
        if not (kf[0] == s and kf[1] == n):
            kf[0], kf[1] = s, n
            for k in range(self.output_dim):
                self._kf_ok[k] = False
        self._kf_cache[i, :n, :n] = Kf_new
        self._kf_ok[i] = True
        be.commit_factor(s, i, n, Lc)
        a["z"][s, i, :n] = z
        a["log_ls"][s, i] = be.asarray(new[:d])
        a["log_sf"][s, i] = new[d]
        a["log_sn"][s, i] = new[d + 1]
        a["inv_ls"][s, i] = inv_ls
        a["nhil2"][s, i] = -0.5 * inv_ls * inv_ls
        a["sf2"][s, i] = sf2
        a["sn2"][s, i] = sn2
        return self._hyper_keep(s, i, True, st, g_eff)

    def _hyper_spread_step(self, s: int, i: int | None) -> int:
        """``hyper_spread``: finish the pending step if there is one (its slot, refactorised at
        the leaf's current data; dropped if the leaf was split since), else propose a step for
        output ``i`` of slot ``s`` (None: no step due).  Returns the slot changed, or -1."""
        a = self._a
        ps = int(a["meta"][7])
        if ps:
            s_p, i_p, node = ps - 1, int(a["meta"][8]), int(a["meta"][9])
            a["meta"][7] = 0
            if int(a["slot_node"][s_p]) != node:
                return -1  # the leaf was split: the children start from the parent's values
            n = self._cnt[s_p]
            Xs = a["X"][s_p, :n]
            pend = a["hyper_pend"].tolist()
            th = [*a["log_ls"][s_p, i_p].tolist(), float(a["log_sf"][s_p, i_p]), float(a["log_sn"][s_p, i_p])]
            rprop = self.hyper_update == "rprop"
            self._hyper_apply(s_p, i_p, n, Xs - Xs.mean(0), th, pend[0], pend[1] if rprop else None, pend[2] if rprop else None)
            return s_p
        if i is None:
            return -1
        n = self._cnt[s]
        kf, kok = self._kf, self._kf_ok
        Kf = self._kf_cache[i, :n, :n] if (kf[0] == s and kf[1] == n and kok[i]) else None
        Xs = a["X"][s, :n]
        self._st["ver"] += 1
        r = self._hyper_propose(s, i, Kf, Xs - Xs.mean(0))
        if isinstance(r, bool):
            return s
        _th, new, st, g_eff = r
        d2 = self.input_dim + 2
        pend = a["hyper_pend"]
        pend[0] = self._be.asarray(new)
        pend[1] = self._be.asarray(st if st is not None else [0.0] * d2)
        pend[2] = self._be.asarray(g_eff if g_eff is not None else [0.0] * d2)
        a["meta"][7] = s + 1
        a["meta"][8] = i
        a["meta"][9] = int(a["slot_node"][s])
        return s

    # ------------------------------------------------------------------------------------------
    # public: update
    # ------------------------------------------------------------------------------------------
    def update(self, x: Any, y: Any) -> None:
        """Add training pairs (steps 1)-5) of paper 1 Sec. III-B), one at a time in order.

        Args:
            x: ``[d]`` or ``[B, d]`` inputs.
            y: ``[p]`` or ``[B, p]`` targets (``[B]`` allowed when p = 1).

        Raises:
            ValueError: wrong shape or NaN/inf; the model is left unchanged.
        """
        xa, ya = self._check_xy(x, y)
        with self._blas:  # small-matrix BLAS/LAPACK on one thread (see BlasThreadLimit)
            for b in range(xa.shape[0]):
                self._update_one(xa[b], ya[b])

    def _update_one(self, x: Any, y: Any) -> None:
        a = self._a
        leaf = self._route_from(0, x)
        guard = 0
        while self._cnt[self._ns[leaf]] >= self.n_bar:
            if self._point_leaf(self._ns[leaf], x):
                self._replace_oldest(self._ns[leaf], x, y)
                return
            guard += 1
            try:
                ok = guard <= 64 and self._split(leaf)
            except _SplitFailed as err:
                # refuse the sample: the tree is exactly as it was (see _split)
                self._a["meta"][4] += 1
                warnings.warn(f"LoGGP: sample refused, a split could not complete ({err}); the model is unchanged", RuntimeWarning, stacklevel=3)
                return
            if not ok:
                a["meta"][3] += 1
                return
            a = self._a
            leaf = self._route_from(leaf, x)
        s = self._ns[leaf]
        self._add_to_slot(s, x, y)
        # a tick that split already refactorised two leaves: its hyperparameter step is skipped
        # (bounds the worst tick; the children start from the parent's adapted values anyway)
        if self.hyper_update is not None and guard == 0:
            n = self._cnt[s]
            due = n >= self.hyper_min_samples and n % self.hyper_every == 0
            p = self.output_dim
            outs = None if self.hyper_outputs == "all" or p == 1 else [(n // self.hyper_every) % p]
            if self.hyper_spread:
                # one half of a step per update; "all" outputs: one output per step, in turn
                i = (outs[0] if outs is not None else (n // self.hyper_every) % p) if due else None
                sp = self._hyper_spread_step(s, i)
                if sp >= 0 and sp != s:
                    self._st["touched"].append(sp)
            elif due:
                self._hyper_step(s, outs)
        self._a["meta"][2] += 1
        st = self._st
        if st["touched"] or self._a["meta"][5] or self._release:  # growth in progress
            st["touched"].append(s)
            self._grow_step(st["touched"])
            st["touched"] = []

    def _point_leaf(self, s: int, x: Any) -> bool:
        """True if every input stored in slot ``s`` equals ``x`` (a full leaf at one point).

        Splitting such a leaf cannot separate its data: the cut would halve identical inputs at
        random and every new duplicate would add leaves whose weights tie exactly at that point
        (so a top-K aggregation would jump there, against the continuity of eq. (6)).
        """
        n = self._cnt[s]
        X = self._a["X"][s, :n]
        return bool((X == x).all())

    def _replace_oldest(self, s: int, x: Any, y: Any) -> None:
        """Sliding window at a full one-point leaf: drop its oldest sample and append ``(x, y)``.

        All inputs of the leaf are equal, so its kernel matrix ``K~ = sigma_f^2 1 1^T +
        sigma_n^2 I`` and hence its Cholesky factors are unchanged; only ``z = L^{-1} y`` is
        recomputed (one triangular solve per output, O(n_bar^2)).  No split, no hyperparameter
        step.  The dropped sample is counted in :attr:`num_discarded`.
        """
        a = self._a
        n = self._cnt[s]
        a["Y"][s, : n - 1] = self._be.copy(a["Y"][s, 1:n])
        a["Y"][s, n - 1] = y
        Yt = a["Y"][s, :n].T
        a["z"][s, :, :n] = self._be.solve_all(s, n, Yt.copy() if self._be.is_numpy else Yt.clone())
        a["meta"][3] += 1
        self._st["ver"] += 1
        st = self._st
        if st["touched"] or a["meta"][5] or self._release:  # growth in progress: copy this slot too
            st["touched"].append(s)
            self._grow_step(st["touched"])
            st["touched"] = []

    # ------------------------------------------------------------------------------------------
    # public: prediction
    # ------------------------------------------------------------------------------------------
    def _leaf_predict_one(self, s: int, x: Any) -> tuple[Any, Any, Any]:
        """Mean ``[p]``, latent variance ``[p]`` and sigma_f^2 ``[p]`` of leaf slot ``s`` at ``x``.

        ``v = L^{-1} k(X, x)``; ``mu = v^T z`` (eq. (4)), ``sigma^2 = sigma_f^2 - v^T v`` (eq. (5)).
        """
        a, be = self._a, self._be
        n = self._cnt[s]
        sf2 = a["sf2"][s]
        if n == 0:
            return sf2 * 0.0, be.copy(sf2), sf2
        V = be.solve_all(s, n, self._kvec(s, n, x))
        mu = (V * a["z"][s, :, :n]).sum(1)
        var = be.clamp_min(sf2 - (V * V).sum(1), 0.0)
        return mu, var, sf2

    def _leaves_at_np(self, slots: list[int], x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Numpy path of :meth:`_leaf_predict_one` for all ``m`` leaf slots at once: one batched
        kernel evaluation ``[m, p, n_max]``, one ``dtrsv`` per (leaf, output), vectorised
        eqs. (4)-(5).  Returns mean, latent variance and sigma_f^2, each ``[m, p]`` (None if a
        kernel value overflows: the caller takes the per-leaf path).

        The kernel rows and ``v = L^{-1} k`` are kept until the next change of the model: an
        ``update`` at the same ``x`` (predict-then-update) reuses them for its rank-one step.
        """
        a, be = self._a, self._be
        cnt = self._cnt
        counts = [cnt[s] for s in slots]
        nmax = max(counts)
        idx = np.asarray(slots, dtype=np.int64)
        sf2 = a["sf2"][idx]  # [m, p]
        if nmax == 0:
            return np.zeros_like(sf2), sf2.copy(), sf2
        D = a["X"][idx, :nmax] - x  # [m, n_max, d]
        D *= D
        R = np.matmul(a["nhil2"][idx], D.transpose(0, 2, 1))  # [m, p, n_max]
        if math.isnan(float(R.sum())):
            return None
        np.exp(R, out=R)
        R *= sf2[:, :, None]
        Kraw = R.copy()
        be.solve_leaves_(slots, counts, R)
        for j, n in enumerate(counts):
            if n < nmax:
                R[j, :, n:] = 0.0
        mu = (R * a["z"][idx, :, :nmax]).sum(-1)
        var = np.maximum(sf2 - (R * R).sum(-1), 0.0)
        self._st["pc"] = (np.array(x, copy=True), self._st["ver"], {s: j for j, s in enumerate(slots)}, Kraw, R)
        return mu, var, sf2

    def _predict_vec(self, x: Any, sub: set[int] | None, agg: str) -> tuple[Any, Any]:
        """Single-point prediction ``[p], [p]`` (MoE eq. (9) / gPoE paper 3 eq. (8))."""
        lw = self._pred_weights(x, sub)
        ns = self._ns
        if not lw:
            f = self._be.asarray(np.exp(2.0 * self.init_log_sf.cpu().numpy()))
            return f * 0.0, f
        if self._be.is_numpy:
            res = self._leaves_at_np([ns[leaf] for leaf, _ in lw], x)
            if res is not None:
                mu, v, f = res
                if len(lw) == 1:
                    return mu[0], v[0]
                W = np.asarray([w for _, w in lw])[:, None]
                if agg == "moe":
                    tw = W.sum()
                    mean = (W * mu).sum(0) / tw
                    return mean, (W * (v + (mu - mean) ** 2)).sum(0) / tw
                iv = W / np.maximum(v, 1e-14 * f)
                prec = iv.sum(0)
                return (iv * mu).sum(0) / prec, 1.0 / prec
        if len(lw) == 1:
            mu, var, _ = self._leaf_predict_one(ns[lw[0][0]], x)
            return mu, var
        parts = [(w, *self._leaf_predict_one(ns[leaf], x)) for leaf, w in lw]
        if agg == "moe":
            tw = sum(w for w, _, _, _ in parts)
            mean = sum(w * mu for w, mu, _, _ in parts) / tw
            var = sum(w * (v + (mu - mean) ** 2) for w, mu, v, _ in parts) / tw
            return mean, var
        prec = 0.0
        num = 0.0
        for w, mu, v, f in parts:
            iv = w / self._be.maximum(v, 1e-14 * f)
            prec = prec + iv
            num = num + iv * mu
        return num / prec, 1.0 / prec

    def predict(self, x: Any, leaves: Iterable[int] | None = None, aggregation: str | None = None) -> tuple[Tensor, Tensor]:
        """Aggregated posterior mean and variance (paper 1 eq. (9) / paper 3 eq. (8)).

        Only leaves with omega_l(x) > 0 are evaluated.  With ``leaves`` given, the sum runs over
        that subset only (paper 3 eq. (13)); MoE weights are renormalised over the subset.
        MoE variance is the mixture variance ``sum_l w_l (sigma_l^2 + (mu_l - mu)^2) / sum w``;
        gPoE gives ``sigma~^2 = 1 / sum_l w_l / sigma_l^2``.

        Args:
            x: ``[d]`` or ``[M, d]`` query points.
            leaves: optional subset of leaf ids.
            aggregation: override of the model's ``aggregation`` ("moe" or "gpoe").

        Returns:
            ``(mean, var)``, each ``[p]`` (single x) or ``[M, p]``; ``var`` is the latent
            (noise-free) variance.  A query with no active leaf in ``leaves`` gets mean 0 and
            the prior variance sigma_f^2 of the initial hyperparameters.
        """
        agg = self.aggregation if aggregation is None else aggregation
        if agg not in ("moe", "gpoe"):
            raise ValueError(f"aggregation must be 'moe' or 'gpoe', got {agg!r}")
        xa, single = self._check_x(x, "x")
        sub = None if leaves is None else self._leaf_set(leaves)
        M = xa.shape[0]
        be = self._be
        if M == 0:
            e = torch.zeros(0, self.output_dim, dtype=self.X.dtype, device=self.X.device)
            return e, e.clone()
        if M <= 4:
            with self._blas:
                rows = [self._predict_vec(xa[r], sub, agg) for r in range(M)]
            if single:
                return be.to_torch(rows[0][0]), be.to_torch(rows[0][1])
            xp = self._xp
            return be.to_torch(xp.stack([r[0] for r in rows])), be.to_torch(xp.stack([r[1] for r in rows]))
        return self._predict_batch(xa, sub, agg)

    def _leaf_set(self, leaves: Iterable[int] | None) -> set[int] | None:
        if leaves is None:
            return None
        sub = {int(leaf) for leaf in leaves}
        valid = set(self.leaf_ids())
        bad = sub - valid
        if bad:
            raise ValueError(f"leaves contains ids that are not leaves: {sorted(bad)[:10]}")
        return sub

    def _route_batch(self, xq: np.ndarray, sub: set[int] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All (query, leaf, weight) triples with positive weight, vectorised over the queries."""
        t = self._t
        if self._be.is_numpy:
            ch, sd, sv, ov = t["child"], t["split_dim"], t["split_val"], t["overlap"]
        else:
            ch, sd, sv, ov = (t[k].cpu().numpy() for k in ("child", "split_dim", "split_val", "overlap"))
        M = xq.shape[0]
        pts = np.arange(M)
        nodes = np.zeros(M, dtype=np.int64)
        w = np.ones(M)
        done_p, done_n, done_w = [], [], []
        while pts.size:
            left = ch[nodes, 0]
            leaf = left < 0
            if leaf.any():
                done_p.append(pts[leaf])
                done_n.append(nodes[leaf])
                done_w.append(w[leaf])
            inner = ~leaf
            pts, nodes, w, left = pts[inner], nodes[inner], w[inner], left[inner]
            if not pts.size:
                break
            xj = xq[pts, sd[nodes]]
            o = ov[nodes]
            s = sv[nodes]
            with np.errstate(divide="ignore", invalid="ignore"):
                ramp = np.clip(0.5 + (xj - s) / o, 0.0, 1.0)
            pr = np.where(o > 0, ramp, np.where(xj > s, 1.0, np.where(xj < s, 0.0, 0.5)))
            right = ch[nodes, 1]
            gl, gr = pr < 1.0, pr > 0.0
            pts = np.concatenate([pts[gl], pts[gr]])
            nodes = np.concatenate([left[gl], right[gr]])
            w = np.concatenate([w[gl] * (1.0 - pr[gl]), w[gr] * pr[gr]])
        P = np.concatenate(done_p) if done_p else np.zeros(0, dtype=np.int64)
        Nd = np.concatenate(done_n) if done_n else np.zeros(0, dtype=np.int64)
        W = np.concatenate(done_w) if done_w else np.zeros(0)
        if sub is not None:
            keep = np.isin(Nd, np.fromiter(sub, dtype=np.int64, count=len(sub)))
            P, Nd, W = P[keep], Nd[keep], W[keep]
        K = self.max_active_leaves
        if K is not None and P.size:
            P, Nd, W = self._top_k(P, Nd, W, M, K)
        return P, Nd, W

    @staticmethod
    def _top_k(P: np.ndarray, Nd: np.ndarray, W: np.ndarray, M: int, K: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised :meth:`_pred_weights` truncation: per query the K largest weights (ties by
        node id) minus the (K+1)-th largest."""
        order = np.lexsort((Nd, -W, P))
        P, Nd, W = P[order], Nd[order], W[order]
        starts = np.concatenate([[0], np.flatnonzero(np.diff(P)) + 1])
        cnt = np.diff(np.concatenate([starts, [P.size]]))
        if not (cnt > K).any():
            return P, Nd, W
        rank = np.arange(P.size) - np.repeat(starts, cnt)
        t = np.zeros(M)
        over = cnt > K
        t[P[starts[over]]] = W[starts[over] + K]
        keep = rank < K
        P, Nd, W0 = P[keep], Nd[keep], W[keep]
        W = W0 - t[P]
        pos = np.zeros(M, dtype=bool)
        pos[P[W > 0]] = True
        tie = ~pos[P]  # all K + 1 largest equal: keep the first K with their weights
        W = np.where(tie, W0, W)
        keep = (W > 0) | tie
        return P[keep], Nd[keep], W[keep]

    def _leaf_entries(self, xa: Any, sub: set[int] | None) -> tuple[np.ndarray, ...]:
        with self._blas:  # many small dtrsm calls: a multithreaded BLAS only spins
            return self._leaf_entries_impl(xa, sub)

    def _leaf_entries_impl(self, xa: Any, sub: set[int] | None) -> tuple[np.ndarray, ...]:
        """Route all queries and evaluate every (query, active leaf) pair.

        Returns ``(P, Nd, W, mu_e [E, p], var_e [E, p], f_e [E, p])`` with one row per pair.
        """
        a, be = self._a, self._be
        p = self.output_dim
        xq = xa if be.is_numpy else xa.cpu().numpy()
        P, Nd, W = self._route_batch(np.asarray(xq, dtype=np.float64), sub)
        order = np.argsort(Nd, kind="stable")
        P, Nd, W = P[order], Nd[order], W[order]
        mu_e = np.zeros((P.size, p))
        var_e = np.zeros((P.size, p))
        f_e = np.zeros((P.size, p))
        bounds = np.flatnonzero(np.diff(Nd)) + 1
        starts = np.concatenate([[0], bounds]) if P.size else np.zeros(0, dtype=np.int64)
        ends = np.concatenate([bounds, [P.size]]) if P.size else np.zeros(0, dtype=np.int64)
        ns, cnt = self._ns, self._cnt
        for st, en in zip(starts.tolist(), ends.tolist()):
            s = ns[int(Nd[st])]
            n = cnt[s]
            idx = P[st:en]
            qi = xa[idx] if be.is_numpy else xa[torch.as_tensor(idx, device=xa.device)]
            sf2 = a["sf2"][s]
            if n == 0:
                f = sf2 if be.is_numpy else sf2.cpu().numpy()
                f_e[st:en] = f
                var_e[st:en] = f
                continue
            mu, vv = self._leaf_batch(s, n, qi)
            if not be.is_numpy:
                mu, vv, sf2 = mu.cpu().numpy(), vv.cpu().numpy(), sf2.cpu().numpy()
            f_e[st:en] = sf2
            mu_e[st:en] = mu.T
            var_e[st:en] = np.maximum(vv.T, 0.0)
        return P, Nd, W, mu_e, var_e, f_e

    def _predict_batch(self, xa: Any, sub: set[int] | None, agg: str) -> tuple[Tensor, Tensor]:
        """Batched path: route all queries, then one [m, n] triangular solve per (leaf, output)."""
        p = self.output_dim
        M = xa.shape[0]
        P, _nd, W, mu_e, var_e, f_e = self._leaf_entries(xa, sub)
        mean = np.zeros((M, p))
        var = np.zeros((M, p))
        Wc = W[:, None]
        if agg == "moe":
            tw = np.zeros(M)
            np.add.at(tw, P, W)
            np.add.at(mean, P, Wc * mu_e)
            has = tw > 0
            mean[has] /= tw[has, None]
            np.add.at(var, P, Wc * (var_e + (mu_e - mean[P]) ** 2))
            var[has] /= tw[has, None]
        else:
            prec = np.zeros((M, p))
            ve = np.maximum(var_e, 1e-14 * f_e)
            np.add.at(prec, P, Wc / ve)
            np.add.at(mean, P, Wc * mu_e / ve)
            has = prec[:, 0] > 0
            mean[has] /= prec[has]
            var[has] = 1.0 / prec[has]
        tw_any = np.zeros(M)
        np.add.at(tw_any, P, W)
        none = tw_any <= 0
        if none.any():
            mean[none] = 0.0
            var[none] = np.exp(2.0 * self.init_log_sf.cpu().numpy())[None, :]
        dt, dev = self.X.dtype, self.X.device
        return torch.as_tensor(mean, dtype=dt, device=dev), torch.as_tensor(var, dtype=dt, device=dev)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Alias of :meth:`predict`."""
        return self.predict(x)

    # ------------------------------------------------------------------------------------------
    # public: error bound, paper 3 eqs. (10)-(12)
    # ------------------------------------------------------------------------------------------
    def beta(self, lower: Any, upper: Any, delta: float = 0.01, tau: float = 1e-4) -> float:
        """beta(delta, rho) of paper 3 eq. (11) with rho = tau on the box [lower, upper]."""
        lo = np.asarray(self._to_array(lower, "lower") if not isinstance(lower, Tensor) else lower.detach().cpu().numpy(), dtype=np.float64)
        hi = np.asarray(self._to_array(upper, "upper") if not isinstance(upper, Tensor) else upper.detach().cpu().numpy(), dtype=np.float64)
        d = self.input_dim
        if lo.shape != (d,) or hi.shape != (d,):
            raise ValueError(f"lower and upper must have shape [{d}], got {lo.shape} and {hi.shape}")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or not (hi > lo).all():
            raise ValueError("lower and upper must be finite with upper > lower elementwise")
        if not (0.0 < delta < 1.0):
            raise ValueError(f"delta must be in (0, 1), got {delta}")
        if not tau > 0:
            raise ValueError(f"tau must be > 0, got {tau}")
        r = float((hi - lo).max())  # max ||x - x'||_inf over the box
        return float(gp_bounds.beta(d, r, float(tau), delta, n_leaves=self.num_leaves))

    def _leaf_lipschitz(self, s: int, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """Per-output Lipschitz constant of mu_l and modulus of continuity of sigma_l at tau.

        The constants of :mod:`rehyb_torch.gp.bounds`: L_k = sigma_f^2 exp(-1/2) / min_i l_i,
        L_mu = L_k ||alpha||_1 and omega_sigma(tau) = sqrt(2 tau L_k (1 + n ||K~^{-1}|| max k)),
        with ||K~^{-1}|| <= 1/sigma_n^2 and max k = sigma_f^2 (Lederer et al. 2019, the bound
        behind paper 3 Lemma 1).
        """
        a, be = self._a, self._be
        n = int(a["count"][s])
        p = self.output_dim
        Lmu, ws = np.zeros(p), np.zeros(p)
        for i in range(p):
            sf2, sn2 = float(a["sf2"][s, i]), float(a["sn2"][s, i])
            Lk = gp_bounds.kernel_lipschitz(sf2, 1.0 / float(a["inv_ls"][s, i].max()))
            if n:
                alpha = be.solve_t(s, i, n, a["z"][s, i, :n])
                Lmu[i] = float(gp_bounds.mean_lipschitz(alpha, Lk))
            ws[i] = gp_bounds.std_modulus(tau, Lk, n, 1.0 / sn2, sf2)
        return Lmu, ws

    def error_bound(
        self,
        x: Any,
        lower: Any,
        upper: Any,
        delta: float = 0.01,
        tau: float = 1e-4,
        lipschitz_f: float | None = None,
        leaves: Iterable[int] | None = None,
    ) -> Tensor:
        """Probabilistic uniform error bound eta(x) of paper 3 eqs. (10)-(12).

        eta = sqrt(beta) sum_l c_l sigma_l + sum_l c_l (L_mu_l tau + sqrt(beta) omega_sigma_l(tau))
        + L_f tau, with c_l = omega_l sigma~^2 / sigma_l^2 (gPoE, eq. (10)) or the normalised MoE
        weight omega_l / sum omega (MoE: |f - sum w mu_l| <= sum w |f - mu_l|).  rho = tau.

        Args:
            x: ``[d]`` or ``[M, d]``.
            lower, upper: ``[d]`` corners of the compact domain Omega.
            delta: confidence, bound holds with probability >= 1 - delta.
            tau: grid constant rho = tau of the covering argument.
            lipschitz_f: L_f of the unknown function; None uses the high-probability bound of
                Lederer et al. 2019 Thm 3.2 for a GP sample (:func:`rehyb_torch.gp.bounds.sample_lipschitz_bound`
                on the box, max over the active leaves' hyperparameters) with ``delta / 2``, and
                ``delta / 2`` for beta, so that the total failure probability stays ``delta``.
            leaves: optional subset of leaves (eq. (13)).

        Returns:
            ``[p]`` or ``[M, p]``.
        """
        if lipschitz_f is not None and not (math.isfinite(lipschitz_f) and lipschitz_f >= 0):
            raise ValueError(f"lipschitz_f must be finite and >= 0, got {lipschitz_f}")
        delta_beta = delta if lipschitz_f is not None else delta / 2.0  # Thm 3.2 takes the other half
        beta = self.beta(lower, upper, delta_beta, tau)
        sb = math.sqrt(max(beta, 0.0))
        lo_, hi_ = (np.asarray(v.detach().cpu().numpy() if isinstance(v, Tensor) else self._to_array(v, nm), dtype=np.float64)
                    for v, nm in ((lower, "lower"), (upper, "upper")))
        diameter = float(np.linalg.norm(hi_ - lo_))  # r of Thm 3.2
        xa, single = self._check_x(x, "x")
        sub = self._leaf_set(leaves)
        M, p = xa.shape[0], self.output_dim
        P, Nd, W, _mu_e, var_e, f_e = self._leaf_entries(xa, sub)
        nodeslot = self._t["node_slot"]
        cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        Lmu_e = np.zeros((P.size, p))
        ws_e = np.zeros((P.size, p))
        lf_e = np.zeros((P.size, p))
        a = self._a
        for r, leaf in enumerate(Nd.tolist()):
            if leaf not in cache:
                s = int(nodeslot[leaf])
                Lmu, wsig = self._leaf_lipschitz(s, tau)
                inv = np.asarray(a["inv_ls"][s] if self._be.is_numpy else a["inv_ls"][s].cpu().numpy())
                sf = np.sqrt(np.asarray(a["sf2"][s] if self._be.is_numpy else a["sf2"][s].cpu().numpy()))
                lf = gp_bounds.sample_lipschitz_bound(torch.as_tensor(1.0 / inv), torch.as_tensor(sf), diameter, delta / 2.0).numpy()
                cache[leaf] = (Lmu, wsig, lf)
            Lmu_e[r], ws_e[r], lf_e[r] = cache[leaf]
        ve = np.maximum(var_e, 1e-14 * f_e)
        Wc = W[:, None]
        if self.aggregation == "gpoe":
            prec = np.zeros((M, p))
            np.add.at(prec, P, Wc / ve)
            c = Wc / ve / np.maximum(prec[P], 1e-300)
        else:
            tw = np.zeros(M)
            np.add.at(tw, P, W)
            c = Wc / np.maximum(tw[P], 1e-300)[:, None]
        eta = np.zeros((M, p))
        np.add.at(eta, P, c * (sb * np.sqrt(ve) + Lmu_e * tau + sb * ws_e))
        if lipschitz_f is None:
            lf = np.zeros((M, p))
            np.maximum.at(lf, P, lf_e)
        else:
            lf = np.full((M, p), float(lipschitz_f))
        eta += lf * tau
        out = torch.as_tensor(eta, dtype=self.X.dtype, device=self.X.device)
        return out[0] if single else out

    # ------------------------------------------------------------------------------------------
    # public: leaf export / import (networked scheme, paper 3 Sec. III-D)
    # ------------------------------------------------------------------------------------------
    def _check_leaf(self, leaf_id: int) -> int:
        nn_ = int(self._a["meta"][0])
        if not isinstance(leaf_id, (int, np.integer)) or not (0 <= int(leaf_id) < nn_) or int(self._t["child"][int(leaf_id), 0]) >= 0:
            raise ValueError(f"leaf_id must be the id of a leaf (see leaf_ids()), got {leaf_id!r}")
        return int(self._t["node_slot"][int(leaf_id)])

    def export_leaf(self, leaf_id: int) -> dict[str, Tensor]:
        """Copy of one leaf's data and state.

        Returns:
            ``{"X": [n, d], "Y": [n, p], "log_lengthscale": [p, d], "log_signal_std": [p],
            "log_noise_std": [p], "L": [p, n, n] (lower), "z": [p, n], "rprop_step": [p, d + 2],
            "rprop_prev": [p, d + 2]}`` (tensors on the model's device and dtype).
        """
        s = self._check_leaf(leaf_id)
        n = int(self._a["count"][s])
        return {
            "X": self.X[s, :n].clone(),
            "Y": self.Y[s, :n].clone(),
            "log_lengthscale": self.log_ls[s].clone(),
            "log_signal_std": self.log_sf[s].clone(),
            "log_noise_std": self.log_sn[s].clone(),
            "L": torch.tril(self.L[s, :, :n, :n]).clone(),
            "z": self.z[s, :, :n].clone(),
            "rprop_step": self.rp_step[s].clone(),
            "rprop_prev": self.rp_prev[s].clone(),
        }

    def import_leaf(self, leaf_id: int, data: dict[str, Tensor]) -> None:
        """Replace the data (and optionally hyperparameters) of leaf ``leaf_id``.

        ``data`` needs ``"X" [n, d]`` and ``"Y" [n, p]`` with n <= n_bar; ``"log_lengthscale"``,
        ``"log_signal_std"``, ``"log_noise_std"``, ``"rprop_step"``, ``"rprop_prev"`` are optional
        (default: keep the leaf's).  The factor is recomputed from X, Y (``"L"``/``"z"`` in
        ``data`` are ignored), so an import can never install an inconsistent factor.  On any
        error the leaf is unchanged.
        """
        s = self._check_leaf(leaf_id)
        if not isinstance(data, dict) or "X" not in data or "Y" not in data:
            raise ValueError("data must be a dict with at least 'X' [n, d] and 'Y' [n, p]")
        d, p = self.input_dim, self.output_dim
        X = torch.as_tensor(data["X"], dtype=self.X.dtype, device=self.X.device)
        Y = torch.as_tensor(data["Y"], dtype=self.X.dtype, device=self.X.device)
        if X.ndim != 2 or X.shape[1] != d or X.shape[0] > self.n_bar:
            raise ValueError(f"data['X'] must have shape [n, {d}] with n <= n_bar={self.n_bar}, got {tuple(X.shape)}")
        n = X.shape[0]
        if tuple(Y.shape) != (n, p):
            raise ValueError(f"data['Y'] must have shape [{n}, {p}], got {tuple(Y.shape)}")
        shapes = {"log_lengthscale": (p, d), "log_signal_std": (p,), "log_noise_std": (p,), "rprop_step": (p, d + 2), "rprop_prev": (p, d + 2)}
        extra = {}
        for k, shp in shapes.items():
            if k in data:
                t = torch.as_tensor(data[k], dtype=self.X.dtype, device=self.X.device)
                if tuple(t.shape) != shp:
                    raise ValueError(f"data[{k!r}] must have shape {list(shp)}, got {tuple(t.shape)}")
                extra[k] = t
        for k, t in (("X", X), ("Y", Y), *extra.items()):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"data[{k!r}] contains NaN or inf")
        names = {"log_lengthscale": "log_ls", "log_signal_std": "log_sf", "log_noise_std": "log_sn", "rprop_step": "rp_step", "rprop_prev": "rp_prev"}
        backup = {k: getattr(self, k)[s].clone() for k in ("X", "Y", "L", "z", "count", "log_ls", "log_sf", "log_sn", "rp_step", "rp_prev", "inv_ls", "sf2", "sn2", "nhil2")}
        with torch.no_grad():
            self.X[s, :n] = X
            self.Y[s, :n] = Y
            self.count[s] = n
            for k, t in extra.items():
                getattr(self, names[k])[s] = t
        self._sync_derived(s)
        self._cnt[s] = n
        if not self._refactor(s):
            with torch.no_grad():
                for k, t in backup.items():
                    getattr(self, k)[s] = t
            self._cnt[s] = int(backup["count"])
            raise ValueError("imported leaf data give a kernel matrix that is not positive definite")
        old_n = int(backup["count"])
        self._a["meta"][2] += n - old_n
        self._grow_step([s], progress=False)  # a growth in progress copies the new leaf too
