"""Smoke test of train/fes.py: a tiny session writes the table, figures and raw data."""

from __future__ import annotations

import importlib.util
import json
import os

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_train_script_writes_outputs(tmp_path) -> None:
    spec = importlib.util.spec_from_file_location("train_fes", os.path.join(ROOT, "train", "fes.py"))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = str(tmp_path / "fes")
    mod.main(["--duration", "19", "--out", out, "--controllers", "online,fixed,pid", "--eval-every", "4"])
    for f in ("summary.md", "tracking_error.png", "stimulation.png", "map_start_end.png", "runs.csv", "results.json"):
        assert os.path.getsize(os.path.join(out, f)) > 0, f
    with open(os.path.join(out, "summary.md")) as fh:
        table = fh.read()
    assert "charge [mC]" in table and "PID vs online map" in table
    for name in ("| online |", "| fixed |", "| pid |"):
        assert name in table
    with open(os.path.join(out, "results.json")) as fh:
        summary = json.load(fh)
    assert set(summary["metrics"]) == {"online", "fixed", "pid"}
    assert {"start", "end"} <= set(summary["map_snapshots"]["online"])
