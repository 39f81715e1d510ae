"""Sensors over scene snapshots: the camera-like image (RGB, semantic, instance), weathers and the BEV.

Nothing here imports pygame or needs a display.
"""

from __future__ import annotations

import os

os.environ.setdefault(
    "SDL_VIDEODRIVER", "dummy"
)  # nothing here opens a window; keep any pygame import headless

from dtcp_bench.sensors.bev import Bev, BevConfig, bev_channels
from dtcp_bench.sensors.camera import (
    LIGHT_INSTANCE_BASE,
    LIGHT_LINE_INSTANCE_BASE,
    Camera,
    CameraConfig,
    CameraFrame,
)
from dtcp_bench.sensors.raster import StaticLayers, convex_cover, convex_footprint, static_layers
from dtcp_bench.sensors.weather import PROFILES, WeatherEffects, WeatherProfile

__all__ = [
    "LIGHT_INSTANCE_BASE",
    "LIGHT_LINE_INSTANCE_BASE",
    "PROFILES",
    "Bev",
    "BevConfig",
    "Camera",
    "CameraConfig",
    "CameraFrame",
    "StaticLayers",
    "WeatherEffects",
    "WeatherProfile",
    "bev_channels",
    "convex_cover",
    "convex_footprint",
    "static_layers",
]
