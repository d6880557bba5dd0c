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
* **Hyperparameters** are per leaf and per output, stored as logarithms
  ``theta~ = [log l_1..log l_d, log sigma_f, log sigma_n]``; children inherit the parent's values
  (and RPROP step sizes) at a split and evolve independently afterwards.

Code map: :class:`LoGGP` (this module: constructor, input checks, ``update``) is composed of
mixins by concern -- :mod:`.store` (slots, buffers, capacity growth, kernel and factor updates),
:mod:`.tree` (routing eq. (6), leaf weights, rotations), :mod:`.split` (steps 3)-4)),
:mod:`.hyper` (eqs. (7)-(8)), :mod:`.aggregate` (eq. (9), gPoE, eq. (13), error bound) and
:mod:`.state` (checkpoints, pickling, leaf export/import).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn

from ._backend import BlasThreadLimit
from .aggregate import AggregateMixin
from .hyper import HyperAdaptation, HyperMixin
from .split import SplitMixin, _SplitFailed
from .state import StateMixin
from .store import _MADVISE as _MADVISE  # the store's memory-release helpers, read by the tests
from .store import _PAGE as _PAGE
from .store import StoreMixin
from .store import _page_span as _page_span
from .tree import _POOL, TreeMixin

__all__ = ["LoGGP"]


def _as_float_tuple(v: Any, n: int, name: str) -> list[float]:
    t = torch.as_tensor(v, dtype=torch.float64).reshape(-1)
    if t.numel() == 1:
        t = t.expand(n)
    if t.numel() != n:
        raise ValueError(f"{name} must be a scalar or have {n} entries, got shape {tuple(torch.as_tensor(v).shape)}")
    if not bool(torch.isfinite(t).all()) or bool((t <= 0).any()):
        raise ValueError(f"{name} must be finite and > 0, got {t.tolist()}")
    return t.tolist()


class LoGGP(StateMixin, AggregateMixin, HyperMixin, SplitMixin, TreeMixin, StoreMixin, nn.Module):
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
            psi = identity and step ``adaptation.lr``) or None (fixed hyperparameters); the
            settings of the step are ``adaptation``.
        aggregation: ``"moe"`` (eq. (9)) or ``"gpoe"`` (paper 3 eq. (8)).
        seed: seed of the explicit ``torch.Generator`` used for the Bernoulli routing draws.
        dtype: floating dtype of all buffers (float64 recommended).
        device: device of the buffers.
        backend: ``"auto"`` (numpy/BLAS on CPU, torch elsewhere), ``"numpy"`` or ``"torch"``.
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
        adaptation: settings of the hyperparameter step (:class:`HyperAdaptation`: RPROP step
            sizes, box, prior, acceptance, schedule); None: the defaults.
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
        initial_slots: int = 16,
        blas_threads: int | None = 1,
        split_metric: Literal["lengthscale", "raw"] = "lengthscale",
        max_active_leaves: int | None = 16,
        balance: bool = True,
        adaptation: HyperAdaptation | None = None,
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
        if adaptation is None:
            adaptation = HyperAdaptation()
        elif not isinstance(adaptation, HyperAdaptation):
            raise TypeError(f"adaptation must be a HyperAdaptation or None, got {type(adaptation).__name__}")
        if adaptation.min_samples > n_bar:
            raise ValueError(f"adaptation.min_samples must be <= n_bar={n_bar}, got {adaptation.min_samples}")
        d, p = input_dim, output_dim
        self.input_dim, self.output_dim, self.n_bar = d, p, n_bar
        self.overlap_ratio = float(overlap_ratio)
        self.max_leaves = max_leaves
        self.hyper_update = hyper_update
        self.aggregation = aggregation
        self.backend_name = backend
        self.adaptation = adaptation
        self.seed = int(seed)
        self._blas = BlasThreadLimit(blas_threads)
        if split_metric not in ("lengthscale", "raw"):
            raise ValueError(f"split_metric must be 'lengthscale' or 'raw', got {split_metric!r}")
        self.split_metric = split_metric
        if max_active_leaves is not None and (not isinstance(max_active_leaves, int) or isinstance(max_active_leaves, bool) or max_active_leaves < 1):
            raise ValueError(f"max_active_leaves must be None or an int >= 1, got {max_active_leaves!r}")
        self.max_active_leaves = max_active_leaves
        self.balance = bool(balance)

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
        r_lo, r_hi = math.log(adaptation.box[0]), math.log(adaptation.box[1])
        th0 = torch.cat([ls.log(), sf.log()[:, None], sn.log()[:, None]], 1)  # [p, d + 2]
        th_lo = th0 + r_lo
        th_lo[:, d + 1] = torch.clamp_min(th_lo[:, d + 1], math.log(adaptation.noise_min))
        self.register_buffer("theta_lo", th_lo.to(dtype))
        self.register_buffer("theta_hi", (th0 + r_hi).to(dtype))

        S = max(1, int(initial_slots) if max_leaves is None else min(int(initial_slots), max_leaves))
        dev = torch.device(device) if device is not None else torch.device("cpu")
        self._alloc(S, dtype, dev)
        # n_nodes, n_slots, N, discarded, refused, growth target capacity (0: none), growth progress,
        # pending hyperparameter step (slot + 1, 0: none), its output, its leaf node
        self.register_buffer("meta", torch.zeros(10, dtype=torch.int64, device=dev))
        # pending step of adaptation.spread: proposed theta~, RPROP step sizes, effective gradient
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

    # ------------------------------------------------------------------------------------------
    # input validation
    # ------------------------------------------------------------------------------------------
    def _to_array(self, v: Any, name: str) -> Any:
        be = self._be
        if isinstance(v, Tensor):
            if be.is_numpy and v.dtype is be.torch_dtype and v.is_cpu:
                return v.detach().numpy()  # the per-tick case: a view, as .to() would give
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

    def _check_point(self, x: Any) -> Any:
        """One query point ``[d]`` (``[1, d]`` accepted), validated."""
        xa, single = self._check_x(x, "x")
        if not single and xa.shape[0] != 1:
            raise ValueError(f"x must have shape [{self.input_dim}], got {tuple(xa.shape)}")
        return xa[0]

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
        heavy = guard > 0  # a split refactorised two leaves
        if self.hyper_update is not None and guard == 0:
            n = self._cnt[s]
            ad = self.adaptation
            due = n >= ad.min_samples and n % ad.every == 0
            p = self.output_dim
            outs = None if ad.outputs == "all" or p == 1 else [(n // ad.every) % p]
            if ad.spread:
                # one half of a step per update; "all" outputs: one output per step, in turn
                i = (outs[0] if outs is not None else (n // ad.every) % p) if due else None
                sp = self._hyper_spread_step(s, i)  # half a step: as light as a plain update
                if sp >= 0 and sp != s:
                    self._st["touched"].append(sp)
            elif due:
                self._hyper_step(s, outs)
                heavy = True
        self._a["meta"][2] += 1
        self._grow_tick(s, heavy)
