"""The route scorer: feeds the LB 1.0 scoring monitors from a RouteDrive env every step and scores the route.

It owns the episode's end in evaluation: a route ends when route completion says *completed* or a monitor
reports a route-ending event (deviation, blocked, timeout); the env's own ``terminated``/``truncated`` flags
are not used, so the leaderboard's rules alone decide. All the rules live in :mod:`dtcp_bench.scoring`; this
module only turns world state into the plain values the monitors take.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from dtcp_bench.scoring import (
    DEFAULT_CRITERIA,
    BlockedMonitor,
    CollisionMonitor,
    Criteria,
    Infraction,
    LightLine,
    OffRoadMonitor,
    RedLightMonitor,
    RouteCompletion,
    RouteDeviationMonitor,
    RouteScore,
    StopLine,
    StopSignMonitor,
    TimeoutMonitor,
    densify,
    keypoint_length,
    score_route,
)
from dtcp_bench.world.town import approach_lines

LIGHT_SEARCH_RADIUS = 25.0  # [m] only stop lines whose midpoint is this close are tested (a speed filter)
TIME_DECIMALS = 6  # simulated time is a float sum of ticks; rounded so 0.1 x 10 is exactly 1.0 [s]


class RouteScorer:
    """Per-step leaderboard bookkeeping for one route of a RouteDrive env (``env.unwrapped``).

    Build it right after ``reset``; call :meth:`update` with ``info["events"]`` after every ``step``; stop
    stepping when :attr:`done`; then :meth:`finish` gives the :class:`RouteScore`. Every infraction keeps its
    simulated time [s] and place [m] (:attr:`infractions`).
    """

    def __init__(self, env_unwrapped: Any, criteria: Criteria = DEFAULT_CRITERIA) -> None:
        self.env = env_unwrapped
        self.criteria = criteria
        route = env_unwrapped.route
        if route is None:
            raise RuntimeError("RouteScorer needs an env that has been reset")
        self.dense = densify(np.asarray(route.points, dtype=float), criteria.dense_hop)
        self.keypoint_length = keypoint_length(np.asarray(route.keypoints, dtype=float))
        self.completion = RouteCompletion(self.dense, criteria)
        self.collisions = CollisionMonitor(criteria)
        ego = env_unwrapped.road.ego
        self.red_lights = RedLightMonitor(ego_half_length=float(ego.LENGTH) / 2.0, criteria=criteria)
        lights, stops = approach_lines(env_unwrapped.town)
        self._lights = lights
        self._light_mid = (
            np.array([[(a.p0[0] + a.p1[0]) / 2, (a.p0[1] + a.p1[1]) / 2] for a in lights])
            if lights
            else np.zeros((0, 2))
        )
        self.stop_signs = StopSignMonitor([StopLine(s.id, s.p0, s.p1, s.forward) for s in stops], criteria)
        self.off_road = OffRoadMonitor(criteria)
        self.deviation = RouteDeviationMonitor(self.dense, criteria)
        self.blocked = BlockedMonitor(criteria)
        self.timeout = TimeoutMonitor(self.dense.length, criteria)
        self.infractions: list[Infraction] = []
        self.steps = 0
        self.odometer = 0.0  # [m]
        self.ended_by: Infraction | None = None
        self._finished = False
        self._position = np.array(ego.position, dtype=float)
        self.completion.update(self._position)  # LB ticks once at the start position

    # ------------------------------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Game time since the route started [s]."""
        return round(float(self.env.road.time), TIME_DECIMALS)

    @property
    def done(self) -> bool:
        """The route is over: completed, or ended by deviation, blocked or timeout."""
        return self.completion.completed or self.ended_by is not None

    @property
    def rc(self) -> float:
        return float(self.completion.rc)

    def _lights_near(self, position: np.ndarray) -> list[LightLine]:
        if not self._lights:
            return []
        near = np.linalg.norm(self._light_mid - position, axis=1) <= LIGHT_SEARCH_RADIUS
        if not near.any():
            return []
        states = self.env.traffic.light_states(self.env.road.time)
        return [
            LightLine(a.id, a.p0, a.p1, a.forward, states[a.approach_index])
            for a, ok in zip(self._lights, near, strict=True)
            if ok
        ]

    def update(self, events: Iterable[Mapping[str, Any]] = ()) -> list[Infraction]:
        """Feed one env step (its ``info["events"]``); returns the infractions found in it."""
        if self._finished:
            raise RuntimeError("update() after finish()")
        ego = self.env.road.ego
        t = self.time
        prev = self._position
        pos = np.array(ego.position, dtype=float)
        heading = float(ego.heading)
        speed = float(ego.speed)
        self.steps += 1
        self.odometer += float(np.linalg.norm(pos - prev))
        self._position = pos

        advanced = self.completion.update(pos)
        status = self.env.lane_status()
        found: list[Infraction] = []
        found += self.off_road.update(
            advanced, bool(status["off_road"]), bool(status.get("wrong_way", False))
        )
        raw: list[tuple[float, Any, int, Any]] = [
            (float(e["time"]), e["other_kind"], int(e["other_id"]), e.get("position", pos))
            for e in events
            if e.get("kind") == "collision"
        ]
        found += self.collisions.update(t, pos, raw)
        found += self.red_lights.update(t, prev, pos, heading, self._lights_near(pos))
        found += self.stop_signs.update(t, pos, heading, speed)
        if not self.completion.completed:
            for monitor_events in (
                self.deviation.update(t, pos),
                self.blocked.update(t, pos, speed),
                self.timeout.update(t, pos),
            ):
                found += monitor_events
                if monitor_events and self.ended_by is None:
                    self.ended_by = monitor_events[0]
                if self.ended_by is not None:
                    break  # LB: the first route-ending criterion stops the route; later ones never tick
        self.infractions += found
        return found

    def finish(self, route_id: str, index: int, failure: str = "") -> RouteScore:
        """Close the route (the off-road event, if any, is emitted now) and score it."""
        if not self._finished:
            self._finished = True
            self.infractions += self.off_road.finish(self.time, self._position)
        return score_route(
            route_id=route_id,
            index=index,
            rc=self.rc,
            completed=self.completion.completed,
            infractions=self.infractions,
            route_length=self.keypoint_length,
            odometer_m=self.odometer,
            failure=failure,
            criteria=self.criteria,
        )

    def max_steps(self, policy_frequency: float) -> int:
        """A hard cap on policy steps: the timeout plus a margin (the timeout monitor ends routes first)."""
        return math.ceil((self.timeout.limit + 2.0) * policy_frequency) + 1
