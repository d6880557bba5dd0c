"""RL baselines with stable-baselines3 on the rehyb envs: training, saving, loading, evaluation.

The four baselines of the study are ``train_policy(algo, residual, ...)`` with ``algo in ("ppo",
"sac")`` and ``residual in (True, False)``:

* **residual** -- the policy's action ``a in [-1, 1]^d`` is added to CTC + low-gain PD (paper 1
  eqs. (13)-(15), Table I "low": ``k_p = 1, k_d = 0.1``) with authority ``residual_scale`` (20 N by
  default), :class:`rehyb_envs.wrappers.ResidualAction`;
* **plain** -- ``a`` is mapped affinely to the full force box (:func:`rehyb_envs.wrappers.normalized_actions`).

Every env of the vectorised training runs a :class:`~rehyb_envs.wrappers.ParticipantPool` over the
training participants (a new seeded participant each episode) and sees
:func:`~rehyb_envs.wrappers.tracking_observation`; SB3's ``VecNormalize`` normalises observations
and rewards (the reward of :mod:`rehyb_envs.base` spans ``[0, c_max]`` per step and a large penalty
on a safety stop); ``SubprocVecEnv`` runs ``n_envs`` (2) worker processes. ``EvalCallback`` evaluates
the deterministic policy on held-out participants (one run each, in turn) every ``eval_freq``
steps and keeps the best one (the *chosen checkpoint*, with its ``VecNormalize`` statistics);
``CheckpointCallback`` saves models and statistics; SB3's logger writes CSV (and TensorBoard when
installed) to ``out_dir/logs``; SB3's progress bar is on by default.

Seeds (documented convention): study participants are ``make_participants(9, seed=0)`` -- never
train or select on them; training pools use :data:`TRAIN_POOL_SEED` (200) and EvalCallback pools
:data:`EVAL_POOL_SEED` (300).

Saved policy (``out_dir/policy.zip`` + ``policy_vecnormalize.pkl`` + ``policy.json``):
:func:`load_policy` gives an object with ``reset()`` and ``act(obs) -> action`` in physical units
for any evaluation loop on the plain env (same observation as the env returns), identical to
the action taken through the training wrappers.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ALGOS", "EVAL_POOL_SEED", "STUDY_SEED", "TRAIN_POOL_SEED", "LoadedPolicy", "TrainResult", "crash_policy",
           "evaluate_controller", "load_policy", "make_training_env", "plot_learning_curve", "train_policy"]

TRAIN_POOL_SEED = 200
"""Seed of the RL training participant pools (``make_participants(n, seed=200)``)."""
EVAL_POOL_SEED = 300
"""Seed of the EvalCallback (model selection) participants (``make_participants(n, seed=300)``)."""
STUDY_SEED = 0
"""Seed of the study's participants (``make_participants(9, seed=0)``): held out, never trained or selected on."""
ALGOS = ("ppo", "sac")

DEFAULT_ENV = "rehyb/Manipulandum-v0"


# --------------------------------------------------------------------------- env stack
def make_training_env(env_id: str, participants: Sequence[Any], seed: int, residual: bool,
                      residual_scale: float = 20.0, base_gains: str = "low", env_kwargs: Mapping[str, Any] | None = None,
                      order: str = "random") -> Any:
    """The wrapped env one RL worker steps: pool -> residual or normalised action -> tracking observation.

    ``env_kwargs`` go to :func:`rehyb_envs.make` (e.g. ``{"repetitions": 1}`` for one-lap episodes).
    """
    import rehyb_envs
    from rehyb_envs.wrappers import (
        ParticipantPool,
        ResidualAction,
        ctc_pd_base,
        normalized_actions,
        tracking_observation,
    )

    kw = dict(env_kwargs or {})
    kw.setdefault("participant", participants[0] if participants else None)
    env = rehyb_envs.make(env_id, **kw)
    env = ParticipantPool(env, participants, seed=seed, order=order)
    env = ResidualAction(env, ctc_pd_base(env, base_gains), residual_scale) if residual else normalized_actions(env)
    return tracking_observation(env)


def _worker_factory(env_id: str, participants: Sequence[Any], seed: int, residual: bool, residual_scale: float,
                    base_gains: str, env_kwargs: Mapping[str, Any] | None, order: str, monitor_file: str | None) -> Callable[[], Any]:
    def _init() -> Any:
        import torch
        from stable_baselines3.common.monitor import Monitor

        torch.set_num_threads(1)
        env = make_training_env(env_id, participants, seed, residual, residual_scale, base_gains, env_kwargs, order)
        return Monitor(env, filename=monitor_file)

    return _init


# --------------------------------------------------------------------------- training
@dataclass
class TrainResult:
    """What :func:`train_policy` returns (also written to ``out_dir/result.json``)."""

    algo: str
    residual: bool
    policy_path: str
    """Chosen checkpoint (best EvalCallback mean return; the final model when no evaluation ran)."""
    vecnormalize_path: str | None
    meta_path: str
    final_policy_path: str
    learning_curve: dict[str, list[float]]
    """``timesteps``, ``eval_return_mean``, ``eval_return_std``, ``eval_completed_fraction`` per evaluation."""
    train_curve: dict[str, list[float]]
    """``timesteps``, ``episode_return`` of the training episodes (Monitor)."""
    chosen_timestep: int | None
    chosen_eval_return: float | None
    train_s: float
    timesteps: int
    n_envs: int
    seed: int
    out_dir: str
    config: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> TrainResult:
        return TrainResult(**dict(d))


def _algo_defaults(algo: str, timesteps: int, n_envs: int) -> dict[str, Any]:
    """Hyperparameters (chosen a priori / from SB3 and RL-Zoo defaults for continuous control, not
    tuned on the study participants): PPO with 1024 steps per env and rollout, SAC with a 1000-step
    warm-up and a 100k replay buffer."""
    if algo == "ppo":
        n_steps = int(max(64, min(1024, timesteps // (4 * n_envs))))
        return {"n_steps": n_steps, "batch_size": int(min(256, n_steps * n_envs)), "learning_rate": 3e-4,
                "gae_lambda": 0.95, "gamma": 0.99, "n_epochs": 10, "ent_coef": 0.0, "clip_range": 0.2,
                "policy_kwargs": {"log_std_init": -1.0, "net_arch": [64, 64]}}
    return {"learning_starts": int(min(1000, max(100, timesteps // 10))), "buffer_size": 100_000, "batch_size": 256,
            "gamma": 0.99, "learning_rate": 3e-4, "train_freq": 1, "gradient_steps": 1,
            "policy_kwargs": {"net_arch": [64, 64]}}


class _SaveVecNormalizeOnBest:
    """EvalCallback ``callback_on_new_best``: store the training VecNormalize statistics next to ``best_model.zip``."""

    def __new__(cls, path: str) -> Any:
        from stable_baselines3.common.callbacks import BaseCallback

        class _Cb(BaseCallback):
            def _on_step(self) -> bool:
                vn = self.model.get_vec_normalize_env()
                if vn is not None:
                    vn.save(path)
                return True

        return _Cb()


def train_policy(algo: str, residual: bool, train_participants: Sequence[Any], eval_participants: Sequence[Any],
                 timesteps: int, out_dir: str | os.PathLike, seed: int = 0, *, env_id: str = DEFAULT_ENV,
                 env_kwargs: Mapping[str, Any] | None = None, residual_scale: float = 20.0, base_gains: str = "low",
                 n_envs: int = 2, vec_env: str = "subproc", normalize: bool = True, eval_freq: int | None = None,
                 checkpoint_freq: int | None = None, progress_bar: bool = True, algo_kwargs: Mapping[str, Any] | None = None,
                 verbose: int = 0) -> TrainResult:
    """Train one SB3 baseline and save it with its VecNormalize statistics.

    Args:
        algo: ``"ppo"`` or ``"sac"``; residual: add the policy to CTC + ``base_gains`` PD (else plain RL).
        train_participants / eval_participants: disjoint pools (e.g. ``make_participants(32, seed=200)``
            and ``make_participants(6, seed=300)``); never the study's participants.
        timesteps: total environment steps (all workers together).
        out_dir: folder for ``policy.zip``, ``policy_vecnormalize.pkl``, ``policy.json``, ``result.json``,
            ``checkpoints/``, ``eval/evaluations.npz``, ``logs/progress.csv`` (+ TensorBoard), ``monitor/``.
        seed: seed of the algorithm and of the pools' generators.
        env_kwargs: JSON-serialisable kwargs of the env (default ``{"repetitions": 1}``: one-lap episodes).
        n_envs: training workers; vec_env: ``"subproc"`` (one process each) or ``"dummy"``.
        normalize: wrap in ``VecNormalize`` (observations and rewards).
        eval_freq: steps (all workers) between evaluations; default ``max(timesteps // 10, 1)``.
        checkpoint_freq: steps between checkpoints; default ``max(timesteps // 4, 1)``.
        algo_kwargs: overrides of :func:`_algo_defaults`.
    """
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
    if not (isinstance(timesteps, (int, np.integer)) and timesteps >= 1):
        raise ValueError(f"timesteps must be an integer >= 1, got {timesteps!r}")
    if not train_participants or not eval_participants:
        raise ValueError("train_participants and eval_participants must be non-empty sequences")
    ids_t = {id(p) for p in train_participants}
    if any(id(p) in ids_t for p in eval_participants) or any(p in list(train_participants) for p in eval_participants):
        raise ValueError("eval_participants must be disjoint from train_participants")
    if not (isinstance(n_envs, int) and n_envs >= 1):
        raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
    if vec_env not in ("subproc", "dummy"):
        raise ValueError(f"vec_env must be 'subproc' or 'dummy', got {vec_env!r}")
    env_kwargs = dict({"repetitions": 1} if env_kwargs is None else env_kwargs)
    json.dumps(env_kwargs)  # must be JSON-serialisable (saved with the policy)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    timesteps = int(timesteps)
    eval_freq = int(eval_freq or max(timesteps // 10, 1))
    checkpoint_freq = int(checkpoint_freq or max(timesteps // 4, 1))
    (out / "monitor").mkdir(exist_ok=True)
    factories = [_worker_factory(env_id, list(train_participants), seed * 1000 + i, residual, residual_scale, base_gains,
                                 env_kwargs, "random", str(out / "monitor" / f"train_{i}")) for i in range(n_envs)]
    venv = SubprocVecEnv(factories) if (vec_env == "subproc" and n_envs > 1) else DummyVecEnv(factories)
    eval_venv = DummyVecEnv([_worker_factory(env_id, list(eval_participants), seed * 1000 + 999, residual, residual_scale,
                                             base_gains, env_kwargs, "cycle", None)])
    hp = _algo_defaults(algo, timesteps, n_envs)
    hp.update(dict(algo_kwargs or {}))
    gamma = float(hp.get("gamma", 0.99))
    if normalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=gamma)
        eval_venv = VecNormalize(eval_venv, training=False, norm_obs=True, norm_reward=False, clip_obs=10.0, gamma=gamma)
    cls = {"ppo": PPO, "sac": SAC}[algo]
    model = cls("MlpPolicy", venv, seed=seed, device="cpu", verbose=verbose, **hp)
    fmt = ["csv"] + (["stdout"] if verbose else [])
    try:
        import tensorboard  # noqa: F401

        fmt.append("tensorboard")
    except ImportError:
        pass
    model.set_logger(configure(str(out / "logs"), fmt))
    eval_cb = EvalCallback(
        eval_venv, n_eval_episodes=len(eval_participants), eval_freq=max(eval_freq // n_envs, 1),
        log_path=str(out / "eval"), best_model_save_path=str(out / "best"), deterministic=True, verbose=0,
        callback_on_new_best=_SaveVecNormalizeOnBest(str(out / "best" / "best_vecnormalize.pkl")) if normalize else None)
    ckpt_cb = CheckpointCallback(save_freq=max(checkpoint_freq // n_envs, 1), save_path=str(out / "checkpoints"),
                                 name_prefix=algo, save_vecnormalize=normalize)
    t0 = time.perf_counter()
    try:
        model.learn(total_timesteps=timesteps, callback=CallbackList([eval_cb, ckpt_cb]), progress_bar=progress_bar)
        train_s = time.perf_counter() - t0
        model.save(str(out / "final_model.zip"))
        if normalize:
            venv.save(str(out / "final_vecnormalize.pkl"))
    finally:
        venv.close()
        eval_venv.close()

    curve = {"timesteps": [], "eval_return_mean": [], "eval_return_std": [], "eval_completed_fraction": []}
    ev = out / "eval" / "evaluations.npz"
    if ev.exists():
        z = np.load(ev)
        res = np.asarray(z["results"], dtype=float)
        curve = {"timesteps": [int(t) for t in z["timesteps"]], "eval_return_mean": res.mean(axis=1).tolist(),
                 "eval_return_std": res.std(axis=1).tolist(),
                 # the reward of rehyb_envs.base: completed runs return >= 0, failed runs < 0
                 "eval_completed_fraction": (res >= 0).mean(axis=1).tolist()}
    best = out / "best" / "best_model.zip"
    chosen_t, chosen_r = None, None
    if best.exists() and curve["timesteps"]:
        i = int(np.argmax(curve["eval_return_mean"]))
        chosen_t, chosen_r = int(curve["timesteps"][i]), float(curve["eval_return_mean"][i])
        src_model, src_vn = best, out / "best" / "best_vecnormalize.pkl"
    else:
        src_model, src_vn = out / "final_model.zip", out / "final_vecnormalize.pkl"
    shutil.copy2(src_model, out / "policy.zip")
    vn_path = None
    if normalize:
        shutil.copy2(src_vn, out / "policy_vecnormalize.pkl")
        vn_path = str(out / "policy_vecnormalize.pkl")
    meta = {"algo": algo, "residual": bool(residual), "env_id": env_id, "env_kwargs": env_kwargs,
            "residual_scale": float(residual_scale), "base_gains": base_gains, "observation": "tracking",
            "normalize": bool(normalize), "timesteps": timesteps, "chosen_timestep": chosen_t}
    (out / "policy.json").write_text(json.dumps(meta, indent=1))
    train_curve = _monitor_curve(out / "monitor")
    result = TrainResult(algo=algo, residual=bool(residual), policy_path=str(out / "policy.zip"), vecnormalize_path=vn_path,
                         meta_path=str(out / "policy.json"), final_policy_path=str(out / "final_model.zip"),
                         learning_curve=curve, train_curve=train_curve, chosen_timestep=chosen_t, chosen_eval_return=chosen_r,
                         train_s=float(train_s), timesteps=timesteps, n_envs=n_envs, seed=int(seed), out_dir=str(out),
                         config={"hyperparameters": _jsonable(hp), "eval_freq": eval_freq, "checkpoint_freq": checkpoint_freq,
                                 "vec_env": vec_env, "n_train_participants": len(train_participants),
                                 "n_eval_participants": len(eval_participants), **meta})
    (out / "result.json").write_text(json.dumps(result.to_json(), indent=1))
    return result


def _jsonable(d: Any) -> Any:
    return json.loads(json.dumps(d, default=str))


def _monitor_curve(folder: Path) -> dict[str, list[float]]:
    """Training episodes of all workers in order of wall time: cumulative timesteps and return."""
    rows = []
    for f in sorted(folder.glob("*.monitor.csv")):
        lines = f.read_text().splitlines()[2:]
        for ln in lines:
            r, n, t = ln.split(",")[:3]
            rows.append((float(t), float(r), int(n)))
    rows.sort()
    steps = np.cumsum([n for _, _, n in rows]).tolist() if rows else []
    return {"timesteps": [float(s) for s in steps], "episode_return": [r for _, r, _ in rows]}


# --------------------------------------------------------------------------- loading
class LoadedPolicy:
    """A saved baseline as a controller (and a :class:`rehyb_torch.control.Policy`): ``act(obs)``
    maps the plain env's observation ``[5 d + 1]`` to the physical action ``[d]`` (deterministic),
    through the same tracking features, frozen VecNormalize statistics and residual / affine action
    map as in training."""

    def __init__(self, model: Any, meta: Mapping[str, Any], vecnormalize: Any | None, base: Any | None,
                 low: np.ndarray, high: np.ndarray, dof: int) -> None:
        self.model, self.meta, self.vecnormalize, self.base = model, dict(meta), vecnormalize, base
        self.low, self.high, self.dof = low, high, dof
        self.scale = np.broadcast_to(np.asarray(meta["residual_scale"], dtype=np.float64), (dof,)).copy()

    def reset(self, seed: int | None = None) -> None:
        """Nothing to reset (MLP policies are stateless); present for evaluation loops."""

    def policy_action(self, obs: np.ndarray) -> np.ndarray:
        """The policy's normalised action ``[-1, 1]^d`` for a physical observation (one small MLP
        forward per tick, so on one thread: a second one only forks and spins)."""
        from rehyb_envs.wrappers import tracking_features
        from rehyb_torch.threads import hot_path

        o = np.asarray(obs, dtype=np.float64)
        if o.shape != (5 * self.dof + 1,) or not np.isfinite(o).all():
            raise ValueError(f"obs must be a finite array of shape ({5 * self.dof + 1},), got shape {o.shape}")
        x = tracking_features(o, self.dof)[None]
        if self.vecnormalize is not None:
            x = self.vecnormalize.normalize_obs(x)
        with hot_path(0, blas=False):
            a, _ = self.model.predict(x, deterministic=True)
        return np.clip(np.asarray(a, dtype=np.float64).reshape(self.dof), -1.0, 1.0)

    def act(self, obs: np.ndarray, info: Mapping[str, Any] | None = None) -> np.ndarray:
        """Physical action ``[d]`` (N / N m) for the env observation ``obs [5 d + 1]`` (``info`` unused)."""
        a = self.policy_action(obs)
        if self.meta["residual"]:
            ub = np.asarray(self.base.act(np.asarray(obs, dtype=np.float64)), dtype=np.float64)
            return np.clip(ub + self.scale * a, self.low, self.high)
        return self.low + (a + 1.0) * 0.5 * (self.high - self.low)


def load_policy(path: str | os.PathLike) -> LoadedPolicy:
    """Load ``policy.zip`` (or its folder) saved by :func:`train_policy`, with its VecNormalize
    statistics (``policy_vecnormalize.pkl``) and ``policy.json``; no retraining, no env stepping."""
    import torch
    from stable_baselines3 import PPO, SAC

    import rehyb_envs
    from rehyb_envs.wrappers import ctc_pd_base

    p = Path(path)
    if p.is_dir():
        p = p / "policy.zip"
    if not p.exists():
        raise FileNotFoundError(f"no saved policy at {p}")
    meta_p = p.with_name(p.stem + ".json")
    if not meta_p.exists():
        raise FileNotFoundError(f"{meta_p} (the policy's metadata) not found next to {p}")
    meta = json.loads(meta_p.read_text())
    if meta.get("algo") not in ALGOS:
        raise ValueError(f"{meta_p}: algo must be one of {ALGOS}, got {meta.get('algo')!r}")
    torch.set_num_threads(1)
    model = {"ppo": PPO, "sac": SAC}[meta["algo"]].load(str(p), device="cpu")
    vn = None
    if meta.get("normalize", False):
        vn_p = p.with_name(p.stem + "_vecnormalize.pkl")
        if not vn_p.exists():
            raise FileNotFoundError(f"{vn_p} (VecNormalize statistics) not found next to {p}")
        with open(vn_p, "rb") as f:
            vn = pickle.load(f)  # SB3's own VecNormalize.save format (written by train_policy)
        vn.training = False
    env = rehyb_envs.make(meta["env_id"], **dict(meta.get("env_kwargs", {})))
    u = env.unwrapped
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    base = ctc_pd_base(env, meta.get("base_gains", "low")) if meta["residual"] else None
    dof = int(u.dof)
    env.close()
    return LoadedPolicy(model, meta, vn, base, low, high, dof)


# --------------------------------------------------------------------------- evaluation
def crash_policy(env: Any) -> Callable[[np.ndarray], np.ndarray]:
    """The maximal-effort policy (``u = action_space.high``): drives the manipulandum into its workspace limit."""
    high = np.asarray(env.action_space.high, dtype=np.float64)
    return lambda obs: high.copy()


def evaluate_controller(controller: Any, participants: Sequence[Any], seeds: Sequence[int], env_id: str = DEFAULT_ENV,
                        env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Run ``controller`` (``act(obs)`` or a callable; optional ``reset()``) once per participant and
    seed on the plain env (:func:`rehyb_torch.control.evaluate_policy`). Returns ``runs``
    (participant, seed, return, sae [m or rad], max_force, failure, ticks) and the aggregates
    ``completed_fraction``, ``sae_mean`` (completed runs), ``max_force_mean`` (all runs),
    ``return_mean``, ``n_runs``.

    SAE is ``sum_k ||q_k - q_ref,k||`` over the control ticks of the run (as in the study)."""
    import rehyb_envs
    from rehyb_torch.control import ObsPolicy, evaluate_policy

    policy = ObsPolicy(controller)
    kw = dict({"repetitions": 1} if env_kwargs is None else env_kwargs)
    runs = []
    for pi, part in enumerate(participants):
        env = rehyb_envs.make(env_id, **{**kw, "participant": part})
        d = int(env.unwrapped.dof)
        acc: list[list[float]] = []

        def record(tr: Any) -> None:
            if tr.step == 0:
                acc.append([0.0, 0.0])
            o = np.asarray(tr.obs, dtype=np.float64)
            acc[-1][0] += float(np.linalg.norm(o[:d] - o[2 * d:3 * d]))
            acc[-1][1] = max(acc[-1][1], float(np.linalg.norm(tr.info["u"])))

        for s, res, (sae_k, fmax) in zip(seeds, evaluate_policy(env, policy, seeds=seeds, callback=record), acc):
            runs.append({"participant": getattr(part, "participant_id", str(pi)), "index": pi, "seed": int(s),
                         "return": res.episode_return, "sae": sae_k, "max_force": fmax,
                         "failure": bool(res.final_info.get("failure", res.terminated)), "ticks": res.length})
        env.close()
    done = [r for r in runs if not r["failure"]]
    return {"runs": runs, "n_runs": len(runs), "completed_fraction": len(done) / max(len(runs), 1),
            "sae_mean": float(np.mean([r["sae"] for r in done])) if done else math.nan,
            "max_force_mean": float(np.mean([r["max_force"] for r in runs])) if runs else math.nan,
            "return_mean": float(np.mean([r["return"] for r in runs])) if runs else math.nan}


# --------------------------------------------------------------------------- figure
def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(y) < 2:
        return y
    w = min(window, len(y))
    pad = np.concatenate([np.full(w // 2, y[0]), y, np.full(w - 1 - w // 2, y[-1])])
    return np.convolve(pad, np.ones(w) / w, mode="valid")


def plot_learning_curve(results: Mapping[str, TrainResult | Mapping[str, Any]], path: str | os.PathLike,
                        reference_return: float | None = None, reference_label: str = "CTC + tuned PD",
                        smooth: int = 3, minutes: Mapping[str, float] | None = None,
                        colors: Mapping[str, str] | None = None) -> str:
    """Learning curves (EvalCallback mean return on the held-out participants vs timesteps).

    Top: return per episode (moving average over ``smooth`` evaluations, raw points faint), a
    horizontal reference line at ``reference_return`` (the tuned PD's mean return on the same
    reward and participants), the chosen checkpoint marked with a star; bottom: completed fraction
    per evaluation (failed runs show as the gap to 1). ``colors`` maps names to colours (e.g. the
    study report's one colour per controller). Returns the PNG path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    for name, res in results.items():
        r = res.to_json() if isinstance(res, TrainResult) else dict(res)
        lc = r["learning_curve"]
        t = np.asarray(lc["timesteps"], dtype=float)
        if t.size == 0:
            ax.plot([], [], label=f"{name} (no evaluation)")
            continue
        y = np.asarray(lc["eval_return_mean"], dtype=float)
        n_eval = r.get("config", {}).get("n_eval_participants", "?")
        mins = f", {minutes[name]:.1f} min" if minutes and name in minutes else ""
        kw = {"color": colors[name]} if colors and name in colors else {}
        (line,) = ax.plot(t, _smooth(y, smooth), lw=2, label=f"{name} ({r['timesteps']} steps{mins}; n = {n_eval} runs/point)", **kw)
        ax.plot(t, y, "o", ms=3, alpha=0.35, color=line.get_color())
        if r.get("chosen_timestep") is not None:
            ax.plot([r["chosen_timestep"]], [r["chosen_eval_return"]], "*", ms=14, color=line.get_color(),
                    markeredgecolor="k", zorder=5)
        ax2.plot(t, lc["eval_completed_fraction"], "o-", ms=3, color=line.get_color())
    if reference_return is not None and math.isfinite(reference_return):
        ax.axhline(reference_return, color="k", ls="--", lw=1, label=f"{reference_label} (same reward)")
    ax.plot([], [], "*", color="0.5", markeredgecolor="k", ms=10, label="chosen checkpoint")
    ax.axhline(0.0, color="tab:red", lw=0.8, alpha=0.6)
    ax.text(0.01, 0.0, "a failed run returns < 0, a completed one >= 0", transform=ax.get_yaxis_transform(), fontsize=7,
            color="tab:red", va="bottom")
    ax.set_ylabel("mean eval return per run [-]")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    ax2.set_ylabel("completed fraction")
    ax2.set_ylim(-0.05, 1.05)
    ax2.set_xlabel("training timesteps (all workers)")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    out = str(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
