"""A plain snapshot of the dynamic world, what sensors and monitors read each frame.

The route environment fills one per step from highway-env's objects; sensors never touch highway-env vehicles,
so they can be tested on hand-made snapshots.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from dtcp_bench.types import ActorKind, LightState


class ActorSnapshot(NamedTuple):
    """One actor (a NamedTuple: built for every actor every frame, so it must be cheap to make)."""

    id: int  # unique and stable within an episode; the ego is 1, 0 is never used (it marks "no instance")
    kind: ActorKind
    polygon: np.ndarray  # (4, 2) world corners, counter-clockwise or clockwise, convex
    position: np.ndarray  # (2,) [m]
    heading: float  # [rad]
    speed: float  # [m/s]


@dataclass(frozen=True)
class SceneSnapshot:
    time: float  # simulated time [s]
    ego: ActorSnapshot
    actors: tuple[ActorSnapshot, ...]  # everything but the ego: vehicles, cyclists, pedestrians, obstacles
    light_states: tuple[LightState, ...]  # one per Town.approaches entry (GREEN for stop-sign approaches)
    route: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (N, 2) dense route centre line [m]
