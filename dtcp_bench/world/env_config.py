"""RouteDrive's configuration: the defaults with their units, the presets, and ``resolve_config``, which
layers defaults ← preset ← overrides through strict pydantic models that refuse unknown keys.

The resolved config is a plain dict, hashed into results manifests: its keys keep the order of the defaults
and every value is kept as given (an int stays an int where a float is expected), so validating never
changes a hash.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from typing import Annotated, Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidatorFunctionWrapHandler,
    WrapValidator,
)

from dtcp_bench.config import Real, config_error
from dtcp_bench.errors import ConfigError, UnknownNameError, did_you_mean
from dtcp_bench.types import Weather


def _integral_as_given(value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return value  # a numpy integer too, unchanged, as the env has always taken it
    return handler(value)


Count = Annotated[int, WrapValidator(_integral_as_given)]
"""An integer field that takes any integral number as given (``bool`` is refused)."""

STRICT = ConfigDict(extra="forbid", strict=True)


class CameraSettings(BaseModel):
    """The student's camera-like image."""

    model_config = STRICT

    width: Count = 128  # [px]
    height: Count = 128  # [px]
    pixels_per_metre: Real = 3.0  # [px/m]
    ego_row_fraction: Real = 0.8  # [] image row of the ego, from the top


class BevSettings(BaseModel):
    """The privileged bird's-eye view (Roach-style masks)."""

    model_config = STRICT

    size: Count = 64  # [px] square
    pixels_per_metre: Real = 2.0  # [px/m]
    ego_row_fraction: Real = 0.75  # [] image row of the ego, from the top
    history: Count = 4  # [] past frames of the actor masks
    history_stride: Count = 2  # [steps] between them


class RouteDriveConfig(BaseModel):
    """The complete nested configuration, with units. Users override keys; nested tables merge one level."""

    model_config = STRICT

    town: str | None = None  # town name; None: the first training town
    # {"edges": [...]} or {"start": [from, to], "turns": [...]} (or a RouteRequest); None: a random route
    route: Any = None
    route_length: list[Real] | tuple[Real, ...] = Field(default_factory=lambda: [300.0, 800.0])  # [m] random
    weather: Weather | str | None = None  # Weather name; None: drawn from the seed
    vehicles: Count = 20  # background cars []
    cyclists: Count = 2  # []
    pedestrians: Count = 12  # []
    # [{"position": [x, y], "heading": rad, "length": m, "width": m}]
    obstacles: list[Any] | tuple[Any, ...] = Field(default_factory=list)
    simulation_frequency: Real = 10  # [Hz]
    policy_frequency: Real = 10  # [Hz]
    max_seconds: Real | None = None  # [s] truncation; None: the leaderboard timeout 0.8 s/m · length + 5 s
    start_offset: Real = 5.0  # [m] into the first route edge
    start_speed: Real = 0.0  # [m/s]
    camera: CameraSettings = Field(default_factory=CameraSettings)
    bev: BevSettings = Field(default_factory=BevSettings)
    fast_paths: bool = True  # use the speed layer (bitwise identical to stock highway-env)
    render_camera: bool = True  # render the camera image into observations
    spawn_clearance: Real = 25.0  # [m] background actors keep this far from the ego at spawn
    screen_width: Count = 600  # [px] highway-env's own viewer (env.render)
    screen_height: Count = 600  # [px]
    scaling: Real = 3.0  # [px/m] highway-env's own viewer
    offscreen_rendering: bool = True

    def as_dict(self) -> dict[str, Any]:
        """The config as the env keeps it: a dict in field order, nested tables as dicts, values as given."""
        return {
            name: dict(value) if isinstance(value, BaseModel) else value
            for name, value in ((name, getattr(self, name)) for name in type(self).model_fields)
        }

    def updated(self, layer: Mapping[str, Any]) -> RouteDriveConfig:
        """This config with ``layer``'s keys set (a nested table's keys merged into it), checked."""
        values = self.as_dict()
        for key, value in layer.items():
            if isinstance(values.get(key), dict) and isinstance(value, Mapping):
                values[key] = {**values[key], **value}
            else:
                values[key] = value
        try:
            return RouteDriveConfig.model_validate(values)
        except ValidationError as exc:
            raise _config_error(exc) from None


NESTED: dict[str, type[BaseModel]] = {"camera": CameraSettings, "bev": BevSettings}

PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "lite": {
        "vehicles": 6,
        "cyclists": 1,
        "pedestrians": 4,
        "route_length": [150.0, 300.0],
        "camera": {"width": 64, "height": 64, "pixels_per_metre": 2.0, "ego_row_fraction": 0.8},
        "bev": {
            "size": 32,
            "pixels_per_metre": 1.0,
            "ego_row_fraction": 0.75,
            "history": 2,
            "history_stride": 2,
        },
    },
}


def default_config() -> dict[str, Any]:
    """The complete nested configuration, with units (:class:`RouteDriveConfig`), as a dict."""
    return RouteDriveConfig().as_dict()


def resolve_config(overrides: dict[str, Any] | None) -> dict[str, Any]:
    """Defaults ← preset ← overrides, nested tables merged one level, unknown keys and wrong values refused
    with the key named (and the nearest known key suggested)."""
    overrides = dict(overrides or {})
    preset = overrides.pop("preset", "default")
    if preset not in PRESETS:
        raise UnknownNameError("preset", preset, PRESETS)
    config = RouteDriveConfig()
    for layer in (PRESETS[preset], overrides):
        config = config.updated(layer)
    if config.simulation_frequency % config.policy_frequency:
        raise ConfigError(
            None, "simulation_frequency", "a multiple of policy_frequency", config.simulation_frequency
        )
    return config.as_dict()


def _config_error(exc: ValidationError) -> ConfigError:
    """The ConfigError of a failed RouteDriveConfig: an unknown key first (a top-level one before a nested
    one, then by name), with the nearest known key suggested; else the first wrong value."""
    unknown = sorted(
        (tuple(str(p) for p in e["loc"]) for e in exc.errors() if e["type"] == "extra_forbidden"),
        key=lambda loc: (len(loc), loc),
    )
    if not unknown:
        return config_error(exc, RouteDriveConfig)
    loc = unknown[0]
    if len(loc) == 1:
        names = list(RouteDriveConfig.model_fields)
        return ConfigError(None, loc[0], "a RouteDrive config key", loc[0], did_you_mean(loc[0], names))
    table, name = loc[0], loc[-1]
    names = sorted(NESTED[table].model_fields)
    return ConfigError(None, f"{table}.{name}", f"one of {names}", name, did_you_mean(name, names))
