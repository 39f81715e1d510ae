"""Actors of the town: background vehicles and cyclists (IDM/MOBIL that obey lights, stop signs and right of
way), pedestrians (sidewalks and crosswalks, or a scripted crossing) and static obstacles.

IDM parameters are set explicitly on our own classes: highway-env's intersection envs overwrite the class
attributes of ``IDMVehicle`` for the whole process (probe gotcha 3), and a subclass attribute shields us
from that.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

from dtcp_bench.types import ActorKind, EdgeKey, JunctionKind, LightState, RoadOption
from dtcp_bench.world.road_view import ActorRoad

LOOKAHEAD = 40.0  # [m] car following looks this far into the next lane of the route
STOP_LINE_MARGIN = 0.8  # [m] a stopping vehicle's front bumper stays this far behind the stop line
STOPPED_SPEED = 0.3  # [m/s] below this a background vehicle counts as stopped at a stop sign
YIELD_ZONE = 15.0  # [m] before a junction where vehicles register their arrival
RING_YIELD_DISTANCE = 14.0  # [m] of ring upstream of an entry that must be clear to enter a roundabout


class TownVehicle(IDMVehicle):
    """A background car: IDM car following with bumper gaps, MOBIL lane changes, and junction rules."""

    KIND = ActorKind.VEHICLE
    LENGTH = 4.6  # [m]
    WIDTH = 1.9  # [m]
    ACC_MAX = 6.0  # [m/s²]
    COMFORT_ACC_MAX = 2.5  # [m/s²]
    COMFORT_ACC_MIN = -4.0  # [m/s²]
    DISTANCE_WANTED = 2.5 + LENGTH  # [m] centre to centre, used by MOBIL through IDMVehicle.desired_gap
    JAM_GAP = 2.5  # [m] bumper to bumper at standstill
    TIME_WANTED = 1.2  # [s]
    DELTA = 4.0  # []
    POLITENESS = 0.1  # []
    LANE_CHANGE_MIN_ACC_GAIN = 0.3  # [m/s²]
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0  # [m/s²]
    LANE_CHANGE_DELAY = 1.0  # [s]
    YELLOW_DECELERATION = 3.0  # [m/s²] a vehicle stops at yellow if it can with at most this deceleration
    MAX_STEERING_ANGLE = math.pi / 3  # [rad]
    NO_LANE_CHANGE_BEFORE_END = 30.0  # [m] no lane changes this close to the end of a road
    DEFAULT_TARGET_SPEED = 10.0  # [m/s], clipped by the lane's speed limit

    road: ActorRoad
    speed: float
    heading: float
    position: np.ndarray
    target_lane_index: tuple[str, str, int]
    route: list | None

    def __init__(
        self,
        road,
        position,
        heading: float = 0,
        speed: float = 0,
        target_lane_index=None,
        target_speed: float | None = None,
        route=None,
        enable_lane_change: bool = True,
        timer: float | None = None,
        actor_id: int = 0,
    ) -> None:
        super().__init__(
            road, position, heading, speed, target_lane_index, target_speed, route, enable_lane_change, timer
        )
        self.actor_id = actor_id
        self.granted: str | None = None  # junction id this vehicle was let into
        self.stop_served = False
        self.stopped_time = 0.0  # [s] continuously below STOPPED_SPEED
        self.crash_time: float | None = None  # [s] simulated time of its first crash
        self.lane_wait_at: float | None = None  # [m] ahead: waiting there for a gap to change lane
        self.ignores_rules = False  # scenarios: a red-light runner ignores lights, signs and right of way
        self.override_acceleration: float | None = None  # [m/s²] scenarios: e.g. a lead car braking hard
        self.color = None

    def step(self, dt: float) -> None:
        # IDM brakes hard when a gap is below the jam gap; never let that become reversing
        self.action["acceleration"] = max(float(self.action.get("acceleration", 0.0)), -self.speed / dt)
        super().step(dt)
        self.speed = max(self.speed, 0.0)
        if self.crashed and self.crash_time is None:
            self.crash_time = self.road.time

    def randomize_behavior(self) -> None:  # keep IDM parameters deterministic and explicit
        pass

    # ---------------------------------------------------------------- decisions
    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        self._extend_route()
        lane, s, lat = self._follow_road()
        lane_from, lane_to, lane_id = self.target_lane_index
        self.lane_wait_at = None
        multi_lane = len(self.road.network.graph[lane_from][lane_to]) > 1
        on_road = self.road.town.edges.get((lane_from, lane_to)) is not None and (
            self.road.town.edges[(lane_from, lane_to)].kind == "road"
        )
        allowed = self.allowed_lanes() if multi_lane and on_road else None
        if allowed and lane_id not in allowed and self.lane_index == self.target_lane_index:
            self._obligatory_lane_change(lane, s, lane_id, allowed)
        elif (
            self.enable_lane_change
            and multi_lane
            and on_road
            and lane.length - s > self.NO_LANE_CHANGE_BEFORE_END
        ):
            self.change_lane_policy()
            if allowed and self.target_lane_index[2] not in allowed:
                self.target_lane_index = (lane_from, lane_to, lane_id)  # never leave a lane the route needs
        if self.target_lane_index[2] != lane_id:
            lane = self.road.network.get_lane(self.target_lane_index)
            s, lat = self.road.lane_coordinates(lane, self.position)
        self._next_lane_cache = self.next_route_lane()
        steering = _clip(self._steer(lane, s, lat), self.MAX_STEERING_ANGLE)
        acceleration = _clip(self.longitudinal(lane, s), self.ACC_MAX)
        self._next_lane_cache = None
        Vehicle.act(self, {"steering": steering, "acceleration": acceleration})

    def _follow_road(self) -> tuple[Any, float, float]:
        """``follow_road`` (at the end of the target lane, switch to the next one), then the target lane and
        the car's coordinates on it. With the speed layer the end test reuses those coordinates (the same
        answer as upstream's, :meth:`TownRoad.after_end`) instead of computing them once more in numpy."""
        network = self.road.network
        if self.road.fast_paths:
            lane = network.get_lane(self.target_lane_index)
            ends, s, lat = self.road.after_end(lane, self.position)
            if not ends:
                return lane, s, lat
            self.target_lane_index = network.next_lane(
                self.target_lane_index,
                route=self.route,
                position=self.position,
                np_random=self.road.np_random,
            )
        else:
            self.follow_road()
        lane = network.get_lane(self.target_lane_index)
        return lane, *self.road.lane_coordinates(lane, self.position)

    def steering_control(self, target_lane_index) -> float:
        """highway-env's cascaded lane-keeping controller (ControlledVehicle.steering_control), same formula,
        written with scalar ``math`` instead of numpy calls on scalars (the probe's IDM ``act()`` cost)."""
        target_lane = self.road.network.get_lane(target_lane_index)
        return self._steer(target_lane, *self.road.lane_coordinates(target_lane, self.position))

    def _steer(self, target_lane, s: float, lat: float) -> float:
        """``steering_control`` with the car's coordinates on ``target_lane`` already known."""
        future_heading = target_lane.heading_at(s + self.speed * self.TAU_PURSUIT)
        speed = _not_zero(self.speed)
        lateral_speed_command = -self.KP_LATERAL * lat
        heading_command = math.asin(min(max(lateral_speed_command / speed, -1.0), 1.0))
        heading_ref = future_heading + min(max(heading_command, -math.pi / 4), math.pi / 4)
        heading_rate_command = self.KP_HEADING * _wrap_to_pi(heading_ref - self.heading)
        slip = math.asin(min(max(self.LENGTH / 2 / speed * heading_rate_command, -1.0), 1.0))
        return _clip(math.atan(2 * math.tan(slip)), self.MAX_STEERING_ANGLE)

    def _extend_route(self) -> None:
        """Keep at least two edges of route ahead: pick random turns at junctions (seeded by the road)."""
        town = self.road.town
        if not self.route:
            self.route = [self.target_lane_index]
        while len(self.route) < 4:
            last = self.route[-1]
            node = last[1]
            nexts = sorted(town.successors.get(node, []))
            if not nexts:
                break
            info = town.edges[(last[0], last[1])]
            if info.kind == "road":
                options = town.turn_options(node)
                if not options:
                    break
                keys = sorted(options, key=int)
                seq = options[keys[int(self.road.np_random.randint(len(keys)))]]
                self.route.extend((a, b, None) for a, b in seq)
            else:
                self.route.append((node, nexts[0], None))

    def allowed_lanes(self) -> set[int] | None:
        """Lanes of the current road from which the route's next edge can be reached (None: any lane)."""
        lane_from, lane_to, _ = self.target_lane_index
        nxt = next((e for e in (self.route or []) if e[0] == lane_to), None)
        if nxt is None:
            return None
        cache = self.road.allowed_lanes_cache  # geometry alone decides, and the town's never changes
        key = (lane_from, lane_to, nxt[0], nxt[1])
        if key not in cache:
            cache[key] = self._allowed_lanes(lane_from, lane_to, nxt)
        allowed = cache[key]
        return None if allowed is None else set(allowed)

    def _allowed_lanes(self, lane_from: str, lane_to: str, nxt: Any) -> frozenset[int] | None:
        net = self.road.network
        starts = [ln.position(0.0, 0.0) for ln in net.graph[nxt[0]][nxt[1]]]
        lanes = net.graph[lane_from][lane_to]
        allowed = {
            i
            for i, ln in enumerate(lanes)
            if min(float(np.hypot(*(ln.position(ln.length, 0.0) - p))) for p in starts) < 0.5
        }
        return frozenset(allowed) if allowed and len(allowed) < len(lanes) else None

    def _obligatory_lane_change(self, lane, s: float, lane_id: int, allowed: set[int]) -> None:
        """Move one lane towards a lane the route needs when the gap is safe; wait before the end if not."""
        lane_from, lane_to, _ = self.target_lane_index
        step = 1 if min(allowed, key=lambda k: abs(k - lane_id)) > lane_id else -1
        candidate = (lane_from, lane_to, lane_id + step)
        preceding, following = self.road.neighbour_vehicles(self, candidate)
        cand_lane = self.road.network.get_lane(candidate)
        s_c = cand_lane.local_coordinates(self.position)[0]
        safe = True
        if preceding is not None:
            gap = (
                cand_lane.local_coordinates(preceding.position)[0]
                - s_c
                - (self.LENGTH + preceding.LENGTH) / 2
            )
            safe &= gap > 2.0 + 0.5 * self.speed
        if following is not None:
            gap = (
                s_c
                - cand_lane.local_coordinates(following.position)[0]
                - (self.LENGTH + following.LENGTH) / 2
            )
            closing = max(0.0, following.speed - self.speed)
            safe &= gap > 2.0 + 1.5 * closing + 0.3 * following.speed
        if (safe and self.speed > 0.5) or (safe and preceding is None and following is None):
            self.target_lane_index = candidate
        else:
            self.lane_wait_at = lane.length - 12.0 - s  # [m] ahead: wait here for a gap

    def next_route_lane(self):
        """Lane index the vehicle will take after its current lane, following its route."""
        cached = getattr(self, "_next_lane_cache", None)
        if cached is not None:
            return cached
        route = list(self.route) if self.route else None
        current = self.target_lane_index
        nxt = self.road.network.next_lane(
            current, route=route, position=self.position, np_random=self.road.np_random
        )
        return None if nxt == current else nxt

    def idm_term(self, gap: float, leader_speed: float) -> float:
        """The IDM interaction term for a leader ``gap`` metres bumper to bumper ahead."""
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        dv = self.speed - leader_speed
        s_star = self.JAM_GAP + max(
            0.0, self.speed * self.TIME_WANTED + self.speed * dv / (2 * math.sqrt(ab))
        )
        return self.COMFORT_ACC_MAX * (s_star / max(gap, 0.1)) ** 2

    def longitudinal(self, lane, s: float) -> float:
        if self.override_acceleration is not None:
            return self.override_acceleration
        v0 = min(self.target_speed, lane.speed_limit or self.target_speed)
        free = self.COMFORT_ACC_MAX * (1 - (max(self.speed, 0.0) / max(v0, 0.1)) ** self.DELTA)
        term = 0.0
        front, s_front = self.road.leader(self, lane, s)
        if front is not None:
            gap = s_front - s - (self.LENGTH + front.LENGTH) / 2
            term = max(term, self.idm_term(gap, _speed_along(front, self.heading)))
        remaining = lane.length - s
        if remaining < LOOKAHEAD:
            nxt = self.next_route_lane()
            if nxt is not None:
                nfront, s_n = self.road.leader(self, self.road.network.get_lane(nxt), 0.0)
                if nfront is not None and nfront is not front:
                    gap = remaining + s_n - (self.LENGTH + nfront.LENGTH) / 2
                    term = max(term, self.idm_term(gap, _speed_along(nfront, self.heading)))
        stop_at = self.junction_stop_distance(lane, s)
        if self.lane_wait_at is not None and self.lane_wait_at > -2.0:
            stop_at = self.lane_wait_at if stop_at is None else min(stop_at, self.lane_wait_at)
        if stop_at is not None:
            gap = stop_at - self.LENGTH / 2 - STOP_LINE_MARGIN + self.JAM_GAP
            term = max(term, self.idm_term(gap, 0.0))
        if self.speed < STOPPED_SPEED:
            self.stopped_time += 1.0 / self.road.simulation_frequency
        else:
            self.stopped_time = 0.0
        return free - term

    # ---------------------------------------------------------------- junction rules
    def junction_stop_distance(self, lane, s: float) -> float | None:
        """Distance [m] from the vehicle centre to where it must stop before the junction ahead, or None."""
        if self.ignores_rules:
            return None
        road = self.road
        town = road.town
        edge: EdgeKey = (self.target_lane_index[0], self.target_lane_index[1])
        info = town.edges.get(edge)
        if info is None or info.kind != "road":
            self.granted, self.stop_served = None, False
            return None
        node = edge[1]
        jid = node.split(".")[0]
        junction = town.junctions.get(jid)
        if junction is None or junction.kind == JunctionKind.TERMINAL:
            return None
        if self.granted == jid:
            return None
        approach_i = road.traffic.approach_by_edge.get(edge)
        decision = town.approaches[approach_i].stop_s if approach_i is not None else lane.length - 0.5
        d = decision - s
        if d < -1.0:
            return None  # already past the decision point
        if d > YIELD_ZONE + self.speed * 2:
            return None
        nxt = self.next_route_lane()
        connector = (nxt[0], nxt[1]) if nxt is not None else None
        if connector is None:
            return None
        t = road.time
        must_stop = False
        if junction.kind == JunctionKind.SIGNALISED and approach_i is not None:
            state = road.traffic.light_state(approach_i, t)
            if (
                state == LightState.RED
                or (state == LightState.YELLOW and d > self.speed**2 / (2 * self.YELLOW_DECELERATION))
                or not road.junction_may_enter(self, junction, connector)
            ):
                must_stop = True
        elif junction.kind == JunctionKind.STOP:
            if not self.stop_served:
                if self.speed < STOPPED_SPEED and d < 3.0 + STOP_LINE_MARGIN:
                    self.stop_served = True
                    road.register_arrival(jid, self.actor_id)
                else:
                    must_stop = True
            if self.stop_served and not road.junction_may_enter(self, junction, connector):
                must_stop = True
        elif junction.kind == JunctionKind.UNCONTROLLED:
            road.register_arrival(jid, self.actor_id)
            if not road.junction_may_enter(self, junction, connector):
                must_stop = True
        elif junction.kind == JunctionKind.ROUNDABOUT and not road.ring_clear(self, connector):
            must_stop = True
        if must_stop:
            return d
        if d < 1.0:
            self.granted = jid
            road.unregister_arrival(jid, self.actor_id)
        return None

    @property
    def kind(self) -> ActorKind:
        return self.KIND


class Cyclist(TownVehicle):
    """A narrow, slow vehicle that keeps to its lane."""

    KIND = ActorKind.CYCLIST
    LENGTH = 1.8  # [m]
    WIDTH = 0.7  # [m]
    COMFORT_ACC_MAX = 1.2  # [m/s²]
    COMFORT_ACC_MIN = -3.0  # [m/s²]
    JAM_GAP = 1.5  # [m]
    DISTANCE_WANTED = 1.5 + LENGTH  # [m]
    DEFAULT_TARGET_SPEED = 4.5  # [m/s]

    def __init__(self, *args, **kwargs) -> None:
        kwargs["enable_lane_change"] = False
        super().__init__(*args, **kwargs)


def _clip(x: float, bound: float) -> float:
    return float(min(max(x, -bound), bound))


def _not_zero(x: float, eps: float = 1e-2) -> float:
    if abs(x) > eps:
        return x
    return eps if x >= 0 else -eps


def _wrap_to_pi(x: float) -> float:
    return ((x + math.pi) % (2 * math.pi)) - math.pi


def _speed_along(other, heading: float) -> float:
    return float(other.speed * math.cos(other.heading - heading))


class Pedestrian(Vehicle):
    """A walker: follows a list of waypoints at walking speed; waits at crosswalks until it may cross.

    Added to ``road.vehicles`` so it is stepped, collision-checked and seen by car following. It keeps its
    initial ``lane_index`` (nobody needs a walker's lane) to avoid a closest-lane search every frame.
    """

    KIND = ActorKind.PEDESTRIAN
    LENGTH = 0.7  # [m]
    WIDTH = 0.7  # [m]
    WALK_SPEED = 1.3  # [m/s]

    road: ActorRoad
    speed: float
    heading: float
    position: np.ndarray

    def __init__(
        self,
        road,
        position,
        heading: float = 0.0,
        speed: float = WALK_SPEED,
        actor_id: int = 0,
        path: list[np.ndarray] | None = None,
        crossing: list[int] | None = None,
        wander: bool = True,
        start_time: float = 0.0,
    ) -> None:
        super().__init__(road, position, heading, 0.0)
        self.actor_id = actor_id
        self.walk_speed = speed
        self.path = [np.asarray(p, float) for p in (path or [])]
        # crossing[k] = crosswalk index the leg ending at path[k] crosses (-1: sidewalk leg)
        self.crossing = list(crossing or [-1] * len(self.path))
        self.wander = wander
        self.start_time = start_time
        self.waiting = False
        self.crossing_started = False
        self.crash_time: float | None = None  # [s] a walker that was hit leaves the road after a while
        self.color = None

    @property
    def kind(self) -> ActorKind:
        return self.KIND

    def act(self, action=None) -> None:
        pass

    def on_state_update(self) -> None:  # walkers never need a lane
        pass

    def step(self, dt: float) -> None:
        if self.crashed:
            self.speed = 0.0
            if self.crash_time is None:
                self.crash_time = self.road.time
            return
        if self.road.time < self.start_time or not self.path:
            self.speed = 0.0
            if not self.path and self.wander:
                self.road.pedestrians.plan_next(self)
            return
        target = self.path[0]
        crossing = self.crossing[0]
        if crossing >= 0 and not self.road.pedestrians.may_cross(self, crossing):
            self.speed = 0.0
            self.waiting = True
            return
        self.waiting = False
        delta = target - self.position
        dist = float(np.hypot(*delta))
        step = self.walk_speed * dt
        if dist > 1e-9:
            self.heading = math.atan2(delta[1], delta[0])
        if dist <= step:
            self.position = target.copy()
            self.path.pop(0)
            if self.crossing.pop(0) >= 0:
                self.crossing_started = False
        else:
            self.position = self.position + delta / dist * step
        self.speed = self.walk_speed


class ScriptedCyclist(Pedestrian):
    """A cyclist on a scripted path (scenarios): moves like a walker, sized and classed as a cyclist."""

    KIND = ActorKind.CYCLIST
    LENGTH = 1.8  # [m]
    WIDTH = 0.7  # [m]


class StaticObstacle(Obstacle):
    """A static layout object (barrier, box, broken-down car) the ego must avoid."""

    KIND = ActorKind.OBSTACLE

    def __init__(
        self, road, position, heading: float = 0.0, length: float = 2.0, width: float = 1.5, actor_id: int = 0
    ) -> None:
        self.LENGTH = length
        self.WIDTH = width
        super().__init__(road, position, heading)
        self.actor_id = actor_id
        self.check_collisions = False  # others check against it
        self.color = None

    @property
    def kind(self) -> ActorKind:
        return self.KIND


def actor_kind(obj) -> ActorKind:
    kind = getattr(obj, "kind", None)
    if isinstance(kind, ActorKind):
        return kind
    return ActorKind.OBSTACLE if isinstance(obj, Obstacle) else ActorKind.VEHICLE


__all__ = [
    "Cyclist",
    "Pedestrian",
    "RoadOption",
    "StaticObstacle",
    "TownVehicle",
    "actor_kind",
]
