"""rehyb-torch: Gaussian-process system identification and learning control for rehabilitation
robotics.

Subpackages are imported lazily (``rehyb_torch.gp``, ``rehyb_torch.loggp``, ...), so importing the
top-level package is cheap and never pulls in gymnasium or MuJoCo.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_SUBPACKAGES = ("gp", "loggp", "lagrangian", "stable", "networked", "dynamics", "control", "fes")

__all__ = ["__version__", *_SUBPACKAGES]


def __getattr__(name: str) -> Any:
    if name in _SUBPACKAGES:
        return importlib.import_module(f"rehyb_torch.{name}")
    raise AttributeError(f"module 'rehyb_torch' has no attribute {name!r}")
