"""Small scripted agents for tests, smoke runs and baselines; load them with an entry point such as
``scripted.py:Idle`` from a spec in this folder.

* ``Idle``: holds the brake; it never moves, so the leaderboard ends its route as "Agent got blocked".
* ``ConstantThrottle``: fixed throttle and steer, blind to everything.
* ``RouteFollower``: pure pursuit along the planned route at a target speed; needs ``privileged = true``
  in its spec (it reads the route and the ego pose from ``obs["privileged"]``); it ignores traffic, lights
  and stops.

Actions are ``[throttle, brake, steer]`` in ``[0,1] x [0,1] x [-1,1]``; positive steer turns right.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

MAX_STEERING_ANGLE = 0.6  # [rad] at steer = 1 (dtcp_bench.world.env.MAX_STEERING_ANGLE)
MAX_ACCELERATION = 3.5  # [m/s²] at full throttle (dtcp_bench.world.env.MAX_ACCELERATION)
MAX_DECELERATION = 8.0  # [m/s²] at full brake (dtcp_bench.world.env.MAX_DECELERATION)


class Idle:
    """Brakes fully, forever."""

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        return np.array([0.0, 1.0, 0.0])


class ConstantThrottle:
    """The same throttle and steer every step."""

    def __init__(self, throttle: float = 0.3, steer: float = 0.0) -> None:
        self.action = np.array([float(throttle), 0.0, float(steer)])

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        return self.action.copy()


class RouteFollower:
    """Pure pursuit on the privileged dense route, with a proportional speed controller.

    The steering angle aims the ego's bicycle model at the route point ``lookahead`` metres ahead of its
    current progress: ``delta = atan(2 L sin(alpha) / d)`` with ``alpha`` the bearing of that point in the ego
    frame, ``d`` its distance and ``L`` the half length of the car (highway-env's bicycle model steers about
    the centre). Speed: acceleration ``gain x (target - v)``, split into throttle or brake.
    """

    def __init__(
        self,
        target_speed: float = 7.0,  # [m/s]
        lookahead: float = 6.0,  # [m] along the route
        speed_gain: float = 1.0,  # [1/s]
        half_length: float = 2.3,  # [m] EgoVehicle.LENGTH / 2
        corner_speed: float = 4.0,  # [m/s] when the path ahead turns sharply
    ) -> None:
        self.target_speed = float(target_speed)
        self.lookahead = float(lookahead)
        self.speed_gain = float(speed_gain)
        self.half_length = float(half_length)
        self.corner_speed = float(corner_speed)

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        priv = obs.get("privileged")
        if priv is None:
            raise KeyError("RouteFollower needs obs['privileged']: set privileged = true in its agent spec")
        route = priv["route"]
        ego = priv["ego"]
        pos = np.asarray(ego["position"], dtype=float)
        heading = float(ego["heading"])
        speed = float(ego["speed"])
        points = np.asarray(route.points, dtype=float)
        cumulative = np.asarray(route.cumulative, dtype=float)
        i0 = int(priv["progress_index"])
        s_target = cumulative[i0] + self.lookahead + 0.3 * speed
        j = min(int(np.searchsorted(cumulative, s_target)), len(points) - 1)
        delta = points[j] - pos
        c, s = math.cos(heading), math.sin(heading)
        x, y = delta[0] * c + delta[1] * s, -delta[0] * s + delta[1] * c  # ego frame: x ahead, y right
        dist = max(math.hypot(x, y), 1e-3)
        alpha = math.atan2(y, x)
        steer_angle = math.atan(2.0 * self.half_length * math.sin(alpha) / dist)
        steer = float(np.clip(steer_angle / MAX_STEERING_ANGLE, -1.0, 1.0))

        far = min(int(np.searchsorted(cumulative, cumulative[i0] + 15.0)), len(points) - 1)
        turn = abs(float(np.angle(np.exp(1j * (route.headings[far] - route.headings[i0])))))
        target = self.corner_speed if turn > math.radians(30) else self.target_speed
        acc = self.speed_gain * (target - speed)
        throttle = float(np.clip(acc / MAX_ACCELERATION, 0.0, 1.0))
        brake = float(np.clip(-acc / MAX_DECELERATION, 0.0, 1.0))
        return np.array([throttle, brake, steer])
