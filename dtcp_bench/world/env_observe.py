"""What RouteDrive shows a student each step: the scene snapshot, the camera frame and the observation dict
(image, speed, command, target point), as a mixin of the env that owns the episode's state."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from dtcp_bench.types import RoadOption, Weather
from dtcp_bench.world.road import TownRoad
from dtcp_bench.world.route import PlannedRoute
from dtcp_bench.world.scene import SceneSnapshot
from dtcp_bench.world.snapshots import snapshots
from dtcp_bench.world.town_model import Town
from dtcp_bench.world.traffic import TrafficControl

if TYPE_CHECKING:
    from dtcp_bench.sensors.camera import Camera, CameraFrame


class ObservationMixin:
    """Observation assembly for :class:`~dtcp_bench.world.env.RouteDriveEnv`; every result is cached for
    the step it was made in."""

    # the episode state the env keeps (set by its reset)
    config: dict[str, Any]
    road: TownRoad
    town: Town | None
    route: PlannedRoute | None
    traffic: TrafficControl | None
    weather: Weather
    episode_seed: int
    steps: int
    _progress_index: int
    _camera: Camera | None
    _frame_cache: tuple[int, Any] | None
    _scene_cache: tuple[int, SceneSnapshot] | None

    def _ego_frame(self, points: np.ndarray) -> np.ndarray:
        ego = self.road.ego
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        delta = np.atleast_2d(points) - ego.position
        return np.stack([delta[:, 0] * c + delta[:, 1] * s, -delta[:, 0] * s + delta[:, 1] * c], axis=1)

    def command(self) -> RoadOption:
        assert self.route is not None
        return RoadOption(int(self.route.commands[min(self._progress_index, len(self.route.commands) - 1)]))

    def target_point_world(self) -> np.ndarray:
        assert self.route is not None
        s_now = self.route.cumulative[self._progress_index]
        k = int(np.searchsorted(self.route.keypoint_s, s_now + 5.0))
        k = min(k, len(self.route.keypoints) - 1)
        return self.route.keypoints[k]

    def _observe(self) -> dict[str, Any]:
        cam = self.config["camera"]
        if self.config["render_camera"]:
            image = self.camera_frame().rgb
        else:
            image = np.zeros((cam["height"], cam["width"], 3), dtype=np.uint8)
        return {
            "image": image,
            "speed": np.array([self.road.ego.speed], dtype=np.float32),
            "command": int(self.command()),
            "target_point": self._ego_frame(self.target_point_world())[0].astype(np.float32),
        }

    def scene(self) -> SceneSnapshot:
        """A snapshot of every actor's true polygon, the light states and the route (cached per step)."""
        assert self.traffic is not None and self.route is not None
        cached = self._scene_cache
        if cached is not None and cached[0] == self.steps:
            return cached[1]
        ego = self.road.ego
        others = [v for v in self.road.vehicles + self.road.objects if v is not ego]
        snaps = snapshots([ego, *others])
        scene = SceneSnapshot(
            time=float(self.road.time),
            ego=snaps[0],
            actors=tuple(snaps[1:]),
            light_states=self.traffic.light_states(self.road.time),
            route=self.route.points,
        )
        self._scene_cache = (self.steps, scene)
        return scene

    def _scene_within(self, radius: float) -> SceneSnapshot:
        """A snapshot of only the actors within ``radius`` metres of the ego (not cached)."""
        assert self.traffic is not None and self.route is not None
        ego = self.road.ego
        ego_x, ego_y = ego.position.tolist()
        radius_sq = radius**2
        near = [ego]
        # a scalar loop: cheaper than gathering a few dozen positions into an array when most are culled, and
        # the same float operations as ((positions - ego) ** 2).sum(axis=1) < radius**2, so the same actors
        for obj in self.road.vehicles + self.road.objects:
            if obj is not ego:
                x, y = obj.position.tolist()
                dx, dy = x - ego_x, y - ego_y
                if dx * dx + dy * dy < radius_sq:
                    near.append(obj)
        snaps = snapshots(near)
        return SceneSnapshot(
            time=float(self.road.time),
            ego=snaps[0],
            actors=tuple(snaps[1:]),
            light_states=self.traffic.light_states(self.road.time),
            route=self.route.points,
        )

    def camera_frame(self) -> CameraFrame:
        """The current camera frame (RGB with weather, semantic and instance maps), rendered once per step."""
        if self._frame_cache is not None and self._frame_cache[0] == self.steps:
            return self._frame_cache[1]
        from dtcp_bench.sensors.camera import (  # numba: loaded when first used
            ACTOR_REACH,
            Camera,
            CameraConfig,
        )

        assert self.town is not None
        cam = self._camera
        if cam is None or cam.town is not self.town or cam.config != CameraConfig(**self.config["camera"]):
            cam = self._camera = Camera(self.town, CameraConfig(**self.config["camera"]))
        scene = self._scene_cache[1] if self._scene_cache and self._scene_cache[0] == self.steps else None
        if scene is None:
            # only what the camera can see: it culls actors farther than this itself, so the frame is the same
            scene = self._scene_within(cam.grid.max_distance_m() + ACTOR_REACH)
        frame = cam.render(scene, self.weather, rng_seed=self.episode_seed * 100003 + self.steps)
        self._frame_cache = (self.steps, frame)
        return frame
