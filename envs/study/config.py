"""Configuration of the simulated user study (no heavy imports: the command line reads its defaults)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["StudyConfig"]


@dataclass
class StudyConfig:
    """Knobs of the study; defaults are the small default (minutes on 2 cores)."""

    n_participants: int = 9
    repetitions: int = 1
    train_runs: int = 1
    test_runs: int = 2
    seed: int = 0
    control_rate: float = 200.0
    controllers: tuple[str, ...] = ("low_gain", "high_gain", "gp", "gp_fixed", "tuned_pd", "ppo", "sac")
    ppo_timesteps: int = 20_000
    sac_timesteps: int = 3_000
    lap_time: float = 10.0
    rl_train_participants: int = 16
    rl_episode_repetitions: int = 1
    rl_residual_scale: float = 20.0
    tune_kp_grid: tuple[float, ...] = (1.0, 5.0, 20.0, 35.0, 60.0, 100.0, 200.0, 350.0, 600.0)
    tune_force_weight: float = 1.0
    tune_tolerance: float = 0.05
    gp_n_bar: int = 50
    gp_length_q: float = 0.3
    gp_length_qd: float = 0.3
    gp_length_qdd: float = 2.0
    gp_length_t: float = 1.0
    gp_signal_std: float = 10.0
    gp_noise_std: float = 0.1
    gp_noise_min: float = 0.02
    gp_hyper_range: tuple[float, float] = (1.0 / 30.0, 30.0)
    gp_hyper_prior_std: float | None = 0.3
    gp_aggregation: str = "gpoe"
    gp_overlap_ratio: float = 0.3
    gp_max_active_leaves: int = 6
    gp_rprop_init_step: float = 0.005
    gp_rprop_max_step: float = 0.05
    gp_accel_feature: str = "reference"
    gp_persist: bool = False
    include_surrogate: bool = True
    workers: int = 2
    ray_address: str | None = None
    full: bool = False
    load_policies: str | None = None
    trace_participant: int = 0
    development_seed: int = 100
    adapt: bool = True
    adapt_kind: str = "fatigue_step"
    adapt_magnitude: float = 0.4
    adapt_repetitions: int = 2
    adapt_change_lap: int = 1
    adapt_controllers: tuple[str, ...] = ("gp", "gp_fixed", "low_gain")

    @staticmethod
    def full_scale(**kw: Any) -> StudyConfig:
        """Paper-scale study: five laps per run, 1 training + 4 test runs, RL budgets of ``benchmarks/rl.py``
        (PPO 100k, SAC 12k steps per baseline: residual PPO completes every held-out run there)."""
        base = dict(repetitions=5, test_runs=4, ppo_timesteps=100_000, sac_timesteps=12_000, rl_episode_repetitions=1,
                    rl_train_participants=32, full=True, adapt_repetitions=5, adapt_change_lap=2)
        base.update(kw)
        return StudyConfig(**base)
