"""The camera-like image sensor: an ego-centred, heading-aligned top-down RGB image with exact semantic and
instance maps.

Each frame gathers the town's pre-rendered static layers under a rotated pixel grid (nearest neighbour), then
paints the dynamic world (traffic-light states, actors) into RGB, semantic and instance maps with the same
exact rasteriser, so the masks are ground truth to the pixel. The weather changes only the RGB.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from dtcp_bench.sensors.raster import (
    STATIC_PIXELS_PER_METRE,
    EgoGrid,
    convex_cover,
    light_box_square,
    pack_rgbs,
    static_layers,
    stop_line_quad,
    topmost,
)
from dtcp_bench.sensors.weather import WeatherEffects
from dtcp_bench.types import ActorKind, JunctionKind, LightState, SemanticClass, Weather
from dtcp_bench.world.scene import ActorSnapshot, SceneSnapshot
from dtcp_bench.world.town import Town

LIGHT_INSTANCE_BASE = 100000  # instance id of approach k's light is LIGHT_INSTANCE_BASE + k

ACTOR_CLASS: dict[ActorKind, SemanticClass] = {
    ActorKind.EGO: SemanticClass.EGO,
    ActorKind.VEHICLE: SemanticClass.VEHICLE,
    ActorKind.CYCLIST: SemanticClass.CYCLIST,
    ActorKind.PEDESTRIAN: SemanticClass.PEDESTRIAN,
    ActorKind.OBSTACLE: SemanticClass.OBSTACLE,
}
LIGHT_CLASS: dict[LightState, SemanticClass] = {
    LightState.RED: SemanticClass.LIGHT_RED,
    LightState.YELLOW: SemanticClass.LIGHT_YELLOW,
    LightState.GREEN: SemanticClass.LIGHT_GREEN,
}
LIGHT_RGB: dict[LightState, tuple[int, int, int]] = {
    LightState.RED: (235, 35, 35),
    LightState.YELLOW: (245, 205, 30),
    LightState.GREEN: (40, 215, 70),
}
EGO_RGB = (50, 200, 0)  # highway-env's ego green
VEHICLE_RGB = ((30, 90, 200), (200, 200, 210), (150, 30, 40), (25, 25, 30), (90, 140, 190), (210, 170, 60))
KIND_RGB: dict[ActorKind, tuple[int, int, int]] = {
    ActorKind.CYCLIST: (240, 130, 20),
    ActorKind.PEDESTRIAN: (220, 60, 170),
    ActorKind.OBSTACLE: (130, 85, 45),
}


@dataclass(frozen=True)
class CameraConfig:
    width: int = 128  # [px]
    height: int = 128  # [px]
    pixels_per_metre: float = 3.0  # [px/m]
    ego_row_fraction: float = 0.8  # [-] ego's row from the top, as a fraction of the height (looks forward)
    light_line_width: float = 0.6  # [m] of the stop line painted in the light's colour
    light_box_size: float = 1.2  # [m] side of the signal head drawn on the kerb
    static_pixels_per_metre: float = STATIC_PIXELS_PER_METRE  # [px/m] of the pre-rendered town


ACTOR_REACH = 15.0  # [m] farthest polygon corner from an actor's position that is never culled
WINDOW_MARGIN = 20.0  # [m] the local static window reaches this far beyond the view, and is cut again after
# the ego has moved this far


class CameraFrame(NamedTuple):
    rgb: np.ndarray  # (H, W, 3) uint8
    semantic: np.ndarray  # (H, W) uint8 SemanticClass
    instance: np.ndarray  # (H, W) int32: actor id, LIGHT_INSTANCE_BASE + approach index, 0 for none


def actor_rgb(actor: ActorSnapshot) -> tuple[int, int, int]:
    if actor.kind == ActorKind.EGO:
        return EGO_RGB
    if actor.kind == ActorKind.VEHICLE:
        return VEHICLE_RGB[actor.id % len(VEHICLE_RGB)]
    return KIND_RGB[actor.kind]


def split_rgb(rgba: np.ndarray) -> np.ndarray:
    """Contiguous (H, W, 3) copy of the colour bytes of an (H, W, 4) image (channel by channel: 3x faster)."""
    rgb = np.empty((*rgba.shape[:2], 3), dtype=np.uint8)
    for c in range(3):
        rgb[..., c] = rgba[..., c]
    return rgb


class Camera:
    """Renders camera frames of one town; build once per town, the static layers are cached per town."""

    def __init__(self, town: Town, config: CameraConfig | None = None) -> None:
        self.town = town
        self.config = config or CameraConfig()
        c = self.config
        self.grid = EgoGrid(c.width, c.height, c.pixels_per_metre, c.ego_row_fraction)
        self.layers = static_layers(town, c.static_pixels_per_metre)
        self._packed = self.layers.packed
        self._window: tuple | None = None  # (centre, row0, col0, width, cells) of the local static copy
        self._light_values = {st: int(pack_rgbs([LIGHT_RGB[st]], [LIGHT_CLASS[st]])[0]) for st in LightState}
        self._actor_values: dict[tuple[ActorKind, int], int] = {}
        self.weather = WeatherEffects(self.grid.forward_m, self.grid.right_m)
        self._signalised = [k for k, a in enumerate(town.approaches) if a.kind == JunctionKind.SIGNALISED]
        shapes = [
            np.stack(
                [stop_line_quad(town, k, c.light_line_width), light_box_square(town, k, c.light_box_size)]
            )
            for k in self._signalised
        ]
        self._light_shapes = np.array(shapes).reshape(-1, 2, 4, 2)  # (lights, line/box, corners, xy) world
        self._light_centres = self._light_shapes.reshape(-1, 8, 2).mean(axis=1).reshape(-1, 2)
        reach = float(np.ptp(self._light_shapes.reshape(-1, 8, 2), axis=1).max()) if shapes else 0.0
        self._view_radius2 = (self.grid.max_distance_m() + reach) ** 2  # cull lights beyond this [m²]
        self._actor_radius2 = (self.grid.max_distance_m() + ACTOR_REACH) ** 2  # [m²]

    @property
    def ego_pixel(self) -> tuple[float, float]:
        """Continuous image coordinates (x=col, y=row) of the ego's reference point."""
        return self.grid.ego_px

    def world_to_image(self, points: np.ndarray, ego: ActorSnapshot) -> np.ndarray:
        return self.grid.world_to_image(points, ego.position, ego.heading)

    def render(
        self, scene: SceneSnapshot, weather: Weather | str = Weather.CLEAR_NOON, rng_seed: int = 0
    ) -> CameraFrame:
        rgba, instance = self._render_packed(scene)
        rgb = self.weather.apply(split_rgb(rgba), Weather(weather), rng_seed)
        return CameraFrame(rgb, rgba[..., 3].copy(), instance)

    def render_clear(self, scene: SceneSnapshot) -> CameraFrame:
        """The frame before any weather (its semantic and instance maps are those of every weather)."""
        rgba, instance = self._render_packed(scene)
        return CameraFrame(split_rgb(rgba), rgba[..., 3].copy(), instance)

    def _static_window_gather(self, position: np.ndarray, heading: float) -> np.ndarray:
        """The static cells under every pixel, read from a local copy of the town raster around the ego.

        A whole town's packed raster is several MB; between two frames the simulation evicts it from the CPU
        caches, and 16k scattered reads then cost more than the rest of the frame. The window (the view
        radius plus WINDOW_MARGIN on every side) fits in cache and is cut again only when the ego has moved
        WINDOW_MARGIN metres. The cells read are exactly those of the full raster.
        """
        layers = self.layers
        row, col = self.grid.static_cells(layers, position, heading)
        ppm = layers.pixels_per_metre
        h, w = layers.shape
        win = self._window
        if win is None or max(abs(position[0] - win[0][0]), abs(position[1] - win[0][1])) > WINDOW_MARGIN:
            half = (self.grid.max_distance_m() + 2 * WINDOW_MARGIN) * ppm
            c = (float(position[0]) - layers.origin[0]) * ppm
            r = (float(position[1]) - layers.origin[1]) * ppm
            r0, r1 = max(int(r - half), 0), min(int(r + half) + 1, h)
            c0, c1 = max(int(c - half), 0), min(int(c + half) + 1, w)
            crop = np.ascontiguousarray(self._packed.reshape(h, w)[r0:r1, c0:c1]).ravel()
            win = self._window = ((float(position[0]), float(position[1])), r0, c0, c1 - c0, crop)
        _, r0, c0, width, crop = win
        row -= r0
        row *= width
        col -= c0
        row += col
        return crop[row].ravel()

    def _render_packed(self, scene: SceneSnapshot) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 4) uint8 ``R, G, B, semantic`` and (H, W) int32 instance ids of the clear-weather frame."""
        g = self.grid
        h, w = g.height, g.width
        ego = scene.ego
        packed = self._static_window_gather(ego.position, ego.heading)  # uint32 R,G,B,cls
        instance = np.zeros(h * w, dtype=np.int32)

        shapes: list[np.ndarray] = []
        values: list[int] = []
        ids: list[int] = []
        near = np.flatnonzero(((self._light_centres - ego.position) ** 2).sum(axis=1) < self._view_radius2)
        if len(near):
            lights = g.world_to_image(self._light_shapes[near], ego.position, ego.heading)  # (L, 2, 4, 2)
            for i in np.flatnonzero(g.visible(lights.reshape(len(lights), -1, 2))).tolist():
                k = self._signalised[near[i]]
                shapes.append(lights[i])
                values += [self._light_values[scene.light_states[k]]] * 2
                ids += [LIGHT_INSTANCE_BASE + k] * 2
        # the ego last, on top; actors beyond the image's far corner (plus a bus length) are culled early
        actors = [ego]
        if scene.actors:
            d2 = ((np.array([a.position for a in scene.actors]) - ego.position) ** 2).sum(axis=1)
            actors = [scene.actors[i] for i in np.flatnonzero(d2 < self._actor_radius2).tolist()] + actors
        shapes.append(
            g.world_to_image(
                np.array([a.polygon for a in actors], dtype=np.float64), ego.position, ego.heading
            )
        )
        values += [self._actor_value(a) for a in actors]
        ids += [a.id for a in actors]
        if shapes:
            flat, which = convex_cover(np.concatenate(shapes), h, w)
            top = topmost(flat, which, h * w)
            flat, which = flat[top], which[top]
            packed[flat] = np.array(values, dtype=np.uint32)[which]
            instance[flat] = np.array(ids, dtype=np.int32)[which]
        return packed.view(np.uint8).reshape(h, w, 4), instance.reshape(h, w)

    def _actor_value(self, actor: ActorSnapshot) -> int:
        key = (actor.kind, actor.id)
        if key not in self._actor_values:
            self._actor_values[key] = int(pack_rgbs([actor_rgb(actor)], [ACTOR_CLASS[actor.kind]])[0])
        return self._actor_values[key]
