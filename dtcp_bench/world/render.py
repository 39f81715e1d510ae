"""Pictures for people: a camera frame, its semantic and instance maps and the expert BEV as PNGs."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from dtcp_bench.types import SemanticClass

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

SEMANTIC_PALETTE: dict[SemanticClass, tuple[int, int, int]] = {
    SemanticClass.OTHER: (0, 0, 0),
    SemanticClass.ROAD: (128, 64, 128),
    SemanticClass.ROADLINE: (157, 234, 50),
    SemanticClass.SIDEWALK: (244, 35, 232),
    SemanticClass.CROSSWALK: (255, 255, 255),
    SemanticClass.STOP_MARKING: (255, 128, 0),
    SemanticClass.VEHICLE: (0, 0, 142),
    SemanticClass.CYCLIST: (119, 11, 32),
    SemanticClass.PEDESTRIAN: (220, 20, 60),
    SemanticClass.LIGHT_RED: (255, 0, 0),
    SemanticClass.LIGHT_YELLOW: (250, 220, 0),
    SemanticClass.LIGHT_GREEN: (0, 220, 0),
    SemanticClass.OBSTACLE: (110, 190, 160),
    SemanticClass.EGO: (0, 200, 255),
}


def colourise_semantic(semantic: np.ndarray) -> np.ndarray:
    lut = np.zeros((256, 3), dtype=np.uint8)
    for cls, colour in SEMANTIC_PALETTE.items():
        lut[int(cls)] = colour
    return lut[semantic]


def colourise_instance(instance: np.ndarray) -> np.ndarray:
    ids = instance.astype(np.int64)
    rng = np.random.default_rng(0)
    lut_size = int(ids.max()) + 1 if ids.size else 1
    lut = rng.integers(60, 255, size=(max(lut_size, 1), 3)).astype(np.uint8)
    lut[0] = 0
    return lut[ids]


def colourise_bev(bev: np.ndarray, channel_names: tuple[str, ...]) -> np.ndarray:
    """Composite BEV masks into one picture: later channels paint over earlier ones."""
    colours = {
        "road": (70, 70, 70),
        "route": (40, 90, 160),
        "lane_markings": (200, 200, 200),
        "stop_signs": (255, 128, 0),
        "lights_green": (0, 220, 0),
        "lights_yellow": (250, 220, 0),
        "lights_red": (255, 0, 0),
        "obstacles": (0, 200, 200),  # over the vehicle channels, which draw them too
    }
    h, w = bev.shape[1:]
    out = np.zeros((h, w, 3), dtype=np.uint8)
    order = sorted(range(len(channel_names)), key=lambda i: _bev_rank(channel_names[i]))
    for i in order:
        name = channel_names[i]
        base = name.split("_t")[0]
        colour = colours.get(base)
        if colour is None:
            age = _history_age(name)
            fade = 1.0 / (1 + age)
            colour = (
                (int(255 * fade), int(255 * fade), 0)
                if base.startswith("vehicles")
                else (int(255 * fade), 0, int(255 * fade))
            )
        out[bev[i] > 0] = colour
    return out


def _history_age(name: str) -> int:
    digits = "".join(ch for ch in name.rsplit("_", 1)[-1] if ch.isdigit())
    return int(digits) if digits else 0


def _bev_rank(name: str) -> tuple[int, int]:
    ranks = ["road", "route", "lane_markings", "stop_signs", "lights", "vehicles", "obstacles", "pedestrians"]
    for k, prefix in enumerate(ranks):
        if name.startswith(prefix):
            return (k, -_history_age(name))
    return (len(ranks), 0)


def render_town_views(
    town: str, seed: int, weather: str, out: Path, steps: int = 20, size: int = 256
) -> list[Path]:
    """Drive an idle ego for ``steps`` policy steps on a random route, then write the pictures."""
    import gymnasium as gym
    from PIL import Image

    from dtcp_bench.sensors.bev import bev_channels
    from dtcp_bench.world.registration import ROUTE_DRIVE_ID, register_envs

    out.mkdir(parents=True, exist_ok=True)
    ppm = 3.0 * size / 128
    register_envs()
    made = gym.make(
        ROUTE_DRIVE_ID,
        config={
            "town": town,
            "weather": weather,
            "camera": {"width": size, "height": size, "pixels_per_metre": ppm, "ego_row_fraction": 0.8},
            "bev": {
                "size": 192,
                "pixels_per_metre": 3.0,
                "ego_row_fraction": 0.75,
                "history": 4,
                "history_stride": 2,
            },
        },
    )
    env: Any = made.unwrapped
    made.reset(seed=seed)
    for _ in range(steps):
        made.step(np.array([0.0, 1.0, 0.0]))
        env.bev()  # keep the history filled
    frame = env.camera_frame()
    bev = env.bev(obstacles=True)
    stem = f"{env.town.name}_seed{seed}_{env.weather.value}"
    paths = [
        out / f"{stem}_camera.png",
        out / f"{stem}_semantic.png",
        out / f"{stem}_instance.png",
        out / f"{stem}_bev.png",
    ]
    Image.fromarray(frame.rgb).save(paths[0])
    Image.fromarray(colourise_semantic(frame.semantic)).save(paths[1])
    Image.fromarray(colourise_instance(frame.instance)).save(paths[2])
    channels = bev_channels(env._bev.config, obstacles=True)
    Image.fromarray(colourise_bev(bev, channels)).resize((384, 384), Image.Resampling.NEAREST).save(paths[3])
    made.close()
    return paths
