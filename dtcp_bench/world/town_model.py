"""The built town: the highway-env network plus what highway-env has no notion of (junctions, approaches and
their stop lines, crosswalks, sidewalks, which turn each edge is), and routing over it."""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from dtcp_bench.errors import UnknownNameError
from dtcp_bench.types import EdgeKey, JunctionKind, LaneIndex, RoadOption
from dtcp_bench.world.town_layout import DIRECTIONS, turn_between
from dtcp_bench.world.town_schema import SignalTiming, TownSpec

if TYPE_CHECKING:
    from highway_env.road.lane import AbstractLane

    from dtcp_bench.world.network import TownNetwork


@dataclass(frozen=True)
class EdgeInfo:
    """What one highway-env edge (from-node, to-node) is in town terms."""

    key: EdgeKey
    kind: Literal["road", "connector", "ring", "entry", "exit"]
    junction: str | None  # the junction a connector/ring/entry/exit belongs to
    turn: RoadOption  # LEFT/RIGHT/STRAIGHT for connectors, LANEFOLLOW elsewhere
    length: float  # [m] of lane 0
    speed_limit: float  # [m/s]
    road: int | None = None  # index into TownSpec.roads for "road" edges
    arm_in: str | None = None  # connectors/entries: the arm the edge comes from
    arm_out: str | None = None  # connectors/exits: the arm the edge leaves by


@dataclass(frozen=True)
class Approach:
    """An incoming road at a controlled junction: where its stop line is and which signal group controls
    it."""

    junction: str
    arm: str
    edge: EdgeKey  # the incoming road edge
    stop_s: float  # [m] longitudinal position of the stop line on every lane of the edge
    stop_line: tuple[tuple[float, float], tuple[float, float]]  # world segment across the incoming lanes
    signal_group: int  # 0 for N/S arms, 1 for E/W arms (signalised junctions)
    kind: JunctionKind


@dataclass(frozen=True)
class Crosswalk:
    """A zebra crossing across a road just outside a junction box, with its walking line."""

    junction: str
    arm: str
    polygon: np.ndarray  # (4, 2) world corners
    start: np.ndarray  # (2,) one kerb end of the walking line
    end: np.ndarray  # (2,) the other kerb end
    road_edges: tuple[EdgeKey, ...]  # the two road edges it lies on


@dataclass(frozen=True)
class SidewalkStrip:
    """A sidewalk along one side of a road, with its walking centre line."""

    polygon: np.ndarray  # (4, 2)
    start: np.ndarray  # (2,) centre line, at the first junction
    end: np.ndarray  # (2,)
    road: int  # index into TownSpec.roads
    crosswalk_at_start: int | None = None  # index into Town.crosswalks
    crosswalk_at_end: int | None = None


@dataclass
class Junction:
    """A built junction: its box, its arms and (filled in by the builder) its connectors."""

    id: str
    kind: JunctionKind
    center: np.ndarray
    size: float  # [m] half-size of the box, or the arm start distance for roundabouts
    arms: dict[str, int]  # direction -> road index
    signal: SignalTiming
    ring_radius: float = 0.0
    ring_lanes: int = 0
    connectors: dict[EdgeKey, RoadOption] = field(default_factory=dict)

    @property
    def box(self) -> np.ndarray:
        """(4, 2) corners of the junction's drivable square (roundabouts: the square around the ring)."""
        c, s = self.center, self.size
        return np.array(
            [c + np.array([-s, -s]), c + np.array([s, -s]), c + np.array([s, s]), c + np.array([-s, s])]
        )


@dataclass
class Town:
    """A built town: the highway-env network plus everything about it that highway-env has no notion
    of."""

    spec: TownSpec
    path: Path | None
    network: TownNetwork  # a highway_env RoadNetwork (imported lazily)
    junctions: dict[str, Junction]
    edges: dict[EdgeKey, EdgeInfo]
    approaches: list[Approach]
    crosswalks: list[Crosswalk]
    sidewalks: list[SidewalkStrip]
    road_polygons: list[np.ndarray]  # drivable rectangles of the roads
    lane_width: float

    @property
    def name(self) -> str:
        return self.spec.name

    @cached_property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of everything drawn, with a margin [m]."""
        pts = [p for poly in self.road_polygons for p in poly]
        pts += [p for sw in self.sidewalks for p in sw.polygon]
        for j in self.junctions.values():
            r = j.size + self.spec.sidewalk_width
            pts += [j.center - r, j.center + r]
        arr = np.array(pts)
        lo, hi = arr.min(axis=0) - 10.0, arr.max(axis=0) + 10.0
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @cached_property
    def road_length_m(self) -> float:
        """Total centre-line length of roads (both directions counted once) [m]."""
        return float(sum(info.length for info in self.edges.values() if info.kind == "road") / 2.0)

    @cached_property
    def successors(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for a, b in self.edges:
            out.setdefault(a, []).append(b)
        return out

    def lane(self, index: LaneIndex) -> AbstractLane:
        return self.network.get_lane(index)

    def road_edges(self) -> list[EdgeKey]:
        return [k for k, e in self.edges.items() if e.kind == "road"]

    def shortest_path(self, start_node: str, goal_node: str) -> list[str]:
        """Dijkstra over the node graph by lane length (highway-env's own ``shortest_path`` counts hops)."""
        dist = {start_node: 0.0}
        prev: dict[str, str] = {}
        heap = [(0.0, start_node)]
        while heap:
            d, node = heapq.heappop(heap)
            if node == goal_node:
                break
            if d > dist.get(node, math.inf):
                continue
            for nxt in sorted(self.successors.get(node, [])):
                nd = d + self.edges[(node, nxt)].length
                if nd < dist.get(nxt, math.inf):
                    dist[nxt], prev[nxt] = nd, node
                    heapq.heappush(heap, (nd, nxt))
        if goal_node not in dist:
            return []
        path = [goal_node]
        while path[-1] != start_node:
            path.append(prev[path[-1]])
        return path[::-1]

    def nearest_road_edge(self, point: np.ndarray, heading: float | None = None) -> tuple[EdgeKey, float]:
        """The road edge whose lane is nearest ``point`` (heading-aware when given), and that distance [m]."""
        best: tuple[float, EdgeKey] | None = None
        for key in sorted(self.road_edges()):
            for lane in self.network.graph[key[0]][key[1]]:
                s, lat = lane.local_coordinates(point)
                d = abs(lat) + max(s - lane.length, 0.0) + max(-s, 0.0)
                score = d
                if heading is not None:
                    score += 3.0 * abs((lane.heading_at(s) - heading + math.pi) % (2 * math.pi) - math.pi)
                if best is None or score < best[0]:
                    best = (score, key)
                    best_d = d
        assert best is not None
        return best[1], float(best_d)

    def route_from_waypoints(self, waypoints: list[tuple[float, float]]) -> list[EdgeKey]:
        """Edges of the shortest route (by metres) through road edges nearest each waypoint, in order.

        Raises ValueError naming the waypoint when one is off the road (farther than a lane width from any
        driving lane).
        """
        pts = [np.asarray(p, dtype=float) for p in waypoints]
        if len(pts) < 2:
            raise ValueError("a waypoint route needs at least two waypoints")
        edges: list[EdgeKey] = []
        for k, p in enumerate(pts):
            toward = pts[k + 1] - p if k + 1 < len(pts) else p - pts[k - 1]
            heading = math.atan2(toward[1], toward[0])
            key, dist = self.nearest_road_edge(p, heading)
            if dist > self.lane_width:
                raise ValueError(
                    f"waypoints[{k}] = ({p[0]:.1f}, {p[1]:.1f}) is off the road: {dist:.1f} m from the "
                    f"nearest driving lane (at most {self.lane_width:.1f} m allowed)"
                )
            if not edges:
                edges.append(key)
                continue
            if key == edges[-1]:
                continue
            nodes = self.shortest_path(edges[-1][1], key[0])
            if not nodes:
                raise ValueError(f"waypoints[{k}]: no route from {edges[-1]} to {key}")
            edges.extend(itertools.pairwise(nodes))
            edges.append(key)
        return edges

    def route_from_turns(self, start: EdgeKey, turns: list[str]) -> list[EdgeKey]:
        """Edges of the route that starts on road ``start`` and takes ``turns`` at successive junctions.

        ``turns`` holds "left", "right" or "straight" per junction; at a roundabout "straight" is the exit
        most nearly opposite the entry. The route ends on the road after the last junction.
        """
        if start not in self.edges or self.edges[start].kind != "road":
            raise UnknownNameError("road edge", str(start), [str(k) for k in self.road_edges()])
        route = [start]
        for k, turn in enumerate(turns):
            option = {
                "left": RoadOption.LEFT,
                "right": RoadOption.RIGHT,
                "straight": RoadOption.STRAIGHT,
            }.get(turn)
            if option is None:
                raise UnknownNameError("turn", turn, ["left", "right", "straight"], where=f"turns[{k}]")
            node = route[-1][1]
            options = self.turn_options(node)
            if option not in options:
                possible = sorted(o.name.lower() for o in options)
                raise ValueError(f"turns[{k}]: no {turn} turn at node {node!r}; possible: {possible}")
            route.extend(options[option])
        return route

    def turn_options(self, node: str) -> dict[RoadOption, list[EdgeKey]]:
        """For a node where a road ends, the edge sequences through the junction for each possible turn."""
        result: dict[RoadOption, list[EdgeKey]] = {}
        for nxt in self.successors.get(node, []):
            info = self.edges[(node, nxt)]
            if info.kind == "connector":
                after = [(nxt, n2) for n2 in self.successors.get(nxt, [])]
                result[info.turn] = [(node, nxt), *after[:1]]
            elif info.kind == "entry":
                for option, seq in self._roundabout_exits(node, nxt).items():
                    result[option] = seq
        return result

    def _roundabout_exits(self, entry_from: str, ring_node: str) -> dict[RoadOption, list[EdgeKey]]:
        info = self.edges[(entry_from, ring_node)]
        junction = self.junctions[info.junction or ""]
        arm_in = info.arm_in or ""
        travel_in = -DIRECTIONS[arm_in]
        seq: list[EdgeKey] = [(entry_from, ring_node)]
        node = ring_node
        exits: dict[RoadOption, list[EdgeKey]] = {}
        for _ in range(4 * len(junction.arms) + 2):
            nexts = self.successors.get(node, [])
            ring_next = [n for n in nexts if self.edges[(node, n)].kind == "ring"]
            exit_next = [n for n in nexts if self.edges[(node, n)].kind == "exit"]
            for n in exit_next:
                e = self.edges[(node, n)]
                if e.arm_out == arm_in:
                    continue  # no U-turns
                out_dir = DIRECTIONS[e.arm_out or "E"]
                option = turn_between(travel_in, out_dir)
                road_after = [(n, n2) for n2 in self.successors.get(n, [])]
                exits.setdefault(option, [*seq, (node, n), *road_after[:1]])
            if not ring_next:
                break
            seq = [*seq, (node, ring_next[0])]
            node = ring_next[0]
            if node == ring_node:
                break
        return exits

    def edge_option(self, key: EdgeKey) -> RoadOption:
        return self.edges[key].turn


@dataclass(frozen=True)
class ApproachLine:
    """An approach's stop line as the scoring monitors take it: id ``junction:arm``, ends, direction."""

    id: str
    p0: tuple[float, float]
    p1: tuple[float, float]
    forward: tuple[float, float]
    approach_index: int


def approach_lines(town: Town) -> tuple[list[ApproachLine], list[ApproachLine]]:
    """(signalised, stop) approaches of a town as stop lines with their incoming lane's forward direction."""
    lights: list[ApproachLine] = []
    stops: list[ApproachLine] = []
    for i, a in enumerate(town.approaches):
        lane = town.network.get_lane((a.edge[0], a.edge[1], 0))
        h = float(lane.heading_at(float(a.stop_s)))
        (x0, y0), (x1, y1) = a.stop_line
        line = ApproachLine(
            id=f"{a.junction}:{a.arm}",
            p0=(float(x0), float(y0)),
            p1=(float(x1), float(y1)),
            forward=(math.cos(h), math.sin(h)),
            approach_index=i,
        )
        if a.kind == JunctionKind.SIGNALISED:
            lights.append(line)
        elif a.kind == JunctionKind.STOP:
            stops.append(line)
    return lights, stops
