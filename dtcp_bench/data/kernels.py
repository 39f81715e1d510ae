"""Compiled per-pixel pass of the training loader (numba): uint8 camera frames to normalised float32.

The numpy / torch expression ``(pixel / 255 - mean) / std`` broadcasts a 3-vector along the innermost axis,
which runs at a fraction of the memory speed; a batch of 64 frames of 128² took 18 ms of a 390 ms training
step. A pixel has only 256 values per channel, so the pass is a table lookup, in one loop: ``table[v, c]``
holds the normalised value of byte ``v`` in channel ``c``, computed by the same float32 operations as the
expression, so the result is the same, bit for bit (``tests/unit/test_data.py`` compares them).

Compiled code is cached next to this file (``__pycache__``), as the camera's kernels are.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, boundscheck=False)
def lookup_channels(pixels: np.ndarray, table: np.ndarray, out: np.ndarray) -> None:
    """``out[i] = table[pixels[i], i % C]`` over flat C-contiguous arrays of interleaved channels.

    ``pixels``: (N·C,) uint8; ``table``: (256, C) float32; ``out``: (N·C,) float32.
    """
    channels = table.shape[1]
    for start in range(0, pixels.shape[0], channels):
        for c in range(channels):
            out[start + c] = table[pixels[start + c], c]
