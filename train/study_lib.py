"""Simulated user study of paper 1 Sec. V on ``rehyb/Manipulandum-v0``: controllers, run loop,
tuned-PD search, RL baselines (stable-baselines3) and the study driver.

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
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from study_metrics import RunSpec, make_schedule, max_force_norm, sae, summarise, gp_beats_fraction, tuning_cost

__all__ = [
    "StudyConfig",
    "PDController",
    "GPController",
    "PolicyController",
    "run_episode",
    "make_study_env",
    "tune_pd",
    "train_rl",
    "run_study",
    "ENV_ID",
]

ENV_ID = "rehyb/Manipulandum-v0"

# Paper 1 Table I, used when rehyb_torch.control.GAINS_TABLE_I is not importable under that name.
_TABLE_I = {"low_gain": (1.0, 0.1), "high_gain": (600.0, 60.0), "gp": (1.0, 0.1), "tuned_pd": (35.0, 3.5)}


def table_i_gains() -> dict[str, tuple[float, float]]:
    """(k_p, k_d) per controller from ``rehyb_torch.control.GAINS_TABLE_I`` (paper 1 Table I)."""
    from rehyb_torch.control import GAINS_TABLE_I

    out = {}
    for name in _TABLE_I:
        g = GAINS_TABLE_I[name]
        kp = getattr(g, "kp", None)
        kd = getattr(g, "kd", None)
        if kp is None:
            kp, kd = g[0], g[1]
        out[name] = (float(kp), float(kd))
    return out


@dataclass
class StudyConfig:
    """Knobs of the study; defaults are the small default (minutes on 2 cores)."""

    n_participants: int = 9
    repetitions: int = 1
    train_runs: int = 1
    test_runs: int = 4
    seed: int = 0
    control_rate: float = 200.0
    controllers: tuple[str, ...] = ("low_gain", "high_gain", "gp", "tuned_pd", "ppo", "sac")
    ppo_timesteps: int = 20_000
    sac_timesteps: int = 2_000
    rl_train_participants: int = 16
    rl_episode_repetitions: int = 1
    rl_residual: bool = False
    tune_kp_grid: tuple[float, ...] = (1.0, 3.0, 10.0, 20.0, 35.0, 60.0, 100.0, 200.0, 600.0)
    tune_force_weight: float = 1.0
    tune_tolerance: float = 0.05
    gp_n_bar: int = 100
    gp_persist: bool = True
    include_surrogate: bool = True
    full: bool = False
    load_policies: str | None = None
    trace_participant: int = 0

    @staticmethod
    def full_scale(**kw: Any) -> "StudyConfig":
        """Paper-scale study: five repetitions per run, larger RL budgets."""
        base = dict(repetitions=5, ppo_timesteps=500_000, sac_timesteps=100_000, rl_episode_repetitions=1,
                    rl_residual=True, full=True)
        base.update(kw)
        return StudyConfig(**base)


# --------------------------------------------------------------------------- environment adapter
def make_study_env(participant: Any, cfg: StudyConfig, repetitions: int | None = None, **kw: Any) -> gym.Env:
    """The manipulandum env for one participant, ``repetitions`` references per episode."""
    import rehyb_envs  # noqa: F401  (registers the ids)

    return gym.make(
        ENV_ID,
        participant=participant,
        control_rate=cfg.control_rate,
        repetitions=cfg.repetitions if repetitions is None else repetitions,
        **kw,
    )


def _env_state(env: gym.Env) -> tuple[np.ndarray, np.ndarray]:
    """Measured joint position and velocity ``[d], [d]`` of the device."""
    u = env.unwrapped
    return np.asarray(u.q, float).copy(), np.asarray(u.qd, float).copy()


def _force_to_action(env: gym.Env, force: np.ndarray) -> np.ndarray:
    """Convert a force [N] into the env's action (identity when the action space is in newtons)."""
    scale = float(getattr(env.unwrapped, "action_scale", 1.0))
    return (force / scale).astype(env.action_space.dtype)


def _force_limit(env: gym.Env) -> np.ndarray:
    u = env.unwrapped
    lim = getattr(u, "u_max", None)
    if lim is None:
        lim = env.action_space.high * float(getattr(u, "action_scale", 1.0))
    return np.broadcast_to(np.asarray(lim, float), (2,)).copy()


# --------------------------------------------------------------------------- controllers
class PDController:
    """CTC + PD, eqs. (14)-(15), via ``rehyb_torch.control.CTCPD``."""

    learns = False

    def __init__(self, dynamics: Any, kp: float, kd: float) -> None:
        from rehyb_torch.control import CTCPD

        self.kp, self.kd = float(kp), float(kd)
        self.ctrl = CTCPD(dynamics, kp, kd)

    def begin_run(self) -> None:
        pass

    def act(self, q: np.ndarray, qd: np.ndarray, ref: Mapping[str, np.ndarray], t: float, obs: Any) -> np.ndarray:
        with torch.no_grad():
            u = self.ctrl(*(torch.as_tensor(v, dtype=torch.float64) for v in (q, qd, ref["q_ref"], ref["qd_ref"], ref["qdd_ref"])))
        return u.numpy().astype(float)

    def observe(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, t: float, u: np.ndarray) -> None:
        pass


class GPController(PDController):
    """CTC + low-gain PD + LoG-GP feedforward, eq. (13), learned online (eqs. (10)-(12)).

    Per tick: the training pair of the previous tick is added, then the feedforward is predicted at
    ``[q, qd, qdd_ref, t]`` (predict-then-update; see ``rehyb_torch.control.online_learning``).
    ``update_predict_s`` collects the per-tick wall time of the LoG-GP update + prediction.
    """

    learns = True

    def __init__(self, dynamics: Any, kp: float, kd: float, dof: int, input_scale: torch.Tensor, seed: int,
                 n_bar: int = 100, persist: bool = True, **gp_kw: Any) -> None:
        super().__init__(dynamics, kp, kd)
        from rehyb_torch.control.online_learning import OnlineResidualLearner

        self._make = lambda: OnlineResidualLearner(dynamics, dof, input_scale=input_scale, n_bar=n_bar, seed=seed, **gp_kw)
        self.learner = self._make()
        self.persist = persist
        self.update_predict_s: list[float] = []
        self._prev: tuple | None = None
        self.rejected = 0

    def begin_run(self) -> None:
        self._prev = None
        if not self.persist:
            self.learner = self._make()

    def act(self, q: np.ndarray, qd: np.ndarray, ref: Mapping[str, np.ndarray], t: float, obs: Any) -> np.ndarray:
        u = super().act(q, qd, ref, t, obs)
        t0 = time.perf_counter()
        try:
            ff = self.learner.step(q, qd, ref["qdd_ref"], t, prev=self._prev)
        except ValueError:
            # a rejected measurement is not learned; the model is unchanged, keep controlling
            self.rejected += 1
            ff = self.learner.feedforward(q, qd, ref["qdd_ref"], t)
        self.update_predict_s.append(time.perf_counter() - t0)
        self._prev = None
        return u + ff.numpy()

    def observe(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, t: float, u: np.ndarray) -> None:
        self._prev = (q, qd, qdd, t, u)


class PolicyController:
    """A stable-baselines3 policy acting on the env's observation (deterministic actions).

    ``residual`` policies act in a wrapped action space: their force is ``base + scale * a``.
    """

    learns = False

    def __init__(self, model: Any, residual_base: PDController | None = None, residual_scale: float = 0.0) -> None:
        self.model = model
        self.base = residual_base
        self.scale = residual_scale

    def begin_run(self) -> None:
        pass

    def act(self, q: np.ndarray, qd: np.ndarray, ref: Mapping[str, np.ndarray], t: float, obs: Any) -> np.ndarray:
        a, _ = self.model.predict(obs, deterministic=True)
        a = np.asarray(a, float).reshape(-1)
        if self.base is not None:
            return self.base.act(q, qd, ref, t, obs) + self.scale * np.clip(a, -1, 1)
        return a * float(getattr(self, "action_scale", 1.0))

    def observe(self, *args: Any) -> None:
        pass


# --------------------------------------------------------------------------- run loop
def _refs(info: Mapping[str, Any]) -> dict[str, np.ndarray]:
    return {k: np.asarray(info[k], float) for k in ("q_ref", "qd_ref", "qdd_ref")}


def run_episode(env: gym.Env, controller: Any, seed: int, keep_trace: bool = False) -> dict[str, Any]:
    """One experiment run: reset with ``seed``, control until the env ends the run.

    Returns ``sae`` [m], ``max_force`` [N] (norm of the applied, saturated force), ``failure``
    (workspace limit), ``ticks``, ``duration_s``, ``return`` (sum of env rewards) and optionally
    ``trace`` (``pos``, ``pos_ref`` ``[T, d]``).
    """
    obs, info = env.reset(seed=int(seed))
    controller.begin_run()
    dt = 1.0 / float(getattr(env.unwrapped, "control_rate", 200.0))
    lim = _force_limit(env)
    q, qd = _env_state(env)
    ref = _refs(info)
    pos, pos_ref, forces = [], [], []
    ret, failure, k = 0.0, False, 0
    while True:
        t = k * dt
        u = controller.act(q, qd, ref, t, obs)
        if not np.all(np.isfinite(u)):
            raise RuntimeError(f"controller {type(controller).__name__} produced a non-finite force {u}")
        u = np.clip(u, -lim, lim)
        pos.append(q.copy())
        pos_ref.append(ref["q_ref"].copy())
        forces.append(u.copy())
        obs, r, term, trunc, info = env.step(_force_to_action(env, u))
        ret += float(r)
        q1, qd1 = _env_state(env)
        qdd = np.asarray(info["qdd"], float) if "qdd" in info else (qd1 - qd) / dt
        controller.observe(q, qd, qdd, t, u)
        q, qd = q1, qd1
        k += 1
        if term or trunc:
            failure = bool(info.get("failure", term))
            break
        ref = _refs(info)
    P, R, U = np.asarray(pos), np.asarray(pos_ref), np.asarray(forces)
    out = {"sae": sae(P, R), "max_force": max_force_norm(U), "failure": failure, "ticks": k,
           "duration_s": k * dt, "return": ret}
    if keep_trace:
        out["trace"] = {"pos": P, "pos_ref": R}
    return out


# --------------------------------------------------------------------------- tuned PD (Sec. V-C)
def tune_pd(env: gym.Env, dynamics: Any, cfg: StudyConfig, seed: int) -> tuple[float, float, list[dict[str, Any]]]:
    """Documented gain search on the surrogate participant (paper 1 Sec. V-C).

    Grid over ``k_p`` (``cfg.tune_kp_grid``) with ``k_d = k_p / 10`` (the ratio of every column of
    Table I); one run per gain with the same seed. Cost (``study_metrics.tuning_cost``)::

        J(k) = SAE(k) / max_grid SAE + w * Fmax(k) / max_grid Fmax     (failed run: J = inf)

    Both terms are normalised by the grid's worst value so they are dimensionless; ``w =
    cfg.tune_force_weight``. Cautious tuning (the PD must be safe for every user): among the gains
    whose cost is within ``cfg.tune_tolerance`` (relative) of the minimum, the lowest ``k_p`` wins.
    Returns ``(k_p, k_d, table)``.
    """
    table = []
    for kp in tqdm(cfg.tune_kp_grid, desc="tuned-PD search (surrogate)", leave=False):
        r = run_episode(env, PDController(dynamics, kp, kp / 10.0), seed)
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
class RandomParticipantEnv(gym.Env):
    """Training env for RL: each episode runs on a participant drawn at random (seeded) from a
    pool of freshly generated participants (disjoint seeds from the study's), same reward.

    ``residual``: the action ``a in [-1, 1]^d`` is added, scaled by ``residual_scale`` [N], to the
    CTC + low-gain PD force (the residual variant)."""

    metadata = {"render_modes": []}

    def __init__(self, envs: Sequence[gym.Env], seed: int, residual_base: PDController | None = None,
                 residual_scale: float = 20.0) -> None:
        super().__init__()
        self.envs = list(envs)
        self.rng = np.random.default_rng(seed)
        self.cur = self.envs[0]
        self.observation_space = self.cur.observation_space
        self.base = residual_base
        self.scale = float(residual_scale)
        if residual_base is None:
            self.action_space = self.cur.action_space
        else:
            d = self.cur.action_space.shape[0]
            self.action_space = gym.spaces.Box(-1.0, 1.0, (d,), np.float32)
        self._ref: dict[str, np.ndarray] | None = None
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.cur = self.envs[int(self.rng.integers(len(self.envs)))]
        obs, info = self.cur.reset(seed=int(self.rng.integers(2**31 - 1)), options=options)
        self._ref = _refs(info)
        self._t = 0
        return obs, info

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        if self.base is not None:
            q, qd = _env_state(self.cur)
            dt = 1.0 / float(getattr(self.cur.unwrapped, "control_rate", 200.0))
            f = self.base.act(q, qd, self._ref, self._t * dt, None) + self.scale * np.clip(np.asarray(action, float), -1, 1)
            f = np.clip(f, -_force_limit(self.cur), _force_limit(self.cur))
            action = _force_to_action(self.cur, f)
        obs, r, term, trunc, info = self.cur.step(action)
        self._t += 1
        if not (term or trunc):
            self._ref = _refs(info)
        return obs, float(r), bool(term), bool(trunc), info


def _learning_curve(monitor_env: Any) -> dict[str, list[float]]:
    rets = list(map(float, monitor_env.get_episode_rewards()))
    lens = list(map(int, monitor_env.get_episode_lengths()))
    return {"timesteps": list(np.cumsum(lens).astype(float)), "episode_return": rets}


def train_rl(
    name: str,
    train_participants: Sequence[Any],
    dynamics: Any,
    cfg: StudyConfig,
    policy_dir: Path,
) -> tuple[Any, dict[str, Any], dict[str, list[float]]]:
    """Train (or load, with ``cfg.load_policies``) one SB3 baseline: ``ppo``, ``sac``, ``ppo_residual``,
    ``sac_residual``. Returns ``(model, info, learning_curve)``; the policy is saved to
    ``policy_dir / f"{name}.zip"`` and its learning curve next to it as JSON."""
    import json

    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.monitor import Monitor

    algo = name.split("_")[0]
    residual = name.endswith("_residual")
    cls = {"ppo": PPO, "sac": SAC}[algo]
    steps = cfg.ppo_timesteps if algo == "ppo" else cfg.sac_timesteps
    envs = [make_study_env(p, cfg, repetitions=cfg.rl_episode_repetitions) for p in train_participants]
    base = PDController(dynamics, *_TABLE_I["low_gain"]) if residual else None
    seed = cfg.seed + {"ppo": 101, "sac": 202}[algo] + (7 if residual else 0)
    venv = Monitor(RandomParticipantEnv(envs, seed=seed, residual_base=base))
    if cfg.load_policies:
        path = Path(cfg.load_policies) / f"{name}.zip"
        if not path.exists():
            raise FileNotFoundError(f"--load-policies: {path} not found (expected {name}.zip)")
        model = cls.load(str(path), device="cpu")
        lc_path = Path(cfg.load_policies) / f"{name}_learning_curve.json"
        lc = json.loads(lc_path.read_text()) if lc_path.exists() else {"timesteps": [], "episode_return": []}
        meta_path = Path(cfg.load_policies) / f"{name}_info.json"
        info = json.loads(meta_path.read_text()) if meta_path.exists() else {"algo": algo.upper(), "timesteps": None}
        info["loaded"] = True
    else:
        kwargs: dict[str, Any] = {"seed": seed, "device": "cpu", "verbose": 0}
        if algo == "sac":
            kwargs.update(learning_starts=min(1000, max(steps // 4, 100)))
        model = cls("MlpPolicy", venv, **kwargs)
        t0 = time.perf_counter()
        model.learn(total_timesteps=int(steps), progress_bar=False)
        wall = time.perf_counter() - t0
        lc = _learning_curve(venv)
        info = {"algo": algo.upper(), "timesteps": int(steps), "wall_s": wall, "steps_per_s": steps / wall,
                "residual": residual, "loaded": False,
                "final_return": float(np.mean(lc["episode_return"][-3:])) if lc["episode_return"] else float("nan")}
        policy_dir.mkdir(parents=True, exist_ok=True)
        model.save(str(policy_dir / f"{name}.zip"))
        (policy_dir / f"{name}_learning_curve.json").write_text(json.dumps(lc))
        (policy_dir / f"{name}_info.json").write_text(json.dumps(info))
    for e in envs:
        e.close()
    return model, info, lc


# --------------------------------------------------------------------------- driver
def _gp_input_scale(trace: Mapping[str, np.ndarray], duration_s: float) -> torch.Tensor:
    """Per-dimension GP input scales ``[3 d + 1]`` from a reference trace: the peak absolute value
    of ``q_ref``, ``qd_ref``, ``qdd_ref`` per axis (floored), and the run duration for ``t``."""
    parts = []
    for key, floor in (("q_ref", 1e-3), ("qd_ref", 1e-3), ("qdd_ref", 1e-2)):
        parts.append(np.maximum(np.abs(trace[key]).max(axis=0), floor))
    parts.append(np.array([max(duration_s, 1e-3)]))
    return torch.as_tensor(np.concatenate(parts), dtype=torch.float64)


def _reference_trace(env: gym.Env, dynamics: Any, seed: int) -> tuple[dict[str, np.ndarray], float]:
    """Reference samples of one run (driven by the high-gain PD so the run completes)."""
    obs, info = env.reset(seed=seed)
    ctrl = PDController(dynamics, *_TABLE_I["high_gain"])
    dt = 1.0 / float(getattr(env.unwrapped, "control_rate", 200.0))
    lim = _force_limit(env)
    tr: dict[str, list] = {"q_ref": [], "qd_ref": [], "qdd_ref": []}
    k = 0
    while True:
        ref = _refs(info)
        for key in tr:
            tr[key].append(ref[key])
        q, qd = _env_state(env)
        u = np.clip(ctrl.act(q, qd, ref, k * dt, obs), -lim, lim)
        obs, r, term, trunc, info = env.step(_force_to_action(env, u))
        k += 1
        if term or trunc:
            break
    return {k_: np.asarray(v) for k_, v in tr.items()}, k * dt


def _timing_stats(samples_s: Sequence[float]) -> dict[str, float]:
    if not samples_s:
        return {"mean_us": float("nan"), "p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan"), "ticks": 0}
    a = np.asarray(samples_s) * 1e6
    return {"mean_us": float(a.mean()), "p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max()), "ticks": int(a.size)}


def run_study(cfg: StudyConfig, out: Path, progress: bool = True) -> dict[str, Any]:
    """Run the whole study and write the report folder ``out``; returns the results dict."""
    import json
    import shutil

    from rehyb_envs.patients import make_participants, surrogate_participant

    from study_report import plot_all, write_json, write_rows_csv, write_summary_md

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    gains = dict(_TABLE_I)
    try:
        gains.update({k: v for k, v in table_i_gains().items() if k != "tuned_pd"})
    except Exception:  # GAINS_TABLE_I with another layout: keep the paper's numbers
        pass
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
    dynamics = sur_env.unwrapped.dynamics
    ref_trace, run_T = _reference_trace(sur_env, dynamics, seed=cfg.seed + 999)
    gp_scale = _gp_input_scale(ref_trace, run_T)
    kp_t, kd_t, tuning = (gains["tuned_pd"][0], gains["tuned_pd"][1], [])
    if "tuned_pd" in cfg.controllers:
        kp_t, kd_t, tuning = tune_pd(sur_env, dynamics, cfg, seed=cfg.seed + 555)
    gains["tuned_pd"] = (kp_t, kd_t)
    sur_env.close()

    # RL baselines
    rl_names = [c for c in cfg.controllers if c.split("_")[0] in ("ppo", "sac")]
    rl_models: dict[str, Any] = {}
    rl_info: dict[str, Any] = {}
    curves: dict[str, Any] = {}
    if rl_names:
        train_ps = list(make_participants(cfg.rl_train_participants, seed=cfg.seed + 10_000))
        for name in tqdm(rl_names, desc="RL training", disable=not progress):
            m, info, lc = train_rl(name, train_ps, dynamics, cfg, out / "policies")
            rl_models[name], rl_info[name], curves[name] = m, info, lc
        if cfg.load_policies and Path(cfg.load_policies).resolve() != (out / "policies").resolve():
            (out / "policies").mkdir(parents=True, exist_ok=True)
            for f in Path(cfg.load_policies).glob("*"):
                if f.is_file():
                    shutil.copy2(f, out / "policies" / f.name)

    def make_controller(name: str, seed: int) -> Any:
        if name in ("low_gain", "high_gain", "tuned_pd"):
            return PDController(dynamics, *gains[name])
        if name == "gp":
            return GPController(dynamics, *gains["gp"], dof=2, input_scale=gp_scale, seed=seed, n_bar=cfg.gp_n_bar, persist=cfg.gp_persist)
        if name in rl_models:
            base = PDController(dynamics, *gains["low_gain"]) if name.endswith("_residual") else None
            pc = PolicyController(rl_models[name], base, 20.0)
            return pc
        raise ValueError(f"unknown controller {name!r}")

    rows: list[dict[str, Any]] = []
    traces: dict[str, Any] = {}
    gp_times: list[float] = []
    gp_rejected = 0
    bar = tqdm(total=len(sessions) * len(cfg.controllers) * (cfg.train_runs + cfg.test_runs), desc="study runs", disable=not progress)
    for pi, (pid, part) in enumerate(sessions):
        env = make_study_env(part, cfg)
        ctrls = {c: make_controller(c, seed=cfg.seed + 31 * pi) for c in cfg.controllers}
        for spec in make_schedule(pid, cfg.controllers, cfg.test_runs, gen, cfg.train_runs):
            keep = pi == cfg.trace_participant and spec.phase == "test" and spec.controller not in traces
            r = run_episode(env, ctrls[spec.controller], spec.seed, keep_trace=keep)
            if keep:
                traces[spec.controller] = r.pop("trace")
            rows.append({"participant": pid, "surrogate": pid == sur_id, "controller": spec.controller, "phase": spec.phase,
                         "order": spec.order, "seed": spec.seed, "sae": r["sae"], "max_force": r["max_force"],
                         "failure": r["failure"], "ticks": r["ticks"], "duration_s": r["duration_s"],
                         "sae_per_tick": r["sae"] / max(r["ticks"], 1), "return": r["return"]})
            bar.update(1)
            bar.set_postfix(p=pid, c=spec.controller)
        if "gp" in ctrls:
            gp_times += ctrls["gp"].update_predict_s
            gp_rejected += ctrls["gp"].rejected
        env.close()
    bar.close()

    study = {c: summarise(rows, c, study_ids) for c in cfg.controllers}
    sur = {c: summarise(rows, c, [sur_id]) for c in cfg.controllers} if cfg.include_surrogate else {}
    frac = gp_beats_fraction(study["gp"], study["low_gain"], study_ids) if "gp" in study and "low_gain" in study else float("nan")
    timing = _timing_stats(gp_times)
    notes = [f"tuned PD chosen on the surrogate: k_p = {kp_t:g}, k_d = {kd_t:g} (paper: 35 / 3.5).",
             f"LoG-GP measurements rejected (non-finite): {gp_rejected}."]
    wall = time.perf_counter() - t_start
    figs = plot_all(out, study, sur, curves, tuning, traces, rows)
    cfg_d = asdict(cfg)
    write_rows_csv(out / "runs.csv", rows)
    results = {
        "config": cfg_d,
        "study": {c: s.as_json() for c, s in study.items()},
        "surrogate": {c: s.as_json() for c, s in sur.items()},
        "gp_beats_low_gain_fraction": frac,
        "gp_update_predict": timing,
        "gp_rejected": gp_rejected,
        "tuned_pd": {"kp": kp_t, "kd": kd_t, "search": tuning},
        "rl": rl_info,
        "learning_curves": curves,
        "gains": {k: list(v) for k, v in gains.items()},
        "wall_s": wall,
    }
    write_json(out / "results.json", results)
    write_summary_md(out / "summary.md", config=cfg_d, study=study, surrogate=sur, gp_frac=frac, gp_timing=timing,
                     rl_info=rl_info, tuning=tuning, figures=figs, notes=notes, wall_s=wall)
    results["figures"] = figs
    return results
