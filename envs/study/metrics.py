"""Protocol schedule and metrics of the simulated user study (paper 1 Sec. V, Figs. 4-6).

Pure numpy/torch, no environment: used by ``train/study.py`` and testable in isolation.

Metrics (per run):
    SAE        summed absolute tracking error, ``sum_k ||p_k - p_ref,k||_2`` over the run's control
               ticks [m] (Cartesian position error, Sec. V-A; not multiplied by dt).
    max_force  maximum applied control-force norm ``max_k ||u_k||_2`` [N] (Fig. 4 bottom).
    failure    the run hit the workspace limit (device shut-down, Sec. V-A).
Aggregates (per controller, over the test runs of the study participants):
    sae_per_tick_mean       mean over *all* test runs (failed ones included) of SAE / ticks [m], the
                            mean tracking error, comparable between short failed and full runs.
    completed_fraction      mean fraction of the planned run length actually run.
    sae_mean / sae_std      over completed (non-failed) test runs, as in Fig. 4 (failed runs are
                            short and excluded from the SAE analysis there); failures are counted.
    intra_subject_std       mean over participants of the std of their completed test-run SAEs
                            (Fig. 6 left).
    inter_subject_std       std over participants of their mean completed test-run SAE (Fig. 6 right).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

__all__ = ["ControllerSummary", "RunSpec", "adaptation_metrics", "gp_beats_fraction", "gp_beats_fraction_per_tick",
           "make_schedule", "max_force_norm", "moving_average", "sae", "summarise", "tuning_cost"]


@dataclass(frozen=True)
class RunSpec:
    """One experiment run: participant, controller, phase (``train``/``test``), index in the session."""

    participant: str
    controller: str
    phase: str
    order: int
    seed: int


def make_schedule(participant: str, controllers: Sequence[str], test_runs: int, generator: torch.Generator,
                  train_runs: int = 1) -> list[RunSpec]:
    """Session of one participant (paper 1 Sec. V-A): ``train_runs`` per controller first (the
    training phase, in random order), then ``test_runs`` per controller with the controller of each
    run drawn in random order. All randomness comes from ``generator``; each run gets its own
    reset seed from it. Returns ``len(controllers) * (train_runs + test_runs)`` specs.
    """
    if test_runs < 1:
        raise ValueError(f"test_runs must be >= 1, got {test_runs}")
    if train_runs < 0:
        raise ValueError(f"train_runs must be >= 0, got {train_runs}")
    if len(controllers) == 0 or len(set(controllers)) != len(controllers):
        raise ValueError(f"controllers must be a non-empty list of unique names, got {list(controllers)}")
    train = [c for c in controllers for _ in range(train_runs)]
    test = [c for c in controllers for _ in range(test_runs)]
    train = [train[i] for i in torch.randperm(len(train), generator=generator).tolist()]
    test = [test[i] for i in torch.randperm(len(test), generator=generator).tolist()]
    seeds = torch.randint(0, 2**31 - 1, (len(train) + len(test),), generator=generator).tolist()
    specs = []
    for k, (c, ph) in enumerate([(c, "train") for c in train] + [(c, "test") for c in test]):
        specs.append(RunSpec(participant, c, ph, k, int(seeds[k])))
    return specs


def sae(pos: np.ndarray, pos_ref: np.ndarray) -> float:
    """Summed absolute tracking error ``sum_k ||pos_k - pos_ref_k||_2``; inputs ``[T, d]``."""
    pos, pos_ref = np.asarray(pos, float), np.asarray(pos_ref, float)
    if pos.shape != pos_ref.shape or pos.ndim != 2:
        raise ValueError(f"pos and pos_ref must both have shape [T, d], got {pos.shape} and {pos_ref.shape}")
    return float(np.linalg.norm(pos - pos_ref, axis=1).sum())


def max_force_norm(u: np.ndarray) -> float:
    """Maximum applied control-force norm ``max_k ||u_k||_2``; input ``[T, d]`` (0 for T = 0)."""
    u = np.asarray(u, float)
    if u.ndim != 2:
        raise ValueError(f"u must have shape [T, d], got {u.shape}")
    return float(np.linalg.norm(u, axis=1).max()) if len(u) else 0.0


@dataclass
class ControllerSummary:
    """Aggregates of one controller over the test runs of a set of participants."""

    sae_mean: float
    sae_std: float
    max_force_mean: float
    max_force_std: float
    failures: int
    runs: int
    intra_subject_std: float
    inter_subject_std: float
    sae_per_tick_mean: float = float("nan")
    completed_fraction: float = float("nan")
    per_participant_sae: dict[str, float] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "per_participant_sae"}
        d["per_participant_sae"] = dict(self.per_participant_sae)
        return d


def _nan_std(x: Sequence[float]) -> float:
    return float(np.std(x, ddof=1)) if len(x) >= 2 else 0.0


def summarise(rows: Iterable[dict[str, Any]], controller: str, participants: Sequence[str], phase: str = "test") -> ControllerSummary:
    """Aggregate per-run ``rows`` (dicts with participant, controller, phase, sae, max_force, failure).

    Failed runs count in ``failures`` and ``runs`` but not in the SAE statistics (Fig. 4); the
    max-force statistics include every run (a failed run's force was applied all the same).
    A participant whose runs all failed has no SAE mean and is left out of the inter-subject std
    (and ``per_participant_sae`` records NaN for it).
    """
    sel = [r for r in rows if r["controller"] == controller and r["phase"] == phase and r["participant"] in participants]
    ok = [r for r in sel if not r["failure"]]
    saes = [float(r["sae"]) for r in ok]
    forces = [float(r["max_force"]) for r in sel]
    per_p: dict[str, float] = {}
    intra = []
    for p in participants:
        ps = [float(r["sae"]) for r in ok if r["participant"] == p]
        per_p[p] = float(np.mean(ps)) if ps else float("nan")
        if len(ps) >= 2:
            intra.append(float(np.std(ps, ddof=1)))
    means = [v for v in per_p.values() if math.isfinite(v)]
    return ControllerSummary(
        sae_mean=float(np.mean(saes)) if saes else float("nan"),
        sae_std=_nan_std(saes),
        max_force_mean=float(np.mean(forces)) if forces else float("nan"),
        max_force_std=_nan_std(forces),
        failures=int(sum(bool(r["failure"]) for r in sel)),
        runs=len(sel),
        intra_subject_std=float(np.mean(intra)) if intra else 0.0,
        inter_subject_std=_nan_std(means),
        sae_per_tick_mean=float(np.mean([float(r["sae"]) / max(int(r.get("ticks", 1)), 1) for r in sel])) if sel else float("nan"),
        completed_fraction=float(np.mean([float(r.get("ticks", 1)) / max(float(r.get("ticks_planned", r.get("ticks", 1))), 1.0) for r in sel])) if sel else float("nan"),
        per_participant_sae=per_p,
    )


def gp_beats_fraction(gp: ControllerSummary, base: ControllerSummary, participants: Sequence[str]) -> float:
    """Fraction of ``participants`` whose mean test-run SAE under ``gp`` is below that under ``base``.

    A participant whose GP runs all failed counts as not beaten; one whose baseline runs all failed
    while the GP completed counts as beaten.
    """
    if not participants:
        raise ValueError("participants must be non-empty")
    wins = 0
    for p in participants:
        g, b = gp.per_participant_sae.get(p, float("nan")), base.per_participant_sae.get(p, float("nan"))
        if math.isfinite(g) and (not math.isfinite(b) or g < b):
            wins += 1
    return wins / len(participants)


def gp_beats_fraction_per_tick(rows: Iterable[dict[str, Any]], gp: str, base: str, participants: Sequence[str], phase: str = "test") -> float:
    """Stricter variant of :func:`gp_beats_fraction` that needs no rule for failed runs: per
    participant, the mean over *all* its test runs (failed ones included) of ``SAE / ticks`` (the
    mean tracking-error norm) under ``gp`` is compared with that under ``base``."""
    if not participants:
        raise ValueError("participants must be non-empty")
    rows = list(rows)

    def mean_err(c: str, p: str) -> float:
        v = [float(r["sae"]) / max(int(r["ticks"]), 1) for r in rows if r["controller"] == c and r["participant"] == p and r["phase"] == phase]
        return float(np.mean(v)) if v else float("nan")

    wins = sum(1 for p in participants if mean_err(gp, p) < mean_err(base, p))
    return wins / len(participants)


def tuning_cost(sae_k: float, force_k: float, sae_ref: float, force_ref: float, failed: bool, weight: float = 1.0) -> float:
    """Cost balancing tracking and applied force for the tuned-PD search (paper 1 Sec. V-C):

        J(k) = SAE(k) / SAE_ref + weight * F_max(k) / F_ref,

    with ``SAE_ref`` the low-gain PD's SAE and ``F_ref`` the high-gain PD's max force on the same
    (surrogate) participant, so both terms are dimensionless and in [0, ~1]; a failed run costs inf.
    """
    if failed:
        return float("inf")
    if not (sae_ref > 0 and force_ref > 0):
        raise ValueError(f"sae_ref and force_ref must be > 0, got {sae_ref}, {force_ref}")
    return float(sae_k / sae_ref + weight * force_k / force_ref)


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over ``n`` samples that averages only the samples that exist at the
    ends (no zero padding), ``[T] -> [T]``."""
    x = np.asarray(x, float)
    k = np.ones(max(int(n), 1))
    return np.convolve(x, k, mode="same") / np.convolve(np.ones_like(x), k, mode="same")


def adaptation_metrics(err: np.ndarray, dt: float, t_change: float, window: float, smooth: float = 0.5) -> dict[str, float]:
    """How fast and how far the tracking error recovers after a mid-run change of the participant.

    ``err [T]`` is the tracking-error norm ``||p_k - p_ref,k||`` [m] at the control ticks of one
    run (period ``dt`` [s]), the participant changes at ``t_change`` [s]. With ``e_s`` the error
    smoothed by a centred moving average of ``smooth`` seconds:

    * ``pre``: mean error over the ``window`` seconds before the change;
    * ``peak``: maximum of ``e_s`` after the change;
    * ``final``: mean error over the last ``window`` seconds of the run;
    * ``excess_final = final - pre`` (how far the change still shows at the end; < 0: better than
      before) and ``recovered = (peak - final) / (peak - pre)`` (1: back to the pre-change level);
    * ``t_half``: seconds from the change until ``e_s`` has fallen, after its peak, below
      ``pre + (peak - pre) / 2`` (NaN if it never does within the run).

    Raises ``ValueError`` if the run does not extend ``window`` seconds on both sides of the change.
    """
    err = np.asarray(err, float)
    if err.ndim != 1 or not np.all(np.isfinite(err)):
        raise ValueError(f"err must be a finite 1-D array, got shape {err.shape}")
    if not (dt > 0 and window > 0 and smooth > 0):
        raise ValueError(f"dt, window and smooth must be > 0, got {dt}, {window}, {smooth}")
    kc, nw = int(round(t_change / dt)), max(1, int(round(window / dt)))
    if kc - nw < 0 or kc + nw > len(err):
        raise ValueError(f"the run ({len(err) * dt:g} s) must extend {window:g} s on both sides of t_change={t_change:g} s")
    ns = max(1, int(round(smooth / dt)))
    es = moving_average(err, ns)
    pre = float(err[kc - nw:kc].mean())
    final = float(err[-nw:].mean())
    after = es[kc:]
    kp = int(np.argmax(after))
    peak = float(after[kp])
    half = pre + 0.5 * (peak - pre)
    below = np.nonzero(after[kp:] <= half)[0]
    t_half = float((kp + below[0]) * dt) if (below.size and peak > pre) else float("nan")
    rec = (peak - final) / (peak - pre) if peak > pre else float("nan")
    return {"pre": pre, "peak": peak, "final": final, "excess_final": final - pre, "recovered": float(rec), "t_half": t_half}
