"""Networked online learning with a LoG-GP (paper 3 Sec. III-C/D, Algorithms 1-3, Lemma 2, Theorem 2).

:class:`NetworkedLoGGP` is the whole system of Fig. 1: the local side predicts with the leaves it
holds (eq. (13)) and updates them with streaming data; the cloud keeps every other leaf, runs
Algorithm 1 to find the leaves needed in the next interval, and both sides follow the
double-buffered schedule of Fig. 3 / Algorithms 2-3 over a :class:`~rehyb_torch.networked.store.Transport`.

Schedule (intervals ``W_j = [j dT, (j+1) dT)``):

* boundary ``t_j`` (local, Algorithm 3 lines 5-9): downloaded leaves have become resident on
  arrival; loose samples are inserted into resident leaves; every resident leaf that is neither
  in the retain set ``A-hat_j`` (sent with the download) nor below one of its leaves (split since),
  plus the remaining loose samples, is uploaded; it stays in local memory (the outbox) until the
  cloud acknowledges it.
* upload delivered (cloud, Algorithm 2 lines 4-7): unless its id was applied before, the cloud
  inserts the data, runs Algorithm 1 for ``W_{j+1}``, moves the leaves of ``A-hat_{j+1}`` it holds
  into its outbox (memory for them is reserved locally), commits all of it to its store, and only
  then acknowledges the upload and sends the download with the retain set ``A-hat_{j+1}``.

Exactly-once (write-before-change): every data message is kept by its sender until acknowledged,
resent after a timeout with exponential backoff, and de-duplicated by id at the receiver; links
carry copies. Each sample has exactly one owner (local memory, the cloud, or a message neither
applied nor received) at all times; :meth:`NetworkedLoGGP.check_invariants` verifies it live.
While a transfer is overdue, learning is suspended (Lemma 2's premise fails) and resumes when the
link recovers. Difference to the paper's literal scheme, on purpose: a leaf needed in two
consecutive intervals stays local instead of making a round trip, so no stale copy is ever used.

Learning stops by Theorem 2 (eq. (16)): once ``|D_j| > (M_bar - 2 m_bar) / 2`` at the end of an
interval, learning continues for ``q`` more intervals (one period) and then stops. If a sample
does not fit into the hard budget M_bar, learning stops at once (``forced_stop``) and the sample
is not taken; nothing stored is ever dropped.

Shortcut of the simulation (documented in docs/networked.md): the tree *structure* (a few floats
per node) is shared by both sides instantly, and the cloud evaluates eta along the reference with
all leaves (a real local system would report the few numbers of its resident leaves).
"""

from __future__ import annotations

import copy
import hashlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from rehyb_torch.gp import bounds as gp_bounds
from rehyb_torch.loggp.leaf import GPHyper, LeafGP, aggregate, aggregate_batch
from rehyb_torch.loggp.tree import TreeStructure
from rehyb_torch.networked.bounds import (
    TrackingErrorBound,
    ball_radius,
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
    TransportError,
)
from rehyb_torch.threads import scoped

__all__ = ["InvariantError", "NetworkConfig", "NetworkedLoGGP", "active_models"]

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
    ``"theorem2"`` or ``"none"``; ``delta``, the grid ``rho_grid`` and ``domain_width`` of eqs. (10)-(12);
    ``ack_timeout`` [s] before an unacknowledged transfer is resent (default 2 Delta_T: Lemma 2 lets
    a transfer finish within Delta_T, one more covers the reply queued behind a download), doubled per retry up to ``max_backoff`` times; ``max_time_step``
    [s] the largest accepted step between two :meth:`NetworkedLoGGP.tick` calls;
    ``check_invariants`` checks memory and exactly-once live at every step.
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
    ack_timeout: float | None = None
    max_backoff: float = 4.0
    max_time_step: float = 1.0
    check_invariants: bool = True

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
        if self.ack_timeout is not None and not (self.ack_timeout > 0 and math.isfinite(self.ack_timeout)):
            raise ValueError(f"ack_timeout must be finite and > 0 s, got {self.ack_timeout}")
        if not (self.max_backoff >= 1 and math.isfinite(self.max_backoff)):
            raise ValueError(f"max_backoff must be finite and >= 1, got {self.max_backoff}")
        if not (self.max_time_step > 0 and math.isfinite(self.max_time_step)):
            raise ValueError(f"max_time_step must be finite and > 0 s, got {self.max_time_step}")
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
        remote: the cloud's store; default an in-process :class:`RemoteStore`
            (:class:`rehyb_torch.networked.remote.ZmqRemoteStore` persists it in a server process).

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
        remote: RemoteStore | None = None,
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
        if lipschitz_mu not in ("bound", "rkhs", "empirical", "fixed"):
            raise ValueError(f"lipschitz_mu must be 'bound', 'rkhs', 'empirical' or 'fixed', got {lipschitz_mu!r}")
        self.lipschitz_mu = lipschitz_mu
        self.dtype = dtype
        self.register_buffer("_device_probe", torch.zeros((), dtype=dtype))
        self.tree = TreeStructure(overlap_ratio=config.overlap_ratio)
        self.local = LocalStore(config.m_bar)
        self.remote = remote if remote is not None else RemoteStore()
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
        self._retain_plans: dict[int, set[int]] = {}  # interval j -> A-hat_j received with its download
        self._parked = SampleBuffer()  # cloud-side samples whose leaf is not in the cloud
        self._staged: list[Message] = []  # delivered downloads waiting for their interval
        self._t_last = 0.0  # last tick (the schedule starts at 0 s)
        self._t_obs = -math.inf
        self._up_seq = 0  # upload message ids
        self._down_seq = 0  # download message ids
        self._up_retry: dict[int, list[float]] = {}  # upload id -> [deadline, attempts]
        self._down_retry: dict[int, list[float]] = {}
        self._cloud_outbox: dict[int, Message] = {}  # downloads kept by the cloud until acknowledged
        self._cloud_applied: set[int] = set()  # upload ids applied (de-duplication)
        self._seen_down: set[int] = set()  # download ids received (de-duplication)
        self.counters: dict[str, int] = {k: 0 for k in ("timeouts", "retransmissions", "send_errors", "poll_errors", "commit_errors",
                                                        "duplicates_ignored", "acks_sent", "refused_link",
                                                        "invariant_checks")}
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

    @scoped(0)  # per-sample leaf ops (n_bar x n_bar triangular solves): one thread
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
        paper's ref. [9]); beta, L_k, L_mu_l and w_sigma_l are those of :mod:`rehyb_torch.gp.bounds`.
        Lemma 1 holds for every rho; over the grid ``cfg.rho_grid`` each bound is taken with
        ``delta / len(grid)`` (union bound), so their pointwise minimum holds with probability ``1 - delta``.
        """
        leaves = self.all_leaves() if leaves is None else leaves
        Xd = X.to(self.dtype)
        _, s2, sd, _ = aggregate_batch(Xd, self.tree, leaves, self.hyp, self.p)
        rhos = torch.tensor(self.cfg.rho_grid, dtype=self.dtype)  # [G]
        G = rhos.shape[0]
        n_leaves = len(self.tree.leaf_ids())
        beta = torch.tensor(
            [gp_bounds.beta(self.d, self.cfg.domain_width, float(r), self.cfg.delta / G, n_leaves) for r in rhos], dtype=self.dtype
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
            # w_sigma_l at rho = 1; the sqrt(rho) factor is applied per grid point below
            sig_term += frac * gp_bounds.std_modulus(1.0, Lk, leaf.n, 1.0 / self.hyp.noise_std**2, self.hyp.signal_std**2)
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
        for each mu_l, as in the paper's proof). ``"rkhs"``: max over leaves of the tighter certificate
        ``||(sqrt(alpha_i^T K alpha_i) sigma_f / l_min)_i||_2`` (RKHS norm of mu_l times the norm of the
        kernel's directional derivative); both certify each leaf mean, not the gated aggregate of eq. (8)
        (see :func:`rehyb_torch.networked.bounds.certified_mean_lipschitz`). ``"empirical"``: the largest spectral norm of the
        Jacobian of the leaf means mu_l active at the points ``X [m, d]`` (autograd; an estimate of
        the same per-leaf constants, evaluated where they matter -- along the reference).
        """
        leaves = self.all_leaves()
        if self.lipschitz_mu == "rkhs":
            sf, lmin = self.hyp.signal_std, min(self.hyp.lengthscale)
            vals = []
            for l in leaves.values():
                if l.n > 0:
                    a = l.alpha()
                    K = self.hyp.kernel(l.X[: l.n], l.X[: l.n])
                    vals.append(float(((a * (K @ a)).sum(0).clamp_min(0).sqrt() * sf / lmin).norm()))
            return max(vals) if vals else 0.0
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

    # ------------------------------------------------------------------ time inputs
    def _check_time(self, t: object, name: str) -> float:
        if isinstance(t, Tensor) and t.numel() == 1:
            t = float(t)
        if isinstance(t, bool) or not isinstance(t, (int, float)):
            raise ValueError(f"{name} must be a real number of seconds, got {type(t).__name__}")  # noqa: TRY004 (bad input is a ValueError here)
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"{name} must be a finite time in seconds, got {t}")
        return t

    # ------------------------------------------------------------------ learning
    @property
    def suspended(self) -> bool:
        """True while a transfer is overdue or could not be sent: learning pauses (no data is dropped)."""
        return any(a > 0 for _, a in self._up_retry.values()) or any(a > 0 for _, a in self._down_retry.values())

    @scoped(0)  # per-sample leaf ops (n_bar x n_bar triangular solves): one thread
    def observe(self, x: Tensor, y: Tensor, t: float) -> bool:
        """Algorithm 3, lines 3-4: add ``(x [d], y [p])`` measured at time ``t`` if learning is on.

        Returns True if the sample joined the data set. Learning is refused (False, counted) after
        Theorem 2's stop, when the sample does not fit into M_bar, and while the link is degraded
        (an acknowledgement is overdue: Lemma 2's transfer assumption does not hold, so Theorem 2's
        memory guarantee cannot be given; learning resumes once every transfer is acknowledged).
        ``t`` must be finite, non-decreasing and (networked) within ``max_time_step`` of the last :meth:`tick`.
        Bad input raises ValueError, model unchanged.
        """
        x, xl = self._check_x(x)
        if not isinstance(y, Tensor) or y.shape != (self.p,):
            raise ValueError(f"y must be a tensor of shape [{self.p}], got {getattr(y, 'shape', type(y))}")
        if not bool(torch.isfinite(y).all()):
            raise ValueError("y must be finite (no NaN/inf)")
        t = self._check_time(t, "t")
        if t < self._t_obs:
            raise ValueError(f"t must be non-decreasing: observe(t={t}) after observe(t={self._t_obs})")
        if self.cfg.networked and abs(t - self._t_last) > self.cfg.max_time_step:
            raise ValueError(f"t={t} is more than max_time_step={self.cfg.max_time_step} s from the last tick "
                             f"({self._t_last}); call tick(t) first")
        self._t_obs = t
        y = y.to(self.dtype)
        if self.learning and t > self._stop_at + 1e-12:
            self._stop(self._stop_at, "theorem2")
        if not self.learning:
            self.n_refused += 1
            return False
        if self.suspended:
            self.n_refused += 1
            self.counters["refused_link"] += 1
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
        if self.cfg.check_invariants:
            self.check_invariants(full=False)
        return True

    def _insert(self, where: dict[int, LeafGP], lid: int, x: Tensor, y: Tensor, sid: int) -> None:
        """Add one sample to leaf ``lid`` of ``where`` (re-routing below it if it has been split)."""
        lid = self._descend(lid, x)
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
    @scoped(0)  # Algorithm 1 planning, batched over n_s samples per ball: too small to gain from a second thread (measured 1.07-1.16x slower idle)
    def tick(self, t: float) -> dict[str, object]:
        """Advance the network schedule to time ``t`` (Algorithms 2 and 3). Call every control step.

        ``t`` must be finite, non-decreasing and at most ``cfg.max_time_step`` after the previous
        tick (the schedule starts at 0 s). Returns the step info: ``link_ok`` (False while a
        transfer is overdue), ``learning``, ``suspended``, ``moved`` (data changed place) and the
        failure counters (``timeouts``, ``retransmissions``, ``send_errors``, ``commit_errors``,
        ``duplicates_ignored``). With ``cfg.check_invariants`` the live invariants (local memory
        <= M_bar, every sample exactly once across local + remote + in flight) are checked.
        """
        t = self._check_time(t, "t")
        if t < self._t_last:
            raise ValueError(f"t must be non-decreasing (clock ran backwards): tick(t={t}) after tick(t={self._t_last})")
        if t - self._t_last > self.cfg.max_time_step:
            raise ValueError(f"tick step {t - self._t_last:g} s exceeds max_time_step={self.cfg.max_time_step} s "
                             f"(last tick at {self._t_last}); call tick at least every max_time_step seconds")
        self._t_last = t
        ev0 = self.stats.events
        if self.cfg.networked:
            for _ in range(4):  # replies to what was delivered in this tick may be due in this tick, too
                got = 0
                for msg in self._poll(self.down, t):
                    self._local_receive(msg, t)
                    self._link_alive(self._up_retry, t)
                    got += 1
                for msg in self._poll(self.up, t):
                    self._cloud_receive(msg, min(t, float(msg.arrives_at)) if math.isfinite(msg.arrives_at) else t)
                    self._link_alive(self._down_retry, t)
                    got += 1
                if not got:
                    break
            while t >= self._next_boundary - 1e-12:
                self._boundary(self._next_boundary)
                self._next_boundary += self.interval
                self.stats.events += 1
            self._retransmit(t)
        moved = self.stats.events != ev0
        if self.cfg.check_invariants and moved:
            self.check_invariants(full=True)
        elif self.cfg.check_invariants:
            self._check_memory()
        info: dict[str, object] = {"link_ok": not self.suspended, "learning": self.learning,
                                   "suspended": self.suspended, "moved": moved}
        info.update(self.counters)
        return info

    # ---- reliable transfer: every data message is kept by its sender until acknowledged
    def _rto(self, attempts: int) -> float:
        base = self.cfg.ack_timeout if self.cfg.ack_timeout is not None else 2.0 * self.interval
        return base * min(2.0**attempts, self.cfg.max_backoff)

    def _xmit(self, link: Transport, msg: Message, now: float, retry: dict[int, list[float]]) -> None:
        attempts = int(retry[msg.msg_id][1]) if msg.msg_id in retry else 0
        try:
            link.send(msg, now)
        except TransportError:
            self.counters["send_errors"] += 1
            attempts += 1  # a failed send counts as a failure at once (link degraded)
        retry[msg.msg_id] = [now + self._rto(attempts), attempts]

    def _poll(self, link: Transport, t: float) -> list[Message]:
        try:
            return link.poll(t)
        except TransportError:
            self.counters["poll_errors"] += 1
            return []

    @staticmethod
    def _link_alive(retry: dict[int, list[float]], t: float) -> None:
        """A message came through: resend what is backing off now instead of after its backoff."""
        for v in retry.values():
            if v[1] > 0 and v[0] > t:
                v[0] = t
                v.append(1.0)  # marks an early resend (not a timeout)

    def _send_ack(self, link: Transport, ids: list[int], now: float) -> None:
        try:
            link.send(Message("ack", {}, SampleBuffer(), meta={"acks": list(ids)}), now)
            self.counters["acks_sent"] += 1
        except TransportError:
            self.counters["send_errors"] += 1  # the peer retransmits; we re-acknowledge then

    def _retransmit(self, t: float) -> None:
        for box, retry, link in ((self.local.outbox, self._up_retry, self.up), (self._cloud_outbox, self._down_retry, self.down)):
            for mid in sorted(retry):
                deadline, attempts = retry[mid][0], retry[mid][1]
                if t >= deadline - 1e-12:
                    if len(retry[mid]) < 3:
                        self.counters["timeouts"] += 1
                    self.counters["retransmissions"] += 1
                    retry[mid] = [deadline, attempts + 1]
                    self._xmit(link, box[mid], t, retry)

    def _local_receive(self, msg: Message, t: float) -> None:
        if msg.kind == "ack":
            for mid in msg.meta["acks"]:  # type: ignore[union-attr]
                if self.local.outbox.pop(int(mid), None) is not None:
                    self._up_retry.pop(int(mid), None)
                    self.stats.events += 1
                else:
                    self.counters["duplicates_ignored"] += 1
            return
        if msg.kind != "download":
            raise ValueError(f"unexpected message kind {msg.kind!r} on the downlink")
        self._send_ack(self.up, [msg.msg_id], t)
        if msg.msg_id in self._seen_down:
            self.counters["duplicates_ignored"] += 1
            return
        self._seen_down.add(msg.msg_id)
        self._staged.append(self._in_dtype(msg))  # memory stays reserved; usable from the next boundary on (Fig. 3)
        self._retain_plans[int(msg.meta["interval"])] = set(msg.meta["retain"])  # type: ignore[arg-type]
        if float(msg.arrives_at) > float(msg.meta["needed_at"]) + 1e-9:  # type: ignore[arg-type]
            self.stats.late_downloads += 1
        self.stats.events += 1

    def _kept(self, lid: int, j: int) -> bool:
        """True if leaf ``lid`` stays local in W_j: it or an ancestor is in the retain set A-hat_j."""
        plan = self._retain_plans.get(j)  # None for the first interval or after a late or lost download: keep all
        return plan is None or self.tree.is_descendant(lid, plan)

    def _boundary(self, tb: float) -> None:
        """Local side at t_j = j Delta_T (Algorithm 3 lines 5-9) and the stopping rule (Theorem 2)."""
        j = self._j
        if j > 0:
            size = self.local.resident_samples + len(self.local.pending)  # |D_{j-1}| incl. new data
            self.stats.intervals.append({"j": j - 1, "t_end": tb, "size": size, "used": self.local.used})
            if self.cfg.stop_rule == "theorem2" and self.learning and self._stop_at == math.inf and size > self.threshold:
                self._stop_at = tb + self.q * self.interval  # iota = j + q
        staged, self._staged = self._staged, []
        pend = self.local.pending
        keep = SampleBuffer()
        for x, y, sid, lid in zip(pend.X, pend.Y, pend.ids, pend.leaf):
            tgt = self._descend(lid, x)
            if tgt in self.local.resident:
                self._insert(self.local.resident, tgt, x, y, sid)
            else:
                keep.append(x, y, sid, tgt)
        self.local.pending = keep
        out = {lid: leaf for lid, leaf in self.local.resident.items() if not self._kept(lid, j)}
        for lid in out:
            del self.local.resident[lid]
        msg = Message("upload", out, self.local.pending, meta={"interval": j}, msg_id=self._up_seq)
        self._up_seq += 1
        self.local.pending = SampleBuffer()
        self.local.outbox[msg.msg_id] = msg  # stays in local memory until acknowledged
        self.stats.uploaded_samples += msg.num_samples
        self._xmit(self.up, msg, tb, self._up_retry)
        for m in staged:
            self.local.reserved_by.pop(m.msg_id, None)
            self.local.resident.update(m.leaves)
        for old in [k for k in self._retain_plans if k < j]:
            del self._retain_plans[old]
        self._j = j + 1

    def _cloud_snapshot(self) -> tuple[object, ...]:
        return (copy.deepcopy(self.tree), {k: v.clone() for k, v in self.remote.leaves.items()}, self._parked.copy(),
                self._gen_route.get_state(), self._gen_alg1.get_state(), len(self.stats.theorem3))

    def _cloud_restore(self, snap: tuple[object, ...]) -> None:
        tree, leaves, parked, g1, g2, n3 = snap
        self.tree, self.remote.leaves, self._parked = tree, leaves, parked  # type: ignore[assignment]
        self._gen_route.set_state(g1)  # type: ignore[arg-type]
        self._gen_alg1.set_state(g2)  # type: ignore[arg-type]
        del self.stats.theorem3[n3:]  # type: ignore[misc]

    def cloud_state(self) -> dict[str, object]:
        """The cloud's bookkeeping made durable with every commit (tensor/str/int only)."""
        return {"applied": sorted(self._cloud_applied), "parked": _buf_to_dict(self._parked),
                "outbox": {str(k): _msg_to_dict(m) for k, m in self._cloud_outbox.items()},
                "tree": self.tree.to_dict(), "down_seq": self._down_seq}

    def _cloud_receive(self, msg: Message, t: float) -> None:
        """Cloud side (Algorithm 2 lines 4-7): store the upload, plan W_{j+1}, send D_{j+1}.

        Exactly-once: an upload whose id was applied before is only re-acknowledged. The change
        (inserted data, the download moved out of the store into the outbox) is committed to the
        remote store *before* the acknowledgement is sent; a failed commit is rolled back.
        """
        if msg.kind == "ack":
            for mid in msg.meta["acks"]:  # type: ignore[union-attr]
                mid = int(mid)
                if mid not in self._cloud_outbox:
                    self.counters["duplicates_ignored"] += 1
                    continue
                m = self._cloud_outbox.pop(mid)
                try:
                    self.remote.commit(f"dack{mid}", {}, [], self.cloud_state())
                except TransportError:
                    self._cloud_outbox[mid] = m  # stays until a later acknowledgement commits
                    self.counters["commit_errors"] += 1
                    continue
                self._down_retry.pop(mid, None)
                self.stats.events += 1
            return
        if msg.kind != "upload":
            raise ValueError(f"unexpected message kind {msg.kind!r} on the uplink")
        msg = self._in_dtype(msg)
        if msg.msg_id in self._cloud_applied:
            self.counters["duplicates_ignored"] += 1
            self._send_ack(self.down, [msg.msg_id], t)
            return
        snap = self._cloud_snapshot() if self.remote.can_fail else None
        before = {k: (id(v), v.version) for k, v in self.remote.leaves.items()}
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
                tgt = self._descend(tgt, x)
                if tgt not in self.remote.leaves:
                    self._parked.append(x, y, sid, tgt)
                    continue
            self._insert(self.remote.leaves, tgt, x, y, sid)
        j_next = int(msg.meta["interval"]) + 1  # type: ignore[call-overload]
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
        dmsg = Message("download", send, SampleBuffer(), meta={"retain": sorted(a_hat), "interval": j_next, "needed_at": t1},
                       msg_id=self._down_seq)
        self._down_seq += 1
        self._cloud_applied.add(msg.msg_id)
        self._cloud_outbox[dmsg.msg_id] = dmsg
        upserts = {k: v for k, v in self.remote.leaves.items() if before.get(k) != (id(v), v.version)}
        deletes = sorted(k for k in before if k not in self.remote.leaves)
        try:
            self.remote.commit(f"up{msg.msg_id}", upserts, deletes, self.cloud_state())
        except TransportError:
            self._cloud_applied.discard(msg.msg_id)
            del self._cloud_outbox[dmsg.msg_id]
            self._down_seq -= 1
            assert snap is not None
            self._cloud_restore(snap)
            self.counters["commit_errors"] += 1
            return  # not acknowledged: the local side retransmits
        self.local.reserved_by[dmsg.msg_id] = dmsg.num_samples  # shortcut: the cloud knows local free memory
        self.stats.downloaded_samples += dmsg.num_samples
        self.stats.events += 1
        self._send_ack(self.down, [msg.msg_id], t)
        self._xmit(self.down, dmsg, t, self._down_retry)

    def _descend(self, i: int, x: Tensor) -> int:
        while not self.tree.is_leaf(i):
            pr = self.tree.p_right(i, float(x[self.tree.dim[i]]))
            u = float(torch.rand((), generator=self._gen_route, dtype=torch.float64))
            i = self.tree.right[i] if u < pr else self.tree.left[i]
        return i

    # ------------------------------------------------------------------ accounting
    def _owned_messages(self) -> tuple[list[Message], list[Message]]:
        """(in flight, staged): uploads not applied by the cloud, downloads not yet received, and received downloads."""
        transit = [m for k, m in self.local.outbox.items() if k not in self._cloud_applied]
        transit += [m for k, m in self._cloud_outbox.items() if k not in self._seen_down]
        return transit, list(self._staged)

    def all_leaves(self) -> dict[int, LeafGP]:
        """Every leaf at its owner (local, cloud, in flight): the full tree of eq. (8)."""
        out: dict[int, LeafGP] = {}
        out.update(self.remote.leaves)
        transit, staged = self._owned_messages()
        for m in transit + staged:
            out.update(m.leaves)
        out.update(self.local.resident)
        return out

    def sample_locations(self) -> dict[str, list[int]]:
        """Sample ids per owner: ``local`` (resident, pending, staged downloads), ``remote`` (cloud
        leaves, parked), ``transit`` (uploads not yet applied, downloads not yet received).

        Copies held for retransmission and duplicates inside a link are not owners.
        """
        loc: list[int] = list(self.local.pending.ids)
        for leaf in self.local.resident.values():
            loc.extend(int(i) for i in leaf.ids[: leaf.n])
        transit, staged = self._owned_messages()
        for m in staged:
            loc.extend(m.sample_ids())
        rem: list[int] = list(self._parked.ids)
        for leaf in self.remote.leaves.values():
            rem.extend(int(i) for i in leaf.ids[: leaf.n])
        tr: list[int] = []
        for m in transit:
            tr.extend(m.sample_ids())
        return {"local": loc, "remote": rem, "transit": tr}

    def _check_memory(self) -> None:
        used = self.local.used
        if used > self.local.capacity:
            raise InvariantError(f"local memory {used} > M_bar={self.local.capacity}")

    def check_invariants(self, full: bool = True) -> None:
        """Live invariants: local memory <= M_bar and every accepted sample exactly once across
        local + remote + in flight (``full``: by id; else by count). Raises :class:`InvariantError`."""
        self._check_memory()
        self.counters["invariant_checks"] += 1
        if full:
            loc = self.sample_locations()
            allids = loc["local"] + loc["remote"] + loc["transit"]
            if len(allids) != self.n_samples or set(allids) != set(range(self.n_samples)):
                raise InvariantError(f"exactly-once violated: {self.n_samples} accepted, {len(allids)} owned, "
                                     f"{len(set(allids))} distinct")
        else:
            transit, staged = self._owned_messages()
            n = (self.local.resident_samples + len(self.local.pending) + self.remote.num_samples + len(self._parked)
                 + sum(m.num_samples for m in transit + staged))
            if n != self.n_samples:
                raise InvariantError(f"exactly-once violated: {self.n_samples} accepted, {n} owned")

    def audit(self) -> dict[str, int]:
        """Offline audit: ``lost_samples`` and ``duplicated_samples`` (both 0 when the scheme is correct)."""
        loc = self.sample_locations()
        allids = loc["local"] + loc["remote"] + loc["transit"]
        present = set(allids) & set(range(self.n_samples))
        return {"lost_samples": self.n_samples - len(present), "duplicated_samples": len(allids) - len(set(allids))}

    def update_ms_mean(self) -> float:
        """Mean wall time of :meth:`observe` in ms (LoG-GP update, paper: 0.3 ms)."""
        u = self.stats.update_s
        return 1e3 * sum(u) / len(u) if u else float("nan")

    # ------------------------------------------------------------------ persistence
    def _apply(self, fn: Callable[..., Tensor], recurse: bool = True) -> NetworkedLoGGP:  # type: ignore[override]
        """``.to(dtype)``, ``.double()``, ``.float()``: the state outside the module tree (leaves
        at every owner, sample buffers, outboxes) follows, re-decoded at the new dtype from
        :meth:`get_extra_state` with every leaf refactorised (all checks of a load apply; on
        failure nothing changes).  Retransmission timers are kept (nothing is resent); a transfer
        still in a link is converted when it arrives."""
        super()._apply(fn, recurse)
        new = fn(torch.zeros(1, dtype=self.dtype)).dtype
        if new != self.dtype and new.is_floating_point:
            st = self.get_extra_state()
            # every leaf is refactorised at the new precision (a factor carried over from a lower
            # one would not meet the higher one's consistency check)
            msgs = [*st["staged"], *st["outbox"].values(), *st["cloud_outbox"].values()]  # type: ignore[attr-defined]
            for leaves in (st["resident"], st["remote"], *(m["leaves"] for m in msgs)):
                for rec in leaves.values():  # type: ignore[attr-defined]
                    rec.pop("L", None)
                    rec.pop("z", None)
            st["digest"] = _digest({k: v for k, v in st.items() if k != "digest"})
            old, self.dtype = self.dtype, new
            retry = ({k: list(v) for k, v in self._up_retry.items()}, {k: list(v) for k, v in self._down_retry.items()})
            try:
                self.set_extra_state(st)
            except BaseException:
                self.dtype = old
                raise
            self._up_retry, self._down_retry = retry  # same transfers, same timers: nothing is resent
        return self

    def _in_dtype(self, msg: Message) -> Message:
        """``msg`` with its leaves and samples in the model's dtype (a transfer sent before ``.to``)."""
        leaves_ok = all(lf.X.dtype == self.dtype for lf in msg.leaves.values())
        if leaves_ok and all(x.dtype == self.dtype for x in msg.samples.X):
            return msg
        return _msg_from(_msg_to_dict(msg), lambda d: LeafGP.from_dict(d, self.cfg.n_bar, self.hyp, self.p, self.dtype),
                         lambda d: _buf_from(d, self.d, self.p, self.dtype))

    def get_extra_state(self) -> dict[str, object]:
        """Complete state: tree, every leaf at its owner, pending/parked samples, both outboxes,
        reservations, de-duplication sets, learning/stop state, schedule position, generators and
        counters, plus a SHA-256 digest. Loads with ``torch.load(..., weights_only=True)``.
        In-link copies are not saved: after loading, every unacknowledged transfer is resent."""
        st: dict[str, object] = {
            "format": 2,
            "tree": self.tree.to_dict(),
            "resident": {str(k): v.to_dict(full=True) for k, v in self.local.resident.items()},
            "pending": _buf_to_dict(self.local.pending),
            "staged": [_msg_to_dict(m) for m in self._staged],
            "outbox": {str(k): _msg_to_dict(m) for k, m in self.local.outbox.items()},
            "reserved_by": {str(k): int(v) for k, v in self.local.reserved_by.items()},
            "seen_down": sorted(self._seen_down),
            "remote": {str(k): v.to_dict(full=True) for k, v in self.remote.leaves.items()},
            "parked": _buf_to_dict(self._parked),
            "applied": sorted(self._cloud_applied),
            "cloud_outbox": {str(k): _msg_to_dict(m) for k, m in self._cloud_outbox.items()},
            "retain_plans": {str(k): sorted(v) for k, v in self._retain_plans.items()},
            "scalars": {
                "n_samples": self.n_samples, "n_refused": self.n_refused, "learning": self.learning,
                "stop_time": math.nan if self.stop_time is None else float(self.stop_time),
                "stop_reason": self.stop_reason, "stop_at": float(self._stop_at),
                "next_boundary": float(self._next_boundary), "j": self._j, "t_last": self._t_last,
                "t_obs": float(self._t_obs), "up_seq": self._up_seq, "down_seq": self._down_seq,
            },
            "gen_route": self._gen_route.get_state(),
            "gen_alg1": self._gen_alg1.get_state(),
            "counters": dict(self.counters),
            "intervals": [dict(d) for d in self.stats.intervals],
        }
        st["digest"] = _digest(st)
        return st

    def set_extra_state(self, state: dict[str, object]) -> None:
        """Transactional, validated load: everything is decoded and checked (digest, finiteness,
        shapes, tree pointers acyclic and consistent, Cholesky factors, every sample exactly once)
        before anything is replaced; on any error a ValueError is raised and the model is unchanged."""
        try:
            new = self._decode_state(state)
        except ValueError:
            raise
        except Exception as e:  # malformed checkpoint: wrong types, missing keys
            raise ValueError(f"invalid NetworkedLoGGP checkpoint: {type(e).__name__}: {e}") from e
        self.remote.leaves = new.pop("_remote_leaves")  # type: ignore[assignment]
        for k, v in new.items():
            setattr(self, k, v)
        self._up_retry = {k: [-math.inf, 0] for k in self.local.outbox}  # resend at the next tick
        self._down_retry = {k: [-math.inf, 0] for k in self._cloud_outbox}

    def _decode_state(self, state: dict[str, object]) -> dict[str, object]:
        if not isinstance(state, dict) or state.get("format") != 2:
            raise ValueError("invalid NetworkedLoGGP checkpoint: missing or unknown 'format' (expected 2)")
        digest = state.get("digest")
        body = {k: v for k, v in state.items() if k != "digest"}
        if digest != _digest(body):
            raise ValueError("NetworkedLoGGP checkpoint is corrupted: SHA-256 digest mismatch")
        tree = TreeStructure.from_dict(state["tree"], self.d)  # type: ignore[arg-type]
        leaf = lambda d: LeafGP.from_dict(d, self.cfg.n_bar, self.hyp, self.p, self.dtype)
        buf = lambda d: _buf_from(d, self.d, self.p, self.dtype)
        msg = lambda d: _msg_from(d, leaf, buf)
        local = LocalStore(self.cfg.m_bar)
        local.resident = {int(k): leaf(v) for k, v in state["resident"].items()}  # type: ignore[union-attr]
        local.pending = buf(state["pending"])
        local.outbox = {int(k): msg(v) for k, v in state["outbox"].items()}  # type: ignore[union-attr]
        local.reserved_by = {int(k): int(v) for k, v in state["reserved_by"].items()}  # type: ignore[union-attr]
        remote_leaves = {int(k): leaf(v) for k, v in state["remote"].items()}  # type: ignore[union-attr]
        sc: dict[str, object] = state["scalars"]  # type: ignore[assignment]
        new: dict[str, object] = {
            "tree": tree, "local": local, "_staged": [msg(v) for v in state["staged"]],  # type: ignore[union-attr]
            "_seen_down": {int(v) for v in state["seen_down"]},  # type: ignore[union-attr]
            "_parked": buf(state["parked"]), "_cloud_applied": {int(v) for v in state["applied"]},  # type: ignore[union-attr]
            "_cloud_outbox": {int(k): msg(v) for k, v in state["cloud_outbox"].items()},  # type: ignore[union-attr]
            "_retain_plans": {int(k): {int(i) for i in v} for k, v in state["retain_plans"].items()},  # type: ignore[union-attr]
            "n_samples": int(sc["n_samples"]), "n_refused": int(sc["n_refused"]), "learning": bool(sc["learning"]),  # type: ignore[call-overload]
            "stop_time": None if math.isnan(float(sc["stop_time"])) else float(sc["stop_time"]),  # type: ignore[arg-type]
            "stop_reason": str(sc["stop_reason"]), "_stop_at": float(sc["stop_at"]),  # type: ignore[arg-type]
            "_next_boundary": float(sc["next_boundary"]), "_j": int(sc["j"]), "_t_last": float(sc["t_last"]),  # type: ignore[arg-type, call-overload]
            "_t_obs": float(sc["t_obs"]), "_up_seq": int(sc["up_seq"]), "_down_seq": int(sc["down_seq"]),  # type: ignore[arg-type, call-overload]
            "counters": {k: int(v) for k, v in state["counters"].items()},  # type: ignore[union-attr]
        }
        if not math.isfinite(new["_t_last"]) or (self.cfg.networked and not math.isfinite(new["_next_boundary"])):  # type: ignore[arg-type]
            raise ValueError("invalid checkpoint: the schedule position (last tick, next boundary) must be finite")
        if new["n_samples"] < 0:  # type: ignore[operator]
            raise ValueError("invalid checkpoint: n_samples must be >= 0")
        g1, g2 = torch.Generator(), torch.Generator()
        g1.set_state(state["gen_route"])  # type: ignore[arg-type]
        g2.set_state(state["gen_alg1"])  # type: ignore[arg-type]
        # structure: every tree leaf exactly once at its owner; exactly-once over sample ids
        shadow = copy.copy(self)
        shadow.__dict__ = dict(self.__dict__)
        shadow.__dict__.update({k: v for k, v in new.items()})
        shadow.remote = RemoteStore()
        shadow.remote.leaves = remote_leaves
        owned: list[int] = list(local.resident) + list(remote_leaves)
        transit, staged = shadow._owned_messages()
        for m in transit + staged:
            owned.extend(m.leaves)
        if sorted(owned) != tree.leaf_ids():
            raise ValueError("invalid checkpoint: the leaves held do not match the tree's leaves exactly once")
        loc = shadow.sample_locations()
        allids = loc["local"] + loc["remote"] + loc["transit"]
        if len(allids) != new["n_samples"] or set(allids) != set(range(int(new["n_samples"]))):  # type: ignore[call-overload]
            raise ValueError("invalid checkpoint: sample ids are not exactly once 0..n_samples-1")
        if local.used > self.cfg.m_bar:
            raise ValueError(f"invalid checkpoint: local memory {local.used} exceeds M_bar={self.cfg.m_bar}")
        new["_gen_route"], new["_gen_alg1"] = g1, g2
        new["_remote_leaves"] = remote_leaves
        st = _Stats()
        st.intervals = [dict(d) for d in state["intervals"]]  # type: ignore[union-attr]
        new["stats"] = st
        return new


class InvariantError(AssertionError):
    """A live accounting invariant (memory <= M_bar, exactly-once) does not hold."""


# ---------------------------------------------------------------------- checkpoint helpers
def _buf_to_dict(b: SampleBuffer) -> dict[str, object]:
    return {"X": torch.stack(b.X) if b.X else torch.zeros(0), "Y": torch.stack(b.Y) if b.Y else torch.zeros(0),
            "ids": torch.tensor(b.ids, dtype=torch.int64), "leaf": torch.tensor(b.leaf, dtype=torch.int64)}


def _buf_from(d: dict[str, Tensor], dim: int, p: int, dtype: torch.dtype) -> SampleBuffer:
    ids, lf = d["ids"], d["leaf"]
    n = int(ids.numel())
    if n == 0:
        return SampleBuffer()
    X, Y = d["X"].to(dtype), d["Y"].to(dtype)
    if X.shape != (n, dim) or Y.shape != (n, p) or lf.shape != (n,):
        raise ValueError(f"invalid checkpoint: sample buffer shapes X{tuple(X.shape)} Y{tuple(Y.shape)}, expected [{n}, {dim}], [{n}, {p}]")
    if not (bool(torch.isfinite(X).all()) and bool(torch.isfinite(Y).all())):
        raise ValueError("invalid checkpoint: non-finite values in a sample buffer")
    return SampleBuffer(list(X.unbind(0)), list(Y.unbind(0)), [int(i) for i in ids], [int(i) for i in lf])


def _msg_to_dict(m: Message) -> dict[str, object]:
    meta = {k: (list(v) if isinstance(v, (list, tuple, set)) else v) for k, v in m.meta.items()}
    return {"kind": m.kind, "msg_id": m.msg_id, "meta": meta, "sent_at": float(m.sent_at), "arrives_at": float(m.arrives_at),
            "leaves": {str(k): v.to_dict(full=True) for k, v in m.leaves.items()}, "samples": _buf_to_dict(m.samples)}


def _msg_from(d: dict[str, object], leaf: Callable[[dict[str, Tensor]], LeafGP],
              buf: Callable[[dict[str, Tensor]], SampleBuffer]) -> Message:
    kind = str(d["kind"])
    if kind not in ("upload", "download", "ack"):
        raise ValueError(f"invalid checkpoint: unknown message kind {kind!r}")
    leaves = {int(k): leaf(v) for k, v in d["leaves"].items()}  # type: ignore[union-attr]
    return Message(kind, leaves, buf(d["samples"]), dict(d["meta"]), float(d["sent_at"]), float(d["arrives_at"]),  # type: ignore[arg-type]
                   int(d["msg_id"]))  # type: ignore[call-overload]


def _digest(obj: object) -> str:
    h = hashlib.sha256()

    def walk(o: object) -> None:
        if isinstance(o, Tensor):
            h.update(f"T{o.dtype}{tuple(o.shape)}".encode())
            h.update(o.detach().cpu().contiguous().numpy().tobytes())
        elif isinstance(o, dict):
            h.update(b"{")
            for k in sorted(o, key=str):
                h.update(repr(k).encode())
                walk(o[k])
            h.update(b"}")
        elif isinstance(o, (list, tuple)):
            h.update(b"[")
            for v in o:
                walk(v)
            h.update(b"]")
        else:
            h.update(repr(o).encode())

    walk(obj)
    return h.hexdigest()
