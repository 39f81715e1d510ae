"""Evaluation: agents loaded by entry point, run over a route suite x seeds, scored as CARLA Leaderboard 1.0.

Never imports ``models``, ``train`` or ``experts``: an agent comes in only through its spec's entry point.
"""

from __future__ import annotations

from dtcp_bench.evaluate.agent_spec import AgentSpec, load_agent, load_agent_spec, spec_hash
from dtcp_bench.evaluate.results import (
    EPISODE_SEED_RULE,
    episode_seed,
    read_records,
    strip_nondeterministic,
)
from dtcp_bench.evaluate.runner import EvaluationError, check_action, evaluate, parse_seeds
from dtcp_bench.evaluate.scorer import RouteScorer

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
