"""Compiled inner loop of the speed layer's closest-lane query (numba).

``get_closest_lane_index`` runs for every vehicle on every simulation step. Its fast path scores the ~10
lanes listed for the vehicle's grid cell with an approximation of upstream's ``distance_with_heading`` and
keeps the lanes that may be the closest; in a Python loop that was 15 µs a query, a fifth of a step. This is
the same loop compiled. Like every approximation of the layer it only *discards* lanes (those provably
farther than the best one); upstream's own code decides among the rest, so compiled floats (libm's atan2 and
hypot, no fast-math) need only stay within the layer's tolerance, which they do by ~7 orders of magnitude.

Compiled code is cached next to this file (``__pycache__``), as the camera's kernels are.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

STRAIGHT, CIRCULAR = 0.0, 1.0  # column 0 of a lane row
ROW_WIDTH = 9  # straight: kind, start x, y, direction x, y, lateral x, y, length, heading
# circular: kind, centre x, y, radius, start phase, direction, length, 0, 0

_TWO_PI = 2.0 * math.pi


@njit(cache=True, nogil=True, boundscheck=False)
def near_candidates(
    rows: np.ndarray, x: float, y: float, heading: float, has_heading: bool, slack: float, out: np.ndarray
) -> tuple[float, int]:
    """(best approximate distance, n): the approximate ``distance_with_heading`` of each lane row, and the
    indices of the rows within ``slack`` of the best written to ``out[:n]`` in row order."""
    n_rows = rows.shape[0]
    dist = np.empty(n_rows)
    best = math.inf
    for k in range(n_rows):
        if rows[k, 0] == STRAIGHT:
            dx, dy = x - rows[k, 1], y - rows[k, 2]
            s = dx * rows[k, 3] + dy * rows[k, 4]
            length = rows[k, 7]
            d = abs(dx * rows[k, 5] + dy * rows[k, 6]) + max(s - length, 0.0) + max(-s, 0.0)
            lane_heading = rows[k, 8]
        else:
            cx, cy, radius, phase, direction, length = (
                rows[k, 1],
                rows[k, 2],
                rows[k, 3],
                rows[k, 4],
                rows[k, 5],
                rows[k, 6],
            )
            dx, dy = x - cx, y - cy
            phi = phase + ((math.atan2(dy, dx) - phase + math.pi) % _TWO_PI - math.pi)
            s = direction * (phi - phase) * radius
            d = abs(direction * (radius - math.hypot(dx, dy))) + max(s - length, 0.0) + max(-s, 0.0)
            lane_heading = direction * s / radius + phase + math.pi / 2 * direction
        if has_heading:
            d += abs((heading - lane_heading + math.pi) % _TWO_PI - math.pi)
        dist[k] = d
        if d < best:
            best = d
    n = 0
    limit = best + slack
    for k in range(n_rows):
        if dist[k] <= limit:
            out[n] = k
            n += 1
    return best, n
