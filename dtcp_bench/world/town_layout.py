"""The town's layout conventions: axis directions, the nodes at junction arms, turn kinds and the sizes of
junction boxes and roundabout arcs, shared by the checks, the builder and the built town.

Coordinates follow highway-env: x to the east, y *down* the screen ("south"), headings ``atan2(dy, dx)``.
A vehicle's right-hand side is its heading rotated by +90°, which is also highway-env's positive lateral
offset.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from dtcp_bench.types import JunctionKind, RoadOption
from dtcp_bench.world.town_schema import JunctionSpec, TownSpec

# Geometry constants shared by the builder, the renderer and the scoring monitors.
CROSSWALK_WIDTH = 3.0  # [m] band across the road just outside the junction box
STOP_LINE_GAP = 0.5  # [m] between the crosswalk and the stop line
CURB_MARGIN = 3.5  # [m] junction half-size beyond the widest arm's carriageway
MIN_ROAD_LENGTH = 20.0  # [m] of free road between two junction boxes
ROUNDABOUT_ENTRY_RADIUS = 9.0  # [m] of the tangent entry/exit arcs

Direction = Literal["E", "S", "W", "N"]
DIRECTIONS: dict[str, np.ndarray] = {
    "E": np.array([1.0, 0.0]),
    "S": np.array([0.0, 1.0]),
    "W": np.array([-1.0, 0.0]),
    "N": np.array([0.0, -1.0]),
}
ARM_PHASE = {"E": 0.0, "S": math.pi / 2, "W": math.pi, "N": -math.pi / 2}


def right_of(u: np.ndarray) -> np.ndarray:
    """The right-hand normal of a heading vector (y points down)."""
    return np.array([-u[1], u[0]])


def direction_name(u: np.ndarray) -> str:
    """The name ("E", "S", "W", "N") of an axis direction vector."""
    for name, d in DIRECTIONS.items():
        if np.allclose(u, d):
            return name
    raise ValueError(f"not an axis direction: {u}")


def turn_between(travel_in: np.ndarray, travel_out: np.ndarray) -> RoadOption:
    """LEFT/RIGHT/STRAIGHT from an entry heading vector to an exit heading vector."""
    cross = travel_in[0] * travel_out[1] - travel_in[1] * travel_out[0]  # >0: clockwise on screen = right
    if abs(cross) < 1e-6:
        return RoadOption.STRAIGHT
    return RoadOption.RIGHT if cross > 0 else RoadOption.LEFT


def node_in(jid: str, arm: str) -> str:
    """Node where the road arriving at junction ``jid`` on arm ``arm`` ends."""
    return f"{jid}.{arm}.in"


def node_out(jid: str, arm: str) -> str:
    """Node where the road leaving junction ``jid`` by arm ``arm`` starts."""
    return f"{jid}.{arm}.out"


def arm_of(a: JunctionSpec, b: JunctionSpec) -> str | None:
    """The arm of junction ``a`` a road to ``b`` leaves by, or None when the road is not axis-aligned."""
    dx, dy = b.x - a.x, b.y - a.y
    if abs(dy) < 1e-6 and abs(dx) > 1e-6:
        return "E" if dx > 0 else "W"
    if abs(dx) < 1e-6 and abs(dy) > 1e-6:
        return "S" if dy > 0 else "N"
    return None


def junction_size(spec: TownSpec, j: JunctionSpec, arm_lanes: list[int]) -> float:
    """Half-size of the junction box, or the distance from the centre where roundabout arms begin."""
    w = spec.lane_width
    if j.kind == JunctionKind.TERMINAL:
        return 0.0
    if j.kind == JunctionKind.ROUNDABOUT:
        outer = j.ring_radius + (j.ring_lanes - 1) * w
        o = (max(arm_lanes) - 0.5) * w if arm_lanes else 0.5 * w
        r_e = ROUNDABOUT_ENTRY_RADIUS
        return math.sqrt((outer + r_e) ** 2 - (o + r_e) ** 2)
    if j.size is not None:
        return j.size
    return max(arm_lanes) * w + CURB_MARGIN


def roundabout_entry_radius(x_k: float, o: float, outer: float) -> float:
    """Radius of the entry/exit arc from a road lane at lateral offset ``o``, ``x_k`` from the centre, to the
    ring.

    The arc meets the outer ring lane tangentially: its centre k = (x_k, o + r) lies at ``outer + r`` from the
    ring's centre. ``x_k`` is set by the widest arm, where this is ROUNDABOUT_ENTRY_RADIUS; a narrower arm
    needs a smaller arc (a fixed radius would leave its entry and exit off the ring).
    """
    return (x_k**2 + o**2 - outer**2) / (2 * (outer - o))
