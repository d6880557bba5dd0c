"""``benchmarks/architecture.py``: its numbers against independent counts, its reference detector on
a synthetic tree, and the repository itself free of tracker and outside-path references."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "benchmarks" / "architecture.py"


def _run(*args: str) -> dict:
    r = subprocess.run([sys.executable, str(BENCH), *args], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    line = json.loads(r.stdout.strip().splitlines()[-1])
    assert line["bench"] == "architecture"
    return line


def test_detector_and_counts_on_a_synthetic_tree(tmp_path):
    files = {
        "rehyb_torch/a.py": "x = 1  # see issue 7\ny = 2\n",
        "rehyb_torch/sub/b.py": "p = '../shared/notes.md'\n",
        "envs/c.py": "COLOR = '#1f77b4'\nz = 3",  # a colour, no trailing newline
        "docs/page.md": "Fixed in #12.\n## Heading\n",
        "docs/dev/notes.md": "issue 9 (process notes are not scanned)\n",
        "train/t.py": "label = 'loggp_issue3'\n",
        "rehyb_torch/d.py": 'def f(a,\n      b):\n    """Doc."""\n    return g(\n        a,\n        b,\n    )\n',  # 3 statements on 7 lines
        "tests/x.py": "issue 5 (tests are not scanned)\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    line = _run("--root", str(tmp_path), "--no-help", "--no-ruff")
    assert line["issue_refs_in_package"] == 4  # issue 7, ../shared, #12, loggp_issue3
    assert line["library_lines"] == 2 + 1 + 2 + 7 and line["library_modules"] == 4
    # statements: 2 (a.py) + 1 (b.py) + 2 (c.py) + def, docstring, return (d.py)
    assert line["library_statements"] == 2 + 1 + 2 + 3
    assert line["largest_module_lines"] == 7 and line["ruff_clean"] is None and line["help_seconds_max"] is None


def test_repository_is_clean_and_counted():
    line = _run("--no-help")
    assert line["issue_refs_in_package"] == 0
    assert line["ruff_clean"] is True
    lines = {p: p.read_bytes().count(b"\n") + (not p.read_bytes().endswith(b"\n") and p.stat().st_size > 0)
             for top in ("rehyb_torch", "envs") for p in (ROOT / top).rglob("*.py") if "__pycache__" not in p.parts}
    assert line["library_lines"] == sum(lines.values()) and line["library_modules"] == len(lines)
    assert line["largest_module_lines"] == max(lines.values())
