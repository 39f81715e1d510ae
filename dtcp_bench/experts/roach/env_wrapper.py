"""The Roach training environment: RouteDrive through the expert's eyes, with Roach's reward and terminals.

``RoachEnv`` wraps a :class:`~dtcp_bench.world.env.RouteDriveEnv` made by ``gymnasium.make`` (camera off:
the expert never sees it):

* observation ``Dict(bev=(C, H, W) uint8, measurements=(6,) float32)`` (see :mod:`.control`);
* action ``Box(-1, 1, (2,))`` = (acc, steer), mapped by :func:`.control.acc_steer_to_control`;
* reward (protocol.md §3.8 adapted), every part reported by name in ``info["reward_parts"]``:

  ``speed    = w_speed · (1 - |v - v_des| / scale)``, v_des = the desired speed, by default the rule-based
  expert's planned target speed (the speed limit, curves, and stopping for lights, stop signs, yielding
  and actors in its corridor: Roach's hazard speeds, derived from the privileged state), else the limit;
  ``scale`` is the route's speed limit (``speed_scale="limit"``, Roach's v_max) or the desired speed itself,
  at least ``speed_scale_floor`` (``"desired"``: standing still earns 0 whenever the planner wants to
  move, however slowly; the part is clipped at -1 there). See :func:`speed_reward`.
  ``position = -w_position · d_lat`` (Roach: d_lat / 2), d_lat [m] from the route centre line;
  ``rotation = -w_rotation · |Δyaw|`` [rad] against the route heading;
  ``action   = -steer_change_penalty`` when |steer_t - steer_t-1| > steer_change_threshold;
  ``terminal = -terminal_penalty`` at any end but completion, and ``-speed_penalty · v`` [m/s] more for a
  collision, red light or stop sign (Roach's ``valeo_no_det_px``).

* terminations (protocol.md §3.9 adapted), named in ``info["termination"]``: ``collision`` (any object),
  ``red_light`` and ``stop_sign`` (the leaderboard monitors of :class:`~dtcp_bench.evaluate.RouteScorer`),
  ``off_road``, ``route_deviation`` (d_lat > max_lateral_deviation), ``blocked`` (below blocked_speed for
  blocked_seconds), the scorer's own route-ending events, and ``completed``; ``timeout`` truncates.

Routes are drawn from a suite, or are random routes in the training towns (optionally with random
obstacles on them), or either at even odds (``routes="mixed"``), with one seed per episode
drawn from the wrapper's own generator, so a run is reproducible from its seed alone.
"""

from __future__ import annotations

import math
from dataclasses import field
from typing import Annotated, Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pydantic import Field

from dtcp_bench.config import CONFIG, Real, build, pydantic_dataclass
from dtcp_bench.errors import ConfigError
from dtcp_bench.experts.roach.control import (
    MEASUREMENT_NAMES,
    acc_steer_to_control,
    bev_input,
    control_to_acc_steer,
    measurements,
    route_speed_limit,
)

EPISODE_SEED_HIGH = 2**31 - 1
OBSTACLE_STREAM = 7  # seed-sequence word of the generator that plans a random route with obstacles
OBSTACLE_START_CLEAR = 40.0  # [m] of the route before the first random obstacle
OBSTACLE_EDGE_CLEAR = (15.0, 25.0)  # [m] from the start / end of its road edge (not at a junction mouth)
OBSTACLE_SPACING = 80.0  # [m] at least between two random obstacles
ROUTE_SEARCH_BACK = 3  # [points] of the dense route (1 m apart) searched behind the progress index
ROUTE_SEARCH_AHEAD = 12  # [points] ... and ahead, for the reference point of d_lat and Δyaw
TERMINATIONS_WITH_SPEED_PENALTY = ("collision", "red_light", "stop_sign")


@pydantic_dataclass(frozen=True, config=CONFIG)
class RoachEnvConfig:
    """Everything the training environment is made of, with units. Frozen; recorded in every checkpoint."""

    suite: str = "train"  # route suite the episodes draw from (``routes="suite"``)
    # or random routes in the training towns, or "mixed": each episode one or the other at even odds
    routes: Literal["suite", "random", "mixed"] = "suite"
    env_config: dict[str, Any] = field(default_factory=dict)  # RouteDrive overrides (camera is always off)
    desired_speed: Literal["rule_based", "limit"] = "rule_based"  # source of v_des in the speed reward
    speed_scale: Literal["limit", "desired"] = "limit"  # denominator of the speed reward (see speed_reward)
    speed_scale_floor: Annotated[Real, Field(gt=0)] = 1.0  # [m/s] least "desired" denominator
    # one more BEV channel, last: the static obstacles alone (the vehicle channels draw them like cars, and
    # the rule-based expert passes one where it queues behind a car; see sensors.bev.OBSTACLES_CHANNEL)
    obstacle_channel: bool = False
    # random routes carry no scenarios; this puts obstacle_in_lane ones on them (Poisson, per km of route)
    random_obstacles_per_km: Annotated[Real, Field(ge=0)] = 0.0
    # --- reward weights
    w_speed: Real = 1.0  # [-] per step
    w_position: Real = 0.5  # [1/m] Roach: -d_lat / 2
    w_rotation: Real = 1.0  # [1/rad]
    steer_change_penalty: Real = 0.1  # [-] Roach's r_action
    steer_change_threshold: Real = 0.01  # [-] of the steer command
    terminal_penalty: Real = 1.0  # [-] at any end but completion
    speed_penalty: Real = 1.0  # [s/m] × speed at a collision, red light or stop sign
    # --- terminals
    max_lateral_deviation: Real = 3.5  # [m] from the route centre line (Roach)
    blocked_speed: Real = 0.1  # [m/s]
    blocked_seconds: Real = 40.0  # [s] (Roach 90 s; the longest legitimate wait here is under 20 s)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> RoachEnvConfig:
        """Checked construction (:func:`dtcp_bench.config.build`); keys are named ``env.<field>``."""
        return build(cls, raw, "env")

    def env_overrides(self) -> dict[str, Any]:
        return {**self.env_config, "render_camera": False}


def _training_towns() -> list[str]:
    from dtcp_bench.world.town import TOWNS_DIR, list_towns, parse_town

    return [n for n in list_towns() if parse_town(TOWNS_DIR / f"{n}.toml").split == "train"]


def random_obstacle_positions(town: Any, route: Any, per_km: float, rng: np.random.Generator) -> list[float]:
    """Distances [m] along ``route`` for Poisson(``per_km`` · length) obstacles: on road edges only, clear
    of the route's start, of their edge's ends (junction mouths) and of each other; fewer where no room."""
    roads = set(town.road_edges())
    s = route.cumulative
    starts = np.array([route.edge_start_s(k) for k in range(len(route.edges))] + [route.length])
    k = route.edge_index
    lo, hi = OBSTACLE_EDGE_CLEAR
    ok = np.array([route.edges[i] in roads for i in k]) & (s >= OBSTACLE_START_CLEAR)
    ok &= (s - starts[k] >= lo) & (starts[k + 1] - s >= hi)
    candidates = s[ok]
    wanted = int(rng.poisson(per_km * route.length / 1000.0))
    chosen: list[float] = []
    for x in rng.permutation(candidates):
        if len(chosen) == wanted:
            break
        if all(abs(x - c) >= OBSTACLE_SPACING for c in chosen):
            chosen.append(float(x))
    return sorted(chosen)


def speed_reward(config: RoachEnvConfig, speed: float, v_des: float, limit: float) -> float:
    """The speed part of the reward [-] at ``speed`` [m/s] against the desired speed and the limit.

    With ``speed_scale="limit"`` (Roach, whose v_max is a constant 6 m/s) a car standing where the planner
    wants 5 m/s on an 11 m/s road still earns 1 - 5/11 = 0.55 a step, and 0.86 where it wants to creep at
    1.5 m/s: over a 40 s wait that outweighs the blocked penalty. ``"desired"`` divides by
    max(v_des, speed_scale_floor) instead, so standing still earns 0 whenever the planner wants to move and
    driving at v_des always earns 1; overshooting a low v_des is clipped at -1. (PPO from the clone was no
    better with it, and no run was blocked in training with either: README, runs f and g.)
    """
    if config.speed_scale == "limit":
        return config.w_speed * (1.0 - abs(speed - v_des) / max(limit, 1e-6))
    scale = max(v_des, config.speed_scale_floor, 1e-6)
    return config.w_speed * (1.0 - min(abs(speed - v_des) / scale, 2.0))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class RoachEnv(gym.Wrapper):
    """RouteDrive for the Roach expert (see the module docstring)."""

    def __init__(self, config: RoachEnvConfig | None = None, seed: int = 0) -> None:
        from dtcp_bench.rollout.env import make_env
        from dtcp_bench.sensors.bev import BevConfig, bev_channels

        self.config = config or RoachEnvConfig()
        super().__init__(make_env(self.config.env_overrides()))
        bev = BevConfig(**self.env.unwrapped.config["bev"])  # type: ignore[attr-defined]
        self.bev_channels = bev_channels(bev, obstacles=self.config.obstacle_channel)
        self.observation_space = spaces.Dict(
            {
                "bev": spaces.Box(0, 255, (len(self.bev_channels), bev.size, bev.size), dtype=np.uint8),
                "measurements": spaces.Box(-np.inf, np.inf, (len(MEASUREMENT_NAMES),), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._rng = np.random.default_rng(seed)
        if self.config.routes not in ("suite", "random", "mixed"):
            raise ConfigError(None, "env.routes", "'suite', 'random' or 'mixed'", self.config.routes)
        self._routes: list[Any] = []  # the suite's (id, request) pairs
        self._random_routes: list[Any] = []  # one random-route request per training town
        if self.config.routes in ("suite", "mixed"):
            from dtcp_bench.world.suite import load_suite

            self._routes = list(load_suite(self.config.suite).routes)
        if self.config.routes in ("random", "mixed"):
            from dtcp_bench.world.route import RouteRequest

            self._random_routes = [
                (f"random_{t}", RouteRequest.model_validate({"town": t})) for t in _training_towns()
            ]
        self._planner: Any = None
        if self.config.desired_speed == "rule_based":
            from dtcp_bench.experts.rule_based import RuleBasedExpert

            self._planner = RuleBasedExpert()
        self.expert_action: np.ndarray | None = None  # the rule-based expert's (acc, steer) now, if planning
        self.route_id = ""

    # ---------------------------------------------------------------- generator state (for resume)
    @property
    def rng_state(self) -> dict[str, Any]:
        return dict(self._rng.bit_generator.state)

    @rng_state.setter
    def rng_state(self, state: dict[str, Any]) -> None:
        self._rng.bit_generator.state = state

    # ---------------------------------------------------------------- episode
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):  # type: ignore[override]
        from dtcp_bench.rollout.scorer import RouteScorer

        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = dict(options or {})
        if "route" in options:
            self.route_id, request = "custom", options.pop("route")
        else:
            pool = self._routes or self._random_routes
            if self._routes and self._random_routes and self._rng.random() < 0.5:  # "mixed"
                pool = self._random_routes
            self.route_id, request = pool[int(self._rng.integers(len(pool)))]
        episode_seed = int(self._rng.integers(EPISODE_SEED_HIGH))
        if self.route_id.startswith("random_") and self.config.random_obstacles_per_km > 0:
            request = self._with_random_obstacles(request, episode_seed)
        _, info = self.env.reset(seed=episode_seed, options={**options, "route": request})
        u = self.env.unwrapped
        self.scorer = RouteScorer(u)
        self._last_control = np.zeros(3, dtype=np.float32)
        self._still_since: float | None = None
        if self._planner is not None:
            self._planner.reset(seed=episode_seed)
        obs, priv = self._observe()
        self._plan(obs, priv)
        info.update({"route_id": self.route_id, "episode_seed": episode_seed})
        return obs, info

    def _with_random_obstacles(self, request: Any, episode_seed: int) -> Any:
        """``request`` (a random route in a town) as a fixed random route with random obstacles on it."""
        from dtcp_bench.world.route import RouteRequest, plan_route, random_route
        from dtcp_bench.world.town import load_town

        cfg = self.env.unwrapped.config  # type: ignore[attr-defined]
        town = load_town(request.town)
        rng = np.random.default_rng([episode_seed, OBSTACLE_STREAM])
        low, high = (float(x) for x in cfg["route_length"])
        edges = random_route(town, rng, low, high)
        start = request.start_offset if request.start_offset is not None else cfg["start_offset"]
        planned = plan_route(town, edges, start_s=float(start))
        at = random_obstacle_positions(town, planned, float(self.config.random_obstacles_per_km), rng)
        scenarios = [{"kind": "obstacle_in_lane", "at": s} for s in at]
        raw = {**request.model_dump(exclude_none=True), "edges": [list(e) for e in edges]}
        return RouteRequest.model_validate({**raw, "scenarios": scenarios})

    def _observe(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        priv = self.env.unwrapped.privileged(bev=True)  # type: ignore[attr-defined]
        bev = bev_input(priv, self.config.obstacle_channel)
        obs = {"bev": bev, "measurements": measurements(priv, self._last_control)}
        return obs, priv

    def _plan(self, obs: dict[str, Any], priv: dict[str, Any]) -> float | None:
        """Run the rule-based planner on the current state: its (acc, steer) and target speed [m/s]."""
        if self._planner is None:
            self.expert_action = None
            return None
        control = self._planner.act({"privileged": priv})
        self.expert_action = control_to_acc_steer(control)
        return float(self._planner.debug["v_target"])

    def route_offsets(self, priv: dict[str, Any]) -> tuple[float, float]:
        """(d_lat [m], Δyaw [rad]) of the ego against the nearest dense route point around its progress."""
        route = priv["route"]
        i = int(priv["progress_index"])
        lo, hi = max(i - ROUTE_SEARCH_BACK, 0), min(i + ROUTE_SEARCH_AHEAD, len(route.points))
        pos = np.asarray(priv["ego"]["position"], dtype=float)
        d = np.linalg.norm(route.points[lo:hi] - pos, axis=1)
        j = lo + int(np.argmin(d))
        h = float(route.headings[j])
        delta = pos - route.points[j]
        lateral = float(-delta[0] * math.sin(h) + delta[1] * math.cos(h))
        return abs(lateral), abs(_wrap(float(priv["ego"]["heading"]) - h))

    # ---------------------------------------------------------------- step
    def step(self, action: Any):  # type: ignore[override]
        cfg = self.config
        control = acc_steer_to_control(action)
        _, _, env_terminated, env_truncated, info = self.env.step(control)
        steer_change = abs(float(control[2]) - float(self._last_control[2]))
        self._last_control = control
        obs, priv = self._observe()
        events = info.get("events", [])
        found = self.scorer.update(events)
        speed = float(priv["ego"]["speed"])
        limit = route_speed_limit(priv)
        v_plan = self._plan(obs, priv)
        v_des = limit if v_plan is None else min(max(v_plan, 0.0), limit)
        d_lat, d_yaw = self.route_offsets(priv)

        now = float(priv["time"])
        if speed < cfg.blocked_speed:
            self._still_since = now if self._still_since is None else self._still_since
        else:
            self._still_since = None
        kinds = {inf.kind.value for inf in found}
        reason: str | None = None
        if any(e.get("kind") == "collision" for e in events):
            reason = "collision"
        elif "red_light" in kinds:
            reason = "red_light"
        elif "stop_infraction" in kinds:
            reason = "stop_sign"
        elif self.env.unwrapped.lane_status()["off_road"]:  # type: ignore[attr-defined]
            reason = "off_road"
        elif d_lat > cfg.max_lateral_deviation:
            reason = "route_deviation"
        elif self._still_since is not None and now - self._still_since > cfg.blocked_seconds:
            reason = "blocked"
        elif self.scorer.completion.completed or env_terminated:
            reason = "completed"
        elif self.scorer.ended_by is not None:
            reason = {"route_dev": "route_deviation", "vehicle_blocked": "blocked"}.get(
                self.scorer.ended_by.kind.value, "timeout"
            )
        elif env_truncated:
            reason = "timeout"

        terminal = 0.0
        if reason is not None and reason != "completed":
            terminal = -cfg.terminal_penalty
            if reason in TERMINATIONS_WITH_SPEED_PENALTY:
                terminal -= cfg.speed_penalty * speed
        parts = {
            "speed": speed_reward(cfg, speed, v_des, limit),
            "position": -cfg.w_position * d_lat,
            "rotation": -cfg.w_rotation * d_yaw,
            "action": -cfg.steer_change_penalty if steer_change > cfg.steer_change_threshold else 0.0,
            "terminal": terminal,
        }
        info.update(
            {
                "reward_parts": parts,
                "desired_speed": v_des,
                "termination": reason,
                "infractions": sorted(kinds),
                "route_id": self.route_id,
                "expert_action": self.expert_action,
            }
        )
        truncated = reason == "timeout"
        terminated = reason is not None and not truncated
        return obs, float(sum(parts.values())), terminated, truncated, info
