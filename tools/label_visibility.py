"""Can the student see what the expert reacts to? A measurement for choosing the camera's field of view.

Drives the rule-based expert over routes of a suite and, at every frame where it brakes or holds the brake
because of something (a red or yellow light, a stop sign, a vehicle, cyclist, pedestrian or obstacle in its
corridor), checks whether that cause is in the student's camera image, for several camera geometries
rendered from the same scene: the actor by its exact instance id in the instance map, a light by its
signal's colour class, a stop sign by its painted line. Yielding at junctions names no single actor and is
counted apart. Prints one table: per reason, the share of those frames whose cause is visible.

    .venv/bin/python tools/label_visibility.py --suite train --routes 8 --seed 0
"""

from __future__ import annotations

import argparse
import os
import sys
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


@dataclass(frozen=True)
class Geometry:
    name: str
    width: int
    height: int
    pixels_per_metre: float
    ego_row_fraction: float

    def describe(self) -> str:
        forward = self.height * self.ego_row_fraction / self.pixels_per_metre
        half_width = self.width / 2 / self.pixels_per_metre
        size = f"{self.height}x{self.width} px, {self.pixels_per_metre} px/m"
        return f"{size}: {forward:.0f} m ahead, ±{half_width:.0f} m"


GEOMETRIES = (
    Geometry("128x128 (before)", 128, 128, 3.0, 0.8),
    Geometry("144x96", 96, 144, 3.0, 0.9),
    Geometry("160x128", 128, 160, 3.0, 0.9),
)


def main(argv: list[str] | None = None) -> int:
    from dtcp_bench.data.collect import plan
    from dtcp_bench.experts.rule_based import RuleBasedExpert
    from dtcp_bench.rollout.scorer import RouteScorer
    from dtcp_bench.sensors.camera import LIGHT_CLASS, Camera, CameraConfig
    from dtcp_bench.types import LightState, SemanticClass
    from dtcp_bench.world.env import RouteDriveEnv
    from dtcp_bench.world.suite import load_suite

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--suite", default="train")
    parser.add_argument("--routes", type=int, default=8, help="episodes, spread over the suite's towns")
    parser.add_argument("--seed", type=int, default=0, help="collection seed of the episodes")
    args = parser.parse_args(argv)

    suite = load_suite(args.suite)
    tasks = plan(suite, args.routes, args.seed)
    env = RouteDriveEnv()
    expert = RuleBasedExpert()
    seen: dict[str, dict[str, list[bool]]] = {g.name: defaultdict(list) for g in GEOMETRIES}
    light_classes = {int(LIGHT_CLASS[LightState.RED]), int(LIGHT_CLASS[LightState.YELLOW])}
    for task in tasks:
        obs, _ = env.reset(seed=task.episode_seed, options={"route": task.request})
        scorer = RouteScorer(env)
        expert.reset(seed=task.episode_seed)
        cameras = {
            g.name: Camera(env.town, CameraConfig(g.width, g.height, g.pixels_per_metre, g.ego_row_fraction))
            for g in GEOMETRIES
        }
        max_steps = scorer.max_steps(float(env.config["policy_frequency"]))
        while not scorer.done and scorer.steps < max_steps:
            action = expert.act({**obs, "privileged": env.privileged(bev=False)})
            reason = str(expert.debug.get("reason", ""))
            if action[1] > 0 and not reason.startswith(("limit", "curve", "passing")):
                kind = reason.split(":")[1] if reason.startswith("actor:") else reason.split(":")[0]
                kind = {"red_late": "red", "stop_sign_hold": "stop_sign"}.get(kind, kind)
                scene = env.scene()
                for name, camera in cameras.items():
                    frame = camera.render_clear(scene)
                    if reason.startswith("actor:"):
                        visible = bool(np.any(frame.instance == int(reason.split(":")[2])))
                    elif kind in ("red", "yellow"):
                        visible = bool(np.isin(frame.semantic, list(light_classes)).any())
                    elif kind == "stop_sign":
                        visible = bool(np.any(frame.semantic == int(SemanticClass.STOP_MARKING)))
                    else:  # yield: no single cause to look for
                        visible = False
                    seen[name][kind].append(visible)
            obs, _, _, _, info = env.step(np.asarray(action, dtype=np.float64))
            scorer.update(info.get("events", ()))
        print(f"{task.route_id}: {scorer.steps} steps", file=sys.stderr)

    kinds = sorted({k for table in seen.values() for k in table})
    print(
        f"\n{len(tasks)} episodes of {args.suite} (collection seed {args.seed}); frames where the expert "
        "brakes "
        "for a cause, and the share of them whose cause is in the camera image:\n"
    )
    print(
        "| camera | "
        + " | ".join(f"{k} ({len(seen[GEOMETRIES[0].name][k])})" for k in kinds)
        + " | all but yield |"
    )
    print("|---" * (len(kinds) + 2) + "|")
    for g in GEOMETRIES:
        table = seen[g.name]
        cells = [f"{100 * np.mean(table[k]):.0f} %" if table[k] else "-" for k in kinds]
        rest = [v for k in kinds if k != "yield" for v in table[k]]
        print(f"| {g.name}: {g.describe()} | " + " | ".join(cells) + f" | {100 * np.mean(rest):.0f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
