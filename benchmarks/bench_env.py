"""RouteDrive speed on a held-out-town scene: the speed layer against stock highway-env code, and the camera
against highway-env's own viewer, each pair measured in the same run on the same scene.

Run: ``python benchmarks/bench_env.py [--town NAME] [--steps N] [--repeats R] [--json PATH]``.
The scene: ego on a random route, 20 background cars, 2 cyclists, 12 walkers, the town's traffic lights.
"""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from dtcp_bench.world.env import RouteDriveEnv

SCENE = {"vehicles": 20, "cyclists": 2, "pedestrians": 12}
HELD_OUT_TOWNS = ("town05_mixed", "town06_ring")


def drive(env: RouteDriveEnv, steps: int, seed: int) -> float:
    """Seconds for ``steps`` policy steps with a fixed gentle action sequence."""
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = np.stack(
        [rng.uniform(0.2, 0.5, steps), np.zeros(steps), rng.uniform(-0.03, 0.03, steps)], axis=1
    )
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset(seed=seed)
    return time.perf_counter() - start


def bench_simulation(town: str, steps: int, repeats: int, seed: int) -> dict[str, float]:
    result = {}
    for label, fast in (("stock", False), ("fast", True)):
        env = RouteDriveEnv(config={"town": town, "render_camera": False, "fast_paths": fast, **SCENE})
        best = min(drive(env, steps, seed) for _ in range(repeats))
        result[label] = steps / best
        env.close()
    result["ratio"] = result["fast"] / result["stock"]
    return result


def bench_camera(town: str, steps: int, repeats: int, seed: int) -> dict[str, float]:
    """Camera (RGB + semantic + instance + weather, 128²) vs highway-env's EnvViewer (RGB, 128²)."""
    env = RouteDriveEnv(
        config={
            "town": town,
            "render_camera": False,
            "screen_width": 128,
            "screen_height": 128,
            "scaling": 3.0,
            **SCENE,
        },
        render_mode="rgb_array",
    )
    cam_times, viewer_times = [], []
    for _ in range(repeats):
        # two identical drives (same seed, same actions, so the same scenes): one renders the camera, one the
        # viewer, so neither renderer's caches are disturbed by the other's
        for renderer, times in (("camera", cam_times), ("viewer", viewer_times)):
            env.reset(seed=seed)
            elapsed = 0.0
            for _ in range(steps):
                env.step(np.array([0.3, 0.0, 0.0]))
                t0 = time.perf_counter()
                if renderer == "camera":
                    frame = env.camera_frame()
                    ok = frame.rgb.shape == (128, 128, 3)
                else:
                    image = env.render()
                    ok = image is not None and image.shape[:2] == (128, 128) and image.max() > 0
                elapsed += time.perf_counter() - t0
                assert ok
            times.append(elapsed)
    env.close()
    cam_fps, viewer_fps = steps / min(cam_times), steps / min(viewer_times)
    return {"camera_fps": cam_fps, "envviewer_fps": viewer_fps, "ratio": cam_fps / viewer_fps}


def bench_full_step(town: str, steps: int, repeats: int, seed: int) -> dict[str, float]:
    env = RouteDriveEnv(config={"town": town, **SCENE})
    best = min(drive(env, steps, seed) for _ in range(repeats))
    env.close()
    return {"steps_per_s": steps / best}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--town", default="town05_mixed", help="a held-out town by default")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    logging.getLogger("highway_env").setLevel(logging.ERROR)
    sim = bench_simulation(args.town, args.steps, args.repeats, args.seed)
    print(
        f"RouteDrive simulation on {args.town} (ego + {sum(SCENE.values())} actors, lights), policy steps/s, "
        f"min of {args.repeats}:"
    )
    print(
        f"  stock highway-env paths {sim['stock']:8.1f}   speed layer {sim['fast']:8.1f}"
        f"   ratio {sim['ratio']:.1f}x"
    )
    cams = {}
    for town in dict.fromkeys([args.town, *HELD_OUT_TOWNS]):
        cam = cams[town] = bench_camera(town, args.steps, args.repeats, args.seed)
        print(f"Camera 128x128 on the same kind of scene in {town}, inside the env loop, frames/s:")
        print(
            f"  highway-env EnvViewer (RGB) {cam['envviewer_fps']:8.1f}   dtcp camera "
            f"(RGB+semantic+instance+weather) {cam['camera_fps']:8.1f}   ratio {cam['ratio']:.1f}x"
        )
    full = bench_full_step(args.town, args.steps, args.repeats, args.seed)
    print(f"Full RouteDrive step with the camera observation: {full['steps_per_s']:.1f} steps/s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"town": args.town, "simulation": sim, "camera": cams, "full_step": full}, indent=1)
        )


if __name__ == "__main__":
    main()
