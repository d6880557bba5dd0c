"""The thread benchmark: its statistics on synthetic timings, the per-op thread trace, and the
experiments harness on one tiny path (structure only, never timings)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from rehyb_torch import threads as rt

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "threads.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("_threads_bench", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _children(rng: np.random.Generator, rounds: int, ratio: float, spread: float, drift: float = 0.0,
              base: float = 0.2) -> tuple[list[float], list[float]]:
    """Per-child times in run order 1, 2, 1, ..., 1: log-normal spread, a drift of ``drift`` per child."""
    ref, test = [], []
    for i in range(2 * rounds + 1):
        t = base * math.exp(drift * i + spread * rng.standard_normal())
        (ref if i % 2 == 0 else test).append(t * (ratio if i % 2 else 1.0))
    return ref, test


def _verdicts(bench, ratio: float, spread: float, seeds: int = 200, rounds: int = 5) -> list[str]:
    rng = np.random.default_rng(12345)
    return [bench.idle_verdict(bench.bracket_comparison(*_children(rng, rounds, ratio, spread)))[0] for _ in range(seeds)]


def test_equal_settings_pass_the_idle_rule(bench) -> None:
    v = _verdicts(bench, 1.0, 0.02)
    assert v.count("slower") == 0
    assert sum(x in ("not_slower", "faster") for x in v) / len(v) >= 0.9
    assert v.count("faster") / len(v) <= 0.10  # a false "faster" only at about the 5 % level


def test_a_30_percent_slower_setting_fails(bench) -> None:
    v = _verdicts(bench, 1.3, 0.02)
    assert sum(x in ("not_slower", "faster") for x in v) == 0
    assert v.count("slower") / len(v) >= 0.95


def test_a_faster_setting_is_reported_faster(bench) -> None:
    v = _verdicts(bench, 0.7, 0.02)
    assert v.count("faster") / len(v) >= 0.95


def test_a_noisy_machine_is_inconclusive_not_passed(bench) -> None:
    # 30 % spread per child and a real 1.3x slowdown: the rule must not call it "not slower"
    v = _verdicts(bench, 1.3, 0.30)
    assert sum(x in ("not_slower", "faster") for x in v) / len(v) <= 0.15


def test_bracket_cancels_a_drift(bench) -> None:
    # the machine slows down by 5 % per child: each 2-thread child is set against its neighbours
    ref, test = _children(np.random.default_rng(0), 5, 1.0, 0.0, drift=0.05)
    c = bench.bracket_comparison(ref, test)
    assert c["ratio"] == pytest.approx(1.0, abs=1e-9) and c["noise"] == pytest.approx(1.0, abs=1e-9)
    assert test[-1] / ref[0] > 1.5  # while the first and last children are far apart
    ref, test = _children(np.random.default_rng(0), 5, 1.2, 0.0, drift=0.05)
    assert bench.bracket_comparison(ref, test)["ratio"] == pytest.approx(1.2, rel=1e-9)


def test_summary_and_verdict_edge_cases(bench) -> None:
    s = bench.log_ratio_summary([math.log(1.1)])
    assert s["ratio"] == pytest.approx(1.1) and s["upper"] == math.inf and s["n"] == 1
    s = bench.log_ratio_summary([0.01, 0.03, 0.02, 0.04])
    assert s["lower"] < s["ratio"] < s["upper"] and 0 < s["p_above_1"] < 0.05
    with pytest.raises(ValueError):
        bench.bracket_comparison([1.0, 1.0], [1.0, 1.0])
    # margin = the noise floor when it exceeds the tolerance
    v, m = bench.idle_verdict({"upper": 1.08, "lower": 0.97, "noise": 1.10}, tolerance=0.05)
    assert (v, m) == ("not_slower", pytest.approx(0.10))
    assert bench.idle_verdict({"upper": 1.08, "lower": 0.97, "noise": 1.01}, tolerance=0.05)[0] == "inconclusive"
    assert bench.idle_verdict({"upper": 1.30, "lower": 1.12, "noise": 1.01}, tolerance=0.05)[0] == "slower"
    assert bench.idle_verdict({"upper": 0.95, "lower": 0.80, "noise": 1.01})[0] == "faster"
    # a noise floor of 3x would set a 200 % margin: such a run passes nothing
    assert bench.idle_verdict({"upper": 2.50, "lower": 0.40, "noise": 2.98}) == ("inconclusive", pytest.approx(1.98))
    assert bench.idle_verdict({"upper": 1.05, "lower": 0.90, "noise": 1.15})[0] == "inconclusive"
    assert bench.idle_verdict({"upper": 0.98, "lower": 0.60, "noise": 1.50})[0] == "faster"


def test_trace_sees_the_thread_count_of_pool_ops(bench) -> None:
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        big = torch.ones(100_000, dtype=torch.float64)
        small = torch.ones(10, dtype=torch.float64)
        tr = bench.trace_threads(lambda: (big * 2.0, small * 2.0, big.view(-1, 10)))
        assert tr["ops"]["2"] == 3 and tr["pool_ops"] == {"2": 1} and tr["pool_ops_multi_thread"] == 1
        assert tr["multi_thread_examples"] == {"aten::mul": 1}

        def scoped_work() -> None:
            with rt.hot_path(threads=1):
                big * 2.0
                torch.linalg.cholesky(torch.eye(3, dtype=torch.float64))
        tr = bench.trace_threads(scoped_work)
        assert tr["pool_ops"] == {"1": 2} and tr["pool_ops_multi_thread"] == 0
    finally:
        torch.set_num_threads(old)


def test_every_item_has_sizes_for_every_scale(bench) -> None:
    assert set(bench.ALL_ITEMS) == set(bench.PATHS) | set(bench.EXPERIMENTS)
    assert {"exact_gp_predict", "exact_gp_lml_grad", "loggp_update", "networked_step", "lgp_fit",
            "stable_ds_fit_rollout", "fes_map_update_predict", "residual_learner_step"} <= set(bench.PATHS)
    assert {"exp_study", "exp_fes", "exp_lasa", "exp_networked", "exp_lgp"} == set(bench.EXPERIMENTS)
    for script, argv, _ in bench.EXPERIMENTS.values():
        assert (BENCH.parents[1] / "train" / f"{script}.py").is_file()
        assert set(argv) == set(bench.SIZES)
    assert all(set(s) == set(bench.SIZES["default"]) for s in bench.SIZES.values())
    assert set(bench.CALLS) == set(bench.ROUNDS) == set(bench.SIZES)


def test_harness_on_one_tiny_path_idle_and_loaded(bench) -> None:
    lines: list[str] = []
    r = bench.run_experiments(["exact_gp_predict"], (1, 2), scale="tiny", rounds=2, loaded_rounds=1, calls=2,
                              group=False, log=lines.append, timeout=300)
    keys = {"1", "2", "1_loaded", "2_loaded"}
    t = r["experiments"]["exact_gp_predict"]
    assert set(t) == keys and all(math.isfinite(v) and v > 0 for v in t.values())
    seq = r["sequence"]["exact_gp_predict"]
    assert [len(seq[k]) for k in ("1", "2", "1_loaded", "2_loaded")] == [3, 2, 2, 1]
    assert all(len(c) == 2 for c in r["all_runs"]["exact_gp_predict"]["1"])  # 2 timed calls per child
    st = r["stats"]["exact_gp_predict"]
    idle = st["idle"]
    assert idle["rounds"] == 2 and idle["n"] == 2 and math.isfinite(idle["noise"]) and idle["noise"] >= 1.0
    assert idle["lower"] <= idle["ratio"] <= idle["upper"]
    assert idle["verdict"] in ("faster", "not_slower", "inconclusive", "slower") and idle["margin"] >= 0.05
    assert st["loaded"]["n"] == 1 and st["loaded"]["upper"] == math.inf
    # at 200 points the exact GP predict stays on one thread: same code path at both counts
    assert st["same_code_path"] is True
    assert set(r["trace"]["exact_gp_predict"]) == {"1", "2"}
    assert r["trace"]["exact_gp_predict"]["1"]["pool_ops"].get("1", 0) > 0
    # every child saw the thread count it was given; the hot path never exceeded it
    chosen = r["hot_path_threads"]["exact_gp_predict"]
    assert set(chosen["1"]) == {1} and set(chosen["1_loaded"]) == {1} and set(chosen["2"]) <= {1, 2}
    assert len(r["blocks"]) == 8 and len(lines) == 10  # 5 idle + 3 loaded children, 2 trace lines
    table: list[str] = []
    bench.print_table(r, (1, 2), log=table.append)
    assert len(table) == 2 and table[1].startswith("exact_gp_predict") and "True" in table[1]


def test_unknown_item_is_rejected(bench) -> None:
    with pytest.raises(ValueError, match="unknown items"):
        bench.run_experiments(["no_such_path"])


def test_in_process_section_keys_and_bracketed_blocks(bench) -> None:
    import argparse

    args = argparse.Namespace(n=100, d=3, steps=1, ticks=60, lgp_calls=5, reps=2, loaded_rounds=1, quick=False,
                              forced=False, seed=0, threads=[1, 2], tolerance=0.05)
    out = bench.core_section(args)
    for m in ("exact_gp_fit_s", "loggp_tick_us_p99", "lgp_predict_us"):  # the keys
        assert set(out[m]) == {"1", "2", "1_loaded", "2_loaded"} and all(v > 0 for v in out[m].values())
        st = out["core_stats"][m]
        assert st["idle"]["rounds"] == 2 and st["loaded"]["rounds"] == 1
        assert st["idle"]["verdict"] in ("faster", "not_slower", "inconclusive", "slower")
        assert [len(out["all_runs"][m][k]) for k in ("1", "2", "1_loaded", "2_loaded")] == [3, 2, 2, 1]
    assert out["worst_ratio_2_over_1_idle"] == pytest.approx(
        max(out["core_stats"][m]["idle"]["ratio"] for m in out["core_stats"]), abs=1e-3)
    assert [b["condition"] for b in out["blocks"]] == ["1", "2", "1", "2", "1", "1_loaded", "2_loaded", "1_loaded"]
