"""The Roach-style RL expert (protocol.md §3): BEV + measurements, Beta policy, PPO, qualification.

Light to import: torch and stable-baselines3 load only with the submodules that need them
(``distributions``, ``models``, ``train``, ``agent``); ``control`` and ``env_wrapper`` need neither.
"""

from __future__ import annotations

from dtcp_bench.experts.roach.control import (
    MEASUREMENT_NAMES,
    acc_steer_to_control,
    control_to_acc_steer,
    measurements,
)

__all__ = ["MEASUREMENT_NAMES", "acc_steer_to_control", "control_to_acc_steer", "measurements"]
