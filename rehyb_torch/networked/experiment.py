"""Closed-loop experiment of paper 3 Sec. V: feedback-linearising control (19) with a networked LoG-GP.

The plant is simulated directly with MuJoCo at 1 kHz (``mj_step`` with the control torque in
``qfrc_applied``; :class:`PlantEnv`, a thin env without the gymnasium wrappers, for speed) and
driven by the library's one closed-loop driver :func:`rehyb_torch.control.run_episode` with the
:class:`FeedbackLinearisingPolicy`. Per step:

    x = [q, qd];  M = M(q) (known input gain g = M^{-1}, Assumption 3)
    u = M (qdd_ref - mu(x) + nu),   nu = -k_c (lambda e_q + e_qd)             (eq. (19))
    qdd = f(x) + M^{-1} u,          f(x) = M^{-1} (qfrc_passive - qfrc_bias)  (unknown part)

The controller's ``M(q)`` ``[n, n]`` is the rigid-body model of the same MJCF through the Pinocchio
fast path of :func:`rehyb_torch.dynamics.load_dynamics` (``inertia_np``, CRBA incl. armature), not
the simulator's internal ``mj_fullM``; both agree to 1e-10 (tested). The plant keeps MuJoCo's
own quantities as the ground truth (``mass``, ``mass_and_f``, ``f_at``: ``f`` is what is learned).

Every ``tau = 10 ms`` a training pair ``(x_n, y_n = qdd - M^{-1} u + eps)``, ``eps ~ N(0, sigma_y^2)``
(Assumption 2), is offered to the learner; with state noise the learner and the feedback law see
``x + N(0, sigma_x^2)``. The mean ``mu`` is the local prediction of eq. (13).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from rehyb_torch.loggp.leaf import GPHyper
from rehyb_torch.networked.bounds import TrackingErrorBound
from rehyb_torch.networked.scheme import NetworkConfig, NetworkedLoGGP
from rehyb_torch.threads import experiment_threads

__all__ = [
    "PAPER_T_S",
    "TABLE_I",
    "ExperimentSetup",
    "FeedbackLinearisingPolicy",
    "MujocoPlant",
    "PlantEnv",
    "RunResult",
    "SettingTask",
    "estimate_lipschitz_f",
    "exo_setup",
    "feedback_linearising_control",
    "make_model",
    "reference_lipschitz",
    "run_closed_loop",
    "run_setting",
    "run_setting_task",
]

#: Table I of paper 3: bandwidth B [samples/s], delay T_d [s], state-noise std sigma_x [rad].
TABLE_I: dict[str, dict[str, float]] = {
    "low_bandwidth": {"bandwidth": 1500.0, "delay": 0.1, "state_noise": 0.0},
    "medium_bandwidth": {"bandwidth": 3000.0, "delay": 0.1, "state_noise": 0.0},
    "high_bandwidth": {"bandwidth": 10000.0, "delay": 0.1, "state_noise": 0.0},
    "large_delay": {"bandwidth": 10000.0, "delay": 1.0, "state_noise": 0.0},
    "state_noise": {"bandwidth": 1500.0, "delay": 0.1, "state_noise": 1e-4},
}
#: T_s [s] reported in Table I (``None``: learning never stopped).
PAPER_T_S: dict[str, float | None] = {
    "low_bandwidth": 44.67,
    "medium_bandwidth": 60.04,
    "high_bandwidth": None,
    "large_delay": 30.81,
    "state_noise": 43.13,
}


class MujocoPlant:
    """A MuJoCo model driven by joint torques (``qfrc_applied``), contacts/limits as in the XML.

    ``state() -> (q [n], qd [n])``, ``mass() -> M [n, n]``, ``mass_and_f() -> (M [n, n], f [n])`` at the current state,
    ``step(u [n]) -> qdd [n]`` (one ``mj_step``; returns the acceleration used in the step).
    """

    def __init__(self, xml_path: str, q0: np.ndarray | None = None, qd0: np.ndarray | None = None) -> None:
        import mujoco

        self._mj = mujoco
        self.xml_path = xml_path
        self.model = mujoco.MjModel.from_xml_path(xml_path)
        self.data = mujoco.MjData(self.model)
        self.n = self.model.nv
        if self.model.nq != self.model.nv:
            raise ValueError("only hinge/slide joints (nq == nv) are supported")
        if q0 is not None:
            self.data.qpos[:] = q0
        if qd0 is not None:
            self.data.qvel[:] = qd0
        self.data.ctrl[:] = 0.0
        self.q0, self.qd0 = self.data.qpos.copy(), self.data.qvel.copy()
        self.dt = float(self.model.opt.timestep)
        self._M = np.zeros((self.n, self.n))

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.qpos.copy(), self.data.qvel.copy()

    def mass(self) -> np.ndarray:
        """M(q) ``[n, n]`` at the current state."""
        self.data.qfrc_applied[:] = 0.0
        self._mj.mj_forward(self.model, self.data)
        self._mj.mj_fullM(self.model, self._M, self.data.qM)
        return self._M.copy()

    def mass_and_f(self) -> tuple[np.ndarray, np.ndarray]:
        mj = self._mj
        self.data.qfrc_applied[:] = 0.0
        mj.mj_forward(self.model, self.data)
        mj.mj_fullM(self.model, self._M, self.data.qM)
        M = self._M.copy()
        f = np.linalg.solve(M, self.data.qfrc_passive - self.data.qfrc_bias)
        return M, f

    def f_at(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """f(x) at an arbitrary state (restores the simulation state)."""
        qs, vs = self.data.qpos.copy(), self.data.qvel.copy()
        self.data.qpos[:] = q
        self.data.qvel[:] = qd
        _, f = self.mass_and_f()
        self.data.qpos[:] = qs
        self.data.qvel[:] = vs
        self._mj.mj_forward(self.model, self.data)
        return f

    def step(self, u: np.ndarray) -> np.ndarray:
        self.data.qfrc_applied[:] = u
        self._mj.mj_step(self.model, self.data)
        return self.data.qacc.copy()


def feedback_linearising_control(M: np.ndarray, mu: np.ndarray, q: np.ndarray, qd: np.ndarray, q_ref: np.ndarray,
                                 qd_ref: np.ndarray, qdd_ref: np.ndarray, k_c: float, lam: float) -> np.ndarray:
    """eq. (19) per joint: ``u = M (qdd_ref - mu + nu)``, ``nu = -k_c (lambda (q - q_ref) + (qd - qd_ref))``."""
    nu = -k_c * (lam * (q - q_ref) + (qd - qd_ref))
    return M @ (qdd_ref - mu + nu)


def reference_lipschitz(reference: Any, t0: float, t1: float, n: int = 2000) -> float:
    """L_xref = max ||d/dt [q_ref, qd_ref]|| = max ||[qd_ref, qdd_ref]|| on a grid over [t0, t1] (eq. (14))."""
    _, qd, qdd = reference.sample(np.linspace(t0, t1, n))
    return float(np.max(np.linalg.norm(np.concatenate([qd, qdd], 1), axis=1)))


def estimate_lipschitz_f(plant: MujocoPlant, reference: Any, t0: float, t1: float, n_points: int = 60,
                         radius: float = 0.1, seed: int = 0, h: float = 1e-6) -> float:
    """Estimate L_f (Assumption 4): largest spectral norm of the finite-difference Jacobian of f
    at ``n_points`` states within ``radius`` of the reference (an estimate, not a certificate)."""
    rng = np.random.default_rng(seed)
    ts = rng.uniform(t0, t1, n_points)
    q_r, qd_r, _ = reference.sample(ts)
    n = plant.n
    best = 0.0
    for i in range(n_points):
        x = np.concatenate([q_r[i], qd_r[i]]) + rng.uniform(-radius, radius, 2 * n)
        J = np.zeros((n, 2 * n))
        for k in range(2 * n):
            e = np.zeros(2 * n)
            e[k] = h
            fp = plant.f_at((x + e)[:n], (x + e)[n:])
            fm = plant.f_at((x - e)[:n], (x - e)[n:])
            J[:, k] = (fp - fm) / (2 * h)
        best = max(best, float(np.linalg.norm(J, 2)))
    return best


class StateReference:
    """``x_ref(ts [J]) -> [J, 2n]`` from a joint reference with ``sample(times) -> (q, qd, qdd)`` (picklable)."""

    def __init__(self, reference: Any, dtype: torch.dtype = torch.float64) -> None:
        self.reference = reference
        self.dtype = dtype

    def __call__(self, ts: torch.Tensor) -> torch.Tensor:
        q, qd, _ = self.reference.sample(ts.detach().cpu().numpy())
        return torch.as_tensor(np.concatenate([q, qd], 1), dtype=self.dtype)


def make_model(n_joints: int, config: NetworkConfig, reference: Any, lengthscales: tuple[float, ...],
               bound: TrackingErrorBound | None, L_ref: float, dtype: torch.dtype = torch.float64,
               lipschitz_mu: str = "empirical", noise_std: float = 0.05, **kw: Any) -> NetworkedLoGGP:
    """A :class:`NetworkedLoGGP` for ``x = [q, qd]`` planning along ``reference`` (sigma_f = 1);
    ``kw`` (e.g. ``links``, ``remote``) is passed on."""
    hyp = GPHyper(lengthscale=lengthscales, signal_std=1.0, noise_std=noise_std)
    return NetworkedLoGGP(hyp, n_joints, config, reference=StateReference(reference, dtype), bound=bound, L_ref=L_ref,
                          dtype=dtype, lipschitz_mu=lipschitz_mu, **kw)


@dataclass
class RunResult:
    """Time series (``t``, tracking error ``err`` = ||q - q_ref|| [rad], local memory ``mem``) and summary."""

    name: str
    t: np.ndarray
    err: np.ndarray
    mem: np.ndarray
    summary: dict[str, Any] = field(default_factory=dict)


class PlantEnv:
    """The plant as an env for :func:`rehyb_torch.control.run_episode` (gymnasium API, duck-typed).

    Observation ``[5 n + 1]``: ``[q, qd, q_ref, qd_ref, qdd_ref, t]`` (true state, reference at
    ``t = k dt``, ``dt`` the plant's timestep). Action: joint torques ``u [n]`` (``qfrc_applied``,
    no saturation). Reward: 0 (the experiment reports tracking errors). ``terminated`` when the
    state turns non-finite (``info["failure"]``), ``truncated`` after ``round(horizon / dt)`` steps.
    ``info`` of every step holds the finished transition: ``q_prev``, ``qd_prev`` (the state it
    started from), ``u`` (the torque applied) and ``qdd`` (the acceleration MuJoCo used in the step,
    ``qdd = f(x) + M^{-1} u``), plus ``time`` (of the new observation) and ``failure``.
    ``reset`` restores the plant's start state ``plant.q0, plant.qd0``.
    """

    def __init__(self, plant: MujocoPlant, reference: Any, horizon: float) -> None:
        if not (math.isfinite(horizon) and horizon > 0):
            raise ValueError(f"horizon must be a positive number of seconds, got {horizon}")
        self.plant, self.reference, self.horizon = plant, reference, float(horizon)
        self.unwrapped = self
        self.dt = plant.dt
        self.n_steps = round(horizon / plant.dt)
        self._k = 0

    def _obs(self, t: float) -> np.ndarray:
        q_ref, qd_ref, qdd_ref = self.reference(t)
        d = self.plant.data
        return np.concatenate([d.qpos, d.qvel, q_ref, qd_ref, qdd_ref, [t]])

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        p, z = self.plant, np.zeros(self.plant.n)
        p._mj.mj_resetData(p.model, p.data)
        p.data.qpos[:], p.data.qvel[:] = p.q0, p.qd0
        self._k = 0
        return self._obs(0.0), {"q_prev": p.q0.copy(), "qd_prev": p.qd0.copy(), "u": z, "qdd": z, "time": 0.0, "failure": False}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        u = np.asarray(action, dtype=np.float64)
        if u.shape != (self.plant.n,):
            raise ValueError(f"action must be joint torques of shape ({self.plant.n},), got {u.shape}")
        q, qd = self.plant.state()
        qdd = self.plant.step(u)
        self._k += 1
        t = self._k * self.dt
        failure = not bool(np.all(np.isfinite(self.plant.data.qpos)))
        info = {"q_prev": q, "qd_prev": qd, "u": u, "qdd": qdd, "time": t, "failure": failure}
        return self._obs(t), 0.0, failure, (not failure) and self._k >= self.n_steps, info


class FeedbackLinearisingPolicy:
    """Control law (19) with a networked LoG-GP (or none, ``mu = 0``) as a :class:`rehyb_torch.control.Policy`.

    ``act``: ``x = [q, qd] + N(0, state_noise^2)`` (Table I's sigma_x, from the policy's generator
    seeded by ``seed``), ``model.tick(t)``, ``mu(x)`` (eq. (13)), ``u = M(q) (qdd_ref - mu + nu)``
    with ``M(q)`` of ``dynamics`` at the true angle (Assumption 3). ``observe``: every ``every``
    steps ``(x, y = qdd - M^{-1} u + eps)``, ``eps ~ N(0, noise_y^2)`` (Assumption 2), from the
    transition's ``qdd`` and applied ``u`` with the ``x`` measured for that step (the measurement
    noise is the policy's, so it keeps its ``x``). ``check_agreement_every = k > 0``: local (13)
    against full-tree (8) prediction every ``k`` steps (``agree_num / agree_den``); ``pred_s``: wall
    time of each prediction [s].
    """

    def __init__(self, model: NetworkedLoGGP | None, dynamics: Any, n: int, k_c: float = 400.0, lam: float = 1.0,
                 every: int = 10, noise_y: float = 0.05, state_noise: float = 0.0, seed: int = 0,
                 check_agreement_every: int = 0) -> None:
        if not callable(getattr(dynamics, "inertia_np", None)) or getattr(dynamics, "dof", None) != n:
            raise ValueError(f"dynamics must provide inertia_np(q) for the plant's {n} dofs "
                             f"(rehyb_torch.dynamics.load_dynamics), got {type(dynamics).__name__}")
        if every < 1:
            raise ValueError(f"every must be >= 1 control steps, got {every}")
        self.model, self.dynamics, self.n, self.k_c, self.lam, self.every = model, dynamics, n, k_c, lam, every
        self.noise_y, self.state_noise, self.seed, self.check_agreement_every = noise_y, state_noise, seed, check_agreement_every
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Restart the measurement-noise generator (from the constructor's ``seed``) and the counters."""
        self.gen = torch.Generator().manual_seed(self.seed)
        self._k, self._x, self._M = 0, None, None  # step count; measured x and M(q) of the current step
        self.agree_num = self.agree_den = 0
        self.pred_s: list[float] = []

    def act(self, obs: np.ndarray, info: Any) -> np.ndarray:
        n, t = self.n, float(info["time"])
        q, qd, q_ref, qd_ref, qdd_ref = (obs[i * n:(i + 1) * n] for i in range(5))
        if self.state_noise > 0:
            nz = self.state_noise * torch.randn(2 * n, generator=self.gen, dtype=torch.float64).numpy()
            qm, qdm = q + nz[:n], qd + nz[n:]
        else:
            qm, qdm = q, qd
        x = torch.from_numpy(np.concatenate([qm, qdm]))
        M = self.dynamics.inertia_np(q)  # known input gain M(q) (Assumption 3), CRBA of the plant's MJCF
        model = self.model
        if model is not None:
            model.tick(t)
            t0 = time.perf_counter()
            mu_t, _ = model.predict(x)
            self.pred_s.append(time.perf_counter() - t0)
            mu = mu_t.numpy()
            if self.check_agreement_every and self._k % self.check_agreement_every == 0:
                full, _ = model.predict_full(x)
                self.agree_den += 1
                self.agree_num += int(torch.allclose(mu_t, full, rtol=0, atol=1e-10))
        else:
            mu = np.zeros(n)
        self._k += 1
        self._x, self._M = x, M
        return feedback_linearising_control(M, mu, qm, qdm, q_ref, qd_ref, qdd_ref, self.k_c, self.lam)

    def observe(self, tr: Any) -> None:
        if self.model is None or tr.terminated or tr.step % self.every != 0:
            return
        y = tr.qdd - np.linalg.solve(self._M, tr.action) + self.noise_y * torch.randn(
            self.n, generator=self.gen, dtype=torch.float64).numpy()
        self.model.observe(self._x, torch.from_numpy(y), tr.time)


def run_closed_loop(name: str, plant: MujocoPlant, reference: Any, model: NetworkedLoGGP | None, horizon: float,
                    k_c: float = 400.0, lam: float = 1.0, tau: float = 0.01, noise_y: float = 0.05,
                    state_noise: float = 0.0, seed: int = 0, record_every: int = 10,
                    check_invariants: bool = False, check_agreement_every: int = 0,
                    progress: Callable[[int], None] | None = None, dynamics: Any = None) -> RunResult:
    """Simulate ``horizon`` seconds at the plant's timestep (1 kHz) with control law (19): the
    :class:`FeedbackLinearisingPolicy` on the :class:`PlantEnv` through :func:`rehyb_torch.control.run_episode`.

    ``dynamics``: the controller's known model, anything with ``dof`` and ``inertia_np(q [n]) ->
    M [n, n]`` (default ``load_dynamics(plant.xml_path, "pinocchio")``, the plant's MJCF); ``M`` is
    evaluated at the plant's angle ``q`` (the input gain of Assumption 3 is known exactly; state
    noise enters the feedback law and the learner only).
    ``model=None`` is the no-learning baseline (mu = 0). Every ``record_every`` steps the time, the
    tracking error ``||q - q_ref||`` before the step and the local memory after it are recorded.
    ``check_invariants`` verifies at every step that the local memory is within M_bar and that every
    accepted sample id is in exactly one place (raises AssertionError otherwise; the id check runs
    after every step in which data moved, which is equivalent since nothing moves otherwise);
    ``check_agreement_every = k > 0`` compares the local prediction (13) with the full-tree
    prediction (8) numerically every ``k`` steps. Raises ``FloatingPointError`` if the simulation diverges.
    """
    from rehyb_torch.control.loop import run_episode

    if dynamics is None:
        from rehyb_torch.dynamics import load_dynamics

        dynamics = load_dynamics(plant.xml_path, backend="pinocchio")
    n = plant.n
    policy = FeedbackLinearisingPolicy(model, dynamics, n, k_c=k_c, lam=lam, every=max(1, round(tau / plant.dt)),
                                       noise_y=noise_y, state_noise=state_noise, seed=seed,
                                       check_agreement_every=check_agreement_every)
    ts: list[float] = []
    errs: list[float] = []
    mems: list[int] = []
    max_mem, last_events = 0, -1

    def record(tr: Any) -> None:
        nonlocal max_mem, last_events
        used = model.local.used if model is not None else 0
        if model is not None:
            max_mem = max(max_mem, used)
            if check_invariants:
                assert used <= model.cfg.m_bar, f"memory {used} > M_bar at t={tr.time}"
            if check_invariants and model.events != last_events:  # data only moves at events
                last_events = model.events
                loc = model.sample_locations()
                allids = loc["local"] + loc["remote"] + loc["transit"]
                assert len(allids) == model.n_samples and len(set(allids)) == model.n_samples, "lost or duplicated sample"
        if tr.step % record_every == 0:
            ts.append(tr.time)
            errs.append(float(np.linalg.norm(tr.obs[:n] - tr.obs[2 * n:3 * n])))
            mems.append(used)
        if progress is not None:
            progress(1)

    res = run_episode(PlantEnv(plant, reference, horizon), policy, seed=seed, callback=record)
    if res.terminated:
        raise FloatingPointError(f"{name}: simulation diverged at t={(res.length - 1) * plant.dt:.3f} s")
    summary: dict[str, Any] = {"name": name, "horizon_s": horizon}
    e = np.asarray(errs)
    tt = np.asarray(ts)
    last = tt >= max(0.0, horizon - 6.0)
    summary["err_last_period_mean"] = float(e[last].mean())
    summary["err_mean"] = float(e.mean())
    if model is not None:
        pred_s = policy.pred_s
        summary.update(
            T_s=model.stop_time,
            stop_reason=model.stop_reason,
            n_samples=model.n_samples,
            lost_samples=model.audit()["lost_samples"],
            duplicated_samples=model.audit()["duplicated_samples"],
            counters=dict(model.counters),
            max_local_samples=int(max([max_mem, *mems])),
            m_bar=model.cfg.m_bar,
            interval_s=model.interval,
            q=model.q,
            theorem2_threshold=model.threshold,
            uploaded_samples=model.stats.uploaded_samples,
            downloaded_samples=model.stats.downloaded_samples,
            update_ms_mean=model.update_ms_mean(),
            predict_ms_mean=1e3 * float(np.mean(pred_s)) if pred_s else float("nan"),
            agree_fraction=1.0 - model.stats.misses / max(1, model.stats.predictions),
            agree_numeric=(policy.agree_num / policy.agree_den) if policy.agree_den else None,
            late_downloads=model.stats.late_downloads,
            download_shortfall=model.stats.download_shortfall,
            n_leaves=len(model.tree.leaf_ids()),
        )
    return RunResult(name, tt, e, np.asarray(mems), summary)


@dataclass
class ExperimentSetup:
    """Everything shared by the settings of one experiment (exo plant, reference, constants)."""

    xml_path: str
    reference: Any
    n_joints: int
    lengthscales: tuple[float, ...]
    L_f: float
    L_ref: float
    k_c: float = 400.0
    lam: float = 1.0


def exo_setup(xml_path: str, reference: Any, ls_angle: float = 1.0, ls_velocity: float = 3.0,
              lf_points: int = 40, seed: int = 0) -> ExperimentSetup:
    """The 4-DoF human-exoskeleton arm and hand-ellipse reference of the ``rehyb/ExoArm4-v0`` env.

    ``xml_path`` is the exoskeleton MJCF (``rehyb_envs.base.ASSETS/exo_arm.xml``) and ``reference``
    a callable ``t -> (q_ref, qd_ref, qdd_ref)`` covering the horizon (e.g.
    ``rehyb_envs.exo_arm.ellipse_reference(period=6.0, repetitions=...)``); both are passed in so
    that ``rehyb_torch`` never imports the gymnasium side. Length scales 1 (angles) / 3
    (velocities), paper 3 Sec. V; L_f estimated by finite differences near the reference
    (:func:`estimate_lipschitz_f`); L_xref on a grid.
    """
    q0, qd0, _ = reference(0.0)
    plant = MujocoPlant(xml_path, q0, qd0)
    L_f = estimate_lipschitz_f(plant, reference, 2.0, 8.0, n_points=lf_points, seed=seed)
    L_ref = reference_lipschitz(reference, 0.0, 8.0)
    n = plant.n
    return ExperimentSetup(xml_path, reference, n, (ls_angle,) * n + (ls_velocity,) * n, L_f, L_ref)


def run_setting(setup: ExperimentSetup, name: str, horizon: float, m_bar: float = 4000, n_s: int = 1000,
                n_bar: int = 100, lipschitz_mu: str = "empirical", seed: int = 0, interval_mode: str = "periodic",
                progress: Callable[[int], None] | None = None, model_kw: dict[str, Any] | None = None,
                **run_kw: Any) -> tuple[RunResult, NetworkedLoGGP | None]:
    """One row of the experiment: a Table I setting, ``"unconstrained"`` (M_bar = inf) or ``"no_learning"``.

    ``model_kw`` goes to :func:`make_model` (e.g. ``links``/``remote`` of the ZeroMQ service)."""
    q0, qd0, _ = setup.reference(0.0)
    plant = MujocoPlant(setup.xml_path, q0, qd0)
    state_noise = 0.0
    model = None
    if name != "no_learning":
        if name == "unconstrained":
            cfg = NetworkConfig(m_bar=math.inf, n_bar=n_bar, n_s=n_s, seed=seed)
        elif name in TABLE_I:
            s = TABLE_I[name]
            state_noise = s["state_noise"]
            cfg = NetworkConfig(m_bar=m_bar, bandwidth=s["bandwidth"], delay=s["delay"], n_bar=n_bar, n_s=n_s, seed=seed,
                                interval_mode=interval_mode)
        else:
            raise ValueError(f"name must be one of {sorted(TABLE_I)} + ['unconstrained', 'no_learning'], got {name!r}")
        bound = TrackingErrorBound.for_joints(setup.n_joints, setup.k_c, setup.lam, L_f=setup.L_f)
        model = make_model(setup.n_joints, cfg, setup.reference, setup.lengthscales, bound, setup.L_ref,
                           lipschitz_mu=lipschitz_mu, **(model_kw or {}))
    run_kw.setdefault("check_agreement_every", 50)
    res = run_closed_loop(name, plant, setup.reference, model, horizon, k_c=setup.k_c, lam=setup.lam,
                          state_noise=state_noise, seed=seed, progress=progress, **run_kw)
    if model is not None:
        res.summary["theorem3"] = model.stats.theorem3
        res.summary["intervals"] = model.stats.intervals
    res.summary["T_s_paper"] = PAPER_T_S.get(name)
    return res, model


@dataclass
class SettingTask:
    """One row of the experiment as a picklable task (for ``rehyb_torch.sweep.run_tasks``).

    Carries its own ``seed`` (network placement, measurement and state noise of that setting
    only), so a setting gives the same result whether it runs alone, after others or in another
    process. The fields are the arguments of :func:`run_setting`.
    """

    setup: ExperimentSetup
    name: str
    horizon: float
    m_bar: float = 4000
    n_s: int = 1000
    n_bar: int = 100
    lipschitz_mu: str = "empirical"
    seed: int = 0
    interval_mode: str = "periodic"
    threads: int = 1


def run_setting_task(task: SettingTask, progress: Callable[[int], None] | None = None) -> RunResult:
    """:func:`run_setting` for ``task`` under ``experiment_threads(task.threads)`` (the loop's own
    code on one thread, the library's hot paths on up to ``task.threads``);
    returns the :class:`RunResult` (time series ``[T]`` and summary, ``summary["wall_s"]`` added),
    without the model."""
    if task.threads < 1:
        raise ValueError(f"task.threads must be >= 1, got {task.threads!r}")
    experiment_threads(task.threads)
    t0 = time.perf_counter()
    res, _ = run_setting(task.setup, task.name, task.horizon, m_bar=task.m_bar, n_s=task.n_s, n_bar=task.n_bar,
                         lipschitz_mu=task.lipschitz_mu, seed=task.seed, interval_mode=task.interval_mode,
                         progress=progress)
    res.summary["wall_s"] = time.perf_counter() - t0
    return res
