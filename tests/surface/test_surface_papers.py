"""``python -m rehyb_torch`` prints where each paper's method lives, from the one table in
``rehyb_torch.papers``; every module, script, page and benchmark it names exists."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

from rehyb_torch.papers import PAPERS, SHARED

ROOT = Path(__file__).resolve().parents[2]
ALL = PAPERS + SHARED


def test_python_m_rehyb_torch_prints_every_paper_with_its_places():
    r = subprocess.run([sys.executable, "-m", "rehyb_torch"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    for s in ALL:
        block = r.stdout.split(f"{s.key}: {s.title}\n", 1)
        assert len(block) == 2, s.key
        entry = block[1].split("\n\n", 1)[0]
        for item in (*s.modules, *s.train, *s.docs, *s.benchmarks):
            assert item in entry, (s.key, item)


def test_paper_titles_are_those_of_the_references_page():
    refs = (ROOT / "docs" / "references.md").read_text()
    for s in PAPERS:
        title = s.title.split(", ", 1)[1] if s.key == "deliverable" else s.title
        assert title in refs, s.key


def test_every_named_module_and_file_exists():
    for s in ALL:
        for m in s.modules:
            assert importlib.util.find_spec(m) is not None, (s.key, m)
        for f in (*s.train, *s.docs, *s.benchmarks):
            assert (ROOT / f).is_file(), (s.key, f)


def test_every_experiment_script_and_docs_page_is_in_the_table():
    named = {f for s in ALL for f in (*s.train, *s.docs)}
    scripts = {p.relative_to(ROOT).as_posix() for p in ROOT.glob("train/*.py")}
    pages = {p.relative_to(ROOT).as_posix() for p in ROOT.glob("docs/*.md")} - {"docs/references.md"}
    assert scripts <= named, sorted(scripts - named)
    assert pages <= named, sorted(pages - named)
