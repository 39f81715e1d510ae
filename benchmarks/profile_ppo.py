"""Where a PPO env step of the Roach expert goes (issue 15): one training process under cProfile.

Run: ``python benchmarks/profile_ppo.py [--steps 2048] [--suite train]``. Trains a fresh PPO (Beta policy, one
env, one torch thread, rollout 512, 4 epochs: ``bench_ppo.py``'s setting) for ``--steps`` env steps after a
warm-up rollout, and splits the wall time of ``learn()`` into its parts by cumulative time:

- the world's step (``RouteDriveEnv.step``: traffic logic, physics, scoring hooks), the BEV raster
  (``RouteDriveEnv.bev``), the reward's shadow planner (``RuleBasedExpert.act``), the rest of the Roach
  wrapper's step (reward, measurements);
- the policy's forward passes while collecting the rollout, and the gradient updates (``PPO.train``);
- what is left (SB3's buffers and bookkeeping).

It prints each part's share, its ms per env step, and the env-steps/s one process would reach if that part
cost nothing (the profiler slows Python-heavy parts more than numeric ones, so shares are approximate).
"""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import argparse
import cProfile
import json
import pstats
import sys
import time
from pathlib import Path
from typing import Any

PARTS = {  # name: (file suffix, function name)
    "world step": ("dtcp_bench/world/env.py", "step"),
    "BEV raster": ("dtcp_bench/world/env.py", "bev"),
    "reward's shadow planner": ("dtcp_bench/experts/rule_based.py", "act"),
    "Roach wrapper step": ("dtcp_bench/experts/roach/env_wrapper.py", "step"),
    "rollout collection": ("stable_baselines3/common/on_policy_algorithm.py", "collect_rollouts"),
    "policy forward (rollout)": ("stable_baselines3/common/policies.py", "forward"),
    "gradient updates": ("stable_baselines3/ppo/ppo.py", "train"),
}


def _cumulative(stats: pstats.Stats, suffix: str, name: str) -> float:
    """The largest cumulative time of a function ``name`` in a file ending in ``suffix`` (the outermost one
    where a file defines two of that name, one calling the other)."""
    best = 0.0
    for (file, _, func), (_, _, _, ct, _) in stats.stats.items():  # type: ignore[attr-defined]
        if func == name and file.replace("\\", "/").endswith(suffix):
            best = max(best, ct)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2048)
    parser.add_argument("--suite", default="train")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parent))  # the benchmarks folder is not a package
    from bench_ppo import make_ppo

    model = make_ppo(args.suite, seed=2021)
    profiler = cProfile.Profile()
    t0 = time.perf_counter()
    profiler.enable()
    model.learn(args.steps, reset_num_timesteps=False)
    profiler.disable()
    wall = time.perf_counter() - t0
    stats = pstats.Stats(profiler)
    learn = _cumulative(stats, "stable_baselines3/common/on_policy_algorithm.py", "learn") or wall
    got = {name: _cumulative(stats, *where) for name, where in PARTS.items()}
    parts: dict[str, float] = {
        "world step": got["world step"],
        "BEV raster": got["BEV raster"],
        "reward's shadow planner": got["reward's shadow planner"],
        "Roach wrapper, the rest (reward, measurements)": max(
            got["Roach wrapper step"]
            - got["world step"]
            - got["BEV raster"]
            - got["reward's shadow planner"],
            0.0,
        ),
        "policy forward (rollout)": got["policy forward (rollout)"],
        "gradient updates": got["gradient updates"],
    }
    parts["SB3 bookkeeping, the rest"] = max(learn - sum(parts.values()), 0.0)
    steps = args.steps
    print(
        f"PPO learn(): {steps} env steps in {wall:.1f} s under the profiler ({steps / wall:.0f} env steps/s)"
    )
    print(f"{'part':<48} {'share':>6} {'ms/step':>8} {'steps/s if free':>16}")
    result: dict[str, Any] = {"steps": steps, "wall_s": wall, "parts": {}}
    for name, seconds in parts.items():
        share = seconds / learn
        free = steps / max(learn - seconds, 1e-9)
        print(f"{name:<48} {100 * share:5.1f}% {1000 * seconds / steps:8.2f} {free:16.0f}")
        result["parts"][name] = {"seconds": seconds, "share": share, "steps_per_s_if_free": free}
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
