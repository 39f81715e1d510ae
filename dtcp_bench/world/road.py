"""The town road: highway-env's Road plus simulated time, traffic control, junction bookkeeping, pedestrians
and a collision log that records who the ego hit and when (stock highway-env only sets a sticky ``crashed``
flag).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from highway_env.road.lane import CircularLane, StraightLane
from highway_env.road.road import Road

from dtcp_bench.types import ActorKind, CollisionEvent, EdgeKey, JunctionKind, LightState
from dtcp_bench.world.actors import RING_YIELD_DISTANCE, Pedestrian, TownVehicle, actor_kind
from dtcp_bench.world.fast import FastRoadMixin
from dtcp_bench.world.town_model import Junction, Town
from dtcp_bench.world.traffic import TrafficControl

LEADER_CLEARANCE = 0.4  # [m] lateral gap below which an actor ahead is followed (it would be brushed)
APPROACH_HORIZON = 60.0  # [m] vehicles this close to a junction are "approaching" it
RING_YIELD_TIME = 4.0  # [s] ring traffic this close in time to the merge point has priority
CROSSING_CLEAR_DISTANCE = 14.0  # [m] at unsignalised crosswalks walkers wait while a vehicle is this close


class TownRoad(FastRoadMixin, Road):
    def __init__(
        self,
        town: Town,
        traffic: TrafficControl,
        np_random: np.random.RandomState,
        simulation_frequency: float,
        fast_paths: bool = True,
    ) -> None:
        super().__init__(
            network=town.network, vehicles=[], road_objects=[], np_random=np_random, record_history=False
        )
        self.fast_paths = fast_paths
        self.town = town
        self.traffic = traffic
        self.simulation_frequency = float(simulation_frequency)
        self.time = 0.0  # [s] simulated
        self.ego: Any = None  # the EgoVehicle, set by the env
        self.collision_log: list[CollisionEvent] = []
        self.pedestrians = PedestrianPlanner(self)
        self._frame: tuple | None = None
        self.occupants: dict[str, dict[EdgeKey, list[int]]] = {}
        self.approaching: dict[str, list[tuple[int, EdgeKey, float, float]]] = {}

    # ---------------------------------------------------------------- per-frame bookkeeping
    def act(self) -> None:
        self._update_junction_state()
        self._frame = None
        super().act()

    def step(self, dt: float) -> None:
        super().step(dt)
        self.time += dt
        self._frame = None

    # ---------------------------------------------------------------- car following
    def _frame_arrays(self) -> tuple[list, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Everything that can lead a car, with positions, headings and half sizes, read once per frame."""
        if self._frame is None:
            objs = [o for o in self.vehicles + self.objects if getattr(o, "collidable", True)]
            pos = np.array([o.position for o in objs], dtype=float).reshape(-1, 2)
            heading = np.array([o.heading for o in objs], dtype=float)
            half_l = np.array([o.LENGTH / 2 for o in objs])
            half_w = np.array([o.WIDTH / 2 for o in objs])
            self._frame = (objs, pos, heading, half_l, half_w)
        return self._frame

    def leader(self, vehicle, lane, s_from: float) -> tuple[Any, float]:
        """The nearest actor ahead of ``s_from`` on ``lane`` whose footprint overlaps the follower's corridor.

        Unlike highway-env's ``neighbour_vehicles`` (anything within a lane width + 1 m of the centre line),
        an actor counts only if its lateral extent comes within LEADER_CLEARANCE of the follower's half
        width: cars meeting on a narrow street, or an ego nudging past an obstacle, do not stop each other.
        Returns (actor, its longitudinal position on ``lane``) or (None, inf).
        """
        objs, pos, heading, half_l, half_w = self._frame_arrays()
        if not objs:
            return None, math.inf
        s, lat = _lane_coordinates(lane, pos)
        lane_heading = _lane_headings(lane, s)
        rel = heading - lane_heading
        lateral_extent = np.abs(np.sin(rel)) * half_l + np.abs(np.cos(rel)) * half_w
        ok = (
            (np.abs(lat) <= vehicle.WIDTH / 2 + lateral_extent + LEADER_CLEARANCE)
            & (s >= s_from)
            & (s < lane.length + vehicle.LENGTH / 2)
        )
        best, best_s = None, math.inf
        for k in np.flatnonzero(ok).tolist():
            o = objs[k]
            if o is vehicle or s[k] >= best_s:
                continue
            best, best_s = o, float(s[k])
        return best, best_s

    def _handle_pair(self, a, b, dt: float) -> None:
        ego = self.ego
        if ego is not None and (a is ego or b is ego):
            other = b if a is ego else a
            if a.collidable and b.collidable and (a.check_collisions or b.check_collisions):
                intersecting, _, _ = a._is_colliding(b, dt)
                if intersecting:
                    self.collision_log.append(
                        CollisionEvent(
                            time=round(self.time + dt, 6),
                            other_kind=actor_kind(other),
                            other_id=int(getattr(other, "actor_id", 0)),
                            position=(float(ego.position[0]), float(ego.position[1])),
                            ego_speed=float(ego.speed),
                        )
                    )
        a.handle_collisions(b, dt)

    def _update_junction_state(self) -> None:
        town = self.town
        occupants: dict[str, dict[EdgeKey, list[int]]] = {}
        approaching: dict[str, list[tuple[int, EdgeKey, float, float]]] = {}
        for v in self.vehicles:
            index = getattr(v, "target_lane_index", None) or v.lane_index
            if isinstance(v, Pedestrian) or index is None:
                continue
            edge = (index[0], index[1])
            info = town.edges.get(edge)
            if info is None:
                continue
            vid = int(getattr(v, "actor_id", 0))
            if info.kind in ("connector", "ring", "entry", "exit") and info.junction:
                occupants.setdefault(info.junction, {}).setdefault(edge, []).append(vid)
            elif info.kind == "road":
                node = edge[1]
                jid = node.split(".")[0]
                if town.junctions[jid].kind == JunctionKind.TERMINAL:
                    continue
                lane = self.network.get_lane(index)
                dist = lane.length - lane.local_coordinates(v.position)[0]
                if dist > APPROACH_HORIZON:
                    continue
                connector = self._planned_connector(v, node)
                if connector is not None:
                    approaching.setdefault(jid, []).append((vid, connector, float(dist), float(v.speed)))
        self.occupants, self.approaching = occupants, approaching

    def _planned_connector(self, v, node: str) -> EdgeKey | None:
        planned = getattr(v, "planned_connector", None)
        if planned is not None:
            return planned
        for entry in getattr(v, "route", None) or []:  # the ego has no route of its own here
            if entry[0] == node:
                return (entry[0], entry[1])
        return None

    # ---------------------------------------------------------------- right of way
    def register_arrival(self, jid: str, vid: int) -> None:
        self.traffic.waiting[jid].setdefault(vid, self.time)

    def unregister_arrival(self, jid: str, vid: int) -> None:
        self.traffic.waiting[jid].pop(vid, None)

    def junction_may_enter(self, v: TownVehicle, junction: Junction, connector: EdgeKey) -> bool:
        return self.traffic.may_enter(
            v.actor_id,
            junction,
            connector,
            self.occupants.get(junction.id, {}),
            self.approaching.get(junction.id, []),
            self.time,
        )

    def ring_clear(self, v: TownVehicle, entry: EdgeKey) -> bool:
        info = self.town.edges.get(entry)
        if info is None or info.kind != "entry":
            return True
        merge = self.network.get_lane((entry[0], entry[1], 0)).position(self.town.edges[entry].length, 0.0)
        for other in self.vehicles:
            if other is v or isinstance(other, Pedestrian) or other.lane_index is None:
                continue
            oe = self.town.edges.get((other.lane_index[0], other.lane_index[1]))
            if oe is None or oe.junction != info.junction or oe.kind not in ("ring", "exit"):
                continue
            delta = merge - other.position
            dist = float(np.hypot(*delta))
            ahead = delta[0] * math.cos(other.heading) + delta[1] * math.sin(other.heading) > 0
            if dist < 4.0 or (ahead and dist < max(RING_YIELD_DISTANCE, RING_YIELD_TIME * other.speed)):
                return False
        return True


class PedestrianPlanner:
    """Plans walkers' legs along sidewalks and over crosswalks, and says when a crosswalk may be used."""

    def __init__(self, road: TownRoad) -> None:
        self.road = road
        town = road.town
        self.approach_of_arm = {(a.junction, a.arm): i for i, a in enumerate(town.approaches)}

    def plan_next(self, ped: Pedestrian) -> None:
        town = self.road.town
        if not town.sidewalks:
            return
        p = ped.position
        best, best_d = 0, math.inf
        for i, sw in enumerate(town.sidewalks):
            d = _point_segment_distance(p, sw.start, sw.end)
            if d < best_d:
                best, best_d = i, d
        sw = town.sidewalks[best]
        go_end = np.linalg.norm(sw.end - p) >= np.linalg.norm(sw.start - p)
        target = sw.end if go_end else sw.start
        cw_index = sw.crosswalk_at_end if go_end else sw.crosswalk_at_start
        path: list[np.ndarray] = [target.copy()]
        crossing = [-1]
        if cw_index is not None:
            cw = town.crosswalks[cw_index]
            near, far = (
                (cw.start, cw.end)
                if np.linalg.norm(cw.start - target) < np.linalg.norm(cw.end - target)
                else (cw.end, cw.start)
            )
            path += [near.copy(), far.copy()]
            crossing += [-1, cw_index]
        ped.path, ped.crossing = path, crossing

    def may_cross(self, ped: Pedestrian, cw_index: int) -> bool:
        if getattr(ped, "crossing_started", False):
            return True
        town = self.road.town
        cw = town.crosswalks[cw_index]
        junction = town.junctions[cw.junction]
        allowed = True
        if junction.kind == JunctionKind.SIGNALISED:
            a = self.approach_of_arm.get((cw.junction, cw.arm))
            if a is not None:
                allowed = self.road.traffic.light_state(a, self.road.time) == LightState.RED
        if allowed:
            centre = cw.polygon.mean(axis=0)
            for v in self.road.vehicles:
                if isinstance(v, Pedestrian):
                    continue
                delta = centre - v.position
                dist = float(np.hypot(*delta))
                towards = delta[0] * math.cos(v.heading) + delta[1] * math.sin(v.heading) > 0
                if dist < 5.0 or (towards and v.speed > 1.0 and dist < CROSSING_CLEAR_DISTANCE):
                    allowed = False
                    break
        ped.crossing_started = allowed
        return allowed


def _lane_coordinates(lane, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised ``lane.local_coordinates`` for straight and circular lanes (other lanes: per point)."""
    if type(lane) is StraightLane:  # not SineLane, a subclass with its own geometry
        delta = points - lane.start
        return delta @ lane.direction, delta @ lane.direction_lateral
    if type(lane) is CircularLane:
        delta = points - lane.center
        phi = np.arctan2(delta[:, 1], delta[:, 0])
        phi = lane.start_phase + ((phi - lane.start_phase + np.pi) % (2 * np.pi) - np.pi)
        r = np.hypot(delta[:, 0], delta[:, 1])
        return lane.direction * (phi - lane.start_phase) * lane.radius, lane.direction * (lane.radius - r)
    coords = np.array([lane.local_coordinates(p) for p in points]).reshape(-1, 2)
    return coords[:, 0], coords[:, 1]


def _lane_headings(lane, s: np.ndarray) -> np.ndarray | float:
    if type(lane) is StraightLane:  # not SineLane, a subclass with its own geometry
        return float(lane.heading)
    if type(lane) is CircularLane:
        phi = lane.direction * s / lane.radius + lane.start_phase
        return phi + np.pi / 2 * lane.direction
    return np.array([lane.heading_at(x) for x in s])


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-9), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


__all__ = ["ActorKind", "PedestrianPlanner", "TownRoad"]
