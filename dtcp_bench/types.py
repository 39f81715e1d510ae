"""Shared vocabulary of the harness: enums, small records and the Agent protocol.

Imports neither torch nor gymnasium, so scoring and report can use it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

LaneIndex = tuple[str, str, int]
EdgeKey = tuple[str, str]


class RoadOption(enum.IntEnum):
    """CARLA's high-level commands, same integer values (TCP encodes ``value - 1`` as a 6-way one-hot)."""

    VOID = -1
    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3
    LANEFOLLOW = 4
    CHANGELANELEFT = 5
    CHANGELANERIGHT = 6

    def one_hot_index(self) -> int:
        """Index into TCP's 6-d command vector: VOID maps to LANEFOLLOW, then ``value - 1``."""
        value = RoadOption.LANEFOLLOW.value if self.value < 0 else self.value
        return value - 1


class JunctionKind(str, enum.Enum):
    SIGNALISED = "signalised"
    STOP = "stop"
    UNCONTROLLED = "uncontrolled"
    ROUNDABOUT = "roundabout"
    TERMINAL = "terminal"  # a road end at the edge of the town; traffic enters and leaves here


class ActorKind(str, enum.Enum):
    """Who the ego collided with, in the leaderboard's three penalty groups plus the ego itself."""

    EGO = "ego"
    VEHICLE = "vehicle"
    CYCLIST = "cyclist"  # counts as a vehicle collision in the leaderboard
    PEDESTRIAN = "pedestrian"
    OBSTACLE = "obstacle"  # static / layout


class LightState(enum.IntEnum):
    GREEN = 0
    YELLOW = 1
    RED = 2


class Weather(str, enum.Enum):
    CLEAR_NOON = "ClearNoon"
    CLOUDY_SUNSET = "CloudySunset"
    SOFT_RAIN_DAWN = "SoftRainDawn"
    HARD_RAIN_NIGHT = "HardRainNight"


# Instance ids of the camera's traffic lights: approach k's signal head is LIGHT_INSTANCE_BASE + k and
# the stop line painted in its colour LIGHT_LINE_INSTANCE_BASE + k (actor ids stay below both)
LIGHT_INSTANCE_BASE = 100000
LIGHT_LINE_INSTANCE_BASE = 200000


class SemanticClass(enum.IntEnum):
    """Per-pixel classes of the camera's semantic map (uint8)."""

    OTHER = 0  # grass, buildings, anything not listed
    ROAD = 1
    ROADLINE = 2
    SIDEWALK = 3
    CROSSWALK = 4
    STOP_MARKING = 5
    VEHICLE = 6
    CYCLIST = 7
    PEDESTRIAN = 8
    LIGHT_RED = 9
    LIGHT_YELLOW = 10
    LIGHT_GREEN = 11
    OBSTACLE = 12
    EGO = 13


@dataclass(frozen=True)
class CollisionEvent:
    """One ego collision as the world logged it (before any leaderboard de-duplication)."""

    time: float  # simulated time [s]
    other_kind: ActorKind
    other_id: int
    position: tuple[float, float]  # ego position at contact [m]
    ego_speed: float  # [m/s]


@dataclass(frozen=True)
class WorldEvent:
    """A named event reported in ``info['events']`` as it happens (light or stop crossing, off-road, ...)."""

    time: float
    kind: str
    data: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Agent(Protocol):
    """Anything that drives: evaluation takes any object with these two methods (no base class)."""

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        """Return ``[throttle, brake, steer]`` in ``[0,1] x [0,1] x [-1,1]``."""
        ...
