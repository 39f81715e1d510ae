"""Rollouts: one episode, one way. The route scorer, the privileged-observation wrapper, the single drive
loop, agent specs and the worker pools that evaluation, collection, interpretation, GIFs and expert
qualification all use. Sits above ``world``/``sensors``/``scoring`` and below every stage."""

from __future__ import annotations

from dtcp_bench.rollout.agent_spec import AgentSpec, instantiate, load_agent, load_agent_spec, spec_hash
from dtcp_bench.rollout.drive import Drive, DriveResult, check_action, drive
from dtcp_bench.rollout.env import ENV_ID, PrivilegedObservation, for_agent, make_env
from dtcp_bench.rollout.scorer import RouteScorer
from dtcp_bench.rollout.seeds import parse_seeds

__all__ = [
    "ENV_ID",
    "AgentSpec",
    "Drive",
    "DriveResult",
    "PrivilegedObservation",
    "RouteScorer",
    "check_action",
    "drive",
    "for_agent",
    "instantiate",
    "load_agent",
    "load_agent_spec",
    "make_env",
    "parse_seeds",
    "spec_hash",
]
