"""What the Roach expert sees and does, without torch: the (acc, steer) action, its mapping to the world's
(throttle, brake, steer), and the 6-d measurement vector. Shared by the training wrapper and the agent.

Action (Roach's ``acc_as_action``, protocol.md §3.5): ``a = (acc, steer) ∈ [-1, 1]²``;
``acc ≥ 0 → throttle = acc, brake = 0``; ``acc < 0 → throttle = 0, brake = -acc``; steer passes through.
No throttle cap.

Measurements (protocol.md §3.3 adapted; Roach: [throttle, steer, brake, gear/5, v_x, v_y]), float32:

  0 throttle      [0, 1]   of the control applied at the previous step
  1 steer         [-1, 1]  of the control applied at the previous step
  2 brake         [0, 1]   of the control applied at the previous step
  3 speed limit   [10 m/s] of the route lane the ego is on (replaces Roach's gear, constant here; the BEV
                           shows no limits, and the limit sets the reward's desired speed)
  4 v_x           [10 m/s] ego velocity along its heading
  5 v_y           [10 m/s] ego velocity to its left (the kinematic bicycle's slip at the centre of mass:
                           speed · sin β, β = atan(tan(δ) / 2), δ = steer · MAX_STEERING_ANGLE)
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dtcp_bench.world.env import MAX_STEERING_ANGLE

MEASUREMENT_NAMES = ("throttle", "steer", "brake", "speed_limit", "v_x", "v_y")
MEASUREMENT_SPEED_SCALE = 10.0  # [m/s] speeds in the measurement vector are divided by this
DEFAULT_SPEED_LIMIT = 11.1  # [m/s] when a lane has none (the towns' default, 40 km/h)


def acc_steer_to_control(action: Any) -> np.ndarray:
    """Roach's (acc, steer) ∈ [-1, 1]² → the world's (throttle, brake, steer) (see the module docstring)."""
    acc, steer = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
    throttle, brake = (float(acc), 0.0) if acc >= 0.0 else (0.0, float(-acc))
    return np.array([throttle, brake, float(steer)], dtype=np.float32)


def control_to_acc_steer(control: Any) -> np.ndarray:
    """The inverse for expert demonstrations: acc = throttle - brake (a control never has both here)."""
    throttle, brake, steer = (float(x) for x in np.asarray(control, dtype=np.float64).reshape(3))
    return np.clip(np.array([throttle - brake, steer], dtype=np.float32), -1.0, 1.0)


def route_speed_limit(priv: dict[str, Any]) -> float:
    """[m/s] speed limit of the planned lane at the ego's route progress."""
    route, town = priv["route"], priv["town"]
    i = min(int(priv["progress_index"]), len(route.edge_index) - 1)
    lane = town.network.get_lane(route.lanes[int(route.edge_index[i])])
    limit = getattr(lane, "speed_limit", None)
    return float(limit) if limit else DEFAULT_SPEED_LIMIT


def measurements(priv: dict[str, Any], last_control: np.ndarray) -> np.ndarray:
    """The 6-d measurement vector from the privileged state and the previously applied control."""
    throttle, brake, steer = (float(x) for x in last_control)
    speed = float(priv["ego"]["speed"])
    slip = math.atan(0.5 * math.tan(steer * MAX_STEERING_ANGLE))
    return np.array(
        [
            throttle,
            steer,
            brake,
            route_speed_limit(priv) / MEASUREMENT_SPEED_SCALE,
            speed * math.cos(slip) / MEASUREMENT_SPEED_SCALE,
            -speed * math.sin(slip) / MEASUREMENT_SPEED_SCALE,  # steer > 0 turns right: slip to the right
        ],
        dtype=np.float32,
    )


def bev_input(priv: dict[str, Any], obstacle_channel: bool) -> np.ndarray:
    """The policy's BEV from ``env.unwrapped.privileged(bev=True)``: its masks, and with ``obstacle_channel``
    its obstacles mask as one more channel, last."""
    bev = np.asarray(priv["bev"], dtype=np.uint8)
    if not obstacle_channel:
        return bev
    return np.concatenate([bev, np.asarray(priv["bev_obstacles"], dtype=np.uint8)[None]])
