"""Protocol schedule and metrics of the study (rehyb_envs.study.metrics) against numpy oracles."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
import torch

from rehyb_envs.study.metrics import (
    gp_beats_fraction,
    make_schedule,
    max_force_norm,
    sae,
    summarise,
    tuning_cost,
)

CTRLS = ["low_gain", "high_gain", "gp", "tuned_pd"]


def test_schedule_counts_phases_and_seeded_order():
    s1 = make_schedule("P1", CTRLS, 4, torch.Generator().manual_seed(3))
    s2 = make_schedule("P1", CTRLS, 4, torch.Generator().manual_seed(3))
    s3 = make_schedule("P1", CTRLS, 4, torch.Generator().manual_seed(4))
    assert s1 == s2 and s1 != s3
    assert len(s1) == 5 * len(CTRLS)
    # training phase first: one run per controller, then four test runs each
    assert [r.phase for r in s1] == ["train"] * 4 + ["test"] * 16
    assert sorted(r.controller for r in s1[:4]) == sorted(CTRLS)
    assert Counter(r.controller for r in s1[4:]) == {c: 4 for c in CTRLS}
    assert [r.order for r in s1] == list(range(20))
    # the test order is actually shuffled (not blocked by controller) for some seed
    blocked = [c for c in CTRLS for _ in range(4)]
    assert any([r.controller for r in make_schedule("P", CTRLS, 4, torch.Generator().manual_seed(k))[4:]] != blocked for k in range(3))


def test_schedule_rejects_bad_input():
    g = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="test_runs"):
        make_schedule("P", CTRLS, 0, g)
    with pytest.raises(ValueError, match="controllers"):
        make_schedule("P", ["a", "a"], 2, g)


def test_sae_and_force_match_numpy_loops():
    rng = np.random.default_rng(0)
    p, r, u = rng.normal(size=(50, 2)), rng.normal(size=(50, 2)), rng.normal(size=(50, 2)) * 10
    assert sae(p, r) == pytest.approx(sum(math.hypot(*(p[k] - r[k])) for k in range(50)), rel=1e-12)
    assert max_force_norm(u) == pytest.approx(max(math.hypot(*u[k]) for k in range(50)), rel=1e-12)
    with pytest.raises(ValueError, match="pos and pos_ref"):
        sae(p, r[:-1])


def _rows():
    rows = []
    vals = {"A": [1.0, 2.0, 3.0], "B": [10.0, 12.0, 14.0]}
    for pid, v in vals.items():
        for k, x in enumerate(v):
            rows.append({"participant": pid, "controller": "pd", "phase": "test", "sae": x, "max_force": 5.0 + k, "failure": False})
    rows.append({"participant": "B", "controller": "pd", "phase": "test", "sae": 0.01, "max_force": 50.0, "failure": True})
    rows.append({"participant": "A", "controller": "pd", "phase": "train", "sae": 99.0, "max_force": 99.0, "failure": False})
    return rows


def test_summarise_intra_inter_std_and_failures():
    s = summarise(_rows(), "pd", ["A", "B"])
    ok = [1.0, 2.0, 3.0, 10.0, 12.0, 14.0]
    assert s.sae_mean == pytest.approx(np.mean(ok))
    assert s.sae_std == pytest.approx(np.std(ok, ddof=1))
    assert s.failures == 1 and s.runs == 7
    # failed run's force still counts; training runs never do
    assert s.max_force_mean == pytest.approx(np.mean([5, 6, 7, 5, 6, 7, 50]))
    assert s.intra_subject_std == pytest.approx(np.mean([np.std([1, 2, 3], ddof=1), np.std([10, 12, 14], ddof=1)]))
    assert s.inter_subject_std == pytest.approx(np.std([2.0, 12.0], ddof=1))
    assert s.per_participant_sae == {"A": 2.0, "B": 12.0}


def test_gp_beats_fraction_and_tuning_cost():
    g = summarise(_rows(), "pd", ["A", "B"])
    b = summarise(_rows(), "pd", ["A", "B"])
    b.per_participant_sae = {"A": 5.0, "B": 11.0}
    assert gp_beats_fraction(g, b, ["A", "B"]) == 0.5
    b.per_participant_sae = {"A": float("nan"), "B": 13.0}  # baseline all-failed -> GP wins
    assert gp_beats_fraction(g, b, ["A", "B"]) == 1.0
    assert tuning_cost(1.0, 2.0, 2.0, 4.0, False, weight=2.0) == pytest.approx(0.5 + 1.0)
    assert tuning_cost(1.0, 2.0, 2.0, 4.0, True) == float("inf")


def test_adaptation_metrics_closed_form():
    """A step from 10 mm to 40 mm at the change that decays linearly back to 20 mm: pre, final,
    peak, excess, recovered fraction and the half-recovery time follow in closed form."""
    from rehyb_envs.study.metrics import adaptation_metrics, moving_average

    dt, tc, w = 0.01, 5.0, 2.0
    t = np.arange(0, 12.0, dt)
    err = np.where(t < tc, 0.010, np.maximum(0.040 - 0.005 * (t - tc), 0.020))
    m = adaptation_metrics(err, dt, tc, window=w, smooth=0.05)
    assert m["pre"] == pytest.approx(0.010) and m["final"] == pytest.approx(0.020)
    assert m["peak"] == pytest.approx(0.040, abs=2e-4)
    assert m["excess_final"] == pytest.approx(0.010)
    assert m["recovered"] == pytest.approx(2.0 / 3.0, abs=0.01)
    # half of the rise (25 mm) is reached 3 s after the change
    assert m["t_half"] == pytest.approx(3.0, abs=0.05)
    # a run that never recovers has no t_half; a run too short around the change is rejected
    flat = np.where(t < tc, 0.010, 0.040)
    assert np.isnan(adaptation_metrics(flat, dt, tc, window=w)["t_half"])
    with pytest.raises(ValueError, match="both sides"):
        adaptation_metrics(err, dt, 11.5, window=w)
    # the moving average does not dip at the ends (no zero padding)
    assert np.allclose(moving_average(np.ones(50), 9), 1.0)


def test_adaptation_kpi_and_safety_table_rules():
    from rehyb_envs.study.experiment import adaptation_kpi, safety_table

    def e(fail, excess):
        return {"failure": fail, "excess_final": excess}

    ad = {"A": {"gp": e(False, 0.001), "low_gain": e(False, 0.002)},   # GP better
          "B": {"gp": e(False, 0.003), "low_gain": e(False, 0.002)},   # GP worse
          "C": {"gp": e(True, float("nan")), "low_gain": e(False, 0.0)},  # GP failed: never counts
          "D": {"gp": e(False, 0.01), "low_gain": e(True, float("nan"))}}  # twin failed, GP completed: counts
    assert adaptation_kpi(ad) == pytest.approx(0.5)
    rows = [{"participant": "A", "controller": "gp", "phase": "test", "max_feedforward": 6.0, "max_force": 7.0, "max_human_force": 1.0},
            {"participant": "A", "controller": "low_gain", "phase": "test", "max_feedforward": float("nan"), "max_force": 1.0, "max_human_force": 3.0},
            {"participant": "A", "controller": "low_gain", "phase": "test", "max_feedforward": float("nan"), "max_force": 1.0, "max_human_force": 4.0},
            {"participant": "A", "controller": "gp", "phase": "train", "max_feedforward": 99.0, "max_force": 99.0, "max_human_force": 1.0}]
    t = safety_table(rows, ["A"])
    assert t["per_participant"]["A"]["human_max_low_gain"] == 4.0
    assert t["ff_over_human_max"] == pytest.approx(1.5) and t["force_over_human_max"] == pytest.approx(1.75)
