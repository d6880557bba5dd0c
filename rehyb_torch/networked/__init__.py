"""Networked online learning with LoG-GPs under memory, bandwidth and delay limits (paper 3).

See ``docs/networked.md``. Main entry points:

* :class:`NetworkedLoGGP` -- local/cloud LoG-GP with Algorithms 1-3, Lemma 2 and Theorem 2;
* :class:`LocalStore`, :class:`RemoteStore`, :class:`Transport`, :class:`SimulatedLink` -- stores and channel;
* :class:`TrackingErrorBound` -- Theorem 3 (eqs. (20)-(22));
* :mod:`rehyb_torch.networked.experiment` -- the closed-loop experiment of Sec. V (MuJoCo plant).
"""

from rehyb_torch.networked.bounds import (
    TrackingErrorBound,
    ball_radius,
    beta_eq11,
    error_dynamics_matrices,
    interval_for_period,
    lemma2_min_interval,
    sample_ball,
    theorem2_threshold,
)
from rehyb_torch.networked.scheme import NetworkConfig, NetworkedLoGGP, active_models
from rehyb_torch.networked.store import (
    LocalStore,
    MemoryBudgetError,
    Message,
    RemoteStore,
    SampleBuffer,
    SimulatedLink,
    Transport,
)
from rehyb_torch.networked.tree import GPHyper, LeafGP, TreeStructure, aggregate, aggregate_batch

__all__ = [
    "GPHyper",
    "LeafGP",
    "TreeStructure",
    "aggregate",
    "aggregate_batch",
    "LocalStore",
    "RemoteStore",
    "MemoryBudgetError",
    "Message",
    "SampleBuffer",
    "SimulatedLink",
    "Transport",
    "TrackingErrorBound",
    "error_dynamics_matrices",
    "lemma2_min_interval",
    "interval_for_period",
    "theorem2_threshold",
    "ball_radius",
    "beta_eq11",
    "sample_ball",
    "NetworkConfig",
    "NetworkedLoGGP",
    "active_models",
]
