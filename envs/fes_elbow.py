"""``rehyb/FESElbow-v0``: an elbow flexed by functional electrical stimulation (FES).

Physical model
--------------
* Rigid body: ``envs/assets/fes_elbow.xml`` (MuJoCo, 1 ms step): one hinge, forearm + hand from
  Dempster's table via Winter (1.54 kg, CoM 0.174 m, I_com 0.022 kg m^2), gravity 9.81 m/s^2,
  upper arm vertical. q = 0 is the forearm hanging down, q > 0 flexion (range 0 .. 2.53 rad).
* Muscle: the hidden elbow flexor of :mod:`rehyb_envs.fes_muscle` (Veltink recruitment curve,
  first-order activation, Riener fatigue/recovery, De Groote force-length/velocity, passive
  tissue), integrated at the MuJoCo rate and applied as a generalised force. The stimulation-to-
  torque map is not observable and drifts with fatigue during the therapy session.

Spaces
------
* Action ``Box([0], [stim_max], (1,), float32)``: the pulse amplitude [mA] (fixed pulse width and
  frequency ``muscle.freq``). Any finite value outside the bounds (up to the largest float64) is
  **clipped** (reported in ``info["action_clipped"]``); NaN/inf, complex or non-numeric input or a
  shape other than ``(1,)`` raise ``ValueError`` and leave the simulation untouched.
* Observation ``Box`` (``obs_dtype``, float64 default), 7 entries, the layout of
  :mod:`rehyb_envs.base` plus the last stimulation:
  ``[q, qd, q_ref, qd_ref, qdd_ref, t, stim_prev]`` (rad, rad/s, rad, rad/s, rad/s^2, s, mA).
  ``q`` and ``qd`` carry seeded Gaussian sensor noise (``obs_noise``); ``stim_prev`` is the
  stimulation that was applied over the last control interval (known to the stimulator).
  There is no fatigue, activation or muscle state in it: only what a clinician could measure.
* Reward: ``reward_tracking + reward_effort`` with ``reward_tracking = -|q - q_ref| / error_scale``
  and ``reward_effort = -effort_weight (stim / stim_max)^2`` (Python ``float``).
  Both terms are bounded below only by the joint range, and there is no failure mode, so no
  run can score better by ending early.
* Episode: the therapy session of ``session_duration`` seconds (``max_episode_steps`` control
  steps); it ends by truncation. There is no failure mode (the joint limit is anatomical and
  soft), ``terminated`` is always False. Calling ``step`` after truncation raises ``RuntimeError``.
* Reset options: ``{"q0": angle}`` (rad, scalar or ``[1]``, inside the joint range) replaces the
  start angle (no jitter); any other key or a bad value raise ``ValueError`` before anything is reset.

Reference: elbow flexion-extension ``q_ref(t) = ref_center - ref_amplitude cos(2 pi t / ref_period)``
(default 20 deg .. 89 deg, period 6 s as the paper's 6 s hand ellipse).

``info`` keys: ``tracking_error`` (|q - q_ref|, noise free), ``control_norm`` (|stim|),
``participant_id``, ``failure`` (False), ``q_ref``, ``qd_ref``, ``qdd_ref`` (at the new
observation time), ``qdd`` (the measured angular acceleration *at the new observation's state*,
e.g. from a forearm IMU, with seeded noise ``qdd_noise``; unlike :mod:`rehyb_envs.base` it pairs
with the new, not the previous, observation), ``u`` (applied action array), ``stimulation``
(applied, after clipping), ``action_clipped``, ``time``, ``reward_tracking``, ``reward_effort``,
``reward_failure`` (0).

Evaluation-only oracles (never use them in a controller): :meth:`FESElbowEnv.true_map` (the hidden
steady-state stimulation-to-torque map at the current fitness) and :meth:`FESElbowEnv.muscle_state`.
``env.unwrapped.dynamics`` is the known rigid-body model: this MJCF through
``rehyb_torch.dynamics.load_dynamics(..., backend="pinocchio")`` (``inverse_dynamics_np`` for one
state, torch ``[..., 1]`` methods; equal to the closed form :class:`rehyb_torch.fes.ElbowDynamics`).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from rehyb_envs.base import _NormalisedSpec, canonical_obs_dtype, validate_action
from rehyb_envs.fes_muscle import FESMuscle, MuscleParams, sample_muscle_params

__all__ = ["FESElbowEnv"]

_ASSET = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "fes_elbow.xml")


class FESElbowEnv(_NormalisedSpec, gym.Env):
    """FES-driven 1-DoF elbow (the module docstring has the physical model and the ``info`` keys).

    Action space:
        ``Box([0], [stim_max], (1,), float32)``: pulse amplitude [mA]; finite values outside the
        bounds are clipped (``info["action_clipped"]``), NaN/inf or a shape other than ``(1,)`` raise
        ``ValueError``.

    Observation space:
        ``Box(low, high, (7,))``: ``[q, qd, q_ref, qd_ref, qdd_ref, t, stim_prev]`` (rad, rad/s, rad,
        rad/s, rad/s^2, s, mA), bounded by ``low = (-1.5, -50, -1.5, -50, -500, 0, 0)``, ``high = (4, 50,
        4, 50, 500, session_duration + 1, stim_max)``; ``q`` and ``qd`` carry seeded sensor noise
        (``obs_noise``). No muscle state: only what a clinician could measure.

    Rewards:
        ``reward_tracking + reward_effort`` with ``reward_tracking = -|q - q_ref| / error_scale`` and
        ``reward_effort = -effort_weight (stim / stim_max)^2``; there is no failure mode, so no run
        scores better by ending early.

    Episode end:
        Truncated after the therapy session of ``session_duration`` seconds (9,000 steps at 50 Hz by
        default); ``terminated`` is always False (the joint limit is anatomical and soft).

    Transition info:
        Every ``step``'s ``info`` holds the finished transition: ``u`` ``[1]`` (and ``stimulation``,
        a float) the stimulation applied over the step after clipping [mA], and ``qdd`` the angular
        acceleration measured *at the new observation's* (noisy) state ``q, qd = obs[0], obs[1]``
        [rad/s^2] (an IMU reading; it pairs with the new observation, not with the previous one as in
        :mod:`rehyb_envs.base`), so a controller learns from ``(obs, info["qdd"])`` of one step alone.
        The noise-free state is not handed out (only what a clinician could measure).

    Arguments:
        muscle: hidden muscle parameters (:class:`MuscleParams` or a dict of its fields, the JSON
            form); default nominal, or drawn with :func:`sample_muscle_params` when ``patient_seed`` is given.
        patient_seed: seed of a sampled patient (ignored when ``muscle`` is given).
        control_rate: control frequency [Hz], a divisor of the 1 kHz simulation rate.
        session_duration: therapy session length [s] (episode truncation).
        stim_max: stimulator's maximum pulse amplitude [mA] (upper action bound).
        ref_center, ref_amplitude, ref_period: reference ``q_ref(t) = ref_center - ref_amplitude
            cos(2 pi t / ref_period)`` [rad, rad, s] (default 20 deg .. 89 deg every 6 s).
        obs_noise: standard deviations of the angle [rad] and velocity [rad/s] sensor noise.
        qdd_noise: standard deviation of the measured angular acceleration [rad/s^2].
        effort_weight: weight of the normalised stimulation in the reward.
        error_scale: tracking-error normaliser of the reward [rad].
        obs_dtype: ``"float64"`` (default) or ``"float32"`` (for RL libraries; numpy types accepted).
        render_mode: ``None`` or ``"rgb_array"`` (matplotlib drawing, headless).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(self, muscle: MuscleParams | dict | None = None, patient_seed: int | None = None,
                 control_rate: float = 50.0, session_duration: float = 180.0, stim_max: float = 60.0,
                 ref_center: float = 0.95, ref_amplitude: float = 0.6, ref_period: float = 6.0,
                 obs_noise: tuple[float, float] = (0.002, 0.01), qdd_noise: float = 0.1, effort_weight: float = 0.01,
                 error_scale: float = 0.1, obs_dtype: Any = np.float64, render_mode: str | None = None) -> None:
        super().__init__()
        if muscle is None:
            muscle = sample_muscle_params(patient_seed) if patient_seed is not None else MuscleParams()
        elif isinstance(muscle, dict):
            try:
                muscle = MuscleParams(**muscle)
            except TypeError as exc:
                raise ValueError(f"muscle dict must hold MuscleParams fields: {exc}") from exc
        if not isinstance(muscle, MuscleParams):
            raise ValueError(f"muscle must be a MuscleParams, got {type(muscle).__name__}")
        muscle.validate()
        self.model = mujoco.MjModel.from_xml_path(_ASSET)
        self.data = mujoco.MjData(self.model)
        sim_rate = 1.0 / self.model.opt.timestep
        if not (math.isfinite(control_rate) and control_rate > 0.0):
            raise ValueError(f"control_rate must be a positive number [Hz], got {control_rate}")
        n_sub = sim_rate / control_rate
        if abs(n_sub - round(n_sub)) > 1e-9 or round(n_sub) < 1:
            raise ValueError(f"control_rate must divide the {sim_rate:.0f} Hz simulation rate, got {control_rate}")
        for name, v in (("session_duration", session_duration), ("stim_max", stim_max), ("ref_period", ref_period)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a positive finite number, got {v}")
        lo, hi = self.model.jnt_range[0]
        if not (ref_amplitude >= 0.0 and lo <= ref_center - ref_amplitude and ref_center + ref_amplitude <= hi):
            raise ValueError(f"reference ref_center +- ref_amplitude must lie in the joint range [{lo}, {hi}] rad, "
                             f"got {ref_center} +- {ref_amplitude}")
        if len(obs_noise) != 2 or any((not math.isfinite(s)) or s < 0.0 for s in obs_noise):
            raise ValueError(f"obs_noise must be two finite stds >= 0 (angle, velocity), got {obs_noise}")
        if not (math.isfinite(qdd_noise) and qdd_noise >= 0.0):
            raise ValueError(f"qdd_noise must be a finite std >= 0, got {qdd_noise}")
        if not (math.isfinite(error_scale) and error_scale > 0.0):
            raise ValueError(f"error_scale must be a positive finite number [rad], got {error_scale}")
        obs_dtype = canonical_obs_dtype(obs_dtype)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")

        self.muscle_params = muscle
        self.muscle = FESMuscle(muscle)
        self.participant_id = f"fes-patient-{patient_seed}" if patient_seed is not None else "fes-nominal"
        self.control_rate = float(control_rate)
        self.dt = 1.0 / self.control_rate
        self.n_substeps = int(round(n_sub))
        self.session_duration = float(session_duration)
        self.max_steps = int(math.ceil(self.session_duration * self.control_rate - 1e-9))
        self.stim_max = float(stim_max)
        self.ref_center = float(ref_center)
        self.ref_amplitude = float(ref_amplitude)
        self.ref_period = float(ref_period)
        self.obs_noise = (float(obs_noise[0]), float(obs_noise[1]))
        self.qdd_noise = float(qdd_noise)
        self.effort_weight = float(effort_weight)
        self.error_scale = float(error_scale)
        self.obs_dtype = np.dtype(obs_dtype)
        self.render_mode = render_mode
        self._q_range = (float(lo), float(hi))

        self.action_space = spaces.Box(0.0, self.stim_max, shape=(1,), dtype=np.float32)
        big = np.array([4.0, 50.0, 4.0, 50.0, 500.0, self.session_duration + 1.0, self.stim_max])
        low = np.array([-1.5, -50.0, -1.5, -50.0, -500.0, 0.0, 0.0])
        self.observation_space = spaces.Box(low.astype(self.obs_dtype), big.astype(self.obs_dtype), dtype=self.obs_dtype)

        self._dynamics: Any = None
        self._steps = 0
        self._stim = 0.0
        self._done = True
        self._fig: Any = None

    # ------------------------------------------------------------------ reference and models
    def reference(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_ref, qd_ref, qdd_ref) of the flexion-extension reference at time ``t`` [s]."""
        w = 2.0 * math.pi / self.ref_period
        t = np.asarray(t, dtype=np.float64)
        a = self.ref_amplitude
        return self.ref_center - a * np.cos(w * t), a * w * np.sin(w * t), a * w * w * np.cos(w * t)

    @property
    def dynamics(self) -> Any:
        """Known rigid-body model of the elbow: the env's MJCF through the Pinocchio fast path of
        ``rehyb_torch.dynamics.load_dynamics`` (``H``, ``C``, ``g``, inverse dynamics; ``dof == 1``)."""
        if self._dynamics is None:
            from rehyb_torch.dynamics import load_dynamics

            self._dynamics = load_dynamics(_ASSET, backend="pinocchio")
        return self._dynamics

    def true_map(
        self, q: np.ndarray | float, qd: np.ndarray | float, stim: np.ndarray | float, mu: float | None = None
    ) -> np.ndarray:
        """Evaluation oracle: hidden steady-state stimulation [mA] -> joint torque [N m] map."""
        return self.muscle.static_map(q, qd, stim, mu)

    def muscle_state(self) -> dict[str, float]:
        """Evaluation oracle: hidden activation ``a`` and Riener fitness ``mu``."""
        return self.muscle.get_state()

    def patient_parameters(self) -> dict[str, float]:
        """The hidden patient's muscle parameters (printable)."""
        return asdict(self.muscle_params)

    # ------------------------------------------------------------------ gymnasium API
    @property
    def time(self) -> float:
        """Time since reset [s] (control ticks x dt)."""
        return self._steps * self.dt

    @property
    def max_episode_steps(self) -> int:
        """Control steps of one session (the env truncates itself there)."""
        return self.max_steps

    def _validate_options(self, options: dict | None) -> float | None:
        if options is None:
            return None
        if not isinstance(options, dict):
            raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
        unknown = sorted(map(str, set(options) - {"q0"}))
        if unknown:
            raise ValueError(f"unknown reset options {unknown}; FESElbowEnv accepts only 'q0' (start angle [rad])")
        if "q0" not in options:
            return None
        v = options["q0"]
        if np.iscomplexobj(v):
            raise ValueError("options['q0'] must be real, got a complex value")
        try:
            a = np.array(v, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ValueError("options['q0'] must be a finite angle [rad] (scalar or shape [1])") from exc
        lo, hi = self._q_range
        if a.shape != (1,) or not (math.isfinite(a[0]) and lo <= a[0] <= hi):
            raise ValueError(f"options['q0'] must be a finite angle in the joint range [{lo}, {hi}] rad (scalar or [1]), got {v!r}")
        return float(a[0])

    def _observe(self) -> np.ndarray:
        t = self.time
        q_ref, qd_ref, qdd_ref = self.reference(t)
        q = float(self.data.qpos[0]) + self.obs_noise[0] * float(self.np_random.standard_normal())
        qd = float(self.data.qvel[0]) + self.obs_noise[1] * float(self.np_random.standard_normal())
        obs = np.array([q, qd, q_ref, qd_ref, qdd_ref, t, self._stim], dtype=np.float64)
        return np.clip(obs, self.observation_space.low, self.observation_space.high).astype(self.obs_dtype)

    def _measured_qdd(self) -> float:
        # acceleration at the current state under the current muscle torque
        self.data.qfrc_applied[0] = self.muscle.torque(float(self.data.qpos[0]), float(self.data.qvel[0]))
        mujoco.mj_forward(self.model, self.data)
        return float(self.data.qacc[0]) + self.qdd_noise * float(self.np_random.standard_normal())

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Rested muscle (a = 0, mu = 1), arm at the reference start angle (+ seeded jitter) or at
        ``options["q0"]``; options are validated before anything is reset."""
        q_opt = self._validate_options(options)
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.muscle.reset()
        q0 = float(self.reference(0.0)[0]) + 0.01 * float(self.np_random.standard_normal())
        if q_opt is not None:
            q0 = q_opt
        self.data.qpos[0] = float(np.clip(q0, *self._q_range))
        self.data.qvel[0] = 0.0
        self._stim = 0.0
        self._steps = 0
        self._done = False
        qdd = self._measured_qdd()
        obs = self._observe()
        return obs, self._info(obs, qdd, 0.0, False)

    def _info(self, obs: np.ndarray, qdd: float, stim: float, clipped: bool) -> dict[str, Any]:
        t = self.time
        q_ref, qd_ref, qdd_ref = (float(v) for v in self.reference(t))
        err = float(self.data.qpos[0]) - q_ref
        return {"tracking_error": abs(err), "control_norm": abs(stim), "participant_id": self.participant_id,
                "failure": False, "q_ref": q_ref, "qd_ref": qd_ref, "qdd_ref": qdd_ref, "qdd": qdd,
                "reward_tracking": -abs(err) / self.error_scale,
                "reward_effort": -self.effort_weight * (stim / self.stim_max) ** 2, "reward_failure": 0.0,
                "u": np.array([stim]), "stimulation": stim, "action_clipped": clipped, "time": t}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Hold the stimulation ``action`` [mA] for one control interval (``n_substeps`` x 1 ms)."""
        if self._done:
            raise RuntimeError("FESElbowEnv.step called after the session ended (or before reset): call reset()")
        stim = float(validate_action(action, (1,))[0])  # stimulation [mA]; complex / NaN / inf / shape -> ValueError
        clipped = not (0.0 <= stim <= self.stim_max)
        stim = min(max(stim, 0.0), self.stim_max)

        sim_dt = float(self.model.opt.timestep)
        for _ in range(self.n_substeps):
            self.data.qfrc_applied[0] = self.muscle.torque(float(self.data.qpos[0]), float(self.data.qvel[0]))
            mujoco.mj_step(self.model, self.data)
            self.muscle.step(stim, sim_dt)
        self._stim = stim
        self._steps += 1
        qdd = self._measured_qdd()
        obs = self._observe()
        info = self._info(obs, qdd, stim, clipped)
        reward = float(info["reward_tracking"] + info["reward_effort"])
        truncated = self._steps >= self.max_steps
        self._done = truncated
        return obs, reward, False, bool(truncated), info

    # ------------------------------------------------------------------ rendering / pickling
    def render(self) -> np.ndarray | None:
        """``rgb_array``: a matplotlib side view (upper arm, forearm, dashed reference, stimulation bar)."""
        if self.render_mode is None:
            return None
        import matplotlib

        matplotlib.use("Agg", force=False)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        if self._fig is None:
            self._fig = Figure(figsize=(3.2, 3.2), dpi=80)
            FigureCanvasAgg(self._fig)
        fig = self._fig
        fig.clear()
        ax = fig.add_axes((0.05, 0.05, 0.9, 0.9))
        ax.set_xlim(-0.35, 0.35)
        ax.set_ylim(-0.35, 0.4)
        ax.set_aspect("equal")
        ax.axis("off")
        q = float(self.data.qpos[0])
        q_ref = float(self.reference(self.time)[0])
        L = 0.2555
        ax.plot([0.0, 0.0], [0.0, 0.3255], lw=8, color="0.5", solid_capstyle="round")
        ax.plot([0.0, L * math.sin(q_ref)], [0.0, -L * math.cos(q_ref)], "--", lw=2, color="tab:green")
        ax.plot([0.0, L * math.sin(q)], [0.0, -L * math.cos(q)], lw=6, color="tab:blue", solid_capstyle="round")
        ax.plot([0.0], [0.0], "ko", ms=6)
        frac = self._stim / self.stim_max
        ax.add_patch(matplotlib.patches.Rectangle((-0.3, -0.3), 0.05, 0.6 * frac, color="tab:orange"))
        ax.add_patch(matplotlib.patches.Rectangle((-0.3, -0.3), 0.05, 0.6, fill=False, ec="k"))
        ax.text(-0.3, 0.33, f"t={self.time:5.1f}s  I={self._stim:4.1f}mA", fontsize=7)
        fig.canvas.draw()
        buf = np.asarray(fig.canvas.buffer_rgba())
        return np.ascontiguousarray(buf[..., :3])

    def close(self) -> None:
        self._fig = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_fig"] = None
        state["_dynamics"] = None
        return state
