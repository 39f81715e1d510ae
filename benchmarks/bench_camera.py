"""Frames per second of the camera sensor against highway-env's EnvViewer drawing the same scene at 128x128.

Run: ``python benchmarks/bench_camera.py [--town NAME] [--frames N]``. Both renderers see the same town
network and the same vehicle poses; the camera also makes its semantic and instance maps and applies a
weather.
"""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import argparse
import dataclasses
import logging
import math
import time
from types import SimpleNamespace

import numpy as np

from dtcp_bench.sensors.bev import Bev
from dtcp_bench.sensors.camera import Camera, CameraConfig
from dtcp_bench.types import ActorKind, LightState, Weather
from dtcp_bench.world.scene import ActorSnapshot, SceneSnapshot
from dtcp_bench.world.town import Town, list_towns, load_town

log = logging.getLogger("bench_camera")

VEHICLE_SIZE = (5.0, 2.0)  # [m] highway-env's Vehicle LENGTH, WIDTH
PEDESTRIAN_SIZE = (0.6, 0.6)  # [m]


def box(actor_id: int, kind: ActorKind, position: np.ndarray, heading: float, size: tuple[float, float]):
    length, width = size
    u = np.array([math.cos(heading), math.sin(heading)])
    v = np.array([-u[1], u[0]])
    p = np.asarray(position, dtype=float)
    poly = np.array(
        [
            p + u * length / 2 + v * width / 2,
            p - u * length / 2 + v * width / 2,
            p - u * length / 2 - v * width / 2,
            p + u * length / 2 - v * width / 2,
        ]
    )
    return ActorSnapshot(actor_id, kind, poly, p, heading, 8.0)


def build_scene(town: Town, vehicles: int = 20, pedestrians: int = 6, seed: int = 0) -> SceneSnapshot:
    """The ego 15 m before a stop line, the other vehicles on lanes around it, pedestrians on sidewalks."""
    rng = np.random.default_rng(seed)
    approach = town.approaches[0]
    lane = town.lane((*approach.edge, 0))
    s_ego = approach.stop_s - 15.0
    ego = box(1, ActorKind.EGO, lane.position(s_ego, 0.0), lane.heading_at(s_ego), VEHICLE_SIZE)
    graph = town.network.graph  # type: ignore[attr-defined]
    lanes = [ln for a in graph for b in graph[a] for ln in graph[a][b] if town.edges[(a, b)].kind == "road"]
    near = sorted(lanes, key=lambda ln: abs(ln.local_coordinates(ego.position)[1]))
    actors: list[ActorSnapshot] = []
    for k in range(vehicles):
        ln = near[k % 4]
        s = float(rng.uniform(0, ln.length))
        if k < 10:  # the first half close to the ego, in view
            s = float(np.clip(ln.local_coordinates(ego.position)[0] + rng.uniform(-12, 35), 0, ln.length))
        actors.append(box(10 + k, ActorKind.VEHICLE, ln.position(s, 0.0), ln.heading_at(s), VEHICLE_SIZE))
    for k in range(pedestrians):
        sw = town.sidewalks[k % len(town.sidewalks)]
        p = sw.start + (sw.end - sw.start) * rng.uniform(0, 1)
        actors.append(box(100 + k, ActorKind.PEDESTRIAN, p, 0.0, PEDESTRIAN_SIZE))
    lights = tuple(LightState(k % 3) for k in range(len(town.approaches)))
    return SceneSnapshot(0.0, ego, tuple(actors), lights)


def moving(scene: SceneSnapshot, frames: int, step: float = 0.2) -> list[SceneSnapshot]:
    """The scene with the ego advanced ``step`` metres along its heading per frame (no pose repeats)."""
    u = np.array([math.cos(scene.ego.heading), math.sin(scene.ego.heading)])
    out = []
    for k in range(frames):
        shift = u * step * k
        ego = scene.ego._replace(polygon=scene.ego.polygon + shift, position=scene.ego.position + shift)
        out.append(dataclasses.replace(scene, ego=ego))
    return out


def time_camera(town: Town, scenes: list[SceneSnapshot], weather: Weather) -> float:
    camera = Camera(town, CameraConfig(width=128, height=128))
    camera.render(scenes[0], weather, 0)  # warm the static layers and weather maps
    t0 = time.perf_counter()
    for k, scene in enumerate(scenes):
        camera.render(scene, weather, k)
    return len(scenes) / (time.perf_counter() - t0)


def time_bev(town: Town, scenes: list[SceneSnapshot]) -> float:
    bev = Bev(town)
    bev.render(scenes[0])
    t0 = time.perf_counter()
    for k, scene in enumerate(scenes):
        bev.render(scene, scenes[max(0, k - 20) : k])
    return len(scenes) / (time.perf_counter() - t0)


def highway_env_viewer(town: Town, scene: SceneSnapshot, pixels_per_metre: float):
    """EnvViewer on an env-like object whose road is the town network with vehicles at the scene's poses."""
    from highway_env.envs.common.graphics import EnvViewer
    from highway_env.road.road import Road
    from highway_env.vehicle.kinematics import Vehicle
    from highway_env.vehicle.objects import Obstacle

    road = Road(network=town.network, np_random=np.random.default_rng(0))  # type: ignore[arg-type]
    ego = Vehicle(road, scene.ego.position, scene.ego.heading, scene.ego.speed)
    road.vehicles.append(ego)
    for a in scene.actors:
        if a.kind == ActorKind.PEDESTRIAN:
            o = Obstacle(road, a.position, a.heading)
            o.LENGTH, o.WIDTH = PEDESTRIAN_SIZE
            road.objects.append(o)
        else:
            road.vehicles.append(Vehicle(road, a.position, a.heading, a.speed))
    config = {
        "offscreen_rendering": True,
        "screen_width": 128,
        "screen_height": 128,
        "scaling": pixels_per_metre,
        "centering_position": [0.5, 0.8],
        "render_agent": False,
        "simulation_frequency": 15,
        "real_time_rendering": False,
    }
    env = SimpleNamespace(road=road, vehicle=ego, config=config, observation_type=None, action_type=None)
    viewer = EnvViewer(env, config)  # type: ignore[arg-type]
    viewer.enabled = True  # SDL_VIDEODRIVER=dummy disables drawing (black frames) unless re-enabled
    return viewer


def time_highway_env(town: Town, scenes: list[SceneSnapshot], pixels_per_metre: float) -> float:
    viewer = highway_env_viewer(town, scenes[0], pixels_per_metre)
    viewer.display()
    image = viewer.get_image()
    if image.shape != (128, 128, 3) or image.max() == 0:
        raise RuntimeError(f"highway-env viewer drew nothing useful: shape {image.shape}, max {image.max()}")
    ego = viewer.env.vehicle
    t0 = time.perf_counter()
    for scene in scenes:
        ego.position = scene.ego.position
        viewer.display()
        viewer.get_image()
    fps = len(scenes) / (time.perf_counter() - t0)
    viewer.close()
    return fps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--town", default="town01_grid", choices=list_towns())
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--baseline-frames", type=int, default=200)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    town = load_town(args.town)
    scene = build_scene(town)
    t0 = time.perf_counter()
    camera = Camera(town)
    camera.render(scene)
    log.info("town %s: static layers + first frame in %.3f s", town.name, time.perf_counter() - t0)
    scenes = moving(scene, args.frames)
    baseline = time_highway_env(town, scenes[: args.baseline_frames], CameraConfig().pixels_per_metre)
    log.info("highway-env EnvViewer 128x128 (road + vehicles, RGB only): %8.1f frames/s", baseline)
    for weather in Weather:
        fps = time_camera(town, scenes, weather)
        log.info(
            "Camera.render 128x128 %-14s (RGB+semantic+instance): %8.1f frames/s = %4.1fx highway-env",
            weather.value,
            fps,
            fps / baseline,
        )
    bev = Bev(town)
    log.info(
        "Bev.render %dx%d, %d channels: %8.1f frames/s",
        bev.config.size,
        bev.config.size,
        len(bev.channels),
        time_bev(town, scenes),
    )


if __name__ == "__main__":
    main()
