"""Background population of a RouteDrive episode: placing cars, cyclists, walkers and static obstacles at
reset, and clearing away (and replacing) those that left the town, crashed or got stuck."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from dtcp_bench.world.actors import Cyclist, Pedestrian, StaticObstacle, TownVehicle
from dtcp_bench.world.road import TownRoad
from dtcp_bench.world.town_model import Town

RESPAWN_CLEARANCE = 40.0  # [m] replacements for removed actors appear at least this far from the ego
STUCK_BEHIND_OBSTACLE_TIME = 5.0  # [s] stopped behind a static obstacle before a background car turns off
CRASH_CLEAR_TIME = 3.0  # [s] crashed background actors are removed (and replaced) after this


def spawn_background(
    road: TownRoad,
    town: Town,
    rng: np.random.Generator,
    counts: dict[str, int],
    clearance: float,
    new_id: Callable[[], int],
    obstacles: Sequence[dict[str, Any]] = (),
) -> None:
    """Place ``counts`` vehicles, cyclists and pedestrians where they keep clear of each other and at least
    ``clearance`` [m] from the ego, then the static ``obstacles``; actor ids come from ``new_id``."""
    road_edges = sorted(town.road_edges())
    taken: list[np.ndarray] = [road.ego.position.copy()]
    taken += [v.position.copy() for v in road.vehicles + road.objects if v is not road.ego]

    def free(p: np.ndarray, gap: float) -> bool:
        return bool(
            all(np.linalg.norm(p - q) > gap for q in taken[1:]) and np.linalg.norm(p - taken[0]) > clearance
        )

    for klass, count in ((TownVehicle, int(counts["vehicles"])), (Cyclist, int(counts["cyclists"]))):
        placed, tries = 0, 0
        while placed < count and tries < 30 * max(count, 1):
            tries += 1
            edge = road_edges[int(rng.integers(len(road_edges)))]
            lanes = town.network.graph[edge[0]][edge[1]]  # type: ignore[attr-defined]
            lane_id = len(lanes) - 1 if klass is Cyclist else int(rng.integers(len(lanes)))
            lane = lanes[lane_id]
            if lane.length < 20:
                continue
            s = float(rng.uniform(5.0, lane.length - 15.0))
            p = lane.position(s, 0.0)
            if not free(p, 20.0):
                continue
            speed = float(rng.uniform(0.3, 0.8)) * (lane.speed_limit or 10.0)
            v = klass(
                road,
                p,
                lane.heading_at(s),
                speed,
                target_lane_index=(*edge, lane_id),
                target_speed=min(
                    klass.DEFAULT_TARGET_SPEED * float(rng.uniform(0.85, 1.15)), lane.speed_limit or 10.0
                ),
                actor_id=new_id(),
            )
            v.route = [(*edge, lane_id)]
            road.vehicles.append(v)
            taken.append(p)
            placed += 1
    placed, tries = 0, 0
    n_walkers = int(counts["pedestrians"])
    while town.sidewalks and placed < n_walkers and tries < 30 * n_walkers:
        tries += 1
        sw = town.sidewalks[int(rng.integers(len(town.sidewalks)))]
        t = float(rng.uniform(0.1, 0.9))
        p = sw.start + t * (sw.end - sw.start)
        if not free(p, 2.0):
            continue
        placed += 1
        taken.append(p)
        ped = Pedestrian(road, p, actor_id=new_id(), speed=float(rng.uniform(1.0, 1.6)))
        road.pedestrians.plan_next(ped)
        road.vehicles.append(ped)
    for ob in obstacles:
        road.objects.append(
            StaticObstacle(
                road,
                np.array(ob["position"], float),
                float(ob.get("heading", 0.0)),
                float(ob.get("length", 2.0)),
                float(ob.get("width", 1.5)),
                actor_id=new_id(),
            )
        )


def sweep_background(road: TownRoad, town: Town) -> tuple[list[Any], int, int]:
    """(the road's vehicles that stay, background cars removed, walkers removed): a car leaves at a sink of
    the town, after a crash or when stuck behind an obstacle; a walker after a crash."""
    keep = []
    removed = removed_walkers = 0
    obstacles = [o for o in road.vehicles + road.objects if isinstance(o, StaticObstacle)]
    for v in road.vehicles:
        if isinstance(v, TownVehicle):
            info = town.edges.get((v.lane_index[0], v.lane_index[1]))
            at_sink = (
                info is not None
                and info.kind == "road"
                and v.lane_index[1] not in town.successors
                and v.lane.local_coordinates(v.position)[0] > v.lane.length - 3.0
            )
            if (
                at_sink
                or (v.crash_time is not None and road.time - v.crash_time > CRASH_CLEAR_TIME)
                or _stuck_behind_obstacle(road, v, obstacles)
            ):
                removed += 1
                continue
        elif (
            isinstance(v, Pedestrian)
            and v.crash_time is not None
            and road.time - v.crash_time > CRASH_CLEAR_TIME
        ):
            removed_walkers += 1
            continue
        keep.append(v)
    return keep, removed, removed_walkers


def _stuck_behind_obstacle(road: TownRoad, v: TownVehicle, obstacles: Sequence[StaticObstacle]) -> bool:
    """A background car queued behind a static obstacle turns off (is replaced elsewhere) after a while,
    as leaderboard traffic never queues behind scenario props; only the ego has to get past them.
    ``obstacles``: the road's static obstacles (without one within 20 m the neighbour search is skipped)."""
    if v.stopped_time < STUCK_BEHIND_OBSTACLE_TIME:
        return False
    if not any(np.linalg.norm(o.position - v.position) < 20.0 for o in obstacles):
        return False  # queued at a light or behind cars: no obstacle can be the car in front within 20 m
    front, _ = road.neighbour_vehicles(v, v.target_lane_index)
    if not isinstance(front, StaticObstacle):
        return False
    return bool(np.linalg.norm(front.position - v.position) < 20.0)
