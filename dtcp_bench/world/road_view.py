"""What an actor may ask of the road it is on: the protocol :class:`~dtcp_bench.world.road.TownRoad`
implements, so that the actors never import the road module (which imports them)."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from dtcp_bench.types import EdgeKey
from dtcp_bench.world.town_model import Junction, Town
from dtcp_bench.world.traffic import TrafficControl


class CrossingPlanner(Protocol):
    """The road's pedestrian planner: where a walker goes next, and whether it may step onto a crosswalk."""

    def plan_next(self, ped: Any) -> None: ...

    def may_cross(self, ped: Any, cw_index: int) -> bool: ...


class ActorRoad(Protocol):
    """The town road as the actors see it: highway-env's road plus the town's rules of way."""

    town: Town
    traffic: TrafficControl
    time: float  # [s] simulated
    simulation_frequency: float  # [Hz]
    pedestrians: CrossingPlanner
    network: Any  # the town's TownNetwork (a highway-env RoadNetwork)
    np_random: np.random.RandomState
    vehicles: list[Any]
    allowed_lanes_cache: dict[tuple[str, str, str, str], frozenset[int] | None]
    fast_paths: bool  # the speed layer: the same answers, computed otherwise

    def neighbour_vehicles(self, vehicle: Any, lane_index: Any = None) -> tuple[Any, Any]: ...

    def leader(self, vehicle: Any, lane: Any, s_from: float) -> tuple[Any, float]: ...

    def lane_coordinates(self, lane: Any, position: Any) -> tuple[float, float]: ...

    def after_end(self, lane: Any, position: Any) -> tuple[bool, float, float]: ...

    def register_arrival(self, jid: str, vid: int) -> None: ...

    def unregister_arrival(self, jid: str, vid: int) -> None: ...

    def junction_may_enter(self, v: Any, junction: Junction, connector: EdgeKey) -> bool: ...

    def ring_clear(self, v: Any, entry: EdgeKey) -> bool: ...
