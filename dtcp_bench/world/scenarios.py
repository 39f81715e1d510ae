"""Scenarios attached to routes, after the CARLA leaderboard's NHTSA-style set.

A scenario is placed at ``at`` metres along the route and becomes active when the ego is within
``trigger_distance`` metres before that point. Everything a scenario spawns is drawn from the episode seed.

- obstacle_in_lane (leaderboard Scenario 1): a static obstacle, e.g. a broken-down car, protrudes into the
  ego's lane at ``at``.
- pedestrian_occluded (Scenario 3): a walker hidden behind a parked van steps out across the ego's lane.
- cyclist_after_turn (Scenario 4): after the ego's turn at the first junction past ``at``, a cyclist crosses
  the road the ego turned into.
- red_light_runner (Scenario 7): at the first signalised junction past ``at`` a car crosses on red.
- unprotected_left_turn (Scenario 8): a platoon of oncoming cars meets the ego's left turn after ``at``.
- lead_vehicle_brake (Scenario 2): a car ahead of the ego brakes hard at ``at``.
- cut_in (Leaderboard 2.x): a car from the adjacent lane cuts in just ahead of the ego near ``at``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field


class _Scenario(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    at: float = Field(ge=0)  # [m] along the route
    trigger_distance: float = Field(25.0, gt=0)  # [m] before ``at`` where the scenario starts


class ObstacleInLane(_Scenario):
    kind: Literal["obstacle_in_lane"]
    length: float = Field(4.5, gt=0)  # [m]
    width: float = Field(1.9, gt=0)  # [m]
    # [m] of its centre right of the lane centre: half on the kerb, 1.1 m into the lane
    lateral: float = Field(1.6)


class PedestrianOccluded(_Scenario):
    kind: Literal["pedestrian_occluded"]
    side: Literal["left", "right"] = "right"
    speed: float = Field(1.8, gt=0)  # [m/s] walking speed when crossing
    trigger_distance: float = Field(18.0, gt=0)
    # [s] ... or this long before the ego would reach ``at`` at its current speed, whichever is farther: a
    # fixed distance is unavoidable at 60 km/h and trivial at 20 km/h
    trigger_time: float = Field(2.5, gt=0)
    occluder: bool = True  # a parked van on the kerb hides the walker


class CyclistAfterTurn(_Scenario):
    kind: Literal["cyclist_after_turn"]
    speed: float = Field(4.0, gt=0)  # [m/s]
    # [m] before its waiting point, 8 m past the turn: the leaderboard's 13 m + one lane width
    trigger_distance: float = Field(16.5, gt=0)
    trigger_time: float = Field(2.5, gt=0)  # [s] as for pedestrian_occluded


class RedLightRunner(_Scenario):
    kind: Literal["red_light_runner"]
    speed: float = Field(11.0, gt=0)  # [m/s] the runner's speed
    trigger_distance: float = Field(35.0, gt=0)


class UnprotectedLeftTurn(_Scenario):
    kind: Literal["unprotected_left_turn"]
    vehicles: int = Field(3, ge=1, le=8)  # oncoming platoon size
    gap: float = Field(18.0, gt=5)  # [m] between oncoming cars
    trigger_distance: float = Field(60.0, gt=0)


class LeadVehicleBrake(_Scenario):
    kind: Literal["lead_vehicle_brake"]
    deceleration: float = Field(6.0, gt=0)  # [m/s²]
    spawn_ahead: float = Field(25.0, gt=5)  # [m] ahead of the ego when triggered
    trigger_distance: float = Field(80.0, gt=0)


class CutIn(_Scenario):
    kind: Literal["cut_in"]
    speed_margin: float = Field(2.0, ge=0)  # [m/s] faster than the ego when it cuts in
    trigger_distance: float = Field(40.0, gt=0)


ScenarioSpec = Annotated[
    ObstacleInLane
    | PedestrianOccluded
    | CyclistAfterTurn
    | RedLightRunner
    | UnprotectedLeftTurn
    | LeadVehicleBrake
    | CutIn,
    Field(discriminator="kind"),
]

SCENARIO_KINDS: dict[str, type[_Scenario]] = {
    "obstacle_in_lane": ObstacleInLane,
    "pedestrian_occluded": PedestrianOccluded,
    "cyclist_after_turn": CyclistAfterTurn,
    "red_light_runner": RedLightRunner,
    "unprotected_left_turn": UnprotectedLeftTurn,
    "lead_vehicle_brake": LeadVehicleBrake,
    "cut_in": CutIn,
}
