"""The one versioned table of CARLA Leaderboard 1.0 criteria: infraction kinds, penalties, thresholds.

Every number the scoring monitors use lives in :class:`Criteria`; ``criteria_table_dict()`` is written into
every result file, so a score can always be traced back to the exact rules that produced it. Values copied
from LB 1.0 (scenario_runner ``atomic_criteria.py`` and leaderboard ``statistics_manager.py``, see protocol.md
§1) are marked "LB"; values rescaled for this world's small towns say why.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, fields, replace
from typing import Any

from dtcp_bench.errors import UnknownNameError

CRITERIA_VERSION = "dtcp-lb1-v1"
LB1_CRITERIA_VERSION = "carla-lb1-v1"


class InfractionKind(str, enum.Enum):
    """The leaderboard's result keys, in the order of its ``infractions`` dict and its ``labels`` list."""

    COLLISION_PEDESTRIAN = "collisions_pedestrian"
    COLLISION_VEHICLE = "collisions_vehicle"
    COLLISION_LAYOUT = "collisions_layout"
    RED_LIGHT = "red_light"
    STOP_SIGN = "stop_infraction"
    OUTSIDE_ROUTE_LANES = "outside_route_lanes"
    ROUTE_DEVIATION = "route_dev"
    ROUTE_TIMEOUT = "route_timeout"
    VEHICLE_BLOCKED = "vehicle_blocked"

    @property
    def ends_route(self) -> bool:
        """Route deviation, timeout and blocked carry no penalty factor: they end the route and freeze RC."""
        return self in _TERMINAL_KINDS

    @property
    def label(self) -> str:
        """The leaderboard's human-readable label (``labels`` in the results JSON)."""
        return INFRACTION_LABELS[self]


_TERMINAL_KINDS = frozenset(
    {InfractionKind.ROUTE_DEVIATION, InfractionKind.ROUTE_TIMEOUT, InfractionKind.VEHICLE_BLOCKED}
)

INFRACTION_KEYS: tuple[str, ...] = tuple(kind.value for kind in InfractionKind)

INFRACTION_LABELS: dict[InfractionKind, str] = {
    InfractionKind.COLLISION_PEDESTRIAN: "Collisions with pedestrians",
    InfractionKind.COLLISION_VEHICLE: "Collisions with vehicles",
    InfractionKind.COLLISION_LAYOUT: "Collisions with layout",
    InfractionKind.RED_LIGHT: "Red lights infractions",
    InfractionKind.STOP_SIGN: "Stop sign infractions",
    InfractionKind.OUTSIDE_ROUTE_LANES: "Off-road infractions",
    InfractionKind.ROUTE_DEVIATION: "Route deviations",
    InfractionKind.ROUTE_TIMEOUT: "Route timeouts",
    InfractionKind.VEHICLE_BLOCKED: "Agent blocked",
}

# The leaderboard's 12 global labels: three scores, then the nine infraction keys in order.
SCORE_LABELS: tuple[str, ...] = ("Avg. driving score", "Avg. route completion", "Avg. infraction penalty")
GLOBAL_LABELS: tuple[str, ...] = SCORE_LABELS + tuple(INFRACTION_LABELS[k] for k in InfractionKind)


def _value(default: float | int, unit: str, why: str) -> Any:
    """A table entry: its default, unit and provenance travel into ``criteria_table_dict()``."""
    return field(default=default, metadata={"unit": unit, "why": why})


@dataclass(frozen=True)
class Criteria:
    """All penalties and thresholds of the LB 1.0 criteria, rescaled for this world where LB's do not fit.

    Change a value with ``dataclasses.replace`` and a new ``version``; never edit it in place.
    """

    version: str = CRITERIA_VERSION

    # --- how often the criteria look at the world ---------------------------------------------------------
    tick_frequency: float = _value(
        10.0,
        "Hz",
        "LB ticks CARLA and every criterion at 20 Hz (leaderboard_evaluator frame_rate). This world and its "
        "agents run at 10 Hz, so the monitors look once per policy step; at 20 Hz the evaluator steps the "
        "world at 20 Hz and asks the agent every second tick, repeating its action in between, as TCP's "
        "10 Hz Roach agent runs inside LB.",
    )

    # --- penalty factors, one multiplication per recorded event (LB statistics_manager) ---------------------
    penalty_collision_pedestrian: float = _value(0.50, "factor", "LB PENALTY_COLLISION_PEDESTRIAN")
    penalty_collision_vehicle: float = _value(0.60, "factor", "LB PENALTY_COLLISION_VEHICLE (incl. cyclists)")
    penalty_collision_layout: float = _value(0.65, "factor", "LB PENALTY_COLLISION_STATIC")
    penalty_red_light: float = _value(0.70, "factor", "LB PENALTY_TRAFFIC_LIGHT")
    penalty_stop_sign: float = _value(0.80, "factor", "LB PENALTY_STOP")
    # outside_route_lanes: factor (1 - off_pct / 100), one event per route; terminal kinds: no factor.

    # --- dense route and route completion (LB RouteCompletionTest, route_manipulation) ----------------------
    dense_hop: float = _value(1.0, "m", "LB interpolate_trajectory hop_resolution")
    completion_window: int = _value(2, "waypoints", "LB RouteCompletionTest.WINDOWS_SIZE")
    completion_min_pct: float = _value(99.0, "%", "LB: completed only when RC > 99 %")
    goal_distance: float = _value(
        10.0, "m", "LB RouteCompletionTest.DISTANCE_THRESHOLD (ego < this from goal)"
    )

    # --- collisions (LB CollisionTest de-duplication) -------------------------------------------------------
    collision_id_memory: float = _value(5.0, "s", "LB MAX_ID_TIME: same actor ignored for this long")
    collision_min_area: float = _value(
        3.0, "m", "LB MIN_AREA_OF_COLLISION: ignored this close to a counted one"
    )
    collision_max_area: float = _value(5.0, "m", "LB MAX_AREA_OF_COLLISION: area forgotten beyond this")

    # --- route deviation (LB InRouteTest) -------------------------------------------------------------------
    deviation_window: int = _value(5, "waypoints", "LB InRouteTest.WINDOWS_SIZE")
    deviation_hard: float = _value(
        8.0,
        "m",
        "LB uses 30 m (offroad_max). Rescaled: towns here are 150 m blocks of 3.5 m lanes; 8 m from the "
        "route lane centre is beyond the far kerb and sidewalk of a one-lane-each-way street "
        "(1.75 + 3.5 + 2.5 m), so the ego has left the street or taken a wrong arm; 30 m would let it "
        "drive a fifth of a block away first.",
    )
    deviation_soft: float = _value(
        4.0,
        "m",
        "LB uses offroad_max / 2 = 15 m; kept at half the hard distance. 4 m is just past the centre of the "
        "adjacent lane (3.5 m), so driving a whole lane over still counts as on the route.",
    )
    deviation_max_route_pct: float = _value(
        30.0, "%", "LB MAX_ROUTE_PERCENTAGE advanced while beyond the soft distance"
    )

    # --- agent blocked (LB ActorSpeedAboveThresholdTest) ----------------------------------------------------
    blocked_speed: float = _value(0.1, "m/s", "LB speed threshold")
    blocked_time: float = _value(
        60.0,
        "s",
        "LB uses 180 s. Routes here are a few 150 m blocks driven at up to 11 m/s; the longest legitimate "
        "wait is a red phase (default signal: green 12 + yellow 3 + all-red 1.5 s per phase, so under 20 s) "
        "plus a queue, so 60 s is three red waits and still ends a stuck episode long before its timeout.",
    )

    # --- route timeout (LB route_scenario: int(0.8 s/m x dense length + 5 s)) -------------------------------
    timeout_per_metre: float = _value(0.8, "s/m", "LB SECONDS_GIVEN_PER_METERS")
    timeout_offset: float = _value(5.0, "s", "LB constant added to the timeout")

    # --- red light (LB RunningRedLightTest) -----------------------------------------------------------------
    red_light_tail_near: float = _value(
        0.8, "x half-length", "LB tail segment starts 0.8 x extent behind centre"
    )
    red_light_tail_far: float = _value(1.0, "m", "LB tail segment ends 1 m behind the rear bumper")

    # --- stop sign (LB RunningStopTest) ---------------------------------------------------------------------
    stop_speed: float = _value(0.1, "m/s", "LB SPEED_THRESHOLD: below this counts as a full stop")
    stop_proximity: float = _value(
        20.0,
        "m",
        "LB affects the ego when it or its next 20 lane waypoints (1 m apart) touch the stop's trigger box, "
        "i.e. about 20 m upstream of the line; kept.",
    )

    # --- outside route lanes (LB OutsideRouteLanesTest) -----------------------------------------------------
    offroad_allowed_out: float = _value(1.3, "m", "LB ALLOWED_OUT_DISTANCE beyond lane_width / 2")

    @property
    def penalties(self) -> dict[InfractionKind, float]:
        """Penalty factor per infraction kind that has one (terminal kinds and off-road are not listed)."""
        return {
            InfractionKind.COLLISION_PEDESTRIAN: self.penalty_collision_pedestrian,
            InfractionKind.COLLISION_VEHICLE: self.penalty_collision_vehicle,
            InfractionKind.COLLISION_LAYOUT: self.penalty_collision_layout,
            InfractionKind.RED_LIGHT: self.penalty_red_light,
            InfractionKind.STOP_SIGN: self.penalty_stop_sign,
        }

    def route_timeout(self, dense_length: float) -> int:
        """Game-time budget of a route [s]: ``int(0.8 s/m x dense length + 5 s)``, truncated as LB 1.0."""
        return int(self.timeout_per_metre * dense_length + self.timeout_offset)

    def offroad_distance(self, lane_width: float) -> float:
        """Distance from the nearest driving-lane centre beyond which the ego is outside driving lanes [m]."""
        return lane_width / 2.0 + self.offroad_allowed_out


DEFAULT_CRITERIA = Criteria()

# LB 1.0's own values wherever this world's defaults rescale them (protocol.md §1.1, §1.6); everything else
# is LB's already. For measuring how much the rescaling moves a score (`evaluate --criteria lb1`).
LB1_CRITERIA = replace(
    DEFAULT_CRITERIA,
    version=LB1_CRITERIA_VERSION,
    tick_frequency=20.0,  # LB frame_rate
    deviation_hard=30.0,  # LB offroad_max
    deviation_soft=15.0,  # LB offroad_max / 2
    blocked_time=180.0,  # LB ActorSpeedAboveThresholdTest below_threshold_max_time
)

CRITERIA_PRESETS: dict[str, Criteria] = {"dtcp": DEFAULT_CRITERIA, "lb1": LB1_CRITERIA}
CRITERIA_PRESET_DOCS: dict[str, str] = {
    "dtcp": "this world's table: route deviation 8/4 m, blocked 60 s, criteria at 10 Hz (the default)",
    "lb1": "LB 1.0's own values: route deviation 30/15 m, blocked 180 s, criteria at 20 Hz",
}


def get_criteria(name: str) -> Criteria:
    """A criteria table by preset name (:data:`CRITERIA_PRESETS`)."""
    if name not in CRITERIA_PRESETS:
        raise UnknownNameError("criteria preset", name, CRITERIA_PRESETS, where="--criteria")
    return CRITERIA_PRESETS[name]


def criteria_table_dict(criteria: Criteria = DEFAULT_CRITERIA) -> dict[str, Any]:
    """The table as JSON-ready data: version, penalties by result key, thresholds with units and reasons."""
    thresholds: dict[str, dict[str, Any]] = {}
    for f in fields(criteria):
        if f.name == "version" or f.name.startswith("penalty_"):
            continue
        thresholds[f.name] = {"value": getattr(criteria, f.name), **f.metadata}
    return {
        "version": criteria.version,
        "penalties": {kind.value: factor for kind, factor in criteria.penalties.items()},
        "outside_route_lanes": "factor (1 - off_pct / 100), one event per route",
        "ends_route": [kind.value for kind in InfractionKind if kind.ends_route],
        "thresholds": thresholds,
    }
