"""The privileged bird's-eye view of the RL expert (after Roach): ego-centred, heading-aligned binary masks.

Static channels (road, lane markings) are gathered from the town's pre-rendered layers under a rotated,
2x super-sampled pixel grid (a BEV pixel is set if any of its samples is); dynamic channels (route, actors
over a short history, light states, stop lines) are rasterised exactly, in one batched call per frame.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np

from dtcp_bench.sensors.raster import (
    FLAG_LANE_MARKING,
    FLAG_ROAD,
    STATIC_PIXELS_PER_METRE,
    EgoGrid,
    convex_cover,
    static_layers,
    stop_line_quad,
)
from dtcp_bench.types import ActorKind, JunctionKind, LightState
from dtcp_bench.world.scene import SceneSnapshot
from dtcp_bench.world.town_model import Town

ON = 255  # value of a set mask pixel
VEHICLE_KINDS = (ActorKind.VEHICLE, ActorKind.CYCLIST, ActorKind.OBSTACLE)
# The optional extra channel (``Bev.render(obstacles=True)``, last): static obstacles alone, at the current
# frame. The vehicle channels draw them as well, like a car, and so does Roach; but the rule-based expert
# passes a static obstacle and queues behind a stopped car, two boxes that are the same in those channels.
OBSTACLES_CHANNEL = "obstacles"
LIGHT_CHANNEL = {
    LightState.RED: "lights_red",
    LightState.YELLOW: "lights_yellow",
    LightState.GREEN: "lights_green",
}


@dataclass(frozen=True)
class BevConfig:
    size: int = 64  # [px] width and height
    pixels_per_metre: float = 2.0  # [px/m]
    ego_row_fraction: float = 0.75  # [-] ego's row from the top, as a fraction of the size
    history: int = 4  # frames of actors in each vehicles/pedestrians group, the current one included
    history_stride: int = 5  # [steps] between two history frames
    supersample: int = 2  # static-map samples per BEV pixel side
    stop_line_width: float = 1.5  # [m] of light and stop-sign lines (wide enough to survive 2 px/m)
    static_pixels_per_metre: float = STATIC_PIXELS_PER_METRE  # [px/m] of the pre-rendered town

    @property
    def history_steps(self) -> tuple[int, ...]:
        """Steps back in time of the history frames, oldest first (the current frame is 0)."""
        return tuple(k * self.history_stride for k in range(self.history - 1, -1, -1))


def bev_channels(config: BevConfig, obstacles: bool = False) -> tuple[str, ...]:
    """Channel names: road, route, lane_markings, vehicles_t-N..t0, pedestrians_t-N..t0, lights_*, stops;
    then ``obstacles`` when asked for."""
    steps = config.history_steps
    extra = (OBSTACLES_CHANNEL,) if obstacles else ()
    return (
        "road",
        "route",
        "lane_markings",
        *(f"vehicles_t-{k}" if k else "vehicles_t0" for k in steps),
        *(f"pedestrians_t-{k}" if k else "pedestrians_t0" for k in steps),
        "lights_red",
        "lights_yellow",
        "lights_green",
        "stop_signs",
        *extra,
    )


class Bev:
    """Renders BEV tensors of one town; build once per town."""

    def __init__(self, town: Town, config: BevConfig | None = None) -> None:
        self.town = town
        self.config = config or BevConfig()
        c = self.config
        self.grid = EgoGrid(c.size, c.size, c.pixels_per_metre, c.ego_row_fraction, supersample=c.supersample)
        self.layers = static_layers(town, c.static_pixels_per_metre)
        self._flags = self.layers.flags.ravel()
        self._view_radius = self.grid.max_distance_m()  # [m] shapes farther than this are culled
        self.channels = bev_channels(c)
        self.channel_index = {name: k for k, name in enumerate(self.channels)}
        self._index = self.channel_index
        self._signalised = [k for k, a in enumerate(town.approaches) if a.kind == JunctionKind.SIGNALISED]
        self._stops = [k for k, a in enumerate(town.approaches) if a.kind == JunctionKind.STOP]
        width = c.stop_line_width
        self._light_quads = np.array([stop_line_quad(town, k, width) for k in self._signalised]).reshape(
            -1, 4, 2
        )
        self._stop_quads = np.array([stop_line_quad(town, k, width) for k in self._stops]).reshape(-1, 4, 2)

    def history_frames(self, scene: SceneSnapshot, history: Sequence[SceneSnapshot]) -> list[SceneSnapshot]:
        """The snapshot of each history step, oldest first; missing past frames repeat the oldest one known.

        ``history`` holds past snapshots, oldest first, the last being the step before ``scene``.
        """
        frames = []
        for k in self.config.history_steps:
            if k == 0:
                frames.append(scene)
            elif history:
                frames.append(history[max(len(history) - k, 0)])
            else:
                frames.append(scene)
        return frames

    def render(
        self,
        scene: SceneSnapshot,
        history: Sequence[SceneSnapshot] = (),
        served_stops: Collection[int] = (),
        obstacles: bool = False,
    ) -> np.ndarray:
        """(C, H, W) uint8 in {0, 255}, channels in the order of :attr:`channels`.

        ``served_stops``: approach indices of stop signs the ego has already served; their lines are not
        drawn (Roach draws a stop sign only until it is served, so a stopped ego can tell when to go).
        ``obstacles``: one more channel, last (:data:`OBSTACLES_CHANNEL`); the others are unchanged.
        """
        c, g = self.config, self.grid
        n = c.size
        ego = scene.ego
        out = np.zeros((len(self.channels) + int(obstacles), n * n), dtype=np.uint8)

        k = c.supersample
        flags = self._flags[g.static_index(self.layers, ego.position, ego.heading)].reshape(n, k, n, k)
        merged = np.zeros((n, n), dtype=np.uint8)
        for i in range(k):  # OR over the k x k samples of each pixel (ufunc.reduce is 10x slower here)
            for j in range(k):
                merged |= flags[:, i, :, j]
        flags = merged.ravel()
        out[self._index["road"]] = (flags & FLAG_ROAD).astype(bool) * np.uint8(ON)
        out[self._index["lane_markings"]] = (flags & FLAG_LANE_MARKING).astype(bool) * np.uint8(ON)

        shapes: list[np.ndarray] = []  # world quads (M, 4, 2)
        channel: list[np.ndarray] = []  # (M,) channel of each quad
        route = np.asarray(scene.route, dtype=np.float64)
        if len(route) >= 2:
            quads = segment_quads(route, self.town.lane_width / 2)
            shapes.append(quads)
            channel.append(np.full(len(quads), self._index["route"]))
        polygons: list[np.ndarray] = []
        groups: list[int] = []
        for frame, step in zip(self.history_frames(scene, history), c.history_steps, strict=True):
            suffix = f"t-{step}" if step else "t0"
            vehicles, pedestrians = self._index[f"vehicles_{suffix}"], self._index[f"pedestrians_{suffix}"]
            for actor in frame.actors:
                if actor.kind in VEHICLE_KINDS:
                    polygons.append(actor.polygon)
                    groups.append(vehicles)
                elif actor.kind == ActorKind.PEDESTRIAN:
                    polygons.append(actor.polygon)
                    groups.append(pedestrians)
        if obstacles:
            obstacle_channel = len(self.channels)
            for actor in scene.actors:
                if actor.kind == ActorKind.OBSTACLE:
                    polygons.append(actor.polygon)
                    groups.append(obstacle_channel)
        if polygons:
            shapes.append(np.array(polygons, dtype=np.float64))
            channel.append(np.array(groups))
        if len(self._light_quads):
            shapes.append(self._light_quads)
            states = [LightState(scene.light_states[k]) for k in self._signalised]
            channel.append(np.array([self._index[LIGHT_CHANNEL[s]] for s in states]))
        stop_quads = self._stop_quads
        if served_stops:
            stop_quads = stop_quads[[k not in served_stops for k in self._stops]]
        if len(stop_quads):
            shapes.append(stop_quads)
            channel.append(np.full(len(stop_quads), self._index["stop_signs"]))

        if shapes:
            world = np.concatenate(shapes)
            centre = world.mean(axis=1)
            reach = np.sqrt(((world - centre[:, None]) ** 2).sum(axis=2).max(axis=1))
            near = np.flatnonzero(np.hypot(*(centre - ego.position).T) - reach < self._view_radius)
            quads = g.world_to_image(world[near], ego.position, ego.heading)
            seen = g.visible(quads)
            flat, which = convex_cover(quads[seen], n, n)
            out[np.concatenate(channel)[near][seen][which], flat] = ON
        return out.reshape(len(out), n, n)


def segment_quads(points: np.ndarray, half_width: float) -> np.ndarray:
    """(N-1, 4, 2) rectangles around consecutive polyline points (flat ends: dense routes leave no gaps)."""
    a, b = points[:-1], points[1:]
    d = b - a
    length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / length * half_width
    quads = np.stack([a + normal, b + normal, b - normal, a - normal], axis=1)
    return quads[length[:, 0] > 1e-9]
