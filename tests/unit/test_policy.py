"""The student's controllers and agent: Beta decoding, PID, the waypoint controller on known geometry,
the fusion rule, strict checkpoint loading and the gymnasium wrapper."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import tiny_student_checkpoint

from dtcp_bench.errors import ConfigError
from dtcp_bench.models.checkpoint import CheckpointError, save_atomic
from dtcp_bench.policy.controllers import (
    ControllerConfig,
    PIDController,
    SituationFusion,
    WaypointController,
    action_to_control,
    decode_beta,
)
from dtcp_bench.types import RoadOption

# ---------------------------------------------------------------------------------------------- decoding


def test_decode_beta_follows_tcp_rules() -> None:
    alpha = np.array([3.0, 0.5, 2.0, 0.5])
    beta = np.array([2.0, 2.0, 0.5, 0.5])
    # mode (3-1)/(3+2-2) = 2/3 → 1/3; α≤1<β → 0 → -1; β≤1<α → 1 → 1; both ≤ 1: mean 0.5 → 0
    np.testing.assert_allclose(decode_beta(alpha, beta), [1.0 / 3.0, -1.0, 1.0, 0.0], atol=1e-12)


def test_action_to_control_splits_acc_into_throttle_and_brake() -> None:
    np.testing.assert_allclose(action_to_control([0.4, -0.2]), [0.4, 0.0, -0.2])
    np.testing.assert_allclose(action_to_control([-0.7, 1.5]), [0.0, 0.7, 1.0])


def test_pid_window_mean_and_last_difference() -> None:
    pid = PIDController(kp=2.0, ki=1.0, kd=0.5, window=4)
    # window [0, 0, 0, 1]: P 2, I 0.25, D 0.5·(1-0)
    assert pid.step(1.0) == pytest.approx(2.0 + 0.25 + 0.5)
    # window [0, 0, 1, 3]: P 6, I 1.0, D 0.5·2
    assert pid.step(3.0) == pytest.approx(6.0 + 1.0 + 1.0)


# ---------------------------------------------------------------------------------------------- waypoints


def _straight(speed: float) -> np.ndarray:
    """4 waypoints straight ahead, 0.5 s apart at ``speed`` m/s (x forward, y right)."""
    return np.array([[speed * 0.5 * (k + 1), 0.0] for k in range(4)])


def test_waypoint_controller_speed_and_straight_steer() -> None:
    ctl = WaypointController()
    control, info = ctl.control(_straight(6.0), [20.0, 0.0], speed=0.0)
    assert info["desired_speed"] == pytest.approx(6.0)
    assert control[2] == pytest.approx(0.0)
    # delta = clip(6 - 0, 0, 0.25) = 0.25; speed PID: 5·0.25 + 0.5·mean([0]*19+[0.25]) + 1.0·0.25
    expected = 5.0 * 0.25 + 0.5 * 0.25 / 20 + 1.0 * 0.25
    assert control[0] == pytest.approx(min(expected, 0.75))
    assert control[1] == 0.0


def test_waypoint_controller_brakes_when_the_trajectory_stops() -> None:
    ctl = WaypointController()
    stopped = np.array([[0.1, 0.0], [0.15, 0.0], [0.2, 0.0], [0.25, 0.0]])  # 0.1 m/s desired
    control, _ = ctl.control(stopped, [20.0, 0.0], speed=3.0)
    assert control[0] == 0.0 and control[1] == 1.0


def test_waypoint_controller_steers_toward_the_aim_point() -> None:
    ctl = WaypointController(ControllerConfig(turn_ki=0.0, turn_kd=0.0))
    # a right curve; the segment whose midpoint is nearest 4 m starts at waypoint 1 (3, 1)
    wp = np.array([[3.0, 1.0], [5.0, 2.0], [7.0, 4.0], [8.0, 6.0]])
    control, info = ctl.control(wp, [30.0, 25.0], speed=4.0)
    angle = math.degrees(math.atan2(1.0, 3.0)) / 90.0
    assert info["angle"] == pytest.approx(angle)
    assert control[2] == pytest.approx(1.5 * angle)  # K_P only, positive = right


def test_fusion_weights_switch_when_turning() -> None:
    cfg = ControllerConfig()
    fusion = SituationFusion(cfg)
    ctrl = np.array([0.5, 0.0, 0.5])
    traj = np.array([0.2, 0.0, 0.3])
    fused = fusion.fuse(ctrl, traj)  # straight: 0.3·ctrl + 0.7·traj
    np.testing.assert_allclose(fused, [0.3 * 0.5 + 0.7 * 0.2, 0.0, 0.3 * 0.5 + 0.7 * 0.3])
    for _ in range(cfg.turn_count):
        fusion.fuse(ctrl, traj)
    assert fusion.turning  # 6 of 6 fused |steer| > 0.1, more than turn_count = 5
    fused = fusion.fuse(ctrl, traj)  # turning: 0.3·traj + 0.7·ctrl
    np.testing.assert_allclose(fused, [0.3 * 0.2 + 0.7 * 0.5, 0.0, 0.3 * 0.3 + 0.7 * 0.5])


def test_fusion_drops_a_beaten_trajectory_brake_and_caps_throttle() -> None:
    fusion = SituationFusion()
    fused = fusion.fuse(np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.02, 0.0]))
    assert fused[1] == 0.0 and fused[0] == pytest.approx(0.75)  # throttle cap
    fused = fusion.fuse(np.array([0.0, 1.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    assert fused[0] == 0.0 and fused[1] == 1.0


def test_controller_config_refuses_unknown_keys() -> None:
    from dtcp_bench.errors import ConfigError

    with pytest.raises(ConfigError, match="turn_kpp"):
        ControllerConfig.from_dict({"turn_kpp": 1.0})


# ------------------------------------------------------------------------------ closed loop, known geometry


class OracleWaypoints:
    """Privileged: the route's own points 0.5·v, 1.0·v, ... metres ahead, into the waypoint controller."""

    privileged = True

    def __init__(self, speed: float = 6.0) -> None:
        self.speed = speed
        self.ctl = WaypointController()

    def reset(self, seed: int | None = None) -> None:
        self.ctl.reset()

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        priv = obs["privileged"]
        route = priv["route"]
        i = int(priv["progress_index"])
        pos = np.asarray(priv["ego"]["position"], dtype=float)
        h = float(priv["ego"]["heading"])
        s_now = route.cumulative[i]
        idx = [
            min(
                int(np.searchsorted(route.cumulative, s_now + self.speed * 0.5 * (k + 1))),
                len(route.points) - 1,
            )
            for k in range(4)
        ]
        d = route.points[idx] - pos
        c, s = math.cos(h), math.sin(h)
        wp = np.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c], axis=1)
        control, _ = self.ctl.control(wp, obs["target_point"], float(obs["speed"][0]))
        return control.astype(np.float32)


def test_waypoint_controller_completes_a_turning_route_on_oracle_waypoints() -> None:
    """The retuned lateral PID keeps the car on a route with junction turns (no traffic)."""
    from dtcp_bench.policy.wrapper import AgentWrapper
    from dtcp_bench.world.env import RouteDriveEnv

    env = AgentWrapper(
        RouteDriveEnv(config={"vehicles": 0, "cyclists": 0, "pedestrians": 0, "render_camera": False}),
        OracleWaypoints(),
    )
    request = {"town": "town01_grid", "start": ["A3.S.out", "B3.N.in"], "turns": ["left", "right", "left"]}
    env.reset(seed=3, options={"route": request})
    u = env.unwrapped
    max_offset, done = 0.0, False
    for _ in range(1500):
        _, _, terminated, truncated, _ = env.step()
        status = u.lane_status()
        assert not status["off_road"]
        priv = u.privileged()
        route = priv["route"]
        j = int(priv["progress_index"])
        max_offset = max(max_offset, float(np.linalg.norm(route.points[j] - priv["ego"]["position"])))
        if terminated or truncated:
            done = terminated
            break
    assert done, "route not completed"
    assert max_offset < 2.0


# ---------------------------------------------------------------------------------------------- the agent

SIZE = 64


def _checkpoint(tmp_path: Path) -> Path:
    return tiny_student_checkpoint(tmp_path / "student.pt", SIZE)


def _obs(rng: np.random.Generator) -> dict[str, Any]:
    return {
        "image": rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8),
        "speed": np.array([3.0], dtype=np.float32),
        "command": int(RoadOption.LANEFOLLOW),
        "target_point": np.array([12.0, -1.0], dtype=np.float32),
    }


def test_agent_acts_within_bounds_and_exposes_debug(tmp_path: Path) -> None:
    from dtcp_bench.policy.agent import TCPAgent

    agent = TCPAgent(_checkpoint(tmp_path))
    rng = np.random.default_rng(0)
    first = agent.act(_obs(rng))
    np.testing.assert_array_equal(first, [0.0, 0.0, 0.0])  # TCP's first tick
    for _ in range(3):
        control = agent.act(_obs(rng))
        assert control.shape == (3,) and 0 <= control[0] <= 0.75 and 0 <= control[1] <= 1
        assert -1 <= control[2] <= 1
    d = agent.debug
    assert d["feature_map"].ndim == 3 and d["attention"].shape == d["feature_map"].shape[1:]
    assert d["waypoints"].shape == (4, 2)


def test_agent_is_deterministic_and_modes_select_a_branch(tmp_path: Path) -> None:
    from dtcp_bench.policy.agent import TCPAgent

    path = _checkpoint(tmp_path)
    runs = []
    for _ in range(2):
        agent = TCPAgent(path, warmup_steps=0)
        rng = np.random.default_rng(1)
        runs.append([agent.act(_obs(rng)) for _ in range(3)])
    np.testing.assert_array_equal(np.array(runs[0]), np.array(runs[1]))
    for mode, key in (("control", "control_ctrl"), ("trajectory", "control_traj")):
        agent = TCPAgent(path, mode=mode, warmup_steps=0)  # type: ignore[arg-type]
        control = agent.act(_obs(np.random.default_rng(2)))
        np.testing.assert_allclose(control, agent.debug[key].astype(np.float32))


def test_agent_refuses_a_checkpoint_with_missing_keys_and_the_wrong_camera(tmp_path: Path) -> None:
    from dtcp_bench.errors import ConfigError
    from dtcp_bench.policy.agent import TCPAgent

    path = _checkpoint(tmp_path)
    payload = torch.load(path, weights_only=True)
    payload["model"].pop(next(iter(payload["model"])))
    broken = tmp_path / "broken.pt"
    save_atomic(payload, broken)
    with pytest.raises(CheckpointError, match=r"broken\.pt"):
        TCPAgent(broken)
    agent = TCPAgent(path)
    obs = _obs(np.random.default_rng(0))
    obs["image"] = np.zeros((32, 32, 3), dtype=np.uint8)
    with pytest.raises(ConfigError, match="image"):
        agent.act(obs)
    with pytest.raises(ConfigError, match="mode"):
        TCPAgent(path, mode="both")  # type: ignore[arg-type]


def test_wrapper_lets_the_agent_drive_and_reports_its_action(tmp_path: Path) -> None:
    from dtcp_bench.policy.agent import TCPAgent
    from dtcp_bench.policy.wrapper import AgentWrapper
    from dtcp_bench.world.env import RouteDriveEnv

    cam = {"width": SIZE, "height": SIZE}
    env = AgentWrapper(
        RouteDriveEnv(config={"camera": cam, "vehicles": 2, "pedestrians": 0}),
        TCPAgent(_checkpoint(tmp_path)),
    )
    env.reset(seed=0, options={"route": {"town": "town01_grid"}})
    for _ in range(3):
        obs, _, _, _, info = env.step()
        assert obs["image"].shape == (SIZE, SIZE, 3)
        assert info["agent_action"].shape == (3,)
    _, _, _, _, info = env.step(np.array([0.0, 1.0, 0.0], dtype=np.float32))  # override, agent still acts
    assert info["agent_action"].shape == (3,)


def test_creep_rule_drives_off_after_a_long_standstill_then_listens_again() -> None:
    from dtcp_bench.policy.controllers import ControllerConfig, CreepRule

    rule = CreepRule(ControllerConfig(creep_after=1.0, creep_duration=0.3, creep_throttle=0.4))
    hold = np.array([0.0, 1.0, 0.05])
    out = [rule.apply(hold, speed=0.0) for _ in range(14)]
    creeping = [on for _, on in out]
    # 10 steps (1 s at 10 Hz) of standstill, then 3 steps of creep, then the network's brake again
    assert creeping == [False] * 9 + [True] * 3 + [False] * 2
    np.testing.assert_array_equal(out[9][0], [0.4, 0.0, 0.05])  # throttle, no brake, the fused steer kept
    np.testing.assert_array_equal(out[12][0], hold)
    assert rule.creeps == 1
    moving = CreepRule(ControllerConfig(creep_after=1.0))
    assert not any(moving.apply(hold, speed=2.0)[1] for _ in range(50))  # only standstill counts
    off = CreepRule(ControllerConfig())
    assert not any(off.apply(hold, speed=0.0)[1] for _ in range(500))  # off by default (TCP has none)


def test_traced_forward_gives_the_eager_outputs_bit_for_bit(tmp_path: Path) -> None:
    """The agent's default TorchScript graph is a speed setting only: every output the same, in float32 and
    under bfloat16 autocast, with padding rows and with the camera blinded."""
    from dtcp_bench.policy.agent import TCPAgent

    path = _checkpoint(tmp_path)
    rng = np.random.default_rng(2)
    observations = [_obs(rng) for _ in range(2)]
    observations[1]["speed"] = np.array([7.5], dtype=np.float32)
    for kwargs in ({}, {"bf16": True}, {"blind": True}):
        eager = TCPAgent(path, batch_width=3, traced=False, **kwargs)
        traced = TCPAgent(path, batch_width=3, **kwargs)
        assert isinstance(traced._forward, torch.jit.ScriptModule) and traced.traced
        a, b = eager.predict_batch(observations), traced.predict_batch(observations)
        assert b.semantic is None and b.future_alpha.shape == (3, 0, 2)
        for name, x, y in zip(a._fields[:-1], a[:-1], b[:-1], strict=True):
            assert x.dtype == y.dtype == torch.float32 and torch.equal(x, y), (kwargs, name)
        assert not torch.equal(a.waypoints[0], a.waypoints[1])  # rows differ: the comparison sees them
    with pytest.raises(ConfigError, match=r"kwargs\.traced"):
        TCPAgent(path, traced="yes")  # type: ignore[arg-type]


def test_batched_agent_lanes_are_independent_and_bf16_is_close(tmp_path: Path) -> None:
    from dtcp_bench.policy.agent import TCPAgent

    path = _checkpoint(tmp_path)
    rng = np.random.default_rng(1)
    observations = [_obs(rng) for _ in range(3)]
    lanes = TCPAgent(path, batch_width=3)
    for lane in range(3):
        lanes.reset_slot(lane, seed=lane)
    together = [lanes.act_batch(observations, [0, 1, 2]) for _ in range(3)][-1]
    for lane in range(3):  # each lane's third step, driven alone in its lane, is the same control
        alone = TCPAgent(path, batch_width=3)
        for _ in range(3):
            (control,) = alone.act_batch([observations[lane]], [lane])
        np.testing.assert_array_equal(control, together[lane])
    half = TCPAgent(path, batch_width=3, bf16=True)
    out_fp32, out_bf16 = lanes.predict_batch(observations), half.predict_batch(observations)
    assert out_bf16.waypoints.dtype == out_fp32.waypoints.dtype
    np.testing.assert_allclose(out_bf16.waypoints.numpy(), out_fp32.waypoints.numpy(), atol=0.5)
    with pytest.raises(ValueError, match="batch_width 3"):
        lanes.predict_batch(observations * 2)
