"""Per-episode LB 1.0 criteria as small stateful monitors fed one tick at a time with plain values.

Each monitor mirrors one scenario_runner criterion (protocol.md §1.5-1.9) and returns the :class:`Infraction`
records it found this tick. Monitors know nothing of highway-env: the world turns its state into positions
[m], headings [rad], speeds [m/s], stop lines and raw collision events, and feeds them here every simulation
tick (all timers use simulated time [s]). Coordinates are highway-env's (x east, y down), heading ``h`` points
along ``(cos h, sin h)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from dtcp_bench.scoring.criteria import DEFAULT_CRITERIA, Criteria, InfractionKind
from dtcp_bench.scoring.route import DenseRoute
from dtcp_bench.types import ActorKind, CollisionEvent, LightState

Point = tuple[float, float]


# ------------------------------------------------------------------------------------------------------------
# Records
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Infraction:
    """One recorded event: what, when [s], where [m], the leaderboard-style message, and extra data."""

    kind: InfractionKind
    time: float
    position: Point | None
    message: str
    data: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind.value,
            "time": self.time,
            "position": list(self.position) if self.position is not None else None,
            "message": self.message,
            "data": dict(self.data),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Infraction:
        pos = d.get("position")
        return cls(
            kind=InfractionKind(d["kind"]),
            time=float(d["time"]),
            position=(float(pos[0]), float(pos[1])) if pos is not None else None,
            message=str(d.get("message", "")),
            data=dict(d.get("data", {})),
        )


def _xy(p: ArrayLike) -> Point:
    a = np.asarray(p, dtype=float)
    return (float(a[0]), float(a[1]))


def _at(p: Point) -> str:
    """LB's location suffix; this world is flat, so z is always 0."""
    return f"(x={round(p[0], 3)}, y={round(p[1], 3)}, z=0.0)"


def _heading_vector(heading: float) -> np.ndarray:
    return np.array([math.cos(heading), math.sin(heading)])


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def segments_intersect(a0: ArrayLike, a1: ArrayLike, b0: ArrayLike, b1: ArrayLike) -> bool:
    """Whether the closed 2-D segments a0-a1 and b0-b1 share a point (touching counts, as shapely's)."""
    p, q = np.asarray(a0, float)[:2], np.asarray(a1, float)[:2]
    r, s = np.asarray(b0, float)[:2], np.asarray(b1, float)[:2]
    d1, d2 = _cross(q - p, r - p), _cross(q - p, s - p)
    d3, d4 = _cross(s - r, p - r), _cross(s - r, q - r)
    if ((d1 > 0 > d2) or (d1 < 0 < d2)) and ((d3 > 0 > d4) or (d3 < 0 < d4)):
        return True

    def on_segment(
        u: np.ndarray, v: np.ndarray, w: np.ndarray, d: float
    ) -> bool:  # w on u-v, given collinear
        return (
            abs(d) < 1e-12
            and min(u[0], v[0]) - 1e-12 <= w[0] <= max(u[0], v[0]) + 1e-12
            and (min(u[1], v[1]) - 1e-12 <= w[1] <= max(u[1], v[1]) + 1e-12)
        )

    return (
        on_segment(p, q, r, d1)
        or on_segment(p, q, s, d2)
        or on_segment(r, s, p, d3)
        or on_segment(r, s, q, d4)
    )


# ------------------------------------------------------------------------------------------------------------
# Collisions
# ------------------------------------------------------------------------------------------------------------

RawCollision = CollisionEvent | tuple[float, Any, int, ArrayLike]

_COLLISION_KIND: dict[ActorKind, InfractionKind] = {
    ActorKind.PEDESTRIAN: InfractionKind.COLLISION_PEDESTRIAN,
    ActorKind.VEHICLE: InfractionKind.COLLISION_VEHICLE,
    ActorKind.CYCLIST: InfractionKind.COLLISION_VEHICLE,  # LB: bicycles are vehicle.* actors
    ActorKind.OBSTACLE: InfractionKind.COLLISION_LAYOUT,  # LB: static.* / traffic.* actors
}


class CollisionMonitor:
    """LB ``CollisionTest``: de-duplicates raw contact events into collision infractions.

    Per tick: ``update(time, ego_position, collisions)`` with the raw events of this tick, each a
    :class:`~dtcp_bench.types.CollisionEvent` or a tuple ``(time, other_kind, other_id, position)`` where
    ``other_kind`` is "vehicle", "cyclist", "pedestrian" or "obstacle" (anything else, e.g. "ego", is ignored)
    and ``position`` is the ego's position at contact.

    An event is dropped when (1) the other actor is the last counted one and at most 5 s have passed since
    that collision, or (2) the ego is within 3 m of a remembered collision place; places are forgotten once
    the ego is more than 5 m from them. As in LB, the events are judged first and the memory is aged after
    them, once per tick. Ids below 0 mean "the world's static layout, no actor id" and, like LB's id 0, are
    never remembered by id (only by place).
    """

    def __init__(self, criteria: Criteria = DEFAULT_CRITERIA) -> None:
        self.criteria = criteria
        self._places: list[np.ndarray] = []
        self._last_id: int | None = None
        self._last_time = -math.inf

    def update(
        self, time: float, ego_position: ArrayLike, collisions: Iterable[RawCollision] = ()
    ) -> list[Infraction]:
        out: list[Infraction] = []
        for raw in collisions:
            event = self._judge(time, ego_position, raw)
            if event is not None:
                out.append(event)
        ego = np.asarray(ego_position, dtype=float)[:2]
        c = self.criteria
        self._places = [p for p in self._places if float(np.linalg.norm(ego - p)) <= c.collision_max_area]
        if self._last_id is not None and time - self._last_time > c.collision_id_memory:
            self._last_id = None
        return out

    def _judge(self, tick_time: float, ego_position: ArrayLike, raw: RawCollision) -> Infraction | None:
        if isinstance(raw, CollisionEvent):
            t, kind_raw, other_id = raw.time, raw.other_kind, raw.other_id
            pos_raw: ArrayLike | None = raw.position
        else:
            t, kind_raw, other_id, pos_raw = raw
        try:
            other_kind = ActorKind(kind_raw)
        except ValueError:
            return None
        kind = _COLLISION_KIND.get(other_kind)
        if kind is None:
            return None
        other_id = int(other_id)
        if self._last_id is not None and other_id == self._last_id:
            return None
        pos = np.asarray(pos_raw if pos_raw is not None else ego_position, dtype=float)[:2]
        if any(float(np.linalg.norm(pos - p)) <= self.criteria.collision_min_area for p in self._places):
            return None
        self._places.append(pos)
        self._last_time = float(tick_time)
        if other_id >= 0:
            self._last_id = other_id
        where = _xy(pos)
        return Infraction(
            kind=kind,
            time=float(t),
            position=where,
            message=(
                f"Agent collided against object with type={other_kind.value} and id={other_id} "
                f"at {_at(where)}"
            ),
            data={"other_kind": other_kind.value, "other_id": other_id},
        )


# ------------------------------------------------------------------------------------------------------------
# Red lights
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StopLine:
    """A stop line across the incoming lanes of one approach, with the approach's lane-forward unit vector."""

    id: str | int
    p0: Point  # [m]
    p1: Point  # [m]
    forward: Point  # unit vector, direction of travel towards the junction

    @property
    def midpoint(self) -> np.ndarray:
        return (np.asarray(self.p0, float) + np.asarray(self.p1, float)) / 2.0


@dataclass(frozen=True)
class LightLine:
    """A signal-controlled stop line and its light's state this tick."""

    id: str | int
    p0: Point
    p1: Point
    forward: Point
    state: str | LightState  # "red" / "yellow" / "green" or LightState

    @property
    def midpoint(self) -> np.ndarray:
        return (np.asarray(self.p0, float) + np.asarray(self.p1, float)) / 2.0

    @property
    def is_red(self) -> bool:
        if isinstance(self.state, LightState):
            return self.state is LightState.RED
        return str(self.state).lower() == "red"


RawLight = LightLine | tuple[Any, ArrayLike, ArrayLike, ArrayLike, Any]


def _as_light(raw: RawLight) -> LightLine:
    if isinstance(raw, LightLine):
        return raw
    light_id, p0, p1, forward, state = raw
    return LightLine(light_id, _xy(p0), _xy(p1), _xy(forward), state)


class RedLightMonitor:
    """LB ``RunningRedLightTest``: running a red light is the ego's tail crossing a red stop line.

    Per tick: ``update(time, prev_position, position, heading, lights)`` where ``lights`` lists, for the
    lights near the ego, ``(light_id, p0, p1, forward, state)`` or :class:`LightLine`: the stop-line segment
    [m], the lane-forward unit vector of the approach and the state ("red", "yellow", "green" or a
    LightState).

    LB tests the tail segment from 0.8 x half-length to half-length + 1 m behind the ego's centre against each
    red stop line, when the ego heads along the lane (heading . forward > 0). Here the tested segment runs
    from the previous tick's far tail point to this tick's near tail point, which contains LB's segment and
    also cannot step over a line on a coarse tick. Yellow never counts. A light is not counted again while it
    is the last one violated.
    """

    def __init__(self, ego_half_length: float = 2.5, criteria: Criteria = DEFAULT_CRITERIA) -> None:
        self.criteria = criteria
        self.ego_half_length = ego_half_length  # [m] highway-env Vehicle.LENGTH / 2
        self._last_light: str | int | None = None

    def update(
        self,
        time: float,
        prev_position: ArrayLike | None,
        position: ArrayLike,
        heading: float,
        lights: Iterable[RawLight],
    ) -> list[Infraction]:
        h = _heading_vector(heading)
        pos = np.asarray(position, dtype=float)[:2]
        prev = pos if prev_position is None else np.asarray(prev_position, dtype=float)[:2]
        near = self.criteria.red_light_tail_near * self.ego_half_length
        far = self.ego_half_length + self.criteria.red_light_tail_far
        tail_a, tail_b = prev - far * h, pos - near * h
        for raw in lights:
            light = _as_light(raw)
            if self._last_light is not None and light.id == self._last_light:
                continue
            if not light.is_red or float(np.dot(h, np.asarray(light.forward, float))) <= 0.0:
                continue
            if segments_intersect(tail_a, tail_b, light.p0, light.p1):
                self._last_light = light.id
                where = _xy(light.midpoint)
                return [
                    Infraction(
                        kind=InfractionKind.RED_LIGHT,
                        time=float(time),
                        position=where,
                        message=f"Agent ran a red light {light.id} at {_at(where)}",
                        data={"id": light.id, "ego_position": list(_xy(pos))},
                    )
                ]
        return []


# ------------------------------------------------------------------------------------------------------------
# Stop signs
# ------------------------------------------------------------------------------------------------------------


class StopSignMonitor:
    """LB ``RunningStopTest``: the ego must come to a full stop before crossing a stop line.

    Built once with the stop lines of the stop-controlled approaches (:class:`StopLine`). Per tick:
    ``update(time, position, heading, speed)``.

    A stop becomes the *target* when the ego heads along its approach (heading . forward > 0), lies laterally
    within the line's extent and is at most ``stop_proximity`` upstream of it (LB: ego or its next 20 lane
    waypoints touch the stop's trigger box). While targeted, any later tick with speed < 0.1 m/s completes it.
    Crossing the line (the ego centre gets downstream of it) without a completed stop is one infraction;
    leaving the window any other way (turning away, reversing) resets silently, as in LB.
    """

    def __init__(self, stops: Sequence[StopLine], criteria: Criteria = DEFAULT_CRITERIA) -> None:
        self.criteria = criteria
        self.stops = list(stops)
        self.target: StopLine | None = None
        self.stop_completed = False

    @staticmethod
    def _coords(stop: StopLine, pos: np.ndarray) -> tuple[float, float, float]:
        """(signed distance past the line along forward, lateral parameter in [0, 1] inside, line length)."""
        p0, p1 = np.asarray(stop.p0, float), np.asarray(stop.p1, float)
        along = float(np.dot(pos - stop.midpoint, np.asarray(stop.forward, float)))
        span = p1 - p0
        length = float(np.linalg.norm(span))
        lateral = float(np.dot(pos - p0, span) / (length * length)) if length > 0 else 0.0
        return along, lateral, length

    def _affects(self, stop: StopLine, pos: np.ndarray, h: np.ndarray) -> bool:
        if float(np.dot(h, np.asarray(stop.forward, float))) <= 0.0:
            return False
        along, lateral, _ = self._coords(stop, pos)
        return -self.criteria.stop_proximity <= along <= 0.0 and 0.0 <= lateral <= 1.0

    def update(self, time: float, position: ArrayLike, heading: float, speed: float) -> list[Infraction]:
        pos = np.asarray(position, dtype=float)[:2]
        h = _heading_vector(heading)
        if self.target is None:
            self.target = next((s for s in self.stops if self._affects(s, pos, h)), None)
            return []  # LB: the scan tick does not test the speed
        if not self.stop_completed and speed < self.criteria.stop_speed:
            self.stop_completed = True
        stop = self.target
        along, _, _ = self._coords(stop, pos)
        out: list[Infraction] = []
        if along > 0.0:
            if not self.stop_completed:
                where = _xy(stop.midpoint)
                out.append(
                    Infraction(
                        kind=InfractionKind.STOP_SIGN,
                        time=float(time),
                        position=where,
                        message=f"Agent ran a stop with id={stop.id} at {_at(where)}",
                        data={"id": stop.id, "ego_position": list(_xy(pos))},
                    )
                )
            self._reset()
        elif not self._affects(stop, pos, h):
            self._reset()
        return out

    def _reset(self) -> None:
        self.target = None
        self.stop_completed = False


# ------------------------------------------------------------------------------------------------------------
# Outside route lanes
# ------------------------------------------------------------------------------------------------------------


class OffRoadMonitor:
    """LB ``OutsideRouteLanesTest`` bookkeeping: the share of the completed route driven outside its lanes.

    Per tick: ``update(advanced, outside_lanes, wrong_lane=False)`` with the dense-route distance passed this
    tick [m] (what :meth:`RouteCompletion.update` returns) and LB's two flags: ``outside_lanes`` when the ego
    centre is farther than lane_width / 2 + 1.3 m (``Criteria.offroad_distance``) from the nearest
    driving-lane centre, ``wrong_lane`` when it drives against its lane's direction. At the end,
    :meth:`finish` returns one ``outside_route_lanes`` event if any distance was driven outside, with
    ``off_pct`` = 100 x wrong / total.
    """

    def __init__(self, criteria: Criteria = DEFAULT_CRITERIA) -> None:
        self.criteria = criteria
        self.total_distance = 0.0  # [m]
        self.wrong_distance = 0.0  # [m]
        self._finished = False

    @property
    def off_pct(self) -> float:
        return 100.0 * self.wrong_distance / self.total_distance if self.total_distance > 0 else 0.0

    def update(self, advanced: float, outside_lanes: bool, wrong_lane: bool = False) -> list[Infraction]:
        if advanced > 0:
            self.total_distance += advanced
            if outside_lanes or wrong_lane:
                self.wrong_distance += advanced
        return []

    def finish(self, time: float, position: ArrayLike | None = None) -> list[Infraction]:
        """The episode's one off-road event (empty when none); call once when the route ends."""
        if self._finished or self.wrong_distance <= 0:
            self._finished = True
            return []
        self._finished = True
        pct = self.off_pct
        return [
            Infraction(
                kind=InfractionKind.OUTSIDE_ROUTE_LANES,
                time=float(time),
                position=_xy(position) if position is not None else None,
                message=(
                    f"Agent went outside its route lanes for about {round(self.wrong_distance, 3)} meters "
                    f"({round(pct, 2)}% of the completed route)"
                ),
                data={"distance": self.wrong_distance, "percentage": pct},
            )
        ]


# ------------------------------------------------------------------------------------------------------------
# Episode-ending criteria
# ------------------------------------------------------------------------------------------------------------


class RouteDeviationMonitor:
    """LB ``InRouteTest``: ends the route when the ego leaves it.

    Per tick: ``update(time, position)``. The nearest of the dense waypoints ``index .. index + 5`` is found
    (the index only moves forward). Hard rule: that distance >= ``deviation_hard`` deviates at once. Soft
    rule: while the ego was last seen at >= ``deviation_soft``, the route distance it advances is summed, and
    deviation is declared when the sum exceeds 30 % of the route's length. One event, then the monitor is
    spent.
    """

    def __init__(self, route: DenseRoute, criteria: Criteria = DEFAULT_CRITERIA) -> None:
        self.route = route
        self.criteria = criteria
        self.index = 0
        self.out_route_distance = 0.0  # [m]
        self.in_safe_route = True
        self.deviated = False

    def update(self, time: float, position: ArrayLike) -> list[Infraction]:
        if self.deviated:
            return []
        c = self.criteria
        pos = np.asarray(position, dtype=float)[:2]
        last = min(self.index + c.deviation_window + 1, len(self.route))
        dists = np.linalg.norm(self.route.points[self.index : last] - pos, axis=1)
        closest = self.index + int(len(dists) - 1 - np.argmin(dists[::-1]))  # LB's `<=`: the last of ties
        shortest = float(dists[closest - self.index])

        off_route = True
        if shortest < c.deviation_hard:
            off_route = False
            self.in_safe_route = shortest < c.deviation_soft
        if closest != self.index:
            advanced = float(self.route.cumulative[closest] - self.route.cumulative[self.index])
            if not self.in_safe_route:
                self.out_route_distance += advanced
                if 100.0 * self.out_route_distance / self.route.length > c.deviation_max_route_pct:
                    off_route = True
            self.index = closest
        if not off_route:
            return []
        self.deviated = True
        where = _xy(pos)
        return [
            Infraction(
                kind=InfractionKind.ROUTE_DEVIATION,
                time=float(time),
                position=where,
                message=f"Agent deviated from the route at {_at(where)}",
                data={"distance": shortest, "out_route_distance": self.out_route_distance},
            )
        ]


class BlockedMonitor:
    """LB ``ActorSpeedAboveThresholdTest``: ends the route when the ego stays below 0.1 m/s for too long.

    Per tick: ``update(time, position, speed)``. The timer restarts on every tick at or above the speed
    threshold (and on the first tick); the event fires when below it for more than ``blocked_time``.
    """

    def __init__(self, criteria: Criteria = DEFAULT_CRITERIA) -> None:
        self.criteria = criteria
        self._last_moving: float | None = None
        self.blocked = False

    def update(self, time: float, position: ArrayLike, speed: float) -> list[Infraction]:
        if self.blocked:
            return []
        c = self.criteria
        if speed < c.blocked_speed and self._last_moving is not None:
            if time - self._last_moving > c.blocked_time:
                self.blocked = True
                where = _xy(position)
                return [
                    Infraction(
                        kind=InfractionKind.VEHICLE_BLOCKED,
                        time=float(time),
                        position=where,
                        message=f"Agent got blocked at {_at(where)}",
                        data={"since": self._last_moving},
                    )
                ]
        else:
            self._last_moving = float(time)
        return []


class TimeoutMonitor:
    """LB route ``TimeOut``: ends the route once game time exceeds ``int(0.8 s/m x dense length + 5 s)``.

    Per tick: ``update(time, position)`` with the game time since the route started [s].
    """

    def __init__(self, dense_length: float, criteria: Criteria = DEFAULT_CRITERIA) -> None:
        self.criteria = criteria
        self.limit = criteria.route_timeout(dense_length)  # [s]
        self.timed_out = False

    def update(self, time: float, position: ArrayLike | None = None) -> list[Infraction]:
        if self.timed_out or time <= self.limit:
            return []
        self.timed_out = True
        return [
            Infraction(
                kind=InfractionKind.ROUTE_TIMEOUT,
                time=float(time),
                position=_xy(position) if position is not None else None,
                message="Route timeout.",
                data={"limit": self.limit},
            )
        ]
