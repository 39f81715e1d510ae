"""RouteDrive: drive a planned route through a town with background traffic, lights, stop signs and walkers.

Observation (what a student sees), a Dict:
  image         (H, W, 3) uint8   ego-centred, heading-up camera-like image, with the episode's weather
  speed         (1,) float32      ego speed [m/s]
  command       int in 1..6       CARLA RoadOption value (LEFT=1, RIGHT=2, STRAIGHT=3, LANEFOLLOW=4, ...)
  target_point  (2,) float32      next route keypoint in the ego frame: x forward, y to the right [m]

Action: Box([0, 0, -1], [1, 1, 1]) = (throttle, brake, steer), mapped to the ego's kinematic bicycle model as
  acceleration = throttle · MAX_ACCELERATION − brake · MAX_DECELERATION    [m/s²] (never below standstill)
  steering     = steer · MAX_STEERING_ANGLE                                [rad], positive steers right

Privileged state for experts (``env.unwrapped.privileged()``): BEV masks, ego pose, route, actors and light
states. ``info`` reports route progress and events by name as they happen. Simulated time only.
"""

from __future__ import annotations

import copy
import os
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv

from dtcp_bench.errors import ConfigError, UnknownNameError
from dtcp_bench.types import LightState, Weather
from dtcp_bench.world.ego import (
    EGO_ID,
    MAX_ACCELERATION,
    MAX_DECELERATION,
    MAX_STEERING_ANGLE,
    EgoVehicle,
    control_to_vehicle_action,
)
from dtcp_bench.world.env_config import PRESETS, default_config, resolve_config
from dtcp_bench.world.env_events import (
    OFF_ROAD_MARGIN,
    WRONG_WAY_ANGLE,
    StopServed,
    collision_events,
    lane_status,
    segments_cross,
    stop_line_events,
)
from dtcp_bench.world.env_observe import ObservationMixin
from dtcp_bench.world.env_privileged import PrivilegedMixin
from dtcp_bench.world.env_spawn import (
    CRASH_CLEAR_TIME,
    RESPAWN_CLEARANCE,
    STUCK_BEHIND_OBSTACLE_TIME,
    spawn_background,
    sweep_background,
)
from dtcp_bench.world.road import TownRoad
from dtcp_bench.world.route import (
    PlannedRoute,
    RouteRequest,
    edges_for_request,
    parse_route_request,
    plan_route,
)
from dtcp_bench.world.scenarios_runtime import ScenarioRunner, ScenarioWorld
from dtcp_bench.world.scene import SceneSnapshot
from dtcp_bench.world.snapshots import MIN_ACTORS_FOR_NUMPY_CORNERS
from dtcp_bench.world.town import TOWNS_DIR, Town, list_towns, load_town, parse_town
from dtcp_bench.world.traffic import TrafficControl

if TYPE_CHECKING:
    from dtcp_bench.sensors.bev import Bev
    from dtcp_bench.sensors.camera import Camera

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

GOAL_DISTANCE = 10.0  # [m] the route is complete within this of its end, past 99 % progress
PROGRESS_WINDOW = 8  # [m] of dense route searched ahead of the current progress each step

_StopServed = StopServed  # the names tests and other packages import from here
_segments_cross = segments_cross


class RouteDriveEnv(PrivilegedMixin, AbstractEnv):
    """The route-driving env (see the module docstring): it owns the episode (reset, step, progress, info);
    observations come from :class:`ObservationMixin`, the privileged state from :class:`PrivilegedMixin`."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012
    road: TownRoad  # set by reset(); None before the first reset (highway-env's convention)

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self._user_config = resolve_config(config)
        self.town: Town | None = None
        self.route: PlannedRoute | None = None
        self.traffic: TrafficControl | None = None
        self.weather = Weather.CLEAR_NOON
        self.episode_seed = 0
        self._camera: Camera | None = None
        self._bev: Bev | None = None
        self._history: list[SceneSnapshot] = []
        self._frame_cache: tuple[int, Any] | None = None
        self._scene_cache: tuple[int, SceneSnapshot] | None = None
        self._lane_status_cache: tuple[int, dict[str, bool]] | None = None
        self._next_actor_id = EGO_ID + 1
        self._constructing = True  # AbstractEnv.__init__ calls reset(); no episode is built until the user's
        super().__init__(config=None, render_mode=render_mode)
        self._constructing = False

    # ---------------------------------------------------------------- highway-env plumbing
    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(default_config())
        return config

    def configure(self, config: dict) -> None:
        if config:
            self.config.update(resolve_config({**self._user_config, **config}))

    def define_spaces(self) -> None:
        self.config.update(self._user_config)
        cam = self.config["camera"]
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (cam["height"], cam["width"], 3), dtype=np.uint8),
                "speed": spaces.Box(0.0, np.inf, (1,), dtype=np.float32),
                "command": spaces.Discrete(6, start=1),
                "target_point": spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(
            np.array([0.0, 0.0, -1.0], dtype=np.float32),
            np.array([1.0, 1.0, 1.0], dtype=np.float32),
            dtype=np.float32,
        )

    # ---------------------------------------------------------------- episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if getattr(self, "_constructing", False):
            return None, {}
        gym.Env.reset(self, seed=seed)
        options = dict(options or {})
        if "config" in options:
            self._user_config = resolve_config({**self._user_config, **options.pop("config")})
        self.define_spaces()
        self.episode_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        rng = np.random.default_rng(self.episode_seed)
        route_opts = options.pop("route", None)
        if options:
            raise ConfigError(None, f"options.{sorted(options)[0]}", "'config' or 'route'", sorted(options))
        self.time = self.steps = 0
        self.done = False
        self._history = []
        self._frame_cache = None
        self._scene_cache = None
        self._lane_status_cache = None
        self._events_seen = 0
        self._build_episode(rng, route_opts)
        obs = self._observe()
        info = self._info(obs, None)
        return obs, info

    def _build_episode(self, rng: np.random.Generator, route_opts: dict | RouteRequest | None) -> None:
        cfg = self.config
        raw = route_opts if route_opts is not None else (cfg["route"] or {})
        request = raw if isinstance(raw, RouteRequest) else parse_route_request(dict(raw))
        self.request = request
        self.town = load_town(request.town or cfg["town"] or _default_town())
        weather = request.weather or cfg["weather"]
        if weather is None:
            weather = list(Weather)[int(rng.integers(len(Weather)))]
        try:
            self.weather = Weather(weather)
        except ValueError:
            raise UnknownNameError("weather", str(weather), [w.value for w in Weather]) from None
        self.town.network.fast_paths = bool(cfg["fast_paths"])
        self._stop_served = StopServed(self.town)
        self.traffic = TrafficControl(self.town, rng)
        self.road = TownRoad(
            self.town,
            self.traffic,
            np.random.RandomState(int(rng.integers(2**31 - 1))),
            cfg["simulation_frequency"],
            fast_paths=cfg["fast_paths"],
        )
        self.road.record_history = False
        edges = edges_for_request(self.town, request, rng, tuple(cfg["route_length"]))
        start_offset = request.start_offset if request.start_offset is not None else cfg["start_offset"]
        self.route = plan_route(self.town, edges, start_s=float(start_offset))
        lane = self.town.lane(self.route.lanes[0])
        s0 = self.route.start_s
        ego = EgoVehicle(self.road, lane.position(s0, 0.0), lane.heading_at(s0), float(cfg["start_speed"]))
        self.road.vehicles.append(ego)
        self.road.ego = ego
        self.controlled_vehicles = [ego]
        self._next_actor_id = EGO_ID + 1
        self._progress_index = 0
        world = ScenarioWorld(self.road, self.town, self.route, self._new_id, self._progress_s)
        self.scenarios = ScenarioRunner(world, request.scenarios, rng)
        counts = {
            "vehicles": request.vehicles if request.vehicles is not None else cfg["vehicles"],
            "cyclists": request.cyclists if request.cyclists is not None else cfg["cyclists"],
            "pedestrians": request.pedestrians if request.pedestrians is not None else cfg["pedestrians"],
        }
        clearance = float(cfg["spawn_clearance"])
        spawn_background(
            self.road, self.town, rng, counts, clearance, self._new_id, obstacles=cfg["obstacles"]
        )
        max_seconds = cfg["max_seconds"]
        self.max_seconds = float(max_seconds) if max_seconds else 0.8 * self.route.length + 5.0
        self._update_ego_plan()

    def _new_id(self) -> int:
        self._next_actor_id += 1
        return self._next_actor_id - 1

    def _progress_s(self) -> float:
        """[m] the ego's progress along the route."""
        assert self.route is not None
        return float(self.route.cumulative[self._progress_index])

    # ---------------------------------------------------------------- stepping
    def step(self, action):
        if self.road is None or self.route is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (3,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be 3 finite numbers (throttle, brake, steer), got {action!r}")
        action = np.clip(action, self.action_space.low, self.action_space.high)
        ego = self.road.ego
        prev_position = ego.position.copy()
        prev_speed = float(ego.speed)
        log_start = len(self.road.collision_log)
        frames = int(self.config["simulation_frequency"] // self.config["policy_frequency"])
        dt = 1.0 / self.config["simulation_frequency"]
        self.scenarios.update()
        for _ in range(frames):
            self.road.act()
            ego.act(control_to_vehicle_action(action))
            self.road.step(dt)
            ego.crashed = False  # collisions are logged; the ego keeps driving as in CARLA
            self.steps += 1
            self._despawn_and_refill()
        self.time = float(self.road.time)  # type: ignore[assignment]  # highway-env declares time as int
        self._frame_cache = None
        self._update_progress()
        self._update_ego_plan()
        self._stop_served.update(self.time, ego.position, float(ego.heading), float(ego.speed))
        obs = self._observe()
        new_collisions = self.road.collision_log[log_start:]
        events = self._events(prev_position, prev_speed, new_collisions)
        terminated = bool(self._route_completed())
        truncated = bool(self.time >= self.max_seconds - 1e-9)
        reward = float(self._last_progress_gain)
        info = self._info(obs, action)
        info["events"] = events
        return obs, reward, terminated, truncated, info

    def _despawn_and_refill(self) -> None:
        assert self.town is not None
        keep, removed, removed_walkers = sweep_background(self.road, self.town)
        if removed or removed_walkers:
            self.road.vehicles = keep
            rng = np.random.default_rng([self.episode_seed, self.steps])
            counts = {"vehicles": removed, "cyclists": 0, "pedestrians": removed_walkers}
            clearance = max(float(self.config["spawn_clearance"]), RESPAWN_CLEARANCE)
            spawn_background(self.road, self.town, rng, counts, clearance, self._new_id)

    def _update_progress(self) -> None:
        assert self.route is not None
        ego = self.road.ego
        i0 = self._progress_index
        i1 = min(len(self.route.points), i0 + int(PROGRESS_WINDOW / 1.0) + 1 + int(ego.speed * 0.2))
        window = self.route.points[i0:i1]
        d = np.linalg.norm(window - ego.position, axis=1)
        best = i0 + int(np.argmin(d))
        self._last_progress_gain = float(self.route.cumulative[best] - self.route.cumulative[i0])
        self._progress_index = max(i0, best)

    def _update_ego_plan(self) -> None:
        """Tell background traffic which connector the ego will take next (it is privileged to the world)."""
        assert self.route is not None and self.town is not None
        ego = self.road.ego
        cur = (ego.lane_index[0], ego.lane_index[1]) if ego.lane_index else None
        edges = self.route.edges
        idx = edges.index(cur) if cur in edges else None
        ego.planned_connector = None
        if idx is not None and idx + 1 < len(edges) and self.town.edges[edges[idx]].kind == "road":
            ego.planned_connector = edges[idx + 1]

    def _route_completed(self) -> bool:
        assert self.route is not None
        ego = self.road.ego
        frac = float(self.route.cumulative[self._progress_index]) / max(self.route.length, 1e-9)
        to_goal = float(np.linalg.norm(ego.position - self.route.points[-1]))
        return bool(frac > 0.99 and to_goal < GOAL_DISTANCE)

    # ---------------------------------------------------------------- events and info
    def _events(self, prev_position: np.ndarray, prev_speed: float, collisions) -> list[dict[str, Any]]:
        assert self.town is not None and self.traffic is not None
        ego = self.road.ego
        events = collision_events(collisions)
        events += stop_line_events(
            self.town, self.traffic, self._stop_lines(), prev_position, ego, self.road.time
        )
        if self.is_off_road():
            events.append(
                {"kind": "off_road", "time": float(self.road.time), "position": ego.position.tolist()}
            )
        return events

    def _stop_lines(self) -> np.ndarray:
        """(A, 2, 2) stop-line segments of the town's approaches, cached per town."""
        assert self.town is not None
        cached = getattr(self, "_stop_line_cache", None)
        if cached is None or cached[0] is not self.town:
            lines = np.array([a.stop_line for a in self.town.approaches], dtype=float).reshape(-1, 2, 2)
            self._stop_line_cache = (self.town, lines)
            return lines
        return cached[1]

    def is_off_road(self) -> bool:
        return self.lane_status()["off_road"]

    def lane_status(self) -> dict[str, bool]:
        """Where the ego is with respect to the driving lanes (off_road, wrong_way, in_junction: see
        :func:`dtcp_bench.world.env_events.lane_status`), computed once per step."""
        assert self.town is not None
        cached = self._lane_status_cache
        if cached is not None and cached[0] == self.steps:
            return cached[1]  # the env's events and the evaluator's scorer both ask every step
        status = lane_status(self.town, self.road.network, self.road.ego)
        self._lane_status_cache = (self.steps, status)
        return status

    def _info(self, obs, action) -> dict[str, Any]:
        assert self.route is not None
        ego = self.road.ego
        progress_m = float(self.route.cumulative[self._progress_index])
        return {
            "time": float(self.road.time),
            "seed": self.episode_seed,
            "town": self.town.name if self.town else None,
            "weather": self.weather.value,
            "route_progress_m": progress_m,
            "route_length_m": float(self.route.length),
            "route_completion": 100.0 * progress_m / max(self.route.length, 1e-9),
            "distance_to_route_m": float(np.min(np.linalg.norm(self.route.points - ego.position, axis=1))),
            "ego_position": ego.position.tolist(),
            "ego_heading": float(ego.heading),
            "speed": float(ego.speed),
            "command": int(self.command()),
            "scenarios": self.scenarios.status(),
            "events": [],
        }

    # ---------------------------------------------------------------- highway-env's own viewer
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from highway_env.envs.common.graphics import EnvViewer

        if getattr(self, "viewer", None) is None:
            viewer = EnvViewer(self)
            viewer.enabled = True  # probe gotcha 1: headless viewers are disabled and render black
            self.viewer = viewer
        self.enable_auto_render = False  # gotcha 2: never render discarded intermediate frames
        self.viewer.display()
        return self.viewer.get_image()

    @property
    def vehicle(self):
        return self.road.ego if self.road is not None else None

    def _reward(self, action) -> float:  # AbstractEnv hook; rewards are computed in step()
        return 0.0

    def _is_terminated(self) -> bool:
        return self._route_completed()

    def _is_truncated(self) -> bool:
        return self.time >= self.max_seconds

    def _reset(self) -> None:  # AbstractEnv hook, unused: reset() is overridden
        pass

    def __deepcopy__(self, memo):
        return copy.copy(self)


def _default_town() -> str:
    for name in list_towns():
        if parse_town(TOWNS_DIR / f"{name}.toml").split == "train":
            return name
    raise UnknownNameError("town", "<default>", list_towns())


__all__ = [
    "CRASH_CLEAR_TIME",
    "EGO_ID",
    "MAX_ACCELERATION",
    "MAX_DECELERATION",
    "MAX_STEERING_ANGLE",
    "MIN_ACTORS_FOR_NUMPY_CORNERS",
    "OFF_ROAD_MARGIN",
    "PRESETS",
    "RESPAWN_CLEARANCE",
    "STUCK_BEHIND_OBSTACLE_TIME",
    "WRONG_WAY_ANGLE",
    "EgoVehicle",
    "LightState",
    "ObservationMixin",
    "PrivilegedMixin",
    "RouteDriveEnv",
    "control_to_vehicle_action",
    "default_config",
    "resolve_config",
]
