"""The shipped towns and the town builder: schema errors, geometry, turns, routing and the highway-env fix."""

from __future__ import annotations

import itertools
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from highway_env.road.road import RoadNetwork

from dtcp_bench.errors import TownError, UnknownNameError
from dtcp_bench.types import EdgeKey, JunctionKind, RoadOption
from dtcp_bench.world.network import TownNetwork
from dtcp_bench.world.town import (
    TOWNS_DIR,
    Town,
    build_town,
    list_towns,
    load_town,
    node_in,
    node_out,
    parse_town,
    parse_town_dict,
)

SHIPPED_TOWNS = list_towns()

TOL_M = 1e-6  # [m]
TOL_RAD = 1e-6  # [rad]
MIN_ROAD_KM = 1.5
MIN_JUNCTIONS = 4  # that are not terminals


# ----------------------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------------------


def angle_gap(a: float, b: float) -> float:
    """|a - b| modulo 2π, in [0, π]."""
    d = (a - b) % (2 * math.pi)
    return min(d, 2 * math.pi - d)


def lanes_of(town: Town, key: EdgeKey) -> list:
    return town.network.graph[key[0]][key[1]]  # type: ignore[attr-defined]


def ends_meet(lane_a, lane_b) -> bool:
    """The end of ``lane_a`` is the start of ``lane_b``, position and heading."""
    gap = np.linalg.norm(lane_a.position(lane_a.length, 0.0) - lane_b.position(0.0, 0.0))
    return bool(gap < TOL_M and angle_gap(lane_a.heading_at(lane_a.length), lane_b.heading_at(0.0)) < TOL_RAD)


def next_road(town: Town, road: EdgeKey) -> set[EdgeKey]:
    """Road edges reachable from ``road`` through one junction, by the turns it offers (no U-turns)."""
    return {seq[-1] for seq in town.turn_options(road[1]).values()}


def unreachable_roads(town: Town) -> dict[EdgeKey, set[EdgeKey]]:
    """For each road edge one drives on from (one not ending at a terminal), the road edges it cannot reach.

    Terminals are sinks and sources: the targets are the road edges that do not start at a terminal.
    """
    terminals = {j for j, junction in town.junctions.items() if junction.kind == JunctionKind.TERMINAL}
    roads = town.road_edges()
    starts = [r for r in roads if r[1].split(".")[0] not in terminals]
    targets = {r for r in roads if r[0].split(".")[0] not in terminals}
    missing: dict[EdgeKey, set[EdgeKey]] = {}
    for start in starts:
        seen, frontier = {start}, [start]
        while frontier:
            for nxt in next_road(town, frontier.pop()):
                if nxt not in seen:
                    seen.add(nxt)
                    frontier.append(nxt)
        if targets - seen:
            missing[start] = targets - seen
    return missing


def route_length(town: Town, nodes: list[str]) -> float:
    return sum(town.edges[(a, b)].length for a, b in itertools.pairwise(nodes))


# ----------------------------------------------------------------------------------------------------------
# The shipped towns
# ----------------------------------------------------------------------------------------------------------


def test_split_counts() -> None:
    splits = Counter(load_town(name).spec.split for name in SHIPPED_TOWNS)
    assert splits == {"train": 4, "select": 2, "heldout": 2}


def test_every_junction_kind_is_used() -> None:
    used = {j.kind for name in SHIPPED_TOWNS for j in load_town(name).junctions.values()}
    assert used == set(JunctionKind)


def test_list_towns_matches_files() -> None:
    assert list_towns() == sorted(p.stem for p in TOWNS_DIR.glob("*.toml"))
    assert len(SHIPPED_TOWNS) >= 6


def test_town_size_and_metadata(shipped_town: Town) -> None:
    town = shipped_town
    assert town.path is not None and town.name == town.path.stem
    assert town.spec.description.strip()
    assert town.road_length_m >= MIN_ROAD_KM * 1000.0
    kinds = Counter(j.kind for j in town.junctions.values())
    assert sum(n for k, n in kinds.items() if k != JunctionKind.TERMINAL) >= MIN_JUNCTIONS
    assert kinds[JunctionKind.TERMINAL] >= 2


def test_town_is_strongly_connected(shipped_town: Town) -> None:
    missing = unreachable_roads(shipped_town)
    assert not missing, {str(k): sorted(v)[:3] for k, v in list(missing.items())[:3]}


def test_lanes_are_continuous(shipped_town: Town) -> None:
    """Every connector/entry/exit/ring lane starts where some predecessor lane ends and ends where some
    successor lane starts, in position and heading (multi-lane roads meet 1-lane turns at one lane only)."""
    town = shipped_town
    predecessors: dict[str, list[str]] = {}
    for a, b in town.edges:
        predecessors.setdefault(b, []).append(a)
    broken = []
    for (a, b), info in town.edges.items():
        if info.kind == "road":
            continue
        before = [lane for p in predecessors.get(a, []) for lane in lanes_of(town, (p, a))]
        after = [lane for n in town.successors.get(b, []) for lane in lanes_of(town, (b, n))]
        assert before and after, (a, b)
        for i, lane in enumerate(lanes_of(town, (a, b))):
            if not any(ends_meet(prev, lane) for prev in before):
                broken.append(("start", info.kind, (a, b, i)))
            if not any(ends_meet(lane, nxt) for nxt in after):
                broken.append(("end", info.kind, (a, b, i)))
    assert not broken


def test_roads_are_axis_aligned_and_lanes_right_hand(shipped_town: Town) -> None:
    """Road lanes run along an axis, lane 0 next to the centre line and lane i further to the right."""
    town = shipped_town
    w = town.lane_width
    for key in town.road_edges():
        lanes = lanes_of(town, key)
        heading = lanes[0].heading_at(0.0)
        assert min(angle_gap(heading, k * math.pi / 2) for k in range(4)) < TOL_RAD
        right = np.array([-math.sin(heading), math.cos(heading)])
        for i, lane in enumerate(lanes):
            offset = (lane.position(0.0, 0.0) - lanes[0].position(0.0, 0.0)) @ right
            assert offset == pytest.approx(i * w, abs=TOL_M)


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Axis-aligned rectangles (corner arrays) share more than an edge."""
    (ax0, ay0), (ax1, ay1) = a.min(axis=0), a.max(axis=0)
    (bx0, by0), (bx1, by1) = b.min(axis=0), b.max(axis=0)
    return min(ax1, bx1) - max(ax0, bx0) > TOL_M and min(ay1, by1) - max(ay0, by0) > TOL_M


def test_roads_cross_only_at_junctions(shipped_town: Town) -> None:
    """validate_town does not look for roads crossing without a junction, so the shipped towns are checked."""
    town = shipped_town
    roads = town.spec.roads
    polys = town.road_polygons
    for i, j in itertools.combinations(range(len(polys)), 2):
        assert not _overlap(polys[i], polys[j]), (roads[i], roads[j])
    for k, poly in enumerate(polys):
        for junction in town.junctions.values():
            if junction.id not in (roads[k].from_, roads[k].to) and junction.kind != JunctionKind.TERMINAL:
                assert not _overlap(poly, junction.box), (roads[k], junction.id)


# ----------------------------------------------------------------------------------------------------------
# Turns
# ----------------------------------------------------------------------------------------------------------


def test_four_way_signalised_junction_offers_every_turn() -> None:
    town = load_town("town01_grid")
    four_way = [j for j in town.junctions.values() if j.kind == JunctionKind.SIGNALISED and len(j.arms) == 4]
    assert four_way
    back = {"E": "W", "W": "E", "N": "S", "S": "N"}
    left_of = {"E": "N", "N": "W", "W": "S", "S": "E"}  # travel direction -> its left (y down)
    right_of = {v: k for k, v in left_of.items()}
    for j in four_way:
        for arm in j.arms:
            options = town.turn_options(node_in(j.id, arm))
            assert set(options) == {RoadOption.LEFT, RoadOption.RIGHT, RoadOption.STRAIGHT}
            travel = back[arm]
            expected = {
                RoadOption.STRAIGHT: travel,
                RoadOption.LEFT: left_of[travel],
                RoadOption.RIGHT: right_of[travel],
            }
            for option, seq in options.items():
                connector = town.edges[seq[0]]
                assert connector.kind == "connector" and connector.turn == option
                assert connector.arm_in == arm and connector.arm_out == expected[option]
                assert town.edges[seq[-1]].kind == "road"
                assert seq[-1][0] == node_out(j.id, expected[option])


@pytest.mark.parametrize(
    ("town_name", "junction", "arm_in", "arm_right", "arm_left", "size", "right_radius", "left_radius"),
    [
        # one-lane streets: size = 1 lane * 3.5 + 3.5 curb margin = 7.0; lane offset 1.75
        ("town01_grid", "B2", "W", "S", "N", 7.0, 7.0 - 1.75, 7.0 + 1.75),
        # 2-lane arterial, 1-lane side streets: size = 2 * 3.5 + 3.5 = 10.5; turns use lane 0 (offset 1.75)
        # of the 1-lane road they share with the arterial
        ("town03_arterial", "S2", "W", "S", "N", 10.5, 10.5 - 1.75, 10.5 + 1.75),
    ],
)
def test_turn_connector_radii(
    town_name: str,
    junction: str,
    arm_in: str,
    arm_right: str,
    arm_left: str,
    size: float,
    right_radius: float,
    left_radius: float,
) -> None:
    town = load_town(town_name)
    assert town.junctions[junction].size == pytest.approx(size)
    for arm_out, radius, option in (
        (arm_right, right_radius, RoadOption.RIGHT),
        (arm_left, left_radius, RoadOption.LEFT),
    ):
        key = (node_in(junction, arm_in), node_out(junction, arm_out))
        assert town.edges[key].turn == option
        (lane,) = lanes_of(town, key)
        assert lane.radius == pytest.approx(radius)
        assert lane.length == pytest.approx(radius * math.pi / 2)


def test_two_lane_straight_connectors_keep_their_lane() -> None:
    town = load_town("town03_arterial")
    key = (node_in("S2", "W"), node_out("S2", "E"))
    assert town.edges[key].turn == RoadOption.STRAIGHT
    assert len(lanes_of(town, key)) == 2
    # the 2-lane arterial meets the 1-lane side street with a single straight lane
    assert len(lanes_of(town, (node_in("S2", "N"), node_out("S2", "S")))) == 1


@pytest.mark.parametrize(
    ("town_name", "junction", "arm_in", "expected"),
    [
        # entering from the west (travelling east): east is straight on, south is right, north is left
        (
            "town03_arterial",
            "R",
            "W",
            {RoadOption.STRAIGHT: "E", RoadOption.RIGHT: "S", RoadOption.LEFT: "N"},
        ),
        # a three-arm roundabout entered from the south (travelling north)
        ("town04_suburb", "R1", "S", {RoadOption.RIGHT: "E", RoadOption.LEFT: "W"}),
    ],
)
def test_roundabout_exits_by_relative_direction(
    town_name: str, junction: str, arm_in: str, expected: dict[RoadOption, str]
) -> None:
    town = load_town(town_name)
    options = town.turn_options(node_in(junction, arm_in))
    assert {opt: seq[-1][0] for opt, seq in options.items()} == {
        opt: node_out(junction, arm) for opt, arm in expected.items()
    }
    for seq in options.values():
        kinds = [town.edges[e].kind for e in seq]
        assert kinds[0] == "entry" and kinds[-2] == "exit" and kinds[-1] == "road"
        assert set(kinds[1:-2]) <= {"ring"}
    # right-hand traffic circulates counter-clockwise on the map: the right exit comes first, the left last
    ring_edges = {opt: len(seq) for opt, seq in options.items()}
    assert ring_edges[RoadOption.RIGHT] < ring_edges[RoadOption.LEFT]
    if RoadOption.STRAIGHT in ring_edges:
        assert ring_edges[RoadOption.RIGHT] < ring_edges[RoadOption.STRAIGHT] < ring_edges[RoadOption.LEFT]


def test_mixed_lane_roundabout_arms_meet_the_ring(write_town) -> None:
    """A 1-lane arm on a roundabout whose other arms have 2 lanes still enters and leaves on the ring."""
    spec = {
        "name": "mixed_ring",
        "split": "train",
        "junctions": [
            {"id": "R", "kind": "roundabout", "x": 0.0, "y": 0.0, "ring_lanes": 2},
            {"id": "T_E", "kind": "terminal", "x": 100.0, "y": 0.0},
            {"id": "T_W", "kind": "terminal", "x": -100.0, "y": 0.0},
            {"id": "T_N", "kind": "terminal", "x": 0.0, "y": -100.0},
        ],
        "roads": [
            {"from": "R", "to": "T_E", "lanes": 2},
            {"from": "T_W", "to": "R", "lanes": 2},
            {"from": "R", "to": "T_N"},
        ],
    }
    town = load_town(write_town(spec))
    (entry,) = lanes_of(town, (node_in("R", "N"), "R.ring.N.ent"))
    (road_lane,) = lanes_of(town, (node_out("T_N", "S"), node_in("R", "N")))
    assert ends_meet(road_lane, entry)
    ring_starts = [
        lane for n in town.successors["R.ring.N.ent"] for lane in lanes_of(town, ("R.ring.N.ent", n))
    ]
    assert any(ends_meet(entry, lane) for lane in ring_starts)


# ----------------------------------------------------------------------------------------------------------
# Routing
# ----------------------------------------------------------------------------------------------------------


def test_shortest_path_is_by_metres_not_hops(write_town) -> None:
    """A to D: straight on through three junctions (600 m) or round two corners via P and Q (1000 m)."""
    spec = {
        "name": "detour",
        "split": "train",
        "junctions": [
            {"id": "A", "kind": "uncontrolled", "x": 0.0, "y": 0.0},
            {"id": "B1", "kind": "uncontrolled", "x": 150.0, "y": 0.0},
            {"id": "B2", "kind": "uncontrolled", "x": 300.0, "y": 0.0},
            {"id": "B3", "kind": "uncontrolled", "x": 450.0, "y": 0.0},
            {"id": "D", "kind": "uncontrolled", "x": 600.0, "y": 0.0},
            {"id": "P", "kind": "uncontrolled", "x": 0.0, "y": -200.0},
            {"id": "Q", "kind": "uncontrolled", "x": 600.0, "y": -200.0},
            {"id": "T_W", "kind": "terminal", "x": -80.0, "y": 0.0},
            {"id": "T_E", "kind": "terminal", "x": 680.0, "y": 0.0},
        ],
        "roads": [
            {"from": "T_W", "to": "A"},
            {"from": "A", "to": "B1"},
            {"from": "B1", "to": "B2"},
            {"from": "B2", "to": "B3"},
            {"from": "B3", "to": "D"},
            {"from": "D", "to": "T_E"},
            {"from": "A", "to": "P"},
            {"from": "P", "to": "Q"},
            {"from": "Q", "to": "D"},
        ],
    }
    town = load_town(write_town(spec))
    start, goal = node_out("T_W", "E"), node_in("T_E", "W")
    by_metres = town.shortest_path(start, goal)
    by_hops = town.network.shortest_path(start, goal)  # type: ignore[attr-defined]
    assert by_metres[0] == start and by_metres[-1] == goal
    assert {"B2.E.out", "B3.W.in"} <= set(by_metres)
    assert "P.E.out" in by_hops  # highway-env's breadth-first search takes the detour
    assert len(by_hops) < len(by_metres)
    assert route_length(town, by_metres) < route_length(town, by_hops) - 300.0
    assert town.shortest_path(start, "nowhere") == []


def test_route_from_turns_on_the_grid() -> None:
    town = load_town("town01_grid")
    start = (node_out("T_W", "E"), node_in("A1", "W"))
    route = town.route_from_turns(start, ["straight", "right", "left"])
    assert route == [
        start,
        ("A1.W.in", "A1.E.out"),
        ("A1.E.out", "A2.W.in"),  # straight on at A1
        ("A2.W.in", "A2.S.out"),
        ("A2.S.out", "B2.N.in"),  # right at A2: south
        ("B2.N.in", "B2.E.out"),
        ("B2.E.out", "B3.W.in"),  # left at B2: east
    ]
    assert [town.edge_option(e) for e in route[1::2]] == [
        RoadOption.STRAIGHT,
        RoadOption.RIGHT,
        RoadOption.LEFT,
    ]


def test_route_from_turns_refuses_impossible_turns() -> None:
    town = load_town("town01_grid")
    start = (node_out("T_W", "E"), node_in("A1", "W"))
    with pytest.raises(ValueError, match=r"turns\[0\]: no left turn at node 'A1.W.in'"):
        town.route_from_turns(start, ["left"])  # A1 has no northern arm
    with pytest.raises(UnknownNameError, match=r"turns\[0\].*'stright'.*Did you mean \"straight\""):
        town.route_from_turns(start, ["stright"])
    with pytest.raises(UnknownNameError, match="unknown road edge"):
        town.route_from_turns(("A1.W.in", "A1.E.out"), ["straight"])  # a connector, not a road


# ----------------------------------------------------------------------------------------------------------
# Malformed towns
# ----------------------------------------------------------------------------------------------------------


def _refused(path: Path) -> TownError:
    with pytest.raises(TownError) as info:
        parse_town(path)
    return info.value


def _assert_message(err: TownError, path: Path, key: str, expected: str, got: str) -> None:
    msg = str(err)
    assert msg.startswith(f"{path}: key '{key}': expected "), msg
    assert err.key == key
    assert expected in err.expected, msg
    assert got in msg.split(", got ", 1)[1], msg


def test_tiny_town_fixture_is_valid(write_town, tiny_town_spec) -> None:
    town = build_town(parse_town(write_town(tiny_town_spec)))
    assert set(town.junctions) == {"A", "B", "T_W", "T_S", "T_E", "T_N"}


def test_unknown_top_level_key(write_town, tiny_town_spec) -> None:
    tiny_town_spec["descripton"] = "typo"
    path = write_town(tiny_town_spec)
    err = _refused(path)
    _assert_message(err, path, "descripton", "a known key", "'typo'")
    assert 'Did you mean "description"?' in str(err)


def test_unknown_junction_key(write_town, tiny_town_spec) -> None:
    tiny_town_spec["junctions"][1]["siez"] = 12.0
    path = write_town(tiny_town_spec)
    err = _refused(path)
    _assert_message(err, path, "junctions.1.siez", "a known key", "12.0")
    assert 'Did you mean "size"?' in str(err)


def test_unknown_junction_kind(write_town, tiny_town_spec) -> None:
    tiny_town_spec["junctions"][0]["kind"] = "signalized"
    path = write_town(tiny_town_spec)
    err = _refused(path)
    _assert_message(err, path, "junctions.0.kind", "'signalised'", "'signalized'")
    assert 'Did you mean "signalised"?' in str(err)


def test_dangling_road(write_town, tiny_town_spec) -> None:
    tiny_town_spec["roads"][3]["to"] = "T_EE"
    path = write_town(tiny_town_spec)
    err = _refused(path)
    _assert_message(err, path, "roads.3.to", "the id of a junction in this town", "'T_EE'")
    assert "Dangling road" in str(err) and 'Did you mean "T_E"?' in str(err)


@pytest.mark.parametrize("lanes", [0, -1])
def test_non_positive_lane_count(write_town, tiny_town_spec, lanes: int) -> None:
    tiny_town_spec["roads"][0]["lanes"] = lanes
    path = write_town(tiny_town_spec)
    _assert_message(_refused(path), path, "roads.0.lanes", "greater than 0", repr(lanes))


def test_junctions_too_close_along_a_road(write_town, tiny_town_spec) -> None:
    tiny_town_spec["junctions"][1]["x"] = (
        40.0  # 40 m apart: boxes of 10.5 m + crosswalks leave < 20 m of road
    )
    tiny_town_spec["junctions"][4]["x"] = 120.0
    tiny_town_spec["junctions"][5]["x"] = 40.0
    path = write_town(tiny_town_spec)
    _assert_message(
        _refused(path), path, "roads.0", "20 m of road between their boxes", "overlapping junctions"
    )


def test_overlapping_junction_boxes(write_town, tiny_town_spec) -> None:
    """X is joined to nothing near B, but its box (7 m) overlaps B's (10.5 m): 15 m apart < 10.5 + 7 + 1."""
    tiny_town_spec["junctions"] += [
        {"id": "X", "kind": "uncontrolled", "x": 165.0, "y": 12.0},
        {"id": "X_E", "kind": "terminal", "x": 265.0, "y": 12.0},
        {"id": "X_S", "kind": "terminal", "x": 165.0, "y": 112.0},
    ]
    tiny_town_spec["roads"] += [{"from": "X", "to": "X_E"}, {"from": "X", "to": "X_S"}]
    path = write_town(tiny_town_spec)
    _assert_message(
        _refused(path),
        path,
        "junctions.6",
        "a junction clear of 'B' (boxes must not overlap)",
        "'X' at (165.0, 12.0), 15.0 m from (150.0, 0.0)",
    )


def test_non_axis_aligned_road(write_town, tiny_town_spec) -> None:
    tiny_town_spec["junctions"][5]["x"] = 160.0  # T_N no longer straight above B
    path = write_town(tiny_town_spec)
    _assert_message(_refused(path), path, "roads.4", "an axis-aligned road", "(160.0, -90.0) -> (150.0, 0.0)")


def test_terminal_with_two_roads(write_town, tiny_town_spec) -> None:
    tiny_town_spec["junctions"].append({"id": "C", "kind": "uncontrolled", "x": -80.0, "y": 120.0})
    tiny_town_spec["roads"].append({"from": "T_W", "to": "C"})
    path = write_town(tiny_town_spec)
    _assert_message(_refused(path), path, "junctions.2", "a terminal with exactly one road", "'2 roads'")


def test_roundabout_too_small_for_its_arms(write_town, tiny_town_spec) -> None:
    tiny_town_spec["junctions"][1] = {
        "id": "B",
        "kind": "roundabout",
        "x": 150.0,
        "y": 0.0,
        "ring_radius": 5.0,
    }
    tiny_town_spec["roads"][3]["lanes"] = 4
    path = write_town(tiny_town_spec)
    _assert_message(_refused(path), path, "junctions.1.ring_radius", "a ring wide enough", "5.0")


def test_invalid_toml_and_unknown_town(write_town) -> None:
    path = write_town("name = \n", name="broken")
    _assert_message(_refused(path), path, "<file>", "valid TOML", "")
    with pytest.raises(UnknownNameError, match='Did you mean "town01_grid"'):
        load_town("town01_gird")


def test_parse_town_dict_without_a_file(tiny_town_spec) -> None:
    tiny_town_spec["roads"][0]["lanes"] = 0
    with pytest.raises(TownError, match=r"^<in-memory>: key 'roads.0.lanes'"):
        parse_town_dict(tiny_town_spec)


# ----------------------------------------------------------------------------------------------------------
# highway-env's position_heading_along_route, fixed in TownNetwork
# ----------------------------------------------------------------------------------------------------------


def test_position_along_route_from_wider_to_narrower_road() -> None:
    """Upstream guesses the next road's lane id from the *current* road's lane count.

    A vehicle on lane 1 of a 2-lane ring whose route runs on into a 1-lane exit makes it index lane 1 of the
    exit, which does not exist.
    """
    spec = {
        "name": "two_lane_ring",
        "split": "train",
        "junctions": [
            {"id": "R", "kind": "roundabout", "x": 0.0, "y": 0.0, "ring_lanes": 2},
            {"id": "T_E", "kind": "terminal", "x": 100.0, "y": 0.0},
            {"id": "T_W", "kind": "terminal", "x": -100.0, "y": 0.0},
        ],
        "roads": [{"from": "R", "to": "T_E"}, {"from": "T_W", "to": "R"}],
    }
    town = build_town(parse_town_dict(spec))
    net = town.network
    assert isinstance(net, TownNetwork)
    exit_key = ("R.ring.E.ext", node_out("R", "E"))
    ring_key = next(k for k, e in town.edges.items() if e.kind == "ring" and k[1] == exit_key[0])
    assert len(lanes_of(town, ring_key)) == 2 and len(lanes_of(town, exit_key)) == 1
    route = [(*ring_key, None), (*exit_key, None)]
    current = (*ring_key, 1)
    ring_lane = net.get_lane(current)
    longitudinal, lateral = ring_lane.length + 2.0, 0.3

    with pytest.raises(IndexError):
        RoadNetwork.position_heading_along_route(net, route, longitudinal, lateral, current)

    position, heading = net.position_heading_along_route(route, longitudinal, lateral, current)
    exit_lane = net.get_lane((*exit_key, 0))  # the target road's last (only) lane
    assert np.allclose(position, exit_lane.position(2.0, lateral), atol=TOL_M)
    assert angle_gap(heading, exit_lane.heading_at(2.0)) < TOL_RAD
    # where the target road is wide enough the vehicle keeps its lane, as upstream does
    inner = (*ring_key, 0)
    assert np.allclose(
        net.position_heading_along_route(route, 1.0, 0.0, inner)[0], net.get_lane(inner).position(1.0, 0.0)
    )
