"""The four weathers as deterministic changes to the camera's RGB image (never its semantic or instance maps).

A weather is a per-pixel gain and offset (light level, tint, haze, night-time darkness with distance from the
ego and a headlight cone ahead), plus seeded sensor noise and rain streaks. The gain/offset maps depend only
on the camera's pixel grid, so they are computed once per (camera, weather).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dtcp_bench.sensors.kernels import GAIN, KEEP, OFFSET, weather_pass
from dtcp_bench.types import Weather


@dataclass(frozen=True)
class WeatherProfile:
    brightness: float  # global light level [-] (1 = clear noon)
    tint: tuple[float, float, float]  # per-channel RGB gain [-]
    noise_std: float  # Gaussian sensor noise [grey levels]
    rain_streaks: float  # streaks per 1000 pixels [-]
    streak_length: int  # [px]
    streak_alpha: float  # blend weight of a streak pixel [-]
    streak_level: float  # grey level of a streak [0-255]
    haze: float  # blend weight towards the haze colour far from the ego [-]
    haze_distance: float  # e-folding distance of the haze [m]
    haze_colour: tuple[float, float, float]  # RGB [0-255]
    night: bool = False
    ambient: float = 1.0  # night: light level far from any light [-]
    pool: float = 0.0  # night: extra light at the ego (street and own lights) [-]
    pool_distance: float = 1.0  # night: e-folding distance of that pool [m]
    headlight: float = 0.0  # night: extra light inside the headlight cone [-]
    headlight_range: float = 1.0  # night: e-folding distance along the cone [m]
    headlight_half_angle: float = 0.5  # night: half opening of the cone [rad]


NOISE_BANK_SEED = 20240  # fixed: a frame's noise depends only on its own seed

PROFILES: dict[Weather, WeatherProfile] = {
    Weather.CLEAR_NOON: WeatherProfile(
        brightness=1.0,
        tint=(1.0, 1.0, 1.0),
        noise_std=2.0,
        rain_streaks=0.0,
        streak_length=0,
        streak_alpha=0.0,
        streak_level=0.0,
        haze=0.0,
        haze_distance=1.0,
        haze_colour=(0.0, 0.0, 0.0),
    ),
    Weather.CLOUDY_SUNSET: WeatherProfile(
        brightness=0.82,
        tint=(1.12, 0.9, 0.72),
        noise_std=3.5,
        rain_streaks=0.0,
        streak_length=0,
        streak_alpha=0.0,
        streak_level=0.0,
        haze=0.25,
        haze_distance=40.0,
        haze_colour=(170.0, 120.0, 90.0),
    ),
    Weather.SOFT_RAIN_DAWN: WeatherProfile(
        brightness=0.72,
        tint=(0.95, 0.93, 1.06),
        noise_std=5.0,
        rain_streaks=3.0,
        streak_length=5,
        streak_alpha=0.35,
        streak_level=190.0,
        haze=0.35,
        haze_distance=30.0,
        haze_colour=(140.0, 140.0, 155.0),
    ),
    Weather.HARD_RAIN_NIGHT: WeatherProfile(
        brightness=1.0,
        tint=(0.82, 0.86, 1.0),
        noise_std=8.0,
        rain_streaks=12.0,
        streak_length=8,
        streak_alpha=0.45,
        streak_level=150.0,
        haze=0.0,
        haze_distance=1.0,
        haze_colour=(0.0, 0.0, 0.0),
        night=True,
        ambient=0.12,
        pool=0.55,
        pool_distance=9.0,
        headlight=0.55,
        headlight_range=22.0,
        headlight_half_angle=math.radians(28.0),
    ),
}


class WeatherEffects:
    """Applies weathers to images of one pixel grid, given each pixel's ground offset from the ego [m]."""

    def __init__(self, forward_m: np.ndarray, right_m: np.ndarray) -> None:
        self.forward_m = np.asarray(forward_m, dtype=np.float32)
        self.right_m = np.asarray(right_m, dtype=np.float32)
        self.shape = self.forward_m.shape
        self._maps: dict[Weather, tuple[np.ndarray, np.ndarray]] = {}
        self._banks: dict[Weather, tuple[np.ndarray, np.ndarray | None]] = {}
        # per weather: the gain and offset passes that change anything (x * 1 and x + 0 are exact no-ops)
        self._passes: dict[Weather, tuple[np.ndarray | None, np.ndarray | None]] = {}
        self._unused = np.zeros((1, 1), dtype=np.float32)  # stands for a skipped pass's map

    def frame_banks(self, weather: Weather) -> tuple[np.ndarray, np.ndarray | None]:
        """(add, keep) on a (2H, 2W) tile: sensor noise plus rain light, and the rain's transmission or None.

        A frame uses the window at a seeded offset: drawing 50k normals and rasterising streaks costs more
        than the whole rest of a frame, so they are drawn once per camera and weather.
        """
        if weather not in self._banks:
            p = PROFILES[weather]
            h, w = self.shape
            rng = np.random.default_rng(NOISE_BANK_SEED)
            add = rng.standard_normal((2 * h, 2 * w, 3), dtype=np.float32) * np.float32(p.noise_std)
            keep = None
            if p.rain_streaks > 0:
                alpha = rain_alpha((2 * h, 2 * w), p, rng)[..., None]
                keep = np.repeat(1.0 - alpha, 3, axis=2).astype(np.float32)  # no broadcast: 3x faster
                add += alpha * np.float32(p.streak_level)
            self._banks[weather] = (add, keep)
        return self._banks[weather]

    def maps(self, weather: Weather) -> tuple[np.ndarray, np.ndarray]:
        """(gain, offset), each (H, W, 3) float32: ``out = rgb * gain + offset`` before noise and rain."""
        if weather not in self._maps:
            gain, offset = self._maps[weather] = self._build_maps(PROFILES[weather])
            self._passes[weather] = (
                None if np.all(gain == 1.0) else gain,  # clear noon
                None if np.all(offset == 0.0) else offset,  # no haze: clear noon, the night
            )
        return self._maps[weather]

    def _build_maps(self, p: WeatherProfile) -> tuple[np.ndarray, np.ndarray]:
        dist = np.hypot(self.forward_m, self.right_m)
        light: np.ndarray = np.full(self.shape, p.brightness, dtype=np.float32)
        if p.night:
            angle = np.abs(np.arctan2(self.right_m, np.maximum(self.forward_m, 1e-3)))
            cone = np.clip((p.headlight_half_angle - angle) / (0.35 * p.headlight_half_angle), 0.0, 1.0)
            cone *= (self.forward_m > 0.0) * np.exp(-np.maximum(self.forward_m, 0.0) / p.headlight_range)
            light = p.brightness * (p.ambient + p.pool * np.exp(-dist / p.pool_distance) + p.headlight * cone)
            light = np.minimum(light, 1.0).astype(np.float32)
        haze = (p.haze * (1.0 - np.exp(-dist / p.haze_distance))).astype(np.float32)[..., None]
        gain = light[..., None] * np.array(p.tint, dtype=np.float32) * (1.0 - haze)
        offset = haze * np.array(p.haze_colour, dtype=np.float32) * light[..., None]
        return gain.astype(np.float32), offset.astype(np.float32)

    def apply(self, frame: np.ndarray, weather: Weather | str, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """The weathered ``(H, W, 3)`` uint8 RGB and the ``(H, W)`` uint8 semantic map of a packed
        clear-weather frame (``(H, W)`` uint32, bytes R, G, B, class); same seed, same pixels.

        Per colour value, in float32: ``(rgb * gain + offset) * keep + add``, clipped to [0, 255] and
        truncated to uint8, where ``add`` and ``keep`` are the seed's window of the noise tile and a pass
        that changes nothing (gain 1, offset 0, no rain) is skipped. One compiled loop
        (:func:`~dtcp_bench.sensors.kernels.weather_pass`).
        """
        weather = Weather(weather)
        h, w = self.shape
        if frame.shape != (h, w) or frame.dtype != np.uint32 or not frame.flags.c_contiguous:
            raise ValueError(
                f"weather: expected a C-contiguous ({h}, {w}) uint32 packed frame, got "
                f"{frame.shape} {frame.dtype}{'' if frame.flags.c_contiguous else ' (strided)'}"
            )
        if weather not in self._passes:
            self.maps(weather)
        gain, offset = self._passes[weather]
        add, keep = self.frame_banks(weather)
        dy, dx = window_offset(seed, h, w)
        passes = (
            (GAIN if gain is not None else 0)
            | (OFFSET if offset is not None else 0)
            | (KEEP if keep is not None else 0)
        )
        rgb = np.empty((h, w, 3), dtype=np.uint8)
        semantic = np.empty((h, w), dtype=np.uint8)
        unused = self._unused
        weather_pass(
            frame,
            unused if gain is None else gain.reshape(h, 3 * w),
            unused if offset is None else offset.reshape(h, 3 * w),
            unused if keep is None else keep.reshape(2 * h, 6 * w),
            add.reshape(2 * h, 6 * w),
            dy,
            dx,
            passes,
            rgb.reshape(h, 3 * w),
            semantic,
        )
        return rgb, semantic


def window_offset(seed: int, height: int, width: int) -> tuple[int, int]:
    """A frame's (row, col) offset into the noise/rain tile: a splitmix64 hash of the seed (cheap, pure)."""
    z = (int(seed) * 0x9E3779B97F4A7C15 + 0x632BE59BD9B4E019) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    z ^= z >> 31
    return int(z % height), int((z >> 32) % width)


def rain_alpha(shape: tuple[int, int], p: WeatherProfile, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 blend weights of slanted rain streaks (wind from the right)."""
    h, w = shape
    alpha = np.zeros(shape, dtype=np.float32)
    count = int(p.rain_streaks * h * w / 1000.0)
    rows = rng.integers(-p.streak_length, h, count)
    cols = rng.integers(0, w + p.streak_length // 2, count)
    step = np.arange(p.streak_length)
    rr = rows[:, None] + step[None, :]
    cc = cols[:, None] - step[None, :] // 2
    keep = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    alpha[rr[keep], cc[keep]] = p.streak_alpha
    return alpha
