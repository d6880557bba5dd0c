"""Shared MuJoCo base class of the rehyb environments.

Spaces (``d`` = number of joints, ``D = 5 d + 1``):

* **Observation** ``Box(-inf, inf, (D,))``: ``[q (d), qd (d), q_ref (d), qd_ref (d), qdd_ref (d), t (1)]``
  in physical units (m or rad, per second, per second squared, seconds), ``float64`` by default
  (``obs_dtype="float32"`` or ``np.float32`` for RL libraries).
* **Action** ``Box(-u_max, u_max, (d,), float32)``: joint forces [N] / torques [N m]. Any finite
  action outside the box (up to the largest float64) is clipped to it (``info["action_clipped"] =
  True``); NaN/inf, complex numbers, non-numeric input or a wrong shape raise ``ValueError`` and
  leave the simulation untouched. Normalised ``[-1, 1]`` actions: :func:`rehyb_envs.wrappers.normalized_actions`.
* **Reward** (bounded per step, never pays for failing)::

      r = reward_alive + reward_tracking + reward_effort + reward_failure
      reward_alive    = c_max = tracking_cap + effort_weight d            (every step)
      reward_tracking = -min(||q - q_ref|| / error_scale, tracking_cap)   (in [-tracking_cap, 0])
      reward_effort   = -effort_weight ||u / u_max||^2                    (in [-effort_weight d, 0])
      reward_failure  = -(failure_penalty + N c_max) on the step that hits a safety limit, else 0

  so every step of a run that goes on pays ``r in [0, c_max]`` and a completed run (``N`` =
  ``max_episode_steps`` steps) returns ``>= 0``, while a run that fails at step ``k <= N`` returns
  ``<= k c_max - N c_max - failure_penalty <= -failure_penalty < 0``: **every failed run scores
  below every completed run**, whatever the controllers. All terms are in ``info``.
* **Termination**: ``terminated`` when a joint leaves its safety limit (``info["failure"] = True``,
  paper 1's safety shutdown) or the state becomes non-finite; ``truncated`` at the end of the
  reference (after :attr:`RehybMujocoEnv.max_episode_steps` steps; the registered ids carry the
  default configuration's value). ``step`` after either raises ``RuntimeError`` until ``reset``.
* **Reset options**: ``{"q0": [d], "qd0": [d]}`` (finite; ``q0`` strictly inside the safety limits).
  Any other key, a wrong shape or a non-finite value raise ``ValueError`` *before* anything is
  reset (the previous episode, its RNG and the simulation stay as they were).

The human interaction ``f_i`` (:mod:`rehyb_envs.patients`) and the action are held constant over
one control interval (zero-order hold) while MuJoCo integrates ``n_substeps`` device steps.

**The finished transition** is in the ``info`` of every ``step``, so a learner needs no one-tick
buffer (:func:`rehyb_torch.control.run_episode` hands it out as a ``Transition``):
``info["q_prev"]``, ``info["qd_prev"]`` ``[d]`` (float64, noise free) are the state the step started
from (the previous observation's ``q, qd``), ``info["u"]`` ``[d]`` the force applied over the step
(after clipping) and ``info["qdd"]`` ``[d]`` the mean acceleration over it ``(qd_{k+1} - qd_k) /
dt``, i.e. what a device obtains by numerical differentiation (paper 1 Assumption 2); so
``u - u_hat(q_prev, qd_prev, qdd)`` is the learning label of paper 1 eq. (12). After ``reset``
``q_prev, qd_prev`` are the start state and ``u = qdd = 0``. ``info["human_force"]`` is the true
``f_i`` (for validation only, never for control).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec

from rehyb_envs.patients import Participant, make_participants, no_participant
from rehyb_envs.references import Reference
from rehyb_torch.dynamics import load_dynamics

__all__ = ["RehybMujocoEnv", "ASSETS", "resolve_participant", "validate_action", "canonical_obs_dtype"]

ASSETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")


def canonical_obs_dtype(obs_dtype: Any) -> np.dtype:
    """``obs_dtype`` as a numpy dtype: ``np.float32``/``np.float64`` or the strings ``"float32"``/``"float64"``."""
    try:
        dt = np.dtype(obs_dtype)
    except TypeError as exc:
        raise ValueError(f"obs_dtype must be 'float32' or 'float64' (or the numpy types), got {obs_dtype!r}") from exc
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"obs_dtype must be 'float32' or 'float64' (or the numpy types), got {obs_dtype!r}")
    return dt


def is_participant(p: Any) -> bool:
    """Whether ``p`` is a participant model of :mod:`rehyb_envs.patients` (the legacy
    :class:`Participant` or the intermittent-control model): it has ``interaction``,
    ``initial_state``, ``dof`` and ``participant_id``."""
    return isinstance(p, Participant) or all(hasattr(p, a) for a in ("interaction", "initial_state", "dof", "participant_id"))


def resolve_participant(participant: Any, dof: int, default: Participant | None) -> Participant | None:
    """A :class:`Participant` from the env's ``participant`` kwarg.

    Accepts a ``Participant``, ``None`` (the env's default), or the JSON-serialisable forms
    ``"none"`` (no participant), ``"surrogate"`` and ``{"seed": s, "index": i}`` (the ``i``-th of
    ``make_participants(i + 1, seed=s)`` on 2-DoF Cartesian envs, of ``make_joint_participants(i + 1,
    dof, seed=s)`` on joint-space envs) so that ``env.spec.to_json()`` round-trips.
    """
    if participant is None:
        return default
    if is_participant(participant):
        return participant
    if isinstance(participant, str):
        if participant == "none":
            return no_participant(dof)
        if participant == "surrogate":
            from rehyb_envs.patients import surrogate_participant

            return surrogate_participant(dof) if default is None or default.feedback == "angle" else \
                surrogate_participant(dof, feedback="full")
        raise ValueError(f"participant must be a Participant, None, 'none', 'surrogate' or "
                         f"{{'seed': int, 'index': int}}, got {participant!r}")
    if isinstance(participant, dict):
        if set(participant) != {"seed", "index"} or not all(
                isinstance(participant[k], (int, np.integer)) and not isinstance(participant[k], bool) for k in participant):
            raise ValueError(f"participant dict must be {{'seed': int, 'index': int}}, got {participant!r}")
        seed, index = int(participant["seed"]), int(participant["index"])
        if index < 0:
            raise ValueError(f"participant['index'] must be >= 0, got {index}")
        if default is not None and default.feedback == "angle":
            return make_participants(index + 1, seed=seed)[index]
        from rehyb_envs.patients import make_joint_participants

        return make_joint_participants(index + 1, dof, seed=seed)[index]
    raise ValueError(f"participant must be a Participant, None, 'none', 'surrogate' or {{'seed': int, 'index': int}}, "
                     f"got {type(participant).__name__}")


def validate_action(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``action`` as a float64 array of ``shape``; ``ValueError`` for complex, non-numeric,
    wrong-shaped or non-finite input (huge finite values pass: the env clips them)."""
    if np.iscomplexobj(action):
        raise ValueError("action must be real; got a complex array (its imaginary part would be lost)")
    try:
        u = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"action must be a real numeric array of shape {shape}, got {type(action).__name__}") from exc
    if u.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {u.shape}")
    if not np.isfinite(u).all():
        raise ValueError("action must be finite (got NaN or inf); the simulation state is unchanged")
    return u


class _NormalisedSpec:
    """``spec`` attribute whose kwargs are stored JSON-serialisable (``obs_dtype`` as its name), so
    ``env.spec.to_json()`` works for ``obs_dtype=np.float32`` too."""

    _spec: EnvSpec | None = None

    @property
    def spec(self) -> EnvSpec | None:  # type: ignore[override]
        return self._spec

    @spec.setter
    def spec(self, value: EnvSpec | None) -> None:
        if value is not None and "obs_dtype" in value.kwargs:
            kw = dict(value.kwargs)
            kw["obs_dtype"] = canonical_obs_dtype(kw["obs_dtype"]).name
            value = dataclasses.replace(value, kwargs=kw)
        self._spec = value


class RehybMujocoEnv(_NormalisedSpec, gym.Env):
    """MuJoCo simulation of a device + human with a reference trajectory (see module docstring).

    Subclasses call ``super().__init__`` with the model file and their reference and implement
    :meth:`_draw` for ``render_mode="rgb_array"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, xml_file: str, reference: Reference, participant: Participant | None,
                 control_rate: float, u_max: np.ndarray, safety_limits: np.ndarray | None,
                 error_scale: float, effort_weight: float = 0.01, failure_penalty: float = 100.0,
                 init_noise: float = 0.0, obs_dtype: Any = np.float64, render_mode: str | None = None,
                 init_kwargs: dict | None = None, tracking_cap: float = 10.0) -> None:
        super().__init__()
        self._init_kwargs = dict(init_kwargs or {})
        self.xml_path = xml_file if os.path.isabs(xml_file) else os.path.join(ASSETS, xml_file)
        self.model = mujoco.MjModel.from_xml_path(self.xml_path)
        self.data = mujoco.MjData(self.model)
        self.dof = int(self.model.nv)
        if reference.dof != self.dof:
            raise ValueError(f"reference must have dof {self.dof}, got {reference.dof}")
        self.reference = reference
        self.participant = participant if participant is not None else no_participant(self.dof)
        if self.participant.dof != self.dof:
            raise ValueError(f"participant must have dof {self.dof}, got {self.participant.dof}")
        if not (control_rate > 0 and math.isfinite(control_rate)):
            raise ValueError(f"control_rate must be a positive finite rate in Hz, got {control_rate}")
        sim_dt = float(self.model.opt.timestep)
        n_sub = 1.0 / (control_rate * sim_dt)
        if n_sub < 1 - 1e-9 or abs(n_sub - round(n_sub)) > 1e-6:
            raise ValueError(f"control_rate must divide the simulation rate {1 / sim_dt:g} Hz into an integer "
                             f"number of substeps, got {control_rate}")
        self.n_substeps = int(round(n_sub))
        self.control_rate = float(control_rate)
        self.dt = self.n_substeps * sim_dt
        self.u_max = np.broadcast_to(np.asarray(u_max, dtype=np.float64), (self.dof,)).copy()
        self.safety_limits = None if safety_limits is None else np.broadcast_to(
            np.asarray(safety_limits, dtype=np.float64), (self.dof,)).copy()
        for name, v, ok in (("error_scale", error_scale, error_scale > 0), ("effort_weight", effort_weight, effort_weight >= 0),
                            ("failure_penalty", failure_penalty, failure_penalty > 0),
                            ("tracking_cap", tracking_cap, tracking_cap > 0), ("init_noise", init_noise, init_noise >= 0)):
            if not (math.isfinite(float(v)) and ok):
                raise ValueError(f"{name} must be finite and {'>= 0' if name in ('effort_weight', 'init_noise') else '> 0'}, got {v}")
        self.error_scale, self.effort_weight, self.failure_penalty = float(error_scale), float(effort_weight), float(failure_penalty)
        self.tracking_cap = float(tracking_cap)
        self.step_cost_max = self.tracking_cap + self.effort_weight * self.dof
        """``c_max``: the per-step reward of a run that goes on lies in ``[0, c_max]``."""
        self.init_noise = float(init_noise)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.obs_dtype = canonical_obs_dtype(obs_dtype)
        self.action_space = spaces.Box(-self.u_max.astype(np.float32), self.u_max.astype(np.float32), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(5 * self.dof + 1,), dtype=self.obs_dtype)
        self.dynamics = load_dynamics(self.xml_path, backend="pinocchio")  # fast path; "torch" for gradients
        self._t = 0.0
        self._k = 0
        self._n_steps = max(1, int(math.floor(self.reference.duration / self.dt + 1e-9)))
        self._ref_tab: np.ndarray | None = None  # [n_steps + 1, 3, d], filled on first reset
        self._done = True
        self._human = self.participant.initial_state()
        self._last_u = np.zeros(self.dof)
        self._ref = self.reference(0.0)
        self._fig = None
        self._badqacc = int(mujoco.mjtWarning.mjWARN_BADQACC)

    # ------------------------------------------------------------------ helpers
    @property
    def time(self) -> float:
        """Time since reset [s]."""
        return self._t

    @property
    def max_episode_steps(self) -> int:
        """Control steps of a completed run (``N`` of the reward definition); the env truncates itself there."""
        return self._n_steps

    def set_participant(self, participant: Participant) -> None:
        """Swap the participant between runs (e.g. :class:`rehyb_envs.wrappers.ParticipantPool`);
        the next :meth:`reset` starts a run with them (the current run, if any, is ended)."""
        if not is_participant(participant):
            raise ValueError(f"participant must be a participant model (rehyb_envs.patients), got {type(participant).__name__}")
        if participant.dof != self.dof:
            raise ValueError(f"participant must have dof {self.dof}, got {participant.dof}")
        self.participant = participant
        self._init_kwargs["participant"] = participant
        self._apply_participant()
        self._done = True

    def _apply_participant(self) -> None:
        """Hook for model changes that depend on the participant (manipulandum: arm mass)."""

    def _validate_options(self, options: dict | None) -> dict[str, np.ndarray]:
        """Checked copies of the reset options (``ValueError`` on anything else)."""
        if options is None:
            return {}
        if not isinstance(options, dict):
            raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
        unknown = sorted(map(str, set(options) - {"q0", "qd0"}))
        if unknown:
            raise ValueError(f"unknown reset options {unknown}; {type(self).__name__} accepts 'q0' and 'qd0' ([{self.dof}] arrays)")
        out = {}
        for key, v in options.items():
            if np.iscomplexobj(v):
                raise ValueError(f"options[{key!r}] must be real, got a complex array")
            try:
                a = np.array(v, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"options[{key!r}] must be a finite array of shape [{self.dof}]") from exc
            if a.shape != (self.dof,) or not np.isfinite(a).all():
                raise ValueError(f"options[{key!r}] must be a finite array of shape [{self.dof}], got {a.tolist() if a.size < 10 else a.shape}")
            if key == "q0" and self.safety_limits is not None and bool((np.abs(a) >= self.safety_limits).any()):
                raise ValueError(f"options['q0'] must lie strictly inside the safety limits +-{self.safety_limits.tolist()}, got {a.tolist()}")
            out[key] = a
        return out

    def _obs(self) -> np.ndarray:
        q_ref, qd_ref, qdd_ref = self._ref
        return np.concatenate([self.data.qpos, self.data.qvel, q_ref, qd_ref, qdd_ref, [self._t]]).astype(self.obs_dtype)

    def _info(self, q_prev: np.ndarray, qd_prev: np.ndarray, u: np.ndarray, qdd: np.ndarray, f_i: np.ndarray,
              clipped: bool, failure: bool, rt: float, re: float, rf: float, ra: float) -> dict[str, Any]:
        q_ref, qd_ref, qdd_ref = self._ref
        e = self.data.qpos - q_ref
        return {
            "tracking_error": math.sqrt(float(e @ e)),
            "control_norm": math.sqrt(float(u @ u)),
            "participant_id": self.participant.participant_id,
            "failure": bool(failure),
            "q_ref": q_ref.copy(), "qd_ref": qd_ref.copy(), "qdd_ref": qdd_ref.copy(),
            "q_prev": q_prev, "qd_prev": qd_prev,
            "qdd": qdd, "u": u, "human_force": f_i, "action_clipped": bool(clipped), "time": self._t,
            "reward_alive": ra, "reward_tracking": rt, "reward_effort": re, "reward_failure": rf,
        }

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Start a run at ``q_ref(0)`` (+ optional Gaussian ``init_noise``) at rest.

        ``options`` may give ``"q0"`` / ``"qd0"`` (``[d]`` arrays) to override the start state; they
        are validated before anything changes (``ValueError`` on unknown keys or bad values).
        """
        opts = self._validate_options(options)
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        if self._ref_tab is None:
            self._ref_tab = self.reference.table(self.dt, self._n_steps + 1)
        self._t, self._k = 0.0, 0
        self._ref = tuple(self._ref_tab[0])
        q0 = self._ref[0].copy()
        if self.init_noise > 0:
            q0 = q0 + self.init_noise * self.np_random.standard_normal(self.dof)
        qd0 = opts.get("qd0", np.zeros(self.dof))
        q0 = opts.get("q0", q0)
        self.data.qpos[:] = q0
        self.data.qvel[:] = qd0
        mujoco.mj_forward(self.model, self.data)
        self._human = self.participant.initial_state()
        self._last_u = np.zeros(self.dof)
        self._done = False
        z = np.zeros(self.dof)
        return self._obs(), self._info(np.array(self.data.qpos), np.array(self.data.qvel), z, z.copy(), z.copy(),
                                       False, False, 0.0, 0.0, 0.0, 0.0)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._done:
            raise RuntimeError("step() called after the episode terminated or was truncated; call reset() first")
        u = validate_action(action, (self.dof,))
        uc = np.minimum(np.maximum(u, -self.u_max), self.u_max)
        clipped = not np.array_equal(uc, u)
        d = self.data
        q_ref, qd_ref, _ = self._ref
        q_prev, qd_prev = d.qpos.copy(), d.qvel.copy()
        f_i = self.participant.interaction(d.qpos, d.qvel, q_ref, qd_ref, self._t, self.dt, self._human, self.np_random)
        d.ctrl[:] = uc
        d.qfrc_applied[:] = -f_i
        mujoco.mj_step(self.model, d, nstep=self.n_substeps)
        self._k += 1
        self._t = self._k * self.dt
        self._last_u = uc
        qdd = (d.qvel - qd_prev) / self.dt
        self._ref = tuple(self._ref_tab[self._k])  # type: ignore[index]
        # MuJoCo resets the state itself when the accelerations blow up: count that as divergence too
        finite = math.isfinite(d.qpos.sum() + d.qvel.sum()) and d.warning[self._badqacc].number == 0
        failure = not finite or (self.safety_limits is not None and bool((np.abs(d.qpos) >= self.safety_limits).any()))
        truncated = (not failure) and self._k >= self._n_steps
        e = d.qpos - self._ref[0]
        en = math.sqrt(float(e @ e)) / self.error_scale if finite else math.inf
        rt = -min(en, self.tracking_cap)
        un = uc / self.u_max
        re = -self.effort_weight * float(un @ un)
        ra = self.step_cost_max
        rf = -(self.failure_penalty + self._n_steps * self.step_cost_max) if failure else 0.0
        self._done = failure or truncated
        info = self._info(q_prev, qd_prev, uc, qdd, f_i, clipped, failure, rt, re, rf, ra)
        # max(., 0): the three bounded terms sum to >= 0 exactly, also after float rounding
        return self._obs(), float(max(ra + rt + re, 0.0) + rf), bool(failure), bool(truncated), info

    # ------------------------------------------------------------------ rendering (matplotlib, headless)
    def render(self) -> np.ndarray | None:
        """``rgb_array``: a ``[H, W, 3] uint8`` matplotlib drawing (no OpenGL needed)."""
        if self.render_mode is None:
            return None
        # explicit Agg canvas: headless, global backend untouched
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        if self._fig is None:
            self._fig = Figure(figsize=(4, 4), dpi=80)
            FigureCanvasAgg(self._fig)
        fig = self._fig
        fig.clear()
        ax = fig.add_subplot(111)
        self._draw(ax)
        ax.set_title(f"{type(self).__name__}  t = {self._t:.2f} s", fontsize=9)
        fig.subplots_adjust(left=0.2, bottom=0.14, right=0.97, top=0.92)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def _draw(self, ax: Any) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        self._fig = None

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict:
        return {
            "cls_kwargs": self._init_kwargs, "qpos": self.data.qpos.copy(), "qvel": self.data.qvel.copy(),
            "time": self.data.time, "t": self._t, "k": self._k, "done": self._done, "human": self._human.copy(),
            "rng": None if self._np_random is None else self._np_random.bit_generator.state,
            "last_u": self._last_u.copy(),
        }

    def __setstate__(self, state: dict) -> None:
        self.__init__(**state["cls_kwargs"])  # type: ignore[misc]
        self.data.qpos[:] = state["qpos"]
        self.data.qvel[:] = state["qvel"]
        self.data.time = state["time"]
        mujoco.mj_forward(self.model, self.data)
        self._t, self._done, self._human, self._last_u = state["t"], state["done"], state["human"], state["last_u"]
        self._k = state["k"]
        self._ref_tab = self.reference.table(self.dt, self._n_steps + 1)
        self._ref = tuple(self._ref_tab[self._k])
        if state["rng"] is not None:
            rng = np.random.Generator(np.random.PCG64())
            rng.bit_generator.state = state["rng"]
            self._np_random = rng

