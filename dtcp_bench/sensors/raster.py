"""Exact little rasterisers (convex polygons, thick polylines, discs) and the town's pre-rendered layers.

Pixel convention everywhere: an image point is ``(x, y) = (column, row)`` in pixel units, and pixel
``(row, col)`` covers ``[col, col + 1) x [row, row + 1)``; a shape covers a pixel exactly when the pixel's
centre ``(col + 0.5, row + 0.5)`` lies inside it (boundary included). The camera, the BEV and the static map
all paint with these functions, so every layer of a frame is aligned to the pixel.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from dtcp_bench.types import JunctionKind, SemanticClass
from dtcp_bench.world.town_model import Town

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
    is >= 0 exactly on the inner side of the edge (either winding), and whether each polygon has any area.

    ``A = -ey``, ``B = ex``, ``C = ey ax - ex ay`` with ``(ex, ey) = (b - a) * sign(area)``; the twice-area is
    the sum over edges of ``ax by - bx ay``.
    """
    nxt = polys[:, _next_corner(polys.shape[1])]
    cross = polys * nxt[..., ::-1]  # ax by, ay bx
    area2 = (cross[..., 0] - cross[..., 1]).sum(axis=1)
    edge = nxt - polys
    edge *= np.where(area2 > 0, 1.0, -1.0)[:, None, None]  # ex, ey
    # (b - a) x (p - a) = ex (y - ay) - ey (x - ax)
    moment = edge[..., ::-1] * polys  # ey ax, ex ay
    return -edge[..., 1], edge[..., 0], moment[..., 0] - moment[..., 1], area2 != 0.0


@functools.lru_cache(maxsize=16)
def _next_corner(corners: int) -> np.ndarray:
    return _read_only((np.arange(corners) + 1) % corners)


SMALL_BATCH = 4  # [polygons] up to this many, convex_cover sets up boxes and edges in plain floats


class _CoverSetup(NamedTuple):
    """Per polygon of a batch: its box's pixel centres (NaN past its own box) and edge coefficients."""

    xs: np.ndarray  # (N, bw) pixel-centre columns
    ys: np.ndarray  # (N, bh) pixel-centre rows
    a: np.ndarray  # (N, K) coefficients of e(p) = A x + B y + C, see _edge_functions
    b: np.ndarray
    c: np.ndarray
    base: np.ndarray  # (N,) intp flat index of each box's top-left pixel
    polygon: np.ndarray | None  # (N,) the batch index of each row, None when all rows are the batch


def convex_cover(polygons: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """All pixels covered by a batch of convex polygons ``(N, K, 2)``, vectorised: ``(flat, which)``.

    ``flat`` are ``row * width + col`` indices of covered pixels and ``which`` the polygon covering each (the
    same rule as :func:`convex_footprint`, over one box size shared by the batch), so one call rasterises a
    frame's actors. ``which`` is ascending and each polygon's pixels are in row-major order: see
    :func:`topmost` for painting overlaps in order.

    All edges of all polygons are tested at once, in a constant number of array operations (a frame's cost
    is the number of calls, not the few thousand pixels); box pixels past a polygon's own box are NaN, so
    they fail every test without a separate mask. A small batch is set up in plain floats, with the same
    roundings.
    """
    empty = np.zeros(0, dtype=np.intp)
    polys = np.asarray(polygons, dtype=np.float64)
    if polys.ndim != 3 or len(polys) == 0:
        return empty, empty
    setup = _small_cover_setup(polys, height, width) if len(polys) <= SMALL_BATCH else None
    if setup is None:
        setup = _cover_setup(polys, height, width)
    if setup is None or not len(setup.base):
        return empty, empty
    xs, ys, a, b, c, base, polygon = setup
    bh, bw = ys.shape[1], xs.shape[1]
    across = b[:, :, None] * ys[:, None, :]
    across += c[:, :, None]  # (N, K, bh)
    edge = (a[:, :, None] * xs[:, None, :])[:, :, None, :] + across[:, :, :, None]  # (N, K, bh, bw)
    lin = np.flatnonzero(np.minimum.reduce(edge, axis=1) >= 0.0)
    which = lin // (bh * bw)
    flat = (base[:, None, None] + _box_offsets(bh, bw, width)).ravel()[lin]
    return flat, (which if polygon is None else polygon[which])


def _cover_setup(polys: np.ndarray, height: int, width: int) -> _CoverSetup | None:
    start = np.ceil(polys.min(axis=1) - 0.5)  # (N, 2) first col, row (whole numbers)
    np.maximum(start, 0.0, out=start)
    span = np.floor(polys.max(axis=1) - 0.5)
    np.minimum(span, (width - 1, height - 1), out=span)
    span -= start
    polygon = None
    seen = span.min(axis=1) >= 0.0
    if not seen.all():  # drop the polygons outside the image (often half of a frame's actors)
        polygon = np.flatnonzero(seen)
        if not len(polygon):
            return None
        polys, start, span = polys[polygon], start[polygon], span[polygon]
    a, b, c, has_area = _edge_functions(polys)
    span[~has_area] = -1.0  # rare: no pixel passes a NaN test
    bw, bh = (span.max(axis=0) + 1).astype(int).tolist()
    if bw < 1 or bh < 1:
        return None
    steps, centres = _box_steps(max(bw, bh))
    xs = start[:, 0, None] + centres[:bw]  # (N, bw) pixel-centre columns
    xs[steps[:bw] > span[:, 0, None]] = np.nan
    ys = start[:, 1, None] + centres[:bh]  # (N, bh)
    ys[steps[:bh] > span[:, 1, None]] = np.nan
    base = (start[:, 1] * width + start[:, 0]).astype(np.intp)
    return _CoverSetup(xs, ys, a, b, c, base, polygon)


def _small_cover_setup(polys: np.ndarray, height: int, width: int) -> _CoverSetup | None:
    """:func:`_cover_setup` in plain floats, rounding for rounding; polygons outside the image or without
    area are left out. None when an area's sign is too close to call (numpy's summation order decides)."""
    boxes: list[tuple[int, int, int, int]] = []
    coefficients: list[tuple[list[float], list[float], list[float]]] = []
    kept: list[int] = []
    for i, poly in enumerate(polys.tolist()):
        xs, ys = [x for x, _ in poly], [y for _, y in poly]
        nxt = poly[1:] + poly[:1]
        cross = [ax * by - bx * ay for (ax, ay), (bx, by) in zip(poly, nxt, strict=True)]
        area2 = sum(cross)
        if abs(area2) <= 1e-12 * sum(abs(t) for t in cross):  # also no area at all: numpy decides
            return None
        c0, c1 = max(math.ceil(min(xs) - 0.5), 0), min(math.floor(max(xs) - 0.5), width - 1)
        r0, r1 = max(math.ceil(min(ys) - 0.5), 0), min(math.floor(max(ys) - 0.5), height - 1)
        if c1 < c0 or r1 < r0:
            continue
        sign = 1.0 if area2 > 0 else -1.0
        a, b, c = [], [], []
        for (ax, ay), (bx, by) in zip(poly, nxt, strict=True):
            ex, ey = (bx - ax) * sign, (by - ay) * sign
            a.append(-ey)
            b.append(ex)
            c.append(ey * ax - ex * ay)
        boxes.append((c0, r0, c1 - c0, r1 - r0))
        coefficients.append((a, b, c))
        kept.append(i)
    if not kept:
        return _CoverSetup(*(np.zeros((0, 0)),) * 5, np.zeros(0, dtype=np.intp), None)
    bw = max(box[2] for box in boxes) + 1
    bh = max(box[3] for box in boxes) + 1
    nan = math.nan
    xs = [[c0 + (j + 0.5) if j <= sx else nan for j in range(bw)] for c0, _, sx, _ in boxes]
    ys = [[r0 + (i + 0.5) if i <= sy else nan for i in range(bh)] for _, r0, _, sy in boxes]
    a, b, c = np.array(coefficients).transpose(1, 0, 2)  # (N, K) each
    base = np.array([r0 * width + c0 for c0, r0, _, _ in boxes], dtype=np.intp)
    polygon = None if len(kept) == len(polys) else np.array(kept, dtype=np.intp)
    return _CoverSetup(np.array(xs), np.array(ys), a, b, c, base, polygon)


def cover_tolerance(polygon: np.ndarray, height: int, width: int) -> float:
    """A distance ``tau`` [px] such that every polygon whose corners all lie within ``tau`` (per coordinate)
    of ``polygon``'s covers exactly the same pixels under :func:`convex_cover`; 0.0 if none can be given.

    A pixel's outcome only changes when a test crosses zero, so it suffices that moving the corners by
    ``tau`` cannot cross any of them: the box ends ``ceil(min - 0.5)`` / ``floor(max - 0.5)`` (each extreme's
    distance to its rounding step), the sign of the area, and every edge value ``e = A x + B y + C`` of a
    box pixel. With coordinates and pixel centres at most ``L`` in size, moving corners by ``tau`` moves
    ``A`` and ``B`` by at most ``2 tau``, ``C`` by ``8 L tau``, so ``e`` by ``12 L tau``, and twice the area
    by ``4 K L tau`` (``K`` corners); the rounding of either evaluation adds far less than ``1e-12 L^2``.
    Half of the largest safe ``tau`` is returned. This lets a caller keep the pixels of a shape that is
    fixed in the image up to rounding (the ego in its own camera) instead of rasterising it again.
    """
    poly = np.asarray(polygon, dtype=np.float64)
    size = max(float(np.abs(poly).max()), float(height), float(width)) + 2.0
    rounding = 1e-12 * size * size
    ends = np.concatenate([poly.min(axis=0), poly.max(axis=0)]) - 0.5
    box_gap = float(np.abs(ends - np.round(ends)).min()) - 1e-9
    nxt = poly[_next_corner(len(poly))]
    area2 = float((poly[:, 0] * nxt[:, 1] - nxt[:, 0] * poly[:, 1]).sum())
    area_gap = (abs(area2) - rounding) / (4.0 * len(poly) * size)
    margin = math.inf
    box = _bbox(poly.min(axis=0), poly.max(axis=0), height, width)
    if box is not None:
        a, b, c, _ = _edge_functions(poly[None])
        xs, ys = _centres(*box)
        edge = a[0, :, None, None] * xs[None] + (b[0, :, None, None] * ys[None] + c[0, :, None, None])
        margin = float(np.abs(edge).min())
    edge_gap = (margin - 2.0 * rounding) / (12.0 * size)
    return max(min(box_gap / 2.0, area_gap, edge_gap) / 2.0, 0.0)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


_BOX_STEPS = [_read_only(np.arange(256.0)), _read_only(np.arange(256.0) + 0.5)]  # grown by _box_steps


def _box_steps(n: int) -> tuple[np.ndarray, np.ndarray]:
    """At least ``n`` box steps ``0, 1, 2, ...`` and pixel-centre offsets ``0.5, 1.5, ...`` (cached)."""
    if len(_BOX_STEPS[0]) < n:
        steps = np.arange(2 * n, dtype=np.float64)
        _BOX_STEPS[:] = [_read_only(steps), _read_only(steps + 0.5)]
    return _BOX_STEPS[0], _BOX_STEPS[1]


@functools.lru_cache(maxsize=256)
def _box_offsets(bh: int, bw: int, width: int) -> np.ndarray:
    """(bh, bw) flat offsets ``i * width + j`` of a box's pixels from its top-left one (cached, read-only)."""
    return _read_only(np.arange(bh)[:, None] * width + np.arange(bw))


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


class _Canvas:
    """The three town-sized layers being painted (RGB, semantic class, flags) and their world → pixel map."""

    def __init__(self, town: Town, pixels_per_metre: float) -> None:
        xmin, ymin, xmax, ymax = town.bounds
        self.ppm = ppm = float(pixels_per_metre)
        self.width = math.ceil((xmax - xmin) * ppm) + 2
        self.height = math.ceil((ymax - ymin) * ppm) + 2
        self.origin = (xmin - 1.0 / ppm, ymin - 1.0 / ppm)  # one background pixel of border all round
        self.rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self.rgb[:] = GRASS
        self.sem = np.full((self.height, self.width), SemanticClass.OTHER, dtype=np.uint8)
        self.flags = np.zeros((self.height, self.width), dtype=np.uint8)

    def px(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - np.array(self.origin)) * self.ppm

    def convex(self, polygon: np.ndarray) -> Footprint | None:
        """The footprint of a convex world polygon."""
        return convex_footprint(self.px(polygon), self.height, self.width)

    def polyline(self, points: np.ndarray, half_width_px: float) -> Footprint | None:
        """The footprint of a world polyline of half-width ``half_width_px`` pixels."""
        return polyline_footprint(self.px(points), half_width_px, self.height, self.width)

    def fill(
        self, fp: Footprint | None, colour: tuple[int, int, int] | None, cls: int | None, flag: int = 0
    ) -> None:
        if fp is None:
            return
        if colour is not None:
            paint(self.rgb, fp, colour)
        if cls is not None:
            paint(self.sem, fp, cls)
        if flag:
            self.flags[fp.rows, fp.cols] |= (fp.mask * flag).astype(np.uint8)


def render_static_layers(town: Town, pixels_per_metre: float = STATIC_PIXELS_PER_METRE) -> StaticLayers:
    """Rasterise the town's ground: grass, sidewalks, asphalt, lane lines, crosswalks and stop lines."""
    canvas = _Canvas(town, pixels_per_metre)
    for sw in town.sidewalks:
        canvas.fill(canvas.convex(sw.polygon), SIDEWALK_GREY, SemanticClass.SIDEWALK)
    graph = town.network.graph  # type: ignore[attr-defined]
    lanes = [(a, b, lane) for a in graph for b in graph[a] for lane in graph[a][b]]
    _paint_asphalt(canvas, town, lanes)
    _paint_lane_markings(canvas, town, lanes)
    _paint_crosswalks(canvas, town)
    # stop lines: stop-controlled approaches are STOP_MARKING, signalised ones ROADLINE (the camera colours)
    for k, appr in enumerate(town.approaches):
        cls = SemanticClass.STOP_MARKING if appr.kind == JunctionKind.STOP else SemanticClass.ROADLINE
        fp = canvas.convex(stop_line_quad(town, k, STOP_LINE_WIDTH))
        canvas.fill(fp, LINE_WHITE, cls)
        paint(canvas.flags, fp, FLAG_ROAD)
    # keep a background border: samples outside the town are clipped onto it
    for edge in ((0, slice(None)), (-1, slice(None)), (slice(None), 0), (slice(None), -1)):
        canvas.rgb[edge] = GRASS
        canvas.sem[edge] = SemanticClass.OTHER
        canvas.flags[edge] = 0
    return StaticLayers(town.name, canvas.ppm, canvas.origin, canvas.rgb, canvas.sem, canvas.flags)


def _paint_asphalt(canvas: _Canvas, town: Town, lanes: list[tuple[str, str, Any]]) -> None:
    """Asphalt: road rectangles, junction boxes, then every lane of every edge (ring annulus, entry/exit
    arcs)."""
    for poly in town.road_polygons:
        canvas.fill(canvas.convex(poly), ASPHALT, SemanticClass.ROAD, FLAG_ROAD)
    for j in town.junctions.values():
        if j.kind in (JunctionKind.SIGNALISED, JunctionKind.STOP, JunctionKind.UNCONTROLLED):
            canvas.fill(canvas.convex(j.box), ASPHALT, SemanticClass.ROAD, FLAG_ROAD)
    for _, _, lane in lanes:
        half = float(lane.width_at(0.0)) / 2
        fp = canvas.polyline(lane_centre_line(lane), half * canvas.ppm)
        canvas.fill(fp, ASPHALT, SemanticClass.ROAD, FLAG_ROAD)


def _paint_lane_markings(canvas: _Canvas, town: Town, lanes: list[tuple[str, str, Any]]) -> None:
    """Lane markings from highway-env's line types: the first lane's left line of a road is the yellow
    centre line, every other line white; striped lines dashed."""
    from highway_env.road.lane import LineType

    graph = town.network.graph  # type: ignore[attr-defined]
    road_edges = {k for k, e in town.edges.items() if e.kind == "road"}
    hw = MARKING_WIDTH / 2 * canvas.ppm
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
                fp = canvas.polyline(piece, hw)
                canvas.fill(fp, colour, SemanticClass.ROADLINE, FLAG_ROAD | FLAG_LANE_MARKING)


def _paint_crosswalks(canvas: _Canvas, town: Town) -> None:
    """Crosswalks: the whole band is CROSSWALK; zebra stripes along the traffic, spaced along the walking
    line."""
    for cw in town.crosswalks:
        fp = canvas.convex(cw.polygon)
        canvas.fill(fp, ASPHALT, SemanticClass.CROSSWALK)
        paint(canvas.flags, fp, FLAG_ROAD)  # lane lines stop at the crosswalk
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
            canvas.fill(canvas.convex(stripe), LINE_WHITE, None)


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
        self._image_scale = np.array([self.ppm, -self.ppm])  # (right, forward) [m] to (x, y) [px]
        self._image_origin = np.array(self.ego_px)

    def world_to_image(self, points: np.ndarray, ego_position: np.ndarray, heading: float) -> np.ndarray:
        """World points ``(..., 2)`` to continuous image coordinates (x=col, y=row).

        Per point: ``right = -dx sin + dy cos``, ``forward = dx cos + dy sin``, ``x = x_e + right ppm``,
        ``y = y_e - forward ppm``, each product and sum rounded once, as five whole-array operations.
        """
        rel = np.asarray(points, dtype=np.float64) - np.asarray(ego_position, dtype=np.float64)
        c, s = math.cos(heading), math.sin(heading)
        terms = rel[..., :, None] * np.array([[-s, c], [c, s]])  # (..., dx/dy, right/forward) products
        image = terms[..., 0, :] + terms[..., 1, :]  # (..., 2) right, forward [m]
        image *= self._image_scale
        image += self._image_origin
        return image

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
