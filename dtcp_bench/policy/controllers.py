"""The student's controllers, without torch: Beta decoding, waypoint PID control and TCP's situation-based
fusion of the two branches (specs/tcp_dtcp.md §4, from ``TCP/model.py`` and ``tcp_agent.py``).

Frames and signs. Waypoints and the target point are in the ego frame of the dataset: x forward, y to the
right [m]. Steer > 0 turns right (the world's and CARLA's convention), so TCP's "flip y" step is not needed:
an angle is ``atan2(y, x)`` normalised by 90°. Controls are ``(throttle, brake, steer)``.

Defaults are TCP's numbers, except where this world differs from CARLA (marked *retuned*, with why):

* the lateral PID: the world's steer = 1 is 0.6 rad of front-wheel angle, CARLA's about 1.22 rad (70°), so
  the same normalised angle error needs about twice the steer command: gains × 2 (0.75, 0.75, 0.3 → 1.5,
  1.5, 0.6). Measured on oracle waypoints (the route's own points, 6 m/s) through three junction turns of
  town01_grid: TCP's gains leave the road for 53 steps, 5.5 m off the route at worst; these stay on it,
  1.7 m at worst (tests/unit/test_policy.py drives that route);
* PID windows: 40 steps at CARLA's 20 Hz is 2 s; the world runs at 10 Hz, so 20 steps;
* the turning detector's history: 20 steps at 20 Hz (1 s) → 10 steps at 10 Hz, more than 5 above 0.1.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from dtcp_bench.config import CONFIG, Real, build, pydantic_dataclass

WAYPOINT_DT = 0.5  # [s] between predicted waypoints (the dataset's future_waypoints)


@pydantic_dataclass(frozen=True, config=CONFIG)
class ControllerConfig:
    """PID gains and thresholds of the waypoint controller, and the fusion's weights. Units in comments."""

    # lateral PID on the normalised aim angle (1.0 = 90° to the right); retuned, see the module docstring
    turn_kp: Real = 1.5
    turn_ki: Real = 1.5
    turn_kd: Real = 0.6
    turn_window: int = 20  # [steps]
    # longitudinal PID on the speed error [m/s]
    speed_kp: Real = 5.0
    speed_ki: Real = 0.5
    speed_kd: Real = 1.0
    speed_window: int = 20  # [steps]
    aim_dist: Real = 4.0  # [m] the aim point is the waypoint whose segment midpoint is nearest this range
    angle_thresh: Real = 0.3  # [-] |angle_target - angle_last| above which the target point is steered at
    dist_thresh: Real = 10.0  # [m] ... when the target point is nearer than this
    brake_speed: Real = 0.4  # [m/s] desired speed below which the trajectory branch brakes
    brake_ratio: Real = 1.1  # [-] speed / desired above which it brakes
    clip_delta: Real = 0.25  # [m/s] the speed error fed to the PID is clipped to [0, clip_delta]
    max_throttle: Real = 0.75  # [-]
    # situation-based fusion (tcp_agent.py): weight of the "other" branch
    fusion_alpha: Real = 0.3  # [-] straight: 0.3·ctrl + 0.7·traj; turning: 0.3·traj + 0.7·ctrl
    turn_history: int = 10  # [steps] of |fused steer| kept by the turning detector
    turn_steer: Real = 0.1  # [-] |steer| counted as turning
    turn_count: int = 5  # [steps] turning when more than this many of the history exceed turn_steer
    # creep rule (TransFuser's agent has one; not in TCP): after standing still this long the agent drives
    # at creep_throttle for creep_duration whatever the network says (steering as fused), then listens again.
    # It breaks the inertia deadlock (a student that has stopped and keeps predicting "stay stopped") at the
    # price of creeping at red lights it waits at too long. 0 switches it off.
    creep_after: Real = 0.0  # [s] of standstill before a creep; 0: off
    creep_duration: Real = 1.0  # [s]
    creep_throttle: Real = 0.5  # [-]
    creep_speed: Real = 0.1  # [m/s] below this the ego counts as standing still
    control_hz: Real = 10.0  # [Hz] the rate act() is called at (RouteDrive's policy frequency)

    @classmethod
    def from_dict(cls, raw: dict[str, Any], where: str = "controller") -> ControllerConfig:
        """Checked construction (:func:`dtcp_bench.config.build`); keys are named ``<where>.<field>``."""
        return build(cls, raw, where)


class PIDController:
    """TCP's PID (``model.py:8-30``): a window of the last n errors pre-filled with zeros; the integral is
    the window's mean, the derivative the last difference (no dt)."""

    def __init__(self, kp: float, ki: float, kd: float, window: int) -> None:
        self.kp, self.ki, self.kd = kp, ki, kd
        self.window: deque[float] = deque([0.0] * window, maxlen=window)

    def step(self, error: float) -> float:
        self.window.append(float(error))
        integral = float(np.mean(self.window))
        derivative = self.window[-1] - self.window[-2] if len(self.window) >= 2 else 0.0
        return self.kp * error + self.ki * integral + self.kd * derivative


def decode_beta(alpha: Any, beta: Any) -> np.ndarray:
    """Beta(α, β) on [0, 1] per dimension → an action in [-1, 1] (§4.1): the mode where it exists
    (α, β > 1); 0 or 1 where the density piles up at one end; the mean when both are ≤ 1."""
    a = np.asarray(alpha, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    x = np.where(
        (a > 1) & (b > 1),
        (a - 1) / np.maximum(a + b - 2, 1e-12),
        np.where((a <= 1) & (b > 1), 0.0, np.where((a > 1) & (b <= 1), 1.0, a / np.maximum(a + b, 1e-5))),
    )
    return 2.0 * x - 1.0


def action_to_control(action: Any) -> np.ndarray:
    """(acc, steer) ∈ [-1, 1]² → (throttle, brake, steer): acc ≥ 0 is throttle, acc < 0 brake (§4.1)."""
    acc, steer = (float(v) for v in np.asarray(action, dtype=np.float64).reshape(2))
    throttle, brake = (acc, 0.0) if acc >= 0 else (0.0, -acc)
    return np.array([np.clip(throttle, 0, 1), np.clip(brake, 0, 1), np.clip(steer, -1, 1)], dtype=np.float64)


def _angle(point: np.ndarray) -> float:
    """Normalised heading of an ego-frame point (x forward, y right): 1.0 = 90° to the right."""
    return math.degrees(math.atan2(float(point[1]), float(point[0]))) / 90.0


class WaypointController:
    """Trajectory branch → control (§4.2): desired speed from the waypoint spacing, lateral PID toward an
    aim point about ``aim_dist`` ahead (or the target point in the cases TCP uses it), speed PID."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        self.reset()

    def reset(self) -> None:
        c = self.config
        self.turn = PIDController(c.turn_kp, c.turn_ki, c.turn_kd, c.turn_window)
        self.speed = PIDController(c.speed_kp, c.speed_ki, c.speed_kd, c.speed_window)

    def control(self, waypoints: Any, target_point: Any, speed: float) -> tuple[np.ndarray, dict[str, float]]:
        """(throttle, brake, steer) and what it was computed from (desired speed, angles)."""
        c = self.config
        wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        target = np.asarray(target_point, dtype=np.float64).reshape(2)
        # desired speed: mean of the segments after the first waypoint, per WAYPOINT_DT
        segments = np.linalg.norm(np.diff(wp, axis=0), axis=1)
        desired = float(segments.mean()) / WAYPOINT_DT if len(segments) else 0.0

        aim, best = wp[0], 1e5
        for i in range(len(wp) - 1):
            midpoint = 0.5 * (wp[i] + wp[i + 1])
            gap = abs(c.aim_dist - float(np.linalg.norm(midpoint)))
            if gap < best:
                aim, best = wp[i], gap
        angle = _angle(aim)
        angle_last = _angle(wp[-1] - wp[-2]) if len(wp) >= 2 else angle
        angle_target = _angle(target)
        use_target = abs(angle_target) < abs(angle) or (
            abs(angle_target - angle_last) > c.angle_thresh and target[0] < c.dist_thresh
        )
        steer = float(np.clip(self.turn.step(angle_target if use_target else angle), -1.0, 1.0))

        brake = desired < c.brake_speed or (speed / max(desired, 1e-6)) > c.brake_ratio
        delta = float(np.clip(desired - speed, 0.0, c.clip_delta))
        throttle = float(np.clip(self.speed.step(delta), 0.0, c.max_throttle))
        if brake:
            throttle = 0.0
        control = np.array([throttle, 1.0 if brake else 0.0, steer], dtype=np.float64)
        return control, {
            "desired_speed": desired,
            "angle": angle,
            "angle_target": angle_target,
            "angle_last": angle_last,
            "used_target": float(use_target),
        }


class SituationFusion:
    """TCP's situation-based fusion (§4.3): trust the trajectory branch going straight, the control branch
    while turning. The turning status is updated after each fused control: it applies from the next step."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        self.reset()

    def reset(self) -> None:
        self.history: deque[float] = deque(maxlen=self.config.turn_history)
        self.turning = False

    def fuse(self, ctrl: np.ndarray, traj: np.ndarray) -> np.ndarray:
        """Fused (throttle, brake, steer) of the control- and trajectory-branch controls."""
        c = self.config
        ctrl = np.asarray(ctrl, dtype=np.float64)
        traj = np.asarray(traj, dtype=np.float64).copy()
        # tcp_agent.py: the trajectory brake is 0/1; it is dropped when its throttle wins
        if traj[1] < 0.05:
            traj[1] = 0.0
        if traj[0] > traj[1]:
            traj[1] = 0.0
        a = c.fusion_alpha
        fused = a * traj + (1 - a) * ctrl if self.turning else a * ctrl + (1 - a) * traj
        throttle = float(np.clip(fused[0], 0.0, c.max_throttle))
        brake = float(np.clip(fused[1], 0.0, 1.0))
        steer = float(np.clip(fused[2], -1.0, 1.0))
        if brake > 0.5:
            throttle = 0.0
        self.history.append(abs(steer))
        self.turning = sum(1 for s in self.history if s > c.turn_steer) > c.turn_count
        return np.array([throttle, brake, steer], dtype=np.float64)


class CreepRule:
    """The creep rule of :class:`ControllerConfig` (``creep_after`` > 0): counts standstill steps and, once
    they reach ``creep_after``, overrides throttle and brake for ``creep_duration``."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        self.reset()

    def reset(self) -> None:
        self.still_steps = 0
        self.creep_steps = 0
        self.creeps = 0  # how many creeps this episode (debug, reports)

    def apply(self, control: np.ndarray, speed: float) -> tuple[np.ndarray, bool]:
        """(control, creeping now) after the rule; ``control`` is (throttle, brake, steer)."""
        c = self.config
        if c.creep_after <= 0:
            return control, False
        if self.creep_steps == 0:
            self.still_steps = self.still_steps + 1 if speed < c.creep_speed else 0
            if self.still_steps >= round(c.creep_after * c.control_hz):
                self.creep_steps = max(1, round(c.creep_duration * c.control_hz))
                self.still_steps = 0
                self.creeps += 1
        if self.creep_steps == 0:
            return control, False
        self.creep_steps -= 1
        return np.array([c.creep_throttle, 0.0, float(control[2])], dtype=np.float64), True
