"""Route scenarios: placement on the route, triggering, determinism, and refusal of unfit routes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dtcp_bench.errors import RouteError
from dtcp_bench.types import ActorKind
from dtcp_bench.world.actors import Pedestrian, ScriptedCyclist, StaticObstacle, TownVehicle
from dtcp_bench.world.env import RouteDriveEnv
from dtcp_bench.world.route import parse_route_request

QUIET = {"vehicles": 0, "cyclists": 0, "pedestrians": 0, "render_camera": False}
# town03_arterial: from the west terminal straight along the 2-lane avenue, then left at B1
AVENUE = {"town": "town03_arterial", "start": ["T_W.E.out", "S1.W.in"], "turns": ["straight", "left"]}
TURNING = {"town": "town03_arterial", "start": ["T_W.E.out", "S1.W.in"], "turns": ["right", "left"]}


def make_env() -> RouteDriveEnv:
    return RouteDriveEnv(config=QUIET)


def pursue(env: RouteDriveEnv, steps: int, speed: float = 7.0) -> list[dict]:
    """A blind route follower (no braking for anything), to carry the ego into each scenario."""
    events = []
    for _ in range(steps):
        ego, route = env.road.ego, env.route
        target = route.points[min(env._progress_index + 6, len(route.points) - 1)]
        d = target - ego.position
        angle = (math.atan2(d[1], d[0]) - ego.heading + math.pi) % (2 * math.pi) - math.pi
        throttle = 0.5 if ego.speed < speed else 0.0
        _, _, term, trunc, info = env.step(np.array([throttle, 0.0, float(np.clip(2 * angle, -1, 1))]))
        events += info["events"]
        if term or trunc:
            break
    return events


def scenario_actors(env: RouteDriveEnv, cls) -> list:
    return [a for a in env.road.vehicles + env.road.objects if type(a) is cls]


def test_obstacle_stands_at_its_route_position_with_the_lateral_offset():
    env = make_env()
    env.reset(seed=0, options={"route": {**AVENUE, "scenarios": [{"kind": "obstacle_in_lane", "at": 100.0}]}})
    (ob,) = scenario_actors(env, StaticObstacle)
    i = env.route.index_at(100.0)
    h = env.route.headings[i]
    expected = env.route.points[i] + 1.6 * np.array([-math.sin(h), math.cos(h)])
    np.testing.assert_allclose(ob.position, expected, atol=1e-9)
    assert (ob.LENGTH, ob.WIDTH) == (4.5, 1.9)
    hits = [e for e in pursue(env, 250) if e["kind"] == "collision"]
    assert hits and hits[0]["other_kind"] == ActorKind.OBSTACLE.value  # a blind driver hits it: layout


def test_occluded_walker_appears_only_when_triggered_and_crosses():
    env = make_env()
    env.reset(
        seed=0, options={"route": {**AVENUE, "scenarios": [{"kind": "pedestrian_occluded", "at": 120.0}]}}
    )
    assert len(scenario_actors(env, StaticObstacle)) == 1  # the van is there from the start
    assert not scenario_actors(env, Pedestrian)
    while env.route.cumulative[env._progress_index] < 120.0 - 18.0 - 1.0:
        pursue(env, 1)
    assert not scenario_actors(env, Pedestrian)
    pursue(env, 3)
    (walker,) = scenario_actors(env, Pedestrian)
    start = walker.position.copy()
    for _ in range(10):
        env.step(np.array([0.0, 1.0, 0.0]))
    assert np.linalg.norm(walker.position - start) == pytest.approx(1.8 * 1.0, abs=0.2)  # 1.8 m/s for 1 s


def test_cyclist_waits_past_the_turn_and_crosses_the_road():
    env = make_env()
    env.reset(
        seed=0, options={"route": {**TURNING, "scenarios": [{"kind": "cyclist_after_turn", "at": 20.0}]}}
    )
    item = env.scenarios.items[0]
    for _ in range(400):
        pursue(env, 1)
        if item.triggered:
            break
    (bike,) = scenario_actors(env, ScriptedCyclist)
    assert bike.kind == ActorKind.CYCLIST and (bike.LENGTH, bike.WIDTH) == (1.8, 0.7)
    # it waits 8 m past the end of the right-turn connector, beyond the right kerb, facing across the road
    turn = next(k for k, e in enumerate(env.route.edges) if env.town.edges[e].kind == "connector")
    i = env.route.index_at(env.route.edge_start_s(turn + 1) + 8.0)
    h = env.route.headings[i]
    across = np.array([-math.sin(h), math.cos(h)])
    offset = bike.position - env.route.points[i]
    assert (
        float(offset @ across) > env.town.lane_width / 2
    )  # on the right, past the kerb (it has moved 0.4 m)
    assert abs(math.cos(bike.heading - h)) < 1e-6  # perpendicular to the road
    start = bike.position.copy()
    for _ in range(5):
        env.step(np.array([0.0, 1.0, 0.0]))
    assert float((bike.position - start) @ across) == pytest.approx(-4.0 * 0.5, abs=1e-6)  # 4 m/s to the left


@pytest.mark.parametrize(
    ("scenario", "spawned"),
    [
        ({"kind": "lead_vehicle_brake", "at": 150.0}, 1),
        ({"kind": "cut_in", "at": 150.0}, 1),
        ({"kind": "red_light_runner", "at": 50.0}, 1),
        ({"kind": "unprotected_left_turn", "at": 10.0, "vehicles": 3}, 3),
    ],
)
def test_moving_scenarios_spawn_their_vehicles_when_triggered(scenario, spawned):
    env = make_env()
    env.reset(seed=0, options={"route": {**AVENUE, "scenarios": [scenario]}})
    assert not scenario_actors(env, TownVehicle)
    pursue(env, 400)
    status = env.scenarios.status()
    assert status[0]["triggered"]
    total = sum(1 for it in env.scenarios.items for a in it.actors if isinstance(a, TownVehicle))
    assert total == spawned


def test_lead_vehicle_brakes_hard_at_its_point():
    env = make_env()
    env.reset(
        seed=0, options={"route": {**AVENUE, "scenarios": [{"kind": "lead_vehicle_brake", "at": 150.0}]}}
    )
    pursue(env, 200)
    item = env.scenarios.items[0]
    assert item.data["phase"] in {"brake", "hold"} or item.done


def test_scenarios_are_deterministic_from_the_seed():
    def run(seed):
        env = make_env()
        env.reset(
            seed=seed, options={"route": {**AVENUE, "scenarios": [{"kind": "red_light_runner", "at": 50.0}]}}
        )
        pursue(env, 150)
        return [(a.actor_id, *np.round(a.position, 9)) for it in env.scenarios.items for a in it.actors]

    assert run(3) == run(3)


@pytest.mark.parametrize(
    ("scenario", "route", "message"),
    [
        ({"kind": "obstacle_in_lane", "at": 5000.0}, AVENUE, "route.scenarios.0.at"),
        ({"kind": "cut_in", "at": 300.0}, TURNING, "multi-lane"),
        ({"kind": "unprotected_left_turn", "at": 300.0}, TURNING, "no suitable junction"),
    ],
)
def test_routes_that_cannot_host_a_scenario_are_refused(scenario, route, message):
    env = make_env()
    with pytest.raises(RouteError, match=message):
        env.reset(seed=0, options={"route": {**route, "scenarios": [scenario]}})


def test_unknown_scenario_kind_gets_a_suggestion():
    with pytest.raises(RouteError, match='Did you mean "cut_in"'):
        parse_route_request(
            {"town": "town01_grid", "scenarios": [{"kind": "cut_inn", "at": 10.0}]}, "suite.toml"
        )
    with pytest.raises(
        RouteError, match=r"suite\.toml: key 'route\.scenarios\.0\.speed': expected a known key"
    ):
        parse_route_request({"scenarios": [{"kind": "cut_in", "at": 10.0, "speed": 3}]}, "suite.toml")


@pytest.mark.parametrize("suite_name", ["smoke", "train", "val", "lav", "lav-hard"])
def test_every_shipped_suite_route_builds_with_its_scenarios(suite_name):
    from dtcp_bench.world.suite import load_suite

    env = make_env()
    suite = load_suite(suite_name)
    for _route_id, request in suite.routes:
        env.reset(seed=0, options={"route": request})
        assert len(env.scenarios.items) == len(request.scenarios)
