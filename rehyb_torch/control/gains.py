"""PD gain presets of paper 1 Table I (diagonal gains ``K_p = k_p I``, ``K_d = k_d I``).

Units on the manipulandum: ``k_p`` [N/m], ``k_d`` [N s/m].
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PDGains", "GAINS_TABLE_I"]


@dataclass(frozen=True)
class PDGains:
    """Scalar PD gains ``k_p, k_d >= 0`` of paper 1 eq. (15)."""

    kp: float
    kd: float

    def __post_init__(self) -> None:
        if not (self.kp >= 0 and self.kd >= 0):
            raise ValueError(f"kp and kd must be >= 0, got kp={self.kp}, kd={self.kd}")


GAINS_TABLE_I: dict[str, PDGains] = {"low": PDGains(1.0, 0.1), "high": PDGains(600.0, 60.0), "gp": PDGains(1.0, 0.1),
                                     "tuned": PDGains(35.0, 3.5)}
"""Paper 1 Table I: low gain, high gain, GP (used with the learned feedforward) and tuned gains."""
