"""Stock highway-env versus the speed layer (dtcp_bench.world.fast): ms per simulated frame, same run.

Scenes: stock envs at 10/10 Hz with their road switched by ``with_fast_paths`` (timing ``env.step``, one frame
each, observation included), and IDM traffic on a town (timing ``road.act(); road.step(dt)``). Each figure is
the minimum over repeats; every pair of runs is also checked for bitwise-identical vehicle states.

    .venv/bin/python benchmarks/bench_fast_paths.py [--repeats 3] [--frames 100]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle

from dtcp_bench.world.fast import FastRoad, with_fast_paths
from dtcp_bench.world.network import TownNetwork
from dtcp_bench.world.town import Town, list_towns, load_town

DT = 0.1  # [s] 10 Hz simulation


class BenchIDM(IDMVehicle):
    """Pinned IDM parameters (stock intersection envs rewrite IDMVehicle's class globals)."""

    DISTANCE_WANTED = 10.0
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -5.0


def state(road: Road) -> np.ndarray:
    return np.array([[*v.position, v.heading, v.speed] for v in road.vehicles], dtype=float)


def env_scene(env_id: str, config: dict) -> Callable[[bool, int], tuple[float, list[np.ndarray]]]:
    def run(fast: bool, frames: int) -> tuple[float, list[np.ndarray]]:
        env = gym.make(env_id, config={**config, "simulation_frequency": 10, "policy_frequency": 10})
        env.reset(seed=0)
        road = env.unwrapped.road
        if fast:
            with_fast_paths(road)
        env.action_space.seed(0)
        actions = [env.action_space.sample() for _ in range(frames)]
        trajectory = []
        elapsed = 0.0
        for action in actions:
            t0 = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            elapsed += time.perf_counter() - t0
            trajectory.append(state(road))
            if terminated or truncated:
                break
        env.close()
        return elapsed / len(trajectory) * 1e3, trajectory

    return run


def town_scene(town: Town, n_vehicles: int) -> Callable[[bool, int], tuple[float, list[np.ndarray]]]:
    def run(fast: bool, frames: int) -> tuple[float, list[np.ndarray]]:
        network = TownNetwork()
        for _from, tos in town.network.graph.items():  # type: ignore[attr-defined]
            for _to, lanes in tos.items():
                for lane in lanes:
                    network.add_lane(_from, _to, lane)
        network.fast_paths = fast
        road = (FastRoad if fast else Road)(network=network, np_random=np.random.RandomState(0))
        rng = np.random.RandomState(0)
        edges, nodes = town.road_edges(), sorted(network.graph)
        placed: list[np.ndarray] = []
        while len(road.vehicles) < n_vehicles:
            _from, _to = edges[rng.randint(len(edges))]
            lanes = network.graph[_from][_to]
            lane = lanes[rng.randint(len(lanes))]
            s = rng.uniform(5.0, max(lane.length - 5.0, 6.0))
            p = lane.position(s, 0.0)
            if any(np.linalg.norm(p - q) < 12.0 for q in placed):
                continue
            placed.append(p)
            v = BenchIDM(road, p, heading=lane.heading_at(s), speed=rng.uniform(2.0, 10.0))
            v.plan_route_to(nodes[rng.randint(len(nodes))])
            road.vehicles.append(v)
        all_lanes = network.lanes_list()
        road.objects += [
            Obstacle(road, all_lanes[rng.randint(len(all_lanes))].position(8.0, 0.0)) for _ in range(2)
        ]
        trajectory = []
        elapsed = 0.0
        for _ in range(frames):
            t0 = time.perf_counter()
            road.act()
            road.step(DT)
            elapsed += time.perf_counter() - t0
            trajectory.append(state(road))
        return elapsed / frames * 1e3, trajectory

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--frames", type=int, default=100, help="frames per run")
    parser.add_argument("--town", default="grid_town" if "grid_town" in list_towns() else "town01_grid")
    args = parser.parse_args()
    town = load_town(args.town)
    n_lanes = len(town.network.lanes_list())  # type: ignore[attr-defined]
    scenes = {
        "highway-v0, 25 vehicles": env_scene("highway-v0", {"vehicles_count": 25}),
        "highway-v0, 50 vehicles": env_scene("highway-v0", {"vehicles_count": 50}),
        "intersection-v1": env_scene("intersection-v1", {}),
        f"{args.town} ({n_lanes} lanes), 15 IDM": town_scene(town, 15),
        f"{args.town} ({n_lanes} lanes), 25 IDM": town_scene(town, 25),
    }
    saved = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}
    print(f"{'scene':<40} {'stock ms/frame':>15} {'fast ms/frame':>14} {'speedup':>8}  identical")
    for name, run in scenes.items():
        stock_ms, fast_ms, identical = [], [], True
        for _ in range(args.repeats):
            ms, stock_traj = run(False, args.frames)
            stock_ms.append(ms)
            ms, fast_traj = run(True, args.frames)
            fast_ms.append(ms)
            identical &= len(stock_traj) == len(fast_traj) and all(
                np.array_equal(a, b) for a, b in zip(stock_traj, fast_traj, strict=False)
            )
        for k, v in saved.items():  # intersection-v1 rewrites IDMVehicle's globals
            setattr(IDMVehicle, k, v)
        s, f = min(stock_ms), min(fast_ms)
        print(f"{name:<40} {s:>15.2f} {f:>14.2f} {s / f:>7.2f}x  {identical}")


if __name__ == "__main__":
    main()
