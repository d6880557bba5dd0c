"""Networked online learning with a LoG-GP (paper 3 Sec. III-C/D, Algorithms 1-3, Lemma 2, Theorem 2).

:class:`NetworkedLoGGP` is the whole system of Fig. 1: the local side predicts with the leaves it
holds (eq. (13)) and updates them with streaming data; the cloud keeps every other leaf, runs
Algorithm 1 to find the leaves needed in the next interval, and both sides follow the
double-buffered schedule of Fig. 3 / Algorithms 2-3 over a :class:`~rehyb_torch.networked.store.Transport`.

Schedule (intervals ``W_j = [j dT, (j+1) dT)``):

* boundary ``t_j`` (local, Algorithm 3 lines 5-9): downloaded leaves have become resident on
  arrival; loose samples are inserted into resident leaves; every resident leaf that is neither
  in the retain set ``A-hat_j`` (sent with the download) nor below one of its leaves (split since),
  plus the remaining loose samples, is uploaded and frees its memory on delivery.
* upload delivered (cloud, Algorithm 2 lines 4-7): the cloud inserts the data, runs Algorithm 1
  for ``W_{j+1}``, sends the leaves of ``A-hat_{j+1}`` it holds (memory for them is reserved locally
  at send time) and the retain set ``A-hat_{j+1}``.

Difference to the paper's literal scheme, on purpose: a leaf needed in two consecutive intervals
stays local instead of making a round trip, so each sample has exactly one owner (local memory,
cloud or one message in transit) at all times and no stale copy is ever used.

Learning stops by Theorem 2 (eq. (16)): once ``|D_j| > (M_bar - 2 m_bar) / 2`` at the end of an
interval, learning continues for ``q`` more intervals (one period) and then stops. If a sample
does not fit into the hard budget M_bar, learning stops at once (``forced_stop``) and the sample
is not taken; nothing stored is ever dropped.

Shortcut of the simulation (documented in docs/networked.md): the tree *structure* (a few floats
per node) is shared by both sides instantly, and the cloud evaluates eta along the reference with
all leaves (a real local system would report the few numbers of its resident leaves).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor, nn

from rehyb_torch.networked.bounds import (
    TrackingErrorBound,
    ball_radius,
    beta_eq11,
    interval_for_period,
    lemma2_min_interval,
    sample_ball,
    theorem2_threshold,
)
from rehyb_torch.networked.store import (
    LocalStore,
    MemoryBudgetError,
    Message,
    RemoteStore,
    SampleBuffer,
    SimulatedLink,
    Transport,
)
from rehyb_torch.networked.tree import GPHyper, LeafGP, TreeStructure, aggregate, aggregate_batch

__all__ = ["NetworkConfig", "NetworkedLoGGP", "active_models"]

Reference = Callable[[Tensor], Tensor]


@dataclass
class NetworkConfig:
    """Parameters of the networked scheme (paper 3 Sec. V defaults).

    ``m_bar`` local budget [samples] (``math.inf``: unconstrained LoG-GP, no network);
    ``bandwidth`` B [samples/s]; ``delay`` T_d [s]; ``n_bar`` leaf capacity; ``tau`` data period [s];
    ``period`` T_p of the reference [s] (Theorem 2); ``interval`` Delta_T (default: Lemma 2 bound
    rounded up to divide T_p); ``n_s`` samples per ball; ``dt`` Delta_t of Algorithm 1; ``zeta`` of
    eq. (14); ``m_growth`` m-bar of eq. (16) (default ceil(q Delta_T / tau), = ceil(T_p / tau)
    when T_p = q Delta_T); ``interval_mode`` see :meth:`resolved_interval`; ``stop_rule``
    ``"theorem2"`` or ``"none"``; ``delta``, the grid ``rho_grid`` and ``domain_width`` of eqs. (10)-(12).
    """

    m_bar: float = 4000
    bandwidth: float = 1500.0
    delay: float = 0.1
    n_bar: int = 100
    overlap_ratio: float = 0.01
    tau: float = 0.01
    period: float = 6.0
    interval: float | None = None
    n_s: int = 1000
    dt: float = 0.01
    zeta: float = 0.005
    m_growth: int | None = None
    stop_rule: str = "theorem2"
    delta: float = 0.01
    rho_grid: tuple[float, ...] = tuple(10.0**-k for k in range(2, 15))
    domain_width: float = 10.0
    jitter_std: float = 0.0
    interval_mode: str = "periodic"
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.m_bar >= 1):
            raise ValueError(f"m_bar must be >= 1 or math.inf, got {self.m_bar}")
        if not (self.n_bar >= 2):
            raise ValueError(f"n_bar must be >= 2, got {self.n_bar}")
        if math.isfinite(self.m_bar) and self.m_bar < self.n_bar:
            raise ValueError(f"m_bar ({self.m_bar}) must be >= n_bar ({self.n_bar})")
        for name in ("bandwidth", "tau", "period", "dt"):
            v = getattr(self, name)
            if not (v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not (self.delay >= 0 and math.isfinite(self.delay)):
            raise ValueError(f"delay must be finite and >= 0, got {self.delay}")
        if self.n_s < 1:
            raise ValueError(f"n_s must be >= 1, got {self.n_s}")
        if self.interval_mode not in ("periodic", "lemma2"):
            raise ValueError(f"interval_mode must be 'periodic' or 'lemma2', got {self.interval_mode!r}")
        if self.stop_rule not in ("theorem2", "none"):
            raise ValueError(f"stop_rule must be 'theorem2' or 'none', got {self.stop_rule!r}")
        if self.interval is not None and self.networked:
            lo = lemma2_min_interval(self.m_bar, self.bandwidth, self.delay)
            if self.interval < lo - 1e-12:
                raise ValueError(f"interval must satisfy Lemma 2, Delta_T >= M_bar/B + 2 T_d = {lo:.4f} s, got {self.interval}")

    @property
    def networked(self) -> bool:
        return math.isfinite(self.m_bar)

    def resolved_interval(self) -> tuple[float, int]:
        """(Delta_T, q): the given interval, or the Lemma 2 bound -- rounded up so that T_p = q Delta_T
        (``interval_mode="periodic"``, Theorem 2 exactly) or as is with ``q = ceil(T_p / Delta_T)``
        (``"lemma2"``; the look-ahead then spans at least one period)."""
        lo = lemma2_min_interval(self.m_bar, self.bandwidth, self.delay)
        if self.interval is not None:
            return float(self.interval), max(1, int(math.ceil(self.period / self.interval - 1e-9)))
        if self.interval_mode == "lemma2":
            return lo, max(1, int(math.ceil(self.period / lo - 1e-9)))
        return interval_for_period(lo, self.period)


def active_models(
    tree: TreeStructure,
    reference: Reference,
    t1: float,
    t2: float,
    dt: float,
    n_s: int,
    theta: Callable[[Tensor, Tensor], Tensor],
    zeta: float,
    L_ref: float,
    gen: torch.Generator,
    dtype: torch.dtype = torch.float64,
) -> tuple[set[int], Tensor]:
    """Algorithm 1: union of the active leaves of ``n_s`` uniform samples in balls B_xi (eq. (14)).

    Balls are centred at ``x_ref(t1 + j dt)``, ``j = 0..ceil((t2 - t1) / dt)``, with radius
    ``xi_j = 2 zeta + L_ref dt / 2 + theta_j``; ``theta(ts [J], x_ref [J, d]) -> [J]``.
    Returns the set A-hat and the radii ``[J]``. An infinite radius returns every leaf.
    """
    if not (t2 > t1):
        raise ValueError(f"need t2 > t1, got t1={t1}, t2={t2}")
    J = int(math.ceil((t2 - t1) / dt - 1e-9)) + 1
    ts = t1 + dt * torch.arange(J, dtype=dtype)
    xr = reference(ts)
    xi = ball_radius(theta(ts, xr), zeta, L_ref, dt)
    if not bool(torch.isfinite(xi).all()):
        return set(tree.leaf_ids()), xi
    pts = sample_ball(xr, xi, n_s, gen).reshape(-1, xr.shape[-1])
    return tree.active_leaves_batch(pts), xi


@dataclass
class _Stats:
    update_s: list[float] = field(default_factory=list)
    intervals: list[dict[str, float]] = field(default_factory=list)
    late_downloads: int = 0
    download_shortfall: int = 0
    misses: int = 0
    predictions: int = 0
    theorem3: list[dict[str, float]] = field(default_factory=list)
    uploaded_samples: int = 0
    downloaded_samples: int = 0
    events: int = 0  # bumped whenever stored data changes place (observe, boundary, delivery)
    last_missing: list[int] = field(default_factory=list)


class NetworkedLoGGP(nn.Module):
    """LoG-GP split between a memory-limited local system and a cloud (paper 3, Fig. 1).

    Args:
        hyp: kernel hyperparameters (``d = len(hyp.lengthscale)`` inputs).
        output_dim: ``p`` outputs (one GP per output sharing the kernel, as in the paper).
        config: :class:`NetworkConfig`.
        reference: ``x_ref(ts [J]) -> [J, d]`` (the reference the cloud plans for, Algorithm 1).
        bound: :class:`TrackingErrorBound` giving theta = c * ||eta(x_ref)||, eq. (22). If ``None``,
            ``theta_const`` is used as theta.
        L_ref: Lipschitz constant of x_ref (eq. (14)).
        theta_const: theta used when ``bound`` is None.
        lipschitz_mu: how L_mu of condition (21) is obtained, see :meth:`mean_lipschitz`
            (``"fixed"`` keeps ``bound.L_mu``).
        links: optional ``(uplink, downlink)`` :class:`Transport` pair; default two
            :class:`SimulatedLink` with the config's B and T_d.

    Main API: ``predict(x [d]) -> (mean [p], var [])`` (local, eq. (13)),
    ``observe(x [d], y [p], t) -> bool`` (Algorithm 3 lines 3-4), ``tick(t)`` (schedule, call every
    control step), ``predict_full(x)`` (eq. (8) over every leaf wherever it is: the oracle of Theorem 1).
    """

    def __init__(
        self,
        hyp: GPHyper,
        output_dim: int,
        config: NetworkConfig,
        reference: Reference | None = None,
        bound: TrackingErrorBound | None = None,
        L_ref: float = 0.0,
        theta_const: float = math.inf,
        lipschitz_mu: str = "empirical",
        links: tuple[Transport, Transport] | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        if output_dim < 1:
            raise ValueError(f"output_dim must be >= 1, got {output_dim}")
        if config.networked and reference is None:
            raise ValueError("reference must be given for a networked model (Algorithm 1 plans along it)")
        self.hyp = hyp
        self.d = hyp.input_dim
        self.p = int(output_dim)
        self.cfg = config
        self.reference = reference
        self.bound = bound
        self.L_ref = float(L_ref)
        self.theta_const = float(theta_const)
        if lipschitz_mu not in ("bound", "empirical", "fixed"):
            raise ValueError(f"lipschitz_mu must be 'bound', 'empirical' or 'fixed', got {lipschitz_mu!r}")
        self.lipschitz_mu = lipschitz_mu
        self.dtype = dtype
        self.register_buffer("_device_probe", torch.zeros((), dtype=dtype))
        self.tree = TreeStructure(overlap_ratio=config.overlap_ratio)
        self.local = LocalStore(config.m_bar)
        self.remote = RemoteStore()
        self.local.resident[0] = LeafGP.empty(config.n_bar, self.d, self.p, dtype)
        self._gen_route = torch.Generator().manual_seed(int(config.seed))
        self._gen_alg1 = torch.Generator().manual_seed(int(config.seed) + 1)
        if links is None:
            links = (
                SimulatedLink(config.bandwidth, config.delay, config.jitter_std, seed=config.seed + 2),
                SimulatedLink(config.bandwidth, config.delay, config.jitter_std, seed=config.seed + 3),
            )
        self.up, self.down = links
        self.interval, self.q = config.resolved_interval() if config.networked else (math.inf, 1)
        # m-bar of eq. (16): at most one sample per tau can join during the q-interval look-ahead
        self.m_growth = config.m_growth if config.m_growth is not None else int(
            math.ceil(max(config.period, self.q * self.interval) / config.tau - 1e-9)
            if math.isfinite(self.interval) else math.ceil(config.period / config.tau - 1e-9))
        self.threshold = theorem2_threshold(config.m_bar, self.m_growth) if config.networked else math.inf
        if config.networked and config.stop_rule == "theorem2" and self.threshold <= 0:
            raise ValueError(
                f"m_bar ({config.m_bar:g}) must exceed 2 * m_growth ({self.m_growth}) for Theorem 2's stopping rule; "
                "raise m_bar, pass a smaller m_growth, or use stop_rule='none'"
            )
        self.n_samples = 0  # samples accepted into the data set (ids 0..n_samples-1)
        self.n_refused = 0  # samples offered after learning stopped
        self.learning = True
        self.stop_time: float | None = None
        self.stop_reason = ""
        self._stop_at: float = math.inf
        self._next_boundary = 0.0 if config.networked else math.inf
        self._j = 0
        self._retain: set[int] | None = None  # A-hat for the current interval (None: keep all)
        self._retain_for: int = -1
        self._parked = SampleBuffer()  # cloud-side samples whose leaf is not in the cloud
        self._staged: list[Message] = []  # delivered downloads waiting for their interval
        self.stats = _Stats()

    # ------------------------------------------------------------------ prediction
    @property
    def events(self) -> int:
        """Counter bumped whenever stored data changes place (observe, boundary, delivery)."""
        return self.stats.events

    @property
    def last_missing(self) -> list[int]:
        """Active leaves (omega_l(x) > 0) that were not locally available at the last :meth:`predict`."""
        return self.stats.last_missing

    def _check_x(self, x: Tensor, name: str = "x") -> tuple[Tensor, list[float]]:
        if not isinstance(x, Tensor) or x.shape != (self.d,):
            raise ValueError(f"{name} must be a tensor of shape [{self.d}], got {getattr(x, 'shape', type(x))}")
        xl = x.tolist()
        if not all(map(math.isfinite, xl)):
            raise ValueError(f"{name} must be finite (no NaN/inf)")
        return x.to(self.dtype), xl

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Local prediction eq. (13) with the resident leaves: ``x [d] -> mean [p], var []``.

        ``self.last_missing`` lists active leaves (omega_l(x) > 0) that were not available.
        """
        x, xl = self._check_x(x)
        w = self.tree.weights(xl)
        mean, var, missing = aggregate(x, w, self.local.resident, self.hyp, self.p)
        self.stats.last_missing = missing
        self.stats.predictions += 1
        if missing:
            self.stats.misses += 1
        return mean, var

    def all_leaves(self) -> dict[int, LeafGP]:
        """Every leaf wherever it is (local, cloud, in transit): the full tree of eq. (8)."""
        out: dict[int, LeafGP] = {}
        out.update(self.remote.leaves)
        for m in self._staged:
            out.update(m.leaves)
        for link in (self.up, self.down):
            for m in link.in_transit():
                out.update(m.leaves)
        out.update(self.local.resident)
        return out

    def predict_full(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Full-tree prediction eq. (8) (oracle of Theorem 1): ``x [d] -> mean [p], var []``."""
        x, xl = self._check_x(x)
        mean, var, _ = aggregate(x, self.tree.weights(xl), self.all_leaves(), self.hyp, self.p)
        return mean, var

    def eta(self, X: Tensor, leaves: dict[int, LeafGP] | None = None, L_f: Tensor | float = 0.0) -> Tensor:
        """Error bound eqs. (10)-(12) per output at ``X [m, d]`` -> ``[m, p]`` (full tree by default).

        ``eta = sqrt(beta) sum_l omega_l s~^2 / s_l + gamma`` with
        ``gamma = sum_l omega_l s~^2 / s_l^2 (L_mu_l rho + sqrt(beta) w_sigma_l(rho)) + L_f rho``;
        ``L_mu_l = ||alpha_l||_1 L_k`` and the modulus of continuity of the posterior std
        ``w_sigma_l(rho) = sqrt(2 rho L_k (1 + n_l sigma_f^2 / sigma_y^2))`` (Lederer et al. 2019, the
        paper's ref. [9]). Lemma 1 holds for every rho; over the grid ``cfg.rho_grid`` each bound is
        taken with ``delta / len(grid)`` (union bound), so their pointwise minimum holds with
        probability ``1 - delta``.
        """
        leaves = self.all_leaves() if leaves is None else leaves
        Xd = X.to(self.dtype)
        _, s2, sd, _ = aggregate_batch(Xd, self.tree, leaves, self.hyp, self.p)
        rhos = torch.tensor(self.cfg.rho_grid, dtype=self.dtype)  # [G]
        G = rhos.shape[0]
        n_leaves = len(self.tree.leaf_ids())
        beta = torch.tensor(
            [beta_eq11(self.d, n_leaves, self.cfg.domain_width, self.cfg.delta / G, float(r)) for r in rhos], dtype=self.dtype
        )  # [G]
        sb = beta.sqrt()
        ids, W = self.tree.weights_batch(Xd)
        Lk = self.hyp.kernel_lipschitz
        lip_term = torch.zeros(X.shape[0], self.p, dtype=self.dtype)  # sum_l frac_l L_mu_l
        sig_term = torch.zeros(X.shape[0], dtype=self.dtype)  # sum_l frac_l sqrt(2 L_k (1 + n s_f^2 / s_y^2))
        for c, lid in enumerate(ids):
            leaf = leaves.get(lid)
            w = W[:, c]
            if leaf is None or leaf.n == 0 or not bool((w > 0).any()):
                continue
            _, var_l = leaf.predict(Xd, self.hyp)
            frac = w * s2 / var_l
            lip_term += frac.unsqueeze(-1) * leaf.mean_lipschitz(self.hyp)
            sig_term += frac * math.sqrt(2 * Lk * (1 + leaf.n * self.hyp.signal_std**2 / self.hyp.noise_std**2))
        L_f_t = torch.as_tensor(L_f, dtype=self.dtype)
        # [G, m, p]
        eta = (
            sb.view(G, 1, 1) * sd.view(1, -1, 1)
            + lip_term.unsqueeze(0) * rhos.view(G, 1, 1)
            + (sb * rhos.sqrt()).view(G, 1, 1) * sig_term.view(1, -1, 1)
            + L_f_t * rhos.view(G, 1, 1)
        )
        return eta.min(0).values

    def mean_lipschitz(self, X: Tensor) -> float:
        """L_mu-tilde for condition (21).

        ``lipschitz_mu="bound"``: max over leaves of ``||(||alpha_l,i||_1 L_k)_i||_2`` (a certificate
        for each mu_l, as in the paper's proof). ``"empirical"``: the largest spectral norm of the
        Jacobian of the leaf means mu_l active at the points ``X [m, d]`` (autograd; an estimate of
        the same per-leaf constants, evaluated where they matter -- along the reference).
        """
        leaves = self.all_leaves()
        if self.lipschitz_mu == "bound":
            vals = [float(l.mean_lipschitz(self.hyp).norm()) for l in leaves.values() if l.n > 0]
            return max(vals) if vals else 0.0
        ids, W = self.tree.weights_batch(X.to(self.dtype))
        best = 0.0
        for c, lid in enumerate(ids):
            leaf = leaves.get(lid)
            sel = W[:, c] > 0
            if leaf is None or leaf.n == 0 or not bool(sel.any()):
                continue
            Xg = X.to(self.dtype)[sel].detach().clone().requires_grad_(True)
            mean, _ = leaf.predict(Xg, self.hyp)
            rows = []
            for i in range(self.p):
                (g,) = torch.autograd.grad(mean[:, i].sum(), Xg, retain_graph=i + 1 < self.p)
                rows.append(g)
            J = torch.stack(rows, 1)  # [m, p, d]
            best = max(best, float(torch.linalg.matrix_norm(J, 2).max()))
        return best

    def theta_along(self, ts: Tensor, xr: Tensor) -> Tensor:
        """theta(kappa) at the window points ``xr [J, d]``, eq. (22), with a running max of ||eta||.

        Updates ``bound.L_mu`` from :meth:`mean_lipschitz` first (unless ``lipschitz_mu="fixed"``);
        ``inf`` when condition (21) fails.
        """
        if self.bound is None:
            return torch.full((ts.shape[0],), self.theta_const, dtype=self.dtype)
        if self.lipschitz_mu != "fixed":
            self.bound.L_mu = self.mean_lipschitz(xr)
        c = self.bound.factor
        self.stats.theorem3.append({"t1": float(ts[0]), "L_mu": self.bound.L_mu, "L_f": self.bound.L_f,
                                    "condition_21": self.bound.condition_21, "factor": c})
        if not math.isfinite(c):
            return torch.full((ts.shape[0],), math.inf, dtype=self.dtype)
        eta = self.eta(xr, L_f=self.bound.L_f).norm(dim=-1)
        th = c * torch.cummax(eta, 0).values
        self.stats.theorem3[-1]["theta_max"] = float(th.max())
        return th

    # ------------------------------------------------------------------ learning
    def observe(self, x: Tensor, y: Tensor, t: float) -> bool:
        """Algorithm 3, lines 3-4: add ``(x [d], y [p])`` measured at time ``t`` if learning is on.

        Returns True if the sample joined the data set. Bad input raises ValueError, model unchanged.
        """
        x, xl = self._check_x(x)
        if not isinstance(y, Tensor) or y.shape != (self.p,):
            raise ValueError(f"y must be a tensor of shape [{self.p}], got {getattr(y, 'shape', type(y))}")
        if not bool(torch.isfinite(y).all()):
            raise ValueError("y must be finite (no NaN/inf)")
        if not math.isfinite(t):
            raise ValueError(f"t must be a finite time in seconds, got {t}")
        y = y.to(self.dtype)
        if self.learning and t > self._stop_at + 1e-12:
            self._stop(self._stop_at, "theorem2")
        if not self.learning:
            self.n_refused += 1
            return False
        try:
            self.local.require(1)
        except MemoryBudgetError:
            self._stop(t, "forced (budget)")
            self.n_refused += 1
            return False
        t0 = time.perf_counter()
        lid = self.tree.route_sample(xl, self._gen_route)
        sid = self.n_samples
        leaf = self.local.resident.get(lid)
        if leaf is None:
            self.local.pending.append(x, y, sid, lid)
        else:
            self._insert(self.local.resident, lid, x, y, sid)
        self.n_samples += 1
        self.stats.events += 1
        self.stats.update_s.append(time.perf_counter() - t0)
        return True

    def _insert(self, where: dict[int, LeafGP], lid: int, x: Tensor, y: Tensor, sid: int) -> None:
        """Add one sample to leaf ``lid`` of ``where`` (re-routing below it if it has been split)."""
        while not self.tree.is_leaf(lid):
            i = lid
            pr = self.tree.p_right(i, float(x[self.tree.dim[i]]))
            u = float(torch.rand((), generator=self._gen_route, dtype=torch.float64))
            lid = self.tree.right[i] if u < pr else self.tree.left[i]
        leaf = where[lid]
        leaf.add(x, y, sid, self.hyp)
        while leaf.n >= self.cfg.n_bar:
            left, right, lleaf, rleaf = self.tree.split(lid, leaf, self.hyp, self._gen_route)
            del where[lid]
            where[left] = lleaf
            where[right] = rleaf
            lid, leaf = (left, lleaf) if lleaf.n >= rleaf.n else (right, rleaf)

    def _stop(self, t: float, reason: str) -> None:
        if self.learning:
            self.learning = False
            self.stop_time = t
            self.stop_reason = reason

    # ------------------------------------------------------------------ schedule
    def tick(self, t: float) -> None:
        """Advance the network schedule to time ``t`` (Algorithms 2 and 3). Call every control step."""
        if not self.cfg.networked:
            return
        # deliveries (downloads first: they were sent earlier than any upload delivered now)
        for msg in self.down.poll(t):
            self._local_receive(msg)
            self.stats.events += 1
        for msg in self.up.poll(t):
            self._cloud_receive(msg, msg.arrives_at)
            self.stats.events += 1
        while t >= self._next_boundary - 1e-12:
            self._boundary(self._next_boundary)
            self._next_boundary += self.interval
            self.stats.events += 1

    def _local_receive(self, msg: Message) -> None:
        self._staged.append(msg)  # memory stays reserved; usable from the next boundary on (Fig. 3)
        self._retain = set(msg.meta["retain"])  # type: ignore[arg-type]
        self._retain_for = int(msg.meta["interval"])  # type: ignore[arg-type]
        if float(msg.arrives_at) > float(msg.meta["needed_at"]) + 1e-9:  # type: ignore[arg-type]
            self.stats.late_downloads += 1

    def _kept(self, lid: int, j: int) -> bool:
        """True if leaf ``lid`` stays local in W_j: it or an ancestor is in the retain set A-hat_j."""
        if self._retain is None or self._retain_for != j:
            return True  # no plan for this interval (first interval or a late download): keep all
        i = lid
        while i >= 0:
            if i in self._retain:
                return True
            i = self.tree.parent[i]
        return False

    def _boundary(self, tb: float) -> None:
        """Local side at t_j = j Delta_T (Algorithm 3 lines 5-9) and the stopping rule (Theorem 2)."""
        j = self._j
        if j > 0:
            size = self.local.resident_samples + len(self.local.pending)  # |D_{j-1}| incl. new data
            self.stats.intervals.append({"j": j - 1, "t_end": tb, "size": size, "used": self.local.used})
            if self.cfg.stop_rule == "theorem2" and self.learning and self._stop_at == math.inf and size > self.threshold:
                self._stop_at = tb + self.q * self.interval  # iota = j + q
        # upload first (below), then promote the leaves downloaded for W_j
        staged, self._staged = self._staged, []
        # loose samples into leaves that are resident now
        pend = self.local.pending
        keep = SampleBuffer()
        for x, y, sid, lid in zip(pend.X, pend.Y, pend.ids, pend.leaf):
            tgt = self._descend(lid, x)
            if tgt in self.local.resident:
                self._insert(self.local.resident, tgt, x, y, sid)
            else:
                keep.append(x, y, sid, tgt)
        self.local.pending = keep
        # upload what A-hat_j does not need, plus the loose samples
        out = {lid: leaf for lid, leaf in self.local.resident.items() if not self._kept(lid, j)}
        for lid in out:
            del self.local.resident[lid]
        msg = Message("upload", out, self.local.pending, meta={"interval": j})
        self.local.pending = SampleBuffer()
        self.local.outgoing += msg.num_samples
        self.stats.uploaded_samples += msg.num_samples
        self.up.send(msg, tb)
        for m in staged:
            self.local.reserved -= m.num_samples
            self.local.resident.update(m.leaves)
        self._j = j + 1

    def _cloud_receive(self, msg: Message, t: float) -> None:
        """Cloud side (Algorithm 2 lines 4-7): store the upload, plan W_{j+1}, send D_{j+1}."""
        self.local.outgoing -= msg.num_samples
        self.remote.leaves.update(msg.leaves)
        loose = SampleBuffer()
        for src in (self._parked, msg.samples):
            for x, y, sid, lid in zip(src.X, src.Y, src.ids, src.leaf):
                loose.append(x, y, sid, lid)
        self._parked = SampleBuffer()
        for x, y, sid, lid in zip(loose.X, loose.Y, loose.ids, loose.leaf):
            tgt = lid
            if self.tree.is_leaf(tgt) and tgt not in self.remote.leaves:
                self._parked.append(x, y, sid, lid)
                continue
            if not self.tree.is_leaf(tgt):
                # leaf split since routing: descend by sampling; park if the branch is not here
                tgt = self._descend(tgt, x)
                if tgt not in self.remote.leaves:
                    self._parked.append(x, y, sid, tgt)
                    continue
            self._insert(self.remote.leaves, tgt, x, y, sid)
        j_next = int(msg.meta["interval"]) + 1
        t1 = j_next * self.interval
        assert self.reference is not None
        a_hat, _ = active_models(
            self.tree, self.reference, t1, t1 + self.interval, self.cfg.dt, self.cfg.n_s,
            self.theta_along, self.cfg.zeta, self.L_ref, self._gen_alg1, self.dtype,
        )
        fetch = sorted(l for l in a_hat if l in self.remote.leaves)
        free = self.local.free()
        send: dict[int, LeafGP] = {}
        for lid in sorted(fetch, key=lambda l: self.remote.leaves[l].n):
            n = self.remote.leaves[lid].n
            if n <= free:
                send[lid] = self.remote.leaves.pop(lid)
                free -= n
            else:
                self.stats.download_shortfall += 1
        dmsg = Message("download", send, SampleBuffer(), meta={"retain": sorted(a_hat), "interval": j_next, "needed_at": t1})
        self.local.reserved += dmsg.num_samples
        self.stats.downloaded_samples += dmsg.num_samples
        self.down.send(dmsg, t)

    def _descend(self, i: int, x: Tensor) -> int:
        while not self.tree.is_leaf(i):
            pr = self.tree.p_right(i, float(x[self.tree.dim[i]]))
            u = float(torch.rand((), generator=self._gen_route, dtype=torch.float64))
            i = self.tree.right[i] if u < pr else self.tree.left[i]
        return i

    # ------------------------------------------------------------------ accounting
    def sample_locations(self) -> dict[str, list[int]]:
        """Sample ids per location: ``local`` (resident + pending), ``remote`` (+ parked), ``transit``."""
        loc: list[int] = list(self.local.pending.ids)
        for leaf in self.local.resident.values():
            loc.extend(int(i) for i in leaf.ids[: leaf.n])
        for m in self._staged:
            loc.extend(m.sample_ids())
        rem: list[int] = list(self._parked.ids)
        for leaf in self.remote.leaves.values():
            rem.extend(int(i) for i in leaf.ids[: leaf.n])
        tr: list[int] = []
        for link in (self.up, self.down):
            for m in link.in_transit():
                tr.extend(m.sample_ids())
        return {"local": loc, "remote": rem, "transit": tr}

    def update_ms_mean(self) -> float:
        """Mean wall time of :meth:`observe` in ms (LoG-GP update, paper: 0.3 ms)."""
        u = self.stats.update_s
        return 1e3 * sum(u) / len(u) if u else float("nan")

    # ------------------------------------------------------------------ persistence
    def get_extra_state(self) -> dict[str, object]:
        leaves = self.all_leaves()
        where = {}
        for lid in leaves:
            where[lid] = 0 if lid in self.local.resident else 1
        state: dict[str, object] = {"tree": self.tree.to_dict(), "n_samples": torch.tensor(self.n_samples)}
        state["leaf_ids"] = torch.tensor(sorted(leaves), dtype=torch.int64)
        state["leaf_local"] = torch.tensor([where[l] == 0 for l in sorted(leaves)], dtype=torch.bool)
        for lid in sorted(leaves):
            for k, v in leaves[lid].to_dict().items():
                state[f"leaf{lid}_{k}"] = v
        return state

    def set_extra_state(self, state: dict[str, object]) -> None:
        tree = TreeStructure.from_dict(state["tree"])  # type: ignore[arg-type]
        resident: dict[int, LeafGP] = {}
        remote: dict[int, LeafGP] = {}
        for lid, is_local in zip(state["leaf_ids"].tolist(), state["leaf_local"].tolist()):  # type: ignore[union-attr]
            data = {k: state[f"leaf{lid}_{k}"] for k in ("X", "Y", "ids")}
            leaf = LeafGP.from_dict(data, self.cfg.n_bar, self.hyp)  # type: ignore[arg-type]
            (resident if is_local else remote)[lid] = leaf
        self.tree = tree
        self.local.resident = resident
        self.remote.leaves = remote
        self.n_samples = int(state["n_samples"])  # type: ignore[arg-type]
