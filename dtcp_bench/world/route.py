"""A planned route through a town: its edges, lanes, dense centre line, keypoints and per-point commands."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from dtcp_bench.errors import RouteError, did_you_mean
from dtcp_bench.types import EdgeKey, LaneIndex, RoadOption, Weather
from dtcp_bench.world.scenarios import ScenarioSpec
from dtcp_bench.world.town_layout import DIRECTIONS, turn_between
from dtcp_bench.world.town_model import Town

DENSE_HOP = 1.0  # [m] spacing of the dense route (the leaderboard's hop resolution)
KEYPOINT_SPACING = 30.0  # [m] at most between keypoints (target points)
COMMAND_LEAD = 15.0  # [m] before a junction the command switches from LANEFOLLOW to the turn


class RouteRequest(BaseModel):
    """What a route is, as a user writes it (a route suite entry, or ``reset(options={"route": ...})``).

    The path is given by exactly one of: ``start`` (a road edge) with ``turns`` at successive junctions,
    ``edges`` (every edge, in order), or ``waypoints`` (world points on the road, joined by shortest paths).
    None of them: a random route in the town, drawn from the episode seed. Densities left out take the
    environment config's values.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str | None = None
    town: str | None = None
    start: tuple[str, str] | None = None
    turns: list[Literal["left", "right", "straight"]] = Field(default_factory=list)
    edges: list[tuple[str, str]] | None = None
    waypoints: list[tuple[float, float]] | None = None
    weather: Weather | None = None
    vehicles: int | None = Field(None, ge=0, le=200)  # background cars []
    cyclists: int | None = Field(None, ge=0, le=50)  # []
    pedestrians: int | None = Field(None, ge=0, le=200)  # []
    scenarios: list[ScenarioSpec] = Field(default_factory=list)
    start_offset: float | None = Field(None, ge=0)  # [m] into the first edge

    @model_validator(mode="after")
    def _one_path(self) -> RouteRequest:
        given = [k for k in ("start", "edges", "waypoints") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"give one of start/edges/waypoints, not {given}")
        if self.turns and self.start is None:
            raise ValueError("turns need a start edge")
        return self


def parse_route_request(raw: dict, file: str | None = None, key_prefix: str = "route") -> RouteRequest:
    """Validate a route dict; errors name the file, the key, what was expected and what came."""
    try:
        return RouteRequest.model_validate(raw)
    except ValidationError as exc:
        from dtcp_bench.world.scenarios import SCENARIO_KINDS

        err = exc.errors()[0]
        # drop pydantic's discriminator tag from the path: scenarios.0.cut_in.speed -> scenarios.0.speed
        parts = [str(p) for p in err["loc"]]
        tag = next((p for p in parts if p in SCENARIO_KINDS), None)
        parts = [p for p in parts if p != tag]
        loc = ".".join(parts)
        key = f"{key_prefix}.{loc}" if loc else key_prefix
        expected = err["msg"]
        hint = ""
        if err["type"] == "extra_forbidden":
            fields = SCENARIO_KINDS[tag].model_fields if tag else RouteRequest.model_fields
            expected = "a known key"
            hint = did_you_mean(parts[-1], fields) + f" Known keys: {sorted(fields)}."
        elif err["type"] == "union_tag_invalid":
            hint = did_you_mean(str(err.get("input", {}).get("kind", "")), SCENARIO_KINDS) + (
                f" Known scenarios: {sorted(SCENARIO_KINDS)}."
            )
        raise RouteError(file, key, expected, err.get("input"), hint) from None


def edges_for_request(
    town: Town,
    request: RouteRequest,
    rng: np.random.Generator,
    length_range: tuple[float, float],
    file: str | None = None,
    key_prefix: str = "route",
) -> list[EdgeKey]:
    """The edge sequence a request asks for, checked against the town."""
    try:
        if request.edges is not None:
            edges = [tuple(e) for e in request.edges]
            for k, e in enumerate(edges):
                if e not in town.edges:
                    raise RouteError(
                        file, f"{key_prefix}.edges.{k}", f"an edge of town {town.name!r}", list(e)
                    )
            return edges  # type: ignore[return-value]
        if request.start is not None:
            if tuple(request.start) not in town.edges:
                roads = [list(k) for k in town.road_edges()]
                raise RouteError(
                    file,
                    f"{key_prefix}.start",
                    f"a road edge of town {town.name!r}",
                    list(request.start),
                    did_you_mean(str(list(request.start)), [str(r) for r in roads]),
                )
            return town.route_from_turns(tuple(request.start), list(request.turns))  # type: ignore[arg-type]
        if request.waypoints is not None:
            return town.route_from_waypoints(list(request.waypoints))
    except ValueError as exc:
        raise RouteError(file, key_prefix, "a drivable route", str(exc)) from None
    lo, hi = length_range
    return random_route(town, rng, lo, hi)


@dataclass(frozen=True)
class PlannedRoute:
    town: str
    edges: tuple[EdgeKey, ...]
    lanes: tuple[LaneIndex, ...]  # the lane followed on each edge
    points: np.ndarray  # (N, 2) dense centre line, 1 m apart
    headings: np.ndarray  # (N,) lane heading at each dense point [rad]
    cumulative: np.ndarray  # (N,) distance along the route [m]
    commands: np.ndarray  # (N,) RoadOption value at each dense point
    keypoints: np.ndarray  # (K, 2) sparse keypoints (ends of edges, at most KEYPOINT_SPACING apart)
    keypoint_s: np.ndarray  # (K,) their distance along the route [m]
    start_s: float  # [m] offset of the ego's start on the first lane
    edge_index: np.ndarray  # (N,) index into ``edges`` of the edge each dense point lies on

    @property
    def length(self) -> float:
        return float(self.cumulative[-1])

    def index_at(self, s: float) -> int:
        """Index of the dense point at ``s`` metres along the route (clipped to the route)."""
        return int(np.clip(np.searchsorted(self.cumulative, s), 0, len(self.cumulative) - 1))

    def edge_start_s(self, edge_idx: int) -> float:
        """Distance along the route [m] where edge ``edge_idx`` begins (0 for the first edge)."""
        hits = np.flatnonzero(self.edge_index == edge_idx)
        return float(self.cumulative[hits[0]]) if len(hits) else float(self.cumulative[-1])

    @property
    def keypoint_length(self) -> float:
        """Sum of straight-line distances between keypoints (the leaderboard's per-km denominator)."""
        return float(np.sum(np.linalg.norm(np.diff(self.keypoints, axis=0), axis=1)))


def _choose_lanes(town: Town, edges: list[EdgeKey], first_lane: int | None) -> list[LaneIndex]:
    net = town.network
    lanes: list[LaneIndex] = []
    for k, (a, b) in enumerate(edges):
        n = len(net.graph[a][b])  # type: ignore[attr-defined]
        if k == 0:
            lane_id = (n - 1) if first_lane is None else min(first_lane, n - 1)
        else:
            prev_end = net.get_lane(lanes[-1]).position(net.get_lane(lanes[-1]).length, 0.0)  # type: ignore[attr-defined]
            lane_id = int(
                np.argmin(
                    [
                        np.linalg.norm(net.graph[a][b][i].position(0.0, 0.0) - prev_end)  # type: ignore[attr-defined]
                        for i in range(n)
                    ]
                )
            )
        lanes.append((a, b, lane_id))
    # a turn connector starts from one lane only: make the road before it use that lane (no last-second jump)
    for k in range(len(lanes) - 1, 0, -1):
        a, b, _ = lanes[k]
        start = net.get_lane(lanes[k]).position(0.0, 0.0)  # type: ignore[attr-defined]
        pa, pb, _ = lanes[k - 1]
        n = len(net.graph[pa][pb])  # type: ignore[attr-defined]
        ends = [net.graph[pa][pb][i].position(net.graph[pa][pb][i].length, 0.0) for i in range(n)]  # type: ignore[attr-defined]
        lanes[k - 1] = (pa, pb, int(np.argmin([np.linalg.norm(e - start) for e in ends])))
    return lanes


def plan_route(
    town: Town, edges: list[EdgeKey], start_s: float = 5.0, first_lane: int | None = None
) -> PlannedRoute:
    """Build the dense route for ``edges``, starting ``start_s`` metres into the first edge."""
    if not edges:
        raise ValueError("a route needs at least one edge")
    lanes = _choose_lanes(town, list(edges), first_lane)
    net = town.network
    pts: list[np.ndarray] = []
    heads: list[float] = []
    cmds: list[int] = []
    edge_of_point: list[int] = []
    edge_options = _edge_options(town, list(edges))
    for k, index in enumerate(lanes):
        lane = net.get_lane(index)  # type: ignore[attr-defined]
        s0 = start_s if k == 0 else 0.0
        n = max(1, math.floor((lane.length - s0) / DENSE_HOP))
        for s in (
            np.linspace(s0, lane.length, n + 1)[:-1]
            if k < len(lanes) - 1
            else np.linspace(s0, lane.length, n + 1)
        ):
            pts.append(lane.position(float(s), 0.0))
            heads.append(float(lane.heading_at(float(s))))
            cmds.append(int(edge_options[k]))
            edge_of_point.append(k)
    points = np.array(pts)
    cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    edge_commands = np.array(cmds)
    commands = edge_commands.copy()
    # the command of a junction is given COMMAND_LEAD metres before it
    for i in range(len(commands)):
        if edge_commands[i] == RoadOption.LANEFOLLOW:
            j = np.searchsorted(cumulative, cumulative[i] + COMMAND_LEAD)
            ahead = edge_commands[i : min(j, len(commands))]
            turns = ahead[ahead != RoadOption.LANEFOLLOW]
            if len(turns) and edge_options[edge_of_point[i]] == RoadOption.LANEFOLLOW:
                commands[i] = turns[0]
    # keypoints: every edge end, subdivided to at most KEYPOINT_SPACING
    key_idx = [0]
    for i in range(1, len(points)):
        if (
            edge_of_point[i] != edge_of_point[i - 1]
            or cumulative[i] - cumulative[key_idx[-1]] >= KEYPOINT_SPACING
        ):
            key_idx.append(i)
    if key_idx[-1] != len(points) - 1:
        key_idx.append(len(points) - 1)
    return PlannedRoute(
        town=town.name,
        edges=tuple(edges),
        lanes=tuple(lanes),
        points=points,
        headings=np.array(heads),
        cumulative=cumulative,
        commands=commands,
        keypoints=points[key_idx],
        keypoint_s=cumulative[key_idx],
        start_s=start_s,
        edge_index=np.array(edge_of_point),
    )


def _edge_options(town: Town, edges: list[EdgeKey]) -> list[RoadOption]:
    """The command on each edge: the turn on connectors, the roundabout's turn on its entry/ring/exit
    edges."""
    options: list[RoadOption] = []
    for k, key in enumerate(edges):
        info = town.edges[key]
        if info.kind == "connector":
            options.append(info.turn)
        elif info.kind in ("entry", "ring", "exit"):
            entry = next((edges[i] for i in range(k, -1, -1) if town.edges[edges[i]].kind == "entry"), None)
            exit_ = next(
                (edges[i] for i in range(k, len(edges)) if town.edges[edges[i]].kind == "exit"), None
            )
            if entry is None or exit_ is None:
                options.append(RoadOption.LANEFOLLOW)
                continue
            arm_in = town.edges[entry].arm_in or "E"
            arm_out = town.edges[exit_].arm_out or "E"
            options.append(turn_between(-DIRECTIONS[arm_in], DIRECTIONS[arm_out]))
        else:
            options.append(RoadOption.LANEFOLLOW)
    return options


def random_route(
    town: Town,
    rng: np.random.Generator,
    min_length: float = 300.0,
    max_length: float = 900.0,
    max_tries: int = 50,
) -> list[EdgeKey]:
    """A random route of road/junction edges, starting on a road edge that is not a terminal sink."""
    roads = sorted(town.road_edges())
    best: list[EdgeKey] = []
    for _ in range(max_tries):
        start = roads[int(rng.integers(len(roads)))]
        route = [start]
        length = town.edges[start].length
        while length < max_length:
            options = town.turn_options(route[-1][1])
            if not options:
                break
            keys = sorted(options, key=int)
            seq = options[keys[int(rng.integers(len(keys)))]]
            route.extend(seq)
            length += sum(town.edges[e].length for e in seq)
        if length >= min_length:
            return route
        if length > sum(town.edges[e].length for e in best):
            best = route
    return best
