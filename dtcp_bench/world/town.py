"""Towns as data: finding, parsing, checking, building and caching a town file by name or path, and the
public names of the town modules (the file schema ``town_schema``, its graph checks ``town_checks``, the
layout conventions ``town_layout``, the built town ``town_model`` and its builder ``town_build``).

A town is a graph of junctions (signalised, stop-controlled, uncontrolled, roundabout, or a terminal at the
town's edge) joined by straight, axis-aligned roads with a number of lanes per direction.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from pydantic import BaseModel, ValidationError

from dtcp_bench.errors import TownError, UnknownNameError, did_you_mean
from dtcp_bench.types import JunctionKind
from dtcp_bench.world.town_build import build_town
from dtcp_bench.world.town_checks import validate_town
from dtcp_bench.world.town_layout import (
    ARM_PHASE,
    CROSSWALK_WIDTH,
    CURB_MARGIN,
    DIRECTIONS,
    MIN_ROAD_LENGTH,
    ROUNDABOUT_ENTRY_RADIUS,
    STOP_LINE_GAP,
    Direction,
    direction_name,
    junction_size,
    node_in,
    node_out,
    right_of,
    roundabout_entry_radius,
    turn_between,
)
from dtcp_bench.world.town_model import (
    Approach,
    ApproachLine,
    Crosswalk,
    EdgeInfo,
    Junction,
    SidewalkStrip,
    Town,
    approach_lines,
)
from dtcp_bench.world.town_schema import JunctionSpec, RoadSpec, SignalTiming, TownSpec

TOWNS_DIR = Path(__file__).resolve().parents[2] / "routes" / "towns"


def list_towns(directory: Path = TOWNS_DIR) -> list[str]:
    return sorted(p.stem for p in directory.glob("*.toml"))


def town_path(name: str, directory: Path = TOWNS_DIR) -> Path:
    path = Path(name)
    if path.suffix == ".toml" and path.exists():
        return path
    candidate = directory / f"{name}.toml"
    if not candidate.exists():
        raise UnknownNameError("town", name, list_towns(directory))
    return candidate


_TOWN_CACHE: dict[tuple[str, float], Town] = {}


def load_town(name_or_path: str | Path, directory: Path = TOWNS_DIR) -> Town:
    """Load and build a town by name (``routes/towns/NAME.toml``) or path. Built towns are cached per
    process."""
    path = town_path(str(name_or_path), directory)
    key = (str(path.resolve()), path.stat().st_mtime)
    if key not in _TOWN_CACHE:
        _TOWN_CACHE[key] = build_town(parse_town(path), path)
    return _TOWN_CACHE[key]


def parse_town(path: Path) -> TownSpec:
    try:
        raw = tomllib.loads(Path(path).read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise TownError(path, "<file>", "a UTF-8 text file (TOML)", f"undecodable bytes ({exc})") from None
    except OSError as exc:
        raise TownError(path, "<file>", "a readable TOML file", f"{type(exc).__name__}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise TownError(path, "<file>", "valid TOML", str(exc)) from None
    return parse_town_dict(raw, path)


def parse_town_dict(raw: dict, path: Path | str | None = None) -> TownSpec:
    try:
        spec = TownSpec.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(str(p) for p in err["loc"])
        expected = err["msg"]
        got = err.get("input")
        hint = ""
        if err["type"] == "missing":  # pydantic's input is then the enclosing table, not the key's value
            expected = f"a value for the required key {str(err['loc'][-1])!r}"
            got = "<missing>"
        elif err["type"] == "extra_forbidden":
            expected = "a known key"
            parent_fields = _fields_at(err["loc"])
            hint = did_you_mean(str(err["loc"][-1]), parent_fields)
            if parent_fields:
                hint = (hint + f" Known keys: {sorted(parent_fields)}.").strip()
        elif err["type"] == "enum":
            hint = did_you_mean(str(got), [k.value for k in JunctionKind])
        raise TownError(path, key, expected, got, hint) from None
    validate_town(spec, path)
    return spec


def _fields_at(loc: tuple) -> list[str]:
    model: type[BaseModel] = TownSpec
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        fld = model.model_fields.get(str(part))
        if fld is None:
            return []
        ann = fld.annotation
        inner = getattr(ann, "__args__", (ann,))
        sub = next((a for a in inner if isinstance(a, type) and issubclass(a, BaseModel)), None)
        if sub is None:
            return []
        model = sub
    return [f.alias or n for n, f in model.model_fields.items()]


__all__ = [  # the town modules' public names, importable from here as before they were split
    "ARM_PHASE",
    "CROSSWALK_WIDTH",
    "CURB_MARGIN",
    "DIRECTIONS",
    "MIN_ROAD_LENGTH",
    "ROUNDABOUT_ENTRY_RADIUS",
    "STOP_LINE_GAP",
    "TOWNS_DIR",
    "Approach",
    "ApproachLine",
    "Crosswalk",
    "Direction",
    "EdgeInfo",
    "Junction",
    "JunctionSpec",
    "RoadSpec",
    "SidewalkStrip",
    "SignalTiming",
    "Town",
    "TownSpec",
    "approach_lines",
    "build_town",
    "direction_name",
    "junction_size",
    "list_towns",
    "load_town",
    "node_in",
    "node_out",
    "parse_town",
    "parse_town_dict",
    "right_of",
    "roundabout_entry_radius",
    "town_path",
    "turn_between",
    "validate_town",
]
