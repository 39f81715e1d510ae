"""Evaluation: agents loaded by entry point, run over a route suite x seeds, scored as CARLA Leaderboard 1.0.

Never imports ``models``, ``train`` or ``experts``: an agent comes in only through its spec's entry point.
Agent specs, the scorer and the drive loop live in :mod:`dtcp_bench.rollout` (re-exported here).
"""

from __future__ import annotations

from dtcp_bench.evaluate.results import (
    EPISODE_SEED_RULE,
    episode_seed,
    read_records,
    strip_nondeterministic,
)
from dtcp_bench.evaluate.runner import EvaluationError, evaluate
from dtcp_bench.rollout import AgentSpec, RouteScorer, check_action, load_agent, load_agent_spec, parse_seeds
from dtcp_bench.rollout.agent_spec import spec_hash

__all__ = [
    "EPISODE_SEED_RULE",
    "AgentSpec",
    "EvaluationError",
    "RouteScorer",
    "check_action",
    "episode_seed",
    "evaluate",
    "load_agent",
    "load_agent_spec",
    "parse_seeds",
    "read_records",
    "spec_hash",
    "strip_nondeterministic",
]
