"""Camera, weathers and BEV on hand-made snapshots: exact masks, geometry, determinism and visibility."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from dtcp_bench.sensors import (
    LIGHT_INSTANCE_BASE,
    Bev,
    BevConfig,
    Camera,
    CameraConfig,
    bev_channels,
    convex_cover,
    convex_footprint,
    static_layers,
)
from dtcp_bench.types import ActorKind, JunctionKind, LightState, SemanticClass, Weather
from dtcp_bench.world.scene import ActorSnapshot, SceneSnapshot
from dtcp_bench.world.town import Town, list_towns, load_town


def rectangle(
    actor_id: int, kind: ActorKind, position, heading: float, length=4.5, width=1.9
) -> ActorSnapshot:
    u = np.array([math.cos(heading), math.sin(heading)])
    v = np.array([-u[1], u[0]])
    p = np.asarray(position, dtype=float)
    corners = [
        p + u * length / 2 + v * width / 2,
        p - u * length / 2 + v * width / 2,
        p - u * length / 2 - v * width / 2,
        p + u * length / 2 - v * width / 2,
    ]
    return ActorSnapshot(actor_id, kind, np.array(corners), p, heading, 0.0)


def town_with(kind: JunctionKind) -> Town:
    for name in list_towns():
        town = load_town(name)
        if any(a.kind == kind for a in town.approaches):
            return town
    pytest.skip(f"no town with a {kind.value} approach")


@pytest.fixture(scope="module")
def town() -> Town:
    return town_with(JunctionKind.SIGNALISED)


def scene_before_stop_line(town: Town, approach: int, distance: float = 12.0, actors=(), lights=None):
    """The ego on lane 0 of an approach, ``distance`` metres before its stop line."""
    appr = town.approaches[approach]
    lane = town.lane((*appr.edge, 0))
    s = appr.stop_s - distance
    ego = rectangle(1, ActorKind.EGO, lane.position(s, 0.0), lane.heading_at(s))
    states = lights or tuple(LightState.GREEN for _ in town.approaches)
    return SceneSnapshot(0.0, ego, tuple(actors), states)


def signalised(town: Town) -> int:
    return next(k for k, a in enumerate(town.approaches) if a.kind == JunctionKind.SIGNALISED)


def ahead(ego: ActorSnapshot, forward: float, right: float = 0.0) -> np.ndarray:
    u = np.array([math.cos(ego.heading), math.sin(ego.heading)])
    return ego.position + u * forward + np.array([-u[1], u[0]]) * right


# ------------------------------------------------------------------------------------------------------------
# Rasteriser
# ------------------------------------------------------------------------------------------------------------


def test_batched_and_single_rasterisers_agree_with_a_point_in_polygon_test():
    rng = np.random.default_rng(3)
    polys = []
    for _ in range(12):
        c, h, (half_l, half_w) = rng.uniform(-5, 45, 2), rng.uniform(0, 6.3), rng.uniform(0.3, 9, 2)
        u, v = np.array([math.cos(h), math.sin(h)]) * half_l, np.array([-math.sin(h), math.cos(h)]) * half_w
        polys.append(np.array([c + u + v, c - u + v, c - u - v, c + u - v])[:: rng.choice([1, -1])])
    flat, which = convex_cover(np.array(polys), 40, 50)
    centres = np.stack(np.meshgrid(np.arange(50) + 0.5, np.arange(40) + 0.5), axis=-1).reshape(-1, 2)
    for k, poly in enumerate(polys):
        expected = MplPath(poly).contains_points(centres)
        got = np.zeros(40 * 50, dtype=bool)
        got[flat[which == k]] = True
        np.testing.assert_array_equal(got, expected)
        single = np.zeros((40, 50), dtype=bool)
        fp = convex_footprint(poly, 40, 50)
        if fp is not None:
            single[fp.rows, fp.cols] = fp.mask
        np.testing.assert_array_equal(single.ravel(), expected)


def test_static_layers_are_cached_and_hold_every_ground_class():
    for name in list_towns():
        town = load_town(name)
        layers = static_layers(town)
        assert static_layers(town) is layers
        classes = set(np.unique(layers.semantic).tolist())
        assert {SemanticClass.OTHER, SemanticClass.ROAD, SemanticClass.ROADLINE} <= classes, name
        if town.sidewalks:
            assert SemanticClass.SIDEWALK in classes
        if town.crosswalks:
            assert SemanticClass.CROSSWALK in classes
        assert (SemanticClass.STOP_MARKING in classes) == any(
            a.kind == JunctionKind.STOP for a in town.approaches
        )


# ------------------------------------------------------------------------------------------------------------
# Camera
# ------------------------------------------------------------------------------------------------------------


def test_frame_shapes_and_dtypes(town):
    camera = Camera(town)
    frame = camera.render(scene_before_stop_line(town, signalised(town)), Weather.CLEAR_NOON, 0)
    assert frame.rgb.shape == (128, 128, 3) and frame.rgb.dtype == np.uint8 and frame.rgb.flags.c_contiguous
    assert frame.semantic.shape == (128, 128) and frame.semantic.dtype == np.uint8
    assert frame.instance.shape == (128, 128) and frame.instance.dtype == np.int32


@pytest.mark.parametrize("ego_heading_offset", [0.0, 0.9])
def test_instance_mask_is_exactly_the_pixels_whose_centres_lie_in_the_polygon(town, ego_heading_offset):
    camera = Camera(town)
    base = scene_before_stop_line(town, signalised(town))
    ego = rectangle(1, ActorKind.EGO, base.ego.position, base.ego.heading + ego_heading_offset)
    actor = rectangle(7, ActorKind.CYCLIST, ahead(ego, 7.31, -3.17), ego.heading + 0.37, 2.83, 1.21)
    frame = camera.render(dataclasses.replace(base, ego=ego, actors=(actor,)))
    cfg = camera.config
    # pixel centres to world, straight from the documented convention: heading up, ego at (W/2, H * fraction)
    cols, rows = np.meshgrid(np.arange(cfg.width) + 0.5, np.arange(cfg.height) + 0.5)
    forward = (cfg.height * cfg.ego_row_fraction - rows) / cfg.pixels_per_metre
    right = (cols - cfg.width / 2) / cfg.pixels_per_metre
    world = np.stack([ahead(ego, f, r) for f, r in zip(forward.ravel(), right.ravel(), strict=True)])
    expected = MplPath(actor.polygon).contains_points(world).reshape(cfg.height, cfg.width)
    assert expected.sum() > 20
    np.testing.assert_array_equal(frame.instance == 7, expected)
    np.testing.assert_array_equal(frame.semantic == SemanticClass.CYCLIST, expected)


def test_ego_sits_at_its_pixel_heading_up(town):
    camera = Camera(town)
    cfg = camera.config
    base = scene_before_stop_line(town, signalised(town), distance=20.0)
    other = rectangle(5, ActorKind.VEHICLE, ahead(base.ego, 10.0), base.ego.heading)
    frame = camera.render(dataclasses.replace(base, actors=(other,)))
    ego_row, ego_col = cfg.height * cfg.ego_row_fraction, cfg.width / 2
    rows, cols = np.nonzero(frame.instance == 1)
    assert abs(rows.mean() + 0.5 - ego_row) < 0.5 and abs(cols.mean() + 0.5 - ego_col) < 0.5
    assert np.ptp(rows) > 2 * np.ptp(cols)  # 4.5 m long, 1.9 m wide: the long axis is vertical
    assert set(np.unique(frame.semantic[frame.instance == 1])) == {SemanticClass.EGO}
    rows, cols = np.nonzero(frame.instance == 5)
    assert abs(rows.mean() + 0.5 - (ego_row - 10.0 * cfg.pixels_per_metre)) < 0.5
    assert abs(cols.mean() + 0.5 - ego_col) < 0.5


def test_signal_in_view_has_its_state_class_and_instance(town):
    camera = Camera(town)
    k = signalised(town)
    lights = tuple(LightState.RED if i == k else LightState.GREEN for i in range(len(town.approaches)))
    frame = camera.render(scene_before_stop_line(town, k, lights=lights))
    mask = frame.instance == LIGHT_INSTANCE_BASE + k
    assert mask.sum() > 10
    assert set(np.unique(frame.semantic[mask])) == {SemanticClass.LIGHT_RED}


def test_weathers_change_only_the_rgb(town):
    camera = Camera(town)
    scene = scene_before_stop_line(town, signalised(town), actors=())
    frames = {w: camera.render(scene, w, 11) for w in Weather}
    clear = frames[Weather.CLEAR_NOON]
    for weather, frame in frames.items():
        np.testing.assert_array_equal(frame.semantic, clear.semantic)
        np.testing.assert_array_equal(frame.instance, clear.instance)
        if weather != Weather.CLEAR_NOON:
            assert np.abs(frame.rgb.astype(int) - clear.rgb).mean() > 5, weather


@pytest.mark.parametrize("weather", list(Weather))
def test_weather_is_deterministic_by_seed(town, weather):
    camera = Camera(town)
    scene = scene_before_stop_line(town, signalised(town))
    a, b, c = (camera.render(scene, weather, seed).rgb for seed in (5, 5, 6))
    np.testing.assert_array_equal(a, b)
    assert (a != c).mean() > 0.1


@pytest.mark.parametrize("weather", list(Weather))
def test_no_black_frames_and_the_road_near_the_ego_stays_readable(town, weather):
    camera = Camera(town)
    frame = camera.render(scene_before_stop_line(town, signalised(town)), weather, 2)
    grey = frame.rgb.astype(float).mean(axis=2)
    assert grey.mean() > 20.0
    cfg = camera.config
    rows, cols = np.mgrid[: cfg.height, : cfg.width] + 0.5
    near = (
        np.hypot(rows - cfg.height * cfg.ego_row_fraction, cols - cfg.width / 2) < 10 * cfg.pixels_per_metre
    )
    road = grey[near & (frame.semantic == SemanticClass.ROAD)]
    line = grey[near & (frame.semantic == SemanticClass.ROADLINE)]
    assert len(road) > 50 and len(line) > 10
    assert line.mean() - road.mean() > 25.0


def test_frame_far_from_everything_is_background_plus_ego(town):
    xmin, ymin, _, _ = town.bounds
    ego = rectangle(1, ActorKind.EGO, (xmin - 50.0, ymin - 50.0), 0.3)
    lights = tuple(LightState.RED for _ in town.approaches)
    frame = Camera(town).render(SceneSnapshot(0.0, ego, (), lights), Weather.SOFT_RAIN_DAWN, 0)
    assert set(np.unique(frame.semantic).tolist()) == {SemanticClass.OTHER, SemanticClass.EGO}
    assert set(np.unique(frame.instance).tolist()) == {0, 1}
    out = Bev(town).render(SceneSnapshot(0.0, ego, (), lights))
    assert out.sum() == 0


def test_camera_config_changes_the_frame_size(town):
    camera = Camera(town, CameraConfig(width=96, height=64, pixels_per_metre=2.0))
    frame = camera.render(scene_before_stop_line(town, signalised(town)), Weather.HARD_RAIN_NIGHT, 0)
    assert frame.rgb.shape == (64, 96, 3) and frame.instance.shape == (64, 96)


# ------------------------------------------------------------------------------------------------------------
# BEV
# ------------------------------------------------------------------------------------------------------------


def test_bev_channels_in_order(town):
    bev = Bev(town, BevConfig(history=3, history_stride=2))
    assert bev.channels == (
        "road",
        "route",
        "lane_markings",
        "vehicles_t-4",
        "vehicles_t-2",
        "vehicles_t0",
        "pedestrians_t-4",
        "pedestrians_t-2",
        "pedestrians_t0",
        "lights_red",
        "lights_yellow",
        "lights_green",
        "stop_signs",
    )
    out = bev.render(scene_before_stop_line(town, signalised(town)))
    assert out.shape == (len(bev.channels), 64, 64) and out.dtype == np.uint8
    assert set(np.unique(out).tolist()) <= {0, 255}
    assert bev_channels(BevConfig()) == Bev(town).channels and len(Bev(town).channels) == 15


@pytest.mark.parametrize("state", list(LightState))
def test_bev_light_channel_follows_the_light_state(town, state):
    bev = Bev(town)
    k = signalised(town)
    lights = tuple(state if i == k else LightState.GREEN for i in range(len(town.approaches)))
    out = bev.render(scene_before_stop_line(town, k, lights=lights))
    red = out[bev.channel_index["lights_red"]]
    assert (red.sum() > 0) == (state == LightState.RED)
    own = {LightState.RED: "lights_red", LightState.YELLOW: "lights_yellow", LightState.GREEN: "lights_green"}
    assert out[bev.channel_index[own[state]]].sum() > 0


def test_bev_static_route_actors_and_history(town):
    bev = Bev(town)
    cfg = bev.config
    k = signalised(town)
    scene = scene_before_stop_line(town, k)
    appr = town.approaches[k]
    lane = town.lane((*appr.edge, 0))
    route = np.array([lane.position(s, 0.0) for s in np.arange(0.0, lane.length, 0.5)])
    ped_now = rectangle(9, ActorKind.PEDESTRIAN, ahead(scene.ego, 6.0, 4.0), 0.0, 0.6, 0.6)
    car_now = rectangle(8, ActorKind.VEHICLE, ahead(scene.ego, 8.0), scene.ego.heading)
    past = [
        dataclasses.replace(
            scene,
            actors=(rectangle(8, ActorKind.VEHICLE, ahead(scene.ego, 8.0 - 0.5 * i), scene.ego.heading),),
        )
        for i in range(20, 0, -1)
    ]
    now = dataclasses.replace(scene, actors=(car_now, ped_now), route=route)
    out = bev.render(now, past)
    ix = bev.channel_index
    ego_row, ego_col = int(cfg.size * cfg.ego_row_fraction), cfg.size // 2
    assert out[ix["road"], ego_row, ego_col] == 255 and out[ix["route"], ego_row, ego_col] == 255
    assert out[ix["lane_markings"]].sum() > 0 and out[ix["pedestrians_t0"]].sum() > 0
    assert out[ix["pedestrians_t-5"]].sum() == 0  # the pedestrian was not in the past frames
    rows = [np.nonzero(out[ix[f"vehicles_{t}"]])[0].mean() for t in ("t-15", "t-10", "t-5", "t0")]
    assert rows == sorted(rows, reverse=True)  # the car drove ahead: older frames lie lower in the image
    assert abs(rows[-1] + 0.5 - (cfg.size * cfg.ego_row_fraction - 8.0 * cfg.pixels_per_metre)) < 0.5
    assert bev.render(now, []).shape == out.shape  # no history yet: the current frame repeats


def test_bev_stop_signs_channel():
    town = town_with(JunctionKind.STOP)
    bev = Bev(town)
    k = next(i for i, a in enumerate(town.approaches) if a.kind == JunctionKind.STOP)
    out = bev.render(scene_before_stop_line(town, k))
    assert out[bev.channel_index["stop_signs"]].sum() > 0
    assert out[bev.channel_index["lights_red"]].sum() == 0
