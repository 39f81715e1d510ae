"""The camera-like image sensor: an ego-centred, heading-aligned top-down RGB image with exact semantic and
instance maps.

Each frame gathers the town's pre-rendered static layers under a rotated pixel grid (nearest neighbour), then
paints the dynamic world (traffic-light states, actors) into RGB, semantic and instance maps with the same
exact rasteriser, so the masks are ground truth to the pixel. The weather changes only the RGB.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from dtcp_bench.sensors.kernels import gather_static
from dtcp_bench.sensors.raster import (
    STATIC_PIXELS_PER_METRE,
    EgoGrid,
    convex_cover,
    cover_tolerance,
    light_box_square,
    pack_rgbs,
    static_layers,
    stop_line_quad,
    topmost,
)
from dtcp_bench.sensors.weather import WeatherEffects
from dtcp_bench.types import (
    LIGHT_INSTANCE_BASE,
    LIGHT_LINE_INSTANCE_BASE,
    ActorKind,
    JunctionKind,
    LightState,
    SemanticClass,
    Weather,
)
from dtcp_bench.world.scene import ActorSnapshot, SceneSnapshot
from dtcp_bench.world.town_model import Town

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
LIGHT_REFRESH = 20.0  # [m] the ego moves this far before the lights that may come into view are listed again


class CameraFrame(NamedTuple):
    rgb: np.ndarray  # (H, W, 3) uint8
    semantic: np.ndarray  # (H, W) uint8 SemanticClass
    instance: np.ndarray  # (H, W) int32: actor id, light head / stop line id (types.LIGHT_*), 0 for none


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
    """Renders camera frames of one town; build once per town, the static layers are cached per town.

    A frame costs a fixed few dozen array operations, whatever is in view: the static cells under the
    rotated pixel grid (one compiled gather), the lights and other actors rasterised in one batched call, the
    ego's pixels (kept from the last frame while it has not moved in its own image), and the weather (one
    compiled pass that also splits off the semantic map, :mod:`dtcp_bench.sensors.kernels`). Inside the
    simulation loop the CPU caches are cold at every frame, so the number of passes over the frame, not the
    number of pixels drawn, sets the cost. Every output is bit for bit that of the straightforward numpy
    pipeline (``tests/unit/test_sensors.py`` keeps it as a reference).
    """

    def __init__(self, town: Town, config: CameraConfig | None = None) -> None:
        self.town = town
        self.config = config or CameraConfig()
        c = self.config
        self.grid = g = EgoGrid(c.width, c.height, c.pixels_per_metre, c.ego_row_fraction)
        self.layers = static_layers(town, c.static_pixels_per_metre)
        self._packed = self.layers.packed
        self._light_values = {st: int(pack_rgbs([LIGHT_RGB[st]], [LIGHT_CLASS[st]])[0]) for st in LightState}
        self._actor_values: dict[tuple[ActorKind, int], int] = {}
        self.weather = WeatherEffects(g.forward_m, g.right_m)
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
        self._view_radius2 = (g.max_distance_m() + reach) ** 2  # cull lights beyond this [m²]
        self._actor_radius2 = (g.max_distance_m() + ACTOR_REACH) ** 2  # [m²]
        self._nearby: tuple[float, float, list[tuple[int, float, float]]] | None = None  # lights near a point
        self._ego_cover: tuple[list[float], float, np.ndarray] | None = None  # see _ego_pixels

        # the static cell under pixel (i, j) is row0 + fwd_i sin + right_j cos, col0 + fwd_i cos - right_j sin
        # [cells], summed in float32 as EgoGrid.static_cells sums it
        ppm = self.layers.pixels_per_metre
        fwd, right = g.row_forward_m * ppm, g.col_right_m * ppm
        self._forward_cells = np.stack([fwd, fwd])  # (2, H)
        self._right_cells = np.stack([right, -right])  # (2, W)
        self._rotation: tuple[float, np.ndarray, np.ndarray] | None = None  # see _rotate
        self._cell0 = np.empty((2, 1))
        self._row_start = np.empty((2, g.height), dtype=np.float32)
        self._pixels = g.height * g.width
        self._reach_cells = g.max_distance_m() * ppm + 2.0  # farthest sample from the ego's cell [cells]

    @property
    def ego_pixel(self) -> tuple[float, float]:
        """Continuous image coordinates (x=col, y=row) of the ego's reference point."""
        return self.grid.ego_px

    def world_to_image(self, points: np.ndarray, ego: ActorSnapshot) -> np.ndarray:
        return self.grid.world_to_image(points, ego.position, ego.heading)

    def render(
        self, scene: SceneSnapshot, weather: Weather | str = Weather.CLEAR_NOON, rng_seed: int = 0
    ) -> CameraFrame:
        packed, instance = self._render_packed(scene)
        rgb, semantic = self.weather.apply(packed, weather, rng_seed)
        return CameraFrame(rgb, semantic, instance)

    def render_clear(self, scene: SceneSnapshot) -> CameraFrame:
        """The frame before any weather (its semantic and instance maps are those of every weather)."""
        packed, instance = self._render_packed(scene)
        rgba = packed.view(np.uint8).reshape(*packed.shape, 4)
        return CameraFrame(split_rgb(rgba), rgba[..., 3].copy(), instance)

    def _static_cells(self, position: np.ndarray, heading: float) -> np.ndarray:
        """(H*W,) uint32 packed static cells under every pixel: exactly those of ``EgoGrid.static_index``.

        When every sample lies inside the town raster (all but the frames at its edge), no clipping is
        needed and the cell is ``trunc(row) * width + trunc(col)`` of the same float32 coordinates, gathered
        in one compiled loop.
        """
        layers = self.layers
        ppm = layers.pixels_per_metre
        col0 = (float(position[0]) - layers.origin[0]) * ppm
        row0 = (float(position[1]) - layers.origin[1]) * ppm
        h, w = layers.shape
        reach = self._reach_cells
        if not (reach <= row0 <= h - 1 - reach and reach <= col0 <= w - 1 - reach):
            return self._packed.take(self.grid.static_index(layers, position, heading).ravel())
        rotation = self._rotation
        if rotation is None or heading != rotation[0]:
            rotation = self._rotation = self._rotate(heading)
        _, along, across = rotation
        cell0 = self._cell0
        cell0[0, 0] = row0
        cell0[1, 0] = col0
        start = self._row_start
        np.add(along, cell0, out=start, casting="unsafe")  # (row0 + fwd sin, col0 + fwd cos) as float32
        out = np.empty(self._pixels, dtype=np.uint32)
        gather_static(self._packed, start, across, w, out)  # trunc(row) * w + trunc(col), gathered
        return out

    def _rotate(self, heading: float) -> tuple[float, np.ndarray, np.ndarray]:
        """The heading's terms of the static cells: ``(fwd sin, fwd cos)`` per row, float64, and the float32
        ``(right cos, -right sin)`` per column (kept while the heading stays the same, as on a straight)."""
        c, s = math.cos(heading), math.sin(heading)
        trig = np.array([[s], [c]])
        return heading, self._forward_cells * trig, (self._right_cells * trig[::-1]).astype(np.float32)

    def _render_packed(self, scene: SceneSnapshot) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) uint32 packed pixels (bytes ``R, G, B, semantic``) and (H, W) int32 instance ids of the
        clear-weather frame."""
        g = self.grid
        h, w = g.height, g.width
        ego = scene.ego
        position = ego.position
        packed = self._static_cells(position, ego.heading)  # uint32 R,G,B,cls
        instance = np.zeros(h * w, dtype=np.int32)

        # polygons in painting order: lights (stop line, then head), the other actors; the ego goes on top
        worlds: list[np.ndarray] = []
        values: list[int] = []
        ids: list[int] = []
        near = self._lights_near(float(position[0]), float(position[1]))
        if near:
            worlds.append(self._light_shapes[near].reshape(-1, 4, 2))
            for i in near:
                k = self._signalised[i]
                values += [self._light_values[scene.light_states[k]]] * 2
                ids += [LIGHT_LINE_INSTANCE_BASE + k, LIGHT_INSTANCE_BASE + k]  # stop line, head
        actors = scene.actors
        if actors:
            d2 = ((np.array([a.position for a in actors]) - position) ** 2).sum(axis=1)
            keep = np.flatnonzero(d2 < self._actor_radius2).tolist()
            if keep:
                drawn = [actors[i] for i in keep]
                worlds.append(np.array([a.polygon for a in drawn], dtype=np.float64))
                values += [self._actor_value(a) for a in drawn]
                ids += [a.id for a in drawn]
        if worlds:
            world = worlds[0] if len(worlds) == 1 else np.concatenate(worlds)
            flat, which = convex_cover(g.world_to_image(world, position, ego.heading), h, w)
            if len(values) == 1:
                packed[flat] = values[0]
                instance[flat] = ids[0]
            elif len(flat):
                top = topmost(flat, which, h * w)
                flat, which = flat[top], which[top]
                packed[flat] = np.array(values, dtype=np.uint32)[which]
                instance[flat] = np.array(ids, dtype=np.int32)[which]
        flat = self._ego_pixels(ego)  # last: the ego's pixels are its own, as topmost would give them
        packed[flat] = self._actor_value(ego)
        instance[flat] = ego.id
        return packed.reshape(h, w), instance.reshape(h, w)

    def _ego_pixels(self, ego: ActorSnapshot) -> np.ndarray:
        """The flat pixels of the ego's polygon, exactly ``convex_cover`` of its image corners.

        The ego is fixed in its own camera up to rounding, so its pixels are kept while its corners stay
        within the :func:`cover_tolerance` of those they were rasterised from (the same pixels, provably).
        """
        corners = self._image_corners(ego.polygon, ego)
        cached = self._ego_cover
        if cached is not None and len(cached[0]) == len(corners):
            reference, tolerance, flat = cached
            if max(abs(a - b) for a, b in zip(corners, reference, strict=True)) <= tolerance:
                return flat
        g = self.grid
        polygon = np.array(corners, dtype=np.float64).reshape(-1, 2)
        flat = convex_cover(polygon[None], g.height, g.width)[0]
        flat.flags.writeable = False
        self._ego_cover = (corners, cover_tolerance(polygon, g.height, g.width), flat)
        return flat

    def _image_corners(self, polygon: np.ndarray, ego: ActorSnapshot) -> list[float]:
        """World corners in the ego's image, flat ``[x0, y0, x1, y1, ...]`` in plain floats: the same
        arithmetic, rounding for rounding, as :meth:`EgoGrid.world_to_image`."""
        g = self.grid
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        ex, ey = np.asarray(ego.position, dtype=np.float64).tolist()
        ppm = g.ppm
        x0, y0 = g.ego_px
        corners: list[float] = []
        for px, py in np.asarray(polygon, dtype=np.float64).tolist():
            rx, ry = px - ex, py - ey
            corners += ((rx * -s + ry * c) * ppm + x0, (rx * c + ry * s) * -ppm + y0)
        return corners

    def _lights_near(self, x: float, y: float) -> list[int]:
        """Indices of the signalised lights within the view radius (their centres), ascending.

        The candidates within reach of a point are listed again only when the ego has moved LIGHT_REFRESH
        metres, so most frames test a handful of lights in plain Python, with the same arithmetic as a
        numpy ``((centre - position) ** 2).sum()``.
        """
        nearby = self._nearby
        if nearby is None or max(abs(x - nearby[0]), abs(y - nearby[1])) > LIGHT_REFRESH:
            reach2 = (math.sqrt(self._view_radius2) + LIGHT_REFRESH * math.sqrt(2.0) + 1.0) ** 2
            d2 = ((self._light_centres - (x, y)) ** 2).sum(axis=1)
            listed = [(i, float(cx), float(cy)) for i, (cx, cy) in enumerate(self._light_centres.tolist())]
            nearby = self._nearby = (x, y, [listed[i] for i in np.flatnonzero(d2 < reach2).tolist()])
        radius2 = self._view_radius2
        return [i for i, cx, cy in nearby[2] if (cx - x) * (cx - x) + (cy - y) * (cy - y) < radius2]

    def _actor_value(self, actor: ActorSnapshot) -> int:
        key = (actor.kind, actor.id)
        if key not in self._actor_values:
            self._actor_values[key] = int(pack_rgbs([actor_rgb(actor)], [ACTOR_CLASS[actor.kind]])[0])
        return self._actor_values[key]
