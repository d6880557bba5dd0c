"""The simulated user study of paper 1 Sec. V on ``rehyb/Manipulandum-v0``.

- :mod:`rehyb_envs.study.config`: :class:`~rehyb_envs.study.config.StudyConfig`, every knob of the
  study (small default and ``full_scale``).
- :mod:`rehyb_envs.study.experiment`: controllers (CTC + PD, CTC + PD + online LoG-GP
  feedforward, SB3 policies), run loop, tuned-PD search, RL baselines, adaptation protocol,
  safety table and the study driver :func:`~rehyb_envs.study.experiment.run_study`.
- :mod:`rehyb_envs.study.metrics`: seeded schedule, SAE / max force, intra- and inter-subject
  spread, KPI fractions, adaptation metrics (numpy/torch only, no environment).
- :mod:`rehyb_envs.study.report`: ``summary.md``, PNG figures, ``runs.csv``, ``results.json``.

:mod:`rehyb_envs.study.cli` is the command line (``train/study.py`` runs it). The
submodules are imported on first use, so ``import rehyb_envs.study`` is cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["StudyConfig", "cli", "config", "experiment", "metrics", "report", "run_study"]

_SUBMODULES = ("cli", "config", "experiment", "metrics", "report")


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name == "StudyConfig":
        return importlib.import_module(f"{__name__}.config").StudyConfig
    if name == "run_study":
        return importlib.import_module(f"{__name__}.experiment").run_study
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
