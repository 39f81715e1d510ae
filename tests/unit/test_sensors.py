"""Camera, weathers and BEV on hand-made snapshots: exact masks, geometry, determinism and visibility."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from dtcp_bench.sensors import (
    LIGHT_INSTANCE_BASE,
    LIGHT_LINE_INSTANCE_BASE,
    Bev,
    BevConfig,
    Camera,
    CameraConfig,
    CameraFrame,
    bev_channels,
    convex_cover,
    convex_footprint,
    static_layers,
)
from dtcp_bench.sensors.camera import ACTOR_CLASS, ACTOR_REACH, LIGHT_CLASS, LIGHT_RGB, actor_rgb
from dtcp_bench.sensors.raster import (
    SMALL_BATCH,
    EgoGrid,
    cover_tolerance,
    light_box_square,
    pack_rgbs,
    stop_line_quad,
)
from dtcp_bench.sensors.weather import WeatherEffects, window_offset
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
    line = frame.instance == LIGHT_LINE_INSTANCE_BASE + k  # the stop line: the same class, its own id
    assert line.sum() > 10 and not (line & mask).any()
    assert set(np.unique(frame.semantic[line])) == {SemanticClass.LIGHT_RED}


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


def test_bev_leaves_out_a_served_stop_sign_and_only_that_one():
    town = town_with(JunctionKind.STOP)
    bev = Bev(town)
    k = next(i for i, a in enumerate(town.approaches) if a.kind == JunctionKind.STOP)
    scene = scene_before_stop_line(town, k, distance=3.0)
    ch = bev.channel_index["stop_signs"]
    full = bev.render(scene)[ch]
    served = bev.render(scene, served_stops={k})[ch]
    line = bev.render(scene, served_stops=set(bev._stops) - {k})[ch]  # only k's line drawn
    assert line.sum() > 0
    np.testing.assert_array_equal(served, np.where(line > 0, 0, full))  # exactly k's pixels go
    others = bev.render(scene)
    others[ch] = 0
    hidden = bev.render(scene, served_stops={k})
    hidden[ch] = 0
    np.testing.assert_array_equal(others, hidden)  # no other channel changes


def test_bev_obstacles_channel_holds_the_obstacle_alone_and_leaves_the_others_unchanged(town):
    bev = Bev(town)
    cfg = bev.config
    scene = scene_before_stop_line(town, signalised(town))
    ego = scene.ego
    obstacle = rectangle(7, ActorKind.OBSTACLE, ahead(ego, 8.0), ego.heading, 2.0, 2.0)
    car = rectangle(8, ActorKind.VEHICLE, ahead(ego, 16.0), ego.heading)
    now = dataclasses.replace(scene, actors=(obstacle, car))
    plain = bev.render(now)
    out = bev.render(now, obstacles=True)
    assert bev_channels(cfg, obstacles=True)[-1] == "obstacles" and out.shape == (16, cfg.size, cfg.size)
    np.testing.assert_array_equal(out[:-1], plain)  # the 15 channels are the same bytes
    rows, cols = np.nonzero(out[-1])
    # a 2 m x 2 m box centred 8 m ahead at 2 px/m: rows 8 +- 1 m above the ego's, columns +- 1 m around its
    ego_row, ego_col = cfg.size * cfg.ego_row_fraction, cfg.size / 2
    assert (
        rows.min() >= ego_row - 9 * cfg.pixels_per_metre - 1
        and rows.max() <= ego_row - 7 * cfg.pixels_per_metre
    )
    assert (
        cols.min() >= ego_col - 1 * cfg.pixels_per_metre - 1
        and cols.max() <= ego_col + 1 * cfg.pixels_per_metre
    )
    assert len(rows) == 16  # 4 x 4 pixels: the car 16 m ahead is not in it
    vehicles = out[bev.channel_index["vehicles_t0"]]
    assert np.all(vehicles[out[-1] > 0] == 255) and vehicles.sum() > out[-1].sum()  # cars still draw both


# ------------------------------------------------------------------------------------------------------------
# The fast paths against the straightforward implementation they replaced, bit for bit
# ------------------------------------------------------------------------------------------------------------


def reference_convex_cover(polygons: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """convex_cover as first written: one box size for the batch, one pass per edge, no set-up shortcuts."""
    empty = np.zeros(0, dtype=np.intp)
    polys = np.asarray(polygons, dtype=np.float64)
    if polys.ndim != 3 or len(polys) == 0:
        return empty, empty
    start = np.maximum(np.ceil(polys.min(axis=1) - 0.5), 0).astype(np.intp)
    span = np.minimum(np.floor(polys.max(axis=1) - 0.5), (width - 1, height - 1)).astype(np.intp) - start
    nxt = polys[:, (np.arange(polys.shape[1]) + 1) % polys.shape[1]]
    area2 = (polys[..., 0] * nxt[..., 1] - nxt[..., 0] * polys[..., 1]).sum(axis=1)
    sign = np.where(area2 > 0, 1.0, -1.0)[:, None]
    ex, ey = (nxt[..., 0] - polys[..., 0]) * sign, (nxt[..., 1] - polys[..., 1]) * sign
    a, b, c = -ey, ex, ey * polys[..., 0] - ex * polys[..., 1]
    ok = (span.min(axis=1) >= 0) & (area2 != 0.0)
    if not ok.any():
        return empty, empty
    bw, bh = (span[ok].max(axis=0) + 1).tolist()
    dx, dy = np.arange(bw), np.arange(bh)
    xs = start[:, 0, None] + dx + 0.5
    ys = start[:, 1, None] + dy + 0.5
    inside = (dx <= span[:, 0, None])[:, None, :] & ((dy <= span[:, 1, None]) & ok[:, None])[:, :, None]
    for k in range(polys.shape[1]):
        inside &= (a[:, k, None] * xs)[:, None, :] + (b[:, k, None] * ys + c[:, k, None])[:, :, None] >= 0.0
    lin = np.flatnonzero(inside)
    which, rem = np.divmod(lin, bh * bw)
    i, j = np.divmod(rem, bw)
    return (start[which, 1] + i) * width + start[which, 0] + j, which


def reference_world_to_image(grid: EgoGrid, points: np.ndarray, position: np.ndarray, heading: float):
    rel = np.asarray(points, dtype=np.float64) - np.asarray(position, dtype=np.float64)
    c, s = math.cos(heading), math.sin(heading)
    forward = rel[..., 0] * c + rel[..., 1] * s
    right = -rel[..., 0] * s + rel[..., 1] * c
    return np.stack([grid.ego_px[0] + right * grid.ppm, grid.ego_px[1] - forward * grid.ppm], axis=-1)


def reference_render(camera: Camera, scene: SceneSnapshot, weather: Weather | None, seed: int = 0):
    """A camera frame the straightforward way: every cell through the clipped static index, every light near
    the ego and every actor in one batch with the ego last, then the weather in whole-image float32 passes."""
    g, ego, town, cfg = camera.grid, scene.ego, camera.town, camera.config
    h, w = g.height, g.width
    packed = camera.layers.packed[g.static_index(camera.layers, ego.position, ego.heading)].ravel()
    instance = np.zeros(h * w, dtype=np.int32)
    shapes, values, ids = [], [], []
    signalised = [k for k, a in enumerate(town.approaches) if a.kind == JunctionKind.SIGNALISED]
    lights = [
        np.stack(
            [stop_line_quad(town, k, cfg.light_line_width), light_box_square(town, k, cfg.light_box_size)]
        )
        for k in signalised
    ]
    corners = np.array(lights).reshape(-1, 8, 2)
    reach = float(np.ptp(corners, axis=1).max()) if lights else 0.0
    d2 = ((corners.mean(axis=1) - ego.position) ** 2).sum(axis=1)
    for k, light, near in zip(signalised, lights, d2 < (g.max_distance_m() + reach) ** 2, strict=True):
        if near:
            state = scene.light_states[k]
            shapes += list(light)
            values += [int(pack_rgbs([LIGHT_RGB[state]], [LIGHT_CLASS[state]])[0])] * 2
            ids += [LIGHT_LINE_INSTANCE_BASE + k, LIGHT_INSTANCE_BASE + k]
    radius2 = (g.max_distance_m() + ACTOR_REACH) ** 2
    for actor in [*(a for a in scene.actors if ((a.position - ego.position) ** 2).sum() < radius2), ego]:
        shapes.append(actor.polygon)
        values.append(int(pack_rgbs([actor_rgb(actor)], [ACTOR_CLASS[actor.kind]])[0]))
        ids.append(actor.id)
    image = reference_world_to_image(g, np.array(shapes, dtype=np.float64), ego.position, ego.heading)
    flat, which = reference_convex_cover(image, h, w)
    owner = np.full(h * w, -1)
    np.maximum.at(owner, flat, which)
    top = owner[flat] == which
    packed[flat[top]] = np.array(values, dtype=np.uint32)[which[top]]
    instance[flat[top]] = np.array(ids, dtype=np.int32)[which[top]]
    rgba = packed.view(np.uint8).reshape(h, w, 4)
    rgb = np.ascontiguousarray(rgba[..., :3])
    if weather is not None:
        gain, offset = camera.weather.maps(weather)
        add, keep = camera.weather.frame_banks(weather)
        dy, dx = window_offset(seed, h, w)
        out = rgb.astype(np.float32) * gain + offset
        if keep is not None:
            out *= keep[dy : dy + h, dx : dx + w]
        out += add[dy : dy + h, dx : dx + w]
        rgb = np.clip(out, 0.0, 255.0).astype(np.uint8)
    return CameraFrame(rgb, rgba[..., 3].copy(), instance.reshape(h, w))


def random_convex_polygons(rng: np.random.Generator, count: int, scale: float = 1.0) -> np.ndarray:
    """Rectangles of any size and heading (either winding), some on pixel-centre lines, some degenerate."""
    polys = []
    for _ in range(count):
        c, h, (half_l, half_w) = rng.uniform(-10, 70, 2), rng.uniform(0, 6.3), rng.uniform(0.2, 12, 2) * scale
        if rng.random() < 0.2:
            h = rng.choice([0.0, math.pi / 2, math.pi])  # axis-aligned: coefficients of exactly 0 and 1e-16
        u, v = np.array([math.cos(h), math.sin(h)]) * half_l, np.array([-math.sin(h), math.cos(h)]) * half_w
        poly = np.array([c + u + v, c - u + v, c - u - v, c + u - v])[:: rng.choice([1, -1])]
        if rng.random() < 0.25:
            poly = np.round(poly * 2) / 2  # edges through pixel centres: tests that are exactly 0
        if rng.random() < 0.05:
            poly[:] = poly[0]  # no area
        polys.append(poly)
    return np.array(polys)


def test_convex_cover_is_the_reference_rasteriser_bit_for_bit():
    rng = np.random.default_rng(7)
    for trial in range(600):
        count = int(rng.integers(1, 3 * SMALL_BATCH))  # both the small-batch and the array set-up
        polys = random_convex_polygons(rng, count, scale=rng.uniform(0.2, 2.0))
        height, width = int(rng.integers(1, 70)), int(rng.integers(1, 70))
        flat, which = convex_cover(polys, height, width)
        ref_flat, ref_which = reference_convex_cover(polys, height, width)
        np.testing.assert_array_equal(flat, ref_flat, err_msg=f"trial {trial}")
        np.testing.assert_array_equal(which, ref_which, err_msg=f"trial {trial}")
    triangles = np.array([[[3.2, 4.1], [20.5, 7.7], [9.0, 25.3]], [[30.0, 2.0], [31.0, 40.0], [50.0, 20.0]]])
    for got, ref in zip(
        convex_cover(triangles, 40, 60), reference_convex_cover(triangles, 40, 60), strict=True
    ):
        np.testing.assert_array_equal(got, ref)


def test_world_to_image_is_the_reference_transform_bit_for_bit():
    rng = np.random.default_rng(11)
    grid = EgoGrid(128, 96, 3.0, 0.8)
    for _ in range(50):
        points = rng.uniform(-500, 500, (7, 4, 2))
        position, heading = rng.uniform(-500, 500, 2), float(rng.uniform(-7, 7))
        np.testing.assert_array_equal(
            grid.world_to_image(points, position, heading),
            reference_world_to_image(grid, points, position, heading),
        )


def test_cover_tolerance_keeps_exactly_the_same_pixels():
    rng = np.random.default_rng(5)
    tested = 0
    for _ in range(200):
        poly = random_convex_polygons(rng, 1)[0] + 30.0
        tau = cover_tolerance(poly, 64, 80)
        if tau == 0.0:
            continue
        tested += 1
        expected = convex_cover(poly[None], 64, 80)[0]
        for _ in range(5):
            moved = poly + rng.choice([-tau, tau], poly.shape) * rng.choice([1.0, rng.random()])
            np.testing.assert_array_equal(convex_cover(moved[None], 64, 80)[0], expected)
    assert tested > 100
    on_centres = np.array([[10.5, 10.5], [20.5, 10.5], [20.5, 15.5], [10.5, 15.5]])  # edges through centres
    assert cover_tolerance(on_centres, 64, 80) == 0.0


def varied_scenes(town: Town, frames: int, rng: np.random.Generator, turning: bool) -> list[SceneSnapshot]:
    """A drive past a signalised stop line with actors of every kind around (overlapping each other and the
    ego), changing lights, and a heading that turns (or stays the same, as on a straight)."""
    base = scene_before_stop_line(town, signalised(town), distance=25.0)
    kinds = [ActorKind.VEHICLE, ActorKind.CYCLIST, ActorKind.PEDESTRIAN, ActorKind.OBSTACLE]
    scenes = []
    for k in range(frames):
        heading = base.ego.heading + (0.13 * k if turning else 0.0)
        ego = rectangle(1, ActorKind.EGO, ahead(base.ego, 1.7 * k), heading)
        actors = tuple(
            rectangle(
                10 + i,
                kinds[i % 4],
                ahead(ego, *rng.uniform([-15, -12], [45, 12])),
                float(rng.uniform(0, 6.3)),
                *rng.uniform([0.5, 0.5], [12.0, 2.6]),
            )
            for i in range(int(rng.integers(0, 9)))
        )
        lights = tuple(LightState(int(x)) for x in rng.integers(0, 3, len(town.approaches)))
        scenes.append(dataclasses.replace(base, ego=ego, actors=actors, light_states=lights))
    return scenes


@pytest.mark.parametrize("turning", [True, False])
def test_camera_frames_are_the_reference_frames_bit_for_bit(turning):
    rng = np.random.default_rng(3)
    for name in list_towns()[::2]:
        town = load_town(name)
        if not any(a.kind == JunctionKind.SIGNALISED for a in town.approaches):
            continue
        for config in (CameraConfig(), CameraConfig(width=96, height=64, pixels_per_metre=2.0)):
            camera = Camera(town, config)
            for k, scene in enumerate(varied_scenes(town, 16, rng, turning)):
                weather, seed = list(Weather)[k % 4], int(rng.integers(0, 2**31))
                for got, ref in zip(
                    camera.render(scene, weather, seed),
                    reference_render(camera, scene, weather, seed),
                    strict=True,
                ):
                    np.testing.assert_array_equal(got, ref, err_msg=f"{name} {config} frame {k} {weather}")
                    assert got.flags.c_contiguous
                for got, ref in zip(
                    camera.render_clear(scene), reference_render(camera, scene, None), strict=True
                ):
                    np.testing.assert_array_equal(got, ref, err_msg=f"{name} {config} frame {k} clear")


@pytest.mark.parametrize("weather", list(Weather))
def test_the_compiled_weather_pass_is_the_float32_formula_on_every_byte(weather):
    """Every byte value in every channel, with values clipped by the noise: the compiled loop gives the
    whole-image numpy passes' pixels exactly, and the class byte untouched."""
    effects = WeatherEffects(*np.meshgrid(np.linspace(40, -10, 64), np.linspace(-20, 20, 48), indexing="ij"))
    h, w = effects.shape
    rng = np.random.default_rng(7)
    rgba = rng.integers(0, 256, (h, w, 4), dtype=np.uint8)
    rgba[:8, :32, :3] = np.arange(256, dtype=np.uint8).reshape(8, 32, 1)  # every value, every channel
    rgba[50, :, :3], rgba[51, :, :3] = 0, 255  # by the ego (no haze): the noise goes past 0 and 255
    frame = rgba.view(np.uint32)[..., 0]
    gain, offset = effects.maps(weather)
    add, keep = effects.frame_banks(weather)
    for seed in (0, 1, 2**40 + 3):
        rgb, semantic = effects.apply(frame, weather, seed)
        dy, dx = window_offset(seed, h, w)
        want = rgba[..., :3].astype(np.float32) * gain + offset
        if keep is not None:
            want *= keep[dy : dy + h, dx : dx + w]
        want += add[dy : dy + h, dx : dx + w]
        np.testing.assert_array_equal(rgb, np.clip(want, 0.0, 255.0).astype(np.uint8))
        np.testing.assert_array_equal(semantic, rgba[..., 3])
        assert rgb.flags.c_contiguous and semantic.flags.c_contiguous
        assert ((want < 0.0) | (want > 255.0)).any()  # the clipping is exercised


def test_the_weather_refuses_a_frame_of_another_shape_or_type():
    effects = WeatherEffects(np.zeros((8, 6)), np.zeros((8, 6)))
    strided = np.zeros((8, 12), np.uint32)[:, ::2]
    for bad in (np.zeros((8, 7), np.uint32), np.zeros((8, 6), np.int64), strided):
        with pytest.raises(ValueError, match=r"\(8, 6\) uint32"):
            effects.apply(bad, Weather.CLEAR_NOON, 0)


def test_camera_frames_at_and_beyond_the_town_edge_are_the_reference_frames(town):
    camera = Camera(town)
    xmin, ymin, xmax, ymax = town.bounds
    lights = tuple(LightState.RED for _ in town.approaches)
    for k, (x, y) in enumerate(
        [(xmin, ymin), (xmin - 80.0, ymin + 10.0), (xmax + 3.0, ymax - 5.0), (xmax, ymin)]
    ):
        ego = rectangle(1, ActorKind.EGO, (x, y), 0.7 * k)
        other = rectangle(2, ActorKind.VEHICLE, (x + 4.0, y + 1.0), 0.1)
        scene = SceneSnapshot(0.0, ego, (other,), lights)
        for got, ref in zip(
            camera.render(scene, Weather.CLOUDY_SUNSET, k),
            reference_render(camera, scene, Weather.CLOUDY_SUNSET, k),
            strict=True,
        ):
            np.testing.assert_array_equal(got, ref)


def test_a_reshaped_ego_is_rasterised_again(town):
    """The ego's pixels are kept between frames only while its polygon stays put in the image."""
    camera = Camera(town)
    base = scene_before_stop_line(town, signalised(town))
    for length, width in [(4.5, 1.9), (4.5, 1.9), (6.0, 2.4), (2.0, 1.0), (4.5, 1.9)]:
        ego = rectangle(1, ActorKind.EGO, base.ego.position, base.ego.heading, length, width)
        scene = dataclasses.replace(base, ego=ego)
        np.testing.assert_array_equal(
            camera.render(scene).instance, reference_render(camera, scene, None).instance
        )
