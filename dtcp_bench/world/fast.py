"""A speed layer over highway-env's hot paths, with results bitwise identical to stock highway-env (1.12.1 and
1.12.2, the locked release: `tests/unit/test_fast.py` re-checks it against whatever is installed).

Two mixins, each a subclass of the highway-env class whose methods it replaces:

- ``FastNetworkMixin`` (``class X(FastNetworkMixin, TownNetwork)``): ``get_closest_lane_index``.
- ``FastRoadMixin`` (``class X(FastRoadMixin, Road)``): ``neighbour_vehicles`` and the collision loop of
  ``step``.

How equivalence is kept: numpy never *decides* anything on its own. Vectorised arithmetic does not reproduce
upstream's floats bit for bit (``np.dot`` on 2-vectors goes through BLAS, which fuses multiply-adds, so about
a quarter of such products differ in the last bit from ``a*b + c*d``). Each fast path therefore computes an
approximation whose error is bounded far below a tolerance, and uses it only to discard entries that provably
cannot change the result: a lane farther than the best lane by more than twice the tolerance, an object off
the search lane by more than the tolerance, a pair of objects farther apart than the collision pre-check
radius plus the tolerance. Upstream's own per-item code then runs on the survivors, in upstream's order. NaN
fails every "provably irrelevant" test, so it always goes to upstream's code. A larger tolerance only costs
time, never correctness.

Each object has a ``fast_paths`` flag (default True); False runs the stock code.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.objects import Landmark, RoadObject

from dtcp_bench.world.fast_kernels import ROW_WIDTH, near_candidates

LaneIndex = tuple[str, str, int]

# Error bounds. The vectorised values differ from upstream's by a few ulps of the magnitudes involved (≈1e-16
# relative); these tolerances are ~1e7 times larger and still far below any geometric distance that matters.
ABS_TOL = 1e-7  # [m] or [rad]
REL_TOL = 1e-9  # relative to the coordinates, radii and angles that enter a computation

# The closest-lane grid: a query scans only the lanes whose bounding box comes within GRID_MARGIN of its cell.
# Every lane distance upstream uses (|r| + the overshoot past either end + a heading term >= 0) is at least
# the Euclidean distance to the lane's centre line, so a lane outside the cell's list is farther than
# GRID_MARGIN, and when the best lane in the list is nearer than that (minus the tolerances) the answer is
# the same as over every lane. Otherwise the query scans every lane.
GRID_CELL = 8.0  # [m]
GRID_MARGIN = 8.0  # [m] a vehicle on a road is within a few metres (plus at most pi of heading) of a lane

# Below this many entries a pure-Python loop beats numpy's per-call overhead (probe §1: ~10 objects).
MIN_OBJECTS_FOR_NUMPY = 10  # road objects scanned by neighbour_vehicles
MIN_PAIRS_FOR_NUMPY = 16  # collision pairs in one step

_TWO_PI = 2 * np.pi


def _wrap_to_pi(x: np.ndarray) -> np.ndarray:
    """highway_env.utils.wrap_to_pi, elementwise."""
    return ((x + np.pi) % _TWO_PI) - np.pi


def _check_mro(cls: type, mixin: type, base: type, methods: tuple[str, ...]) -> None:
    """Refuse a class where something between the mixin and ``base`` redefines a method the mixin replaces.

    The mixin reimplements ``base``'s method; a class in between (e.g. RegulatedRoad.step) would be skipped.
    """
    mro = cls.__mro__
    if mixin not in mro or base not in mro:
        return
    start, stop = mro.index(mixin), mro.index(base)
    if stop < start:
        raise TypeError(f"{cls.__name__}: {mixin.__name__} must come before {base.__name__} in the bases")
    for name in methods:
        for klass in mro[start + 1 : stop]:
            if name in vars(klass):
                raise TypeError(
                    f"{cls.__name__}: {klass.__name__}.{name} sits between {mixin.__name__} and "
                    f"{base.__name__} and would be skipped; put {mixin.__name__} directly before "
                    f"{base.__name__}, e.g. class {cls.__name__}({klass.__name__}, {mixin.__name__})"
                )


# ------------------------------------------------------------------------------------------------------------
# Closest lane
# ------------------------------------------------------------------------------------------------------------


@dataclass
class _LaneTable:
    """Geometry of every lane of a network, in the network's iteration order."""

    indexes: list[LaneIndex]
    lanes: list[AbstractLane]
    graph_size: int  # len(graph) when built, a cheap staleness check
    # straight lanes: rows into ``indexes`` and their geometry
    st_rows: np.ndarray
    st_start: np.ndarray  # (k, 2)
    st_dir: np.ndarray  # (k, 2)
    st_lat: np.ndarray  # (k, 2)
    st_length: np.ndarray
    st_heading: np.ndarray
    # circular lanes
    ci_rows: np.ndarray
    ci_center: np.ndarray  # (m, 2)
    ci_radius: np.ndarray
    ci_phase: np.ndarray  # start phase
    ci_dir: np.ndarray  # +1 clockwise, -1 counter-clockwise
    ci_length: np.ndarray
    # any other lane class: distances from upstream's own method
    other_rows: list[int]
    scale: float  # largest coordinate, radius or phase magnitude, for the tolerance
    # axis-aligned bounding boxes (xmin, ymin, xmax, ymax) of every lane's centre line (a circular lane: its
    # whole circle); None when a lane is not straight or circular or its geometry is not finite (no grid)
    boxes: np.ndarray | None = None
    cells: dict[tuple[int, int], _NearLanes | None] | None = None  # grid cell → the lanes near it

    @classmethod
    def build(cls, network: RoadNetwork) -> _LaneTable:
        indexes: list[LaneIndex] = []
        lanes: list[AbstractLane] = []
        for _from, to_dict in network.graph.items():
            for _to, lane_list in to_dict.items():
                for _id, lane in enumerate(lane_list):
                    indexes.append((_from, _to, _id))
                    lanes.append(lane)
        st = [i for i, lane in enumerate(lanes) if type(lane) is StraightLane]
        ci = [i for i, lane in enumerate(lanes) if type(lane) is CircularLane]
        other = [i for i, lane in enumerate(lanes) if type(lane) not in (StraightLane, CircularLane)]
        sl: list[Any] = [lanes[i] for i in st]
        cl: list[Any] = [lanes[i] for i in ci]
        table = cls(
            indexes=indexes,
            lanes=lanes,
            graph_size=len(network.graph),
            st_rows=np.array(st, dtype=np.intp),
            st_start=np.array([lane.start for lane in sl], dtype=float).reshape(-1, 2),
            st_dir=np.array([lane.direction for lane in sl], dtype=float).reshape(-1, 2),
            st_lat=np.array([lane.direction_lateral for lane in sl], dtype=float).reshape(-1, 2),
            st_length=np.array([lane.length for lane in sl], dtype=float),
            st_heading=np.array([lane.heading for lane in sl], dtype=float),
            ci_rows=np.array(ci, dtype=np.intp),
            ci_center=np.array([lane.center for lane in cl], dtype=float).reshape(-1, 2),
            ci_radius=np.array([lane.radius for lane in cl], dtype=float),
            ci_phase=np.array([lane.start_phase for lane in cl], dtype=float),
            ci_dir=np.array([lane.direction for lane in cl], dtype=float),
            ci_length=np.array([lane.length for lane in cl], dtype=float),
            other_rows=other,
            scale=0.0,
        )
        mags = [
            np.abs(table.st_start).sum(axis=1) + table.st_length,
            np.abs(table.ci_center).sum(axis=1)
            + table.ci_radius * (1.0 + np.abs(table.ci_phase) + 2 * np.pi),
        ]
        table.scale = float(max((float(m.max()) for m in mags if m.size), default=0.0))
        table.boxes = _lane_boxes(table)
        table.cells = {} if table.boxes is not None else None
        return table

    def subset(self, rows: np.ndarray) -> _NearLanes:
        """The lanes at ``rows`` (ascending: the network's order is kept), their geometry as Python floats
        and as the compiled query's (n, ROW_WIDTH) array."""
        floats = [self._row_py(i) for i in rows.tolist()]
        packed = np.zeros((len(floats), ROW_WIDTH))
        for k, row in enumerate(floats):
            packed[k, : len(row)] = row
        return _NearLanes(
            indexes=[self.indexes[i] for i in rows.tolist()],
            lanes=[self.lanes[i] for i in rows.tolist()],
            rows=floats,
            packed=packed,
            found=np.empty(len(floats), dtype=np.intp),
        )

    def _row_py(self, row: int) -> tuple[float, ...]:
        """(0, start x, y, direction x, y, lateral x, y, length, heading) of a straight lane, (1, centre x,
        y, radius, start phase, direction, length) of a circular one."""
        k = np.flatnonzero(self.st_rows == row)
        if k.size:
            i = int(k[0])
            return (0.0, *self.st_start[i], *self.st_dir[i], *self.st_lat[i], self.st_length[i],
                    self.st_heading[i])  # fmt: skip
        i = int(np.flatnonzero(self.ci_rows == row)[0])
        return (1.0, *self.ci_center[i], self.ci_radius[i], self.ci_phase[i], self.ci_dir[i],
                self.ci_length[i])  # fmt: skip

    def near(self, x: float, y: float) -> _NearLanes | None:
        """The lanes whose box comes within GRID_MARGIN of the grid cell holding (x, y); None: no grid, or
        no lane near that cell."""
        if self.cells is None or self.boxes is None:
            return None
        key = (math.floor(x / GRID_CELL), math.floor(y / GRID_CELL))
        if key not in self.cells:
            x0, y0 = key[0] * GRID_CELL - GRID_MARGIN, key[1] * GRID_CELL - GRID_MARGIN
            x1, y1 = x0 + GRID_CELL + 2 * GRID_MARGIN, y0 + GRID_CELL + 2 * GRID_MARGIN
            b = self.boxes
            rows = np.flatnonzero((b[:, 0] <= x1) & (b[:, 2] >= x0) & (b[:, 1] <= y1) & (b[:, 3] >= y0))
            self.cells[key] = self.subset(rows) if rows.size else None
        return self.cells[key]

    def approximate_distances(self, x: float, y: float, heading: float | None) -> np.ndarray:
        """``lane.distance_with_heading(position, heading)`` for every lane, to within ``tolerance``."""
        out = np.empty(len(self.lanes))
        if self.st_rows.size:
            dx = x - self.st_start[:, 0]
            dy = y - self.st_start[:, 1]
            s = dx * self.st_dir[:, 0] + dy * self.st_dir[:, 1]
            r = dx * self.st_lat[:, 0] + dy * self.st_lat[:, 1]
            d = np.abs(r) + np.maximum(s - self.st_length, 0.0) + np.maximum(-s, 0.0)
            if heading is not None:
                d += np.abs(_wrap_to_pi(heading - self.st_heading))
            out[self.st_rows] = d
        if self.ci_rows.size:
            dx = x - self.ci_center[:, 0]
            dy = y - self.ci_center[:, 1]
            phi = self.ci_phase + _wrap_to_pi(np.arctan2(dy, dx) - self.ci_phase)
            s = self.ci_dir * (phi - self.ci_phase) * self.ci_radius
            r = self.ci_dir * (self.ci_radius - np.hypot(dx, dy))
            d = np.abs(r) + np.maximum(s - self.ci_length, 0.0) + np.maximum(-s, 0.0)
            if heading is not None:
                lane_heading = self.ci_dir * s / self.ci_radius + self.ci_phase + np.pi / 2 * self.ci_dir
                d += np.abs(_wrap_to_pi(heading - lane_heading))
            out[self.ci_rows] = d
        if self.other_rows:
            position = np.array([x, y])
            for i in self.other_rows:
                out[i] = self.lanes[i].distance_with_heading(position, heading)
        return out

    def tolerance(self, x: float, y: float, heading: float | None) -> float:
        magnitude = 1.0 + abs(x) + abs(y) + self.scale + (abs(heading) if heading is not None else 0.0)
        return ABS_TOL + REL_TOL * magnitude


@dataclass
class _NearLanes:
    """The lanes near one grid cell, in the network's order, with their geometry packed for the compiled
    query (a few lanes cost less in one compiled loop than through numpy's per-call overhead)."""

    indexes: list[LaneIndex]
    lanes: list[AbstractLane]
    rows: list[tuple[float, ...]]  # see _LaneTable._row_py
    packed: np.ndarray  # the rows as one float array, zero-padded (fast_kernels.near_candidates)
    found: np.ndarray  # scratch for the compiled query's candidate rows

    def candidates(self, x: float, y: float, heading: float | None, slack: float) -> tuple[float, list[int]]:
        """(the best approximate distance, the rows within ``slack`` of it), compiled: the formulas and
        bound of :meth:`_LaneTable.approximate_distances`, on these lanes."""
        h = 0.0 if heading is None else heading
        best, n = near_candidates(self.packed, x, y, h, heading is not None, slack, self.found)
        return best, self.found[:n].tolist()


def _lane_boxes(table: _LaneTable) -> np.ndarray | None:
    """(n, 4) boxes of every lane's centre line in table order, or None when the grid cannot be used: a lane
    of another class (its distance is upstream's own), or geometry that is not finite or a radius <= 0 (a
    NaN distance there decides upstream's argmin, so every query must see every lane)."""
    if table.other_rows:
        return None
    boxes = np.empty((len(table.lanes), 4))
    if table.st_rows.size:
        end = table.st_start + table.st_dir * table.st_length[:, None]
        boxes[table.st_rows, :2] = np.minimum(table.st_start, end)
        boxes[table.st_rows, 2:] = np.maximum(table.st_start, end)
    if table.ci_rows.size:
        if not np.all(table.ci_radius > 0):
            return None
        r = table.ci_radius[:, None]
        boxes[table.ci_rows, :2] = table.ci_center - r
        boxes[table.ci_rows, 2:] = table.ci_center + r
    geometry = (
        *(table.st_start, table.st_dir, table.st_lat, table.st_length, table.st_heading),
        *(table.ci_center, table.ci_radius, table.ci_phase, table.ci_dir, table.ci_length),
    )
    if not all(np.all(np.isfinite(g)) for g in geometry) or not np.all(np.isfinite(boxes)):
        return None
    # the box of a straight lane from its start, direction and length: widen it by the rounding of that sum
    pad = ABS_TOL + REL_TOL * (1.0 + table.scale)
    boxes[:, :2] -= pad
    boxes[:, 2:] += pad
    return boxes


class FastNetworkMixin(RoadNetwork):
    """Vectorised ``get_closest_lane_index`` for a RoadNetwork subclass; same LaneIndex as upstream, always.

    The lane table is built on first use and dropped by ``add_lane``. Code that edits ``graph`` or a lane's
    geometry directly must call ``invalidate_lane_cache()`` afterwards.
    """

    fast_paths: bool = True
    _lane_table: _LaneTable | None = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _check_mro(cls, FastNetworkMixin, RoadNetwork, ("get_closest_lane_index", "next_lane"))

    def invalidate_lane_cache(self) -> None:
        self._lane_table = None

    def add_lane(self, _from: str, _to: str, lane: AbstractLane) -> None:
        super().add_lane(_from, _to, lane)
        self._lane_table = None

    def lane_table(self) -> _LaneTable:
        table = self._lane_table
        if table is None or table.graph_size != len(self.graph):
            table = self._lane_table = _LaneTable.build(self)
        return table

    def next_lane(
        self,
        current_index: LaneIndex,
        route: Any = None,
        position: np.ndarray | None = None,
        np_random: Any = np.random,
    ) -> LaneIndex:
        """Upstream's ``next_lane`` without its geometry where the answer cannot depend on it; the route is
        popped as upstream pops it, and any other case is upstream's own code (its warning and errors too).

        - The route names the next road and it has as many lanes as the current one: upstream keeps the lane
          id (or the route's) and discards the distance it computes (4 in 5 calls in a town).
        - It names a next road of one lane, after a road of more: upstream's closest lane is the only one.
        - No next road is known and the current one ends where the network does: upstream returns the
          current lane (its ``KeyError`` on the missing node, caught).
        """
        if self.fast_paths and position is not None and getattr(position, "shape", None) == (2,):
            answer = self._next_lane_without_geometry(current_index, route)
            if answer is not None:
                return answer
        return super().next_lane(current_index, route, position, np_random)

    def _next_lane_without_geometry(self, current_index: LaneIndex, route: Any) -> LaneIndex | None:
        """:meth:`next_lane`'s answer where it cannot depend on the geometry, the route popped as upstream
        pops it; None (the route untouched): upstream's code decides, warns or raises."""
        _from, _to, _id = current_index
        here = self.graph.get(_from, {}).get(_to)
        if here is None or not isinstance(_id, (int, np.integer)) or not 0 <= _id < len(here):
            return None  # upstream's errors
        # upstream: "we just finished the first step of the route, drop it" (popped below, as upstream does)
        drop = bool(route) and route[0][:2] == current_index[:2]
        ahead = (route[1] if len(route) > 1 else None) if drop else (route[0] if route else None)
        if ahead is None:
            if _to in self.graph:  # upstream picks the closest lane over the roads after this one
                return None
            answer = current_index
        else:
            _, next_to, next_id = ahead
            if ahead[0] != _to or not next_to:  # upstream warns, or takes a falsy node for an unknown one
                return None
            there = self.graph.get(_to, {}).get(next_to)
            if there is None:
                return None
            if len(here) == len(there):
                lane_id = _id if next_id is None else next_id
                if not 0 <= lane_id < len(there):
                    return None  # upstream's errors
            elif len(there) == 1:
                lane_id = 0
            else:  # the closest of several lanes: geometry decides
                return None
            answer = (_to, next_to, lane_id)
        if drop:
            route.pop(0)
        return answer

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        if not self.fast_paths:
            return super().get_closest_lane_index(position, heading)
        table = self.lane_table()
        if not table.lanes:
            return super().get_closest_lane_index(position, heading)
        x, y = float(position[0]), float(position[1])
        h = None if heading is None else float(heading)
        tol = table.tolerance(x, y, h)
        finite = math.isfinite(x) and math.isfinite(y) and (h is None or math.isfinite(h))
        near = table.near(x, y) if finite else None
        if near is not None:
            best, rows = near.candidates(x, y, h, 2 * tol)
            # every lane not in `near` is farther than GRID_MARGIN: with the best one nearer (tolerances
            # and the boxes' rounding aside) none of them can be a candidate below
            if best + 4 * tol + 1e-6 < GRID_MARGIN:
                if len(rows) == 1:
                    return near.indexes[rows[0]]
                exact = [near.lanes[k].distance_with_heading(position, heading) for k in rows]
                return near.indexes[rows[int(np.argmin(exact))]]
        approx = table.approximate_distances(x, y, h)
        best = float(approx.min())
        if not math.isfinite(best):  # NaN or inf somewhere: leave it to upstream
            return super().get_closest_lane_index(position, heading)
        # A lane whose exact distance can equal the minimum is within 2 tolerances of the approximate best.
        candidates = np.flatnonzero(approx <= best + 2 * tol)
        if candidates.size == 1:
            return table.indexes[int(candidates[0])]
        exact = [table.lanes[i].distance_with_heading(position, heading) for i in candidates]
        return table.indexes[int(candidates[int(np.argmin(exact))])]


# ------------------------------------------------------------------------------------------------------------
# Road: neighbours and collisions
# ------------------------------------------------------------------------------------------------------------


@dataclass
class _FrameSnapshot:
    """Positions of ``vehicles + objects`` while ``Road.act`` runs (nothing moves until ``step``)."""

    objects: list[RoadObject]
    positions: np.ndarray  # (K, 2)
    searchable: np.ndarray  # (K,) bool: not a Landmark
    scale: float  # largest |coordinate|

    @classmethod
    def take(cls, objects: list[RoadObject]) -> _FrameSnapshot:
        positions = np.array([o.position for o in objects], dtype=float).reshape(-1, 2)
        searchable = np.array([not isinstance(o, Landmark) for o in objects], dtype=bool)
        scale = float(np.abs(positions).max()) if positions.size else 0.0
        return cls(objects, positions, searchable, scale if math.isfinite(scale) else 0.0)


def _maybe_on_lane(lane: AbstractLane, positions: np.ndarray, scale: float) -> np.ndarray | None:
    """A mask that is True for every position where ``lane.on_lane(p, margin=1)`` can hold; None: unknown."""
    vehicle_length = lane.VEHICLE_LENGTH
    if type(lane) is StraightLane:
        start, d, n = lane.start, lane.direction, lane.direction_lateral
        dx = positions[:, 0] - start[0]
        dy = positions[:, 1] - start[1]
        s = dx * d[0] + dy * d[1]
        lat = dx * n[0] + dy * n[1]
        tol = ABS_TOL + REL_TOL * (1.0 + scale + abs(start[0]) + abs(start[1]) + lane.length)
        off = (
            (np.abs(lat) > lane.width / 2 + 1 + tol)
            | (s < -vehicle_length - tol)
            | (s > lane.length + vehicle_length + tol)
        )
        return ~off
    if type(lane) is CircularLane:
        c, radius, phase = lane.center, lane.radius, lane.start_phase
        dx = positions[:, 0] - c[0]
        dy = positions[:, 1] - c[1]
        wrapped = _wrap_to_pi(np.arctan2(dy, dx) - phase)
        s = lane.direction * wrapped * radius
        lat = radius - np.hypot(dx, dy)
        magnitude = 1.0 + scale + abs(c[0]) + abs(c[1]) + radius * (1.0 + abs(phase) + 2 * np.pi)
        tol = ABS_TOL + REL_TOL * magnitude
        # Near the ±π cut upstream may land on the other branch: keep those positions.
        on_cut = np.abs(np.abs(wrapped) - np.pi) <= tol
        off_long = (s < -vehicle_length - tol) | (s > lane.length + vehicle_length + tol)
        off = (np.abs(lat) > lane.width / 2 + 1 + tol) | (off_long & ~on_cut)
        return ~off
    return None


def _stock_collision_precheck(cls: type) -> bool:
    """Does ``cls`` use upstream's handle_collisions and spherical pre-check (mirrored by the broad-phase)?"""
    return (
        getattr(cls, "handle_collisions", None) is RoadObject.handle_collisions
        and getattr(cls, "_is_colliding", None) is RoadObject._is_colliding
    )


class FastRoadMixin(Road):
    """Vectorised ``neighbour_vehicles`` and collision broad-phase for a Road; same results as upstream.

    Hooks for subclasses: ``_collision_pairs(dt)`` yields the (vehicle, other) pairs whose collision must be
    checked, in upstream's order (with ``fast_paths`` it leaves out pairs that provably fail upstream's
    spherical pre-check, for which ``handle_collisions`` is a no-op); ``step`` hands each pair to
    ``_handle_pair(a, b, dt)``, which calls ``a.handle_collisions(b, dt)``. Override ``_handle_pair`` to log
    collisions.
    """

    fast_paths: bool = True
    _snapshot: _FrameSnapshot | None = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _check_mro(cls, FastRoadMixin, Road, ("act", "step", "neighbour_vehicles"))

    # -- act: positions are frozen while vehicles decide, so they are read once per frame
    def act(self) -> None:
        if self.fast_paths and len(self.vehicles) + len(self.objects) >= MIN_OBJECTS_FOR_NUMPY:
            self._snapshot = _FrameSnapshot.take(self.vehicles + self.objects)
        try:
            super().act()
        finally:
            self._snapshot = None

    def _current_snapshot(self) -> _FrameSnapshot:
        snap = self._snapshot
        if snap is None or len(snap.objects) != len(self.vehicles) + len(self.objects):
            # Outside act(), or the lists changed during it: read the positions now.
            return _FrameSnapshot.take(self.vehicles + self.objects)
        return snap

    def neighbour_vehicles(
        self, vehicle: Any, lane_index: LaneIndex | None = None
    ) -> tuple[Any | None, Any | None]:
        if (
            not self.fast_paths
            or self.neighbour_vehicles_connected_lanes
            or len(self.vehicles) + len(self.objects) < MIN_OBJECTS_FOR_NUMPY
        ):
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        snap = self._current_snapshot()
        mask = _maybe_on_lane(lane, snap.positions, snap.scale)
        if mask is None:
            return super().neighbour_vehicles(vehicle, lane_index)
        rows = np.flatnonzero(mask & snap.searchable)
        objects = snap.objects
        return _scan_lane(vehicle, lane, [objects[i] for i in rows])

    # -- step: upstream's loop, with the pairs coming from a hook
    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        for a, b in self._collision_pairs(dt):
            self._handle_pair(a, b, dt)

    def _handle_pair(self, a: Any, b: Any, dt: float) -> None:
        a.handle_collisions(b, dt)

    def _collision_pairs(self, dt: float) -> Iterator[tuple[Any, Any]]:
        vehicles, objects = self.vehicles, self.objects
        n, m = len(vehicles), len(objects)
        if not self.fast_paths or n * (n - 1) // 2 + n * m < MIN_PAIRS_FOR_NUMPY:
            for i, vehicle in enumerate(vehicles):
                for other in vehicles[i + 1 :]:
                    yield vehicle, other
                for other in objects:
                    yield vehicle, other
            return
        everything = vehicles + objects
        positions = np.array([o.position for o in everything], dtype=float).reshape(-1, 2)
        # NaN (a missing attribute) never prunes: such pairs go to handle_collisions as upstream would.
        diagonal = np.array([getattr(o, "diagonal", np.nan) for o in everything], dtype=float)
        speed = np.array([getattr(v, "speed", np.nan) for v in vehicles], dtype=float)
        candidate = _precheck_candidates(positions, diagonal, speed, dt)
        for i, vehicle in enumerate(vehicles):
            if not _stock_collision_precheck(type(vehicle)):
                candidate[i, :] = True
        candidate[:, :n] &= np.triu(np.ones((n, n), dtype=bool), k=1)
        rows, cols = np.nonzero(candidate)  # row-major: upstream's order
        for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
            yield vehicles[i], everything[j]


def _precheck_candidates(
    positions: np.ndarray, diagonal: np.ndarray, speed: np.ndarray, dt: float
) -> np.ndarray:
    """(n, K) mask: False only where upstream's spherical pre-check provably rejects (self=row, other=column).

    Rows are the first n = len(speed) entries of ``positions``/``diagonal`` (the vehicles); upstream rejects
    when ``norm(other - self) > (self.diagonal + other.diagonal) / 2 + self.speed * dt``.
    """
    n = len(speed)
    dist = np.hypot(
        positions[:n, None, 0] - positions[None, :, 0], positions[:n, None, 1] - positions[None, :, 1]
    )
    radius = (diagonal[:n, None] + diagonal[None, :]) / 2 + (speed * dt)[:, None]
    # Skip only where dist > radius holds with margin; NaN never skips.
    result: np.ndarray = ~(dist - radius > ABS_TOL + REL_TOL * (np.abs(dist) + np.abs(radius)))
    return result


def _scan_lane(vehicle: Any, lane: AbstractLane, objects: list[RoadObject]) -> tuple[Any | None, Any | None]:
    """Upstream ``Road.neighbour_vehicles`` on one lane (no connected lanes), over ``objects`` in order."""
    s = lane.local_coordinates(vehicle.position)[0]
    s_front = s_rear = None
    v_front = v_rear = None
    for v in objects:
        if v is vehicle or isinstance(v, Landmark):
            continue
        s_v, lat_v = lane.local_coordinates(v.position)
        if not lane.on_lane(v.position, s_v, lat_v, margin=1):
            continue
        if s <= s_v and (s_front is None or s_v <= s_front):
            s_front = s_v
            v_front = v
        if s_v < s and (s_rear is None or s_v > s_rear):
            s_rear = s_v
            v_rear = v
    return v_front, v_rear


# ------------------------------------------------------------------------------------------------------------
# Ready-made classes and retrofitting
# ------------------------------------------------------------------------------------------------------------


class FastRoadNetwork(FastNetworkMixin):
    """highway-env's RoadNetwork with the fast closest-lane search."""


class FastRoad(FastRoadMixin):
    """highway-env's Road with the fast neighbour search and collision broad-phase."""


_FAST_CLASSES: dict[type, type] = {RoadNetwork: FastRoadNetwork, Road: FastRoad}


def fast_class(cls: type) -> type:
    """A subclass of a Road or RoadNetwork class with the matching mixin placed just before the base.

    ``fast_class(RegulatedRoad)`` is ``class FastRegulatedRoad(RegulatedRoad, FastRoadMixin)``, whose MRO
    runs RegulatedRoad → FastRoadMixin → Road: methods the class defines itself (RegulatedRoad.step) still
    run and reach the mixin through ``super()``. Generated classes live in this process only (not picklable
    by reference).
    """
    if issubclass(cls, (FastRoadMixin, FastNetworkMixin)):
        return cls
    if cls not in _FAST_CLASSES:
        if issubclass(cls, Road):
            mixin: type = FastRoadMixin
        elif issubclass(cls, RoadNetwork):
            mixin = FastNetworkMixin
        else:
            raise TypeError(f"expected a Road or RoadNetwork subclass, got {cls.__name__}")
        _FAST_CLASSES[cls] = type(f"Fast{cls.__name__}", (cls, mixin), {"__module__": cls.__module__})
    return _FAST_CLASSES[cls]


def with_fast_paths(road: Road) -> Road:
    """Switch an existing road (e.g. a stock env's ``env.unwrapped.road``) and its network in place."""
    road.__class__ = fast_class(type(road))
    if road.network is not None:
        road.network.__class__ = fast_class(type(road.network))
    return road
