"""Route geometry for scoring: the dense 1 m route, the keypoint length, and the route-completion monitor.

LB 1.0 keeps two lengths (protocol.md §1.2): the dense route (1 m hops along the lanes) drives completion,
timeout and deviation; the straight-line keypoint length is only used to normalise infractions per km.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from dtcp_bench.errors import RouteError
from dtcp_bench.scoring.criteria import DEFAULT_CRITERIA, Criteria

_EPS = 1e-9  # [m] below this two points are the same point


@dataclass(frozen=True)
class DenseRoute:
    """A route resampled every ``hop`` metres of arc length (the last point is the polyline's end)."""

    points: np.ndarray  # (N, 2) waypoint positions [m]
    forward: np.ndarray  # (N, 2) unit lane-forward vector at each waypoint
    cumulative: (
        np.ndarray
    )  # (N,) summed straight distances between consecutive waypoints [m], cumulative[0] = 0
    length: float  # cumulative[-1] [m]

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def goal(self) -> np.ndarray:
        return self.points[-1]


def _as_points(polyline: ArrayLike, what: str) -> np.ndarray:
    pts = np.asarray(polyline, dtype=float)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise RouteError(None, what, "an (N, 2) or (N, 3) array of points [m]", f"shape {pts.shape}")
    return pts


def densify(polyline: ArrayLike, hop: float = DEFAULT_CRITERIA.dense_hop) -> DenseRoute:
    """Resample a centre-line polyline every ``hop`` metres of arc length, as LB's ``interpolate_trajectory``.

    A waypoint's forward vector is the direction of the polyline segment it lies on (the outgoing one at a
    vertex). ``cumulative`` sums the straight distances between consecutive dense waypoints, as LB's
    ``_accum_meters`` does, so on arcs it is a hair shorter than the arc length.
    """
    if hop <= 0:
        raise RouteError(None, "hop", "a positive distance [m]", hop)
    pts = _as_points(polyline, "polyline")[:, :2]
    keep = [0]
    for i in range(1, len(pts)):  # drop repeated points: they have no direction
        if np.linalg.norm(pts[i] - pts[keep[-1]]) > _EPS:
            keep.append(i)
    pts = pts[keep]
    if len(pts) < 2:
        raise RouteError(None, "polyline", "at least two distinct points", len(pts))

    seg = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    seg_dir = seg / seg_len[:, None]
    seg_start = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = float(seg_start[-1])

    n_full = math.floor(total / hop + _EPS)
    stations = np.arange(n_full + 1) * hop
    if total - stations[-1] > _EPS:
        stations = np.append(stations, total)
    else:
        stations[-1] = total
    # segment of each station: the last one starting at or before it (the outgoing segment at a vertex)
    seg_idx = np.clip(np.searchsorted(seg_start, stations + _EPS, side="right") - 1, 0, len(seg_len) - 1)
    offset = stations - seg_start[seg_idx]
    points = pts[seg_idx] + seg_dir[seg_idx] * offset[:, None]
    points[-1] = pts[-1]
    forward = seg_dir[seg_idx]

    cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return DenseRoute(points=points, forward=forward, cumulative=cumulative, length=float(cumulative[-1]))


def keypoint_length(keypoints: ArrayLike) -> float:
    """Sum of straight distances between consecutive keypoints [m] (LB ``compute_route_length``, 2/3-D)."""
    pts = _as_points(keypoints, "keypoints")
    if len(pts) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


class RouteCompletion:
    """LB ``RouteCompletionTest``: the index of the last passed dense waypoint, and the route completion.

    Each tick the waypoints ``index .. index + window`` are tested; one is *passed* when
    ``(ego - waypoint) . forward > 0``, and the index jumps to the furthest passed one, so progress never
    decreases. RC = 100 x cumulative[index] / length. The route is *completed* (RC := 100) only when RC > 99 %
    and the ego is within ``goal_distance`` of the last waypoint.

    Feed it every simulation tick. Where the ego moved more than one hop since the previous tick (a coarse
    tick), the motion is replayed in sub-steps of at most one hop, so a 2-waypoint window cannot lose track of
    a fast ego; at LB's 20 Hz and < 20 m/s this never triggers and the rule is LB's exactly.
    """

    def __init__(self, route: DenseRoute, criteria: Criteria = DEFAULT_CRITERIA) -> None:
        self.route = route
        self.criteria = criteria
        self.index = 0
        self.rc = 0.0  # [%]
        self.completed = False
        self._last_position: np.ndarray | None = None

    @property
    def progress(self) -> float:
        """Dense route distance passed so far [m]."""
        return float(self.route.cumulative[self.index])

    def update(self, position: ArrayLike) -> float:
        """Advance with the ego's position [m]; returns the dense-route distance passed this tick [m]."""
        pos = np.asarray(position, dtype=float)[:2]
        if self.completed:
            self._last_position = pos
            return 0.0
        before = self.progress
        hop = self.criteria.dense_hop
        if self._last_position is None:
            substeps = [pos]
        else:
            moved = float(np.linalg.norm(pos - self._last_position))
            n = max(1, math.ceil(moved / hop - _EPS))
            substeps = [self._last_position + (pos - self._last_position) * (k / n) for k in range(1, n + 1)]
        for p in substeps:
            self._pass_waypoints(p)
        self._last_position = pos

        length = self.route.length
        self.rc = 100.0 * self.progress / length if length > 0 else 0.0
        goal_dist = float(np.linalg.norm(pos - self.route.goal))
        if self.rc > self.criteria.completion_min_pct and goal_dist < self.criteria.goal_distance:
            self.completed = True
            self.rc = 100.0
        return self.progress - before

    def _pass_waypoints(self, pos: np.ndarray) -> None:
        last = min(self.index + self.criteria.completion_window + 1, len(self.route))
        for i in range(self.index, last):
            if float(np.dot(pos - self.route.points[i], self.route.forward[i])) > 0.0:
                self.index = i
