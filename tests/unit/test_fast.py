"""The speed layer (dtcp_bench.world.fast) is bitwise identical to stock highway-env.

Every test runs the same seeded scene twice, with stock classes and with the fast ones, and compares all
vehicle states (position, heading, speed, crashed) with exact equality at every frame. The boundary tests
also check that they have teeth: without the tolerances, or with a plain numpy argmin, they would fail.
"""

from __future__ import annotations

import copy
import math

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np
import pytest
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, Obstacle

from dtcp_bench.world import fast
from dtcp_bench.world.fast import (
    FastNetworkMixin,
    FastRoad,
    FastRoadMixin,
    FastRoadNetwork,
    _maybe_on_lane,
    _precheck_candidates,
    fast_class,
    with_fast_paths,
)
from dtcp_bench.world.network import TownNetwork
from dtcp_bench.world.town import Town, list_towns, load_town

PRIMARY_TOWN = "grid_town" if "grid_town" in list_towns() else "town01_grid"


class PinnedIDM(IDMVehicle):
    """IDM with pinned parameters, whatever stock envs did to IDMVehicle's class globals (probe gotcha 3)."""

    DISTANCE_WANTED = 10.0
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -5.0


@pytest.fixture(autouse=True)
def restore_idm_globals():
    """Stock intersection envs overwrite IDMVehicle's class attributes; put them back after each test."""
    saved = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}
    yield
    for k in [k for k in vars(IDMVehicle) if k.isupper()]:
        if k not in saved:
            delattr(IDMVehicle, k)
    for k, v in saved.items():
        setattr(IDMVehicle, k, v)


def road_state(road: Road) -> np.ndarray:
    return np.array(
        [[v.position[0], v.position[1], v.heading, v.speed, float(v.crashed)] for v in road.vehicles],
        dtype=float,
    ).reshape(-1, 5)


def town_network(town: Town, fast: bool = True) -> TownNetwork:
    """A copy of the town's (cached, shared) network with its own lane table and ``fast_paths`` flag.

    TownNetwork already mixes in FastNetworkMixin; with ``fast=False`` it runs RoadNetwork's stock search.
    """
    assert isinstance(town.network, FastNetworkMixin)
    net = TownNetwork()
    for _from, tos in town.network.graph.items():
        for _to, lanes in tos.items():
            for lane in lanes:
                net.add_lane(_from, _to, lane)
    net.fast_paths = fast
    return net


def stock_closest(net: RoadNetwork, p: np.ndarray, h: float | None):
    return RoadNetwork.get_closest_lane_index(net, p, h)


# ------------------------------------------------------------------------------------------------------------
# get_closest_lane_index
# ------------------------------------------------------------------------------------------------------------


def _queries(town: Town, n: int, seed: int) -> list[tuple[np.ndarray, float | None]]:
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = town.bounds
    pts = np.c_[rng.uniform(xmin, xmax, n), rng.uniform(ymin, ymax, n)]
    headings = rng.uniform(-2 * math.pi, 2 * math.pi, n)
    out: list[tuple[np.ndarray, float | None]] = [
        (p, None if k % 10 == 0 else float(h)) for k, (p, h) in enumerate(zip(pts, headings, strict=True))
    ]
    # Lane ends, where the end of one lane is the start of the next (ties up to rounding), with the lane
    # heading, the opposite heading, the ±π cut and no heading.
    for lane in town.network.lanes_list():  # type: ignore[attr-defined]
        for s in (0.0, lane.length, lane.length / 2):
            p = lane.position(s, 0.0)
            h = float(lane.heading_at(s))
            for heading in (h, h + math.pi, h - math.pi, math.pi, -math.pi, None):
                out.append((p, heading))
            out.append((lane.position(s, lane.width / 2), h))
    return out


def test_closest_lane_matches_stock_on_primary_town():
    town = load_town(PRIMARY_TOWN)
    fast = town_network(town)
    queries = _queries(town, 10_000, seed=0)
    mismatches = [
        (p, h) for p, h in queries if fast.get_closest_lane_index(p, h) != stock_closest(fast, p, h)
    ]
    assert not mismatches, mismatches[:5]


def test_closest_lane_grid_scans_few_lanes_and_falls_back_far_from_roads():
    town = load_town(PRIMARY_TOWN)
    fast = town_network(town)
    table = fast.lane_table()
    assert table.boxes is not None  # straight and circular lanes only: the grid is on
    sizes = []
    for lane in town.network.lanes_list():  # type: ignore[attr-defined]
        p = lane.position(lane.length / 2, 1.0)
        near = table.near(float(p[0]), float(p[1]))
        assert near is not None and near.indexes == sorted(near.indexes, key=table.indexes.index)
        assert fast.get_closest_lane_index(p, None) == stock_closest(fast, p, None)
        sizes.append(len(near.lanes))
    assert max(sizes) < len(table.lanes) / 3, (max(sizes), len(table.lanes))  # the point of the grid
    far = np.array([town.bounds[2] + 500.0, town.bounds[3] + 500.0])
    assert table.near(float(far[0]), float(far[1])) is None  # no lane near: every lane is scanned
    assert fast.get_closest_lane_index(far, 0.3) == stock_closest(fast, far, 0.3)


def test_compiled_near_lane_query_keeps_the_python_loops_candidates():
    """The compiled query of a grid cell's lanes gives the best approximate distance of the whole table's
    numpy pass (to far below the tolerance) and the same candidate lanes, with and without a heading, on
    straight lanes and roundabout arcs."""
    town = load_town("town06_ring")
    table = town_network(town).lane_table()
    row_of = {index: row for row, index in enumerate(table.indexes)}
    checked = 0
    for k, (p, heading) in enumerate(_queries(town, 3000, seed=4)):
        x, y = float(p[0]), float(p[1])
        near = table.near(x, y)
        if near is None:
            continue
        h = None if k % 2 else heading
        tol = table.tolerance(x, y, h)
        every = table.approximate_distances(x, y, h)
        listed = [float(every[row_of[index]]) for index in near.indexes]
        best, rows = near.candidates(x, y, h, 2 * tol)
        assert abs(best - min(listed)) < 1e-9
        assert rows == [k for k, d in enumerate(listed) if d <= min(listed) + 2 * tol]
        checked += 1
    assert checked > 2000
    kinds = {row[0] for near in table.cells.values() if near is not None for row in near.rows}
    assert kinds == {0.0, 1.0}  # both lane shapes were met


@pytest.mark.parametrize("town_name", ["town05_mixed", "town06_ring"])
def test_next_lane_matches_stock_and_pops_the_route_as_stock_does(town_name):
    """For every lane of a town and every road after it, with routes that name the next road (with and
    without a lane id, with the current road still first), that do not, or that are empty: the same next
    lane as upstream's ``next_lane`` (or the same error), and the route list left the same."""
    town = load_town(town_name)
    net = town_network(town)
    rng = np.random.default_rng(1)
    checked = 0
    for _from, to_dict in net.graph.items():
        for _to, lanes in to_dict.items():
            for _id, lane in enumerate(lanes):
                position = lane.position(rng.uniform(0, lane.length), rng.uniform(-1.5, 1.5))
                routes: list[list | None] = [None, [], [(_from, _to, _id)], [("nowhere", "else", None)]]
                for next_to, next_lanes in net.graph.get(_to, {}).items():
                    for next_id in (None, 0, len(next_lanes) - 1, len(next_lanes)):
                        routes.append([(_to, next_to, next_id)])
                        routes.append([(_from, _to, _id), (_to, next_to, next_id), (next_to, "x", None)])
                for route in routes:
                    fast_route = None if route is None else list(route)
                    stock_route = None if route is None else list(route)
                    try:
                        want: object = RoadNetwork.next_lane(net, (_from, _to, _id), stock_route, position)
                    except (KeyError, IndexError) as exc:
                        want = type(exc)
                    try:
                        got: object = net.next_lane((_from, _to, _id), fast_route, position)
                    except (KeyError, IndexError) as exc:
                        got = type(exc)
                    assert got == want and fast_route == stock_route, (route, got, want)
                    checked += 1
    assert checked > 500


def test_next_lane_answers_without_upstream_only_where_geometry_cannot_matter(monkeypatch):
    """Two lanes narrowing to one, then a dead end; and one lane widening to two. The speed layer answers the
    first two itself (the one lane, the current lane) and asks upstream where the closest of two lanes
    decides; every answer and route is upstream's."""
    net = FastRoadNetwork()
    for k in range(2):
        net.add_lane("a", "b", StraightLane([0.0, 4.0 * k], [50.0, 4.0 * k]))
    net.add_lane("b", "c", StraightLane([50.0, 2.0], [90.0, 2.0]))  # one lane after two
    net.add_lane("c", "d", StraightLane([90.0, 2.0], [120.0, 2.0]))  # then "d": a dead end
    for k in range(2):
        net.add_lane("d2", "e", StraightLane([0.0, 100.0 + 4.0 * k], [50.0, 100.0 + 4.0 * k]))
    net.add_lane("f", "d2", StraightLane([-40.0, 100.5], [0.0, 100.5]))  # one lane before two: nearer 0
    net.add_lane("g", "d2", StraightLane([-40.0, 103.5], [0.0, 103.5]))  # nearer lane 1
    upstream_calls = []
    stock_next_lane = RoadNetwork.next_lane

    def counted(self, *args, **kwargs):
        upstream_calls.append(args[0])
        return stock_next_lane(self, *args, **kwargs)

    cases = [
        (("a", "b", 1), [("a", "b", 1), ("b", "c", None)], np.array([49.0, 4.0]), ("b", "c", 0), False),
        (("a", "b", 0), [("b", "c", 1)], np.array([49.0, 0.0]), ("b", "c", 0), False),  # route's id ignored
        (("c", "d", 0), [("c", "d", 0)], np.array([119.0, 2.0]), ("c", "d", 0), False),  # popped, dead end
        (("c", "d", 0), None, np.array([119.0, 2.0]), ("c", "d", 0), False),
        (("f", "d2", 0), [("d2", "e", None)], np.array([-1.0, 100.0]), ("d2", "e", 0), True),  # geometry
        (("g", "d2", 0), [("d2", "e", None)], np.array([-1.0, 104.0]), ("d2", "e", 1), True),
    ]
    for current, route, position, expected, asks_upstream in cases:
        stock_route = None if route is None else list(route)
        want = stock_next_lane(net, current, stock_route, position)
        assert want == expected
        monkeypatch.setattr(RoadNetwork, "next_lane", counted)
        upstream_calls.clear()
        fast_route = None if route is None else list(route)
        got = net.next_lane(current, fast_route, position)
        monkeypatch.setattr(RoadNetwork, "next_lane", stock_next_lane)
        assert got == want and fast_route == stock_route, (current, route)
        assert bool(upstream_calls) == asks_upstream, (current, route)


def test_closest_lane_grid_leaves_out_only_lanes_beyond_the_margin(monkeypatch):
    """A lane outside the cell's list is only ever farther than the margin; at the margin it is scanned."""
    monkeypatch.setattr(fast, "GRID_CELL", 16.0)  # [m] the geometry below is drawn for these
    monkeypatch.setattr(fast, "GRID_MARGIN", 16.0)
    net = FastRoadNetwork()
    net.add_lane("a", "b", StraightLane([0.0, 0.0], [10.0, 0.0]))
    net.add_lane("c", "d", StraightLane([0.0, 40.0], [10.0, 0.0 + 40.0]))
    table = net.lane_table()
    near = table.near(5.0, 15.9)  # cell y in [0, 16), widened to [-16, 32]: the lane at y = 40 is out
    assert near is not None and near.indexes == [("a", "b", 0)]
    assert table.near(5.0, 17.0).indexes == table.indexes  # y in [16, 32), widened to [0, 48]: both
    for y in (15.9, 17.0, 20.0, 24.0, 31.9, -100.0):  # 20: an exact tie, the first lane wins as in stock
        for heading in (None, math.pi / 2, -math.pi):
            p = np.array([5.0, y])
            assert net.get_closest_lane_index(p, heading) == stock_closest(net, p, heading), (y, heading)
    degenerate = FastRoadNetwork()  # a NaN distance decides stock's argmin: no grid
    with np.errstate(invalid="ignore"):  # a zero-length lane's direction is 0 / 0
        degenerate.add_lane("a", "b", StraightLane([0.0, 0.0], [0.0, 0.0]))
    degenerate.add_lane("c", "d", StraightLane([0.0, 40.0], [10.0, 40.0]))
    assert degenerate.lane_table().boxes is None


@pytest.mark.parametrize("name", [n for n in list_towns() if n != PRIMARY_TOWN])
def test_closest_lane_matches_stock_on_other_towns(name):
    town = load_town(name)
    fast = town_network(town)
    for p, h in _queries(town, 1_000, seed=1)[::2]:
        assert fast.get_closest_lane_index(p, h) == stock_closest(fast, p, h)


def _tie_network(cls: type) -> RoadNetwork:
    """Exact ties (duplicated lanes, coincident ends), a SineLane (fallback class) and a full-circle arc."""
    net = cls()
    for a, b in (("a", "b"), ("c", "d"), ("a", "e")):
        net.add_lane(a, b, StraightLane([0.0, 0.0], [50.0, 0.0]))
    net.add_lane("b", "c", StraightLane([50.0, 0.0], [100.0, 0.0]))
    net.add_lane("b", "f", CircularLane([50.0, 20.0], 20.0, -math.pi / 2, 0.0, clockwise=True))
    net.add_lane("b", "g", CircularLane([50.0, 20.0], 20.0, -math.pi / 2, 0.0, clockwise=True))
    net.add_lane("x", "y", CircularLane([0.0, 60.0], 10.0, math.pi, -math.pi, clockwise=False))
    net.add_lane("s", "t", SineLane([0.0, 30.0], [80.0, 30.0], 2.0, 0.2, 0.0))
    return net


def test_closest_lane_ties_and_other_lane_classes():
    stock, fast = _tie_network(RoadNetwork), _tie_network(FastRoadNetwork)
    rng = np.random.default_rng(3)
    points = [np.array([50.0, 0.0]), np.array([0.0, 0.0]), np.array([25.0, 0.0]), np.array([-10.0, 60.0])]
    points += list(np.c_[rng.uniform(-20, 120, 3000), rng.uniform(-20, 80, 3000)])
    for p in points:
        for h in (None, 0.0, math.pi, -math.pi, float(rng.uniform(-4, 4))):
            assert fast.get_closest_lane_index(p, h) == stock.get_closest_lane_index(p, h), (p, h)
    assert fast.get_closest_lane_index(np.array([20.0, 0.0]), 0.0) == ("a", "b", 0)  # first of three ties


def _near_duplicate_pairs(seed: int, count: int) -> list[tuple[RoadNetwork, list[np.ndarray], float]]:
    """Two straight lanes a few ulps apart, in random directions, and points near them.

    Their distances differ in the last bits, so the winner depends on exact rounding: an approximation off by
    a few ulps picks the other lane for some of these points (asserted below, so the test keeps its teeth).
    """
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(count):
        p = rng.uniform(-300, 300, 2)
        d = rng.normal(size=2)
        d /= np.linalg.norm(d)
        length = rng.uniform(20, 200)
        q = p + np.spacing(p) * rng.integers(-2, 3, size=2)
        net = FastRoadNetwork()
        net.add_lane("a", "b", StraightLane(p, p + d * length))
        net.add_lane("c", "d", StraightLane(q, q + d * length))
        points = [p + d * rng.uniform(-5, length + 5) + rng.normal(size=2) * 3 for _ in range(40)]
        cases.append((net, points, math.atan2(d[1], d[0])))
    return cases


def test_closest_lane_last_bit_decisions():
    """The fast search agrees with stock where the winner hangs on the last bits of the distances.

    The teeth: a plain argmin over distances that are each a few ulps off picks the other lane for some of
    these points. The error is injected (seeded), not left to the machine: whether numpy's own vectorised
    arithmetic differs from upstream's in the last bit depends on the BLAS kernel and the CPU's FMA, and on
    some machines it does not differ at all.
    """
    rng = np.random.default_rng(11)
    naive_differs = 0
    for net, points, h in _near_duplicate_pairs(seed=8, count=150):
        table = net.lane_table()
        for p in points:
            for heading in (h, None):
                expected = stock_closest(net, p, heading)
                assert net.get_closest_lane_index(p, heading) == expected, (p, heading)
                approx = table.approximate_distances(float(p[0]), float(p[1]), heading)
                naive = approx + np.spacing(approx) * rng.integers(-4, 5, size=approx.shape)
                naive_differs += table.indexes[int(np.argmin(naive))] != expected
    assert naive_differs > 0


def test_closest_lane_cache_follows_add_lane_and_flag():
    net = FastRoadNetwork()
    net.add_lane("a", "b", StraightLane([0.0, 0.0], [10.0, 0.0]))
    p = np.array([5.0, 40.0])
    assert net.get_closest_lane_index(p, 0.0) == ("a", "b", 0)
    net.add_lane("a", "c", StraightLane([0.0, 40.0], [10.0, 40.0]))  # same from-node: graph size unchanged
    assert net.get_closest_lane_index(p, 0.0) == ("a", "c", 0)
    net.fast_paths = False
    assert net.get_closest_lane_index(p, 0.0) == ("a", "c", 0)
    nan = np.array([np.nan, 0.0])
    net.fast_paths = True
    assert net.get_closest_lane_index(nan, 0.0) == RoadNetwork.get_closest_lane_index(net, nan, 0.0)


# ------------------------------------------------------------------------------------------------------------
# neighbour_vehicles and the collision broad-phase, directly
# ------------------------------------------------------------------------------------------------------------


def _boundary_scene(town: Town, road: Road, seed: int) -> None:
    """Vehicles scattered over the town, several exactly on the on_lane boundaries of some lane."""
    rng = np.random.default_rng(seed)
    lanes = road.network.lanes_list()
    for k in range(40):
        lane = lanes[int(rng.integers(len(lanes)))]
        if k % 2:
            s = float(rng.choice([-lane.VEHICLE_LENGTH, lane.length + lane.VEHICLE_LENGTH, 0.0, lane.length]))
            lat = float(rng.choice([0.0, lane.width / 2 + 1, -(lane.width / 2 + 1)]))
        else:
            s, lat = float(rng.uniform(-10, lane.length + 10)), float(rng.uniform(-4, 4))
        v = Vehicle(road, lane.position(s, lat), float(lane.heading_at(s)), 5.0)
        road.vehicles.append(v)
    road.objects.append(Obstacle(road, lanes[0].position(3.0, 0.0)))
    road.objects.append(Landmark(road, lanes[1].position(3.0, 0.0)))


def test_neighbour_vehicles_matches_stock_on_every_lane():
    town = load_town(PRIMARY_TOWN)
    stock = Road(network=town_network(town, fast=False))
    fast = FastRoad(network=town_network(town))
    _boundary_scene(town, stock, seed=5)
    _boundary_scene(town, fast, seed=5)
    indexes = list(town.network.lanes_dict())  # type: ignore[attr-defined]
    for road in (stock, fast):
        road._probe = [(i, li) for i in range(len(road.vehicles)) for li in [None, *indexes[::3]]]
    for (i, li), (j, lj) in zip(stock._probe, fast._probe, strict=True):
        a = stock.neighbour_vehicles(stock.vehicles[i], li)
        b = fast.neighbour_vehicles(fast.vehicles[j], lj)
        ids = [(stock.vehicles + stock.objects).index(x) if x is not None else None for x in a]
        fast_ids = [(fast.vehicles + fast.objects).index(x) if x is not None else None for x in b]
        assert ids == fast_ids, (i, li)


def test_on_lane_filter_keeps_every_position_on_the_lane(monkeypatch):
    """Positions within a few ulps of the on_lane(margin=1) boundary of lanes in random directions."""
    rng = np.random.default_rng(9)
    lanes = []
    for _ in range(30):
        p, d = rng.uniform(-400, 400, 2), rng.normal(size=2)
        lanes.append(
            StraightLane(p, p + d / np.linalg.norm(d) * rng.uniform(10, 150), width=rng.uniform(3, 4))
        )
        clockwise = bool(rng.integers(2))
        phase, sweep = rng.uniform(-4, 4), rng.uniform(0.3, 6.0) * (1 if clockwise else -1)
        lanes.append(CircularLane(p, rng.uniform(5, 40), phase, phase + sweep, clockwise=clockwise))
    positions = []
    for lane in lanes:
        for s in (-lane.VEHICLE_LENGTH, lane.length + lane.VEHICLE_LENGTH, lane.length / 3):
            for lat in (lane.width / 2 + 1, -(lane.width / 2 + 1), 0.0):
                p = lane.position(s, lat)
                positions += [p + np.spacing(p) * rng.integers(-4, 5, size=2) for _ in range(12)]
    positions_arr = np.array(positions)
    scale = float(np.abs(positions_arr).max())
    # The teeth: a filter whose values are a few ulps off in the unlucky direction (a tolerance of minus
    # 8 ulps of the coordinates) drops some positions that are on the lane. Injected rather than left to
    # numpy's own rounding, which matches upstream's bit for bit on some CPUs and BLAS kernels.
    unlucky = -8 * float(np.spacing(scale))
    missed_by_unlucky_filter = 0
    for lane in lanes:
        on = np.array([lane.on_lane(p, margin=1) for p in positions_arr])
        mask = _maybe_on_lane(lane, positions_arr, scale)
        assert mask is not None and np.all(mask[on])
        with monkeypatch.context() as m:
            m.setattr(fast, "ABS_TOL", unlucky)
            m.setattr(fast, "REL_TOL", 0.0)
            bare = _maybe_on_lane(lane, positions_arr, scale)
        assert bare is not None
        missed_by_unlucky_filter += int(np.sum(on & ~bare))
    assert missed_by_unlucky_filter > 0


def test_precheck_candidates_keep_every_pair_on_the_radius(monkeypatch):
    """Pairs within an ulp or so of upstream's spherical pre-check radius.

    The teeth: a pre-check whose distances are a few ulps off in the unlucky direction (a tolerance of minus
    8 ulps of the largest radius) rejects some pairs stock keeps. Injected, not left to numpy's rounding.
    """
    rng = np.random.default_rng(7)
    dt = 0.1
    unlucky = -8 * float(np.spacing(16.0))  # radii here are below 8.1 m
    kept = missed_by_unlucky_check = 0
    for _ in range(3000):
        a = rng.uniform(0, 4, 2)
        u = rng.normal(size=2)
        u /= np.linalg.norm(u)
        diagonal = rng.uniform(1.0, 6.0, 2)
        speed = rng.uniform(-2, 20, 1)
        radius = (diagonal[0] + diagonal[1]) / 2 + speed[0] * dt
        b = a + u * radius
        positions = np.array([a, b])
        stock_keeps = not np.linalg.norm(b - a) > (diagonal[0] + diagonal[1]) / 2 + speed[0] * dt
        assert _precheck_candidates(positions, diagonal, speed, dt)[0, 1] or not stock_keeps
        kept += stock_keeps
        with monkeypatch.context() as m:
            m.setattr(fast, "ABS_TOL", unlucky)
            m.setattr(fast, "REL_TOL", 0.0)
            missed_by_unlucky_check += (
                stock_keeps and not _precheck_candidates(positions, diagonal, speed, dt)[0, 1]
            )
    assert kept > 0 and missed_by_unlucky_check > 0


def test_collision_pairs_in_stock_order():
    net = RoadNetwork.straight_road_network(lanes=3, length=200.0)
    road = FastRoad(network=net)
    rng = np.random.default_rng(7)
    dt = 0.1
    for _ in range(40):
        road.vehicles.append(
            Vehicle(
                road, rng.uniform([0, -5], [120, 15]), float(rng.uniform(-3, 3)), float(rng.uniform(-2, 20))
            )
        )
    road.objects += [
        Obstacle(road, road.vehicles[3].position + np.array([2.0, 0.0])),
        Landmark(road, [10.0, 2.0]),
    ]
    stock_order = [(a, b) for i, a in enumerate(road.vehicles) for b in road.vehicles[i + 1 :] + road.objects]
    needed = [
        (a, b)
        for a, b in stock_order
        if not np.linalg.norm(b.position - a.position) > (a.diagonal + b.diagonal) / 2 + a.speed * dt
    ]
    got = list(road._collision_pairs(dt))
    position = {(id(a), id(b)): k for k, (a, b) in enumerate(stock_order)}
    keys = [position[(id(a), id(b))] for a, b in got]
    assert keys == sorted(keys)  # a subsequence of stock order
    assert {(id(a), id(b)) for a, b in needed} <= {(id(a), id(b)) for a, b in got}
    assert len(got) < len(stock_order) / 4  # and the broad-phase does prune
    road.fast_paths = False
    assert [(id(a), id(b)) for a, b in road._collision_pairs(dt)] == [(id(a), id(b)) for a, b in stock_order]


def test_dense_collisions_match_stock():
    net = RoadNetwork.straight_road_network(lanes=4, length=100.0)
    rng = np.random.default_rng(11)
    specs = [(rng.uniform([0, -2], [40, 14]), rng.uniform(-3.2, 3.2), rng.uniform(0, 15)) for _ in range(30)]
    roads = []
    for cls in (Road, FastRoad):
        road = cls(network=net)
        road.vehicles = [Vehicle(road, p, float(h), float(s)) for p, h, s in specs]
        road.objects = [Obstacle(road, [20.0, 4.0]), Landmark(road, [30.0, 8.0])]
        roads.append(road)
    for _ in range(30):
        for road in roads:
            road.act()
            road.step(0.1)
        assert np.array_equal(road_state(roads[0]), road_state(roads[1]))
        assert [o.hit for o in roads[0].objects] == [o.hit for o in roads[1].objects]
    assert road_state(roads[0])[:, 4].sum() > 2  # the scene does exercise collisions


def test_mro_guard_and_fast_class():
    with pytest.raises(TypeError, match=r"RegulatedRoad\.step"):

        class Bad(FastRoadMixin, RegulatedRoad):
            pass

    fast_regulated = fast_class(RegulatedRoad)
    assert fast_regulated.__mro__[1:4] == (RegulatedRoad, FastRoadMixin, Road)
    assert fast_class(fast_regulated) is fast_regulated
    assert fast_class(RoadNetwork) is FastRoadNetwork
    with pytest.raises(TypeError):
        fast_class(int)


# ------------------------------------------------------------------------------------------------------------
# Whole trajectories
# ------------------------------------------------------------------------------------------------------------


def _run_env(env_id: str, config: dict, seed: int, steps: int, fast: bool) -> list[np.ndarray]:
    env = gym.make(env_id, config=config)
    env.reset(seed=seed)
    road = env.unwrapped.road
    if fast:
        with_fast_paths(road)
        assert isinstance(road, FastRoadMixin) and isinstance(road.network, FastNetworkMixin)
    env.action_space.seed(seed)
    frames = []
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        frames.append(road_state(road))
        frames.append(np.asarray(obs, dtype=float))
        if terminated or truncated:
            break
    env.close()
    return frames


@pytest.mark.parametrize(
    ("env_id", "config", "steps"),
    [
        ("highway-v0", {"vehicles_count": 25, "simulation_frequency": 10, "policy_frequency": 10}, 60),
        ("intersection-v1", {"simulation_frequency": 10, "policy_frequency": 10}, 80),
        ("intersection-v1", {"initial_vehicle_count": 14, "spawn_probability": 0.9}, 8),
        ("roundabout-v0", {"simulation_frequency": 10, "policy_frequency": 10}, 60),
    ],
)
def test_stock_envs_identical_with_fast_paths(env_id, config, steps):
    stock = _run_env(env_id, config, seed=4, steps=steps, fast=False)
    fast = _run_env(env_id, config, seed=4, steps=steps, fast=True)
    assert len(stock) == len(fast)
    for k, (a, b) in enumerate(zip(stock, fast, strict=True)):
        assert np.array_equal(a, b), f"frame {k // 2} differs"


def _town_scene(road: Road, town: Town, seed: int, n_vehicles: int = 15) -> None:
    rng = np.random.RandomState(seed)
    edges = town.road_edges()
    nodes = sorted(town.network.graph)  # type: ignore[attr-defined]
    placed: list[np.ndarray] = []
    while len(road.vehicles) < n_vehicles:
        _from, _to = edges[rng.randint(len(edges))]
        lanes = road.network.graph[_from][_to]
        lane_id = rng.randint(len(lanes))
        lane = lanes[lane_id]
        s = rng.uniform(5.0, max(lane.length - 5.0, 6.0))
        p = lane.position(s, 0.0)
        if any(np.linalg.norm(p - q) < 12.0 for q in placed):
            continue
        placed.append(p)
        v = PinnedIDM(road, p, heading=lane.heading_at(s), speed=rng.uniform(2.0, 10.0))
        v.plan_route_to(nodes[rng.randint(len(nodes))])
        road.vehicles.append(v)
    lanes = road.network.lanes_list()
    road.objects.append(Obstacle(road, lanes[rng.randint(len(lanes))].position(8.0, 0.0)))
    road.objects.append(Obstacle(road, lanes[rng.randint(len(lanes))].position(12.0, 0.5)))
    road.objects.append(Landmark(road, lanes[rng.randint(len(lanes))].position(10.0, 0.0)))


def _run_town(fast: bool | None, seed: int, frames: int = 300, dt: float = 0.1) -> list[np.ndarray]:
    """fast=None: stock Road and stock lane search; True/False: the fast classes with that flag."""
    town = load_town(PRIMARY_TOWN)
    if fast is None:
        road: Road = Road(network=town_network(town, fast=False), np_random=np.random.RandomState(seed))
    else:
        road = FastRoad(network=town_network(town, fast), np_random=np.random.RandomState(seed))
        road.fast_paths = fast
    _town_scene(road, town, seed)
    out = [road_state(road)]
    for _ in range(frames):
        road.act()
        road.step(dt)
        out.append(road_state(road))
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_town_traffic_identical_with_fast_paths(seed):
    stock = _run_town(None, seed)
    fast = _run_town(True, seed)
    for k, (a, b) in enumerate(zip(stock, fast, strict=True)):
        assert np.array_equal(a, b), f"frame {k} differs"
    travelled = np.abs(stock[-1][:, :2] - stock[0][:, :2]).sum()
    assert travelled > 500.0  # the traffic did move


def test_town_traffic_identical_with_flag_off():
    stock = _run_town(None, 2, frames=100)
    off = _run_town(False, 2, frames=100)
    assert all(np.array_equal(a, b) for a, b in zip(stock, off, strict=True))


def test_deepcopy_keeps_fast_network_consistent():
    town = load_town(PRIMARY_TOWN)
    road = FastRoad(network=town_network(town))
    _town_scene(road, town, seed=3)
    road.network.get_closest_lane_index(np.zeros(2), 0.0)  # build the table
    v = copy.deepcopy(road.vehicles[0])
    assert v.road.network.lane_table().lanes[0] is v.road.network.lanes_list()[0]
    v.step(0.1)
    assert v.lane_index == stock_closest(road.network, v.position, v.heading)
