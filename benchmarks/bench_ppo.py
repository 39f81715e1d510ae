"""PPO training throughput of the Roach expert: env steps per second with the speed layer on and off.

Run: ``python benchmarks/bench_ppo.py [--steps 2048] [--suite train] [--processes 1] [--json PATH]``.
Each setting trains a fresh PPO (Beta policy, DummyVecEnv with one env, one torch thread, rollout 512, 4
epochs) for ``--steps`` env steps after one warm-up rollout, and reports env steps / wall second of
``learn()`` (env stepping, BEV rendering, rule-based planner for the reward and gradient updates together).
``--processes 2`` runs that many independent trainings at once (the way to use the second core; SubprocVecEnv
is not faster here) and reports their sum. Prints each figure and the on/off ratio.
"""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import argparse
import json
import multiprocessing as mp
import time
from typing import Any


def _train_fps(args: tuple[bool, int, str, int]) -> float:
    fast_paths, steps, suite, seed = args
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from dtcp_bench.experts.roach.distributions import BetaActorCriticPolicy
    from dtcp_bench.experts.roach.env_wrapper import RoachEnv, RoachEnvConfig
    from dtcp_bench.experts.roach.train import policy_kwargs

    torch.set_num_threads(1)
    env = RoachEnv(RoachEnvConfig(suite=suite, env_config={"fast_paths": fast_paths}), seed=seed)
    vec = DummyVecEnv([lambda: env])
    model = PPO(
        BetaActorCriticPolicy,
        vec,
        n_steps=512,
        batch_size=256,
        n_epochs=4,
        policy_kwargs=policy_kwargs(),
        seed=seed,
        device="cpu",
    )
    model.learn(512)  # warm-up: town rasters, caches, first reset
    t0 = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2048, help="timed env steps per setting")
    parser.add_argument("--suite", default="train")
    parser.add_argument("--processes", type=int, default=1, help="independent trainings at once")
    parser.add_argument("--json", default=None, help="also write the figures here")
    args = parser.parse_args()
    result: dict[str, Any] = {"steps": args.steps, "suite": args.suite, "processes": args.processes}
    for fast in (True, False):
        jobs = [(fast, args.steps, args.suite, 2021 + k) for k in range(args.processes)]
        if args.processes == 1:
            fps = [_train_fps(jobs[0])]
        else:
            with mp.get_context("spawn").Pool(args.processes) as pool:
                fps = pool.map(_train_fps, jobs)
        key = "fast_paths_on" if fast else "fast_paths_off"
        result[key] = {"per_process": fps, "total": sum(fps)}
        print(f"{key}: {sum(fps):.0f} env steps/s ({args.processes} process(es): {[round(f) for f in fps]})")
    ratio = result["fast_paths_on"]["total"] / result["fast_paths_off"]["total"]
    result["ratio"] = ratio
    print(f"speed layer on/off: {ratio:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
