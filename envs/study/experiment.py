"""Simulated user study of paper 1 Sec. V on ``rehyb/Manipulandum-v0``: controllers (policies of
the one closed-loop driver :func:`rehyb_torch.control.run_episode`), one scored run, tuned-PD
search, RL baselines (stable-baselines3) and the study driver.

Controllers (all share the CTC term eq. (14), gains of Table I, diagonal K_p = k_p I, K_d = k_d I):
    low_gain   CTC + PD(k_p = 1, k_d = 0.1)
    high_gain  CTC + PD(600, 60)
    gp         CTC + PD(1, 0.1) + LoG-GP feedforward learned online from y = u - u_hat(x)
               (eqs. (10)-(13)), updated and queried every control tick (200 Hz) with RPROP steps
    tuned_pd   CTC + PD(k_p, k_p / 10) with k_p from a documented search on the surrogate
    ppo, sac   stable-baselines3 policies trained on the same env and reward across randomised
               participants (not the study participants); optional residual variants whose action
               is added to the CTC + low-gain PD force.

One environment instance per participant is kept for the whole session (training then test runs,
seeded random order); the GP controller keeps its model for the whole session of a participant
(personalised model, paper 1 Sec. V-A: one training run per controller, then four test runs).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from rehyb_torch.sweep import run_tasks
from rehyb_torch.threads import BlasThreadLimit

from .config import StudyConfig
from .metrics import (
    adaptation_metrics,
    gp_beats_fraction,
    gp_beats_fraction_per_tick,
    make_schedule,
    max_force_norm,
    sae,
    summarise,
    tuning_cost,
)

__all__ = ["ENV_ID", "GP_VARIANTS", "RL_BASELINES", "GPController", "PDController", "StudyConfig", "evaluate_run",
           "explain", "gp_input_scale", "gp_kwargs", "learner_kwargs", "make_study_env", "run_study", "train_baselines",
           "tune_pd"]

ENV_ID = "rehyb/Manipulandum-v0"

_TABLE_I_KEYS = {"low_gain": "low", "high_gain": "high", "gp": "gp", "tuned_pd": "tuned"}


def table_i_gains() -> dict[str, tuple[float, float]]:
    """(k_p, k_d) per study controller from ``rehyb_torch.control.GAINS_TABLE_I`` (paper 1 Table I)."""
    from rehyb_torch.control import GAINS_TABLE_I

    return {name: (float(GAINS_TABLE_I[k].kp), float(GAINS_TABLE_I[k].kd)) for name, k in _TABLE_I_KEYS.items()}


# --------------------------------------------------------------------------- environment adapter
def make_study_env(participant: Any, cfg: StudyConfig, repetitions: int | None = None, **kw: Any) -> gym.Env:
    """The manipulandum env for one participant, ``repetitions`` laps of the rounded rectangle per run."""
    import rehyb_envs

    reps = cfg.repetitions if repetitions is None else repetitions
    # rehyb_envs.make sizes the time limit to the configured run (gym.make's registered limit is 5 laps at 200 Hz)
    return rehyb_envs.make(ENV_ID, participant=participant, control_rate=cfg.control_rate, lap_time=cfg.lap_time,
                           repetitions=reps, **kw)


def _force_limit(env: gym.Env) -> np.ndarray:
    """Per-axis actuator force limit [N] (the env's action is the force itself)."""
    return np.asarray(env.unwrapped.u_max, dtype=float).copy()


def _split(obs: Any) -> tuple[np.ndarray, ...]:
    """``q, qd, q_ref, qd_ref, qdd_ref`` ``[d]`` of the env observation ``[5 d + 1]`` (float64)."""
    o = np.asarray(obs, dtype=np.float64)
    d = (o.shape[0] - 1) // 5
    return tuple(o[i * d:(i + 1) * d] for i in range(5))


# --------------------------------------------------------------------------- controllers
class PDController:
    """CTC + PD, eqs. (14)-(15): ``u = H qdd_ref + C qd_ref + g - k_p e - k_d e_dot``, ``e = q - q_ref``,
    as a :class:`rehyb_torch.control.Policy` (``act(obs, info)`` on the env observation ``[q, qd,
    q_ref, qd_ref, qdd_ref, t]``).

    Evaluated in numpy from the env's rigid-body model (``env.unwrapped.dynamics``, the Pinocchio
    fast path of :func:`rehyb_torch.dynamics.load_dynamics`: ``numpy_terms`` gives ``H``, ``C qd_ref``
    and ``g`` per tick); tests check it equals ``rehyb_torch.control.CTCPD`` on the torch model.
    """

    def __init__(self, dynamics: Any, kp: float, kd: float) -> None:
        if not callable(getattr(dynamics, "numpy_terms", None)):
            raise TypeError("dynamics must provide numpy_terms(q, qd, v) -> (H, C v, g), as rehyb_torch.dynamics.load_dynamics does")
        if not (math.isfinite(kp) and math.isfinite(kd) and kp >= 0 and kd >= 0):
            raise ValueError(f"kp, kd must be finite and >= 0, got {kp}, {kd}")
        self.dyn = dynamics
        self.kp, self.kd = float(kp), float(kd)

    def reset(self, seed: int | None = None) -> None:
        """Stateless: nothing to reset."""

    def _ctc_pd(self, q: np.ndarray, qd: np.ndarray, q_ref: np.ndarray, qd_ref: np.ndarray, qdd_ref: np.ndarray) -> np.ndarray:
        e, ed = q - q_ref, qd - qd_ref
        H, Cv, g = self.dyn.numpy_terms(q, qd, qd_ref)  # eq. (14): H qdd_ref + C qd_ref + g
        return H @ qdd_ref + Cv + g - self.kp * e - self.kd * ed

    def act(self, obs: Any, info: Mapping[str, Any]) -> np.ndarray:
        return self._ctc_pd(*_split(obs))


class GPController(PDController):
    """CTC + low-gain PD + LoG-GP feedforward, eq. (13), learned online (eqs. (10)-(12)).

    ``observe(transition)`` adds the finished step's training pair (its start state ``q_prev,
    qd_prev``, acceleration feature and time, labelled with the measured mean acceleration ``qdd``
    of the interval and the applied, saturated ``u``); the next ``act`` predicts the feedforward at
    the current ``[q, qd, a, t]`` with the same acceleration signal (predict-then-update; see
    ``rehyb_torch.control.online_learning``). The last step of a run (terminated or truncated) is
    not learned: no command of that run follows it. ``update_predict_s`` collects the per-tick
    wall time of the LoG-GP update + prediction; ``ff_pairs`` the feedforward predicted at each
    tick next to the label measured for that tick afterwards (the prequential feedforward error).
    """

    def __init__(self, dynamics: Any, kp: float, kd: float, input_scale: torch.Tensor, seed: int,
                 n_bar: int = 50, persist: bool = True, gp_kwargs: Mapping[str, Any] | None = None,
                 learner_kwargs: Mapping[str, Any] | None = None) -> None:
        super().__init__(dynamics, kp, kd)
        from rehyb_torch.control.online_learning import OnlineResidualLearner

        kw = dict(gp_kwargs or {})
        lkw = dict(learner_kwargs or {})
        self._make = lambda: OnlineResidualLearner(dynamics, dynamics.dof, input_scale=input_scale, n_bar=n_bar,
                                                   seed=seed, **lkw, **kw)
        self.learner = self._make()
        self.persist = persist
        self.update_predict_s: list[float] = []
        self.ff_pairs: list[tuple[np.ndarray, np.ndarray]] = []
        self._ff: np.ndarray | None = None
        self._update_s = 0.0
        self.rejected = 0
        self.max_ff = 0.0

    def reset(self, seed: int | None = None) -> None:
        """Start a run: the learner keeps its model (``persist``) or starts empty."""
        self._ff = None
        self._update_s = 0.0
        self.max_ff = 0.0
        if not self.persist:
            self.learner = self._make()
        self.learner.reset_run()

    def act(self, obs: Any, info: Mapping[str, Any]) -> np.ndarray:
        q, qd, q_ref, qd_ref, qdd_ref = _split(obs)
        u = self._ctc_pd(q, qd, q_ref, qd_ref, qdd_ref)
        t0 = time.perf_counter()
        ff = self.learner.feedforward(q, qd, float(info["time"]), qdd_ref).numpy()
        self.update_predict_s.append(self._update_s + time.perf_counter() - t0)
        self._update_s = 0.0
        self._ff = ff
        self.max_ff = max(self.max_ff, float(np.linalg.norm(ff)))
        return u + ff

    def observe(self, tr: Any) -> None:
        if tr.terminated or tr.truncated:
            return
        t0 = time.perf_counter()
        y = None
        try:
            y = self.learner.observe(tr.info["q_prev"], tr.info["qd_prev"], tr.qdd, tr.time, tr.action, _split(tr.obs)[4])
        except ValueError:
            # a rejected measurement is not learned (the model is unchanged); keep controlling
            self.rejected += 1
        self._update_s = time.perf_counter() - t0
        if y is not None and self._ff is not None:
            self.ff_pairs.append((self._ff, y.numpy()))


# --------------------------------------------------------------------------- one run
def evaluate_run(env: gym.Env, controller: Any, seed: int, keep_trace: bool = False) -> dict[str, Any]:
    """One experiment run on the one closed-loop driver (:func:`rehyb_torch.control.run_episode`):
    reset with ``seed``, control until the env ends the run.

    Returns ``sae`` [m], ``max_force`` [N] (norm of the applied, saturated force), ``failure``
    (workspace limit), ``ticks``, ``duration_s``, ``return`` (sum of env rewards) and optionally
    ``trace`` (``pos``, ``pos_ref``, ``force`` ``[T, d]``: the state, reference and applied force of
    every step).
    """
    from rehyb_torch.control import run_episode

    pos, pos_ref, forces = [], [], []
    max_human = 0.0

    def record(tr: Any) -> None:
        nonlocal max_human
        pos.append(tr.info["q_prev"])
        pos_ref.append(_split(tr.obs)[2].copy())
        forces.append(np.array(tr.action, dtype=float))
        if "human_force" in tr.info:
            max_human = max(max_human, float(np.linalg.norm(tr.info["human_force"])))

    res = run_episode(env, controller, seed=int(seed), callback=record)
    dt = 1.0 / float(getattr(env.unwrapped, "control_rate", 200.0))
    k = res.length
    P, R, U = np.asarray(pos), np.asarray(pos_ref), np.asarray(forces)
    planned = int(round(float(env.unwrapped.reference.duration) / dt))
    out = {"sae": sae(P, R), "max_force": max_force_norm(U), "failure": bool(res.final_info.get("failure", res.terminated)),
           "ticks": k, "ticks_planned": planned, "duration_s": k * dt, "return": res.episode_return,
           "max_human_force": max_human, "max_feedforward": float(getattr(controller, "max_ff", float("nan")))}
    if keep_trace:
        out["trace"] = {"pos": P, "pos_ref": R, "force": U}
    return out


# --------------------------------------------------------------------------- tuned PD (Sec. V-C)
def tune_pd(env: gym.Env, dynamics: Any, cfg: StudyConfig, seed: int, progress: bool = True) -> tuple[float, float, list[dict[str, Any]]]:
    """Documented gain search on the surrogate participant (paper 1 Sec. V-C).

    Grid over ``k_p`` (``cfg.tune_kp_grid``) with ``k_d = k_p / 10`` (the ratio of every column of
    Table I); one run per gain with the same seed. Cost (:func:`rehyb_envs.study.metrics.tuning_cost`)::

        J(k) = SAE(k) / max_grid SAE + w * Fmax(k) / max_grid Fmax     (failed run: J = inf)

    Both terms are normalised by the grid's worst value so they are dimensionless; ``w =
    cfg.tune_force_weight``. Cautious tuning (the PD must be safe for every user): among the gains
    whose cost is within ``cfg.tune_tolerance`` (relative) of the minimum, the lowest ``k_p`` wins.
    Returns ``(k_p, k_d, table)``.
    """
    table = []
    for kp in tqdm(cfg.tune_kp_grid, desc="tuned-PD search (surrogate)", leave=False, disable=not progress):
        r = evaluate_run(env, PDController(dynamics, kp, kp / 10.0), seed)
        table.append({"kp": float(kp), "kd": float(kp) / 10.0, "sae": r["sae"], "max_force": r["max_force"], "failure": r["failure"]})
    ok = [t for t in table if not t["failure"]]
    if not ok:
        raise RuntimeError("every gain of the tuned-PD grid failed on the surrogate; widen cfg.tune_kp_grid")
    sref = max(t["sae"] for t in ok)
    fref = max(t["max_force"] for t in table)
    for t in table:
        t["cost"] = tuning_cost(t["sae"], t["max_force"], sref, fref, t["failure"], cfg.tune_force_weight)
    jmin = min(t["cost"] for t in table)
    chosen = min((t for t in table if t["cost"] <= jmin * (1 + cfg.tune_tolerance)), key=lambda t: t["kp"])
    for t in table:
        t["chosen"] = t is chosen
    return chosen["kp"], chosen["kd"], table


# --------------------------------------------------------------------------- RL baselines
RL_BASELINES = {"ppo": ("ppo", False), "sac": ("sac", False), "ppo_residual": ("ppo", True), "sac_residual": ("sac", True)}
"""Study name -> (algorithm, residual) of the SB3 baselines of ``rehyb_envs.rl``."""


def train_baselines(names: Sequence[str], cfg: StudyConfig, policy_dir: Path, progress: bool = True
                    ) -> tuple[dict[str, str], dict[str, Any], dict[str, Any]]:
    """Train (or, with ``cfg.load_policies``, load) the RL baselines ``names`` with
    :func:`rehyb_envs.rl.train_policy`: training pool ``make_participants(cfg.rl_train_participants,
    seed=TRAIN_POOL_SEED)``, EvalCallback (checkpoint selection) on ``make_participants(4,
    seed=EVAL_POOL_SEED)``; the study's participants are never seen. Returns the saved policy path,
    an info dict and the :class:`rehyb_envs.rl.TrainResult` (as JSON) per name."""
    import json

    from rehyb_envs.patients import make_participants
    from rehyb_envs.rl import EVAL_POOL_SEED, TRAIN_POOL_SEED, TrainResult, train_policy

    paths: dict[str, str] = {}
    info: dict[str, Any] = {}
    results: dict[str, Any] = {}
    train_ps = make_participants(cfg.rl_train_participants, seed=TRAIN_POOL_SEED)
    eval_ps = make_participants(4, seed=EVAL_POOL_SEED)
    env_kwargs = {"control_rate": cfg.control_rate, "lap_time": cfg.lap_time, "repetitions": cfg.rl_episode_repetitions}
    for name in names:
        algo, residual = RL_BASELINES[name]
        steps = cfg.ppo_timesteps if algo == "ppo" else cfg.sac_timesteps
        if cfg.load_policies:
            src = Path(cfg.load_policies) / name
            rj = src / "result.json"
            if not (src / "policy.zip").is_file() or not rj.is_file():
                raise FileNotFoundError(f"--load-policies: {src}/policy.zip and result.json expected for {name}")
            res = TrainResult.from_json(json.loads(rj.read_text()))
            dst = policy_dir / name
            if src.resolve() != dst.resolve():
                import shutil

                shutil.copytree(src, dst, dirs_exist_ok=True)
            paths[name] = str(dst / "policy.zip")
            loaded = True
        else:
            res = train_policy(algo, residual, train_ps, eval_ps, steps, policy_dir / name, seed=cfg.seed + 1,
                               env_kwargs=env_kwargs, residual_scale=cfg.rl_residual_scale, progress_bar=progress)
            paths[name] = res.policy_path
            loaded = False
        results[name] = res.to_json()
        info[name] = {"algo": algo.upper(), "residual": residual, "timesteps": res.timesteps, "wall_s": res.train_s,
                      "steps_per_s": res.timesteps / res.train_s if res.train_s > 0 else float("nan"),
                      "chosen_timestep": res.chosen_timestep, "chosen_eval_return": res.chosen_eval_return,
                      "loaded": loaded}
    return paths, info, results


def rl_learning_curve_figure(out: Path, curves: Mapping[str, Any], cfg: StudyConfig, kp: float, kd: float) -> str:
    """``rl_learning_curves.png`` (:func:`rehyb_envs.rl.plot_learning_curve`): EvalCallback returns of
    the baselines against training steps, with the return of CTC + tuned PD (gains ``kp, kd``) on
    the same reward, episodes and held-out evaluation participants as the reference line."""
    import rehyb_envs
    from rehyb_envs.patients import make_participants
    from rehyb_envs.rl import EVAL_POOL_SEED, evaluate_controller, plot_learning_curve
    from rehyb_torch.control import CTCPD

    env_kwargs = {"control_rate": cfg.control_rate, "lap_time": cfg.lap_time, "repetitions": cfg.rl_episode_repetitions}
    env = rehyb_envs.make(ENV_ID, **env_kwargs)
    ctrl = CTCPD(env.unwrapped.dynamics, kp, kd, u_max=np.asarray(env.unwrapped.u_max, dtype=np.float64))
    env.close()
    ref = evaluate_controller(ctrl, make_participants(4, seed=EVAL_POOL_SEED), seeds=[0], env_kwargs=env_kwargs)
    minutes = {n: float(c["train_s"]) / 60.0 for n, c in curves.items()}
    from .report import COLORS

    plot_learning_curve(curves, out / "rl_learning_curves.png", reference_return=ref["return_mean"],
                        reference_label=f"CTC + tuned PD (k_p = {kp:g})", minutes=minutes, colors=COLORS)
    return "rl_learning_curves.png"


# --------------------------------------------------------------------------- driver
GP_VARIANTS = {"gp": "rprop", "gp_fixed": None}
"""GP controllers: ``gp`` adapts its hyperparameters with one RPROP step per update (paper 1
Sec. V-B, eq. (8)); ``gp_fixed`` keeps the initial ones (ablation)."""


def gp_input_scale(cfg: StudyConfig, dof: int = 2) -> torch.Tensor:
    """Physical initial length scales ``[3 d + 1]`` of ``x = [q, qd, qdd, t]``; the learner divides
    the inputs by them, so the LoG-GP starts from unit length scales.

    Chosen a priori (not fitted to study outcomes): positions 0.3 m and velocities 0.3 m/s (of the
    order of the workspace and of the reference speed, so the feedforward varies smoothly with
    the state and does not cancel the participant's own stiffness), reference accelerations
    2 m/s^2 (the rounded rectangle's corners), time 1 s (the participant's force along the lap
    changes within about a second)."""
    per = [cfg.gp_length_q] * dof + [cfg.gp_length_qd] * dof + [cfg.gp_length_qdd] * dof + [cfg.gp_length_t]
    return torch.tensor(per, dtype=torch.float64)


def gp_kwargs(cfg: StudyConfig, variant: str = "gp") -> dict[str, Any]:
    """LoG-GP settings of a GP controller (inputs in units of their a-priori length scales, targets
    in N), all fixed a priori or chosen on development participants (``cfg.development_seed``):

    * unit initial length scales (the physical scales of :func:`gp_input_scale`); signal std
      ``cfg.gp_signal_std`` = 10 N (order of the participants' forces, 20-40 N at most); noise std
      ``cfg.gp_noise_std`` = 0.1 N (the label noise a device gets from a 1 um encoder by double
      differentiation at 200 Hz, times the 2-10 kg stage masses: 0.06-0.23 N), with a floor
      ``cfg.gp_noise_min`` = 0.02 N that keeps the leaf kernel matrices well conditioned;
    * the RPROP box (eq. (8)) spans ``cfg.gp_hyper_range`` = x[1/30, 30] around those physical
      scales (length scales from 1 cm to 9 m for positions: from below the tracking errors that
      matter to far beyond the workspace, i.e. "irrelevant input");
    * a log-normal hyperprior of std ``cfg.gp_hyper_prior_std`` = 0.3 (log units) around them, so
      that RPROP ascends the log posterior (MAP-II): a leaf of at most ``N_bar`` time-correlated
      samples cannot identify 3 d + 3 hyperparameters by its likelihood alone, and without the
      prior most of them drifted to the box edges (compared with std 1 and 0.5 and with no prior on
      the development participants); one output's step per update (``outputs="cycle"``);
    * RPROP steps start at 0.005 and are capped at 0.05 per update (log units): consecutive updates
      of a leaf see nearly the same data, so its likelihood surface moves little between steps;
    * gPoE aggregation over the ``cfg.gp_max_active_leaves`` = 6 most relevant leaves with overlap
      ratio 0.3 (instead of MoE with 0.01): MoE gave up to half the weight to a leaf with no data
      near the query, which made the LoG-GP lose one step ahead against a sliding-window GP
      (docs/loggp.md); on the development participants it also halved the failed GP runs.
    """
    from rehyb_torch.loggp import HyperAdaptation

    adaptation = HyperAdaptation(noise_min=cfg.gp_noise_min, box=tuple(cfg.gp_hyper_range),  # type: ignore[arg-type]
                                 prior_std=cfg.gp_hyper_prior_std, init_step=cfg.gp_rprop_init_step,
                                 step_bounds=(1e-6, cfg.gp_rprop_max_step), outputs="cycle")
    return {"lengthscale": 1.0, "signal_std": cfg.gp_signal_std, "noise_std": cfg.gp_noise_std, "adaptation": adaptation,
            "hyper_update": GP_VARIANTS[variant], "aggregation": cfg.gp_aggregation,
            "overlap_ratio": cfg.gp_overlap_ratio, "max_active_leaves": cfg.gp_max_active_leaves}


def learner_kwargs(cfg: StudyConfig, force_limit: float) -> dict[str, Any]:
    """Settings of the :class:`~rehyb_torch.control.online_learning.OnlineResidualLearner`: the
    acceleration entry of ``x`` is ``cfg.gp_accel_feature`` (``"reference"``: ``qdd_ref`` at training
    and query time; a measured, filtered acceleration closes a loop through the arm's inertial
    force, which destabilised runs on the development participants), labels beyond the actuator
    force limit are rejected as implausible, and the feedforward is bounded by the largest label
    learned so far (``clamp_to_observed``: paper 1's safety argument enforced; without it, RPROP
    runs on development participants produced feedforwards of 250-1100 N)."""
    return {"accel_feature": cfg.gp_accel_feature, "control_period": 1.0 / cfg.control_rate,
            "target_limit": float(force_limit), "clamp_to_observed": True}


def learner_diagnostics(ctrl: Any) -> dict[str, Any] | None:
    """Diagnostics of a GP controller's learner after its last run: fraction of the LoG-GP's splits
    per input dimension ``[q, qd, a, t]``, fraction of leaf hyperparameters at a bound of their box,
    and the prequential feedforward error (feedforward predicted at each tick against the label
    measured for that tick afterwards) over all its runs, RMS over ticks of the vector norm [N]."""
    from rehyb_torch.control.online_learning import hyper_at_bound_fraction, split_fraction_per_input

    model = getattr(getattr(ctrl, "learner", None), "model", None)
    if model is None or not hasattr(model, "split_dim"):
        return None
    out: dict[str, Any] = {"split_fraction_per_input": split_fraction_per_input(model),
                           "hyp_at_bound": hyper_at_bound_fraction(model), "leaves": int(model.num_leaves)}
    if ctrl.ff_pairs:
        ff = np.array([a for a, _ in ctrl.ff_pairs])
        y = np.array([b for _, b in ctrl.ff_pairs])
        out["ff_error_rms"] = float(np.sqrt(((ff - y) ** 2).sum(1).mean()))
        out["label_rms"] = float(np.sqrt((y ** 2).sum(1).mean()))
    return out


def supports_change(participant: Any) -> bool:
    """Whether ``participant``'s model supports a mid-run change (``rehyb_envs.patients.with_change``)."""
    try:
        from rehyb_envs.patients import with_change
    except ImportError:
        return False
    try:
        with_change(participant, "fatigue_step", 1.0, 0.1)
    except ValueError:
        return False
    return True


def run_adaptation(participant: Any, cfg: StudyConfig, make_controller: Callable[[str, int], Any], seed: int) -> dict[str, Any]:
    """Adaptation protocol (the deliverable's KPI "adapts online"): one run of
    ``cfg.adapt_repetitions`` laps per controller of ``cfg.adapt_controllers``, with the participant
    changed (``cfg.adapt_kind``, ``cfg.adapt_magnitude``; :func:`rehyb_envs.patients.with_change`) at
    the start of lap ``cfg.adapt_change_lap + 1``. Every controller starts the run fresh (the GP
    learner with an empty model). Returns per controller the :func:`rehyb_envs.study.metrics.adaptation_metrics`
    (``pre`` = the lap before the change, ``final`` = the last lap), ``failure`` and ``sae``."""
    from rehyb_envs.patients import with_change

    t_c = cfg.adapt_change_lap * cfg.lap_time
    if not (0 < cfg.adapt_change_lap < cfg.adapt_repetitions):
        raise ValueError(f"adapt_change_lap must lie in (0, adapt_repetitions={cfg.adapt_repetitions}), got {cfg.adapt_change_lap}")
    changed = with_change(participant, cfg.adapt_kind, t_c, cfg.adapt_magnitude)
    env = make_study_env(changed, cfg, repetitions=cfg.adapt_repetitions)
    dt = 1.0 / cfg.control_rate
    out: dict[str, Any] = {"t_change": t_c, "kind": cfg.adapt_kind, "magnitude": cfg.adapt_magnitude}
    for name in cfg.adapt_controllers:
        r = evaluate_run(env, make_controller(name, seed), seed, keep_trace=True)
        tr = r.pop("trace")
        err = np.linalg.norm(tr["pos"] - tr["pos_ref"], axis=1)
        entry: dict[str, Any] = {"failure": r["failure"], "sae": r["sae"], "max_force": r["max_force"], "_err": err}
        if r["failure"]:
            entry.update({k: float("nan") for k in ("pre", "peak", "final", "excess_final", "recovered", "t_half")})
        else:
            entry.update(adaptation_metrics(err, dt, t_c, window=cfg.lap_time))
        out[name] = entry
    env.close()
    return out


def adaptation_kpi(adaptation: Mapping[str, Mapping[str, Any]], learner: str = "gp", twin: str = "low_gain") -> float:
    """Fraction of participants for whom ``learner`` recovers better than its fixed-gain ``twin``
    (same gains, no learning): its ``excess_final`` (error in the last lap minus the lap before
    the change) is smaller. A failed learner run never counts; a failed twin run with a completed
    learner run counts. NaN if no participant ran the protocol."""
    n = wins = 0
    for a in adaptation.values():
        if learner not in a or twin not in a:
            continue
        n += 1
        g, b = a[learner], a[twin]
        if g["failure"]:
            continue
        if b["failure"] or g["excess_final"] < b["excess_final"]:
            wins += 1
    return wins / n if n else float("nan")


def safety_table(rows: Sequence[Mapping[str, Any]], participants: Sequence[str], gp: str = "gp",
                 reference: str = "low_gain") -> dict[str, Any]:
    """Paper 1's safety claim, per participant: the GP controller's largest feedforward ``||mu||`` and
    largest applied force ``||u||`` over its test runs, against the largest force the participant
    applied themselves (``||F_h||``) in their low-gain test runs; ratios and their maximum."""
    per: dict[str, dict[str, float]] = {}
    for p in participants:
        g = [r for r in rows if r["participant"] == p and r["controller"] == gp and r["phase"] == "test"]
        lo = [r for r in rows if r["participant"] == p and r["controller"] == reference and r["phase"] == "test"]
        if not g or not lo:
            continue
        hmax = max(float(r["max_human_force"]) for r in lo)
        ff = max(float(r["max_feedforward"]) for r in g)
        f = max(float(r["max_force"]) for r in g)
        per[p] = {"human_max_low_gain": hmax, "gp_max_feedforward": ff, "gp_max_force": f,
                  "ff_over_human": ff / hmax if hmax > 0 else float("nan"),
                  "force_over_human": f / hmax if hmax > 0 else float("nan")}
    vals = [v["ff_over_human"] for v in per.values() if math.isfinite(v["ff_over_human"])]
    fvals = [v["force_over_human"] for v in per.values() if math.isfinite(v["force_over_human"])]
    return {"per_participant": per, "ff_over_human_max": max(vals) if vals else float("nan"),
            "force_over_human_max": max(fvals) if fvals else float("nan")}


def summarise_diagnostics(diagnostics: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> dict[str, Any]:
    """Mean over participants of :func:`learner_diagnostics` per GP variant."""
    out: dict[str, Any] = {}
    for name, per in diagnostics.items():
        v = list(per.values())
        if not v:
            continue
        sp = np.nanmean(np.array([d["split_fraction_per_input"] for d in v], float), axis=0)
        out[name] = {"split_fraction_per_input": [float(x) for x in sp],
                     "hyp_at_bound_fraction": float(np.mean([d["hyp_at_bound"]["all"] for d in v])),
                     "hyp_at_bound": {k: float(np.mean([d["hyp_at_bound"][k] for d in v])) for k in v[0]["hyp_at_bound"]},
                     "ff_error_rms": float(np.mean([d.get("ff_error_rms", float("nan")) for d in v])),
                     "label_rms": float(np.mean([d.get("label_rms", float("nan")) for d in v]))}
    return out


def participant_model_name(p: Any) -> str:
    """Name of the participant model of ``p`` (``"intermittent"`` or ``"legacy"``)."""
    return "intermittent" if type(p).__name__ == "IntermittentParticipant" else "legacy"


def explain(study: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> list[str]:
    """Reasons attached to findings that do not hold, each quoting the measured numbers that
    support it (``extra``: the results dict: learner diagnostics, safety table, adaptation);
    only emitted when the measured numbers contradict the paper. The mechanism is documented in
    docs/study.md."""
    extra = extra or {}
    out = []
    lo, hi, gp, tu = (study.get(k) for k in ("low_gain", "high_gain", "gp", "tuned_pd"))
    dg = (extra.get("learner_diagnostics_summary") or {}).get("gp", {})
    sf = extra.get("safety") or {}
    ff_err, lab = dg.get("ff_error_rms", float("nan")), dg.get("label_rms", float("nan"))
    if gp is not None and lo is not None and not (gp.sae_mean <= 0.5 * lo.sae_mean):
        out.append(
            "Why the GP does not track far better than low gain here: the LoG-GP learns its label y = u - u_hat, which is "
            "minus the participant's force plus the arm's inertial force, and feeds it forward, so it cancels the "
            f"participant's own corrective force one tick later (prequential feedforward error {ff_err:.3g} N RMS against a "
            f"label of {lab:.3g} N RMS). The participant of this simulation tracks through an impedance around their "
            "intended hand path; once that force is cancelled, tracking is left to CTC and the k_p = 1 N/m PD, and small "
            "feedforward errors are hardly corrected (a 0.1 N error alone holds the handle 10 cm off).")
    r = sf.get("ff_over_human_max", float("nan"))
    if gp is not None and hi is not None and gp.max_force_mean > 0.5 * hi.max_force_mean:
        out.append(
            "Why the GP's force is not well below high gain's: under low gain the compliant device follows the participant, "
            "who then needs little force; under the GP the participant's pushes are cancelled, their error and "
            "co-contraction grow and they push up to their capacity, and the feedforward mirrors that force (GP largest "
            f"feedforward up to {r:.3g} x the participant's largest force under low gain).")
    if math.isfinite(r) and r > 1.0:
        out.append(
            "Paper 1's safety argument (predictions bounded by the observed human torques) holds only per run here: the "
            "feedforward never exceeds the largest label of its own run (it is clamped to it), but that label is the "
            "participant's force under the GP, which is larger than their force under low gain.")
    ak = extra.get("adaptation_kpi_fraction", float("nan"))
    if isinstance(ak, float) and math.isfinite(ak) and ak < 0.8:
        ad = extra.get("adaptation") or {}
        nf = sum(1 for a in ad.values() if a.get("gp", {}).get("failure"))
        out.append(f"Adaptation KPI not met: in the mid-run-change protocol {nf} of {len(ad)} GP runs hit the workspace "
                   "limit (the cancellation above leaves the handle to drift), so they cannot count as recovered.")
    if gp is not None and tu is not None and not gp.inter_subject_std < tu.inter_subject_std:
        out.append("The GP's inter-subject spread is not smaller than the tuned PD's: its errors depend on how each "
                   "participant's cancelled effort lets the handle drift.")
    return out


def _timing_stats(samples_s: Sequence[float]) -> dict[str, float]:
    if not samples_s:
        return {"mean_us": float("nan"), "p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan"), "ticks": 0}
    a = np.asarray(samples_s) * 1e6
    return {"mean_us": float(a.mean()), "p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max()), "ticks": int(a.size)}


@dataclass
class SessionTask:
    """Everything one participant's session needs (picklable, so sessions can run in worker processes)."""

    index: int
    pid: str
    participant: Any
    is_surrogate: bool
    specs: list[Any]
    cfg: StudyConfig
    gains: dict[str, tuple[float, float]]
    dynamics: Any
    gp_scale: torch.Tensor
    u_max: np.ndarray
    policies: dict[str, str]
    keep_traces: bool


_POLICY_CACHE: dict[str, Any] = {}


def _load_policy(path: str) -> Any:
    """The saved baseline at ``path`` (``rehyb_envs.rl.load_policy``, cached per process)."""
    if path not in _POLICY_CACHE:
        from rehyb_envs.rl import load_policy

        _POLICY_CACHE[path] = load_policy(path)
    return _POLICY_CACHE[path]


def session_controller(task: SessionTask, name: str, seed: int) -> Any:
    """A fresh controller ``name`` for ``task``'s session."""
    cfg, dyn, gains = task.cfg, task.dynamics, task.gains
    if name in ("low_gain", "high_gain", "tuned_pd"):
        return PDController(dyn, *gains[name])
    if name in GP_VARIANTS:
        return GPController(dyn, *gains["gp"], input_scale=task.gp_scale, seed=seed, n_bar=cfg.gp_n_bar,
                            persist=cfg.gp_persist, gp_kwargs=gp_kwargs(cfg, name),
                            learner_kwargs=learner_kwargs(cfg, float(np.max(task.u_max))))
    if name in task.policies:
        return _load_policy(task.policies[name])  # a LoadedPolicy is a Policy (stateless, shared per process)
    raise ValueError(f"unknown controller {name!r}")


def run_session(task: SessionTask) -> dict[str, Any]:
    """One participant's session: the scheduled training and test runs (one env instance, one
    controller instance per controller for the whole session), then the adaptation protocol."""
    torch.set_num_threads(1)  # per-tick work: one torch thread ...
    with BlasThreadLimit(1):  # ... and one thread of numpy's/scipy's OpenBLAS (restored after)
        return _run_session(task)


def _run_session(task: SessionTask) -> dict[str, Any]:
    cfg, pid = task.cfg, task.pid
    env = make_study_env(task.participant, cfg)
    ctrls = {c: session_controller(task, c, seed=cfg.seed + 31 * task.index) for c in cfg.controllers}
    rows: list[dict[str, Any]] = []
    traces: dict[str, Any] = {}
    for spec in task.specs:
        keep = task.keep_traces and spec.phase == "test" and spec.controller not in traces
        r = evaluate_run(env, ctrls[spec.controller], spec.seed, keep_trace=keep)
        if keep:
            traces[spec.controller] = r.pop("trace")
        rows.append({"participant": pid, "surrogate": task.is_surrogate, "controller": spec.controller, "phase": spec.phase,
                     "order": spec.order, "seed": spec.seed, "sae": r["sae"], "max_force": r["max_force"],
                     "failure": r["failure"], "ticks": r["ticks"], "ticks_planned": r["ticks_planned"], "duration_s": r["duration_s"],
                     "sae_per_tick": r["sae"] / max(r["ticks"], 1), "return": r["return"],
                     "max_human_force": r["max_human_force"], "max_feedforward": r["max_feedforward"]})
    env.close()
    out: dict[str, Any] = {"rows": rows, "traces": traces, "gp_times": {}, "gp_rejected": 0, "diagnostics": {},
                           "adaptation": None, "adapt_traces": None}
    for name in GP_VARIANTS:
        if name in ctrls:
            out["gp_times"][name] = list(ctrls[name].update_predict_s)
            out["gp_rejected"] += ctrls[name].rejected
            diag = learner_diagnostics(ctrls[name])
            if diag is not None:
                out["diagnostics"][name] = diag
    if cfg.adapt and not task.is_surrogate and supports_change(task.participant):
        ad = run_adaptation(task.participant, cfg, lambda n, sd: session_controller(task, n, sd), seed=cfg.seed + 7 * task.index + 3)
        out["adapt_traces"] = {c: ad[c].pop("_err") for c in cfg.adapt_controllers}
        out["adaptation"] = ad
    return out


def run_study(cfg: StudyConfig, out: Path, progress: bool = True) -> dict[str, Any]:
    """Run the whole study and write the report folder ``out``; returns the results dict."""

    from rehyb_envs.patients import make_participants, surrogate_participant

    from .report import plot_adaptation, plot_all, write_json, write_rows_csv, write_summary_md

    t_start = time.perf_counter()
    torch.set_num_threads(1)  # small MLPs and 2 shared cores: more threads only contend
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    gains = table_i_gains()
    gen = torch.Generator().manual_seed(cfg.seed)
    study_ps = list(make_participants(cfg.n_participants, seed=cfg.seed))
    surrogate = surrogate_participant()
    sessions = [(getattr(p, "participant_id", None) or getattr(p, "name", None) or f"P{i + 1}", p) for i, p in enumerate(study_ps)]
    sur_id = getattr(surrogate, "participant_id", None) or getattr(surrogate, "name", None) or "surrogate"
    if cfg.include_surrogate:
        sessions.append((sur_id, surrogate))
    study_ids = [s[0] for s in sessions if s[0] != sur_id]

    # reference, dynamics, tuned-PD search on the surrogate
    sur_env = make_study_env(surrogate, cfg)
    dynamics = sur_env.unwrapped.dynamics  # Pinocchio fast path (rehyb_torch.dynamics.load_dynamics)
    gp_scale = gp_input_scale(cfg, int(sur_env.unwrapped.dof))
    kp_t, kd_t, tuning = (gains["tuned_pd"][0], gains["tuned_pd"][1], [])
    if "tuned_pd" in cfg.controllers:
        kp_t, kd_t, tuning = tune_pd(sur_env, dynamics, cfg, seed=cfg.seed + 555, progress=progress)
    gains["tuned_pd"] = (kp_t, kd_t)
    u_max = _force_limit(sur_env)
    sur_env.close()

    # RL baselines (rehyb_envs.rl: training pool seed 200, EvalCallback seed 300, never the study's)
    rl_names = [c for c in cfg.controllers if c in RL_BASELINES]
    policy_paths: dict[str, str] = {}
    rl_info: dict[str, Any] = {}
    curves: dict[str, Any] = {}
    rl_figure: list[str] = []
    if rl_names:
        policy_paths, rl_info, curves = train_baselines(rl_names, cfg, out / "policies", progress=progress)
        rl_figure = [rl_learning_curve_figure(out, curves, cfg, kp_t, kd_t)]

    specs = {pid: make_schedule(pid, cfg.controllers, cfg.test_runs, gen, cfg.train_runs) for pid, _ in sessions}
    tasks = [SessionTask(index=pi, pid=pid, participant=part, is_surrogate=pid == sur_id, specs=specs[pid], cfg=cfg,
                         gains=gains, dynamics=dynamics, gp_scale=gp_scale, u_max=u_max, policies=policy_paths,
                         keep_traces=pi == cfg.trace_participant)
             for pi, (pid, part) in enumerate(sessions)]
    bar = tqdm(total=len(tasks), desc=f"study sessions ({cfg.workers} worker{'s' if cfg.workers > 1 else ''})",
               disable=not progress)
    results_s = run_tasks(run_session, tasks, workers=cfg.workers, ray_address=cfg.ray_address,
                          progress=lambda k: bar.update(k - bar.n))
    bar.close()
    rows: list[dict[str, Any]] = []
    diagnostics: dict[str, dict[str, Any]] = {}
    adaptation: dict[str, Any] = {}
    adapt_traces: dict[str, dict[str, np.ndarray]] = {}
    traces: dict[str, Any] = {}
    gp_times: dict[str, list[float]] = {}
    gp_rejected = 0
    for task, rs in zip(tasks, results_s):
        rows += rs["rows"]
        traces.update(rs["traces"])
        for name, v in rs["gp_times"].items():
            gp_times.setdefault(name, []).extend(v)
        gp_rejected += rs["gp_rejected"]
        for name, d in rs["diagnostics"].items():
            diagnostics.setdefault(name, {})[task.pid] = d
        if rs["adaptation"] is not None:
            adaptation[task.pid] = rs["adaptation"]
            adapt_traces[task.pid] = rs["adapt_traces"]

    study = {c: summarise(rows, c, study_ids) for c in cfg.controllers}
    sur = {c: summarise(rows, c, [sur_id]) for c in cfg.controllers} if cfg.include_surrogate else {}
    frac = gp_beats_fraction(study["gp"], study["low_gain"], study_ids) if "gp" in study and "low_gain" in study else float("nan")
    frac_tick = (gp_beats_fraction_per_tick(rows, "gp", "low_gain", study_ids)
                 if "gp" in study and "low_gain" in study else float("nan"))
    safety = safety_table(rows, study_ids) if "gp" in study and "low_gain" in study else {}
    adapt_kpi = adaptation_kpi(adaptation) if adaptation else float("nan")
    diag_summary = summarise_diagnostics(diagnostics)
    timings = {n: _timing_stats(v) for n, v in gp_times.items()}
    timing = timings.get("gp", next(iter(timings.values()), _timing_stats([])))
    notes = [f"per-tick criterion (mean ||e|| over all test runs, failed ones included): GP below low gain for "
             f"{frac_tick * 100:.0f} % of the study participants.",
             f"tuned PD chosen on the surrogate: k_p = {kp_t:g}, k_d = {kd_t:g} (paper: 35 / 3.5).",
             f"LoG-GP measurements rejected (non-finite): {gp_rejected}."]
    notes += explain(study, {"learner_diagnostics_summary": diag_summary, "safety": safety,
                             "adaptation_kpi_fraction": adapt_kpi, "adaptation": adaptation})
    wall = time.perf_counter() - t_start
    figs = plot_all(out, study, sur, curves, tuning, traces, rows) + rl_figure
    if adaptation:
        figs += plot_adaptation(out, adaptation, adapt_traces, 1.0 / cfg.control_rate)
    cfg_d = asdict(cfg)
    write_rows_csv(out / "runs.csv", rows)
    results = {"config": cfg_d, "study": {c: s.as_json() for c, s in study.items()},
               "surrogate": {c: s.as_json() for c, s in sur.items()}, "gp_beats_low_gain_fraction": frac,
               "gp_beats_low_gain_fraction_per_tick": frac_tick, "gp_update_predict": timing,
               "gp_update_predict_by_variant": timings, "gp_rejected": gp_rejected,
               "tuned_pd": {"kp": kp_t, "kd": kd_t, "search": tuning}, "rl": rl_info, "learning_curves": curves,
               "gains": {k: list(v) for k, v in gains.items()},
               "seeds": {"study": cfg.seed, "development": cfg.development_seed},
               "participant_model": participant_model_name(study_ps[0]), "learner_diagnostics": diagnostics,
               "learner_diagnostics_summary": diag_summary, "adaptation": adaptation,
               "adaptation_kpi_fraction": adapt_kpi, "safety": safety, "wall_s": wall}
    write_json(out / "results.json", results)
    write_summary_md(out / "summary.md", config=cfg_d, study=study, surrogate=sur, gp_frac=frac, gp_timing=timing,
                     rl_info=rl_info, tuning=tuning, figures=figs, notes=notes, wall_s=wall, extra=results)
    results["figures"] = figs
    return results
