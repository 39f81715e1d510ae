"""Compiled forward and backward passes of DTCP's feature diversity loss on the CPU (numba).

The loss (:func:`dtcp_bench.models.losses.feature_diversity_loss`) takes the attention-weighted layer-4 maps
of the current step and the four future steps, 5 · 64 · 128 · 64 = 2.6 M values a batch. In torch it is
about ten full passes over them and as many more in the backward (the max over channels scatters its
gradient into a zero-filled copy; each future step's slice adds another), 27 ms of a DTCP training step.
Here the channel maximum and the whole backward are one loop each over a per-channel softmax computed by
torch (vectorised ``exp``), and the gradient is written once. Same value and gradient to rounding
(``tests/unit/test_models.py`` compares them with the torch expression, ties included).

Per row r (a sample, or a sample's future step), with ``p[c, n]`` the softmax over positions n of channel c
and ``m[c]`` the channel's mean:

- ``s[c] = m[c] / (max_c m[c] + eps)``, ``a(n)`` = the first channel with the largest ``s[c] · p[c, n]``,
- ``v = Σ_n s[a(n)] · p[a(n), n]``; the loss is ``−mean_r v``.

Compiled code is cached next to this file (``__pycache__``), as the camera's kernels are.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, boundscheck=False)
def diversity_forward(
    p: np.ndarray, means: np.ndarray, eps: float, arg: np.ndarray, top: np.ndarray, out: np.ndarray
) -> None:
    """``out[r] = v`` of each row. ``p``: (R, C, N) softmax over N; ``means``: (R, C) channel means.

    Writes ``arg`` (R, N): a(n), and ``top`` (R,): the channel of the largest mean (first of equals, as
    torch's ``max``). A row with a NaN or infinite value (its channel's mean is not finite) gets NaN, as in
    torch, where the maximum propagates it."""
    rows, channels, positions = p.shape
    scale = np.empty(channels, dtype=p.dtype)
    for r in range(rows):
        best, first, finite = means[r, 0], 0, True
        for c in range(channels):
            finite = finite and np.isfinite(means[r, c])
            if means[r, c] > best:
                best, first = means[r, c], c
        top[r] = first
        if not finite:
            arg[r, :] = 0
            out[r] = np.nan
            continue
        denominator = best + eps
        for c in range(channels):
            scale[c] = means[r, c] / denominator
        total = 0.0
        for n in range(positions):
            value, channel = scale[0] * p[r, 0, n], 0
            for c in range(1, channels):
                candidate = scale[c] * p[r, c, n]
                if candidate > value:
                    value, channel = candidate, c
            arg[r, n] = channel
            total += value
        out[r] = total


@njit(cache=True, nogil=True, boundscheck=False)
def diversity_backward(
    p: np.ndarray,
    means: np.ndarray,
    eps: float,
    arg: np.ndarray,
    top: np.ndarray,
    grad: np.ndarray,
    out: np.ndarray,
) -> None:
    """``out`` (R, C, N) = ∂/∂x of ``Σ_r grad[r] · v_r``, x the maps before the softmax.

    With ``G[c, n] = grad · s[c]`` where a(n) = c (else 0) and ``S[c] = Σ_{n: a(n)=c} p[c, n]``: the softmax
    gives ``p[c, n] · (G[c, n] − grad · s[c] · S[c])``; the scale gives the mean ``∂m[c] = grad · S[c] / d``,
    plus ``−Σ_c grad · S[c] · m[c] / d²`` to the top channel (d = max m + eps), spread as ``∂m[c] / N``."""
    rows, channels, positions = p.shape
    covered = np.empty(channels, dtype=np.float64)
    for r in range(rows):
        g = grad[r]
        covered[:] = 0.0
        for n in range(positions):
            covered[arg[r, n]] += p[r, arg[r, n], n]
        denominator = means[r, top[r]] + eps
        to_top = 0.0
        for c in range(channels):
            to_top -= g * covered[c] * means[r, c] / (denominator * denominator)
        for c in range(channels):
            d_mean = g * covered[c] / denominator + (to_top if c == top[r] else 0.0)
            d_mean /= positions
            at_max = g * means[r, c] / denominator
            shift = at_max * covered[c]
            for n in range(positions):
                picked = at_max if arg[r, n] == c else 0.0
                out[r, c, n] = p[r, c, n] * (picked - shift) + d_mean
