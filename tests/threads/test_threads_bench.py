"""The thread benchmark's experiments harness on one tiny path (structure only, never timings)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "threads.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("_threads_bench", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_item_has_sizes_for_every_scale(bench) -> None:
    assert set(bench.ALL_ITEMS) == set(bench.PATHS) | set(bench.EXPERIMENTS)
    assert {"exact_gp_predict", "exact_gp_lml_grad", "loggp_update", "networked_step", "lgp_fit",
            "stable_ds_fit_rollout", "fes_map_update_predict", "residual_learner_step"} <= set(bench.PATHS)
    assert {"exp_study", "exp_fes", "exp_lasa", "exp_networked", "exp_lgp"} == set(bench.EXPERIMENTS)
    for script, argv, _ in bench.EXPERIMENTS.values():
        assert (BENCH.parents[1] / "train" / f"{script}.py").is_file()
        assert set(argv) == set(bench.SIZES)
    assert all(set(s) == set(bench.SIZES["default"]) for s in bench.SIZES.values())


def test_harness_on_one_tiny_path_idle_and_loaded(bench) -> None:
    lines: list[str] = []
    r = bench.run_experiments(["exact_gp_predict"], (1, 2), reps=1, scale="tiny", log=lines.append, timeout=300)
    keys = {"1", "2", "1_loaded", "2_loaded", "1_repeat"}  # 1_repeat: the idle noise floor
    assert set(r["experiments"]) == {"exact_gp_predict"}
    t = r["experiments"]["exact_gp_predict"]
    assert set(t) == keys and all(math.isfinite(v) and v > 0 for v in t.values())
    ratios = r["ratios"]["exact_gp_predict"]
    assert set(ratios) == {"idle", "loaded", "noise_idle"} and all(math.isfinite(v) and v > 0 for v in ratios.values())
    assert ratios["noise_idle"] >= 1.0  # max of the two 1-thread runs over the other
    assert len(r["blocks"]) == 5 and {b["condition"] for b in r["blocks"]} == keys
    # every child saw the thread count it was given; the hot path never exceeded it
    chosen = r["hot_path_threads"]["exact_gp_predict"]
    assert chosen["1"] == 1 and chosen["1_repeat"] == 1 and chosen["1_loaded"] == 1 and 1 <= chosen["2"] <= 2
    assert len(lines) == 5
    table: list[str] = []
    bench.print_table(r["experiments"], (1, 2), log=table.append)
    assert len(table) == 2 and table[1].startswith("exact_gp_predict")


def test_unknown_item_is_rejected(bench) -> None:
    with pytest.raises(ValueError, match="unknown items"):
        bench.run_experiments(["no_such_path"])
