"""Shortened study end to end through the CLI: report files, finite metrics, policy reuse."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SHORT = ["--participants", "1", "--repetitions", "1", "--test-runs", "1", "--train-runs", "0", "--ppo-timesteps", "256",
         "--sac-timesteps", "200", "--rl-train-participants", "2", "--lap-time", "3", "--no-surrogate", "--no-progress"]
FIGS = ["fig4_sae_force.png", "fig6_intra_inter_std.png", "per_participant_sae.png",
        "rl_learning_curves.png", "tuned_pd_search.png", "trajectories.png"]


def _run(args: list[str]) -> str:
    r = subprocess.run([sys.executable, str(ROOT / "train" / "study.py"), *args], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def test_help_lists_knobs():
    from rehyb_envs.study.cli import build_parser

    out = build_parser().format_help()
    for knob in ("--participants", "--repetitions", "--ppo-timesteps", "--sac-timesteps", "--seed", "--out", "--full", "--load-policies"):
        assert knob in out


def test_short_study_writes_report_with_finite_metrics(tmp_path):
    out = tmp_path / "study"
    _run([*SHORT, "--residual-rl", "--out", str(out)])
    for f in ["summary.md", "runs.csv", "results.json", *FIGS, *(f"policies/{n}/{k}" for n in ("ppo", "sac", "ppo_residual", "sac_residual")
                                                                 for k in ("policy.zip", "policy.json", "result.json"))]:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    for f in FIGS:
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader(open(out / "runs.csv")))
    ctrls = {"low_gain", "high_gain", "gp", "gp_fixed", "tuned_pd", "ppo", "sac", "ppo_residual", "sac_residual"}
    assert {r["controller"] for r in rows} == ctrls and len(rows) == len(ctrls)
    for r in rows:  # every per-run metric is finite
        for k in ("sae", "max_force", "ticks", "duration_s", "sae_per_tick", "return"):
            assert math.isfinite(float(r[k])), (r["controller"], k, r[k])
        assert int(r["ticks"]) > 0 and r["failure"] in ("True", "False")
    res = json.loads((out / "results.json").read_text())
    assert set(res["study"]) == ctrls
    for c, s in res["study"].items():
        for k in ("max_force_mean", "sae_per_tick_mean", "intra_subject_std", "inter_subject_std", "completed_fraction"):
            assert math.isfinite(s[k]), (c, k)
        # SAE over completed runs: finite exactly when a run completed (failed runs are reported, not hidden)
        assert math.isfinite(s["sae_mean"]) == (s["failures"] < s["runs"]), c
    assert math.isfinite(res["gp_beats_low_gain_fraction"]) and 0 <= res["gp_beats_low_gain_fraction"] <= 1
    t = res["gp_update_predict"]
    assert t["ticks"] > 0 and math.isfinite(t["p99_us"]) and t["p99_us"] > 0
    assert res["rl"]["ppo"]["timesteps"] >= 256 and res["rl"]["sac"]["timesteps"] >= 200
    md = (out / "summary.md").read_text()
    assert "Do the paper's findings hold" in md and "| GP |" in md

    # rerun (in process) evaluating the saved policies without retraining
    from rehyb_envs.study.cli import main

    out2 = tmp_path / "reuse"
    res2 = main([*SHORT, "--residual-rl", "--load-policies", str(out / "policies"), "--out", str(out2)])
    assert res2["rl"]["ppo"]["loaded"] is True and res2["rl"]["sac"]["loaded"] is True
    assert (out2 / "policies" / "ppo" / "policy.zip").is_file()
    # re-evaluating the saved policies gives identical metrics
    rows1 = {(r["participant"], r["controller"]): r for r in csv.DictReader(open(out / "runs.csv"))}
    rows2 = {(r["participant"], r["controller"]): r for r in csv.DictReader(open(out2 / "runs.csv"))}
    for c in ("ppo", "sac", "ppo_residual", "sac_residual"):
        k = next(key for key in rows1 if key[1] == c)
        assert rows2[k]["sae"] == rows1[k]["sae"] and rows2[k]["max_force"] == rows1[k]["max_force"], c
