"""Sweeps with local worker processes give exactly the serial results: ``run_tasks`` itself, the
study (``train/study.py``) and the networked experiment (``train/networked.py``)."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest
import torch

from rehyb_torch.sweep import run_tasks

ROOT = Path(__file__).resolve().parents[2]


def _draw(task: tuple[int, int]) -> tuple[int, torch.Tensor]:
    """A pure function of its task: ``n`` normals from its own generator (seed), plus the process id."""
    seed, n = task
    g = torch.Generator().manual_seed(seed)
    return os.getpid(), torch.randn(n, generator=g, dtype=torch.float64)


def _square(x: int) -> int:
    return x * x


TASKS = [(s, 3 + s) for s in (5, 1, 9, 2, 7)]


def test_run_tasks_workers_identical_to_serial_in_task_order():
    serial = run_tasks(_draw, TASKS, workers=1)
    seen: list[int] = []
    par = run_tasks(_draw, TASKS, workers=2, progress=seen.append)
    assert seen == [1, 2, 3, 4, 5]
    assert all(pid == os.getpid() for pid, _ in serial)
    assert all(pid != os.getpid() for pid, _ in par)  # really ran in worker processes
    for (s, n), (_, a), (_, b) in zip(TASKS, serial, par):
        oracle = torch.randn(n, generator=torch.Generator().manual_seed(s), dtype=torch.float64)
        assert torch.equal(a, oracle) and torch.equal(b, oracle)
    # order-independent: a reversed sweep gives the reversed results
    rev = run_tasks(_draw, TASKS[::-1], workers=1)
    assert all(torch.equal(a[1], b[1]) for a, b in zip(rev, serial[::-1]))


def test_run_tasks_rejects_bad_workers():
    for bad in (0, -1, 1.5, "2"):
        with pytest.raises(ValueError, match="workers"):
            run_tasks(_square, [1, 2], workers=bad)


def test_run_tasks_without_ray_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # "import ray" now fails as if the extra were missing
    with pytest.raises(ValueError, match=r"rehyb-torch\[ray\]"):
        run_tasks(_square, [1, 2], ray_address="local")


def test_run_tasks_on_local_ray_identical_to_serial():
    pytest.importorskip("ray", reason="Ray is an optional extra (pip install 'rehyb-torch[ray]'), not installed here")
    import ray
    from ray import cloudpickle

    # this test module is not installed on Ray's workers: ship _draw by value (installed code,
    # e.g. rehyb_torch.networked.experiment.run_setting_task, is imported there by name)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        par = run_tasks(_draw, TASKS, workers=2, ray_address="local")
    finally:
        ray.shutdown()
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    for (_, a), (_, b) in zip(run_tasks(_draw, TASKS), par):
        assert torch.equal(a, b)


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_study_with_two_workers_identical_to_serial(tmp_path, monkeypatch):
    from rehyb_envs.study import report
    from rehyb_envs.study.cli import main

    monkeypatch.setattr(report, "plot_all", lambda *a, **k: [])  # figures: tests/study/test_study_e2e.py

    args = ["--participants", "2", "--repetitions", "1", "--lap-time", "3", "--test-runs", "1", "--train-runs", "0", "--controllers", "low_gain,gp",
            "--no-surrogate", "--no-adaptation", "--no-progress"]
    main([*args, "--workers", "1", "--out", str(tmp_path / "serial")])
    main([*args, "--workers", "2", "--out", str(tmp_path / "par")])
    a, b = _rows(tmp_path / "serial" / "runs.csv"), _rows(tmp_path / "par" / "runs.csv")
    assert len(a) == 2 * 2 and {r["participant"] for r in a} == {r["participant"] for r in b}
    assert a == b  # every field, in the same order (SAE, forces, seeds, failures: simulated, no timings)


_TIMING_KEYS = {"wall_s", "update_ms_mean", "predict_ms_mean"}


def test_networked_with_two_workers_identical_to_serial(tmp_path):
    spec = importlib.util.spec_from_file_location("train_networked", ROOT / "train" / "networked.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    args = ["--horizon", "0.4", "--settings", "low_bandwidth,state_noise,no_learning", "--n-bar", "10"]
    mod.main([*args, "--out", str(tmp_path / "serial")])
    mod.main([*args, "--workers", "2", "--out", str(tmp_path / "par")])
    sa = (tmp_path / "serial" / "runs.csv").read_text()
    assert sa == (tmp_path / "par" / "runs.csv").read_text() and len(sa.splitlines()) == 1 + 3 * 40
    ja, jb = (json.loads((tmp_path / d / "results.json").read_text())["settings"] for d in ("serial", "par"))
    assert list(ja) == list(jb) == ["low_bandwidth", "state_noise", "no_learning"]
    assert ja["low_bandwidth"]["n_samples"] > 0
    for name in ja:
        assert {k: v for k, v in ja[name].items() if k not in _TIMING_KEYS} == {k: v for k, v in jb[name].items() if k not in _TIMING_KEYS}
