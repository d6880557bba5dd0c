"""Model-based controllers: computed torque + PD + learned feedforward (paper 1 eqs. (13)-(15)),
feedback linearisation (paper 3 eq. (19)), saturation and the gain presets of paper 1 Table I;
the one closed-loop driver of every experiment (:func:`run_episode`, :class:`Policy`,
:class:`Transition`, :class:`ObsPolicy`; ``rehyb_torch.control.loop``).

``rehyb_torch.control.online_learning`` (the paper 1 online-learning loop) is maintained by the
study area and imported explicitly.
"""

from rehyb_torch.control.ctc import (
    CTCPD,
    MAX_ABS_INPUT,
    FeedbackLinearization,
    default_features,
    saturate,
    split_observation,
)
from rehyb_torch.control.gains import GAINS_TABLE_I, PDGains
from rehyb_torch.control.loop import EpisodeResult, ObsPolicy, Policy, Transition, evaluate_policy, run_episode

__all__ = ["CTCPD", "EpisodeResult", "MAX_ABS_INPUT", "FeedbackLinearization", "GAINS_TABLE_I", "ObsPolicy", "PDGains",
           "Policy", "Transition", "default_features", "evaluate_policy", "run_episode", "saturate",
           "split_observation"]
