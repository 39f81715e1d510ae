"""What RouteDrive lets an expert know (``env.unwrapped.privileged()``): the BEV with its actor history,
the served stop signs, the ego's exact state, route, actors and light states, as a mixin of the env."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from dtcp_bench.world.env_events import StopServed
from dtcp_bench.world.env_observe import ObservationMixin
from dtcp_bench.world.scene import SceneSnapshot

if TYPE_CHECKING:
    from dtcp_bench.sensors.bev import Bev


class PrivilegedMixin(ObservationMixin):
    """The privileged state of :class:`~dtcp_bench.world.env.RouteDriveEnv`, on top of what a student sees."""

    _bev: Bev | None
    _history: list[SceneSnapshot]
    _stop_served: StopServed

    def bev(self, obstacles: bool = False) -> np.ndarray:
        """The BEV now, (C, H, W); with ``obstacles``, one more channel, last: the static obstacles alone."""
        from dtcp_bench.sensors.bev import Bev, BevConfig

        assert self.town is not None
        cfg = BevConfig(**self.config["bev"])
        if self._bev is None or self._bev.town is not self.town or self._bev.config != cfg:
            self._bev = Bev(self.town, cfg)
        scene = self.scene()
        history = self._history_for_bev(scene)
        return self._bev.render(scene, history, served_stops=self.served_stops(), obstacles=obstacles)

    def served_stops(self) -> frozenset[int]:
        """Approach indices of the stop signs the ego has come to a full stop at and not yet left (LB's
        RunningStopTest: stopped below 0.1 m/s within 20 m upstream of the line). The BEV stops drawing them,
        as Roach draws a stop sign only until it is served."""
        return self._stop_served.served()

    def _history_for_bev(self, scene: SceneSnapshot) -> list[SceneSnapshot]:
        if (
            not self._history or self._history[-1] is not scene
        ):  # once per step, however often bev() is called
            self._history.append(scene)
        keep = (self.config["bev"]["history"]) * self.config["bev"]["history_stride"] + 1
        self._history = self._history[-keep:]
        return list(self._history[:-1])  # Bev.render wants the past only, oldest first

    def privileged(self, bev: bool = True) -> dict[str, Any]:
        """Everything an expert may know: BEV (rendered only when asked; ``bev_obstacles`` is its optional
        obstacles channel, (H, W), drawn in the same pass), ego state, route, actors, lights."""
        assert self.route is not None and self.traffic is not None and self.town is not None
        ego = self.road.ego
        masks = self.bev(obstacles=True) if bev else None
        return {
            "bev": masks[:-1] if masks is not None else None,
            "bev_obstacles": masks[-1] if masks is not None else None,
            "ego": {
                "position": ego.position.copy(),
                "heading": float(ego.heading),
                "speed": float(ego.speed),
                "lane_index": ego.lane_index,
            },
            "route": self.route,
            "progress_index": int(self._progress_index),
            "scene": self.scene(),
            "command": self.command(),
            "target_point": self.target_point_world(),
            "light_states": self.traffic.light_states(self.road.time),
            "town": self.town,
            "time": float(self.road.time),
        }
