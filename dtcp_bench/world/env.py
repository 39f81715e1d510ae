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
import math
import os
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.vehicle.kinematics import Vehicle

from dtcp_bench.errors import ConfigError, UnknownNameError
from dtcp_bench.scoring import DEFAULT_CRITERIA, StopLine, StopSignMonitor
from dtcp_bench.types import ActorKind, LightState, RoadOption, Weather
from dtcp_bench.world.actors import Cyclist, Pedestrian, StaticObstacle, TownVehicle, actor_kind
from dtcp_bench.world.road import TownRoad
from dtcp_bench.world.route import (
    PlannedRoute,
    RouteRequest,
    edges_for_request,
    parse_route_request,
    plan_route,
)
from dtcp_bench.world.scenarios_runtime import ScenarioRunner, ScenarioWorld
from dtcp_bench.world.scene import ActorSnapshot, SceneSnapshot
from dtcp_bench.world.town import Town, approach_lines, list_towns, load_town
from dtcp_bench.world.traffic import TrafficControl

if TYPE_CHECKING:
    from dtcp_bench.sensors.bev import Bev
    from dtcp_bench.sensors.camera import Camera, CameraFrame

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

MAX_ACCELERATION = 3.5  # [m/s²] at full throttle
MAX_DECELERATION = 8.0  # [m/s²] at full brake
MAX_STEERING_ANGLE = 0.6  # [rad] at steer = ±1
EGO_ID = 1
WRONG_WAY_ANGLE = math.radians(120)  # [rad] heading against the nearest lane beyond this is wrong-way
OFF_ROAD_MARGIN = 1.3  # [m] beyond half a lane width from the nearest lane centre counts as off-road
RESPAWN_CLEARANCE = 40.0  # [m] replacements for removed actors appear at least this far from the ego
STUCK_BEHIND_OBSTACLE_TIME = 5.0  # [s] stopped behind a static obstacle before a background car turns off
CRASH_CLEAR_TIME = 3.0  # [s] crashed background actors are removed (and replaced) after this
GOAL_DISTANCE = 10.0  # [m] the route is complete within this of its end, past 99 % progress
PROGRESS_WINDOW = 8  # [m] of dense route searched ahead of the current progress each step
MIN_ACTORS_FOR_NUMPY_CORNERS = 16  # [] below this many actors, snapshot corners are cheaper in Python floats
_CORNER_SIGNS = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [1.0, -1.0]])  # rear-right ... front-right


def default_config() -> dict[str, Any]:
    """The complete nested configuration, with units. Users override keys; nested dicts merge one level."""
    return {
        "town": None,  # town name; None: the first training town
        "route": None,  # {"edges": [...]} or {"start": [from, to], "turns": [...]} ; None: random route
        "route_length": [300.0, 800.0],  # [m] bounds of a random route
        "weather": None,  # Weather name; None: drawn from the seed
        "vehicles": 20,  # background cars []
        "cyclists": 2,  # []
        "pedestrians": 12,  # []
        "obstacles": [],  # [{"position": [x, y], "heading": rad, "length": m, "width": m}]
        "simulation_frequency": 10,  # [Hz]
        "policy_frequency": 10,  # [Hz]
        "max_seconds": None,  # [s] truncation; None: the leaderboard timeout 0.8 s/m · length + 5 s
        "start_offset": 5.0,  # [m] into the first route edge
        "start_speed": 0.0,  # [m/s]
        "camera": {"width": 128, "height": 128, "pixels_per_metre": 3.0, "ego_row_fraction": 0.8},
        "bev": {
            "size": 64,
            "pixels_per_metre": 2.0,
            "ego_row_fraction": 0.75,
            "history": 4,
            "history_stride": 2,
        },
        "fast_paths": True,  # use the speed layer (bitwise identical to stock highway-env)
        "render_camera": True,  # render the camera image into observations
        "spawn_clearance": 25.0,  # [m] background actors keep this far from the ego at spawn
        "screen_width": 600,  # [px] highway-env's own viewer (env.render)
        "screen_height": 600,  # [px]
        "scaling": 3.0,  # [px/m] highway-env's own viewer
        "offscreen_rendering": True,
    }


PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "lite": {
        "vehicles": 6,
        "cyclists": 1,
        "pedestrians": 4,
        "route_length": [150.0, 300.0],
        "camera": {"width": 64, "height": 64, "pixels_per_metre": 2.0, "ego_row_fraction": 0.8},
        "bev": {
            "size": 32,
            "pixels_per_metre": 1.0,
            "ego_row_fraction": 0.75,
            "history": 2,
            "history_stride": 2,
        },
    },
}


def resolve_config(overrides: dict[str, Any] | None) -> dict[str, Any]:
    """Defaults ← preset ← overrides, nested dicts merged, unknown keys refused with a suggestion."""
    overrides = dict(overrides or {})
    preset = overrides.pop("preset", "default")
    if preset not in PRESETS:
        raise UnknownNameError("preset", preset, PRESETS)
    config = default_config()
    for layer in (PRESETS[preset], overrides):
        for key, value in layer.items():
            if key not in config:
                from dtcp_bench.errors import did_you_mean

                raise ConfigError(None, key, "a RouteDrive config key", key, did_you_mean(key, config))
            if isinstance(config[key], dict) and isinstance(value, dict):
                unknown = set(value) - set(config[key])
                if unknown:
                    raise ConfigError(
                        None, f"{key}.{sorted(unknown)[0]}", f"one of {sorted(config[key])}", value
                    )
                config[key] = {**config[key], **value}
            else:
                config[key] = value
    if config["simulation_frequency"] % config["policy_frequency"]:
        raise ConfigError(
            None, "simulation_frequency", "a multiple of policy_frequency", config["simulation_frequency"]
        )
    return config


class EgoVehicle(Vehicle):
    """The agent's car: highway-env's kinematic bicycle, no reverse gear."""

    LENGTH = 4.6  # [m]
    WIDTH = 1.9  # [m]
    MAX_SPEED = 30.0  # [m/s]
    speed: float
    heading: float
    position: np.ndarray

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0) -> None:
        super().__init__(road, position, heading, speed)
        self.actor_id = EGO_ID
        self.planned_connector = None
        self.color = None

    @property
    def kind(self) -> ActorKind:
        return ActorKind.EGO

    def step(self, dt: float) -> None:
        speed = float(self.speed)
        acc = self.action.get("acceleration", 0.0)
        self.action["acceleration"] = max(float(acc), -speed / dt)
        pushed = self.impact is not None and bool(np.any(self.impact))
        before = self.position.copy()
        super().step(dt)
        self.speed = max(float(self.speed), 0.0)
        if pushed:
            # highway-env moves a car out of what it hit but leaves its speed alone: a car pinned against an
            # obstacle would keep reporting (and being scored at) a speed it does not move at
            moved = float(np.dot(self.position - before, [math.cos(self.heading), math.sin(self.heading)]))
            self.speed = min(self.speed, max(moved / dt, 0.0))


def control_to_vehicle_action(action: np.ndarray) -> dict[str, float]:
    """(throttle, brake, steer) → highway-env's {'acceleration', 'steering'} (see the module docstring)."""
    throttle, brake, steer = (float(x) for x in action)
    return {
        "acceleration": throttle * MAX_ACCELERATION - brake * MAX_DECELERATION,
        "steering": steer * MAX_STEERING_ANGLE,
    }


class RouteDriveEnv(AbstractEnv):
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
        self._stop_served = _StopServed(self.town)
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
        self._spawn_background(rng, counts, obstacles=cfg["obstacles"])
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

    def _spawn_background(
        self,
        rng: np.random.Generator,
        counts: dict[str, int],
        obstacles: list | tuple = (),
        clearance_override: float | None = None,
    ) -> None:
        cfg = self.config
        town = self.town
        assert town is not None and self.route is not None
        road_edges = sorted(town.road_edges())
        taken: list[np.ndarray] = [self.road.ego.position.copy()]
        taken += [v.position.copy() for v in self.road.vehicles + self.road.objects if v is not self.road.ego]
        clearance = float(cfg["spawn_clearance"]) if clearance_override is None else clearance_override

        def free(p: np.ndarray, gap: float) -> bool:
            return bool(
                all(np.linalg.norm(p - q) > gap for q in taken[1:])
                and np.linalg.norm(p - taken[0]) > clearance
            )

        for klass, count in ((TownVehicle, int(counts["vehicles"])), (Cyclist, int(counts["cyclists"]))):
            placed, tries = 0, 0
            while placed < count and tries < 30 * max(count, 1):
                tries += 1
                edge = road_edges[int(rng.integers(len(road_edges)))]
                lanes = town.network.graph[edge[0]][edge[1]]  # type: ignore[attr-defined]
                lane_id = len(lanes) - 1 if klass is Cyclist else int(rng.integers(len(lanes)))
                lane = lanes[lane_id]
                if lane.length < 20:
                    continue
                s = float(rng.uniform(5.0, lane.length - 15.0))
                p = lane.position(s, 0.0)
                if not free(p, 20.0):
                    continue
                speed = float(rng.uniform(0.3, 0.8)) * (lane.speed_limit or 10.0)
                v = klass(
                    self.road,
                    p,
                    lane.heading_at(s),
                    speed,
                    target_lane_index=(*edge, lane_id),
                    target_speed=min(
                        klass.DEFAULT_TARGET_SPEED * float(rng.uniform(0.85, 1.15)), lane.speed_limit or 10.0
                    ),
                    actor_id=self._new_id(),
                )
                v.route = [(*edge, lane_id)]
                self.road.vehicles.append(v)
                taken.append(p)
                placed += 1
        placed, tries = 0, 0
        n_walkers = int(counts["pedestrians"])
        while town.sidewalks and placed < n_walkers and tries < 30 * n_walkers:
            tries += 1
            sw = town.sidewalks[int(rng.integers(len(town.sidewalks)))]
            t = float(rng.uniform(0.1, 0.9))
            p = sw.start + t * (sw.end - sw.start)
            if not free(p, 2.0):
                continue
            placed += 1
            taken.append(p)
            ped = Pedestrian(self.road, p, actor_id=self._new_id(), speed=float(rng.uniform(1.0, 1.6)))
            self.road.pedestrians.plan_next(ped)
            self.road.vehicles.append(ped)
        for ob in obstacles:
            self.road.objects.append(
                StaticObstacle(
                    self.road,
                    np.array(ob["position"], float),
                    float(ob.get("heading", 0.0)),
                    float(ob.get("length", 2.0)),
                    float(ob.get("width", 1.5)),
                    actor_id=self._new_id(),
                )
            )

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
        town = self.town
        assert town is not None
        keep = []
        removed = removed_walkers = 0
        for v in self.road.vehicles:
            if isinstance(v, TownVehicle):
                info = town.edges.get((v.lane_index[0], v.lane_index[1]))
                at_sink = (
                    info is not None
                    and info.kind == "road"
                    and v.lane_index[1] not in town.successors
                    and v.lane.local_coordinates(v.position)[0] > v.lane.length - 3.0
                )
                if (
                    at_sink
                    or (v.crash_time is not None and self.road.time - v.crash_time > CRASH_CLEAR_TIME)
                    or self._stuck_behind_obstacle(v)
                ):
                    removed += 1
                    continue
            elif (
                isinstance(v, Pedestrian)
                and v.crash_time is not None
                and self.road.time - v.crash_time > CRASH_CLEAR_TIME
            ):
                removed_walkers += 1
                continue
            keep.append(v)
        if removed or removed_walkers:
            self.road.vehicles = keep
            rng = np.random.default_rng([self.episode_seed, self.steps])
            counts = {"vehicles": removed, "cyclists": 0, "pedestrians": removed_walkers}
            clearance = max(float(self.config["spawn_clearance"]), RESPAWN_CLEARANCE)
            self._spawn_background(rng, counts, clearance_override=clearance)

    def _stuck_behind_obstacle(self, v: TownVehicle) -> bool:
        """A background car queued behind a static obstacle turns off (is replaced elsewhere) after a while,
        as leaderboard traffic never queues behind scenario props; only the ego has to get past them."""
        if v.stopped_time < STUCK_BEHIND_OBSTACLE_TIME:
            return False
        front, _ = self.road.neighbour_vehicles(v, v.target_lane_index)
        if not isinstance(front, StaticObstacle):
            return False
        return bool(np.linalg.norm(front.position - v.position) < 20.0)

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

    # ---------------------------------------------------------------- observations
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
        snaps = _snapshots([ego, *others])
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
        snaps = _snapshots(near)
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
        from dtcp_bench.sensors.camera import ACTOR_REACH, Camera, CameraConfig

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

    def bev(self) -> np.ndarray:
        from dtcp_bench.sensors.bev import Bev, BevConfig

        assert self.town is not None
        cfg = BevConfig(**self.config["bev"])
        if self._bev is None or self._bev.town is not self.town or self._bev.config != cfg:
            self._bev = Bev(self.town, cfg)
        scene = self.scene()
        return self._bev.render(scene, self._history_for_bev(scene), served_stops=self.served_stops())

    def served_stops(self) -> frozenset[int]:
        """Approach indices of the stop signs the ego has come to a full stop at and not yet left (LB's
        RunningStopTest: stopped below 0.1 m/s within 20 m upstream of the line). The BEV stops drawing them,
        as Roach draws a stop sign only until it is served."""
        return self._stop_served.served()

    def _history_for_bev(self, scene: SceneSnapshot) -> list[SceneSnapshot]:
        if (
            not self._history or self._history[-1] is not scene
        ):  # once per step, however often bev() is called
            self._history.append(scene)
        keep = (self.config["bev"]["history"]) * self.config["bev"]["history_stride"] + 1
        self._history = self._history[-keep:]
        return list(self._history[:-1])  # Bev.render wants the past only, oldest first

    def privileged(self, bev: bool = True) -> dict[str, Any]:
        """Everything an expert may know: BEV (rendered only when asked), ego state, route, actors, lights."""
        assert self.route is not None and self.traffic is not None and self.town is not None
        ego = self.road.ego
        return {
            "bev": self.bev() if bev else None,
            "ego": {
                "position": ego.position.copy(),
                "heading": float(ego.heading),
                "speed": float(ego.speed),
                "lane_index": ego.lane_index,
            },
            "route": self.route,
            "progress_index": int(self._progress_index),
            "scene": self.scene(),
            "command": self.command(),
            "target_point": self.target_point_world(),
            "light_states": self.traffic.light_states(self.road.time),
            "town": self.town,
            "time": float(self.road.time),
        }

    # ---------------------------------------------------------------- events and info
    def _events(self, prev_position: np.ndarray, prev_speed: float, collisions) -> list[dict[str, Any]]:
        assert self.town is not None and self.traffic is not None
        ego = self.road.ego
        events: list[dict[str, Any]] = []
        for c in collisions:
            events.append(
                {
                    "kind": "collision",
                    "time": c.time,
                    "other_kind": c.other_kind.value,
                    "other_id": c.other_id,
                    "position": list(c.position),
                    "ego_speed": c.ego_speed,
                }
            )
        lines = self._stop_lines()
        reach = float(np.linalg.norm(ego.position - prev_position)) + 10.0  # [m] lines are at most ~8 m long
        near = np.flatnonzero(np.linalg.norm(lines[:, 0] - ego.position, axis=1) < reach).tolist()
        for i in near:
            a = self.town.approaches[i]
            p0, p1 = lines[i, 0], lines[i, 1]
            if _segments_cross(prev_position, ego.position, p0, p1):
                direction = (p1 - p0) @ np.array([[0.0, -1.0], [1.0, 0.0]])  # left normal of the line
                moving = ego.position - prev_position
                if float(np.dot(moving, direction)) <= 0:
                    continue  # crossing the line backwards or from the other side of the road
                state = self.traffic.light_state(i, self.road.time)
                events.append(
                    {
                        "kind": "stop_line_crossed",
                        "time": float(self.road.time),
                        "approach": i,
                        "junction": a.junction,
                        "control": a.kind.value,
                        "light": state.name.lower() if a.kind.value == "signalised" else None,
                        "speed": float(ego.speed),
                    }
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
        """Where the ego is with respect to the driving lanes (the leaderboard's OutsideRouteLanesTest).

        off_road: farther than half a lane width + OFF_ROAD_MARGIN from the nearest lane centre line;
        wrong_way: on a road (not in a junction) with the nearest lane pointing against the ego (> 120°);
        in_junction: the nearest lane is a junction connector, ring, entry or exit.
        """
        assert self.town is not None
        cached = self._lane_status_cache
        if cached is not None and cached[0] == self.steps:
            return cached[1]  # the env's events and the evaluator's scorer both ask every step
        ego = self.road.ego
        index = self.road.network.get_closest_lane_index(ego.position, None)
        lane = self.road.network.get_lane(index)
        s, lat = lane.local_coordinates(ego.position)
        outside_ends = s < -1.0 or s > lane.length + 1.0
        off_road = bool(abs(lat) > lane.width_at(s) / 2 + OFF_ROAD_MARGIN or outside_ends)
        info = self.town.edges.get((index[0], index[1]))
        in_junction = info is not None and info.kind != "road"
        angle = abs((float(ego.heading) - lane.heading_at(s) + math.pi) % (2 * math.pi) - math.pi)
        wrong_way = bool(not in_junction and not off_road and angle > WRONG_WAY_ANGLE)
        status = {"off_road": off_road, "wrong_way": wrong_way, "in_junction": bool(in_junction)}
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
    from dtcp_bench.world.town import TOWNS_DIR, parse_town

    for name in list_towns():
        if parse_town(TOWNS_DIR / f"{name}.toml").split == "train":
            return name
    raise UnknownNameError("town", "<default>", list_towns())


def _snapshots(objects: list) -> list[ActorSnapshot]:
    """Snapshots with each object's rectangle (LENGTH × WIDTH about its position and heading).

    Same corners as highway-env's ``RoadObject.polygon()`` (rear-right, rear-left, front-left, front-right in
    its frame), ``(c·lx − s·ly + x, s·lx + c·ly + y)`` with the sines and cosines from one numpy call each.
    """
    if not objects:
        return []
    pos = np.array([o.position for o in objects], dtype=float)
    heading = np.array([o.heading for o in objects], dtype=float)
    corners = _corners_scalar if len(objects) < MIN_ACTORS_FOR_NUMPY_CORNERS else _corners_numpy
    polygons = corners(objects, pos, heading)
    snaps = []
    for o, polygon, position, yaw in zip(objects, polygons, pos, heading.tolist(), strict=True):
        kind = getattr(o, "kind", None)
        snaps.append(
            ActorSnapshot(
                id=int(getattr(o, "actor_id", 0)),
                kind=kind if isinstance(kind, ActorKind) else actor_kind(o),
                polygon=polygon,
                position=position,
                heading=yaw,
                speed=float(o.speed),
            )
        )
    return snaps


def _corners_numpy(objects: list, pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(N, 4, 2) corners in one elementwise numpy expression over all objects."""
    local = np.array([(o.LENGTH / 2, o.WIDTH / 2) for o in objects])[:, None, :] * _CORNER_SIGNS
    lx, ly = local[..., 0], local[..., 1]
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    polygons = np.empty((len(objects), 4, 2))
    np.subtract(c * lx, s * ly, out=polygons[..., 0])
    np.add(s * lx, c * ly, out=polygons[..., 1])
    polygons += pos[:, None, :]
    return polygons


def _corners_scalar(objects: list, pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """The same corners from the same float operations in the same order, in Python floats one object at a
    time: for the few actors of a camera frame this beats a dozen small numpy calls, bit for bit the same."""
    cos, sin = np.cos(heading).tolist(), np.sin(heading).tolist()
    corners: list[float] = []
    for o, (x, y), c, s in zip(objects, pos.tolist(), cos, sin, strict=True):
        front, left = o.LENGTH / 2, o.WIDTH / 2
        rear, right = -front, -left
        corners += (c * rear - s * right + x, s * rear + c * right + y)
        corners += (c * rear - s * left + x, s * rear + c * left + y)
        corners += (c * front - s * left + x, s * front + c * left + y)
        corners += (c * front - s * right + x, s * front + c * right + y)
    return np.array(corners).reshape(-1, 4, 2)


def _segments_cross(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> bool:
    def orient(p, q, r) -> float:
        return float((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    d1, d2 = orient(b0, b1, a0), orient(b0, b1, a1)
    d3, d4 = orient(a0, a1, b0), orient(a0, a1, b1)
    return (d1 > 0) != (d2 > 0) and (d3 > 0) != (d4 > 0) and d1 != 0 and d3 != d4


__all__ = [
    "MAX_ACCELERATION",
    "MAX_DECELERATION",
    "MAX_STEERING_ANGLE",
    "LightState",
    "RouteDriveEnv",
    "control_to_vehicle_action",
    "default_config",
    "resolve_config",
]


class _StopServed:
    """Which stop sign the ego has served: the leaderboard's own :class:`~dtcp_bench.scoring.StopSignMonitor`
    over the town's stop lines, ticked only near one (the monitor scans every line when it has no target)."""

    def __init__(self, town: Town) -> None:
        _, stops = approach_lines(town)
        self._index: dict[str | int, int] = {s.id: s.approach_index for s in stops}
        self._monitor = StopSignMonitor([StopLine(s.id, s.p0, s.p1, s.forward) for s in stops])
        mids = [[(s.p0[0] + s.p1[0]) / 2, (s.p0[1] + s.p1[1]) / 2] for s in stops]
        self._mid = np.array(mids, dtype=float).reshape(-1, 2)
        half = [math.dist(s.p0, s.p1) / 2 for s in stops]
        self._reach = DEFAULT_CRITERIA.stop_proximity + (max(half) if half else 0.0) + 1.0  # [m]

    def update(self, time: float, position: np.ndarray, heading: float, speed: float) -> None:
        m = self._monitor
        if m.target is None and not (
            len(self._mid) and float(np.min(np.hypot(*(self._mid - position[:2]).T))) < self._reach
        ):
            return  # no line within reach: the monitor's scan would find none
        m.update(time, position, heading, speed)

    def served(self) -> frozenset[int]:
        m = self._monitor
        if m.target is not None and m.stop_completed:
            return frozenset((self._index[m.target.id],))
        return frozenset()
