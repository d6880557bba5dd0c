"""Benchmark: the shape of the code base, measured from the source tree.

    python benchmarks/architecture.py              # everything (about 10-30 s: one --help per script)
    python benchmarks/architecture.py --no-help    # skip the --help timings

Measures
    library_lines          physical lines of the library's Python files (rehyb_torch/ and envs/,
                           installed as rehyb_torch and rehyb_envs);
    largest_module_lines   lines of its largest module (named in the table);
    library_statements     Python statements of the same files (``ast.stmt`` nodes: a docstring is
                           one, a call spread over five lines is one), a size that reformatting
                           cannot change;
    help_seconds_max       slowest ``python SCRIPT --help`` (wall clock of a fresh interpreter) over
                           every train/*.py and benchmarks/*.py;
    issue_refs_in_package  references to the project's issue tracker (the word "issue" or a hash
                           sign directly followed by a number) or to the sibling "shared" folder
                           outside the repository, in rehyb_torch/, envs/, docs/ (except docs/dev/,
                           the process notes), train/ and benchmarks/: text a user of the package
                           cannot follow (should be 0);
    ruff_clean             ``ruff check .`` finds nothing (ruff from the dev extra).

Prints the tables, then ends stdout with one JSON line ``{"bench": "architecture", ...}``.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = ("rehyb_torch", "envs")
SCANNED = ("rehyb_torch", "envs", "docs", "train", "benchmarks")
TEXT_SUFFIXES = {".py", ".md", ".rst", ".txt", ".toml", ".cfg", ".xml", ".json"}
REF_PATTERNS = (
    re.compile(r"(?<![a-z])issues?[ _#-]?(point )?\d+", re.I),  # the word, then a number (also inside identifiers)
    re.compile(r"(?<![\w&/#])#\d{1,4}\b"),  # a GitHub-style hash reference (not a hex colour)
    re.compile(r"\.\./shared\b"),  # the sibling folder outside the repository
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="benchmarks/architecture.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=ROOT, help="source tree to measure (default: this repository)")
    p.add_argument("--no-help", action="store_true", help="skip the --help timings (help_seconds_max: null)")
    p.add_argument("--no-ruff", action="store_true", help="skip ruff (ruff_clean: null)")
    p.add_argument("--top", type=int, default=8, help="largest modules listed in the table")
    return p


def _files(root: Path, top: str, suffixes: set[str]) -> list[Path]:
    base = root / top
    return sorted(p for p in base.rglob("*") if p.is_file() and p.suffix in suffixes
                  and "__pycache__" not in p.parts and not p.name.endswith(".egg-info"))


def module_lines(root: Path) -> dict[str, int]:
    """Physical lines of every Python file of the library, by path relative to ``root``."""
    return {p.relative_to(root).as_posix(): len(p.read_text(encoding="utf-8").splitlines())
            for top in LIBRARY for p in _files(root, top, {".py"})}


def module_statements(root: Path) -> dict[str, int]:
    """Statements (``ast.stmt`` nodes, nested ones included) of every Python file of the library."""
    return {p.relative_to(root).as_posix(): sum(isinstance(n, ast.stmt) for n in ast.walk(ast.parse(p.read_text(encoding="utf-8"))))
            for top in LIBRARY for p in _files(root, top, {".py"})}


def issue_refs(root: Path) -> list[tuple[str, int, str]]:
    """``(path, line, match)`` of every tracker or outside-path reference in the shipped text."""
    hits = []
    for top in SCANNED:
        for p in _files(root, top, TEXT_SUFFIXES):
            rel = p.relative_to(root).as_posix()
            if rel.startswith("docs/dev/"):
                continue
            for i, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
                hits += [(rel, i, m.group(0)) for pat in REF_PATTERNS for m in pat.finditer(line)]
    return hits


def help_seconds(root: Path) -> dict[str, float]:
    """Wall clock of ``python SCRIPT --help`` per script (fresh interpreter each, run from ``root``)."""
    out = {}
    for p in sorted([*root.glob("train/*.py"), *root.glob("benchmarks/*.py")]):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, str(p), "--help"], capture_output=True, text=True, cwd=root, timeout=300)
        wall = time.perf_counter() - t0
        rel = p.relative_to(root).as_posix()
        if r.returncode != 0 or "usage:" not in r.stdout:
            print(f"# {rel} --help failed (rc {r.returncode}): {r.stderr.strip()[-300:]}", file=sys.stderr)
            wall = float("inf")
        out[rel] = wall
    return out


def ruff_clean(root: Path) -> tuple[bool | None, str]:
    try:
        r = subprocess.run([sys.executable, "-m", "ruff", "check", "."], capture_output=True, text=True, cwd=root,
                           timeout=300)
    except OSError as e:  # pragma: no cover
        return None, str(e)
    if r.returncode not in (0, 1):  # 2: ruff missing or crashed
        return None, (r.stderr or r.stdout).strip()[-300:]
    return r.returncode == 0, (r.stdout.strip().splitlines() or [""])[-1]


def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    root = args.root.resolve()
    t0 = time.perf_counter()
    lines = module_lines(root)
    stmts = module_statements(root)
    largest = max(lines, key=lines.get) if lines else None
    print(f"library: {len(lines)} modules, {sum(lines.values())} lines, {sum(stmts.values())} statements "
          f"({', '.join(f'{t}/' for t in LIBRARY)})")
    print(f"{'module':<48}{'lines':>7}{'stmts':>7}")
    for m in sorted(lines, key=lines.get, reverse=True)[:args.top]:
        print(f"{m:<48}{lines[m]:>7}{stmts[m]:>7}")
    refs = issue_refs(root)
    print(f"\nissue / outside-path references in {', '.join(f'{t}/' for t in SCANNED)} (docs/dev/ excluded): {len(refs)}")
    for rel, i, m in refs:
        print(f"  {rel}:{i}: {m}")
    helps: dict[str, float] = {}
    if not args.no_help:
        helps = help_seconds(root)
        print(f"\n{'script --help':<48}{'wall [s]':>9}")
        for s, w in sorted(helps.items(), key=lambda kv: -kv[1]):
            print(f"{s:<48}{w:>9.2f}")
    clean, note = (None, "skipped") if args.no_ruff else ruff_clean(root)
    print(f"\nruff check .: {note}")
    line = {
        "bench": "architecture",
        "library_lines": sum(lines.values()),
        "library_modules": len(lines),
        "library_statements": sum(stmts.values()),
        "largest_module": largest,
        "largest_module_lines": lines[largest] if largest else 0,
        "help_seconds_max": max(helps.values()) if helps else None,
        "help_slowest": max(helps, key=helps.get) if helps else None,
        "help_scripts": len(helps),
        "issue_refs_in_package": len(refs),
        "ruff_clean": clean,
        "loadavg": list(os.getloadavg()),
        "wall_s": time.perf_counter() - t0,
    }
    if line["help_seconds_max"] == float("inf"):
        line["help_seconds_max"] = None  # a --help failed (printed above); JSON has no infinity
    print(json.dumps(line))
    return line


if __name__ == "__main__":
    main()
