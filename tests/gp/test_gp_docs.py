"""The code examples in docs/gp.md run as written."""

from __future__ import annotations

import pathlib
import re

import torch

DOC = pathlib.Path(__file__).resolve().parents[2] / "docs" / "gp.md"


def test_docs_examples_run():
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) >= 2
    ns: dict = {}
    exec(compile("\n".join(blocks), str(DOC), "exec"), ns)
    assert ns["mean"].shape == (5, 2) and ns["eta"].shape == (5, 2)
    assert torch.isfinite(ns["eta"]).all() and (ns["eta"] > 0).all()
