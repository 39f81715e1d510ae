"""Route suites: the shipped suites' composition, the TOML format (defaults, weather repeats), its errors."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from dtcp_bench.errors import RouteError, UnknownNameError
from dtcp_bench.types import JunctionKind, RoadOption, Weather
from dtcp_bench.world.route import edges_for_request, plan_route
from dtcp_bench.world.suite import (
    RouteSuite,
    list_suites,
    load_suite,
    parse_suite_dict,
    route_junctions,
    suite_hash,
)
from dtcp_bench.world.town import load_town

SHIPPED = ["lav", "lav-hard", "smoke", "train", "val", "select"]
HELDOUT = {"town05_mixed", "town06_ring"}
SELECTION = {"town07_boulevard", "town08_loop"}
TRAINING = {"town01_grid", "town02_stops", "town03_arterial", "town04_suburb"}
WEATHERS = {w.value for w in Weather}

# A minimal valid suite: 190 m through one signalised junction of town01_grid.
ROUTE = """
[[routes]]
id = "r0"
town = "town01_grid"
start = ["T_W.E.out", "A1.W.in"]
turns = ["right"]
weather = "ClearNoon"
"""


def write_suite(tmp_path: Path, body: str, name: str = "mini") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\ndescription = "test suite"\n{body}')
    return path


def route_error(tmp_path: Path, body: str) -> RouteError:
    path = write_suite(tmp_path, body)
    with pytest.raises(RouteError) as info:
        load_suite(path)
    assert str(path) in str(info.value)  # every message names the file
    return info.value


@pytest.fixture(scope="module")
def suites() -> dict[str, RouteSuite]:
    return {name: load_suite(name) for name in SHIPPED}


# ------------------------------------------------------------------------------------------------------------
# Shipped suites
# ------------------------------------------------------------------------------------------------------------


def test_every_shipped_suite_loads(suites: dict[str, RouteSuite]) -> None:
    assert set(SHIPPED) <= set(list_suites())
    for name, suite in suites.items():
        assert suite.name == name
        assert len(suite) > 0
        assert len(set(suite.ids)) == len(suite.ids)
        for route_id, request in suite:
            assert request.id == route_id
            assert request.town is not None and request.weather is not None
            assert request.start is not None or request.edges is not None or request.waypoints is not None


def test_lav_is_16_runs_of_4_heldout_paths_by_4_weathers(suites: dict[str, RouteSuite]) -> None:
    for name in ("lav", "lav-hard"):
        suite = suites[name]
        assert len(suite) == 16
        assert set(suite.towns) == HELDOUT
        paths: dict[tuple, set[str]] = {}
        for route_id, request in suite:
            assert 800.0 <= suite.lengths[route_id] <= 1500.0
            assert request.weather is not None
            paths.setdefault((request.town, request.start, tuple(request.turns)), set()).add(
                request.weather.value
            )
        assert len(paths) == 4
        assert all(weathers == WEATHERS for weathers in paths.values())
    assert suites["lav"].ids == suites["lav-hard"].ids  # lav-hard is lav plus scenarios
    lav_kinds = {sc.kind for _, r in suites["lav"] for sc in r.scenarios}
    assert lav_kinds == {"obstacle_in_lane", "pedestrian_occluded", "cyclist_after_turn"}
    hard_kinds = {sc.kind for _, r in suites["lav-hard"] for sc in r.scenarios}
    assert hard_kinds > lav_kinds


def test_lav_scenarios_are_spread_and_placed_where_they_make_sense(suites: dict[str, RouteSuite]) -> None:
    for name in ("lav", "lav-hard"):
        suite = suites[name]
        for route_id, request in suite:
            ats = sorted(sc.at for sc in request.scenarios)
            assert len(ats) >= 3, route_id
            assert all(b - a >= 40.0 for a, b in itertools.pairwise(ats)), route_id
            town = load_town(request.town or "")
            planned = plan_route(town, town.route_from_turns(request.start, list(request.turns)))  # type: ignore[arg-type]
            passes = route_junctions(town, planned)
            for sc in request.scenarios:
                after = next(
                    (j for j in passes if j.s_enter >= sc.at), None
                )  # the next junction after ``at``
                if sc.kind in ("cyclist_after_turn", "unprotected_left_turn", "red_light_runner"):
                    assert after is not None, (route_id, sc)
                if sc.kind == "cyclist_after_turn":
                    assert after is not None and after.turn in (RoadOption.LEFT, RoadOption.RIGHT), (
                        route_id,
                        sc,
                    )
                elif sc.kind == "unprotected_left_turn":
                    assert after is not None and after.turn == RoadOption.LEFT, (route_id, sc)
                elif sc.kind == "red_light_runner":
                    assert after is not None and after.kind == JunctionKind.SIGNALISED, (route_id, sc)
                elif sc.kind == "cut_in":
                    lane = planned.lanes[int(planned.edge_index[planned.index_at(sc.at)])]
                    assert len(town.network.graph[lane[0]][lane[1]]) >= 2, (route_id, sc)


def test_the_selection_suite_is_in_towns_neither_trained_on_nor_held_out(
    suites: dict[str, RouteSuite],
) -> None:
    select = suites["select"]
    assert set(select.towns) == SELECTION
    assert not SELECTION & (TRAINING | HELDOUT)
    assert {load_town(t).spec.split for t in select.towns} == {"select"}
    assert len(select) == 6 and all(500.0 <= length <= 1300.0 for length in select.lengths.values())
    # the held-out towns' character: roundabouts, uncontrolled junctions, two-lane roads above 50 km/h
    towns = [load_town(t) for t in SELECTION]
    kinds = {j.kind.value for town in towns for j in town.junctions.values()}
    assert {"roundabout", "uncontrolled", "signalised", "stop"} <= kinds
    assert max(r.speed_limit or 0.0 for town in towns for r in town.spec.roads if r.lanes == 2) >= 16.7


def test_training_suites_use_training_towns_only(suites: dict[str, RouteSuite]) -> None:
    for name in ("train", "val", "smoke"):
        assert set(suites[name].towns) <= TRAINING, name
    train = suites["train"]
    assert len(train) >= 24
    assert set(train.towns) == TRAINING
    assert {r.weather.value for _, r in train if r.weather} == WEATHERS
    assert all(300.0 <= length <= 900.0 for length in train.lengths.values())
    kinds = {sc.kind for _, r in train for sc in r.scenarios}
    assert {"obstacle_in_lane", "pedestrian_occluded", "cyclist_after_turn"} < kinds
    path = lambda r: (r.town, r.start, tuple(r.turns))  # noqa: E731
    assert not {path(r) for _, r in suites["val"]} & {path(r) for _, r in train}
    assert len(suites["smoke"]) == 2
    assert all(150.0 <= length <= 250.0 for length in suites["smoke"].lengths.values())


def test_hash_is_stable_and_tracks_route_changes(tmp_path: Path) -> None:
    assert suite_hash(load_suite("lav")) == suite_hash(load_suite("lav"))
    assert suite_hash(load_suite("lav")) != suite_hash(load_suite("lav-hard"))
    base = suite_hash(load_suite(write_suite(tmp_path, ROUTE)))
    assert base == suite_hash(load_suite(write_suite(tmp_path, ROUTE)))
    assert len(base) == 64
    assert base != suite_hash(load_suite(write_suite(tmp_path, ROUTE.replace("ClearNoon", "CloudySunset"))))
    assert base != suite_hash(load_suite(write_suite(tmp_path, ROUTE + "vehicles = 3\n")))
    # prose does not count
    text = write_suite(tmp_path, ROUTE).read_text().replace("test suite", "other words")
    (tmp_path / "mini.toml").write_text(text)
    assert base == suite_hash(load_suite(tmp_path / "mini.toml"))


# ------------------------------------------------------------------------------------------------------------
# Format
# ------------------------------------------------------------------------------------------------------------


def test_defaults_apply_unless_the_route_sets_the_key(tmp_path: Path) -> None:
    body = (
        '[defaults]\nvehicles = 7\npedestrians = 3\ntown = "town01_grid"\n'
        + ROUTE.replace('town = "town01_grid"\n', "")
        + ROUTE.replace('"r0"', '"r1"')
        + "vehicles = 1\n"
    )
    suite = load_suite(write_suite(tmp_path, body))
    r0, r1 = suite.route("r0"), suite.route("r1")
    assert (r0.vehicles, r0.pedestrians, r0.town) == (7, 3, "town01_grid")
    assert (r1.vehicles, r1.pedestrians) == (1, 3)


def test_repeat_weathers_expands_one_route_per_weather(tmp_path: Path) -> None:
    body = ROUTE.replace('weather = "ClearNoon"', 'repeat_weathers = ["HardRainNight", "ClearNoon"]')
    suite = load_suite(write_suite(tmp_path, body))
    assert suite.ids == ["r0_HardRainNight", "r0_ClearNoon"]
    assert [r.weather for _, r in suite] == [Weather.HARD_RAIN_NIGHT, Weather.CLEAR_NOON]
    # from [defaults], overridden by a route's own weather
    body = (
        '[defaults]\nrepeat_weathers = ["SoftRainDawn", "CloudySunset"]\n'
        + ROUTE
        + ROUTE.replace('"r0"', '"r1"').replace('weather = "ClearNoon"\n', "")
    )
    suite = load_suite(write_suite(tmp_path, body))
    assert suite.ids == ["r0", "r1_SoftRainDawn", "r1_CloudySunset"]


def test_scenario_params_and_length(tmp_path: Path) -> None:
    body = (
        ROUTE + '[[routes.scenarios]]\nkind = "pedestrian_occluded"\nat = 120.0\nparams = { side = "left" }\n'
    )
    suite = load_suite(write_suite(tmp_path, body))
    (sc,) = suite.route("r0").scenarios
    assert sc.kind == "pedestrian_occluded" and sc.side == "left" and sc.at == 120.0  # type: ignore[union-attr]
    town = load_town("town01_grid")
    request = suite.route("r0")
    planned = plan_route(
        town, edges_for_request(town, request, np.random.default_rng(0), (0.0, 0.0)), start_s=5.0
    )
    assert suite.lengths["r0"] == pytest.approx(planned.length)


def test_unknown_suite_name_suggests() -> None:
    with pytest.raises(UnknownNameError, match='Did you mean "lav"'):
        load_suite("lavv")


# ------------------------------------------------------------------------------------------------------------
# Errors: each names the file and the key
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "key", "hint"),
    [
        (ROUTE + "vehicls = 3\n", "routes.0.vehicls", 'Did you mean "vehicles"'),
        ("nmae = 1\n" + ROUTE, "nmae", 'Did you mean "name"'),
        ("[defaults]\npedestrains = 1\n" + ROUTE, "defaults.pedestrains", 'Did you mean "pedestrians"'),
        (ROUTE.replace("town01_grid", "town01_gird"), "routes.0.town", 'Did you mean "town01_grid"'),
        (
            ROUTE + '[[routes.scenarios]]\nkind = "obstacle_in_lan"\nat = 50.0\n',
            "routes.0.scenarios.0.kind",
            'Did you mean "obstacle_in_lane"',
        ),
        (
            ROUTE + '[[routes.scenarios]]\nkind = "cut_in"\nat = 50.0\nparams = { sped_margin = 1.0 }\n',
            "routes.0.scenarios.0.params.sped_margin",
            'Did you mean "speed_margin"',
        ),
        (
            ROUTE + '[[routes.scenarios]]\nkind = "cut_in"\nat = 50.0\nspeed_margin = 1.0\n',
            "routes.0.scenarios.0.speed_margin",
            "params",
        ),
        (ROUTE + ROUTE, "routes.1.id", "routes.0"),
        (ROUTE.replace('"right"', '"left"'), "routes.0.turns.0", "possible"),
        (
            ROUTE.replace('["T_W.E.out", "A1.W.in"]', '["T_W.E.out", "A1.W.inn"]'),
            "routes.0.start",
            "Did you mean",
        ),
        (
            ROUTE.replace(
                'start = ["T_W.E.out", "A1.W.in"]\nturns = ["right"]',
                "waypoints = [[-60.0, 1.75], [0.0, 60.0], [40.0, 40.0]]",
            ),
            "routes.0.waypoints.2",
            "off the road",
        ),
        (
            ROUTE + '[[routes.scenarios]]\nkind = "obstacle_in_lane"\nat = 5000.0\n',
            "routes.0.scenarios.0.at",
            "length",
        ),
        (ROUTE.replace('start = ["T_W.E.out", "A1.W.in"]\nturns = ["right"]\n', ""), "routes.0", "random"),
        (
            ROUTE.replace('weather = "ClearNoon"', 'weather = "ClearNight"'),
            "routes.0.weather",
            "Did you mean",
        ),
        (
            ROUTE.replace('weather = "ClearNoon"', 'repeat_weathers = ["ClearNoon", "SoftRainDusk"]'),
            "routes.0.repeat_weathers.1",
            'Did you mean "SoftRainDawn"',
        ),
        (
            ROUTE.replace(
                'start = ["T_W.E.out", "A1.W.in"]\nturns = ["right"]',
                'edges = [["T_W.E.out", "A1.W.in"], ["A2.E.out", "A3.W.in"]]',
            ),
            "routes.0.edges.1",
            "",
        ),
        ('[defaults]\nstart = ["T_W.E.out", "A1.W.in"]\n' + ROUTE, "defaults.start", ""),
        (ROUTE.replace('"r0"', '"r 0"'), "routes.0.id", ""),
    ],
    ids=lambda v: v if isinstance(v, str) and v.startswith(("routes", "defaults", "nmae")) else "",
)
def test_malformed_suites_name_file_and_key(tmp_path: Path, body: str, key: str, hint: str) -> None:
    err = route_error(tmp_path, body)
    assert err.key == key, str(err)
    assert f"key '{key}'" in str(err)
    assert hint in str(err)


def test_name_must_match_the_file(tmp_path: Path) -> None:
    path = tmp_path / "mini.toml"
    path.write_text('name = "other"\n' + ROUTE)
    with pytest.raises(RouteError, match="key 'name'"):
        load_suite(path)
    with pytest.raises(RouteError, match="key 'routes'"):
        parse_suite_dict({"name": "x", "routes": []})
