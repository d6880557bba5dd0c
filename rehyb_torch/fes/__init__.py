"""rehyb_torch.fes: learning the patient's FES stimulation map online under fatigue.

* :func:`elbow_inverse_dynamics` -- known 1-DoF elbow inverse dynamics (paper eq. (11)) of the env's
  MJCF model (``rehyb_torch.dynamics.load_dynamics``); :class:`ElbowDynamics` -- the same in closed
  form (the tests' oracle);
* :class:`RecruitmentCurveMap` -- session-start recruitment-curve calibration (fixed baseline);
* :class:`OnlineStimulationMap` -- LoG-GP residual on the calibration prior, learned every tick,
  with inverse and uniform error bound (paper 1 Sec. III-B, paper 3 eqs. (9)-(12));
* :class:`MapController` -- CTC + PD (paper eqs. (14)-(15)) through a stimulation map, with
  bounds, rate limit and the error-bound fallback; :class:`PIDStimController` -- model-free PID;
* :class:`TherapySession` -- the session (calibration staircase, then a controller) as one policy of
  :func:`rehyb_torch.control.run_episode`; :func:`run_session`, :func:`session_metrics` --
  therapy-session harness and its numbers (no gymnasium import).

See ``docs/fes.md``.
"""

from rehyb_torch.fes.calibration import RecruitmentCurveMap, staircase_levels
from rehyb_torch.fes.controller import MapController, PIDStimController, StimulationSafety, parse_observation
from rehyb_torch.fes.elbow import ElbowDynamics, elbow_inverse_dynamics
from rehyb_torch.fes.session import (
    TherapySession,
    feedback_delay,
    measurement_noise,
    run_session,
    session_metrics,
    window_rmse,
)
from rehyb_torch.fes.stim_map import OnlineStimulationMap

__all__ = ["ElbowDynamics", "elbow_inverse_dynamics", "RecruitmentCurveMap", "staircase_levels", "OnlineStimulationMap",
           "MapController", "PIDStimController", "StimulationSafety", "parse_observation", "TherapySession",
           "run_session", "session_metrics", "feedback_delay", "measurement_noise", "window_rmse"]
