"""The town builder: lays out a town's lanes for right-hand traffic as a highway-env network, connects them
through each junction (turns as circular arcs, roundabouts as a ring with tangent entry and exit arcs), and
records stop lines, crosswalks, sidewalks, drivable areas and which turn each connector is."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dtcp_bench.types import EdgeKey, JunctionKind, RoadOption
from dtcp_bench.world.town_layout import (
    ARM_PHASE,
    CROSSWALK_WIDTH,
    DIRECTIONS,
    STOP_LINE_GAP,
    arm_of,
    junction_size,
    node_in,
    node_out,
    right_of,
    roundabout_entry_radius,
    turn_between,
)
from dtcp_bench.world.town_model import Approach, Crosswalk, EdgeInfo, Junction, SidewalkStrip, Town
from dtcp_bench.world.town_schema import RoadSpec, TownSpec

if TYPE_CHECKING:
    from dtcp_bench.world.network import TownNetwork


@dataclass
class _Parts:
    """What the builder collects besides the network's lanes, in the order it lays them out."""

    edges: dict[EdgeKey, EdgeInfo] = field(default_factory=dict)
    approaches: list[Approach] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    sidewalks: list[SidewalkStrip] = field(default_factory=list)
    road_polygons: list[np.ndarray] = field(default_factory=list)


def build_town(spec: TownSpec, path: Path | None = None) -> Town:
    """Build a checked town spec: every road's lanes, stop lines, sidewalks and crosswalks, then every
    junction's connectors (or ring), as a :class:`Town` around a highway-env network. highway-env is imported
    only here, so loading the town modules stays light."""
    from dtcp_bench.world.network import TownNetwork

    net = TownNetwork()
    junctions = _junctions(spec)
    parts = _Parts()
    for k, road in enumerate(spec.roads):
        _build_road(spec, k, road, junctions, net, parts)
    _link_sidewalks(parts.sidewalks, parts.crosswalks)
    for j in junctions.values():
        if j.kind == JunctionKind.TERMINAL:
            continue
        if j.kind == JunctionKind.ROUNDABOUT:
            _build_roundabout(spec, j, net, parts.edges)
        else:
            _build_connectors(spec, j, net, parts.edges)
    return Town(
        spec=spec,
        path=path,
        network=net,
        junctions=junctions,
        edges=parts.edges,
        approaches=parts.approaches,
        crosswalks=parts.crosswalks,
        sidewalks=parts.sidewalks,
        road_polygons=parts.road_polygons,
        lane_width=spec.lane_width,
    )


def _speed_of(spec: TownSpec, road: RoadSpec) -> float:
    """A road's speed limit [m/s], the town's default when it sets none."""
    return road.speed_limit or spec.default_speed_limit


def _junctions(spec: TownSpec) -> dict[str, Junction]:
    """The junctions with their arms (direction -> road index) and box sizes, in file order."""
    by_id = {j.id: j for j in spec.junctions}
    arms: dict[str, dict[str, int]] = {j.id: {} for j in spec.junctions}
    for k, road in enumerate(spec.roads):
        arm = arm_of(by_id[road.from_], by_id[road.to])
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
    return junctions


def _build_road(
    spec: TownSpec, k: int, road: RoadSpec, junctions: dict[str, Junction], net: TownNetwork, parts: _Parts
) -> None:
    """Road ``k``: its drivable rectangle, its lanes in both directions (with the stop lines where they meet a
    signalised or stop junction), its sidewalks and its crosswalks."""
    ja, jb = junctions[road.from_], junctions[road.to]
    arm_a = next(a for a, r in ja.arms.items() if r == k)
    arm_b = next(a for a, r in jb.arms.items() if r == k)
    u = DIRECTIONS[arm_a]
    half = road.lanes * spec.lane_width
    p0 = ja.center + u * ja.size  # road centre line start
    p1 = jb.center - u * jb.size
    length = float(np.linalg.norm(p1 - p0))
    parts.road_polygons.append(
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
        _build_carriageway(spec, k, road, (jfrom, afrom), (jto, ato), dvec, (start, end), length, net, parts)
    if road.sidewalk:  # sidewalks on both sides of the road, along its whole free length
        sw = spec.sidewalk_width
        for side in (+1, -1):
            r = right_of(u) * side
            inner, outer = r * half, r * (half + sw)
            poly = np.array([p0 + inner, p1 + inner, p1 + outer, p0 + outer])
            mid = r * (half + sw / 2)
            parts.sidewalks.append(SidewalkStrip(poly, p0 + mid, p1 + mid, road=k))
    if road.crosswalks:
        _build_crosswalks(spec, road, (ja, arm_a), (jb, arm_b), u, (p0, p1), half, parts.crosswalks)


def _build_carriageway(
    spec: TownSpec,
    k: int,
    road: RoadSpec,
    origin: tuple[Junction, str],
    goal: tuple[Junction, str],
    dvec: np.ndarray,
    ends: tuple[np.ndarray, np.ndarray],
    length: float,
    net: TownNetwork,
    parts: _Parts,
) -> None:
    """The lanes of road ``k`` in one direction, from ``origin`` (junction, arm) to ``goal``, and the stop
    line before ``goal`` when it is signalised or stop-controlled."""
    from highway_env.road.lane import LineType, StraightLane

    (jfrom, afrom), (jto, ato), (start, end) = origin, goal, ends
    w, n = spec.lane_width, road.lanes
    half = n * w
    continuous, striped, no_line = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    key = (node_out(jfrom.id, afrom), node_in(jto.id, ato))
    r = right_of(dvec)
    for i in range(n):
        off = r * (i + 0.5) * w
        line_types = (continuous if i == 0 else striped, continuous if i == n - 1 else no_line)
        net.add_lane(
            key[0],
            key[1],
            StraightLane(
                start + off, end + off, width=w, line_types=line_types, speed_limit=_speed_of(spec, road)
            ),
        )
    parts.edges[key] = EdgeInfo(
        key, "road", None, RoadOption.LANEFOLLOW, length, _speed_of(spec, road), road=k
    )
    if jto.kind in (JunctionKind.SIGNALISED, JunctionKind.STOP):
        stop_s = length - (CROSSWALK_WIDTH + STOP_LINE_GAP) if road.crosswalks else length - STOP_LINE_GAP
        pos = start + dvec * stop_s
        parts.approaches.append(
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


def _build_crosswalks(
    spec: TownSpec,
    road: RoadSpec,
    end_a: tuple[Junction, str],
    end_b: tuple[Junction, str],
    u: np.ndarray,
    ends: tuple[np.ndarray, np.ndarray],
    half: float,
    crosswalks: list[Crosswalk],
) -> None:
    """Crosswalks across a road at its ends that meet a signalised, stop or uncontrolled junction."""
    (ja, arm_a), (jb, arm_b), (p0, p1) = end_a, end_b, ends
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
            Crosswalk(jx.id, ax, poly, centre - r * (half + kerb), centre + r * (half + kerb), (fwd, bwd))
        )


def _link_sidewalks(sidewalks: list[SidewalkStrip], crosswalks: list[Crosswalk]) -> None:
    """Record, on each sidewalk, the crosswalk (if any) at its start and at its end."""
    for idx, swk in enumerate(sidewalks):
        at_start = at_end = None
        for ci, cw in enumerate(crosswalks):
            for endpoint in (cw.start, cw.end):
                if np.linalg.norm(endpoint - swk.start) < CROSSWALK_WIDTH + 1.0:
                    at_start = ci
                if np.linalg.norm(endpoint - swk.end) < CROSSWALK_WIDTH + 1.0:
                    at_end = ci
        sidewalks[idx] = SidewalkStrip(swk.polygon, swk.start, swk.end, swk.road, at_start, at_end)


def _build_connectors(spec: TownSpec, j: Junction, net: TownNetwork, edges: dict[EdgeKey, EdgeInfo]) -> None:
    """Connectors through a box junction from every arm to every other: straight lanes lane by lane, and one
    arc per turn (from the outermost lane for a right turn, the innermost for a left)."""
    from highway_env.road.lane import LineType, StraightLane

    w, s, no_line = spec.lane_width, j.size, LineType.NONE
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
            limit = min(_speed_of(spec, spec.roads[road_in]), _speed_of(spec, spec.roads[road_out]))
            if option == RoadOption.STRAIGHT:
                for i in range(min(n_in, n_out)):
                    o = (i + 0.5) * w
                    start = j.center - t * s + right_of(t) * o
                    end = j.center + b * s + right_of(b) * o
                    net.add_lane(
                        *key,
                        StraightLane(start, end, width=w, line_types=(no_line, no_line), speed_limit=limit),
                    )
                length = 2 * s
            else:
                length = _build_turn(spec, j, t, min(n_in, n_out), option, limit, key, net)
            edges[key] = EdgeInfo(
                key, "connector", j.id, option, float(length), limit, arm_in=a_in, arm_out=a_out
            )
            j.connectors[key] = option


def _build_turn(
    spec: TownSpec,
    j: Junction,
    t: np.ndarray,
    lanes: int,
    option: RoadOption,
    limit: float,
    key: EdgeKey,
    net: TownNetwork,
) -> float:
    """The quarter-circle connector of a left or right turn entering with heading ``t``; its length [m]."""
    from highway_env.road.lane import CircularLane, LineType

    w, s, no_line = spec.lane_width, j.size, LineType.NONE
    i = lanes - 1 if option == RoadOption.RIGHT else 0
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
    return lane.length


def _turn_speed(radius: float, lateral_acc: float = 2.5) -> float:
    """Comfortable speed through an arc of this radius [m/s] (lateral acceleration in m/s²)."""
    return max(3.0, math.sqrt(lateral_acc * radius))


def _build_roundabout(spec: TownSpec, j: Junction, net: TownNetwork, edges: dict[EdgeKey, EdgeInfo]) -> None:
    """Ring lanes (counter-clockwise on screen, i.e. highway-env ``clockwise=False``) and tangent entry/exit
    arcs."""
    # entry/exit arcs join the outer ring lane; every arm uses the offset of its outermost lane
    points: list[tuple[float, str, str]] = []  # (phase, arm, "ent"/"ext")
    for arm, road_idx in j.arms.items():
        points += _build_roundabout_arm(spec, j, arm, spec.roads[road_idx].lanes, net, edges)
    _build_ring(spec, j, points, net, edges)


def _build_roundabout_arm(
    spec: TownSpec, j: Junction, arm: str, n: int, net: TownNetwork, edges: dict[EdgeKey, EdgeInfo]
) -> list[tuple[float, str, str]]:
    """The entry and exit arcs of one roundabout arm with ``n`` lanes; the ring phases where they meet it."""
    from highway_env.road.lane import CircularLane, LineType

    w, c, no_line = spec.lane_width, j.center, LineType.NONE
    outer = j.ring_radius + (j.ring_lanes - 1) * w
    ring_speed = _turn_speed(j.ring_radius)
    d = DIRECTIONS[arm]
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
    return [(theta - alpha, arm, "ent"), (theta + alpha, arm, "ext")]


def _build_ring(
    spec: TownSpec,
    j: Junction,
    points: list[tuple[float, str, str]],
    net: TownNetwork,
    edges: dict[EdgeKey, EdgeInfo],
) -> None:
    """The ring lanes between consecutive entry/exit points (``points``: ring phase, arm, "ent"/"ext")."""
    from highway_env.road.lane import CircularLane, LineType

    w, c = spec.lane_width, j.center
    continuous, striped, no_line = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    ring_speed = _turn_speed(j.ring_radius)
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
