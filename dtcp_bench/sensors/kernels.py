"""Compiled per-pixel passes of the camera (numba): the static gather and the weather, one loop each.

Inside the simulation loop a frame's numpy passes each touch every pixel once more and each small call costs
a microsecond or two; these loops do the same arithmetic in one pass, in cache-sized rows. Each is bit for
bit the numpy expression its docstring gives (``tests/unit/test_sensors.py`` compares them): the same
float32 operations in the same order, no fast-math, no fused multiply-add.

Compiled code is cached next to this file (``__pycache__``), so only the first process after an install
pays the compilation (about a second per kernel).
"""

from __future__ import annotations

import sys

import numpy as np
from numba import njit

# bit offsets of R, G, B and the semantic class inside a packed uint32 pixel (its bytes are R, G, B, class)
_LITTLE = sys.byteorder == "little"
SHIFT_R, SHIFT_G, SHIFT_B, SHIFT_CLASS = (0, 8, 16, 24) if _LITTLE else (24, 16, 8, 0)

# weather passes, as bits of ``weather_pass``'s ``passes``
GAIN, OFFSET, KEEP = 1, 2, 4


@njit(cache=True, nogil=True, boundscheck=False)
def gather_static(
    packed: np.ndarray, start: np.ndarray, across: np.ndarray, width: int, out: np.ndarray
) -> None:
    """``out[i * W + j] = packed[trunc(start[0, i] + across[0, j]) * width + trunc(start[1, i] + ...)]``.

    ``start`` (2, H) and ``across`` (2, W) are float32 row and column terms, summed in float32 and
    truncated, exactly as ``np.add(start[:, :, None], across[:, None, :], out=int32, casting="unsafe")``;
    every cell must lie inside ``packed`` (the caller checks the frame's reach).
    """
    h, w = start.shape[1], across.shape[1]
    for i in range(h):
        row0, col0 = start[0, i], start[1, i]
        base = i * w
        for j in range(w):
            row = np.int64(np.int32(row0 + across[0, j]))
            col = np.int64(np.int32(col0 + across[1, j]))
            out[base + j] = packed[row * width + col]


@njit(cache=True, nogil=True, boundscheck=False)
def weather_pass(
    frame: np.ndarray,
    gain: np.ndarray,
    offset: np.ndarray,
    keep: np.ndarray,
    add: np.ndarray,
    dy: int,
    dx: int,
    passes: int,
    rgb: np.ndarray,
    semantic: np.ndarray,
) -> None:
    """The weathered RGB and the semantic class of a packed ``(H, W)`` uint32 frame.

    Per colour value ``v`` (float32): ``v * gain`` if ``passes & GAIN``, ``+ offset`` if ``passes & OFFSET``,
    ``* keep[window]`` if ``passes & KEEP``, then ``+ add[window]``, clipped to [0, 255] and truncated to
    uint8: the order and roundings of ``WeatherEffects``' whole-image float32 passes. ``gain`` and
    ``offset`` are ``(H, 3W)``, ``keep`` and ``add`` ``(2H, 6W)`` (the noise tile); the window starts at row
    ``dy``, pixel column ``dx``. ``rgb`` is ``(H, 3W)`` uint8, ``semantic`` ``(H, W)`` uint8.
    """
    h, w = frame.shape
    sr, sg, sb, sc = np.uint32(SHIFT_R), np.uint32(SHIFT_G), np.uint32(SHIFT_B), np.uint32(SHIFT_CLASS)
    byte = np.uint32(255)
    lo, hi = np.float32(0.0), np.float32(255.0)
    values = np.empty(3 * w, dtype=np.float32)  # one row, interleaved R, G, B
    for i in range(h):
        pixels = frame[i]
        sem = semantic[i]
        for j in range(w):
            p = pixels[j]
            values[3 * j] = np.float32((p >> sr) & byte)
            values[3 * j + 1] = np.float32((p >> sg) & byte)
            values[3 * j + 2] = np.float32((p >> sb) & byte)
            sem[j] = np.uint8((p >> sc) & byte)
        if passes & GAIN:
            g = gain[i]
            for q in range(3 * w):
                values[q] = values[q] * g[q]
        if passes & OFFSET:
            o = offset[i]
            for q in range(3 * w):
                values[q] = values[q] + o[q]
        if passes & KEEP:
            k = keep[dy + i]
            for q in range(3 * w):
                values[q] = values[q] * k[3 * dx + q]
        a = add[dy + i]
        out = rgb[i]
        for q in range(3 * w):
            out[q] = np.uint8(min(max(values[q] + a[3 * dx + q], lo), hi))
