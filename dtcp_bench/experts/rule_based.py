"""The privileged rule-based expert: pure pursuit on the dense route, a speed PID towards the tightest of the
speed limit, curve speed and stopping constraints (lights, stop signs, yielding, actors in its corridor).

It reads ``obs["privileged"]`` (``env.unwrapped.privileged(bev=False)``): exact ego pose, the planned route,
every actor's footprint and the light states. Nothing here touches highway-env objects.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from dtcp_bench.config import CONFIG, Real, build, pydantic_dataclass
from dtcp_bench.errors import ConfigError
from dtcp_bench.types import ActorKind, JunctionKind, LightState, RoadOption
from dtcp_bench.world.env import MAX_ACCELERATION, MAX_DECELERATION, MAX_STEERING_ANGLE

log = logging.getLogger(__name__)

EGO_LENGTH = 4.6  # [m] the env's EgoVehicle.LENGTH
EGO_WIDTH = 1.9  # [m] the env's EgoVehicle.WIDTH
JUNCTION_EDGE_KINDS = ("connector", "entry", "ring", "exit")


@pydantic_dataclass(frozen=True, config=CONFIG)
class RuleBasedConfig:
    """Every gain and threshold of the expert, with units. ``agents/rule_based.toml`` [kwargs] override."""

    # --- lateral: pure pursuit
    lookahead_min: Real = 3.0  # [m]
    lookahead_gain: Real = 0.5  # [s] lookahead grows by this × speed
    lookahead_max: Real = 14.0  # [m]
    # --- longitudinal
    max_lateral_acc: Real = 2.5  # [m/s²] curve speed limit
    comfort_decel: Real = 2.5  # [m/s²] used to shape the speed profile towards slower points ahead
    stop_decel: Real = 3.0  # [m/s²] planned deceleration for stop lines and stopped actors
    emergency_decel: Real = 6.0  # [m/s²] beyond this required deceleration: full brake
    yellow_decel: Real = 3.0  # [m/s²] stop at yellow if it takes at most this
    yellow_clear_time: Real = 2.5  # [s] else go on yellow only if the tail clears the line this soon after
    # the light turned yellow
    kp_speed: Real = 1.2  # [1/s] acceleration per m/s of speed error
    ki_speed: Real = 0.2  # [1/s²]
    integral_limit: Real = 2.0  # [m/s] anti-windup bound of the integrated speed error
    hold_speed: Real = 0.3  # [m/s] below this with a zero target: hold with the brake
    # --- stops
    stop_line_margin: Real = 0.8  # [m] front bumper stays this far behind a stop line
    stop_sign_hold: Real = 0.6  # [s] standstill before leaving a stop sign
    stop_sign_window: Real = 6.0  # [m] front bumper within this of the line counts as stopped at it
    # --- collision corridor
    corridor_margin: Real = 1.0  # [m] beyond the ego half-width for moving actors
    corridor_margin_static: Real = 0.35  # [m] beyond the ego half-width for static obstacles
    pedestrian_margin: Real = 1.2  # [m] beyond the ego half-width for walkers
    corridor_min_length: Real = 20.0  # [m] checked ahead at least
    corridor_time: Real = 3.0  # [s] ... and this many seconds of travel
    prediction_horizon: Real = 2.5  # [s] constant-velocity prediction of actors
    prediction_step: Real = 0.5  # [s]
    jam_gap: Real = 5.0  # [m] bumper gap kept to a stopped actor ahead (room to steer round it)
    time_gap: Real = 1.2  # [s] car following
    leader_decel: Real = 5.0  # [m/s²] assumed braking of a leader (its braking distance counts as gap)
    # --- junctions: yielding
    yield_horizon: Real = 6.0  # [s] prediction of crossing traffic
    yield_step: Real = 0.25  # [s]
    yield_radius: Real = 3.2  # [m] a predicted actor this close to the ego's junction path conflicts
    yield_buffer: Real = 1.5  # [s] safety margin around the ego's occupancy of a path point
    yield_accel: Real = 1.5  # [m/s²] the ego's assumed acceleration through a junction
    yield_decision: Real = 14.0  # [m] before the junction entry where yielding is decided
    ring_margin: Real = 3.0  # [m] beyond the outer ring lane still counts as on the ring
    # --- static obstacles: passing
    nudge_clearance: Real = 0.5  # [m] between the ego side and an obstacle while passing
    nudge_ramp: Real = 12.0  # [m] to move sideways (and back)
    nudge_min_ramp: Real = 6.0  # [m] shortest sideways move (when starting close behind an obstacle)
    pass_speed: Real = 5.0  # [m/s] at most while passing an obstacle
    nudge_max_left: Real = 3.0  # [m] largest offset to the left of the route centre line
    nudge_max_right: Real = 0.9  # [m] largest offset to the right (the kerb)
    nudge_lookahead: Real = 60.0  # [m] obstacles considered this far ahead
    pass_clear_time: Real = 4.0  # [s] extra time the oncoming lane must be clear while passing
    parked_after: Real = 20.0  # [s] a vehicle standing still this long (not queued at a light) is an obstacle
    # --- deadlock breaker
    creep_after: Real = 15.0  # [s] stopped without a physical reason this long: creep
    creep_speed: Real = 1.5  # [m/s]
    creep_clearance: Real = 3.0  # [m] while creeping, stop for current footprints this close
    # --- distillation targets
    # > 0: expose synthetic Beta targets for TCP's action loss, centred on the action taken: per dimension
    # of (acc, steer), x = (a + 1) / 2, alpha = 1 + k x, beta = 1 + k (1 - x), so the mode is exactly the
    # action and k sets how sure it is (TCP does the same for its rule-based brake override, with
    # (0.8, 5.5)). 0: none, and a dataset stores them as absent. Value and latent are never synthesised.
    beta_concentration: Real = 0.0  # [-]

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> RuleBasedConfig:
        """Checked construction (:func:`dtcp_bench.config.build`): an unknown key is refused by name, with
        a suggestion, a value that is not a number by its key; numbers are recorded as floats."""
        as_floats = {k: float(v) if type(v) is int else v for k, v in kwargs.items()}
        return build(cls, as_floats, "kwargs")


def synthetic_beta(control: np.ndarray, concentration: float) -> dict[str, np.ndarray] | None:
    """Beta(alpha, beta) of (acc, steer) whose mode is the control's (see ``beta_concentration``)."""
    if concentration <= 0:
        return None
    acc = float(control[0]) - float(control[1])
    x = (np.clip(np.array([acc, float(control[2])]), -1.0, 1.0) + 1.0) / 2.0
    return {
        "alpha": (1.0 + concentration * x).astype(np.float32),
        "beta": (1.0 + concentration * (1.0 - x)).astype(np.float32),
    }


@dataclass
class _RouteGeometry:
    """What the expert precomputes once per route: normals, curvature, limits, stop lines, junction spans."""

    points: np.ndarray  # (N, 2)
    headings: np.ndarray  # (N,)
    s: np.ndarray  # (N,)
    normals: np.ndarray  # (N, 2) right-hand normals
    curve_speed: np.ndarray  # (N,) [m/s]
    speed_limit: np.ndarray  # (N,) [m/s]
    edge_of_point: np.ndarray  # (N,) index into route.edges
    stops: list[tuple[int, float, JunctionKind, str]]  # (approach index, s of line, kind, junction)
    junctions: list[tuple[str, float, float, JunctionKind, RoadOption]]  # (id, s in, s out, kind, turn)


def _wrap(a: float | np.ndarray) -> Any:
    return (a + np.pi) % (2 * np.pi) - np.pi


class RuleBasedExpert:
    """A privileged rule-based driver (see the module docstring). Stateless across episodes after reset."""

    privileged = True

    def __init__(self, config: RuleBasedConfig | None = None, **kwargs: Any) -> None:
        if config is not None and kwargs:
            raise ConfigError(None, "kwargs", "either a config or keyword overrides", sorted(kwargs))
        self.config = config if config is not None else RuleBasedConfig.from_kwargs(**kwargs)
        self.reset()

    # ---------------------------------------------------------------- episode state
    def reset(self, seed: int | None = None) -> None:
        self._geometry: _RouteGeometry | None = None
        self._route_id: int | None = None
        self._integral = 0.0
        # stop lines and junctions are keyed by their order along the route (a route may pass one twice)
        self._stop_served: dict[int, float] = {}  # stop -> time the full stop was completed
        self._stopped_at: float | None = None  # time the ego came to a standstill at a stop line
        self._yellow_go: set[int] = set()
        self._yellow_stop: set[int] = set()  # stops it has decided to make at a yellow: kept while possible
        self._yellow_since: dict[int, float] = {}  # [s] when it first saw each light yellow
        self._committed: set[int] = set()  # junctions the ego has entered
        self._still_since: dict[int, float] = {}  # actor id -> time it last moved
        self._stand_since: float | None = None  # ego standstill start
        self._nudge: tuple[float, float, float] | None = None  # (s start, s end, offset) being passed
        self.debug: dict[str, Any] = {}
        self.last_outputs: dict[str, np.ndarray] | None = None

    # ---------------------------------------------------------------- the step
    def act(self, obs: dict[str, Any]) -> np.ndarray:
        priv = obs.get("privileged") if isinstance(obs, dict) else None
        if priv is None:
            raise ValueError(
                "RuleBasedExpert is privileged: obs needs a 'privileged' entry "
                "(env.unwrapped.privileged(bev=False))"
            )
        cfg = self.config
        route = priv["route"]
        town = priv["town"]
        if self._route_id != id(route) or self._geometry is None:
            self._geometry = self._build_geometry(route, town)
            self._route_id = id(route)
        geo = self._geometry
        now = float(priv["time"])
        ego = priv["ego"]
        pos = np.asarray(ego["position"], float)
        heading = float(ego["heading"])
        speed = float(ego["speed"])
        _, s_e, lat_e = self._locate(geo, pos, int(priv["progress_index"]))
        scene = priv["scene"]
        actors = list(scene.actors)
        self._track_still(actors, now)

        offsets = self._offset_profile(geo, actors, s_e, lat_e, now)
        steer = self._steer(geo, offsets, pos, heading, speed, s_e)

        # speed target: limits, curves, then stopping constraints as distances of the front bumper
        v_target, stop_reason = self._profile_speed(geo, s_e, speed)
        near = (geo.s > s_e - EGO_LENGTH) & (geo.s < s_e + 15.0)
        if np.any(np.abs(offsets[near]) > 0.3) and v_target > cfg.pass_speed:
            v_target, stop_reason = cfg.pass_speed, "passing"
        constraints = self._stopping_constraints(geo, priv, actors, offsets, s_e, speed, now)
        creeping = self._stand_since is not None and now - self._stand_since > cfg.creep_after
        if creeping:
            constraints = self._creep_constraints(constraints)
            v_target = min(v_target, cfg.creep_speed)
        v_target, reason, reason_distance, a_cap = self._bind(constraints, v_target, stop_reason, speed)
        accel = self._speed_control(v_target, speed, a_cap)
        self._track_standstill(speed, reason, now)
        throttle, brake = self._pedals(accel, v_target, speed)
        self.debug = {
            "s": s_e,
            "lat": lat_e,
            "v_target": v_target,
            "reason": reason,
            # [m] along the route, front bumper to where the binding stop constraint wants it stopped (gaps
            # included); None when a speed limit or curve binds
            "reason_distance": reason_distance,
            "creeping": creeping,
            "offset_now": float(np.interp(s_e, geo.s, offsets)),
        }
        control = np.array([throttle, brake, steer], dtype=np.float32)
        self.last_outputs = synthetic_beta(control, cfg.beta_concentration)
        return control

    # ---------------------------------------------------------------- act's steps
    def _stopping_constraints(
        self,
        geo: _RouteGeometry,
        priv: dict[str, Any],
        actors: list[Any],
        offsets: np.ndarray,
        s_e: float,
        speed: float,
        now: float,
    ) -> list[tuple[float, float, str, bool]]:
        """Every stopping constraint: (distance of the front bumper, speed there, reason, physical)."""
        constraints: list[tuple[float, float, str, bool]] = []
        constraints += self._light_and_stop_constraints(geo, priv, s_e, speed, now)
        yield_c = self._yield_constraint(geo, priv, actors, s_e, speed, now)
        if yield_c is not None:
            constraints.append(yield_c)
        constraints += self._corridor_constraints(geo, offsets, actors, s_e, speed, now)
        return constraints

    def _creep_constraints(
        self, constraints: list[tuple[float, float, str, bool]]
    ) -> list[tuple[float, float, str, bool]]:
        """While creeping: only traffic rules and physical blocks closer than ``creep_clearance`` count."""
        kept = []
        for d, v_there, reason, physical in constraints:
            rule = reason.startswith(("red", "stop_sign"))
            if rule or (physical and d < self.config.creep_clearance):
                kept.append((d, v_there, reason, physical))
        return kept

    def _bind(
        self,
        constraints: list[tuple[float, float, str, bool]],
        v_target: float,
        reason: str,
        speed: float,
    ) -> tuple[float, str, float | None, float]:
        """(target speed, its reason, distance of the binding constraint, acceleration cap) after every
        constraint: the speed that still stops in time at ``stop_decel``, braking harder when needed."""
        cfg = self.config
        a_cap = math.inf  # an upper bound on acceleration from stopping constraints
        reason_distance = None
        for d, v_there, why, _ in constraints:
            v_allow = math.sqrt(max(v_there, 0.0) ** 2 + 2 * cfg.stop_decel * max(d, 0.0))
            if d <= 0.0 and v_there <= 0.0:
                v_allow = 0.0
            if v_allow < v_target:
                v_target, reason, reason_distance = v_allow, why, d
            if speed > v_there:
                need = (speed**2 - v_there**2) / (2 * max(d, 0.05))
                if need > cfg.stop_decel:
                    a_cap = min(a_cap, -need)
        return v_target, reason, reason_distance, a_cap

    def _track_standstill(self, speed: float, reason: str, now: float) -> None:
        """Deadlock bookkeeping: standing still for a reason that is not a red light or a stop sign."""
        if speed < 0.1:
            if self._stand_since is None:
                self._stand_since = now
            if reason.startswith("red") or reason.startswith("stop_sign"):
                self._stand_since = now
        else:
            self._stand_since = None

    def _pedals(self, accel: float, v_target: float, speed: float) -> tuple[float, float]:
        """(throttle, brake) of an acceleration [m/s²]; held with the brake at a standstill target."""
        if accel >= 0:
            throttle, brake = min(accel / MAX_ACCELERATION, 1.0), 0.0
        else:
            throttle, brake = 0.0, min(-accel / MAX_DECELERATION, 1.0)
        if v_target <= 0.0 and speed < self.config.hold_speed:
            throttle, brake = 0.0, 1.0
        return throttle, brake

    # ---------------------------------------------------------------- geometry
    def _build_geometry(self, route: Any, town: Any) -> _RouteGeometry:
        cfg = self.config
        pts = np.asarray(route.points, float)
        heads = np.asarray(route.headings, float)
        s = np.asarray(route.cumulative, float)
        normals = np.stack([-np.sin(heads), np.cos(heads)], axis=1)
        dh = _wrap(np.diff(heads))
        ds = np.maximum(np.diff(s), 1e-6)
        kappa = np.concatenate([[0.0], np.abs(dh / ds)])
        kappa = np.convolve(kappa, np.ones(3) / 3, mode="same")
        curve_speed = np.sqrt(cfg.max_lateral_acc / np.maximum(kappa, 1e-4))
        # edge boundaries along the route: the first edge starts start_s into its lane
        edge_start = [-float(route.start_s)]
        for lane_index in route.lanes[:-1]:
            edge_start.append(edge_start[-1] + float(town.lane(lane_index).length))
        edge_start_arr = np.array(edge_start)
        edge_of_point = np.clip(np.searchsorted(edge_start_arr, s + 1e-6, side="right") - 1, 0, None)
        limits = np.array(
            [float(town.lane(route.lanes[k]).speed_limit or 11.1) for k in range(len(route.lanes))]
        )
        speed_limit = limits[edge_of_point]
        stops: list[tuple[int, float, JunctionKind, str]] = []
        for ai, a in enumerate(town.approaches):
            for k, edge in enumerate(route.edges):
                if tuple(edge) == tuple(a.edge):
                    s_line = edge_start[k] + float(a.stop_s)
                    if s_line > 0:
                        stops.append((ai, s_line, JunctionKind(a.kind), a.junction))
        junctions: list[tuple[str, float, float, JunctionKind, RoadOption]] = []
        for k, edge in enumerate(route.edges):
            info = town.edges[tuple(edge)]
            if info.kind not in JUNCTION_EDGE_KINDS or info.junction is None:
                continue
            s_in, s_out = edge_start[k], edge_start[k] + float(town.lane(route.lanes[k]).length)
            if junctions and junctions[-1][0] == info.junction and abs(junctions[-1][2] - s_in) < 1.0:
                jid, s0, _, kind, turn = junctions[-1]
                junctions[-1] = (jid, s0, s_out, kind, turn)
            else:
                kind = JunctionKind(town.junctions[info.junction].kind)
                turn = RoadOption(int(route.commands[min(int(np.searchsorted(s, s_in + 1.0)), len(s) - 1)]))
                junctions.append((info.junction, s_in, s_out, kind, turn))
        return _RouteGeometry(
            pts, heads, s, normals, curve_speed, speed_limit, edge_of_point, stops, junctions
        )

    @staticmethod
    def _locate(geo: _RouteGeometry, pos: np.ndarray, progress: int) -> tuple[int, float, float]:
        """Nearest dense point near the env's progress index, the ego's route distance and lateral offset."""
        lo, hi = max(progress - 10, 0), min(progress + 40, len(geo.points))
        d = np.linalg.norm(geo.points[lo:hi] - pos, axis=1)
        i = lo + int(np.argmin(d))
        delta = pos - geo.points[i]
        along = float(delta @ np.array([math.cos(geo.headings[i]), math.sin(geo.headings[i])]))
        lat = float(delta @ geo.normals[i])
        return i, float(geo.s[i] + along), lat

    def _project(self, geo: _RouteGeometry, xy: np.ndarray, i_lo: int, i_hi: int) -> tuple[np.ndarray, ...]:
        """Route (s, lateral, nearest index) of points ``xy`` (M, 2) against dense points i_lo..i_hi."""
        seg = geo.points[i_lo:i_hi]
        d = np.linalg.norm(xy[:, None, :] - seg[None, :, :], axis=-1)
        k = np.argmin(d, axis=1)
        idx = i_lo + k
        delta = xy - geo.points[idx]
        tangent = np.stack([np.cos(geo.headings[idx]), np.sin(geo.headings[idx])], axis=1)
        along = np.sum(delta * tangent, axis=1)
        lat = np.sum(delta * geo.normals[idx], axis=1)
        return geo.s[idx] + along, lat, idx, d[np.arange(len(xy)), k]

    # ---------------------------------------------------------------- lateral
    def _steer(
        self,
        geo: _RouteGeometry,
        offsets: np.ndarray,
        pos: np.ndarray,
        heading: float,
        speed: float,
        s_e: float,
    ) -> float:
        cfg = self.config
        look = float(
            np.clip(cfg.lookahead_min + cfg.lookahead_gain * speed, cfg.lookahead_min, cfg.lookahead_max)
        )
        s_t = min(s_e + look, float(geo.s[-1]))
        target = self._path_point(geo, offsets, s_t)
        if s_e + look > geo.s[-1]:  # past the end: extend along the last heading
            h = geo.headings[-1]
            target = target + (s_e + look - geo.s[-1]) * np.array([math.cos(h), math.sin(h)])
        delta = target - pos
        dist = max(float(np.hypot(*delta)), 1e-3)
        # bearing from the heading, not from the last command's velocity direction: feeding the previous
        # slip angle back made the steering flip between full left and full right at low speed
        alpha = float(_wrap(math.atan2(delta[1], delta[0]) - heading))
        kappa = 2.0 * math.sin(alpha) / dist
        half = EGO_LENGTH / 2
        beta = math.asin(float(np.clip(kappa * half, -0.99, 0.99)))
        delta_f = math.atan(2.0 * math.tan(beta))
        delta_f = float(np.clip(delta_f, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE))
        return delta_f / MAX_STEERING_ANGLE

    @staticmethod
    def _path_point(geo: _RouteGeometry, offsets: np.ndarray, s: float) -> np.ndarray:
        x = np.interp(s, geo.s, geo.points[:, 0] + offsets * geo.normals[:, 0])
        y = np.interp(s, geo.s, geo.points[:, 1] + offsets * geo.normals[:, 1])
        return np.array([x, y])

    def _offset_profile(
        self, geo: _RouteGeometry, actors: list, s_e: float, lat_e: float, now: float
    ) -> np.ndarray:
        """Lateral offset of the driven path from the route centre line (positive: right) per dense point.

        Static obstacles (and vehicles parked for a long time) that protrude into the ego's path are passed
        on the side that needs the smaller offset, within the kerb and the adjacent lane, when the lane used
        for passing is clear; otherwise no offset (the corridor check then stops the ego behind them).
        """
        cfg = self.config
        offsets = np.zeros(len(geo.s))
        hw = EGO_WIDTH / 2
        if self._nudge is not None and s_e > self._nudge[1] + cfg.nudge_ramp:
            self._nudge = None
        i_lo = int(np.searchsorted(geo.s, s_e - 5.0))
        i_hi = int(np.searchsorted(geo.s, s_e + cfg.nudge_lookahead))
        if i_hi - i_lo < 2:
            return offsets
        plans: list[tuple[float, float, float]] = []
        for a in actors:
            if not self._is_static(a, now):
                continue
            far = cfg.nudge_lookahead + 20.0
            end = geo.points[min(i_hi, len(geo.s) - 1)]
            if min(np.linalg.norm(a.position - end), np.linalg.norm(a.position - geo.points[i_lo])) > far:
                continue
            s_c, lat_c, _, dist_c = self._project(geo, np.asarray(a.polygon, float), i_lo, i_hi)
            if np.min(dist_c) > 6.0 or np.max(s_c) < s_e - EGO_LENGTH:
                continue
            lo, hi = float(np.min(lat_c)), float(np.max(lat_c))
            band = hw + cfg.nudge_clearance
            if hi < -band or lo > band:
                continue  # clear of the path already
            left = lo - cfg.nudge_clearance - hw  # offset that passes it on the left (negative)
            right = hi + cfg.nudge_clearance + hw
            options = []
            if -left <= cfg.nudge_max_left:
                options.append(left)
            if right <= cfg.nudge_max_right:
                options.append(right)
            if not options:
                continue
            offset = min(options, key=abs)
            plans.append((float(np.min(s_c)), float(np.max(s_c)), offset))
        # obstacles close together (a car queued behind a broken-down one) are passed in one go
        plans.sort()
        merged: list[tuple[float, float, float]] = []
        for s0, s1, offset in plans:
            if merged and s0 < merged[-1][1] + EGO_LENGTH + 4.0:
                m0, m1, mo = merged[-1]
                merged[-1] = (m0, max(m1, s1), mo if abs(mo) >= abs(offset) else offset)
            else:
                merged.append((s0, s1, offset))
        nudge = self._nudge
        if nudge is not None:
            overlapping = [p for p in merged if p[0] < nudge[1] + 1.0 and p[1] > nudge[0] - 1.0]
            if overlapping:  # keep the committed pass, grown by whatever was found since
                m0 = min([nudge[0]] + [p[0] for p in overlapping])
                m1 = max([nudge[1]] + [p[1] for p in overlapping])
                mo = max([nudge[2]] + [p[2] for p in overlapping], key=abs)
                merged = [p for p in merged if p not in overlapping]
                nudge = (m0, m1, mo)
            merged.append(nudge)
        for s0, s1, offset in merged:
            committed = nudge is not None and s0 <= nudge[0] + 1e-6 and s1 >= nudge[1] - 1e-6
            if not committed and not self._pass_is_clear(geo, actors, s_e, s0, s1, offset, now):
                continue
            self._nudge = (s0, s1, offset)
            start, end = s0 - EGO_LENGTH / 2 - 1.0, s1 + EGO_LENGTH + 3.0
            ramp_in = float(np.clip(start - s_e, cfg.nudge_min_ramp, cfg.nudge_ramp))
            ramp_out = cfg.nudge_ramp
            w_in = np.clip((geo.s - (start - ramp_in)) / ramp_in, 0.0, 1.0)
            w_out = np.clip(((end + ramp_out) - geo.s) / ramp_out, 0.0, 1.0)
            w = np.minimum(w_in, w_out)
            w = 0.5 - 0.5 * np.cos(np.pi * w)  # smooth S-shaped shift
            cand = w * offset
            offsets = np.where(np.abs(cand) > np.abs(offsets), cand, offsets)
        return offsets

    def _pass_is_clear(
        self, geo: _RouteGeometry, actors: list, s_e: float, s0: float, s1: float, offset: float, now: float
    ) -> bool:
        """No moving vehicle in (or coming into) the strip the ego passes in, for the pass's duration."""
        cfg = self.config
        pass_time = (s1 + cfg.nudge_ramp - s_e) / 4.0 + cfg.pass_clear_time
        i_lo = int(np.searchsorted(geo.s, s_e - 15.0))
        i_hi = int(np.searchsorted(geo.s, s1 + cfg.nudge_ramp + 5.0))
        if i_hi - i_lo < 2:
            return True
        for a in actors:
            if a.kind in (ActorKind.OBSTACLE, ActorKind.PEDESTRIAN) or self._is_static(a, now):
                continue
            v = np.array([math.cos(a.heading), math.sin(a.heading)]) * a.speed
            samples = np.array([a.position + v * t for t in np.linspace(0.0, pass_time, 9)])
            s_a, lat_a, _, dist = self._project(geo, samples, i_lo, i_hi)
            inside = (
                (dist < 8.0)
                & (s_a > s_e - 10.0)
                & (s_a < s1 + cfg.nudge_ramp + 5.0)
                & (np.abs(lat_a - offset) < EGO_WIDTH + 0.8)
            )
            if np.any(inside):
                return False
        return True

    def _track_still(self, actors: list, now: float) -> None:
        seen = set()
        for a in actors:
            seen.add(a.id)
            if a.speed > 0.2 or a.id not in self._still_since:
                if a.speed > 0.2:
                    self._still_since[a.id] = now
                else:
                    self._still_since.setdefault(a.id, now)
        for gone in set(self._still_since) - seen:
            del self._still_since[gone]

    def _is_static(self, a: Any, now: float) -> bool:
        if a.kind == ActorKind.OBSTACLE:
            return True
        if a.kind in (ActorKind.VEHICLE, ActorKind.CYCLIST):
            return now - self._still_since.get(a.id, now) > self.config.parked_after
        return False

    # ---------------------------------------------------------------- longitudinal
    def _profile_speed(self, geo: _RouteGeometry, s_e: float, speed: float) -> tuple[float, str]:
        """Speed allowed now by the limits and curves ahead, decelerating comfortably towards them."""
        cfg = self.config
        horizon = speed**2 / (2 * cfg.comfort_decel) + 15.0
        lo = max(int(np.searchsorted(geo.s, s_e)) - 1, 0)
        hi = max(int(np.searchsorted(geo.s, s_e + horizon)), lo + 1)
        ahead = np.maximum(geo.s[lo:hi] - s_e, 0.0)
        v_pts = np.minimum(geo.curve_speed[lo:hi], geo.speed_limit[lo:hi])
        v_allow = np.sqrt(v_pts**2 + 2 * cfg.comfort_decel * ahead)
        k = int(np.argmin(v_allow))
        return float(v_allow[k]), "curve" if geo.curve_speed[lo + k] < geo.speed_limit[lo + k] else "limit"

    def _speed_control(self, v_target: float, speed: float, a_cap: float) -> float:
        cfg = self.config
        err = v_target - speed
        self._integral = float(np.clip(self._integral + err * 0.1, -cfg.integral_limit, cfg.integral_limit))
        if v_target <= 0.0:
            self._integral = min(self._integral, 0.0)
        accel = cfg.kp_speed * err + cfg.ki_speed * self._integral
        accel = min(accel, a_cap)
        if a_cap < -cfg.emergency_decel:
            accel = -MAX_DECELERATION
        return float(np.clip(accel, -MAX_DECELERATION, MAX_ACCELERATION))

    # ---------------------------------------------------------------- lights and stop signs
    def _light_and_stop_constraints(
        self, geo: _RouteGeometry, priv: dict[str, Any], s_e: float, speed: float, now: float
    ) -> list[tuple[float, float, str, bool]]:
        cfg = self.config
        half = EGO_LENGTH / 2
        out: list[tuple[float, float, str, bool]] = []
        states = priv["light_states"]
        for n, (ai, s_line, kind, _) in enumerate(geo.stops):
            d_front = s_line - s_e - half  # [m] front bumper to the line
            if d_front < -EGO_LENGTH or d_front > 80.0:
                continue
            d_stop = d_front - cfg.stop_line_margin
            if kind == JunctionKind.SIGNALISED:
                state = LightState(int(states[ai]))
                if state == LightState.GREEN:
                    self._yellow_go.discard(n)
                    self._yellow_stop.discard(n)
                    self._yellow_since.pop(n, None)
                    continue
                if state == LightState.YELLOW:
                    # going on yellow must clear the line within yellow_clear_time of the light turning
                    # yellow, not of now: a go slowed by a car ahead or a yield is decided again
                    budget = cfg.yellow_clear_time - (now - self._yellow_since.setdefault(n, now))
                    possible = d_stop >= speed**2 / (2 * cfg.emergency_decel)
                    if n in self._yellow_stop:
                        # a stop once decided is kept while the front can still stop before the line: its
                        # braking starts where the comfortable margin ends, so deciding afresh each step would
                        # turn it into a late go (and a red light)
                        if d_front >= speed**2 / (2 * cfg.emergency_decel):
                            out.append((max(d_stop, 0.0), 0.0, "yellow", False))
                            continue
                        self._yellow_stop.discard(n)
                    clear_time = (d_front + EGO_LENGTH + 1.0) / max(speed, 0.1)  # until the tail is across
                    if n in self._yellow_go:
                        if d_front <= 0 or clear_time <= budget:
                            continue
                        # it decided to go but has slowed since (yielding, a car ahead): decide again, or it
                        # would creep over the line and still be on it when the light turns red
                        self._yellow_go.discard(n)
                    comfortable = d_stop >= speed**2 / (2 * cfg.yellow_decel)
                    if comfortable or (possible and clear_time > budget):
                        out.append((d_stop, 0.0, "yellow", False))
                        self._yellow_stop.add(n)
                    else:
                        self._yellow_go.add(n)
                    continue
                # red: the infraction is the tail crossing the line, so stop before the line, or failing that
                # with the front across but the tail still behind it, or else clear the line quickly
                if d_stop >= speed**2 / (2 * MAX_DECELERATION) - 0.3:
                    out.append((d_stop, 0.0, "red", False))
                    continue
                d_tail = d_front + EGO_LENGTH - 0.5
                if d_tail > 0 and d_tail >= speed**2 / (2 * (MAX_DECELERATION - 0.5)):
                    out.append((d_tail, 0.0, "red_late", False))
            elif kind == JunctionKind.STOP:
                served = self._stop_served.get(n)
                if served is not None and now - served >= cfg.stop_sign_hold:
                    continue
                if speed < 0.05 and d_front < cfg.stop_sign_window:
                    if served is None:
                        self._stop_served[n] = now
                    out.append((0.0, 0.0, "stop_sign_hold", False))
                    continue
                if d_front > -1.0:
                    out.append((max(d_stop, 0.0), 0.0, "stop_sign", False))
        return out

    # ---------------------------------------------------------------- junction right of way
    def _yield_constraint(
        self, geo: _RouteGeometry, priv: dict[str, Any], actors: list, s_e: float, speed: float, now: float
    ) -> tuple[float, float, str, bool] | None:
        """A stop before the next junction while crossing traffic would reach the ego's path through it."""
        cfg = self.config
        half = EGO_LENGTH / 2
        town = priv["town"]
        for n, (jid, s_in, s_out, kind, turn) in enumerate(geo.junctions):
            if s_out < s_e - half:
                continue
            # where to wait: the stop line of a controlled approach, else just before the box
            wait_s = s_in - 4.0
            for _ai, s_line, _k, j in geo.stops:
                if j == jid and abs(s_line - s_in) < 8.0:
                    wait_s = s_line - cfg.stop_line_margin
            d_front = wait_s - s_e - half
            if n in self._committed or d_front < -1.5:
                self._committed.add(n)
                return None
            if d_front > max(cfg.yield_decision, speed**2 / (2 * cfg.stop_decel) + 6.0):
                return None
            # on green (not turning left) the only danger is someone running the red
            fast_only = kind == JunctionKind.SIGNALISED and turn != RoadOption.LEFT
            if self._conflict(geo, town, actors, s_e, speed, wait_s, s_out, jid, fast_only):
                return (d_front, 0.0, f"yield:{jid}", False)
            return None
        return None

    def _conflict(
        self,
        geo: _RouteGeometry,
        town: Any,
        actors: list,
        s_e: float,
        speed: float,
        s_from: float,
        s_to: float,
        jid: str,
        fast_only: bool,
    ) -> bool:
        cfg = self.config
        i0 = int(np.searchsorted(geo.s, s_from))
        i1 = min(int(np.searchsorted(geo.s, s_to + 4.0)), len(geo.s))
        if i1 - i0 < 1:
            return False
        path = geo.points[i0:i1]
        dist = np.maximum(geo.s[i0:i1] - s_e, 0.0)
        # ego arrival times: accelerating from its speed (at least from standstill), capped at 8 m/s
        a, v0, vmax = cfg.yield_accel, max(speed, 0.0), 8.0
        t_to_vmax = max(vmax - v0, 0.0) / a
        d_to_vmax = v0 * t_to_vmax + 0.5 * a * t_to_vmax**2
        t_arrive = np.where(
            dist < d_to_vmax,
            (-v0 + np.sqrt(v0**2 + 2 * a * dist)) / a,
            t_to_vmax + (dist - d_to_vmax) / vmax,
        )
        t_leave = t_arrive + EGO_LENGTH / np.maximum(np.minimum(v0 + a * t_arrive, vmax), 1.0)
        times = np.arange(0.0, cfg.yield_horizon + 1e-9, cfg.yield_step)
        junction = town.junctions[jid]
        ring_outer = junction.ring_radius + max(junction.ring_lanes - 1, 0) * town.lane_width
        i_lo = max(int(np.searchsorted(geo.s, s_e - 30.0)), 0)
        for act in actors:
            if act.kind not in (ActorKind.VEHICLE, ActorKind.CYCLIST) or act.speed < 0.5:
                continue
            if fast_only and act.speed < 4.0:
                continue
            # leaders and followers on the ego's own route are car following's business
            _, _, idx, d_a = self._project(geo, act.position[None, :], i_lo, min(i1 + 30, len(geo.s)))
            aligned = abs(float(_wrap(act.heading - geo.headings[int(idx[0])]))) < math.radians(35)
            if aligned and d_a[0] < 2.5:
                continue
            pred = self._predict(act, times, junction, ring_outer, cfg.ring_margin)
            gap = np.linalg.norm(pred[:, None, :] - path[None, :, :], axis=-1)  # (T, P)
            near = gap < cfg.yield_radius
            if not np.any(near):
                continue
            t_idx, p_idx = np.nonzero(near)
            t_hit = times[t_idx]
            if np.any(
                (t_hit > t_arrive[p_idx] - cfg.yield_buffer) & (t_hit < t_leave[p_idx] + cfg.yield_buffer)
            ):
                return True
        return False

    @staticmethod
    def _predict(act: Any, times: np.ndarray, junction: Any, ring_outer: float, margin: float) -> np.ndarray:
        """Constant-velocity positions at ``times``; on a roundabout ring, constant angular speed round it."""
        pos = np.asarray(act.position, float)
        if junction.kind == JunctionKind.ROUNDABOUT:
            rel = pos - junction.center
            r = float(np.hypot(*rel))
            if junction.ring_radius - margin < r < ring_outer + margin:
                tangent = np.array([math.cos(act.heading), math.sin(act.heading)])
                radial = rel / max(r, 1e-6)
                if abs(float(tangent @ radial)) < 0.5:
                    omega = act.speed / r * math.copysign(1.0, rel[0] * tangent[1] - rel[1] * tangent[0])
                    phase = math.atan2(rel[1], rel[0]) + omega * times
                    return junction.center + r * np.stack([np.cos(phase), np.sin(phase)], axis=1)
        v = np.array([math.cos(act.heading), math.sin(act.heading)]) * act.speed
        return pos[None, :] + times[:, None] * v[None, :]

    # ---------------------------------------------------------------- collision corridor
    def _corridor_constraints(
        self, geo: _RouteGeometry, offsets: np.ndarray, actors: list, s_e: float, speed: float, now: float
    ) -> list[tuple[float, float, str, bool]]:
        """Stops for actors whose current or predicted footprint enters the ego's path ahead."""
        cfg = self.config
        half_l, hw = EGO_LENGTH / 2, EGO_WIDTH / 2
        length = max(
            cfg.corridor_min_length, speed * cfg.corridor_time + speed**2 / (2 * cfg.stop_decel) + 5.0
        )
        i_lo = int(np.searchsorted(geo.s, s_e - half_l))
        i_hi = min(int(np.searchsorted(geo.s, s_e + length)), len(geo.s))
        if i_hi - i_lo < 2:
            i_lo = max(len(geo.s) - 2, 0)
            i_hi = len(geo.s)
        path = geo.points[i_lo:i_hi] + offsets[i_lo:i_hi, None] * geo.normals[i_lo:i_hi]
        path_s = geo.s[i_lo:i_hi]
        tangent = np.stack([np.cos(geo.headings[i_lo:i_hi]), np.sin(geo.headings[i_lo:i_hi])], axis=1)
        normal = geo.normals[i_lo:i_hi]
        centre = path.mean(axis=0)
        reach = float(np.max(np.linalg.norm(path - centre, axis=1))) + 30.0
        times = np.arange(0.0, cfg.prediction_horizon + 1e-9, cfg.prediction_step)
        out: list[tuple[float, float, str, bool]] = []
        for a in actors:
            if float(np.linalg.norm(a.position - centre)) > reach:
                continue
            static = self._is_static(a, now)
            if a.kind == ActorKind.OBSTACLE:
                margin = cfg.corridor_margin_static
            elif a.kind == ActorKind.PEDESTRIAN:
                margin = cfg.pedestrian_margin
            else:
                margin = cfg.corridor_margin_static if static else cfg.corridor_margin
            poly = np.asarray(a.polygon, float)
            vel = np.array([math.cos(a.heading), math.sin(a.heading)]) * a.speed
            ts = times if a.speed > 0.2 else times[:1]
            best: tuple[float, float, bool] | None = None
            for t in ts:
                shape = poly + vel * t
                pts = np.concatenate([shape, shape.mean(axis=0, keepdims=True)])
                # edges' midpoints too, so a thin actor straddling the corridor is caught
                pts = np.concatenate([pts, (shape + np.roll(shape, 1, axis=0)) / 2])
                rel = pts[:, None, :] - path[None, :, :]  # (M, P, 2)
                lon = np.einsum("mpk,pk->mp", rel, tangent)
                lat = np.einsum("mpk,pk->mp", rel, normal)
                inside = (np.abs(lon) <= 0.6) & (np.abs(lat) <= hw + margin)
                # a corner between two samples with the corridor edges in between: check the signed sides
                lat_near = np.where(np.abs(lon) <= 0.6, lat, np.nan)
                lo = np.min(np.where(np.isnan(lat_near), np.inf, lat_near), axis=0)
                hi = np.max(np.where(np.isnan(lat_near), -np.inf, lat_near), axis=0)
                crosses = (lo < -(hw + margin)) & (hi > (hw + margin))
                hit = np.any(inside, axis=0) | crosses
                if not np.any(hit):
                    continue
                k = int(np.argmax(hit))
                d = float(path_s[k] - s_e - half_l)
                if t == 0.0:
                    head_along = math.cos(a.heading - float(geo.headings[i_lo + k]))
                    v_along = max(a.speed * head_along, 0.0)
                    physical = True
                else:
                    v_along, physical = 0.0, False
                if best is None or d < best[0]:
                    best = (d, v_along, physical)
                if t == 0.0:
                    break
            if best is None:
                continue
            d, v_along, physical = best
            if d < -half_l:
                continue  # alongside or behind the ego's centre: nothing braking can do
            gap = cfg.jam_gap + (cfg.time_gap * speed if v_along > 0.5 else 0.0)
            d_eff = d - gap + v_along**2 / (2 * cfg.leader_decel)
            out.append((d_eff, 0.0, f"actor:{a.kind.value}:{a.id}", physical))
        return out


__all__ = ["RuleBasedConfig", "RuleBasedExpert"]
