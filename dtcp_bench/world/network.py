"""The town's road network: highway-env's RoadNetwork with an upstream bug fixed.

Upstream ``RoadNetwork.position_heading_along_route`` (1.12.1, unchanged in 1.12.2) guesses the lane id of a
route entry whose id is ``None`` by checking the lane count of the vehicle's *current* road, then indexes the
*target* road with it: when the current road has more lanes than the next one (a 2-lane ring leading to a
1-lane exit) it raises IndexError. The fix checks the target road (probe gotcha 4, introduced upstream by
PR #503).
"""

from __future__ import annotations

import numpy as np
from highway_env.road.road import LaneIndex, RoadNetwork, Route

from dtcp_bench.world.fast import FastNetworkMixin


class TownNetwork(FastNetworkMixin, RoadNetwork):
    """A town's lanes. ``fast_paths`` (from FastNetworkMixin) switches the vectorised closest-lane search."""

    def position_heading_along_route(
        self,
        route: Route,
        longitudinal: float,
        lateral: float,
        current_lane_index: LaneIndex,
    ) -> tuple[np.ndarray, float]:
        def head_with_id(route_: Route) -> LaneIndex:
            _from, _to, _id = route_[0]
            if _id is None:
                n_target = len(self.graph[_from][_to])
                _id = current_lane_index[2] if current_lane_index[2] < n_target else n_target - 1
            return _from, _to, _id

        lane_index = head_with_id(route)
        while len(route) > 1 and longitudinal > self.get_lane(lane_index).length:
            longitudinal -= self.get_lane(lane_index).length
            route = route[1:]
            lane_index = head_with_id(route)
        lane = self.get_lane(lane_index)
        return lane.position(longitudinal, lateral), lane.heading_at(longitudinal)
