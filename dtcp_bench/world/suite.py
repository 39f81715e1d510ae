"""Route suites as data: the TOML format, its validating loader and a stable hash for evaluator resume checks.

A suite is ``routes/NAME.toml``; ``load_suite`` checks every route against its town (each path is built and
planned) and returns a ``RouteSuite`` of ``(id, RouteRequest)`` pairs, one per route run.

File format::

    name = "lav"                    # required, equals the file's stem
    description = "..."             # optional
    version = 1                     # optional, an integer >= 1 (default 1); bump it when routes change

    [defaults]                      # optional: any RouteRequest key except id and the path keys
    vehicles = 20                   # (start/turns/edges/waypoints), plus repeat_weathers;
    pedestrians = 12                # applied to every route that does not set the key itself

    [[routes]]
    id = "town05_avenue_loop"       # required, unique, letters/digits/_/./- only
    town = "town05_mixed"           # required (here or in [defaults]); a shipped town name
    start = ["T_W.E.out", "H1.W.in"]  # the path: start (a road edge) + turns, or edges, or waypoints
    turns = ["straight", "right", "left"]
    repeat_weathers = ["ClearNoon", "HardRainNight"]  # or weather = "ClearNoon"
    vehicles = 20                   # background densities (override [defaults])

    [[routes.scenarios]]            # zero or more, in any order
    kind = "obstacle_in_lane"       # a kind of dtcp_bench.world.scenarios.SCENARIO_KINDS
    at = 120.0                      # [m] along the planned route, at most its length
    params = { lateral = 0.5 }      # optional: the kind's other fields (trigger_distance, speed, ...)

Rules beyond RouteRequest's own:

* Every route gives its path (``start`` + ``turns``, ``edges`` or ``waypoints``): random routes are not
  allowed, so a suite is the same on every machine. ``town`` and a weather are required too.
* ``repeat_weathers`` expands one ``[[routes]]`` table into one route run per weather, in the order given,
  with ids ``<id>_<Weather>`` (LAV's 4 paths x 4 weathers). A route sets either ``weather`` or
  ``repeat_weathers``; setting either on a route overrides both in ``[defaults]``.
* A route's ``scenarios`` list, when given, replaces the ``[defaults]`` one.
* Errors are ``RouteError``s naming the file and the key path into the TOML (``routes.3.scenarios.0.kind``,
  indices counting ``[[routes]]`` tables before expansion), what was expected, what came, and the nearest
  valid name.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from pydantic import ValidationError

from dtcp_bench.errors import RouteError, UnknownNameError, did_you_mean
from dtcp_bench.provenance import canonical_hash
from dtcp_bench.types import EdgeKey, JunctionKind, RoadOption, Weather
from dtcp_bench.world.route import (
    PlannedRoute,
    RouteRequest,
    edges_for_request,
    parse_route_request,
    plan_route,
)
from dtcp_bench.world.scenarios import SCENARIO_KINDS
from dtcp_bench.world.town import Town, list_towns, load_town

SUITES_DIR = Path(__file__).resolve().parents[2] / "routes"
DEFAULT_START_OFFSET = 5.0  # [m] into the first edge when a route sets no start_offset (the env's default)

TOP_LEVEL_KEYS = ("name", "description", "version", "defaults", "routes")
PATH_KEYS = ("start", "turns", "edges", "waypoints")
WEATHER_KEYS = ("weather", "repeat_weathers")
ROUTE_KEYS = (*RouteRequest.model_fields, "repeat_weathers")
DEFAULT_KEYS = tuple(k for k in ROUTE_KEYS if k not in ("id", *PATH_KEYS))
SCENARIO_KEYS = ("kind", "at", "params")
_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
# Town.route_from_turns / route_from_waypoints begin their ValueError messages "turns[k]" / "waypoints[k]"
_INDEXED_MESSAGE = re.compile(r"^(turns|waypoints)\[(\d+)\]")


class SuiteRoute(NamedTuple):
    """One route run of a suite: its (expanded) id and the request the environment resets with."""

    id: str
    request: RouteRequest


@dataclass(frozen=True)
class RouteSuite:
    """A parsed, validated suite. ``routes`` are in file order, weather repeats expanded in place."""

    name: str
    description: str
    version: int
    routes: tuple[SuiteRoute, ...]
    path: Path | None = None
    lengths: dict[str, float] = field(default_factory=dict, compare=False)  # [m] planned length per route id

    def __len__(self) -> int:
        return len(self.routes)

    def __iter__(self) -> Iterator[SuiteRoute]:
        return iter(self.routes)

    @property
    def ids(self) -> list[str]:
        return [r.id for r in self.routes]

    @property
    def towns(self) -> list[str]:
        return sorted({r.request.town or "" for r in self.routes})

    def route(self, route_id: str) -> RouteRequest:
        """The request of route ``route_id``; UnknownNameError (with the nearest id) when there is none."""
        for r in self.routes:
            if r.id == route_id:
                return r.request
        raise UnknownNameError("route", route_id, self.ids, where=f"suite {self.name!r}")


# ------------------------------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------------------------------


def list_suites(directory: Path = SUITES_DIR) -> list[str]:
    """Names of the shipped suites (``routes/*.toml``; the towns live in ``routes/towns/``)."""
    return sorted(p.stem for p in directory.glob("*.toml"))


def suite_path(name_or_path: str | Path, directory: Path = SUITES_DIR) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".toml" and path.exists():
        return path
    candidate = directory / f"{name_or_path}.toml"
    if not candidate.exists():
        raise UnknownNameError("route suite", str(name_or_path), list_suites(directory))
    return candidate


def load_suite(name_or_path: str | Path, directory: Path = SUITES_DIR) -> RouteSuite:
    """Load and validate a suite by name (``routes/NAME.toml``) or path. Raises RouteError naming the key."""
    path = suite_path(name_or_path, directory)
    try:
        raw = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise RouteError(path, "<file>", "a UTF-8 text file (TOML)", f"undecodable bytes ({exc})") from None
    except OSError as exc:
        raise RouteError(path, "<file>", "a readable TOML file", f"{type(exc).__name__}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise RouteError(path, "<file>", "valid TOML", str(exc)) from None
    return parse_suite_dict(raw, path)


def suite_hash(suite: RouteSuite) -> str:
    """sha256 of the canonical JSON of the parsed suite: name, version and every route run's full request.

    Stable across loads and machines; changes whenever a route would run differently (a scenario's default
    parameters included, since requests are dumped with defaults). The description is left out: editing prose
    must not invalidate an evaluator's resume.
    """
    canonical = {
        "name": suite.name,
        "version": suite.version,
        "routes": [[r.id, r.request.model_dump(mode="json")] for r in suite.routes],
    }
    return canonical_hash(canonical)


@dataclass(frozen=True)
class JunctionPass:
    """One junction a planned route drives through."""

    junction: str
    kind: JunctionKind
    turn: RoadOption  # LEFT / RIGHT / STRAIGHT (roundabouts: by entry and exit arm)
    s_enter: float  # [m] along the route where the junction's first edge starts
    s_exit: float  # [m] where the road after it starts


def route_junctions(town: Town, planned: PlannedRoute) -> list[JunctionPass]:
    """The junctions ``planned`` passes, in order, with the turn taken at each."""
    passes: list[JunctionPass] = []
    k = 0
    edges = planned.edges
    while k < len(edges):
        info = town.edges[edges[k]]
        if info.kind == "road" or info.junction is None:
            k += 1
            continue
        first = k
        while k < len(edges) and town.edges[edges[k]].junction == info.junction:
            k += 1
        s_enter = planned.edge_start_s(first)
        turn = RoadOption(int(planned.commands[planned.index_at(s_enter)]))
        passes.append(
            JunctionPass(
                info.junction, town.junctions[info.junction].kind, turn, s_enter, planned.edge_start_s(k)
            )
        )
    return passes


# ------------------------------------------------------------------------------------------------------------
# Validation
# ------------------------------------------------------------------------------------------------------------


def parse_suite_dict(raw: dict[str, Any], path: Path | str | None = None) -> RouteSuite:
    """Validate a suite given as the dict its TOML parses to."""
    file = str(path) if path is not None else None
    for key in raw:
        if key not in TOP_LEVEL_KEYS:
            raise RouteError(file, key, "a known top-level key", key, _unknown_hint(key, TOP_LEVEL_KEYS))
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise RouteError(file, "name", "the suite's name (a non-empty string)", name)
    if path is not None and name != Path(path).stem:
        raise RouteError(file, "name", f"the file's stem {Path(path).stem!r}", name)
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise RouteError(file, "description", "a string", description)
    version = raw.get("version", 1)
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise RouteError(file, "version", "an integer >= 1", version)
    defaults = _check_defaults(raw.get("defaults", {}), file)
    tables = raw.get("routes")
    if not isinstance(tables, list) or not tables:
        raise RouteError(file, "routes", "one or more [[routes]] tables", tables)
    routes: list[SuiteRoute] = []
    lengths: dict[str, float] = {}
    first_seen: dict[str, int] = {}
    for k, table in enumerate(tables):
        for suite_route, length in _parse_route(table, defaults, k, file):
            if suite_route.id in first_seen:
                raise RouteError(
                    file,
                    f"routes.{k}.id",
                    f"an id not already used (routes.{first_seen[suite_route.id]} has it)",
                    suite_route.id,
                )
            first_seen[suite_route.id] = k
            routes.append(suite_route)
            lengths[suite_route.id] = length
    return RouteSuite(name, description, version, tuple(routes), Path(path) if path else None, lengths)


def _unknown_hint(key: str, known: tuple[str, ...] | list[str]) -> str:
    return (did_you_mean(key, known) + f" Known keys: {sorted(known)}.").strip()


def _check_defaults(defaults: object, file: str | None) -> dict[str, Any]:
    if not isinstance(defaults, dict):
        raise RouteError(file, "defaults", "a table of route keys", defaults)
    for key in defaults:
        if key in ("id", *PATH_KEYS):
            raise RouteError(
                file, f"defaults.{key}", "a key every route can share (not id or the route's path)", key
            )
        if key not in DEFAULT_KEYS:
            raise RouteError(file, f"defaults.{key}", "a route key", key, _unknown_hint(key, DEFAULT_KEYS))
    checked = dict(defaults)
    if "repeat_weathers" in checked:
        _check_weathers(checked.pop("repeat_weathers"), file, "defaults.repeat_weathers")
    if "scenarios" in checked:
        checked["scenarios"] = _flatten_scenarios(checked["scenarios"], file, "defaults")
    parse_route_request(checked, file, "defaults")
    if "town" in checked:
        _check_town(checked["town"], file, "defaults.town")
    return dict(defaults)


def _check_weathers(value: object, file: str | None, key: str) -> list[str]:
    names = [w.value for w in Weather]
    if not isinstance(value, list) or not value:
        raise RouteError(file, key, f"a non-empty list of weathers from {names}", value)
    for i, w in enumerate(value):
        if w not in names:
            raise RouteError(file, f"{key}.{i}", f"a weather from {names}", w, did_you_mean(str(w), names))
        if w in value[:i]:
            raise RouteError(file, f"{key}.{i}", "each weather once", w)
    return list(value)


def _check_town(name: object, file: str | None, key: str) -> str:
    towns = list_towns()
    if name not in towns:
        raise RouteError(file, key, f"a shipped town, one of {towns}", name, did_you_mean(str(name), towns))
    return str(name)


def _flatten_scenarios(value: object, file: str | None, prefix: str) -> list[dict[str, Any]]:
    """Check ``[[...scenarios]]`` tables (kind, at, params) and flatten params into ScenarioSpec dicts."""
    if not isinstance(value, list):
        raise RouteError(file, f"{prefix}.scenarios", "a list of [[scenarios]] tables", value)
    out: list[dict[str, Any]] = []
    kinds = sorted(SCENARIO_KINDS)
    for i, sc in enumerate(value):
        key = f"{prefix}.scenarios.{i}"
        if not isinstance(sc, dict):
            raise RouteError(file, key, "a table with kind, at and optional params", sc)
        for k in sc:
            if k not in SCENARIO_KEYS:
                hint = " Scenario parameters go in `params = { ... }`."
                raise RouteError(
                    file, f"{key}.{k}", "one of kind, at, params", k, _unknown_hint(k, SCENARIO_KEYS) + hint
                )
        kind = sc.get("kind")
        if kind not in SCENARIO_KINDS:
            raise RouteError(
                file, f"{key}.kind", f"a scenario kind, one of {kinds}", kind, did_you_mean(str(kind), kinds)
            )
        if "at" not in sc:
            raise RouteError(file, f"{key}.at", "the scenario's position along the route [m]", None)
        params = sc.get("params", {})
        if not isinstance(params, dict):
            raise RouteError(file, f"{key}.params", "a table of scenario parameters", params)
        model = SCENARIO_KINDS[kind]
        allowed = [f for f in model.model_fields if f not in ("kind", "at")]
        for p in params:
            if p not in allowed:
                raise RouteError(
                    file, f"{key}.params.{p}", f"a parameter of {kind}", p, _unknown_hint(p, allowed)
                )
        flat = {"kind": kind, "at": sc["at"], **params}
        try:
            model.model_validate(flat)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(x) for x in err["loc"])
            sub = loc if loc in ("kind", "at") else f"params.{loc}"
            got = "<missing>" if err["type"] == "missing" else err.get("input")
            raise RouteError(file, f"{key}.{sub}", err["msg"], got) from None
        out.append(flat)
    return out


def _parse_route(
    table: object, defaults: dict[str, Any], k: int, file: str | None
) -> list[tuple[SuiteRoute, float]]:
    """The ``[[routes]]`` table ``k`` checked and merged with ``[defaults]``: one (route, planned length [m])
    per weather it repeats over. Raises RouteError naming the key."""
    prefix = f"routes.{k}"
    if not isinstance(table, dict):
        raise RouteError(file, prefix, "a [[routes]] table", table)
    for key in table:
        if key not in ROUTE_KEYS:
            raise RouteError(file, f"{prefix}.{key}", "a route key", key, _unknown_hint(key, ROUTE_KEYS))
    route_id = table.get("id")
    if not isinstance(route_id, str) or not _ID_PATTERN.match(route_id):
        raise RouteError(file, f"{prefix}.id", "an id of letters, digits, '_', '.' or '-'", route_id)
    # merge [defaults]; the weather keys and the scenarios list are each taken whole from one side
    origin: dict[str, str] = {}
    merged: dict[str, Any] = {}
    route_sets_weather = any(w in table for w in WEATHER_KEYS)
    for key, value in defaults.items():
        if key in WEATHER_KEYS and route_sets_weather:
            continue
        merged[key], origin[key] = value, "defaults"
    for key, value in table.items():
        merged[key], origin[key] = value, prefix
    if "weather" in table and "repeat_weathers" in table:
        raise RouteError(file, f"{prefix}.repeat_weathers", "either weather or repeat_weathers", "both")
    weathers: list[str | None]
    if "repeat_weathers" in merged:
        weathers = list(
            _check_weathers(
                merged.pop("repeat_weathers"), file, f"{origin['repeat_weathers']}.repeat_weathers"
            )
        )
    else:
        weathers = [None]
    if "scenarios" in merged:
        merged["scenarios"] = _flatten_scenarios(merged["scenarios"], file, origin["scenarios"])
    names = [w.value for w in Weather]
    if "weather" in merged and merged["weather"] not in names:
        got = merged["weather"]
        key = f"{origin['weather']}.weather"
        raise RouteError(file, key, f"a weather from {names}", got, did_you_mean(str(got), names))
    request = parse_route_request(merged, file, prefix)
    if request.town is None:
        raise RouteError(file, f"{prefix}.town", "a town (here or in [defaults])", None)
    town_name = _check_town(request.town, file, f"{origin['town']}.town")
    if request.weather is None and weathers == [None]:
        raise RouteError(file, f"{prefix}.weather", "a weather, or repeat_weathers", None)
    if not any(getattr(request, key) is not None for key in ("start", "edges", "waypoints")):
        raise RouteError(
            file, prefix, "a path: start (+ turns), edges or waypoints (random routes are not allowed)", None
        )
    town = load_town(town_name)
    edges = _route_edges(town, request, file, prefix)
    start_offset = request.start_offset if request.start_offset is not None else DEFAULT_START_OFFSET
    first_length = town.edges[edges[0]].length
    if start_offset >= first_length:
        raise RouteError(
            file,
            f"{prefix}.start_offset",
            f"less than the first edge's length {first_length:.1f} m",
            start_offset,
        )
    length = plan_route(town, edges, start_s=start_offset).length
    for i, sc in enumerate(request.scenarios):
        if sc.at > length:
            raise RouteError(
                file,
                f"{origin['scenarios']}.scenarios.{i}.at",
                f"at most the length of route {route_id!r} ({length:.1f} m)",
                sc.at,
            )
    out: list[tuple[SuiteRoute, float]] = []
    for weather in weathers:
        run_id = route_id if weather is None else f"{route_id}_{weather}"
        update: dict[str, Any] = {"id": run_id}
        if weather is not None:
            update["weather"] = Weather(weather)
        out.append((SuiteRoute(run_id, request.model_copy(update=update)), length))
    return out


def _route_edges(town: Town, request: RouteRequest, file: str | None, prefix: str) -> list[EdgeKey]:
    """The route's edges via edges_for_request, with errors pointed at the key that caused them."""
    if request.start is not None:
        start = tuple(request.start)
        info = town.edges.get(start)  # type: ignore[arg-type]
        if info is None or info.kind != "road":
            roads = [str(list(e)) for e in sorted(town.road_edges())]
            raise RouteError(
                file,
                f"{prefix}.start",
                f"a road edge of town {town.name!r}",
                list(start),
                did_you_mean(str(list(start)), roads),
            )
    try:
        edges = edges_for_request(town, request, np.random.default_rng(0), (0.0, 0.0), file, prefix)
    except RouteError as exc:
        match = _INDEXED_MESSAGE.match(str(exc.got))
        if exc.key != prefix or match is None:
            raise
        raise RouteError(file, f"{prefix}.{match[1]}.{match[2]}", exc.expected, exc.got) from None
    for i in range(1, len(edges)):
        if edges[i][0] != edges[i - 1][1]:
            raise RouteError(
                file, f"{prefix}.edges.{i}", f"an edge starting at node {edges[i - 1][1]!r}", list(edges[i])
            )
    return edges
