"""Exact little rasterisers (convex polygons, thick polylines, discs) and the town's pre-rendered layers.

Pixel convention everywhere: an image point is ``(x, y) = (column, row)`` in pixel units, and pixel
``(row, col)`` covers ``[col, col + 1) x [row, row + 1)``; a shape covers a pixel exactly when the pixel's
centre ``(col + 0.5, row + 0.5)`` lies inside it (boundary included). The camera, the BEV and the static map
all paint with these functions, so every layer of a frame is aligned to the pixel.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from dtcp_bench.types import JunctionKind, SemanticClass
from dtcp_bench.world.town import Town

STATIC_PIXELS_PER_METRE = 4.0  # [px/m] resolution of the pre-rendered town
CURVE_SAMPLE_STEP = 0.5  # [m] between samples of a curved lane's centre line
MARKING_WIDTH = 0.4  # [m] lane lines (wider than real paint so they survive 3 px/m sampling)
STOP_LINE_WIDTH = 0.5  # [m]
DASH_LENGTH = 3.0  # [m] of a dashed lane separator (highway-env's STRIPE_LENGTH)
DASH_PERIOD = 4.33 + 3.0  # [m] dash plus gap (highway-env's STRIPE_SPACING + STRIPE_LENGTH)
ZEBRA_STRIPE = 0.5  # [m] width of a crosswalk stripe
ZEBRA_PERIOD = 1.0  # [m] stripe plus gap

# Palette (RGB) of the clear-weather camera image.
GRASS = (70, 112, 54)
ASPHALT = (74, 74, 78)
SIDEWALK_GREY = (156, 150, 140)
LINE_WHITE = (236, 236, 236)
CENTRE_YELLOW = (232, 190, 40)

# Bits of StaticLayers.flags, what the BEV reads.
FLAG_ROAD = 1  # drivable: asphalt, markings, crosswalks, stop lines
FLAG_LANE_MARKING = 2  # lane lines only (not stop lines, not zebra stripes)


class Footprint(NamedTuple):
    """The pixels a shape covers: a bounding box of the target image and a boolean mask inside it."""

    rows: slice
    cols: slice
    mask: np.ndarray  # (rows, cols) bool


def _bbox(lo: np.ndarray, hi: np.ndarray, height: int, width: int) -> tuple[slice, slice] | None:
    """Pixels whose centres can lie in the box ``[lo, hi]`` (pixel units), clipped to the image."""
    c0 = max(math.ceil(lo[0] - 0.5), 0)
    c1 = min(math.floor(hi[0] - 0.5), width - 1)
    r0 = max(math.ceil(lo[1] - 0.5), 0)
    r1 = min(math.floor(hi[1] - 0.5), height - 1)
    if c1 < c0 or r1 < r0:
        return None
    return slice(r0, r1 + 1), slice(c0, c1 + 1)


def _centres(rows: slice, cols: slice) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates of a box, broadcastable: x (1, W), y (H, 1)."""
    xs = np.arange(cols.start, cols.stop, dtype=np.float64)[None, :] + 0.5
    ys = np.arange(rows.start, rows.stop, dtype=np.float64)[:, None] + 0.5
    return xs, ys


def convex_footprint(polygon: np.ndarray, height: int, width: int) -> Footprint | None:
    """Pixels whose centres lie inside a convex polygon ``(N, 2)`` of either winding (None if none do)."""
    poly = np.asarray(polygon, dtype=np.float64)
    box = _bbox(poly.min(axis=0), poly.max(axis=0), height, width)
    a, b, c, has_area = _edge_functions(poly[None])
    if box is None or not has_area[0]:
        return None
    xs, ys = _centres(*box)
    mask = np.ones((box[0].stop - box[0].start, box[1].stop - box[1].start), dtype=bool)
    for k in range(len(poly)):
        mask &= a[0, k] * xs + (b[0, k] * ys + c[0, k]) >= 0.0
    return Footprint(box[0], box[1], mask)


def disc_footprint(centre: np.ndarray, radius: float, height: int, width: int) -> Footprint | None:
    c = np.asarray(centre, dtype=np.float64)
    box = _bbox(c - radius, c + radius, height, width)
    if box is None:
        return None
    xs, ys = _centres(*box)
    return Footprint(box[0], box[1], (xs - c[0]) ** 2 + (ys - c[1]) ** 2 <= radius * radius)


def polyline_footprint(points: np.ndarray, half_width: float, height: int, width: int) -> Footprint | None:
    """A thick polyline: the union of one quad per segment (flat ends) and round joins at inner vertices."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return None
    box = _bbox(pts.min(axis=0) - half_width, pts.max(axis=0) + half_width, height, width)
    if box is None:
        return None
    xs, ys = _centres(*box)
    mask = np.zeros((box[0].stop - box[0].start, box[1].stop - box[1].start), dtype=bool)
    hw2 = half_width * half_width
    for a, b in itertools.pairwise(pts):
        d = b - a
        length2 = float(d @ d)
        if length2 == 0.0:
            continue
        rx, ry = xs - a[0], ys - a[1]
        t = (rx * d[0] + ry * d[1]) / length2  # along the segment, 0..1
        cross = rx * d[1] - ry * d[0]  # perpendicular distance times |d|
        mask |= (t >= 0.0) & (t <= 1.0) & (cross * cross <= hw2 * length2)
    for p in pts[1:-1]:
        mask |= (xs - p[0]) ** 2 + (ys - p[1]) ** 2 <= hw2
    return Footprint(box[0], box[1], mask)


def _edge_functions(polys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per edge a -> b of convex polygons ``(N, K, 2)``, the coefficients of ``e(p) = A x + B y + C``, which
    is >= 0 exactly on the inner side of the edge (either winding), and whether each polygon has any area."""
    nxt = polys[:, (np.arange(polys.shape[1]) + 1) % polys.shape[1]]
    area2 = (polys[..., 0] * nxt[..., 1] - nxt[..., 0] * polys[..., 1]).sum(axis=1)
    sign = np.where(area2 > 0, 1.0, -1.0)[:, None]
    ex, ey = (nxt[..., 0] - polys[..., 0]) * sign, (nxt[..., 1] - polys[..., 1]) * sign
    # (b - a) x (p - a) = ex (y - ay) - ey (x - ax)
    return -ey, ex, ey * polys[..., 0] - ex * polys[..., 1], area2 != 0.0


def convex_cover(polygons: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """All pixels covered by a batch of convex polygons ``(N, K, 2)``, vectorised: ``(flat, which)``.

    ``flat`` are ``row * width + col`` indices of covered pixels and ``which`` the polygon covering each (the
    same rule as :func:`convex_footprint`, over one box size shared by the batch), so one call rasterises a
    frame's actors. ``which`` is ascending: see :func:`topmost` for painting overlaps in order.
    """
    empty = np.zeros(0, dtype=np.intp)
    polys = np.asarray(polygons, dtype=np.float64)
    if polys.ndim != 3 or len(polys) == 0:
        return empty, empty
    start = np.maximum(np.ceil(polys.min(axis=1) - 0.5), 0).astype(np.intp)  # (N, 2) first col, row
    span = np.minimum(np.floor(polys.max(axis=1) - 0.5), (width - 1, height - 1)).astype(np.intp) - start
    a, b, c, has_area = _edge_functions(polys)
    ok = (span.min(axis=1) >= 0) & has_area
    if not ok.any():
        return empty, empty
    bw, bh = (span[ok].max(axis=0) + 1).tolist()
    dx, dy = np.arange(bw), np.arange(bh)
    xs = start[:, 0, None] + dx + 0.5  # (N, bw) pixel-centre columns
    ys = start[:, 1, None] + dy + 0.5  # (N, bh)
    inside = (dx <= span[:, 0, None])[:, None, :] & ((dy <= span[:, 1, None]) & ok[:, None])[:, :, None]
    for k in range(polys.shape[1]):
        inside &= (a[:, k, None] * xs)[:, None, :] + (b[:, k, None] * ys + c[:, k, None])[:, :, None] >= 0.0
    lin = np.flatnonzero(inside)
    which, rem = np.divmod(lin, bh * bw)
    i, j = np.divmod(rem, bw)
    return (start[which, 1] + i) * width + start[which, 0] + j, which


def topmost(flat: np.ndarray, which: np.ndarray, size: int) -> np.ndarray:
    """Mask of the covered pixels that belong to the last shape covering them (exact over overlaps)."""
    owner = np.full(size, -1, dtype=np.intp)
    np.maximum.at(owner, flat, which)
    return owner[flat] == which


def paint(target: np.ndarray, footprint: Footprint | None, value: object) -> None:
    """Set the covered pixels of ``target`` (``(H, W)`` or ``(H, W, C)``) to ``value``."""
    if footprint is not None:
        target[footprint.rows, footprint.cols][footprint.mask] = value


def segment_quad(a: np.ndarray, b: np.ndarray, half_width: float) -> np.ndarray:
    """(4, 2) rectangle around the segment a-b (flat ends), in the points' own units."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    d = b - a
    n = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-12) * half_width
    return np.array([a + n, b + n, b - n, a - n])


def square(centre: np.ndarray, axis: np.ndarray, half_size: float) -> np.ndarray:
    """(4, 2) square of half-size ``half_size`` centred at ``centre`` with one side along ``axis``."""
    u = np.asarray(axis, dtype=np.float64)
    u = u / max(float(np.hypot(*u)), 1e-12) * half_size
    v = np.array([-u[1], u[0]])
    c = np.asarray(centre, dtype=np.float64)
    return np.array([c + u + v, c - u + v, c - u - v, c + u - v])


# ------------------------------------------------------------------------------------------------------------
# Town geometry in world units, shared by the static map, the camera and the BEV
# ------------------------------------------------------------------------------------------------------------


def lane_centre_line(lane: object) -> np.ndarray:
    """(N, 2) world samples of a lane's centre line: the two ends of a straight lane, else every 0.5 m."""
    return lane_offset_line(lane, 0.0)


def lane_offset_line(lane: object, lateral: float, s0: float = 0.0, s1: float | None = None) -> np.ndarray:
    from highway_env.road.lane import StraightLane

    length = float(lane.length)  # type: ignore[attr-defined]
    s1 = length if s1 is None else min(s1, length)
    if s1 <= s0:
        return np.zeros((0, 2))
    if isinstance(lane, StraightLane):
        ss = np.array([s0, s1])
    else:
        ss = np.linspace(s0, s1, max(2, math.ceil((s1 - s0) / CURVE_SAMPLE_STEP) + 1))
    return np.array([lane.position(float(s), lateral) for s in ss])  # type: ignore[attr-defined]


def stop_line_quad(town: Town, approach_index: int, width: float) -> np.ndarray:
    """(4, 2) world rectangle of an approach's stop line, across all its incoming lanes."""
    a, b = town.approaches[approach_index].stop_line
    return segment_quad(np.array(a), np.array(b), width / 2)


def light_box_square(town: Town, approach_index: int, size: float) -> np.ndarray:
    """(4, 2) world square of a signal head standing on the kerb beside the approach's stop line."""
    a, b = (np.array(p, dtype=np.float64) for p in town.approaches[approach_index].stop_line)
    outward = (b - a) / max(float(np.linalg.norm(b - a)), 1e-12)
    centre = b + outward * (size / 2 + 0.3)
    return square(centre, outward, size / 2)


# ------------------------------------------------------------------------------------------------------------
# Static layers
# ------------------------------------------------------------------------------------------------------------


def pack_rgbs(rgb: ArrayLike, semantic: ArrayLike) -> np.ndarray:
    """Colours ``(N, 3)`` and classes ``(N,)`` as the uint32 values of :attr:`StaticLayers.packed`."""
    rgba = np.concatenate(
        [np.asarray(rgb, np.uint8).reshape(-1, 3), np.asarray(semantic, np.uint8)[:, None]], 1
    )
    return np.ascontiguousarray(rgba).view(np.uint32).ravel()


@dataclass(frozen=True)
class StaticLayers:
    """The town's static appearance on a fixed world grid: pixel (0, 0)'s corner is at ``origin``."""

    town_name: str
    pixels_per_metre: float  # [px/m]
    origin: tuple[float, float]  # world (x, y) of the grid's top-left corner [m]
    rgb: np.ndarray  # (H, W, 3) uint8 clear-weather colours
    semantic: np.ndarray  # (H, W) uint8 SemanticClass
    flags: np.ndarray  # (H, W) uint8 bit set of FLAG_ROAD | FLAG_LANE_MARKING

    @cached_property
    def packed(self) -> np.ndarray:
        """(H*W,) uint32 whose bytes are ``R, G, B, semantic``: one gather fetches colour and class."""
        rgba = np.concatenate([self.rgb, self.semantic[..., None]], axis=-1)
        return np.ascontiguousarray(rgba).view(np.uint32).ravel()

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.semantic.shape[0]), int(self.semantic.shape[1])

    def to_pixels(self, points: np.ndarray) -> np.ndarray:
        """World points ``(..., 2)`` to this grid's continuous pixel coordinates (x=col, y=row)."""
        return (np.asarray(points, dtype=np.float64) - np.array(self.origin)) * self.pixels_per_metre

    def flat_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Nearest grid cell of world points, as flat indices into the layers; outside maps to the border."""
        h, w = self.shape
        ppm = self.pixels_per_metre
        col = np.clip((x - self.origin[0]) * ppm, 0, w - 1).astype(np.intp)
        row = np.clip((y - self.origin[1]) * ppm, 0, h - 1).astype(np.intp)
        return row * w + col


_STATIC_CACHE: dict[tuple[str, str, float], StaticLayers] = {}


def static_layers(town: Town, pixels_per_metre: float = STATIC_PIXELS_PER_METRE) -> StaticLayers:
    """The town's static layers, rendered once per (town, resolution) and cached for the process."""
    key = (town.name, str(town.path), float(pixels_per_metre))
    if key not in _STATIC_CACHE:
        _STATIC_CACHE[key] = render_static_layers(town, pixels_per_metre)
    return _STATIC_CACHE[key]


def render_static_layers(town: Town, pixels_per_metre: float = STATIC_PIXELS_PER_METRE) -> StaticLayers:
    """Rasterise the town's ground: grass, sidewalks, asphalt, lane lines, crosswalks and stop lines."""
    from highway_env.road.lane import LineType

    xmin, ymin, xmax, ymax = town.bounds
    ppm = float(pixels_per_metre)
    width = math.ceil((xmax - xmin) * ppm) + 2
    height = math.ceil((ymax - ymin) * ppm) + 2
    origin = (xmin - 1.0 / ppm, ymin - 1.0 / ppm)  # one background pixel of border all round
    rgb = np.empty((height, width, 3), dtype=np.uint8)
    rgb[:] = GRASS
    sem = np.full((height, width), SemanticClass.OTHER, dtype=np.uint8)
    flags = np.zeros((height, width), dtype=np.uint8)

    def px(points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - np.array(origin)) * ppm

    def fill(
        fp: Footprint | None, colour: tuple[int, int, int] | None, cls: int | None, flag: int = 0
    ) -> None:
        if fp is None:
            return
        if colour is not None:
            paint(rgb, fp, colour)
        if cls is not None:
            paint(sem, fp, cls)
        if flag:
            flags[fp.rows, fp.cols] |= (fp.mask * flag).astype(np.uint8)

    for sw in town.sidewalks:
        fill(convex_footprint(px(sw.polygon), height, width), SIDEWALK_GREY, SemanticClass.SIDEWALK)

    # asphalt: road rectangles, junction boxes, then every lane of every edge (ring annulus, entry/exit arcs)
    for poly in town.road_polygons:
        fill(convex_footprint(px(poly), height, width), ASPHALT, SemanticClass.ROAD, FLAG_ROAD)
    for j in town.junctions.values():
        if j.kind in (JunctionKind.SIGNALISED, JunctionKind.STOP, JunctionKind.UNCONTROLLED):
            fill(convex_footprint(px(j.box), height, width), ASPHALT, SemanticClass.ROAD, FLAG_ROAD)
    graph = town.network.graph  # type: ignore[attr-defined]
    lanes = [(a, b, lane) for a in graph for b in graph[a] for lane in graph[a][b]]
    for _, _, lane in lanes:
        half = float(lane.width_at(0.0)) / 2
        fill(
            polyline_footprint(px(lane_centre_line(lane)), half * ppm, height, width),
            ASPHALT,
            SemanticClass.ROAD,
            FLAG_ROAD,
        )

    # lane markings from highway-env's line types
    road_edges = {k for k, e in town.edges.items() if e.kind == "road"}
    hw = MARKING_WIDTH / 2 * ppm
    for a, b, lane in lanes:
        half = float(lane.width_at(0.0)) / 2
        for side, lateral in ((0, -half), (1, half)):
            kind = lane.line_types[side]
            if kind == LineType.NONE:
                continue
            centre_line = (a, b) in road_edges and side == 0 and graph[a][b].index(lane) == 0
            colour = CENTRE_YELLOW if centre_line else LINE_WHITE
            if kind == LineType.STRIPED:
                starts = np.arange(0.0, float(lane.length), DASH_PERIOD)
                pieces = [lane_offset_line(lane, lateral, s, s + DASH_LENGTH) for s in starts]
            else:
                pieces = [lane_offset_line(lane, lateral)]
            for piece in pieces:
                fill(
                    polyline_footprint(px(piece), hw, height, width),
                    colour,
                    SemanticClass.ROADLINE,
                    FLAG_ROAD | FLAG_LANE_MARKING,
                )

    # crosswalks: the whole band is CROSSWALK; zebra stripes along the traffic, spaced along the walking line
    for cw in town.crosswalks:
        fp = convex_footprint(px(cw.polygon), height, width)
        fill(fp, ASPHALT, SemanticClass.CROSSWALK)
        paint(flags, fp, FLAG_ROAD)  # lane lines stop at the crosswalk
        walk = (cw.end - cw.start) / np.linalg.norm(cw.end - cw.start)
        poly = cw.polygon
        extents = (poly - poly.mean(axis=0)) @ walk
        lo, hi = float(extents.min()), float(extents.max())
        across = np.array([-walk[1], walk[0]])
        depth = float(np.ptp((poly - poly.mean(axis=0)) @ across)) / 2
        centre = poly.mean(axis=0)
        for t in np.arange(
            lo + (ZEBRA_PERIOD - ZEBRA_STRIPE) / 2, hi - ZEBRA_STRIPE / 2 + 1e-9, ZEBRA_PERIOD
        ):
            c = centre + walk * (t + ZEBRA_STRIPE / 2)
            stripe = segment_quad(c - across * depth, c + across * depth, ZEBRA_STRIPE / 2)
            fill(convex_footprint(px(stripe), height, width), LINE_WHITE, None)

    # stop lines: stop-controlled approaches are STOP_MARKING, signalised ones ROADLINE (the camera colours)
    for k, appr in enumerate(town.approaches):
        cls = SemanticClass.STOP_MARKING if appr.kind == JunctionKind.STOP else SemanticClass.ROADLINE
        fp = convex_footprint(px(stop_line_quad(town, k, STOP_LINE_WIDTH)), height, width)
        fill(fp, LINE_WHITE, cls)
        paint(flags, fp, FLAG_ROAD)

    # keep a background border: samples outside the town are clipped onto it
    for edge in ((0, slice(None)), (-1, slice(None)), (slice(None), 0), (slice(None), -1)):
        rgb[edge] = GRASS
        sem[edge] = SemanticClass.OTHER
        flags[edge] = 0
    return StaticLayers(town.name, ppm, origin, rgb, sem, flags)


# ------------------------------------------------------------------------------------------------------------
# Ego-centred, heading-aligned views
# ------------------------------------------------------------------------------------------------------------


class EgoGrid:
    """An ego-centred image whose up direction is the ego's heading; the ego sits at ``ego_px``.

    Image point ``(x, y)`` (pixel units) is ``(y_e - y) / ppm`` metres ahead of the ego and
    ``(x - x_e) / ppm`` metres to its right. ``supersample`` > 1 samples the static map at that many points
    per pixel and side.
    """

    def __init__(
        self, width: int, height: int, pixels_per_metre: float, ego_row_fraction: float, supersample: int = 1
    ) -> None:
        self.width, self.height = int(width), int(height)
        self.ppm = float(pixels_per_metre)
        self.ego_px = (self.width / 2.0, self.height * float(ego_row_fraction))
        self.supersample = int(supersample)
        k = self.supersample
        xs = (np.arange(self.width * k, dtype=np.float64) + 0.5) / k
        ys = (np.arange(self.height * k, dtype=np.float64) + 0.5) / k
        self.row_forward_m = (self.ego_px[1] - ys) / self.ppm  # (H*k,) metres ahead of the ego per sample row
        self.col_right_m = (
            xs - self.ego_px[0]
        ) / self.ppm  # (W*k,) metres right of the ego per sample column
        self.forward_m = self.row_forward_m[:, None] * np.ones((1, xs.size))  # (H*k, W*k)
        self.right_m = self.col_right_m[None, :] * np.ones((ys.size, 1))

    def world_to_image(self, points: np.ndarray, ego_position: np.ndarray, heading: float) -> np.ndarray:
        """World points ``(..., 2)`` to continuous image coordinates (x=col, y=row)."""
        rel = np.asarray(points, dtype=np.float64) - np.asarray(ego_position, dtype=np.float64)
        c, s = math.cos(heading), math.sin(heading)
        forward = rel[..., 0] * c + rel[..., 1] * s
        right = -rel[..., 0] * s + rel[..., 1] * c
        return np.stack([self.ego_px[0] + right * self.ppm, self.ego_px[1] - forward * self.ppm], axis=-1)

    def static_index(self, layers: StaticLayers, ego_position: np.ndarray, heading: float) -> np.ndarray:
        """Flat indices into ``layers`` of the nearest static cell under every sample point, ``(H*k, W*k)``.

        The sample lattice is a rotated regular grid, so each static coordinate is a row term plus a column
        term: two broadcast additions instead of a full rotation per pixel.
        """
        row, col = self.static_cells(layers, ego_position, heading)
        row *= layers.shape[1]
        row += col
        return row

    def static_cells(
        self, layers: StaticLayers, ego_position: np.ndarray, heading: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Row and column (intp, clipped to the layers) of the static cell under every sample point."""
        c, s = math.cos(heading), math.sin(heading)
        ppm = layers.pixels_per_metre
        h, w = layers.shape
        fwd, right = self.row_forward_m * ppm, self.col_right_m * ppm
        col0 = (float(ego_position[0]) - layers.origin[0]) * ppm
        row0 = (float(ego_position[1]) - layers.origin[1]) * ppm
        col = (col0 + fwd * c).astype(np.float32)[:, None] + (-right * s).astype(np.float32)[None, :]
        row = (row0 + fwd * s).astype(np.float32)[:, None] + (right * c).astype(np.float32)[None, :]
        np.clip(col, 0, w - 1, out=col)
        np.clip(row, 0, h - 1, out=row)
        return row.astype(np.intp), col.astype(np.intp)  # intp indices gather three times faster than int32

    def max_distance_m(self) -> float:
        """Distance from the ego to the farthest image corner [m]."""
        x, y = self.ego_px
        return math.hypot(max(x, self.width - x), max(y, self.height - y)) / self.ppm

    def visible(self, image_points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Which shapes ``(N, K, 2)`` (image coordinates) may touch the image."""
        lo, hi = image_points.min(axis=1), image_points.max(axis=1)
        return (
            (hi[:, 0] >= -margin)
            & (lo[:, 0] <= self.width + margin)
            & (hi[:, 1] >= -margin)
            & (lo[:, 1] <= self.height + margin)
        )
