"""Generate the shipped route suites ``routes/{smoke,train,val,lav,lav-hard,lav-quick,select}.toml``.

The generated TOML is what ships (and what the evaluator hashes); this script only records how it was made.
Re-run from the repository root after changing a town or the placement rules, then review the diff:

    .venv/bin/python tools/make_suites.py            # rewrite the five files
    .venv/bin/python tools/make_suites.py --check    # exit 1 if a file would change

Paths are given as start road + turns. The lav paths are chosen by hand (below); the train/val paths are
picked deterministically from every turn sequence in the training towns (diverse lengths, new roads first,
val starting on roads no train route starts on). Scenarios are placed by rules that follow their
semantics in ``dtcp_bench.world.scenarios``:

* obstacle_in_lane, pedestrian_occluded, lead_vehicle_brake: the middle of a road stretch between junctions;
* cyclist_after_turn: on the road just before a left/right turn at a non-roundabout junction;
* red_light_runner: on the road before a signalised junction;
* unprotected_left_turn: before a left turn at a non-roundabout junction that has oncoming traffic;
* cut_in: the middle of a road stretch with two or more lanes;

every scenario at least ``MIN_GAP`` metres from the others on its route and clear of the route's ends.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import textwrap
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from dtcp_bench.types import EdgeKey, JunctionKind, RoadOption, Weather
from dtcp_bench.world.route import PlannedRoute, plan_route
from dtcp_bench.world.suite import DEFAULT_START_OFFSET, SUITES_DIR, JunctionPass, load_suite, route_junctions
from dtcp_bench.world.town import Town, list_towns, load_town

log = logging.getLogger("make_suites")

MIN_GAP = 40.0  # [m] at least, between two scenarios' ``at`` on one route
START_CLEAR = 40.0  # [m] no scenario before this (the ego is still accelerating)
END_CLEAR = 25.0  # [m] no scenario after route length minus this
JUNCTION_LEAD = 12.0  # [m] cyclist_after_turn / red_light_runner trigger point before the junction box
LEFT_TURN_LEAD = 30.0  # [m] unprotected_left_turn point before the junction box
MIN_STRETCH = 70.0  # [m] road stretches shorter than this get no mid-road scenario
WEATHERS = [w.value for w in Weather]
TURN_WORD = {RoadOption.LEFT: "left", RoadOption.RIGHT: "right", RoadOption.STRAIGHT: "straight"}
BASE_KINDS = ("obstacle_in_lane", "pedestrian_occluded", "cyclist_after_turn")
EXTRA_KINDS = ("red_light_runner", "unprotected_left_turn", "lead_vehicle_brake", "cut_in")


@dataclass(frozen=True)
class Path_:
    """A path as written in a suite: town, start road edge and turns."""

    id: str
    town: str
    start: EdgeKey
    turns: tuple[str, ...]


# The four held-out LAV-style paths (2 per held-out town), each ~0.9-1.45 km, every junction kind of its town.
LAV_PATHS = [
    Path_(
        "town05_west_loop",
        "town05_mixed",
        ("T_W.E.out", "H1.W.in"),
        ("right", "straight", "left", "left", "right", "left", "right", "right"),
    ),
    Path_(
        "town05_avenue_west",
        "town05_mixed",
        ("T_E.W.out", "H3.E.in"),
        ("straight", "left", "right", "straight", "right", "left"),
    ),
    Path_(
        "town06_spokes_southwest",
        "town06_ring",
        ("T_N.S.out", "R_NW.N.in"),
        ("left", "right", "right", "left", "right"),
    ),
    Path_(
        "town06_ring_east_south",
        "town06_ring",
        ("T_E.W.out", "R_NE.E.in"),
        ("left", "right", "left", "right", "right", "straight"),
    ),
]

SMOKE_PATHS = [
    Path_("smoke_town01_right", "town01_grid", ("T_W.E.out", "A1.W.in"), ("right",)),
    Path_("smoke_town02_right", "town02_stops", ("T_W.E.out", "N1.W.in"), ("right",)),
]


# ------------------------------------------------------------------------------------------------------------
# Route geometry
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Stretch:
    """A piece of road between junctions along a planned route."""

    s0: float  # [m]
    s1: float  # [m]
    lanes: int


@dataclass(frozen=True)
class Built:
    path: Path_
    town: Town
    planned: PlannedRoute
    junctions: list[JunctionPass]
    stretches: list[Stretch]

    @property
    def length(self) -> float:
        return self.planned.length


def build(path: Path_) -> Built:
    town = load_town(path.town)
    edges = town.route_from_turns(path.start, list(path.turns))
    planned = plan_route(town, edges, start_s=DEFAULT_START_OFFSET)
    stretches = []
    for k, key in enumerate(edges):
        info = town.edges[key]
        if info.kind == "road":
            lanes = len(town.network.graph[key[0]][key[1]])
            stretches.append(Stretch(planned.edge_start_s(k), planned.edge_start_s(k + 1), lanes))
    return Built(path, town, planned, route_junctions(town, planned), stretches)


def has_oncoming(town: Town, jp: JunctionPass, planned: PlannedRoute) -> bool:
    """Whether the junction has an arm opposite the ego's (oncoming traffic a left turn must yield to)."""
    k = planned.index_at(jp.s_enter)
    node = planned.edges[int(planned.edge_index[k])][0]
    return RoadOption.STRAIGHT in town.turn_options(node)


def describe(b: Built) -> str:
    kinds: dict[str, int] = {}
    for j in b.junctions:
        kinds[j.kind.value] = kinds.get(j.kind.value, 0) + 1
    steps = ", ".join(f"{j.junction} {j.kind.value} {TURN_WORD.get(j.turn, '?')}" for j in b.junctions)
    multi = sum(s.s1 - s.s0 for s in b.stretches if s.lanes >= 2)
    lanes = f"; {multi:.0f} m on 2-lane roads" if multi > 0 else ""
    return f"{b.path.town}, {b.length:.0f} m: {steps}{lanes}"


# ------------------------------------------------------------------------------------------------------------
# Scenario placement
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Placed:
    kind: str
    at: float
    note: str
    params: tuple[tuple[str, object], ...] = ()


def _free(at: float, placed: list[Placed], length: float) -> bool:
    if at < START_CLEAR or at > length - END_CLEAR:
        return False
    return all(abs(at - p.at) >= MIN_GAP for p in placed)


def _fit(lo: float, hi: float, prefer: float, placed: list[Placed], length: float) -> float | None:
    """The position nearest ``prefer`` in [lo, hi] that keeps MIN_GAP from the placed ones (1 m steps)."""
    candidates = [float(round(prefer))]
    for d in range(1, int(hi - lo) + 1):
        candidates += [float(round(prefer - d)), float(round(prefer + d))]
    for at in candidates:
        if lo <= at <= hi and _free(at, placed, length):
            return at
    return None


def _road_before(b: Built, jp: JunctionPass) -> Stretch | None:
    return next((s for s in b.stretches if abs(s.s1 - jp.s_enter) < 1.5), None)


def junction_candidates(b: Built, kind: str) -> Iterator[tuple[JunctionPass, Stretch, float]]:
    """(junction, road before it, preferred at) for every junction where ``kind`` makes sense."""
    for jp in b.junctions:
        road = _road_before(b, jp)
        if road is None:
            continue
        is_plain = jp.kind != JunctionKind.ROUNDABOUT
        turning = jp.turn in (RoadOption.LEFT, RoadOption.RIGHT)
        if (kind == "cyclist_after_turn" and is_plain and turning) or (
            kind == "red_light_runner" and jp.kind == JunctionKind.SIGNALISED
        ):
            yield jp, road, jp.s_enter - JUNCTION_LEAD
        elif (
            kind == "unprotected_left_turn"
            and is_plain
            and jp.turn == RoadOption.LEFT
            and has_oncoming(b.town, jp, b.planned)
        ):
            yield jp, road, jp.s_enter - LEFT_TURN_LEAD


def place_at_junctions(b: Built, kind: str, placed: list[Placed], limit: int = 99) -> None:
    n = 0
    for jp, road, prefer in junction_candidates(b, kind):
        if n >= limit:
            return
        at = _fit(road.s0 + 5.0, jp.s_enter - 3.0, prefer, placed, b.length)
        if at is not None:
            word = TURN_WORD.get(jp.turn, "")
            placed.append(Placed(kind, at, f"before the {word} turn at {jp.junction} ({jp.kind.value})"))
            n += 1


def place_mid_road(
    b: Built,
    kinds: list[str],
    placed: list[Placed],
    min_lanes: int = 1,
    min_stretch: float = MIN_STRETCH,
    limit: int = 99,
) -> None:
    """Cycle ``kinds`` over road stretches, one scenario at the middle of each stretch that has room."""
    k = n = 0
    for road in b.stretches:
        if n >= limit:
            return
        if road.lanes < min_lanes or road.s1 - road.s0 < min_stretch:
            continue
        mid = 0.5 * (road.s0 + road.s1)
        at = _fit(road.s0 + 20.0, road.s1 - 20.0, mid, placed, b.length)
        if at is None:
            continue
        kind = kinds[k % len(kinds)]
        params: tuple[tuple[str, object], ...] = ()
        if kind == "pedestrian_occluded" and k % 4 == 3:
            params = (("side", "left"),)
        lanes = f", {road.lanes}-lane road" if road.lanes > 1 else ""
        placed.append(Placed(kind, at, f"mid-road{lanes}", params))
        k += 1
        n += 1


def lav_scenarios(b: Built) -> list[Placed]:
    placed: list[Placed] = []
    place_at_junctions(b, "cyclist_after_turn", placed, limit=3)
    place_mid_road(b, ["obstacle_in_lane", "pedestrian_occluded"], placed)
    return sorted(placed, key=lambda p: p.at)


def lav_hard_scenarios(b: Built) -> list[Placed]:
    placed = lav_scenarios(b)
    place_at_junctions(b, "red_light_runner", placed)
    place_at_junctions(b, "unprotected_left_turn", placed)
    place_mid_road(b, ["cut_in"], placed, min_lanes=2, min_stretch=100.0)
    place_mid_road(b, ["lead_vehicle_brake"], placed, min_stretch=150.0, limit=2)
    return sorted(placed, key=lambda p: p.at)


def train_scenarios(b: Built, index: int) -> list[Placed]:
    placed: list[Placed] = []
    place_at_junctions(b, "cyclist_after_turn", placed, limit=1)
    start = ["obstacle_in_lane", "pedestrian_occluded"][index % 2]
    other = "pedestrian_occluded" if start == "obstacle_in_lane" else "obstacle_in_lane"
    place_mid_road(b, [start, other], placed, limit=2)
    extra = EXTRA_KINDS[index % len(EXTRA_KINDS)]
    if extra == "cut_in":
        place_mid_road(b, ["cut_in"], placed, min_lanes=2, min_stretch=100.0, limit=1)
    elif extra == "lead_vehicle_brake":
        place_mid_road(b, ["lead_vehicle_brake"], placed, min_stretch=150.0, limit=1)
    else:
        place_at_junctions(b, extra, placed, limit=1)
    return sorted(placed, key=lambda p: p.at)


# ------------------------------------------------------------------------------------------------------------
# Train / val path selection
# ------------------------------------------------------------------------------------------------------------


def all_paths(
    town: Town, lo: float, hi: float, max_turns: int = 8
) -> list[tuple[EdgeKey, tuple[str, ...], float]]:
    """Every (start, turns, edge length sum) with the sum in [lo, hi] and no junction visited twice."""
    out: list[tuple[EdgeKey, tuple[str, ...], float]] = []

    def rec(
        start: EdgeKey, turns: tuple[str, ...], last: EdgeKey, seen: frozenset[str], length: float
    ) -> None:
        if lo <= length <= hi and turns:
            out.append((start, turns, length))
        if length > hi or len(turns) >= max_turns:
            return
        options = town.turn_options(last[1])
        for option in sorted(options, key=int):
            seq = options[option]
            junction = town.edges[seq[0]].junction or ""
            if junction in seen:
                continue
            add = sum(town.edges[e].length for e in seq)
            rec(start, (*turns, TURN_WORD[option]), seq[-1], seen | {junction}, length + add)

    for start in sorted(town.road_edges()):
        rec(start, (), start, frozenset(), town.edges[start].length)
    return out


def pick_paths(
    town_name: str,
    bins: list[tuple[float, float]],
    used_starts: set[EdgeKey],
    used_paths: set[tuple[EdgeKey, tuple[str, ...]]],
    prefix: str,
) -> list[Path_]:
    """One path per length bin: prefer an unused start road, then the most roads not yet driven."""
    town = load_town(town_name)
    candidates = all_paths(town, min(lo for lo, _ in bins) - 20.0, max(hi for _, hi in bins) + 20.0)
    driven: set[EdgeKey] = set()
    chosen: list[Path_] = []
    for n, (lo, hi) in enumerate(bins):
        best: tuple[tuple[int, int, int], Path_, Built] | None = None
        for start, turns, approx in candidates:
            if start in used_starts or (start, turns) in used_paths or not lo - 30 <= approx <= hi + 30:
                continue
            path = Path_(f"{prefix}_{n:02d}", town_name, start, turns)
            b = build(path)
            if not lo <= b.length <= hi:
                continue
            roads = {e for e in b.planned.edges if town.edges[e].kind == "road"}
            turning = sum(j.turn != RoadOption.STRAIGHT for j in b.junctions)
            score = (len(roads - driven), turning, -len(roads & driven))
            if best is None or score > best[0]:
                best = (score, path, b)
        if best is None:
            raise RuntimeError(f"{town_name}: no path of {lo}-{hi} m left")
        _, path, b = best
        chosen.append(path)
        used_starts.add(path.start)
        used_paths.add((path.start, path.turns))
        driven |= {e for e in b.planned.edges if town.edges[e].kind == "road"}
    return chosen


# ------------------------------------------------------------------------------------------------------------
# TOML output
# ------------------------------------------------------------------------------------------------------------


def toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        return f"{v:.1f}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return str(v)


def route_block(b: Built, scenarios: list[Placed], extra: dict[str, object]) -> list[str]:
    comment = textwrap.wrap(describe(b), width=108, subsequent_indent="  ")
    lines = ["", *(f"# {line}" for line in comment), "[[routes]]", f"id = {toml_value(b.path.id)}"]
    lines.append(f"town = {toml_value(b.path.town)}")
    lines.append(f"start = {toml_value(list(b.path.start))}")
    lines.append(f"turns = {toml_value(list(b.path.turns))}")
    for key, value in extra.items():
        lines.append(f"{key} = {toml_value(value)}")
    for sc in scenarios:
        lines += [
            "",
            "[[routes.scenarios]]  # " + sc.note,
            f"kind = {toml_value(sc.kind)}",
            f"at = {sc.at:.1f}",
        ]
        if sc.params:
            lines.append("params = { " + ", ".join(f"{k} = {toml_value(v)}" for k, v in sc.params) + " }")
    return lines


def header(name: str, description: str, defaults: dict[str, object], comment: str) -> list[str]:
    lines = [f"# {part}" for line in comment.splitlines() for part in textwrap.wrap(line, width=108)]
    lines += [
        "# Generated by tools/make_suites.py; edit that script and re-run it rather than editing by hand.",
        f"name = {toml_value(name)}",
        f"description = {toml_value(description)}",
        "version = 1",
        "",
        "[defaults]",
    ]
    lines += [f"{k} = {toml_value(v)}" for k, v in defaults.items()]
    return lines


def summary(kind_counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {n}" for k, n in sorted(kind_counts.items()))


def count(all_scenarios: list[list[Placed]], repeat: int = 1) -> dict[str, int]:
    out: dict[str, int] = {}
    for scs in all_scenarios:
        for sc in scs:
            out[sc.kind] = out.get(sc.kind, 0) + repeat
    return out


def make_lav(hard: bool) -> str:
    built = [build(p) for p in LAV_PATHS]
    scenarios = [lav_hard_scenarios(b) if hard else lav_scenarios(b) for b in built]
    name = "lav-hard" if hard else "lav"
    what = (
        "LB 1.0 Scenarios 1/3/4 plus red-light runners, unprotected left turns, lead-vehicle braking and "
        "cut-ins"
        if hard
        else "LB 1.0 Scenarios 1, 3 and 4 (obstacle in lane, occluded pedestrian, cyclist after a turn)"
    )
    km = sum(b.length for b in built) * len(WEATHERS) / 1000.0
    comment = (
        f"LAV-style held-out suite: 4 paths x 4 weathers = 16 route runs ({km:.1f} km), town05_mixed and\n"
        f"town06_ring only, with {what}.\n"
        f"Scenario runs: {summary(count(scenarios, len(WEATHERS)))}."
    )
    lines = header(
        name,
        f"Held-out towns, 4 paths x 4 weathers (like LAV's routes_lav_valid.xml), {what}.",
        {"vehicles": 20, "cyclists": 2, "pedestrians": 12, "repeat_weathers": WEATHERS},
        comment,
    )
    for b, scs in zip(built, scenarios, strict=True):
        lines += route_block(b, scs, {})
    return "\n".join(lines) + "\n"


def make_lav_quick() -> str:
    """The four lav paths once each, one weather per path (the quick study's held-out suite)."""
    built = [build(p) for p in LAV_PATHS]
    scenarios = [lav_scenarios(b) for b in built]
    km = sum(b.length for b in built) / 1000.0
    what = "LB 1.0 Scenarios 1, 3 and 4 (obstacle in lane, occluded pedestrian, cyclist after a turn)"
    comment = (
        f"Quick held-out suite: the 4 lav paths once each, weathers rotated = 4 route runs ({km:.1f} km),\n"
        f"town05_mixed and town06_ring only, with {what}.\n"
        f"Scenario runs: {summary(count(scenarios))}."
    )
    lines = header(
        "lav-quick",
        f"The 4 lav paths once each (one weather per path): the quick study's held-out suite, {what}.",
        {"vehicles": 20, "cyclists": 2, "pedestrians": 12},
        comment,
    )
    for b, scs, weather in zip(built, scenarios, WEATHERS, strict=True):
        lines += route_block(b, scs, {"weather": weather})
    return "\n".join(lines) + "\n"


def make_smoke() -> str:
    built = [build(p) for p in SMOKE_PATHS]
    obstacle: list[Placed] = []
    place_mid_road(built[0], ["obstacle_in_lane"], obstacle, min_stretch=100.0, limit=1)
    scenarios = [obstacle, []]
    lines = header(
        "smoke",
        "Two short routes in training towns with light traffic, for CI.",
        {"vehicles": 4, "cyclists": 0, "pedestrians": 2},
        "Smoke suite: two ~200 m routes in training towns, one with an obstacle in the lane.",
    )
    for b, scs, weather in zip(built, scenarios, ["ClearNoon", "SoftRainDawn"], strict=True):
        lines += route_block(b, scs, {"weather": weather})
    return "\n".join(lines) + "\n"


SELECT_TOWNS = ["town07_boulevard", "town08_loop"]
SELECT_BINS: list[tuple[float, float]] = [(500, 750), (750, 1000), (1000, 1300)]


def make_select() -> str:
    """Checkpoint selection on towns neither trained on nor held out: 3 paths per selection town of
    lav-like length, lav's scenarios and traffic, weathers in rotation (the held-out towns' character:
    roundabouts, two-lane roads, 13.9-16.7 m/s limits, uncontrolled junctions)."""
    paths: list[Path_] = []
    for t in SELECT_TOWNS:
        paths += pick_paths(t, SELECT_BINS, set(), set(), f"select_{t.split('_')[0]}")
    built = [build(p) for p in paths]
    scenarios = [lav_scenarios(b) for b in built]
    km = sum(b.length for b in built) / 1000.0
    comment = (
        f"Selection suite: {len(built)} routes ({km:.1f} km) in the two selection towns (split = select),\n"
        "neither trained on nor held out, with LB 1.0 Scenarios 1, 3 and 4 and lav's traffic.\n"
        f"Scenario runs: {summary(count(scenarios))}."
    )
    lines = header(
        "select",
        "Selection towns only (not trained on, not held out): the closed-loop checkpoint selection suite.",
        {"vehicles": 20, "cyclists": 2, "pedestrians": 12},
        comment,
    )
    blocks = [
        route_block(b, scs, {"weather": WEATHERS[i % len(WEATHERS)]})
        for i, (b, scs) in enumerate(zip(built, scenarios, strict=True))
    ]
    # towns interleaved (route k of each town, then k + 1): the first n routes, as `--max-routes n` and the
    # study's select_max_routes take them, cover both towns; each route keeps its weather
    per_town = len(SELECT_BINS)
    assert len(blocks) == per_town * len(SELECT_TOWNS), "one path per length bin and town"
    for k in range(per_town):
        for t in range(len(SELECT_TOWNS)):
            lines += blocks[t * per_town + k]
    return "\n".join(lines) + "\n"


TRAIN_TOWNS = ["town01_grid", "town02_stops", "town03_arterial", "town04_suburb"]
TRAIN_BINS: list[tuple[float, float]] = [
    (300, 400),
    (400, 500),
    (500, 600),
    (600, 700),
    (700, 800),
    (800, 900),
    (450, 750),
]
VAL_BINS: list[tuple[float, float]] = [(350, 550), (550, 850)]


def make_train_val() -> tuple[str, str]:
    used_starts: dict[str, set[EdgeKey]] = {t: set() for t in TRAIN_TOWNS}
    used_paths: dict[str, set[tuple[EdgeKey, tuple[str, ...]]]] = {t: set() for t in TRAIN_TOWNS}
    out: list[str] = []
    for split, bins in (("train", TRAIN_BINS), ("val", VAL_BINS)):
        paths: list[Path_] = []
        for t in TRAIN_TOWNS:
            paths += pick_paths(t, bins, used_starts[t], used_paths[t], f"{split}_{t.split('_')[0]}")
        built = [build(p) for p in paths]
        scenarios = [train_scenarios(b, i) for i, b in enumerate(built)]
        km = sum(b.length for b in built) / 1000.0
        shortest, longest = min(b.length for b in built), max(b.length for b in built)
        comment = (
            f"{split.capitalize()} suite: {len(built)} routes ({km:.1f} km) in the four training towns, "
            f"weathers in rotation, lengths {shortest:.0f}-{longest:.0f} m.\n"
            f"Scenario runs: {summary(count(scenarios))}."
        )
        purpose = (
            "expert data collection" if split == "train" else "checkpoint selection (paths not in train)"
        )
        lines = header(
            split,
            f"Training towns only, for {purpose}; every route has background traffic and walkers.",
            {"vehicles": 12, "cyclists": 2, "pedestrians": 10},
            comment,
        )
        for i, (b, scs) in enumerate(zip(built, scenarios, strict=True)):
            extra: dict[str, object] = {"weather": WEATHERS[i % len(WEATHERS)]}
            if i % 3 == 0:
                extra["vehicles"] = 20  # denser traffic on every third route
            lines += route_block(b, scs, extra)
        out.append("\n".join(lines) + "\n")
    return out[0], out[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if a file would change")
    parser.add_argument("--out", type=Path, default=SUITES_DIR)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    assert set(TRAIN_TOWNS) <= set(list_towns())
    train, val = make_train_val()
    texts = {
        "smoke": make_smoke(),
        "train": train,
        "val": val,
        "lav": make_lav(hard=False),
        "lav-hard": make_lav(hard=True),
        "lav-quick": make_lav_quick(),
        "select": make_select(),
    }
    stale = []
    for name, text in texts.items():
        target = args.out / f"{name}.toml"
        if target.exists() and target.read_text() == text:
            continue
        stale.append(name)
        if not args.check:
            target.write_text(text)
            suite = load_suite(target)
            log.info("%s: %d route runs, %.1f km", name, len(suite), sum(suite.lengths.values()) / 1000.0)
    if args.check and stale:
        log.error("out of date: %s (re-run tools/make_suites.py)", ", ".join(stale))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
