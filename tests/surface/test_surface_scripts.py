"""The command-line surface: every ``train/`` and ``benchmarks/`` script answers ``--help`` fast and
without the heavy imports, the ``train/`` scripts write one report naming scheme, no test or
benchmark edits ``sys.path``, and CI runs the README's test command."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = sorted([*ROOT.glob("train/*.py"), *ROOT.glob("benchmarks/*.py")])
HELP_SECONDS = 3.0
# imported only after argument parsing: each costs from 0.3 s (scipy) to seconds (torch) at start-up
HEAVY = {"torch", "mujoco", "matplotlib", "scipy", "stable_baselines3", "pinocchio", "gpytorch", "sklearn", "ray",
         "pytorch_kinematics"}


def _help(script: Path) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-X", "importtime", str(script), "--help"], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    return time.perf_counter() - t0, r


def test_every_script_is_found():
    names = {p.relative_to(ROOT).as_posix() for p in SCRIPTS}
    assert {"train/study.py", "train/lgp.py", "benchmarks/study.py", "benchmarks/loggp.py"} <= names


def test_help_answers_fast_without_heavy_imports():
    """One ``--help`` per script (``python -X importtime``: wall time includes interpreter start-up and
    the import log); the slowest must stay under 3 s, and none may import torch, MuJoCo, matplotlib,
    ... before its arguments are parsed (that is what keeps it fast on any machine)."""
    seconds = {}
    for script in SCRIPTS:
        wall, r = _help(script)
        name = script.relative_to(ROOT).as_posix()
        assert r.returncode == 0, (name, r.stderr[-2000:])
        assert "usage:" in r.stdout and "--help" in r.stdout, name
        imported = {m.group(1).split(".")[0] for m in re.finditer(r"^import time:.*\|\s+([\w.]+)\s*$", r.stderr, re.M)}
        assert imported, "no -X importtime log: cannot check the imports"
        assert not (imported & HEAVY), (name, sorted(imported & HEAVY))
        seconds[name] = wall
    slowest = max(seconds, key=seconds.get)
    assert seconds[slowest] < HELP_SECONDS, (slowest, seconds)


# --------------------------------------------------------------------------- report naming scheme
REPORT_FILES = {"summary.md", "results.json", "runs.csv"}
OLD_NAMES = {"summary.json", "metrics.json", "results.md", "table.md", "timeseries.csv", "results.csv", "tracking.csv"}
# where each train/ script's report writer lives (the script itself unless it is a thin CLI)
WRITERS = {"study.py": ["envs/study/experiment.py"]}


def _file_names(path: Path) -> set[str]:
    """String constants of a module that name a .md / .json / .csv file."""
    tree = ast.parse(path.read_text())
    return {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
            and re.fullmatch(r"[\w-]+\.(md|json|csv)", n.value)}


@pytest.mark.parametrize("script", sorted(p.name for p in ROOT.glob("train/*.py")))
def test_train_script_writes_the_shared_report_names(script):
    names = set().union(*(_file_names(ROOT / w) for w in WRITERS.get(script, [f"train/{script}"])))
    assert REPORT_FILES <= names, (script, sorted(REPORT_FILES - names))
    assert not names & OLD_NAMES, (script, sorted(names & OLD_NAMES))


def test_readme_names_the_report_files():
    readme = (ROOT / "README.md").read_text()
    assert all(f"`{f}`" in readme for f in REPORT_FILES)


# --------------------------------------------------------------------------- no sys.path edits
def _sys_path_edits(path: Path) -> list[int]:
    """Lines that call or assign ``sys.path`` (``sys.path.insert``, ``sys.path = ...``, ``sys.path += ...``)."""
    tree = ast.parse(path.read_text())
    hits = []
    for n in ast.walk(tree):
        target = None
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute):
            target = n.func.value
        elif isinstance(n, (ast.Assign, ast.AugAssign)):
            target = n.targets[0] if isinstance(n, ast.Assign) else n.target
        if (isinstance(target, ast.Attribute) and target.attr == "path" and isinstance(target.value, ast.Name)
                and target.value.id == "sys"):
            hits.append(n.lineno)
    return sorted(hits)


def test_sys_path_detector_finds_an_edit(tmp_path):
    f = tmp_path / "x.py"
    f.write_text("import sys\nsys.path.insert(0, 'train')\nsys.path += ['a']\nprint(sys.path)\n")
    assert _sys_path_edits(f) == [2, 3]


def test_no_sys_path_edits_in_tests_benchmarks_or_train():
    offenders = {p.relative_to(ROOT).as_posix(): lines for d in ("tests", "benchmarks", "train")
                 for p in (ROOT / d).rglob("*.py") if (lines := _sys_path_edits(p))}
    assert not offenders, offenders


# --------------------------------------------------------------------------- CI = README
def test_ci_runs_the_readme_test_command_verbatim():
    """``.ci/run`` runs the README's second command (install with the dev extra, ruff, pytest)."""
    blocks = re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    command = blocks[1].strip()
    assert "ruff check ." in command and "python -m pytest" in command
    assert command in (ROOT / ".ci" / "run").read_text().splitlines()
    pyproject = (ROOT / "pyproject.toml").read_text()
    dev = re.search(r"^dev = \[(.*?)^\]", pyproject, re.S | re.M).group(1)
    assert re.search(r'"ruff[=<>]', dev), "ruff must be in the dev extra"
