"""Networked online learning with LoG-GPs under memory, bandwidth and delay limits (paper 3).

See ``docs/networked.md``. Main entry points:

* :class:`NetworkedLoGGP` -- local/cloud LoG-GP with Algorithms 1-3, Lemma 2 and Theorem 2;
* :class:`LocalStore`, :class:`RemoteStore`, :class:`Transport`, :class:`SimulatedLink` -- stores and channel;
* :class:`ShapedLink` (token bucket + delay queue), :class:`FaultyLink` (fault injection);
* :mod:`rehyb_torch.networked.remote` / :mod:`rehyb_torch.networked.server` -- the remote store as
  a ZeroMQ service with SQLite persistence (``python -m rehyb_torch.networked.server --db PATH --bind ADDR``);
* :class:`TrackingErrorBound` -- Theorem 3 (eqs. (20)-(22));
* :mod:`rehyb_torch.networked.experiment` -- the closed-loop experiment of Sec. V (MuJoCo plant).
"""

import importlib
from typing import Any

# Lazy exports: ``python -m rehyb_torch.networked.server`` (and its ``--help``) must not import torch.
_EXPORTS: dict[str, str] = {
    "FaultyLink": "store",
    "GPHyper": "rehyb_torch.loggp.leaf",
    "InvariantError": "scheme",
    "LeafGP": "rehyb_torch.loggp.leaf",
    "LocalStore": "store",
    "MemoryBudgetError": "store",
    "Message": "store",
    "NetworkConfig": "scheme",
    "NetworkedLoGGP": "scheme",
    "RemoteStore": "store",
    "SampleBuffer": "store",
    "ShapedLink": "store",
    "SimulatedLink": "store",
    "TokenBucket": "store",
    "TrackingErrorBound": "bounds",
    "Transport": "store",
    "TransportError": "store",
    "TreeStructure": "rehyb_torch.loggp.tree",
    "active_models": "scheme",
    "aggregate": "rehyb_torch.loggp.leaf",
    "aggregate_batch": "rehyb_torch.loggp.leaf",
    "ball_radius": "bounds",
    "certified_mean_lipschitz": "bounds",
    "reference_box_width": "bounds",
    "error_dynamics_matrices": "bounds",
    "interval_for_period": "bounds",
    "lemma2_min_interval": "bounds",
    "sample_ball": "bounds",
    "theorem2_threshold": "bounds",
}


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'rehyb_torch.networked' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod if "." in mod else f"rehyb_torch.networked.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_EXPORTS))


__all__ = [
    "FaultyLink",
    "GPHyper",
    "InvariantError",
    "LeafGP",
    "LocalStore",
    "MemoryBudgetError",
    "Message",
    "NetworkConfig",
    "NetworkedLoGGP",
    "RemoteStore",
    "SampleBuffer",
    "ShapedLink",
    "SimulatedLink",
    "TokenBucket",
    "TrackingErrorBound",
    "Transport",
    "TransportError",
    "TreeStructure",
    "active_models",
    "aggregate",
    "aggregate_batch",
    "ball_radius",
    "certified_mean_lipschitz",
    "error_dynamics_matrices",
    "interval_for_period",
    "lemma2_min_interval",
    "reference_box_width",
    "sample_ball",
    "theorem2_threshold",
]
