"""The privileged rule-based expert: route following, red lights, stop signs, walkers, config validation."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from dtcp_bench.errors import ConfigError
from dtcp_bench.experts.rule_based import RuleBasedConfig, RuleBasedExpert
from dtcp_bench.types import Agent, LightState
from dtcp_bench.world.actors import Pedestrian
from dtcp_bench.world.env import RouteDriveEnv

QUIET = {"vehicles": 0, "cyclists": 0, "pedestrians": 0}
# routes that end on a road into a terminal: north-south through one junction each
SIGNAL_ROUTE = {"town": "town01_grid", "start": ["B1.S.out", "C1.N.in"], "turns": ["straight"], **QUIET}
SIGNAL_APPROACH = 20  # town01_grid's approach on edge (B1.S.out, C1.N.in)
STOP_ROUTE = {"town": "town02_stops", "start": ["M1.S.out", "S1.N.in"], "turns": ["straight"], **QUIET}
STOP_APPROACH = 13  # town02_stops's approach on edge (M1.S.out, S1.N.in)
AGENT_SPEC = Path(__file__).resolve().parents[2] / "agents" / "rule_based.toml"


def make_env(route: dict, seed: int = 0) -> RouteDriveEnv:
    env = RouteDriveEnv(config={"render_camera": False, **QUIET})
    env.reset(seed=seed, options={"route": route})
    return env


def drive(env: RouteDriveEnv, agent: RuleBasedExpert, seconds: float, on_step=None) -> list[dict]:
    """Step up to ``seconds`` of simulated time; returns every event; stops when the route ends."""
    u = env.unwrapped
    obs = u._observe()
    events: list[dict] = []
    for _ in range(int(seconds * u.config["policy_frequency"])):
        obs["privileged"] = u.privileged(bev=False)
        obs, _, terminated, truncated, info = env.step(agent.act(obs))
        events += info["events"]
        if on_step is not None:
            on_step(u)
        if terminated or truncated:
            break
    return events


def stop_line_s(env: RouteDriveEnv, approach: int) -> float:
    """The stop line's distance along the route [m]."""
    u = env.unwrapped
    a = u.town.approaches[approach]
    k = list(u.route.edges).index(a.edge)
    start = -u.route.start_s + sum(u.town.lane(lane).length for lane in u.route.lanes[:k])
    return start + a.stop_s


def ego_s(env: RouteDriveEnv) -> float:
    u = env.unwrapped
    return float(u.route.cumulative[u._progress_index])


def test_is_an_agent_and_privileged():
    agent = RuleBasedExpert()
    assert isinstance(agent, Agent) and RuleBasedExpert.privileged is True
    with pytest.raises(ValueError, match="privileged"):
        agent.act({"speed": np.zeros(1)})


def test_completes_a_route_with_no_infractions():
    env = make_env(SIGNAL_ROUTE)
    env.unwrapped.traffic.overrides[SIGNAL_APPROACH] = LightState.GREEN
    agent = RuleBasedExpert()
    agent.reset(seed=0)
    events = drive(env, agent, seconds=60.0)
    u = env.unwrapped
    assert u._route_completed()
    assert not [e for e in events if e["kind"] in ("collision", "off_road")]
    assert u.time < u.max_seconds
    assert float(np.min(np.linalg.norm(u.route.points - u.road.ego.position, axis=1))) < 1.0


def test_stops_at_a_red_light_and_goes_on_green():
    env = make_env(SIGNAL_ROUTE)
    u = env.unwrapped
    u.traffic.overrides[SIGNAL_APPROACH] = LightState.RED
    agent = RuleBasedExpert()
    events = drive(env, agent, seconds=25.0)
    line = stop_line_s(env, SIGNAL_APPROACH)
    front = ego_s(env) + u.road.ego.LENGTH / 2
    assert u.road.ego.speed < 0.1
    assert line - 3.0 < front < line  # waiting just behind the line
    assert not [e for e in events if e["kind"] == "stop_line_crossed"]
    u.traffic.overrides[SIGNAL_APPROACH] = LightState.GREEN
    events = drive(env, agent, seconds=40.0)
    crossed = [e for e in events if e["kind"] == "stop_line_crossed"]
    assert crossed and crossed[0]["light"] == "green"
    assert u._route_completed()


def test_a_stop_decided_at_yellow_is_kept_to_the_line():
    """The light turns yellow with the ego far enough to stop comfortably: it stops behind the line. (Its
    braking starts where the comfortable margin ends; deciding afresh there each step made it go instead,
    onto the line as the light turned red.)"""
    env = make_env(SIGNAL_ROUTE)
    u = env.unwrapped
    u.traffic.overrides[SIGNAL_APPROACH] = LightState.GREEN
    agent = RuleBasedExpert()
    line = stop_line_s(env, SIGNAL_APPROACH)
    half = u.road.ego.LENGTH / 2

    def turn_yellow(world) -> None:
        d_front = line - ego_s(env) - half
        if world.traffic.overrides[SIGNAL_APPROACH] == LightState.GREEN and d_front < 35.0:
            speed = float(world.road.ego.speed)
            assert speed > 8.0 and d_front > speed**2 / (2 * agent.config.yellow_decel) + 5.0
            world.traffic.overrides[SIGNAL_APPROACH] = LightState.YELLOW

    events = drive(env, agent, seconds=20.0, on_step=turn_yellow)
    assert u.traffic.overrides[SIGNAL_APPROACH] == LightState.YELLOW
    assert not [e for e in events if e["kind"] == "stop_line_crossed"]
    assert u.road.ego.speed < 0.1
    assert line - 3.0 < ego_s(env) + half < line


def test_makes_a_full_stop_at_a_stop_sign_before_crossing():
    env = make_env(STOP_ROUTE)
    u = env.unwrapped
    line = stop_line_s(env, STOP_APPROACH)
    speeds_near_line: list[float] = []

    def record(world) -> None:
        s = float(world.route.cumulative[world._progress_index])
        if line - 20.0 <= s <= line:
            speeds_near_line.append(float(world.road.ego.speed))

    events = drive(env, RuleBasedExpert(), seconds=60.0, on_step=record)
    crossed = [e for e in events if e["kind"] == "stop_line_crossed" and e["approach"] == STOP_APPROACH]
    assert crossed, "it never crossed the stop line"
    assert min(speeds_near_line) < 0.1  # the leaderboard's full stop, within 20 m of the line
    assert u._route_completed()


def test_brakes_for_a_walker_in_its_lane():
    env = make_env(SIGNAL_ROUTE)
    u = env.unwrapped
    u.traffic.overrides[SIGNAL_APPROACH] = LightState.GREEN
    route = u.route
    k = int(np.searchsorted(route.cumulative, 45.0))
    walker = Pedestrian(u.road, route.points[k].copy(), actor_id=999, wander=False)
    u.road.vehicles.append(walker)
    gaps: list[float] = []

    def record(world) -> None:
        gaps.append(float(np.linalg.norm(world.road.ego.position - walker.position)))

    events = drive(env, RuleBasedExpert(), seconds=20.0, on_step=record)
    assert not [e for e in events if e["kind"] == "collision"]
    assert u.road.ego.speed < 0.1  # waiting in front of it
    assert min(gaps) > u.road.ego.LENGTH / 2 + 1.0


def test_unknown_config_key_is_refused_by_name():
    with pytest.raises(ConfigError, match="max_lateral_accel") as err:
        RuleBasedExpert(max_lateral_accel=3.0)
    assert "max_lateral_acc" in str(err.value)  # the suggestion
    with pytest.raises(ConfigError, match="time_gap"):
        RuleBasedExpert(time_gap="fast")
    assert RuleBasedExpert(time_gap=2.0).config.time_gap == 2.0
    with pytest.raises(ConfigError):
        RuleBasedExpert(config=RuleBasedConfig(), time_gap=2.0)


def test_agent_spec_file_builds_the_expert():
    spec = tomllib.loads(AGENT_SPEC.read_text())
    assert spec["name"] == "rule_based" and spec["privileged"] is True
    module, _, cls = spec["entry_point"].partition(":")
    assert (module, cls) == ("dtcp_bench.experts.rule_based", "RuleBasedExpert")
    agent = RuleBasedExpert(**spec.get("kwargs", {}))
    assert agent.config == RuleBasedConfig(**spec.get("kwargs", {}))
    assert all(math.isfinite(getattr(agent.config, f)) for f in RuleBasedConfig.__dataclass_fields__)


def test_synthetic_beta_targets_have_the_action_as_mode() -> None:
    import numpy as np

    from dtcp_bench.experts.rule_based import synthetic_beta

    assert synthetic_beta(np.array([0.5, 0.0, -0.2]), 0.0) is None  # off by default: stored as absent
    out = synthetic_beta(np.array([0.5, 0.0, -0.2]), 20.0)
    assert out is not None
    # acc = 0.5 -> x = 0.75: alpha = 1 + 15, beta = 1 + 5; steer -0.2 -> x = 0.4: alpha 9, beta 13
    np.testing.assert_allclose(out["alpha"], [16.0, 9.0])
    np.testing.assert_allclose(out["beta"], [6.0, 13.0])
    mode = (out["alpha"] - 1) / (out["alpha"] + out["beta"] - 2) * 2 - 1
    np.testing.assert_allclose(mode, [0.5, -0.2], atol=1e-6)
    braking = synthetic_beta(np.array([0.0, 1.0, 0.0]), 20.0)
    assert braking is not None
    np.testing.assert_allclose(braking["alpha"], [1.0, 11.0])  # full brake: acc = -1, x = 0
