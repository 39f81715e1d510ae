"""What happens to the ego, by name, as RouteDrive reports it in ``info["events"]``: collisions, stop lines
crossed (with the light they were crossed at), leaving the road; where the ego is with respect to the lanes;
and which stop sign it has served."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dtcp_bench.scoring import DEFAULT_CRITERIA, StopLine, StopSignMonitor
from dtcp_bench.world.town_model import Town, approach_lines
from dtcp_bench.world.traffic import TrafficControl

WRONG_WAY_ANGLE = math.radians(120)  # [rad] heading against the nearest lane beyond this is wrong-way
OFF_ROAD_MARGIN = 1.3  # [m] beyond half a lane width from the nearest lane centre counts as off-road


def collision_events(collisions) -> list[dict[str, Any]]:
    """One "collision" event per logged collision of the ego."""
    return [
        {
            "kind": "collision",
            "time": c.time,
            "other_kind": c.other_kind.value,
            "other_id": c.other_id,
            "position": list(c.position),
            "ego_speed": c.ego_speed,
        }
        for c in collisions
    ]


def stop_line_events(
    town: Town,
    traffic: TrafficControl,
    lines: np.ndarray,
    prev_position: np.ndarray,
    ego: Any,
    time: float,
) -> list[dict[str, Any]]:
    """A "stop_line_crossed" event for each stop line of ``lines`` ((A, 2, 2), one per approach) the ego
    crossed forwards since ``prev_position``, with the light's state then."""
    events: list[dict[str, Any]] = []
    reach = float(np.linalg.norm(ego.position - prev_position)) + 10.0  # [m] lines are at most ~8 m long
    near = np.flatnonzero(np.linalg.norm(lines[:, 0] - ego.position, axis=1) < reach).tolist()
    for i in near:
        a = town.approaches[i]
        p0, p1 = lines[i, 0], lines[i, 1]
        if segments_cross(prev_position, ego.position, p0, p1):
            direction = (p1 - p0) @ np.array([[0.0, -1.0], [1.0, 0.0]])  # left normal of the line
            moving = ego.position - prev_position
            if float(np.dot(moving, direction)) <= 0:
                continue  # crossing the line backwards or from the other side of the road
            state = traffic.light_state(i, time)
            events.append(
                {
                    "kind": "stop_line_crossed",
                    "time": float(time),
                    "approach": i,
                    "junction": a.junction,
                    "control": a.kind.value,
                    "light": state.name.lower() if a.kind.value == "signalised" else None,
                    "speed": float(ego.speed),
                }
            )
    return events


def lane_status(town: Town, network: Any, ego: Any) -> dict[str, bool]:
    """Where the ego is with respect to the driving lanes (the leaderboard's OutsideRouteLanesTest).

    off_road: farther than half a lane width + OFF_ROAD_MARGIN from the nearest lane centre line;
    wrong_way: on a road (not in a junction) with the nearest lane pointing against the ego (> 120°);
    in_junction: the nearest lane is a junction connector, ring, entry or exit.
    """
    index = network.get_closest_lane_index(ego.position, None)
    lane = network.get_lane(index)
    s, lat = lane.local_coordinates(ego.position)
    outside_ends = s < -1.0 or s > lane.length + 1.0
    off_road = bool(abs(lat) > lane.width_at(s) / 2 + OFF_ROAD_MARGIN or outside_ends)
    info = town.edges.get((index[0], index[1]))
    in_junction = info is not None and info.kind != "road"
    angle = abs((float(ego.heading) - lane.heading_at(s) + math.pi) % (2 * math.pi) - math.pi)
    wrong_way = bool(not in_junction and not off_road and angle > WRONG_WAY_ANGLE)
    return {"off_road": off_road, "wrong_way": wrong_way, "in_junction": bool(in_junction)}


def segments_cross(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> bool:
    """Whether segment a0-a1 properly crosses segment b0-b1."""

    def orient(p, q, r) -> float:
        return float((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    d1, d2 = orient(b0, b1, a0), orient(b0, b1, a1)
    d3, d4 = orient(a0, a1, b0), orient(a0, a1, b1)
    return (d1 > 0) != (d2 > 0) and (d3 > 0) != (d4 > 0) and d1 != 0 and d3 != d4


class StopServed:
    """Which stop sign the ego has served: the leaderboard's own :class:`~dtcp_bench.scoring.StopSignMonitor`
    over the town's stop lines, ticked only near one (the monitor scans every line when it has no target)."""

    def __init__(self, town: Town) -> None:
        _, stops = approach_lines(town)
        self._index: dict[str | int, int] = {s.id: s.approach_index for s in stops}
        self._monitor = StopSignMonitor([StopLine(s.id, s.p0, s.p1, s.forward) for s in stops])
        mids = [[(s.p0[0] + s.p1[0]) / 2, (s.p0[1] + s.p1[1]) / 2] for s in stops]
        self._mid = np.array(mids, dtype=float).reshape(-1, 2)
        half = [math.dist(s.p0, s.p1) / 2 for s in stops]
        self._reach = DEFAULT_CRITERIA.stop_proximity + (max(half) if half else 0.0) + 1.0  # [m]

    def update(self, time: float, position: np.ndarray, heading: float, speed: float) -> None:
        m = self._monitor
        if m.target is None and not (
            len(self._mid) and float(np.min(np.hypot(*(self._mid - position[:2]).T))) < self._reach
        ):
            return  # no line within reach: the monitor's scan would find none
        m.update(time, position, heading, speed)

    def served(self) -> frozenset[int]:
        m = self._monitor
        if m.target is not None and m.stop_completed:
            return frozenset((self._index[m.target.id],))
        return frozenset()
