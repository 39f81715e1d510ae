"""Leaderboard-faithful scoring: the criteria table, per-tick infraction monitors, route and global scores.

Pure Python + numpy: imports neither torch, gymnasium nor highway-env, so results files can be re-scored
anywhere.
"""

from __future__ import annotations

from dtcp_bench.scoring.criteria import (
    CRITERIA_PRESETS,
    CRITERIA_VERSION,
    DEFAULT_CRITERIA,
    GLOBAL_LABELS,
    INFRACTION_KEYS,
    INFRACTION_LABELS,
    LB1_CRITERIA,
    Criteria,
    InfractionKind,
    criteria_table_dict,
    get_criteria,
)
from dtcp_bench.scoring.monitors import (
    BlockedMonitor,
    CollisionMonitor,
    Infraction,
    LightLine,
    OffRoadMonitor,
    RedLightMonitor,
    RouteDeviationMonitor,
    StopLine,
    StopSignMonitor,
    TimeoutMonitor,
    segments_intersect,
)
from dtcp_bench.scoring.route import DenseRoute, RouteCompletion, densify, keypoint_length
from dtcp_bench.scoring.scores import (
    PER_KM_SOURCES,
    PER_KM_VARIANTS,
    GlobalScore,
    RouteScore,
    aggregate,
    driving_score,
    infraction_penalty,
    infractions_per_km,
    route_status,
    score_route,
)

__all__ = [
    "CRITERIA_PRESETS",
    "CRITERIA_VERSION",
    "DEFAULT_CRITERIA",
    "GLOBAL_LABELS",
    "INFRACTION_KEYS",
    "INFRACTION_LABELS",
    "LB1_CRITERIA",
    "PER_KM_SOURCES",
    "PER_KM_VARIANTS",
    "BlockedMonitor",
    "CollisionMonitor",
    "Criteria",
    "DenseRoute",
    "GlobalScore",
    "Infraction",
    "InfractionKind",
    "LightLine",
    "OffRoadMonitor",
    "RedLightMonitor",
    "RouteCompletion",
    "RouteDeviationMonitor",
    "RouteScore",
    "StopLine",
    "StopSignMonitor",
    "TimeoutMonitor",
    "aggregate",
    "criteria_table_dict",
    "densify",
    "driving_score",
    "get_criteria",
    "infraction_penalty",
    "infractions_per_km",
    "keypoint_length",
    "route_status",
    "score_route",
    "segments_intersect",
]
