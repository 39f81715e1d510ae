"""The route environment: spaces, action mapping, determinism, events, collision log, traffic rules."""

from __future__ import annotations

import hashlib
import json
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from highway_env.road.lane import AbstractLane, CircularLane

from dtcp_bench.errors import ConfigError
from dtcp_bench.sensors.camera import ACTOR_REACH
from dtcp_bench.types import ActorKind, JunctionKind, LightState, RoadOption
from dtcp_bench.world.actors import Pedestrian, StaticObstacle, TownVehicle, actor_kind
from dtcp_bench.world.env import (
    MAX_ACCELERATION,
    MAX_DECELERATION,
    MAX_STEERING_ANGLE,
    MIN_ACTORS_FOR_NUMPY_CORNERS,
    RouteDriveEnv,
    _StopServed,
    control_to_vehicle_action,
    resolve_config,
)
from dtcp_bench.world.scene import ActorSnapshot, SceneSnapshot
from dtcp_bench.world.town import list_towns, load_town
from dtcp_bench.world.traffic import SignalPlan

QUIET = {"vehicles": 0, "cyclists": 0, "pedestrians": 0}


def lite_env(**config) -> RouteDriveEnv:
    return RouteDriveEnv(config={"preset": "lite", **config})


@pytest.mark.parametrize("env_id", ["dtcp_bench/RouteDriveLite-v0", "dtcp_bench/RouteDrive-v0"])
def test_check_env_passes_on_every_registered_id(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_observation_matches_space_and_documented_keys():
    env = lite_env()
    obs, info = env.reset(seed=3)
    assert set(obs) == {"image", "speed", "command", "target_point"}
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["image"].max() > 0  # never a black frame
    assert env.observation_space.contains(obs)
    assert 1 <= obs["command"] <= 6
    assert {"route_progress_m", "route_length_m", "events", "weather", "seed"} <= set(info)


def test_action_mapping_is_the_documented_one():
    a = control_to_vehicle_action(np.array([1.0, 0.0, -1.0]))
    assert a == {"acceleration": MAX_ACCELERATION, "steering": -MAX_STEERING_ANGLE}
    b = control_to_vehicle_action(np.array([0.5, 0.25, 0.5]))
    assert b["acceleration"] == pytest.approx(0.5 * MAX_ACCELERATION - 0.25 * MAX_DECELERATION)
    assert b["steering"] == pytest.approx(0.5 * MAX_STEERING_ANGLE)


def test_full_throttle_accelerates_and_braking_never_reverses():
    env = lite_env(**QUIET)
    env.reset(seed=0)
    for _ in range(10):  # 1 s at 10 Hz
        env.step(np.array([1.0, 0.0, 0.0]))
    assert env.road.ego.speed == pytest.approx(MAX_ACCELERATION * 1.0, rel=1e-6)
    for _ in range(20):
        env.step(np.array([0.0, 1.0, 0.0]))
    assert env.road.ego.speed == 0.0


def test_malformed_actions_are_refused():
    env = lite_env(**QUIET)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="3 finite numbers"):
        env.step(np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="3 finite numbers"):
        env.step(np.array([1.0, 0.0]))


def test_unknown_config_key_is_refused_with_suggestion():
    with pytest.raises(Exception, match='Did you mean "vehicles"'):
        resolve_config({"vehicle": 3})


# sha256 of json.dumps(resolve_config(...)) before the config became pydantic models: results manifests hash
# this dict, so its key order, its values and their int/float types must never change by accident
RESOLVED_CONFIG_SHA256 = {
    "default": "af9e3c13fb2874c7bdd60dc8929bf9c99879ef44b31ff7d9f5b3ffb8627468c9",
    "lite": "7bf42c00005ec9465a84e3c95b34c6c7e68549977acfaddd5789c44f5774f4fd",
}


@pytest.mark.parametrize("preset", sorted(RESOLVED_CONFIG_SHA256))
def test_resolved_config_is_the_same_dict_as_ever(preset):
    resolved = json.dumps(resolve_config({"preset": preset}), sort_keys=False)
    assert hashlib.sha256(resolved.encode()).hexdigest() == RESOLVED_CONFIG_SHA256[preset]


def test_config_values_are_kept_as_given_and_nested_tables_merge():
    resolved = resolve_config({"start_offset": 5, "route_length": (100, 200), "camera": {"width": 96}})
    assert resolved["start_offset"] == 5 and type(resolved["start_offset"]) is int
    assert resolved["route_length"] == (100, 200)
    camera = {"width": 96, "height": 128, "pixels_per_metre": 3.0, "ego_row_fraction": 0.8}
    assert resolved["camera"] == camera
    assert list(resolved) == list(resolve_config(None))


@pytest.mark.parametrize(
    ("overrides", "key", "words"),
    [
        ({"camera": {"widht": 96}}, "camera.widht", 'Did you mean "width"'),
        ({"vehicles": "3"}, "vehicles", "expected an integer"),
        ({"bev": {"size": 2.5}}, "bev.size", "expected an integer"),
        ({"render_camera": "yes"}, "render_camera", "expected true or false"),
        ({"simulation_frequency": 15}, "simulation_frequency", "a multiple of policy_frequency"),
    ],
)
def test_bad_config_values_are_refused_naming_the_key(overrides, key, words):
    with pytest.raises(ConfigError, match=words) as info:
        resolve_config(overrides)
    assert info.value.key == key


def _rollout(seed: int, steps: int, **config):
    env = lite_env(**config)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    images, states = [obs["image"].copy()], []
    for _ in range(steps):
        action = np.array([rng.uniform(0.2, 0.8), 0.0, rng.uniform(-0.05, 0.05)])
        obs, *_ = env.step(action)
        images.append(obs["image"].copy())
        states.append([(v.actor_id, *v.position, v.heading, v.speed) for v in env.road.vehicles])
    return np.array(images), states


def test_same_seed_and_actions_give_identical_observations_and_trajectories():
    a_img, a_states = _rollout(5, 40)
    b_img, b_states = _rollout(5, 40)
    assert np.array_equal(a_img, b_img)
    assert a_states == b_states
    c_img, _ = _rollout(6, 5)
    assert not np.array_equal(a_img[:6], c_img)


def test_speed_layer_gives_bitwise_identical_trajectories_to_stock():
    fast_img, fast_states = _rollout(11, 60, fast_paths=True, vehicles=10, pedestrians=6)
    stock_img, stock_states = _rollout(11, 60, fast_paths=False, vehicles=10, pedestrians=6)
    assert fast_states == stock_states
    assert np.array_equal(fast_img, stock_img)


def test_route_from_turns_and_commands():
    env = lite_env(**QUIET)
    obs, _info = env.reset(
        seed=0,
        options={
            "route": {
                "town": "town01_grid",
                "start": ["T_W.E.out", "A1.W.in"],
                "turns": ["straight", "right"],
            }
        },
    )
    route = env.route
    assert route.edges[0] == ("T_W.E.out", "A1.W.in")
    kinds = [env.town.edges[e].kind for e in route.edges]
    assert kinds.count("connector") == 2
    commands = set(route.commands.tolist())
    assert {RoadOption.LANEFOLLOW, RoadOption.STRAIGHT, RoadOption.RIGHT} <= commands
    # the command switches to the turn shortly before the junction, not at the start
    assert route.commands[0] == RoadOption.LANEFOLLOW
    # target point lies ahead of the ego (x forward in the ego frame)
    assert obs["target_point"][0] > 0


def _drive_straight(env, steps, throttle=0.6):
    events = []
    for _ in range(steps):
        lane = env.town.lane(env.route.lanes[min(_route_edge(env), len(env.route.lanes) - 1)])
        s = lane.local_coordinates(env.road.ego.position)[0]
        heading_error = (lane.heading_at(s + 3.0) - env.road.ego.heading + math.pi) % (2 * math.pi) - math.pi
        _, lat = lane.local_coordinates(env.road.ego.position)
        steer = float(np.clip(1.5 * heading_error - 0.3 * lat, -1, 1))
        target = 8.0
        acc = throttle if env.road.ego.speed < target else 0.0
        _, _, term, trunc, info = env.step(np.array([acc, 0.0, steer]))
        events += info["events"]
        if term or trunc:
            break
    return events


def _route_edge(env):
    ego = env.road.ego
    edge = (ego.lane_index[0], ego.lane_index[1])
    return env.route.edges.index(edge) if edge in env.route.edges else 0


def test_collision_log_names_the_other_party_and_time():
    env = lite_env(**QUIET)
    env.reset(
        seed=0, options={"route": {"town": "town01_grid", "start": ["T_W.E.out", "A1.W.in"], "turns": []}}
    )
    ego = env.road.ego
    ahead = ego.position + 12.0 * np.array([math.cos(ego.heading), math.sin(ego.heading)])
    ped = Pedestrian(env.road, ahead, actor_id=777, wander=False)
    env.road.vehicles.append(ped)
    events = _drive_straight(env, 40)
    hits = [e for e in events if e["kind"] == "collision"]
    assert hits, "driving into a standing walker must log a collision"
    assert hits[0]["other_kind"] == ActorKind.PEDESTRIAN.value and hits[0]["other_id"] == 777
    assert 0.5 < hits[0]["time"] < 4.0
    assert not env.road.ego.crashed  # the ego keeps driving, as in CARLA


def test_obstacle_collision_is_layout():
    env = lite_env(**QUIET)
    env.reset(
        seed=0, options={"route": {"town": "town01_grid", "start": ["T_W.E.out", "A1.W.in"], "turns": []}}
    )
    ego = env.road.ego
    ahead = ego.position + 15.0 * np.array([math.cos(ego.heading), math.sin(ego.heading)])
    env.reset(
        seed=0,
        options={
            "config": {"obstacles": [{"position": ahead.tolist(), "heading": float(ego.heading)}]},
            "route": {"town": "town01_grid", "start": ["T_W.E.out", "A1.W.in"], "turns": []},
        },
    )
    events = _drive_straight(env, 40)
    kinds = {e["other_kind"] for e in events if e["kind"] == "collision"}
    assert kinds == {ActorKind.OBSTACLE.value}


def test_off_road_is_reported():
    env = lite_env(**QUIET)
    env.reset(seed=0)
    events = []
    for _ in range(40):
        _, _, _, _, info = env.step(np.array([0.6, 0.0, 1.0]))
        events += info["events"]
    assert any(e["kind"] == "off_road" for e in events)


def test_signal_plan_phases_hand_computed():
    plan = SignalPlan(green=12.0, yellow=3.0, all_red=1.5, offset=0.0)
    assert plan.cycle == 33.0
    assert plan.state(0, 0.0) == LightState.GREEN
    assert plan.state(0, 12.5) == LightState.YELLOW
    assert plan.state(0, 15.2) == LightState.RED  # all-red clearance
    assert plan.state(1, 15.2) == LightState.RED
    assert plan.state(1, 16.5) == LightState.GREEN
    assert plan.state(0, 16.5) == LightState.RED
    assert plan.state(1, 28.6) == LightState.YELLOW
    assert plan.state(0, 33.0) == LightState.GREEN  # next cycle
    shifted = SignalPlan(12.0, 3.0, 1.5, offset=16.5)
    assert shifted.state(1, 0.0) == LightState.GREEN


def test_light_phases_are_deterministic_from_the_seed():
    env = lite_env(**QUIET)
    env.reset(seed=4)
    a = {k: p.offset for k, p in env.traffic.plans.items()}
    env.reset(seed=4)
    assert a == {k: p.offset for k, p in env.traffic.plans.items()}
    env.reset(seed=5)
    assert a != {k: p.offset for k, p in env.traffic.plans.items()}


def test_background_vehicles_never_cross_a_red_stop_line():
    env = RouteDriveEnv(
        config={"town": "town01_grid", "vehicles": 25, "render_camera": False, "pedestrians": 4}
    )
    env.reset(seed=2)
    approaches = env.town.approaches
    crossings = 0
    prev = {v.actor_id: v.position.copy() for v in env.road.vehicles if isinstance(v, TownVehicle)}
    from dtcp_bench.world.env import _segments_cross

    for _ in range(600):  # 60 s
        env.step(np.array([0.0, 1.0, 0.0]))
        states = env.traffic.light_states(env.road.time)
        for v in env.road.vehicles:
            if not isinstance(v, TownVehicle) or v.actor_id not in prev:
                continue
            for i, a in enumerate(approaches):
                if a.kind.value != "signalised":
                    continue
                if _segments_cross(
                    prev[v.actor_id], v.position, np.array(a.stop_line[0]), np.array(a.stop_line[1])
                ):
                    crossings += 1
                    assert (
                        states[i] != LightState.RED
                        or env.traffic.light_state(i, env.road.time - 0.1) != LightState.RED
                    )
        prev = {v.actor_id: v.position.copy() for v in env.road.vehicles if isinstance(v, TownVehicle)}
    assert crossings > 5  # traffic did flow through the signals


def test_idm_parameters_are_shielded_from_stock_intersection_env():
    before = (TownVehicle.DISTANCE_WANTED, TownVehicle.COMFORT_ACC_MAX, TownVehicle.COMFORT_ACC_MIN)
    from highway_env.vehicle.behavior import IDMVehicle

    saved = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    try:
        env = gym.make("intersection-v1")
        env.reset(seed=0)  # sets IDMVehicle class attributes process-wide (probe gotcha 3)
        assert before == (
            TownVehicle.DISTANCE_WANTED,
            TownVehicle.COMFORT_ACC_MAX,
            TownVehicle.COMFORT_ACC_MIN,
        )
        env.close()
    finally:
        IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN = saved


def test_camera_frame_from_the_culled_scene_equals_the_full_scene_frame():
    env = RouteDriveEnv(config={"town": "town05_mixed", "vehicles": 20, "pedestrians": 12})
    obs, _ = env.reset(seed=3)
    for _ in range(30):
        obs, *_ = env.step(np.array([0.4, 0.0, 0.01]))
        full = env._camera.render(
            env._scene_within(1e9), env.weather, rng_seed=env.episode_seed * 100003 + env.steps
        )
        assert np.array_equal(obs["image"], full.rgb)


def _reference_snapshots(objects: list) -> list[ActorSnapshot]:
    """The vectorised ``_snapshots`` as it was before the scalar rewrite, kept as the reference."""
    if not objects:
        return []
    pos = np.array([o.position for o in objects], dtype=float)
    heading = np.array([o.heading for o in objects], dtype=float)
    half_l = np.array([o.LENGTH / 2 for o in objects])
    half_w = np.array([o.WIDTH / 2 for o in objects])
    local = np.stack(
        [
            np.stack([-half_l, -half_w], 1),
            np.stack([-half_l, half_w], 1),
            np.stack([half_l, half_w], 1),
            np.stack([half_l, -half_w], 1),
        ],
        axis=1,
    )  # (N, 4, 2)
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    world = np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1)
    world += pos[:, None, :]
    snaps = []
    for k, o in enumerate(objects):
        kind = getattr(o, "kind", None)
        snaps.append(
            ActorSnapshot(
                id=int(getattr(o, "actor_id", 0)),
                kind=kind if isinstance(kind, ActorKind) else actor_kind(o),
                polygon=world[k],
                position=pos[k],
                heading=float(heading[k]),
                speed=float(o.speed),
            )
        )
    return snaps


def _reference_scene_within(env: RouteDriveEnv, radius: float) -> SceneSnapshot:
    """``RouteDriveEnv._scene_within`` as it was before the scalar rewrite (numpy radius test)."""
    ego = env.road.ego
    others = [v for v in env.road.vehicles + env.road.objects if v is not ego]
    if others:
        pos = np.array([o.position for o in others])
        near = np.flatnonzero(((pos - ego.position) ** 2).sum(axis=1) < radius**2).tolist()
        others = [others[i] for i in near]
    snaps = _reference_snapshots([ego, *others])
    return SceneSnapshot(
        time=float(env.road.time),
        ego=snaps[0],
        actors=tuple(snaps[1:]),
        light_states=env.traffic.light_states(env.road.time),
        route=env.route.points,
    )


def _assert_same_bits(a: ActorSnapshot, b: ActorSnapshot) -> None:
    assert (a.id, a.kind) == (b.id, b.kind) and type(a.id) is type(b.id) is int
    for x, y in ((a.polygon, b.polygon), (a.position, b.position)):
        assert np.array_equal(x, y) and x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()  # bit for bit: signed zeros too
    for x, y in ((a.heading, b.heading), (a.speed, b.speed)):
        assert type(x) is type(y) is float and x == y and x.hex() == y.hex()


def test_culled_scene_equals_the_reference_implementation_bit_for_bit():
    busy = {"vehicles": 30, "cyclists": 4, "pedestrians": 20}
    env = RouteDriveEnv(config={"town": "town05_mixed", "render_camera": False, **busy})
    env.reset(seed=7)
    ego = env.road.ego
    for k, (ahead, left, heading) in enumerate(((12.0, 3.0, 0.0), (30.0, -4.0, 1.3), (-20.0, 0.0, -2.9))):
        forward = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        side = np.array([-forward[1], forward[0]])
        env.road.objects.append(  # parked cars, boxes and barriers around the start: the obstacle path too
            StaticObstacle(env.road, ego.position + ahead * forward + left * side, heading, 1.0 + k, 0.5 + k)
        )
    env.camera_frame()
    camera_radius = env._camera.grid.max_distance_m() + ACTOR_REACH  # what camera_frame() asks for
    rng = np.random.default_rng(0)
    seen_actors = full_scenes = 0
    kinds: set[ActorKind] = set()
    sizes: set[bool] = set()  # whether a snapshot took the numpy corners (many actors) or the scalar ones
    for step in range(120):
        action = np.array([rng.uniform(0.2, 0.6), 0.0, rng.uniform(-0.2, 0.2)])
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
        d = np.array([o.position for o in env.road.vehicles + env.road.objects]) - ego.position
        exact = np.sqrt((d**2).sum(axis=1))[::5].tolist()  # on the boundary: ties must be broken the same way
        for r in (camera_radius, 15.0, 0.0, 1e9, *exact):
            new, ref = env._scene_within(r), _reference_scene_within(env, r)
            assert new.time == ref.time and new.light_states == ref.light_states and new.route is ref.route
            assert len(new.actors) == len(ref.actors)
            for a, b in zip((new.ego, *new.actors), (ref.ego, *ref.actors), strict=True):
                _assert_same_bits(a, b)
            seen_actors += len(new.actors)
            kinds |= {a.kind for a in new.actors}
            sizes.add(1 + len(new.actors) >= MIN_ACTORS_FOR_NUMPY_CORNERS)
        if step % 10 == 0:  # the full scene shares the snapshot code
            env._scene_cache = None
            full = env.scene()
            others = [v for v in env.road.vehicles + env.road.objects if v is not ego]
            ref_full = _reference_snapshots([ego, *others])
            for a, b in zip((full.ego, *full.actors), ref_full, strict=True):
                _assert_same_bits(a, b)
            full_scenes += 1
    assert step > 100 and seen_actors > 1000 and full_scenes > 0 and sizes == {False, True}
    assert kinds == {ActorKind.VEHICLE, ActorKind.CYCLIST, ActorKind.PEDESTRIAN, ActorKind.OBSTACLE}


def test_a_stop_sign_counts_as_served_from_a_full_stop_until_the_ego_crosses_its_line():
    towns = map(load_town, list_towns())
    town = next(t for t in towns if any(a.kind == JunctionKind.STOP for a in t.approaches))
    k = next(i for i, a in enumerate(town.approaches) if a.kind == JunctionKind.STOP)
    appr = town.approaches[k]
    lane = town.lane((*appr.edge, 0))

    def at(before: float) -> tuple[np.ndarray, float]:
        s = appr.stop_s - before
        return np.asarray(lane.position(s, 0.0)), float(lane.heading_at(s))

    served = _StopServed(town)
    for t, (before, speed) in enumerate([(15.0, 5.0), (8.0, 3.0), (3.0, 1.0)]):
        served.update(0.1 * t, *at(before), speed)
        assert served.served() == frozenset()  # approaching, never below 0.1 m/s
    served.update(0.4, *at(2.0), 0.05)
    assert served.served() == frozenset({k})  # full stop 2 m upstream: served, the BEV hides its line
    served.update(0.5, *at(1.0), 1.0)
    assert served.served() == frozenset({k})  # pulling away: still served
    served.update(0.6, *at(-1.0), 2.0)
    assert served.served() == frozenset()  # line crossed: the monitor lets go of it


def test_light_states_are_each_approaches_light_state_overrides_included():
    from dtcp_bench.world.traffic import TrafficControl

    for name in list_towns():
        traffic = TrafficControl(load_town(name), np.random.default_rng(7))
        n = len(traffic.town.approaches)
        for time in np.arange(0.0, 90.0, 0.7):
            assert traffic.light_states(time) == tuple(traffic.light_state(i, time) for i in range(n))
        traffic.overrides[n - 1] = LightState.RED  # a scenario forcing a light, at a time already asked
        assert traffic.light_states(time)[n - 1] == LightState.RED
        traffic.overrides.clear()
        assert traffic.light_states(time) == tuple(traffic.light_state(i, time) for i in range(n))


def _leader_by_definition(road, vehicle, lane, s_from):
    """``TownRoad.leader`` by its definition, over every actor with highway-env's own lane geometry."""
    best, best_s = None, math.inf
    for o in road.vehicles + road.objects:
        if not getattr(o, "collidable", True) or o is vehicle:
            continue
        s, lat = lane.local_coordinates(o.position)
        rel = o.heading - lane.heading_at(s)
        extent = abs(math.sin(rel)) * o.LENGTH / 2 + abs(math.cos(rel)) * o.WIDTH / 2
        in_corridor = abs(lat) <= vehicle.WIDTH / 2 + extent + 0.4
        if in_corridor and s_from <= s < lane.length + vehicle.LENGTH / 2 and s < best_s:
            best, best_s = o, float(s)
    return best, best_s


@pytest.mark.parametrize("town", ["town05_mixed", "town06_ring"])  # straight lanes and roundabout arcs
def test_leader_is_the_nearest_actor_in_the_corridor_by_definition(town):
    """Over 60 steps of a held-out town's traffic, for every car on its lane and the next one: the leader
    (found among the actors in a box around the corridor, in float arithmetic) is the one the definition
    gives over every actor with highway-env's geometry, at the same position to 1e-9 m."""
    env = RouteDriveEnv(
        config={"town": town, "vehicles": 20, "cyclists": 2, "pedestrians": 12, "render_camera": False}
    )
    env.reset(seed=3)
    road = env.unwrapped.road
    checked = found = 0
    for _ in range(60):
        env.step(np.array([0.4, 0.0, 0.0]))
        road._frame = None
        for v in road.vehicles:
            if not isinstance(v, TownVehicle):
                continue
            lane = road.network.get_lane(v.lane_index)
            s = lane.local_coordinates(v.position)[0]
            for query_lane, s_from in ((lane, s), (lane, s - 30.0), (lane, 0.0)):
                got, got_s = road.leader(v, query_lane, s_from)
                want, want_s = _leader_by_definition(road, v, query_lane, s_from)
                assert got is want
                assert got_s == pytest.approx(want_s, abs=1e-9) if want is not None else got_s == math.inf
                checked += 1
                found += want is not None
    assert checked > 1000 and found > 100  # the scenes do have leaders to find


@pytest.mark.parametrize("town", ["town05_mixed", "town06_ring"])  # straight lanes and roundabout arcs
def test_after_end_is_upstreams_at_every_lane_end_and_branch_cut(town, monkeypatch):
    """For every lane of a town, at points around its end (exactly at upstream's threshold too), around
    its start and, for arcs, on both sides of the wrapped angle's branch cut: ``TownRoad.after_end`` gives
    highway-env's ``after_end`` and the road's ``lane_coordinates``; only the close calls ask upstream."""
    env = lite_env(town=town, **QUIET)
    env.reset(seed=0)
    road = env.unwrapped.road
    asked = []
    stock_after_end = AbstractLane.after_end

    def counted(lane, position, *args):
        asked.append(1)
        return stock_after_end(lane, position, *args)

    monkeypatch.setattr(AbstractLane, "after_end", counted)
    rng = np.random.default_rng(0)
    checked = arcs = close_asked = 0
    for lanes in (lanes for to in road.network.graph.values() for lanes in to.values()):
        for lane in lanes:
            end = lane.length - lane.VEHICLE_LENGTH / 2
            far = [lane.position(end + ds, rng.uniform(-2, 2)) for ds in (-3.0, -1e-3, 1e-3, 2.0)]
            far += [lane.position(s, 0.0) for s in (-0.5, 0.0, 0.3)]
            close = [lane.position(s, 0.0) for s in (end, np.nextafter(end, 0.0), np.nextafter(end, 1e9))]
            if isinstance(lane, CircularLane):  # the far side of the circle, where the angle wraps
                arcs += 1
                cut = lane.start_phase + math.pi
                for d_phi, points in (
                    (-1e-3, far),
                    (-1e-12, close),
                    (0.0, close),
                    (1e-12, close),
                    (1e-3, far),
                ):
                    angle = cut + d_phi
                    points.append(lane.center + lane.radius * np.array([math.cos(angle), math.sin(angle)]))
            for is_close, p in [(False, p) for p in far] + [(True, p) for p in close]:
                asked.clear()
                got, s, lat = road.after_end(lane, p)
                assert got == stock_after_end(lane, p), (lane, p)
                assert (s, lat) == road.lane_coordinates(lane, p)
                assert is_close or not asked, (lane, p)  # a clear call is the float test's own
                close_asked += bool(asked)
                checked += 1
    assert checked > 1000 and arcs > 10
    assert close_asked > 300  # the close calls do go upstream


@pytest.mark.parametrize(
    ("obstacle_ahead", "stopped_for", "swept"),
    [(8.0, 6.0, True), (8.0, 4.0, False), (None, 60.0, False), (25.0, 60.0, False)],
)
def test_background_car_stuck_behind_an_obstacle_turns_off(obstacle_ahead, stopped_for, swept):
    """A background car stopped 5 s or more with a static obstacle as the car in front, within 20 m, leaves
    the road; one stopped less long, with nothing in front, or with the obstacle 25 m ahead stays."""
    from dtcp_bench.world.actors import StaticObstacle
    from dtcp_bench.world.env_spawn import sweep_background

    env = lite_env(**QUIET)
    env.reset(seed=0)
    road = env.unwrapped.road
    town = env.unwrapped.town
    edge = next(e for e in sorted(town.road_edges()) if town.network.graph[e[0]][e[1]][0].length > 60)
    lane = town.network.graph[edge[0]][edge[1]][0]
    car = TownVehicle(
        road, lane.position(10.0, 0.0), lane.heading_at(10.0), 0.0, target_lane_index=(*edge, 0)
    )
    car.route = [(*edge, 0)]
    car.stopped_time = stopped_for
    road.vehicles.append(car)
    if obstacle_ahead is not None:
        s = 10.0 + obstacle_ahead
        road.objects.append(StaticObstacle(road, lane.position(s, 0.0), lane.heading_at(s)))
    keep, removed, _ = sweep_background(road, town)
    assert (car not in keep) is swept and removed == int(swept)
