"""The agent's car and how an action drives it: highway-env's kinematic bicycle without reverse, and the
(throttle, brake, steer) → acceleration and steering map with its limits."""

from __future__ import annotations

import math

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from dtcp_bench.types import ActorKind

MAX_ACCELERATION = 3.5  # [m/s²] at full throttle
MAX_DECELERATION = 8.0  # [m/s²] at full brake
MAX_STEERING_ANGLE = 0.6  # [rad] at steer = ±1
EGO_ID = 1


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
    """(throttle, brake, steer) → highway-env's {'acceleration', 'steering'}:
    acceleration = throttle · MAX_ACCELERATION − brake · MAX_DECELERATION [m/s²] (never below standstill),
    steering = steer · MAX_STEERING_ANGLE [rad], positive steers right."""
    throttle, brake, steer = (float(x) for x in action)
    return {
        "acceleration": throttle * MAX_ACCELERATION - brake * MAX_DECELERATION,
        "steering": steer * MAX_STEERING_ANGLE,
    }
