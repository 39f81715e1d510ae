"""Graph-level checks of a town file that its schema cannot express: dangling or diagonal roads, arms used
twice, roundabout rings too small for their arms, overlapping junctions."""

from __future__ import annotations

import math
from pathlib import Path

from dtcp_bench.errors import TownError, did_you_mean
from dtcp_bench.types import JunctionKind
from dtcp_bench.world.town_layout import (
    CROSSWALK_WIDTH,
    MIN_ROAD_LENGTH,
    STOP_LINE_GAP,
    arm_of,
    junction_size,
    roundabout_entry_radius,
)
from dtcp_bench.world.town_schema import TownSpec


def validate_town(spec: TownSpec, path: Path | str | None = None) -> None:
    """Graph-level checks pydantic cannot express. Raises TownError naming the key."""
    ids = [j.id for j in spec.junctions]
    seen: set[str] = set()
    for k, jid in enumerate(ids):
        if jid in seen:
            raise TownError(path, f"junctions.{k}.id", "a unique junction id", jid)
        seen.add(jid)
    arms = _check_roads(spec, path)
    _check_arm_counts(spec, arms, path)
    _check_rings(spec, arms, path)  # before junction_size, which needs the ring clear of every arm
    sizes = {
        j.id: junction_size(spec, j, [spec.roads[r].lanes for r in arms[j.id].values()])
        for j in spec.junctions
    }
    _check_spacing(spec, sizes, path)


def _check_roads(spec: TownSpec, path: Path | str | None) -> dict[str, dict[str, int]]:
    """Every road joins two distinct junctions of the town along an axis, each by an arm no other road uses;
    the arms of each junction (direction -> road index)."""
    ids = [j.id for j in spec.junctions]
    by_id = {j.id: j for j in spec.junctions}
    arms: dict[str, dict[str, int]] = {j: {} for j in ids}
    for k, road in enumerate(spec.roads):
        for end, name in (("from", road.from_), ("to", road.to)):
            if name not in by_id:
                raise TownError(
                    path,
                    f"roads.{k}.{end}",
                    "the id of a junction in this town",
                    name,
                    "Dangling road." + did_you_mean(name, ids),
                )
        if road.from_ == road.to:
            raise TownError(path, f"roads.{k}.to", "a junction other than 'from'", road.to)
        a, b = by_id[road.from_], by_id[road.to]
        if abs(a.x - b.x) < 1e-6 and abs(a.y - b.y) < 1e-6:
            raise TownError(
                path,
                f"roads.{k}",
                "a road of non-zero length (its two junctions at different places)",
                f"{a.id!r} and {b.id!r} both at ({a.x}, {a.y})",
            )
        arm = arm_of(a, b)
        if arm is None:
            raise TownError(
                path,
                f"roads.{k}",
                "an axis-aligned road (equal x or equal y at both ends)",
                f"({a.x}, {a.y}) -> ({b.x}, {b.y})",
            )
        back = {"E": "W", "W": "E", "N": "S", "S": "N"}[arm]
        for jid, end_arm in ((road.from_, arm), (road.to, back)):
            if end_arm in arms[jid]:
                other = arms[jid][end_arm]
                raise TownError(
                    path,
                    f"roads.{k}",
                    f"at most one road leaving junction {jid!r} towards {end_arm}",
                    f"roads.{other} and roads.{k} both do",
                )
            arms[jid][end_arm] = k
    return arms


def _check_arm_counts(spec: TownSpec, arms: dict[str, dict[str, int]], path: Path | str | None) -> None:
    """A terminal has exactly one road, any other junction at least two."""
    for k, j in enumerate(spec.junctions):
        n = len(arms[j.id])
        if j.kind == JunctionKind.TERMINAL and n != 1:
            raise TownError(path, f"junctions.{k}", "a terminal with exactly one road", f"{n} roads")
        if j.kind != JunctionKind.TERMINAL and n < 2:
            raise TownError(path, f"junctions.{k}", "a junction with at least two roads", f"{n} road(s)")


def _check_rings(spec: TownSpec, arms: dict[str, dict[str, int]], path: Path | str | None) -> None:
    """Each roundabout's ring clears its widest arm and leaves every arm an entry arc of at least a lane
    width."""
    for k, j in enumerate(spec.junctions):
        if j.kind != JunctionKind.ROUNDABOUT:
            continue
        outer = j.ring_radius + (j.ring_lanes - 1) * spec.lane_width
        arm_lanes = {arm: spec.roads[r].lanes for arm, r in arms[j.id].items()}
        clear = outer > max(arm_lanes.values()) * spec.lane_width
        x_k = junction_size(spec, j, list(arm_lanes.values())) if clear else 0.0
        for arm, n in arm_lanes.items():
            o = (n - 0.5) * spec.lane_width
            if x_k == 0.0 or roundabout_entry_radius(x_k, o, outer) < spec.lane_width:
                raise TownError(
                    path,
                    f"junctions.{k}.ring_radius",
                    f"a ring wide enough for the {n}-lane arm {arm} (entry arc radius >= lane width)",
                    j.ring_radius,
                )


def _check_spacing(spec: TownSpec, sizes: dict[str, float], path: Path | str | None) -> None:
    """Junction boxes (half-sizes ``sizes``) leave MIN_ROAD_LENGTH of road between them and never overlap."""
    ids = [j.id for j in spec.junctions]
    by_id = {j.id: j for j in spec.junctions}
    for k, road in enumerate(spec.roads):
        a, b = by_id[road.from_], by_id[road.to]
        length = math.hypot(b.x - a.x, b.y - a.y)
        free = length - sizes[a.id] - sizes[b.id] - 2 * (CROSSWALK_WIDTH + STOP_LINE_GAP)
        if free < MIN_ROAD_LENGTH:
            raise TownError(
                path,
                f"roads.{k}",
                f"junctions far enough apart to leave {MIN_ROAD_LENGTH:.0f} m of road between their boxes",
                f"{a.id!r} and {b.id!r} are {length:.1f} m apart (overlapping junctions)",
            )
    for i, a in enumerate(spec.junctions):
        for b in spec.junctions[i + 1 :]:
            gap = max(abs(a.x - b.x), abs(a.y - b.y))
            if gap < sizes[a.id] + sizes[b.id] + 1.0:
                raise TownError(
                    path,
                    f"junctions.{ids.index(b.id)}",
                    f"a junction clear of {a.id!r} (boxes must not overlap)",
                    f"{b.id!r} at ({b.x}, {b.y}), {gap:.1f} m from ({a.x}, {a.y})",
                )
