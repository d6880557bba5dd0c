"""Where each paper's method lives: one table, printed by ``python -m rehyb_torch``.

Each :class:`Source` names a document of the ReHyb project (titles and equation numbering:
``docs/references.md``) and the modules, experiment script, documentation page and benchmarks that
implement and measure its method. :data:`SHARED` lists the pieces every paper stands on. Paths
of scripts and pages are relative to the repository (they are not installed with the package).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PAPERS", "SHARED", "Source", "format_table"]


@dataclass(frozen=True)
class Source:
    """One document (or shared piece) and where its method lives."""

    key: str
    """Short name used in the code and docs ("paper 1", ...)."""
    title: str
    method: str
    modules: tuple[str, ...]
    train: tuple[str, ...]
    docs: tuple[str, ...]
    benchmarks: tuple[str, ...]


PAPERS: tuple[Source, ...] = (
    Source("paper 1", "Personalized Rehabilitation Robotics based on Online Learning Control",
           "LoG-GP (eqs. (1)-(13)), CTC + PD with learned feedforward (eqs. (14)-(15), Table I), "
           "simulated user study (Sec. V) against fixed gains and RL",
           ("rehyb_torch.loggp", "rehyb_torch.control", "rehyb_envs.manipulandum", "rehyb_envs.patients",
            "rehyb_envs.study", "rehyb_envs.rl"),
           ("train/study.py",), ("docs/study.md", "docs/loggp.md", "docs/rl.md"),
           ("benchmarks/study.py", "benchmarks/loggp.py", "benchmarks/rl.py")),
    Source("paper 2", "Learning Stable Nonparametric Dynamical Systems with Gaussian Process Regression",
           "GP-SSM with a nonparametric control Lyapunov function, WSAQF and SOS baselines, LASA Table I",
           ("rehyb_torch.stable",), ("train/lasa.py",), ("docs/stable.md",), ("benchmarks/lasa.py",)),
    Source("paper 3", "Networked Online Learning for Control of Safety-Critical Resource-Constrained Systems "
           "based on Gaussian Processes",
           "local/remote LoG-GP under memory, bandwidth and delay limits (Algorithms 1-3, Theorems 1-3), "
           "uniform error bound (eqs. (9)-(12))",
           ("rehyb_torch.networked", "rehyb_torch.gp.bounds", "rehyb_envs.exo_arm"),
           ("train/networked.py",), ("docs/networked.md",), ("benchmarks/networked.py",)),
    Source("paper 4", "Physically Consistent Learning of Conservative Lagrangian Systems with Gaussian Processes",
           "Lagrangian GP (energy kernels, eqs. (13)-(43)), Theorem 1 positive-definiteness certificate",
           ("rehyb_torch.lagrangian", "rehyb_envs.two_link_arm"), ("train/lgp.py",), ("docs/lagrangian.md",),
           ("benchmarks/lgp.py",)),
    Source("deliverable", "ReHyb deliverable D5.4, Data-driven system identification method",
           "FES stimulation map (calibration + online LoG-GP), FES controller, therapy session",
           ("rehyb_torch.fes", "rehyb_envs.fes_elbow", "rehyb_envs.fes_muscle"), ("train/fes.py",),
           ("docs/fes.md",), ("benchmarks/fes.py",)),
)
"""The documents of ``docs/references.md`` and where their methods live."""

SHARED: tuple[Source, ...] = (
    Source("exact GP", "Exact GP regression with uniform error bounds",
           "SE-ARD kernel, exact GP, marginal likelihood, L-BFGS/Adam/RPROP, conditioning checks",
           ("rehyb_torch.gp",), (), ("docs/gp.md",), ("benchmarks/exact_gp.py", "benchmarks/threads.py")),
    Source("dynamics", "Control-rate rigid-body dynamics",
           "Pinocchio/MuJoCo fast path, batched differentiable RNEA/CRBA", ("rehyb_torch.dynamics",), (),
           ("docs/dynamics.md",), ("benchmarks/dynamics.py",)),
    Source("environments", "Gymnasium environments and participants",
           "MuJoCo envs, simulated participants, references, wrappers",
           ("rehyb_envs", "rehyb_envs.base", "rehyb_envs.references", "rehyb_envs.wrappers"), (),
           ("docs/envs.md",), ("benchmarks/envs.py",)),
    Source("sweeps", "Experiment sweeps", "tasks in local processes or on Ray", ("rehyb_torch.sweep",), (),
           ("docs/study.md",), ("benchmarks/sweep.py",)),
    Source("threads", "Thread pools under contention",
           "one place that sets and scopes torch / OpenMP / OpenBLAS threads for every hot path",
           ("rehyb_torch.threads",), (), ("docs/threads.md",), ("benchmarks/threads.py",)),
    Source("faults", "Faults, outliers and broken checkpoints",
           "transport faults, bad clocks, outliers, atomic splits, validated all-or-nothing loads",
           ("rehyb_torch.gp._state", "rehyb_torch.networked"), (), ("docs/faults.md",), ("benchmarks/faults.py",)),
)
"""Pieces every paper's method stands on."""


def format_table(sources: tuple[Source, ...] = PAPERS + SHARED) -> str:
    """The table as plain text, one block per source."""
    lines = []
    for s in sources:
        lines += [f"{s.key}: {s.title}", f"  method      {s.method}", f"  modules     {', '.join(s.modules)}"]
        for label, items in (("train", s.train), ("docs", s.docs), ("benchmarks", s.benchmarks)):
            if items:
                lines.append(f"  {label:<11} {', '.join(items)}")
        lines.append("")
    return "\n".join(lines)
