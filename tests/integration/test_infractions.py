"""Each leaderboard infraction, provoked by a scripted agent and scored through the real evaluation path.

Every test drives a scripted agent with the evaluator's :class:`RouteRunner` (the env's ``info["events"]``
feed :class:`RouteScorer`, whose :class:`RouteScore` becomes the result record) on a controlled route with no
background traffic, and checks the record exactly as the leaderboard would write it: the status string, the
per-kind counts and RC / IP / DS (hand-computed products of the penalty factors where possible).

World set-up the route request cannot express (a forced light, a walker or a stopped car in the lane) is done
in the runner's ``on_step`` hook, which is called once right after ``reset`` before the first step.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import itertools
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dtcp_bench.evaluate.runner import RouteRunner, RouteTask
from dtcp_bench.rollout.agent_spec import AgentSpec
from dtcp_bench.scoring import DEFAULT_CRITERIA, INFRACTION_KEYS
from dtcp_bench.types import ActorKind, LightState
from dtcp_bench.world.actors import Pedestrian, TownVehicle
from dtcp_bench.world.route import parse_route_request

REPO = Path(__file__).resolve().parents[2]
_SPEC = importlib.util.spec_from_file_location("dtcp_scripted_agents", REPO / "agents" / "scripted.py")
assert _SPEC is not None and _SPEC.loader is not None
scripted = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(scripted)
ConstantThrottle, Idle, RouteFollower = scripted.ConstantThrottle, scripted.Idle, scripted.RouteFollower

C = DEFAULT_CRITERIA
DT = 0.1  # [s] one policy step at the default 10 Hz
QUIET_ENV = {"preset": "lite", "render_camera": False, "vehicles": 0, "cyclists": 0, "pedestrians": 0}

# town01_grid: the western terminal road enters signalised junction A1 from the west (approach 34, stop
# line x = -10.5 across y in [0, 3.5]); with no turns the 78 m route ends at the junction, just past the line.
GRID_INTO_A1 = {"town": "town01_grid", "start": ["T_W.E.out", "A1.W.in"], "turns": []}
# ... and straight on through A1 to the stop line of A2 (approach 0): 228 m.
GRID_THROUGH_A1 = {**GRID_INTO_A1, "turns": ["straight"]}
A1_WEST, A2_WEST = 34, 0
A1_WEST_LINE_X = -10.5
# A 78 m straight road out of A1 to the western terminal: no light, no stop, no junction.
GRID_PLAIN = {"town": "town01_grid", "start": ["A1.W.out", "T_W.E.in"]}
# town02_stops (all stops): the western terminal road into stop junction N1 (line x = -10.5, y in [0, 3.5]).
STOPS_INTO_N1 = {"town": "town02_stops", "start": ["T_W.E.out", "N1.W.in"], "turns": []}
N1_WEST_LINE_X = -10.5


# ------------------------------------------------------------------------------------------------------------
# Scripted agents for single infractions
# ------------------------------------------------------------------------------------------------------------


class StopThenGo(RouteFollower):
    """RouteFollower that brakes to a full stop with its centre ``gap`` metres before a stop line, waits
    ``wait`` seconds, then drives on ignoring the line (it serves each line once)."""

    def __init__(
        self, line_mid: tuple[float, float], forward: tuple[float, float], gap: float = 4.0, wait: float = 1.0
    ) -> None:
        super().__init__()
        self.line_mid = np.asarray(line_mid, float)
        self.forward = np.asarray(forward, float)
        self.gap, self.wait = gap, wait
        self.stopped_steps = 0

    def reset(self, seed: int | None = None) -> None:
        self.stopped_steps = 0

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        action = super().act(obs)
        if self.stopped_steps * DT >= self.wait:
            return action  # served: go
        ego = obs["privileged"]["ego"]
        along = float(np.dot(np.asarray(ego["position"]) - self.line_mid, self.forward))
        to_stop = -along - self.gap  # [m] to where the centre should come to rest
        speed = float(ego["speed"])
        if to_stop < 0.5:
            if speed == 0.0:
                self.stopped_steps += 1
            return np.array([0.0, 1.0, action[2]])
        allowed = math.sqrt(2.0 * 3.0 * to_stop)  # decelerate at 3 m/s² to the stop point
        if speed > allowed:
            return np.array([0.0, min(1.0, (speed - allowed) / 0.8 + 0.3), action[2]])
        return action


class OffsetFollower(RouteFollower):
    """RouteFollower on a copy of the route shifted ``offset`` metres to the right between ``s0`` and ``s1``
    metres along it (with ``ramp`` metre ramps on either side): a planned excursion onto the sidewalk."""

    def __init__(self, offset: float, s0: float, s1: float, ramp: float = 6.0) -> None:
        super().__init__()
        self.offset, self.s0, self.s1, self.ramp = offset, s0, s1, ramp
        self._shifted: Any = None

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        priv = obs["privileged"]
        route = priv["route"]
        if self._shifted is None or self._shifted[0] is not route:
            s = np.asarray(route.cumulative)
            w = np.clip(np.minimum(s - (self.s0 - self.ramp), (self.s1 + self.ramp) - s) / self.ramp, 0, 1)
            h = np.asarray(route.headings)
            right = np.stack([-np.sin(h), np.cos(h)], axis=1)  # x east, y down: right of heading
            points = np.asarray(route.points) + (self.offset * w)[:, None] * right
            self._shifted = (route, dataclasses.replace(route, points=points))
        return super().act({**obs, "privileged": {**priv, "route": self._shifted[1]}})


class Cruise:
    """Throttle to a (slow) speed and hold it, steer straight: blind and steady."""

    def __init__(self, speed: float) -> None:
        self.speed = float(speed)

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        error = self.speed - float(obs["speed"][0])
        return np.array([float(np.clip(error / (3.5 * DT), 0.0, 1.0)), 0.0, 0.0])


class CoastAfter(Cruise):
    """Cruise up to ``speed`` once, then release the throttle for good (no brake)."""

    def reset(self, seed: int | None = None) -> None:
        self.reached = False

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        self.reached = getattr(self, "reached", False) or float(obs["speed"][0]) >= self.speed - 1e-6
        return np.zeros(3) if self.reached else super().act(obs)


# ------------------------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------------------------


def drive(
    agent: Any,
    route: dict[str, Any],
    setup: Callable[[Any], None] | None = None,
    watch: Callable[[Any], None] | None = None,
    privileged: bool = True,
    env_config: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One route through the evaluator's runner: the result record (``setup(env)`` once after reset,
    ``watch(env)`` after reset and after every step)."""
    spec = AgentSpec(
        name="scripted",
        entry_point="scripted.py:Agent",
        path=REPO / "agents",
        checkpoint=None,
        privileged=privileged,
    )
    runner = RouteRunner(spec, agent, {**QUIET_ENV, **(env_config or {})}, {}, records_path=None)
    first = [True]

    def on_step(env: Any) -> None:
        if first[0] and setup is not None:
            setup(env)
        first[0] = False
        if watch is not None:
            watch(env)

    try:
        return runner.run(RouteTask(0, "probe", parse_route_request(route), seed=0), on_step)
    finally:
        runner.close()


def counts_of(record: dict[str, Any]) -> dict[str, int]:
    """The non-zero per-kind counts of a record."""
    assert set(record["counts"]) == set(INFRACTION_KEYS)
    return {k: v for k, v in record["counts"].items() if v}


def scores_of(record: dict[str, Any]) -> tuple[float, float, float]:
    s = record["scores"]
    return s["score_route"], s["score_penalty"], s["score_composed"]


def events_of(record: dict[str, Any], kind: str) -> list[dict[str, Any]]:
    return [e for e in record["infraction_events"] if e["kind"] == kind]


def ahead_of_ego(env: Any, distance: float) -> np.ndarray:
    ego = env.road.ego
    return ego.position + distance * np.array([math.cos(ego.heading), math.sin(ego.heading)])


def force_lights(**states: LightState) -> Callable[[Any], None]:
    """A setup hook forcing approach lights: ``force_lights(a34=LightState.RED)``."""

    def setup(env: Any) -> None:
        for key, state in states.items():
            env.traffic.overrides[int(key[1:])] = state

    return setup


# ------------------------------------------------------------------------------------------------------------
# Red lights
# ------------------------------------------------------------------------------------------------------------


def test_running_a_forced_red_light_is_one_red_light_infraction_at_the_stop_line():
    # A2's light is forced green so the only red on the route is A1's.
    record = drive(RouteFollower(), GRID_THROUGH_A1, force_lights(a34=LightState.RED, a0=LightState.GREEN))
    assert record["status"] == "Completed"
    assert counts_of(record) == {"red_light": 1}
    assert scores_of(record) == (100.0, pytest.approx(0.7), pytest.approx(70.0))
    (event,) = events_of(record, "red_light")
    assert event["data"]["id"] == "A1:W"
    # the infraction is placed at the stop line (its midpoint), and the ego was just past it
    assert event["position"] == pytest.approx([A1_WEST_LINE_X, 1.75])
    ego_x = event["data"]["ego_position"][0]
    assert 0.0 < ego_x - A1_WEST_LINE_X < C.red_light_tail_far + 2.3 + 7.0 * DT
    assert len(record["infractions"]["red_light"]) == 1


def test_yellow_light_is_not_a_red_light_infraction():
    record = drive(RouteFollower(), GRID_THROUGH_A1, force_lights(a34=LightState.YELLOW, a0=LightState.GREEN))
    assert record["status"] == "Completed"
    assert counts_of(record) == {}
    assert scores_of(record) == (100.0, 1.0, 100.0)


def test_green_light_is_not_a_red_light_infraction():
    record = drive(RouteFollower(), GRID_THROUGH_A1, force_lights(a34=LightState.GREEN, a0=LightState.GREEN))
    assert counts_of(record) == {}
    assert scores_of(record) == (100.0, 1.0, 100.0)


# ------------------------------------------------------------------------------------------------------------
# Stop signs
# ------------------------------------------------------------------------------------------------------------


def test_driving_through_a_stop_without_stopping_is_one_stop_infraction():
    record = drive(RouteFollower(), STOPS_INTO_N1)
    assert record["status"] == "Completed"
    assert counts_of(record) == {"stop_infraction": 1}
    assert scores_of(record) == (100.0, pytest.approx(0.8), pytest.approx(80.0))
    (event,) = events_of(record, "stop_infraction")
    assert event["data"]["id"] == "N1:W"
    assert event["position"] == pytest.approx([N1_WEST_LINE_X, 1.75])


def test_stopping_before_the_stop_line_then_going_is_no_infraction():
    speeds: list[tuple[float, float]] = []  # (x, speed) of the ego at every step

    def watch(env: Any) -> None:
        speeds.append((float(env.road.ego.position[0]), float(env.road.ego.speed)))

    agent = StopThenGo(line_mid=(N1_WEST_LINE_X, 1.75), forward=(1.0, 0.0))
    record = drive(agent, STOPS_INTO_N1, watch=watch)
    # the agent did come to a full stop upstream of the line, within the stop's 20 m zone, then crossed it
    zone = [v for x, v in speeds if N1_WEST_LINE_X - C.stop_proximity <= x < N1_WEST_LINE_X]
    assert zone and min(zone) < C.stop_speed
    assert max(x for x, _ in speeds) > N1_WEST_LINE_X
    assert record["status"] == "Completed"
    assert counts_of(record) == {}
    assert scores_of(record) == (100.0, 1.0, 100.0)


# ------------------------------------------------------------------------------------------------------------
# Collisions
# ------------------------------------------------------------------------------------------------------------


def _raw_hits(env_box: list[Any], other_id: int) -> int:
    return sum(1 for c in env_box[0].road.collision_log if c.other_id == other_id)


def test_hitting_a_standing_pedestrian_counts_once_although_contact_lasts_several_frames():
    env_box: list[Any] = []

    def place_walker(env: Any) -> None:
        env_box.append(env)
        env.road.vehicles.append(Pedestrian(env.road, ahead_of_ego(env, 30.0), actor_id=777, wander=False))

    record = drive(RouteFollower(), GRID_INTO_A1, place_walker)
    assert _raw_hits(env_box, 777) > 1  # the world logged contact on several frames
    assert record["status"] == "Completed"
    assert counts_of(record) == {"collisions_pedestrian": 1}
    assert scores_of(record) == (100.0, pytest.approx(0.5), pytest.approx(50.0))
    (event,) = events_of(record, "collisions_pedestrian")
    assert event["data"] == {"other_kind": ActorKind.PEDESTRIAN.value, "other_id": 777}


def test_hitting_a_stopped_car_is_one_vehicle_collision():
    env_box: list[Any] = []

    def place_car(env: Any) -> None:
        env_box.append(env)
        ego = env.road.ego
        car = TownVehicle(
            env.road,
            ahead_of_ego(env, 30.0),
            ego.heading,
            0.0,
            target_lane_index=ego.lane_index,
            actor_id=778,
        )
        car.route = [ego.lane_index]
        car.override_acceleration = 0.0  # it stays where it is
        env.road.vehicles.append(car)

    record = drive(RouteFollower(), GRID_INTO_A1, place_car)
    assert _raw_hits(env_box, 778) > 1
    assert record["status"] == "Completed"
    assert counts_of(record) == {"collisions_vehicle": 1}
    assert scores_of(record) == (100.0, pytest.approx(0.6), pytest.approx(60.0))
    (event,) = events_of(record, "collisions_vehicle")
    assert event["data"] == {"other_kind": ActorKind.VEHICLE.value, "other_id": 778}


def test_hitting_a_static_obstacle_is_one_layout_collision():
    # the obstacle_in_lane scenario's broken-down car, half on the kerb and 1.1 m into the lane: the ego
    # clips it, is pushed aside and drives on
    route = {**GRID_INTO_A1, "scenarios": [{"kind": "obstacle_in_lane", "at": 40.0, "lateral": 1.6}]}
    record = drive(RouteFollower(), route)
    assert record["status"] == "Completed"
    assert counts_of(record) == {"collisions_layout": 1}
    assert scores_of(record) == (100.0, pytest.approx(0.65), pytest.approx(65.0))
    (event,) = events_of(record, "collisions_layout")
    assert event["data"]["other_kind"] == ActorKind.OBSTACLE.value


def test_every_collision_kind_multiplies_into_the_penalty():
    # a walker, then a stopped car, then the obstacle: IP = 0.5 x 0.6 x 0.65
    def place(env: Any) -> None:
        force_lights(a34=LightState.GREEN, a0=LightState.GREEN)(env)
        ego = env.road.ego
        env.road.vehicles.append(Pedestrian(env.road, ahead_of_ego(env, 20.0), actor_id=777, wander=False))
        car = TownVehicle(
            env.road,
            ahead_of_ego(env, 45.0),
            ego.heading,
            0.0,
            target_lane_index=ego.lane_index,
            actor_id=778,
        )
        car.route = [ego.lane_index]
        car.override_acceleration = 0.0
        env.road.vehicles.append(car)

    route = {**GRID_THROUGH_A1, "scenarios": [{"kind": "obstacle_in_lane", "at": 140.0, "lateral": 1.6}]}
    record = drive(RouteFollower(), route, place)
    assert counts_of(record) == {"collisions_pedestrian": 1, "collisions_vehicle": 1, "collisions_layout": 1}
    assert record["status"] == "Completed"
    assert scores_of(record) == (
        100.0,
        pytest.approx(0.5 * 0.6 * 0.65),
        pytest.approx(100 * 0.5 * 0.6 * 0.65),
    )


# ------------------------------------------------------------------------------------------------------------
# Outside route lanes
# ------------------------------------------------------------------------------------------------------------


def test_driving_on_the_sidewalk_is_outside_route_lanes_with_the_percentage_in_the_penalty():
    off: list[tuple[float, bool]] = []  # (route progress [m] of the ego's nearest dense point, off-road)

    def watch(env: Any) -> None:
        route = env.route
        i = int(np.argmin(np.linalg.norm(route.points - env.road.ego.position, axis=1)))
        off.append((float(route.cumulative[i]), bool(env.lane_status()["off_road"])))

    # 3.5 m right of the lane centre (a lane width over, onto the sidewalk): beyond lane_width / 2 + 1.3 m
    # from any driving lane, but under the 4 m soft deviation distance, for about 30 m of the 228 m route
    agent = OffsetFollower(offset=3.5, s0=20.0, s1=50.0)
    record = drive(agent, GRID_THROUGH_A1, force_lights(a34=LightState.GREEN, a0=LightState.GREEN), watch)
    assert record["status"] == "Completed"
    assert counts_of(record) == {"outside_route_lanes": 1}

    # the distance the ego advanced along the route while off-road, measured here independently
    measured = sum(b[0] - a[0] for a, b in itertools.pairwise(off) if b[1])
    assert 15.0 < measured < 40.0  # the pure-pursuit car lags the planned 30 m excursion a little
    (event,) = events_of(record, "outside_route_lanes")
    dense_length = record["route"]["dense_length"]
    assert event["data"]["distance"] == pytest.approx(measured, abs=2.0)
    off_pct = record["off_pct"]
    assert off_pct == pytest.approx(event["data"]["percentage"])
    assert off_pct == pytest.approx(100.0 * event["data"]["distance"] / dense_length, rel=0.02)
    rc, ip, ds = scores_of(record)
    assert (rc, ip, ds) == (100.0, pytest.approx(1.0 - off_pct / 100.0, abs=1e-12), pytest.approx(100.0 * ip))


def test_off_road_factor_multiplies_with_other_penalties():
    agent = OffsetFollower(offset=3.5, s0=20.0, s1=35.0)
    record = drive(agent, GRID_THROUGH_A1, force_lights(a34=LightState.RED, a0=LightState.GREEN))
    assert counts_of(record) == {"outside_route_lanes": 1, "red_light": 1}
    off_pct = record["off_pct"]
    assert 0.0 < off_pct < 30.0
    assert scores_of(record)[1] == pytest.approx((1.0 - off_pct / 100.0) * 0.7, abs=1e-12)


# ------------------------------------------------------------------------------------------------------------
# Route-ending criteria
# ------------------------------------------------------------------------------------------------------------


def test_going_straight_where_the_route_turns_is_a_route_deviation():
    route = {**GRID_INTO_A1, "turns": ["right"]}
    record = drive(
        ConstantThrottle(throttle=0.3, steer=0.0),
        route,
        force_lights(a34=LightState.GREEN),
        privileged=False,
    )
    assert record["status"] == "Failed - Agent deviated from the route"
    assert counts_of(record) == {"route_dev": 1}
    (event,) = events_of(record, "route_dev")
    # the route ends at the deviation: no step was driven after it
    assert record["meta"]["duration_game"] == pytest.approx(event["time"])
    assert record["meta"]["total_steps"] == round(event["time"] / DT)
    assert event["data"]["distance"] >= C.deviation_hard
    # the ego went straight through the junction, past where the route turns right
    assert event["position"][0] > A1_WEST_LINE_X
    rc, ip, ds = scores_of(record)
    assert 0.0 < rc < 100.0
    assert ip == 1.0  # terminal kinds carry no penalty factor
    assert ds == pytest.approx(rc)


def test_standing_still_is_blocked_after_the_blocked_time():
    record = drive(Idle(), GRID_PLAIN, privileged=False)
    assert record["status"] == "Failed - Agent got blocked"
    assert counts_of(record) == {"vehicle_blocked": 1}
    assert scores_of(record) == (0.0, 1.0, 0.0)
    (event,) = events_of(record, "vehicle_blocked")
    end = record["meta"]["duration_game"]
    assert end == pytest.approx(event["time"])
    # blocked_time of simulated time since the first tick, within one step
    assert C.blocked_time < end <= C.blocked_time + 2 * DT + 1e-9
    assert end < record["meta"]["timeout_limit"]


def test_crawling_slowly_times_out_at_the_route_timeout():
    speed = 0.5  # [m/s], well above the blocked threshold: never blocked
    record = drive(Cruise(speed), GRID_PLAIN, privileged=False)
    assert record["status"] == "Failed - Agent timed out"
    assert counts_of(record) == {"route_timeout": 1}
    limit = record["meta"]["timeout_limit"]
    assert limit == C.route_timeout(record["route"]["dense_length"]) == int(0.8 * 78.0 + 5.0)
    (event,) = events_of(record, "route_timeout")
    end = record["meta"]["duration_game"]
    assert end == pytest.approx(event["time"])
    assert limit < end <= limit + DT + 1e-9
    # RC frozen where the ego got to: about speed x time of the 78 m route
    rc, ip, ds = scores_of(record)
    assert rc == pytest.approx(100.0 * speed * limit / 78.0, abs=100.0 * 2.0 / 78.0)
    assert ip == 1.0
    assert ds == pytest.approx(rc)


def test_route_follower_completes_an_empty_route():
    record = drive(RouteFollower(), GRID_PLAIN)
    assert record["status"] == "Completed"
    assert counts_of(record) == {}
    assert scores_of(record) == (100.0, 1.0, 100.0)
    assert record["meta"]["duration_game"] < record["meta"]["timeout_limit"]
    assert all(not msgs for msgs in record["infractions"].values())


# ------------------------------------------------------------------------------------------------------------
# Known world bug
# ------------------------------------------------------------------------------------------------------------


def test_ego_pinned_against_an_obstacle_stands_still_and_gets_blocked():
    # the obstacle fills the lane; the agent cruises into it and then releases the throttle, as a driver
    # stuck against a wall would (CARLA: speed ~0 -> blocked after blocked_time)
    pinned: list[tuple[float, float]] = []  # (x, speed) per step from the first contact on

    def watch(env: Any) -> None:
        if env.road.collision_log:
            pinned.append((float(env.road.ego.position[0]), float(env.road.ego.speed)))

    route = {**GRID_THROUGH_A1, "scenarios": [{"kind": "obstacle_in_lane", "at": 40.0, "lateral": 0.0}]}
    record = drive(CoastAfter(5.0), route, watch=watch, privileged=False)
    assert counts_of(record)["collisions_layout"] == 1
    still = [v for (x0, _), (x1, v) in itertools.pairwise(pinned) if abs(x1 - x0) < 1e-6]
    assert still, "the ego never got pinned"
    assert max(still) < C.blocked_speed, f"ego reports {max(still):.2f} m/s while not moving"
    assert record["status"] == "Failed - Agent got blocked"
