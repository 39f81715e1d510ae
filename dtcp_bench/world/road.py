"""The town road: highway-env's Road plus simulated time, traffic control, junction bookkeeping, pedestrians
and a collision log that records who the ego hit and when (stock highway-env only sets a sticky ``crashed``
flag).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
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
BOX_MARGIN = 1e-3  # [m] added to the corridor box: covers float rounding of its corners, never matters else
AFTER_END_SLACK = 1e-9  # relative: within this of a lane's end, upstream's own after_end decides (rounding)
BRANCH_CUT_SLACK = 1e-9  # [rad] an arc's points this close to the wrapped angle's ±π go to upstream too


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
        self._frame: _FrameActors | None = None
        self.occupants: dict[str, dict[EdgeKey, list[int]]] = {}
        self.approaching: dict[str, list[tuple[int, EdgeKey, float, float]]] = {}
        self._lane_floats: dict[Any, _LaneFloats | None] = {}  # lane (hashed by identity) -> its floats
        # TownVehicle.allowed_lanes: (road from, to, next edge from, to) -> lane ids of the road, or None
        self.allowed_lanes_cache: dict[tuple[str, str, str, str], frozenset[int] | None] = {}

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
    def _frame_actors(self) -> _FrameActors:
        """Everything that can lead a car, with positions, headings and half sizes, read once per frame."""
        if self._frame is None:
            self._frame = _FrameActors.take(
                [o for o in self.vehicles + self.objects if getattr(o, "collidable", True)]
            )
        return self._frame

    def _floats_of(self, lane) -> _LaneFloats | None:
        if lane not in self._lane_floats:
            self._lane_floats[lane] = _LaneFloats.of(lane)
        return self._lane_floats[lane]

    def lane_coordinates(self, lane, position) -> tuple[float, float]:
        """``lane.local_coordinates(position)`` in float arithmetic (straight and circular lanes; others
        through highway-env): the town's own rules call it several times per car and step."""
        g = self._floats_of(lane)
        if g is None:
            s, lat = lane.local_coordinates(position)
            return float(s), float(lat)
        s, lat, _ = g.lane_frame(float(position[0]), float(position[1]))
        return s, lat

    def after_end(self, lane, position) -> tuple[bool, float, float]:
        """(``lane.after_end(position)``, and the position's ``lane_coordinates`` on the lane).

        The test is decided on the float coordinates, which differ from upstream's numpy ones by a few units
        in the last place (``np.dot`` may fuse a multiply-add, ``np.arctan2`` may round otherwise); only
        where that could tip it (within :data:`AFTER_END_SLACK` of the end, or an arc's point near the
        angle's branch cut) does upstream's own test decide. So the answer is always upstream's.
        """
        g = self._floats_of(lane)
        if g is None:  # the coordinates are upstream's own: its test on them
            s, lat = self.lane_coordinates(lane, position)
            return bool(lane.after_end(position, s)), s, lat
        x, y = float(position[0]), float(position[1])
        s, lat, _ = g.lane_frame(x, y)
        end = lane.length - lane.VEHICLE_LENGTH / 2
        if abs(s - end) <= g.slack(x, y) or g.near_branch_cut(s):
            return bool(lane.after_end(position)), s, lat
        return s > end, s, lat

    def leader(self, vehicle, lane, s_from: float) -> tuple[Any, float]:
        """The nearest actor ahead of ``s_from`` on ``lane`` whose footprint overlaps the follower's corridor.

        Unlike highway-env's ``neighbour_vehicles`` (anything within a lane width + 1 m of the centre line),
        an actor counts only if its lateral extent comes within LEADER_CLEARANCE of the follower's half
        width: cars meeting on a narrow street, or an ego nudging past an obstacle, do not stop each other.
        Returns (actor, its longitudinal position on ``lane``) or (None, inf); of actors at the same
        position, the first in the road's order.

        Only the actors inside a box around the lane's corridor are examined (every qualifying actor is
        inside it: the corridor is at most half the follower's width + the largest half length + half width
        in the frame + the clearance wide), each in plain float arithmetic; the road's ~35 actors are too
        few for numpy's per-call cost to pay.
        """
        frame = self._frame_actors()
        if not frame.objects:
            return None, math.inf
        s_end = lane.length + vehicle.LENGTH / 2
        reach = vehicle.WIDTH / 2 + frame.max_extent + LEADER_CLEARANCE + BOX_MARGIN
        g = self._floats_of(lane)
        box = None if g is None else g.corridor_box(s_from, s_end, reach)
        if box is None:
            candidates: Any = range(len(frame.objects))
        else:
            candidates = frame.inside(*box)
        best, best_s = None, math.inf
        for k in candidates:
            o = frame.objects[k]
            if o is vehicle:
                continue
            x, y = frame.positions[k]
            s, lat, lane_heading = _lane_frame(lane, x, y) if g is None else g.lane_frame(x, y)
            if not s_from <= s < s_end or s >= best_s:
                continue
            rel = frame.headings[k] - lane_heading
            lateral_extent = (
                abs(math.sin(rel)) * frame.half_lengths[k] + abs(math.cos(rel)) * frame.half_widths[k]
            )
            if abs(lat) <= vehicle.WIDTH / 2 + lateral_extent + LEADER_CLEARANCE:
                best, best_s = o, s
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
                dist = lane.length - self.lane_coordinates(lane, v.position)[0]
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


@dataclass(frozen=True)
class _FrameActors:
    """The actors that can lead a car in one frame, as plain floats."""

    objects: list[Any]
    positions: list[tuple[float, float]]
    headings: list[float]
    half_lengths: list[float]
    half_widths: list[float]
    max_extent: float  # [m] the largest half length + half width: no footprint reaches farther sideways
    by_x: list[int]  # indices of the actors with a finite position, in order of x
    xs: list[float]  # their x, sorted

    @classmethod
    def take(cls, objects: list[Any]) -> _FrameActors:
        half_lengths = [float(o.LENGTH) / 2 for o in objects]
        half_widths = [float(o.WIDTH) / 2 for o in objects]
        positions = [(float(o.position[0]), float(o.position[1])) for o in objects]
        by_x = sorted(
            (k for k, (x, y) in enumerate(positions) if math.isfinite(x) and math.isfinite(y)),
            key=lambda k: positions[k][0],
        )
        return cls(
            objects=objects,
            positions=positions,
            headings=[float(o.heading) for o in objects],
            half_lengths=half_lengths,
            half_widths=half_widths,
            max_extent=max((a + b for a, b in zip(half_lengths, half_widths, strict=True)), default=0.0),
            by_x=by_x,
            xs=[positions[k][0] for k in by_x],
        )

    def inside(self, x0: float, y0: float, x1: float, y1: float) -> list[int]:
        """Indices of the actors inside the box, in the road's order (an actor off the map is never)."""
        lo, hi = bisect.bisect_left(self.xs, x0), bisect.bisect_right(self.xs, x1)
        return sorted(k for k in self.by_x[lo:hi] if y0 <= self.positions[k][1] <= y1)


@dataclass(frozen=True)
class _LaneFloats:
    """A straight or circular lane's geometry as Python floats (numpy scalars cost ~10x per operation), for
    the car-following queries: highway-env's ``local_coordinates`` and ``heading_at`` in float arithmetic."""

    straight: bool
    a: tuple[float, float]  # straight: start; circular: centre
    d: tuple[float, float]  # straight: direction (unit)
    lat: tuple[float, float]  # straight: lateral direction (unit)
    heading: float  # straight: the lane's heading
    radius: float  # circular
    start_phase: float  # circular
    direction: float  # circular: +1 or -1

    @classmethod
    def of(cls, lane) -> _LaneFloats | None:
        """The floats of a StraightLane or CircularLane (not subclasses: SineLane has its own geometry)."""
        if type(lane) is StraightLane:
            return cls(
                True,
                (float(lane.start[0]), float(lane.start[1])),
                (float(lane.direction[0]), float(lane.direction[1])),
                (float(lane.direction_lateral[0]), float(lane.direction_lateral[1])),
                float(lane.heading),
                0.0,
                0.0,
                0.0,
            )
        if type(lane) is CircularLane:
            return cls(
                False,
                (float(lane.center[0]), float(lane.center[1])),
                (0.0, 0.0),
                (0.0, 0.0),
                0.0,
                float(lane.radius),
                float(lane.start_phase),
                float(lane.direction),
            )
        return None

    def corridor_box(self, s_from: float, s_end: float, reach: float) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1): a world box holding every point within ``reach`` of the centre line between
        ``s_from`` and ``s_end`` (for an arc, of the whole circle: arcs are short, the box is small)."""
        if not self.straight:
            r = self.radius + reach
            return self.a[0] - r, self.a[1] - r, self.a[0] + r, self.a[1] + r
        xa, xb = self.a[0] + self.d[0] * s_from, self.a[0] + self.d[0] * s_end
        ya, yb = self.a[1] + self.d[1] * s_from, self.a[1] + self.d[1] * s_end
        wx, wy = abs(self.lat[0]) * reach, abs(self.lat[1]) * reach
        return min(xa, xb) - wx, min(ya, yb) - wy, max(xa, xb) + wx, max(ya, yb) + wy

    def slack(self, x: float, y: float) -> float:
        """[m] a bound, with a wide margin, on how far :meth:`lane_frame`'s longitudinal coordinate can lie
        from highway-env's numpy one (away from an arc's branch cut): both subtract the same floats, then
        round a two-term sum (straight) or an arctangent (arc) differently by a few ulps."""
        ex, ey = abs(x - self.a[0]), abs(y - self.a[1])
        if self.straight:
            return AFTER_END_SLACK * (1.0 + ex + ey)
        return AFTER_END_SLACK * (1.0 + ex + ey + self.radius * (1.0 + abs(self.start_phase)))

    def near_branch_cut(self, s: float) -> bool:
        """Whether an arc's point at :meth:`lane_frame`'s longitudinal ``s`` has its angle from the start
        phase (``s / radius`` up to sign, wrapped into [-π, π)) within rounding of ±π, where the wrapped
        angle, and so the longitudinal coordinate, can land on either branch."""
        return not self.straight and abs(s) / self.radius > math.pi - BRANCH_CUT_SLACK

    def lane_frame(self, x: float, y: float) -> tuple[float, float, float]:
        """(longitudinal, lateral, heading of the lane there) of the point (x, y)."""
        ex, ey = x - self.a[0], y - self.a[1]
        if self.straight:
            return ex * self.d[0] + ey * self.d[1], ex * self.lat[0] + ey * self.lat[1], self.heading
        phi = math.atan2(ey, ex)
        phi = self.start_phase + ((phi - self.start_phase + math.pi) % (2 * math.pi) - math.pi)
        s = self.direction * (phi - self.start_phase) * self.radius
        heading = self.direction * s / self.radius + self.start_phase + math.pi / 2 * self.direction
        return s, self.direction * (self.radius - math.hypot(ex, ey)), heading


def _lane_frame(lane, x: float, y: float) -> tuple[float, float, float]:
    """``_LaneFloats.lane_frame`` for a lane of another shape, through highway-env's own methods."""
    s, lat = (float(v) for v in lane.local_coordinates(np.array([x, y])))
    return s, lat, float(lane.heading_at(s))


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-9), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


__all__ = ["ActorKind", "PedestrianPlanner", "TownRoad"]
