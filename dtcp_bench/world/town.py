"""Towns as data: the TOML schema, its validation and the builder that turns a town into a highway-env
network.

A town is a graph of junctions (signalised, stop-controlled, uncontrolled, roundabout, or a terminal at the
town's edge) joined by straight, axis-aligned roads with a number of lanes per direction. The builder lays out
lanes for right-hand traffic, connects every incoming lane to the outgoing roads through each junction
(straight, left and right turns as circular arcs; roundabouts as a ring with tangent entry and exit arcs), and
records the geometry the rest of the world needs: stop lines, crosswalks, sidewalks, drivable areas and which
turn each connector is.

Coordinates follow highway-env: x to the east, y *down* the screen ("south"), headings ``atan2(dy, dx)``.
A vehicle's right-hand side is its heading rotated by +90°, which is also highway-env's positive lateral
offset.
"""

from __future__ import annotations

import heapq
import itertools
import math
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dtcp_bench.errors import TownError, UnknownNameError, did_you_mean
from dtcp_bench.types import EdgeKey, JunctionKind, LaneIndex, RoadOption

if TYPE_CHECKING:
    from highway_env.road.lane import AbstractLane

    from dtcp_bench.world.network import TownNetwork

TOWNS_DIR = Path(__file__).resolve().parents[2] / "routes" / "towns"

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
    for name, d in DIRECTIONS.items():
        if np.allclose(u, d):
            return name
    raise ValueError(f"not an axis direction: {u}")


# ------------------------------------------------------------------------------------------------------------
# Schema (pydantic, unknown keys refused)
# ------------------------------------------------------------------------------------------------------------


class SignalTiming(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    green: float = Field(default=12.0, gt=0)  # [s] per phase
    yellow: float = Field(default=3.0, gt=0)  # [s]
    all_red: float = Field(default=1.5, ge=0)  # [s] clearance between phases


class JunctionSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str = Field(min_length=1)
    kind: JunctionKind
    x: float  # [m]
    y: float  # [m]
    size: float | None = Field(None, gt=0)  # [m] half-size of the junction box; default from the widest arm
    ring_radius: float = Field(14.0, gt=4)  # [m] roundabouts: centre line of the inner ring lane
    ring_lanes: int = Field(1, ge=1, le=3)  # roundabouts
    signal: SignalTiming = Field(default_factory=SignalTiming)  # signalised junctions


class RoadSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    from_: str = Field(alias="from", min_length=1)
    to: str = Field(min_length=1)
    lanes: int = Field(1, gt=0, le=4)  # per direction
    speed_limit: float | None = Field(None, gt=0, le=40)  # [m/s]
    sidewalk: bool = True
    crosswalks: bool = True  # at the ends that meet a signalised, stop or uncontrolled junction


class TownSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    description: str = ""
    split: Literal["train", "heldout"]
    lane_width: float = Field(3.5, gt=2, le=5)  # [m]
    sidewalk_width: float = Field(2.5, gt=0, le=6)  # [m]
    default_speed_limit: float = Field(11.1, gt=0, le=40)  # [m/s] (40 km/h)
    junctions: list[JunctionSpec] = Field(min_length=2)
    roads: list[RoadSpec] = Field(min_length=1)


# ------------------------------------------------------------------------------------------------------------
# Built town
# ------------------------------------------------------------------------------------------------------------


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


def turn_between(travel_in: np.ndarray, travel_out: np.ndarray) -> RoadOption:
    """LEFT/RIGHT/STRAIGHT from an entry heading vector to an exit heading vector."""
    cross = travel_in[0] * travel_out[1] - travel_in[1] * travel_out[0]  # >0: clockwise on screen = right
    if abs(cross) < 1e-6:
        return RoadOption.STRAIGHT
    return RoadOption.RIGHT if cross > 0 else RoadOption.LEFT


# ------------------------------------------------------------------------------------------------------------
# Loading and validation
# ------------------------------------------------------------------------------------------------------------


def list_towns(directory: Path = TOWNS_DIR) -> list[str]:
    return sorted(p.stem for p in directory.glob("*.toml"))


def town_path(name: str, directory: Path = TOWNS_DIR) -> Path:
    path = Path(name)
    if path.suffix == ".toml" and path.exists():
        return path
    candidate = directory / f"{name}.toml"
    if not candidate.exists():
        raise UnknownNameError("town", name, list_towns(directory))
    return candidate


_TOWN_CACHE: dict[tuple[str, float], Town] = {}


def load_town(name_or_path: str | Path, directory: Path = TOWNS_DIR) -> Town:
    """Load and build a town by name (``routes/towns/NAME.toml``) or path. Built towns are cached per
    process."""
    path = town_path(str(name_or_path), directory)
    key = (str(path.resolve()), path.stat().st_mtime)
    if key not in _TOWN_CACHE:
        _TOWN_CACHE[key] = build_town(parse_town(path), path)
    return _TOWN_CACHE[key]


def parse_town(path: Path) -> TownSpec:
    try:
        raw = tomllib.loads(Path(path).read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise TownError(path, "<file>", "a UTF-8 text file (TOML)", f"undecodable bytes ({exc})") from None
    except OSError as exc:
        raise TownError(path, "<file>", "a readable TOML file", f"{type(exc).__name__}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise TownError(path, "<file>", "valid TOML", str(exc)) from None
    return parse_town_dict(raw, path)


def parse_town_dict(raw: dict, path: Path | str | None = None) -> TownSpec:
    try:
        spec = TownSpec.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(str(p) for p in err["loc"])
        expected = err["msg"]
        got = err.get("input")
        hint = ""
        if err["type"] == "missing":  # pydantic's input is then the enclosing table, not the key's value
            expected = f"a value for the required key {str(err['loc'][-1])!r}"
            got = "<missing>"
        elif err["type"] == "extra_forbidden":
            expected = "a known key"
            parent_fields = _fields_at(err["loc"])
            hint = did_you_mean(str(err["loc"][-1]), parent_fields)
            if parent_fields:
                hint = (hint + f" Known keys: {sorted(parent_fields)}.").strip()
        elif err["type"] == "enum":
            hint = did_you_mean(str(got), [k.value for k in JunctionKind])
        raise TownError(path, key, expected, got, hint) from None
    validate_town(spec, path)
    return spec


def _fields_at(loc: tuple) -> list[str]:
    model: type[BaseModel] = TownSpec
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        fld = model.model_fields.get(str(part))
        if fld is None:
            return []
        ann = fld.annotation
        inner = getattr(ann, "__args__", (ann,))
        sub = next((a for a in inner if isinstance(a, type) and issubclass(a, BaseModel)), None)
        if sub is None:
            return []
        model = sub
    return [f.alias or n for n, f in model.model_fields.items()]


def _arm_of(a: JunctionSpec, b: JunctionSpec) -> str | None:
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


def validate_town(spec: TownSpec, path: Path | str | None = None) -> None:
    """Graph-level checks pydantic cannot express. Raises TownError naming the key."""
    ids = [j.id for j in spec.junctions]
    seen: set[str] = set()
    for k, jid in enumerate(ids):
        if jid in seen:
            raise TownError(path, f"junctions.{k}.id", "a unique junction id", jid)
        seen.add(jid)
    by_id = {j.id: j for j in spec.junctions}
    arms: dict[str, dict[str, int]] = {j: {} for j in ids}
    for k, road in enumerate(spec.roads):
        for end, name in (("from", road.from_), ("to", road.to)):
            if name not in by_id:
                raise TownError(
                    path,
                    f"roads.{k}.{end}",
                    "the id of a junction in this town",
                    name,
                    "Dangling road." + did_you_mean(name, ids),
                )
        if road.from_ == road.to:
            raise TownError(path, f"roads.{k}.to", "a junction other than 'from'", road.to)
        a, b = by_id[road.from_], by_id[road.to]
        if abs(a.x - b.x) < 1e-6 and abs(a.y - b.y) < 1e-6:
            raise TownError(
                path,
                f"roads.{k}",
                "a road of non-zero length (its two junctions at different places)",
                f"{a.id!r} and {b.id!r} both at ({a.x}, {a.y})",
            )
        arm = _arm_of(a, b)
        if arm is None:
            raise TownError(
                path,
                f"roads.{k}",
                "an axis-aligned road (equal x or equal y at both ends)",
                f"({a.x}, {a.y}) -> ({b.x}, {b.y})",
            )
        back = {"E": "W", "W": "E", "N": "S", "S": "N"}[arm]
        for jid, end_arm in ((road.from_, arm), (road.to, back)):
            if end_arm in arms[jid]:
                other = arms[jid][end_arm]
                raise TownError(
                    path,
                    f"roads.{k}",
                    f"at most one road leaving junction {jid!r} towards {end_arm}",
                    f"roads.{other} and roads.{k} both do",
                )
            arms[jid][end_arm] = k
    for k, j in enumerate(spec.junctions):
        n = len(arms[j.id])
        if j.kind == JunctionKind.TERMINAL and n != 1:
            raise TownError(path, f"junctions.{k}", "a terminal with exactly one road", f"{n} roads")
        if j.kind != JunctionKind.TERMINAL and n < 2:
            raise TownError(path, f"junctions.{k}", "a junction with at least two roads", f"{n} road(s)")
    for k, j in enumerate(spec.junctions):  # before junction_size, which needs the ring clear of every arm
        if j.kind != JunctionKind.ROUNDABOUT:
            continue
        outer = j.ring_radius + (j.ring_lanes - 1) * spec.lane_width
        arm_lanes = {arm: spec.roads[r].lanes for arm, r in arms[j.id].items()}
        clear = outer > max(arm_lanes.values()) * spec.lane_width
        x_k = junction_size(spec, j, list(arm_lanes.values())) if clear else 0.0
        for arm, n in arm_lanes.items():
            o = (n - 0.5) * spec.lane_width
            if x_k == 0.0 or roundabout_entry_radius(x_k, o, outer) < spec.lane_width:
                raise TownError(
                    path,
                    f"junctions.{k}.ring_radius",
                    f"a ring wide enough for the {n}-lane arm {arm} (entry arc radius >= lane width)",
                    j.ring_radius,
                )
    sizes = {
        j.id: junction_size(spec, j, [spec.roads[r].lanes for r in arms[j.id].values()])
        for j in spec.junctions
    }
    for k, road in enumerate(spec.roads):
        a, b = by_id[road.from_], by_id[road.to]
        length = math.hypot(b.x - a.x, b.y - a.y)
        free = length - sizes[a.id] - sizes[b.id] - 2 * (CROSSWALK_WIDTH + STOP_LINE_GAP)
        if free < MIN_ROAD_LENGTH:
            raise TownError(
                path,
                f"roads.{k}",
                f"junctions far enough apart to leave {MIN_ROAD_LENGTH:.0f} m of road between their boxes",
                f"{a.id!r} and {b.id!r} are {length:.1f} m apart (overlapping junctions)",
            )
    for i, a in enumerate(spec.junctions):
        for b in spec.junctions[i + 1 :]:
            gap = max(abs(a.x - b.x), abs(a.y - b.y))
            if gap < sizes[a.id] + sizes[b.id] + 1.0:
                raise TownError(
                    path,
                    f"junctions.{ids.index(b.id)}",
                    f"a junction clear of {a.id!r} (boxes must not overlap)",
                    f"{b.id!r} at ({b.x}, {b.y}), {gap:.1f} m from ({a.x}, {a.y})",
                )


# ------------------------------------------------------------------------------------------------------------
# Builder
# ------------------------------------------------------------------------------------------------------------


def node_in(jid: str, arm: str) -> str:
    """Node where the road arriving at junction ``jid`` on arm ``arm`` ends."""
    return f"{jid}.{arm}.in"


def node_out(jid: str, arm: str) -> str:
    """Node where the road leaving junction ``jid`` by arm ``arm`` starts."""
    return f"{jid}.{arm}.out"


def build_town(spec: TownSpec, path: Path | None = None) -> Town:
    from highway_env.road.lane import CircularLane, LineType, StraightLane

    from dtcp_bench.world.network import TownNetwork

    w = spec.lane_width
    net = TownNetwork()
    by_id = {j.id: j for j in spec.junctions}
    arms: dict[str, dict[str, int]] = {j.id: {} for j in spec.junctions}
    for k, road in enumerate(spec.roads):
        arm = _arm_of(by_id[road.from_], by_id[road.to])
        assert arm is not None
        back = {"E": "W", "W": "E", "N": "S", "S": "N"}[arm]
        arms[road.from_][arm] = k
        arms[road.to][back] = k
    junctions: dict[str, Junction] = {}
    for jspec in spec.junctions:
        lanes = [spec.roads[r].lanes for r in arms[jspec.id].values()]
        junctions[jspec.id] = Junction(
            id=jspec.id,
            kind=jspec.kind,
            center=np.array([jspec.x, jspec.y], dtype=float),
            size=junction_size(spec, jspec, lanes),
            arms=dict(arms[jspec.id]),
            signal=jspec.signal,
            ring_radius=jspec.ring_radius if jspec.kind == "roundabout" else 0.0,
            ring_lanes=jspec.ring_lanes if jspec.kind == "roundabout" else 0,
        )
    edges: dict[EdgeKey, EdgeInfo] = {}
    approaches: list[Approach] = []
    crosswalks: list[Crosswalk] = []
    sidewalks: list[SidewalkStrip] = []
    road_polygons: list[np.ndarray] = []
    continuous, striped, no_line = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE

    def speed_of(road: RoadSpec) -> float:
        return road.speed_limit or spec.default_speed_limit

    # ---- roads: lanes in both directions, sidewalks, crosswalks, stop lines
    for k, road in enumerate(spec.roads):
        ja, jb = junctions[road.from_], junctions[road.to]
        arm_a = next(a for a, r in ja.arms.items() if r == k)
        arm_b = next(a for a, r in jb.arms.items() if r == k)
        u = DIRECTIONS[arm_a]
        n = road.lanes
        half = n * w
        p0 = ja.center + u * ja.size  # road centre line start
        p1 = jb.center - u * jb.size
        length = float(np.linalg.norm(p1 - p0))
        road_polygons.append(
            np.array(
                [
                    p0 - right_of(u) * half,
                    p1 - right_of(u) * half,
                    p1 + right_of(u) * half,
                    p0 + right_of(u) * half,
                ]
            )
        )
        for jfrom, afrom, jto, ato, dvec, start, end in (
            (ja, arm_a, jb, arm_b, u, p0, p1),
            (jb, arm_b, ja, arm_a, -u, p1, p0),
        ):
            key = (node_out(jfrom.id, afrom), node_in(jto.id, ato))
            r = right_of(dvec)
            for i in range(n):
                off = r * (i + 0.5) * w
                line_types = (continuous if i == 0 else striped, continuous if i == n - 1 else no_line)
                net.add_lane(
                    key[0],
                    key[1],
                    StraightLane(
                        start + off, end + off, width=w, line_types=line_types, speed_limit=speed_of(road)
                    ),
                )
            edges[key] = EdgeInfo(key, "road", None, RoadOption.LANEFOLLOW, length, speed_of(road), road=k)
            if jto.kind in (JunctionKind.SIGNALISED, JunctionKind.STOP):
                stop_s = (
                    length - (CROSSWALK_WIDTH + STOP_LINE_GAP) if road.crosswalks else length - STOP_LINE_GAP
                )
                pos = start + dvec * stop_s
                approaches.append(
                    Approach(
                        junction=jto.id,
                        arm=ato,
                        edge=key,
                        stop_s=stop_s,
                        stop_line=(tuple(pos), tuple(pos + r * half)),  # type: ignore[arg-type]
                        signal_group=0 if ato in ("N", "S") else 1,
                        kind=jto.kind,
                    )
                )
        # sidewalks on both sides of the road, along its whole free length
        if road.sidewalk:
            sw = spec.sidewalk_width
            for side in (+1, -1):
                r = right_of(u) * side
                inner, outer = r * half, r * (half + sw)
                poly = np.array([p0 + inner, p1 + inner, p1 + outer, p0 + outer])
                mid = r * (half + sw / 2)
                sidewalks.append(SidewalkStrip(poly, p0 + mid, p1 + mid, road=k))
        # crosswalks at controlled/uncontrolled ends
        if road.crosswalks:
            # walkers wait on the sidewalk's centre line, clear of car following's on-lane margin (1 m)
            kerb = spec.sidewalk_width / 2 if road.sidewalk else 1.5
            for jx, ax, sign in ((ja, arm_a, +1), (jb, arm_b, -1)):
                if jx.kind in (JunctionKind.TERMINAL, JunctionKind.ROUNDABOUT):
                    continue
                base = p0 if sign > 0 else p1
                along = u * sign
                a0, a1 = base, base + along * CROSSWALK_WIDTH
                r = right_of(u)
                poly = np.array([a0 - r * half, a1 - r * half, a1 + r * half, a0 + r * half])
                centre = base + along * CROSSWALK_WIDTH / 2
                fwd = (node_out(ja.id, arm_a), node_in(jb.id, arm_b))
                bwd = (node_out(jb.id, arm_b), node_in(ja.id, arm_a))
                crosswalks.append(
                    Crosswalk(
                        jx.id, ax, poly, centre - r * (half + kerb), centre + r * (half + kerb), (fwd, bwd)
                    )
                )
    # link sidewalks to the crosswalks at their ends
    for idx, swk in enumerate(sidewalks):
        at_start = at_end = None
        for ci, cw in enumerate(crosswalks):
            for endpoint in (cw.start, cw.end):
                if np.linalg.norm(endpoint - swk.start) < CROSSWALK_WIDTH + 1.0:
                    at_start = ci
                if np.linalg.norm(endpoint - swk.end) < CROSSWALK_WIDTH + 1.0:
                    at_end = ci
        sidewalks[idx] = SidewalkStrip(swk.polygon, swk.start, swk.end, swk.road, at_start, at_end)

    # ---- junction connectors
    for j in junctions.values():
        if j.kind == JunctionKind.TERMINAL:
            continue
        if j.kind == JunctionKind.ROUNDABOUT:
            _build_roundabout(spec, j, net, edges)
            continue
        s = j.size
        for a_in, road_in in j.arms.items():
            t = -DIRECTIONS[a_in]  # travel direction entering
            n_in = spec.roads[road_in].lanes
            for a_out, road_out in j.arms.items():
                if a_out == a_in:
                    continue
                b = DIRECTIONS[a_out]
                n_out = spec.roads[road_out].lanes
                option = turn_between(t, b)
                key = (node_in(j.id, a_in), node_out(j.id, a_out))
                limit = min(speed_of(spec.roads[road_in]), speed_of(spec.roads[road_out]))
                if option == RoadOption.STRAIGHT:
                    for i in range(min(n_in, n_out)):
                        o = (i + 0.5) * w
                        start = j.center - t * s + right_of(t) * o
                        end = j.center + b * s + right_of(b) * o
                        net.add_lane(
                            *key,
                            StraightLane(
                                start, end, width=w, line_types=(no_line, no_line), speed_limit=limit
                            ),
                        )
                    length = 2 * s
                else:
                    i = min(n_in, n_out) - 1 if option == RoadOption.RIGHT else 0
                    o = (i + 0.5) * w
                    start = j.center - t * s + right_of(t) * o
                    if option == RoadOption.RIGHT:
                        radius, centre = s - o, start + right_of(t) * (s - o)
                    else:
                        radius, centre = s + o, start - right_of(t) * (s + o)
                    phase0 = math.atan2(*(start - centre)[::-1])
                    clockwise = option == RoadOption.RIGHT
                    phase1 = phase0 + (math.pi / 2 if clockwise else -math.pi / 2)
                    lane = CircularLane(
                        centre,
                        radius,
                        phase0,
                        phase1,
                        clockwise=clockwise,
                        width=w,
                        line_types=(no_line, no_line),
                        speed_limit=min(limit, _turn_speed(radius)),
                    )
                    net.add_lane(*key, lane)
                    length = lane.length
                edges[key] = EdgeInfo(
                    key, "connector", j.id, option, float(length), limit, arm_in=a_in, arm_out=a_out
                )
                j.connectors[key] = option
    town = Town(
        spec=spec,
        path=path,
        network=net,
        junctions=junctions,
        edges=edges,
        approaches=approaches,
        crosswalks=crosswalks,
        sidewalks=sidewalks,
        road_polygons=road_polygons,
        lane_width=w,
    )
    return town


def _turn_speed(radius: float, lateral_acc: float = 2.5) -> float:
    """Comfortable speed through an arc of this radius [m/s] (lateral acceleration in m/s²)."""
    return max(3.0, math.sqrt(lateral_acc * radius))


def _build_roundabout(spec: TownSpec, j: Junction, net: TownNetwork, edges: dict[EdgeKey, EdgeInfo]) -> None:
    """Ring lanes (counter-clockwise on screen, i.e. highway-env ``clockwise=False``) and tangent entry/exit
    arcs."""
    from highway_env.road.lane import CircularLane, LineType

    w = spec.lane_width
    continuous, striped, no_line = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    c = j.center
    outer = j.ring_radius + (j.ring_lanes - 1) * w
    ring_speed = _turn_speed(j.ring_radius)
    # entry/exit arcs join the outer ring lane; every arm uses the offset of its outermost lane
    points: list[tuple[float, str, str]] = []  # (phase, arm, "ent"/"ext")
    for arm, road_idx in j.arms.items():
        d = DIRECTIONS[arm]
        n = spec.roads[road_idx].lanes
        o = (n - 0.5) * w
        x_k = j.size
        r_e = roundabout_entry_radius(x_k, o, outer)
        alpha = math.atan2(o + r_e, x_k)
        theta = ARM_PHASE[arm]
        # entry: the arriving vehicle (heading -d) is on the -right(d)... side, i.e. right_of(-d)
        k_ent = c + d * x_k + right_of(-d) * (o + r_e)
        lane_pt = c + d * x_k + right_of(-d) * o
        tangent = c + (k_ent - c) / np.linalg.norm(k_ent - c) * outer
        ph0 = math.atan2(*(lane_pt - k_ent)[::-1])
        ph1 = math.atan2(*(tangent - k_ent)[::-1])
        sweep = (ph1 - ph0) % (2 * math.pi)
        entry = CircularLane(
            k_ent,
            r_e,
            ph0,
            ph0 + sweep,
            clockwise=True,
            width=w,
            line_types=(no_line, no_line),
            speed_limit=ring_speed,
        )
        ent_node = f"{j.id}.ring.{arm}.ent"
        key = (node_in(j.id, arm), ent_node)
        net.add_lane(*key, entry)
        edges[key] = EdgeInfo(
            key, "entry", j.id, RoadOption.LANEFOLLOW, float(entry.length), ring_speed, arm_in=arm
        )
        # exit: leaves the ring towards +d on the right_of(d) side
        k_ext = c + d * x_k + right_of(d) * (o + r_e)
        lane_pt = c + d * x_k + right_of(d) * o
        tangent = c + (k_ext - c) / np.linalg.norm(k_ext - c) * outer
        ph0 = math.atan2(*(tangent - k_ext)[::-1])
        ph1 = math.atan2(*(lane_pt - k_ext)[::-1])
        sweep = (ph1 - ph0) % (2 * math.pi)
        exit_lane = CircularLane(
            k_ext,
            r_e,
            ph0,
            ph0 + sweep,
            clockwise=True,
            width=w,
            line_types=(no_line, no_line),
            speed_limit=ring_speed,
        )
        ext_node = f"{j.id}.ring.{arm}.ext"
        key = (ext_node, node_out(j.id, arm))
        net.add_lane(*key, exit_lane)
        edges[key] = EdgeInfo(
            key, "exit", j.id, RoadOption.LANEFOLLOW, float(exit_lane.length), ring_speed, arm_out=arm
        )
        points.append((theta - alpha, arm, "ent"))
        points.append((theta + alpha, arm, "ext"))
    # ring: travel with decreasing phase; order the ring nodes by phase, descending, and join consecutive ones
    points.sort(key=lambda p: p[0] % (2 * math.pi), reverse=True)
    for idx, (ph_a, arm_a, kind_a) in enumerate(points):
        ph_b, arm_b, kind_b = points[(idx + 1) % len(points)]
        start = ph_a % (2 * math.pi)
        end = ph_b % (2 * math.pi)
        if end >= start:
            end -= 2 * math.pi
        key = (f"{j.id}.ring.{arm_a}.{kind_a}", f"{j.id}.ring.{arm_b}.{kind_b}")
        for lane_i in range(j.ring_lanes):
            radius = j.ring_radius + lane_i * w
            line_types = (
                continuous if lane_i == 0 else striped,
                continuous if lane_i == j.ring_lanes - 1 else no_line,
            )
            net.add_lane(
                *key,
                CircularLane(
                    c,
                    radius,
                    start,
                    end,
                    clockwise=False,
                    width=w,
                    line_types=line_types,
                    speed_limit=ring_speed,
                ),
            )
        length = j.ring_radius * (start - end)
        edges[key] = EdgeInfo(key, "ring", j.id, RoadOption.LANEFOLLOW, float(length), ring_speed)
