"""PPO training throughput of the Roach expert: env steps per second with the speed layer on and off.

Run: ``python benchmarks/bench_ppo.py [--steps 2048] [--suite train] [--processes 1] [--envs 1] [--json P]``.
Each setting trains a fresh PPO (Beta policy, DummyVecEnv with one env, one torch thread, rollout 512, 4
epochs) for ``--steps`` env steps after one warm-up rollout, and reports env steps / wall second of
``learn()`` (env stepping, BEV rendering, rule-based planner for the reward and gradient updates together).
``--processes 2`` runs that many independent trainings at once (the way to use the second core; SubprocVecEnv
is not faster here) and reports their sum. ``--envs N`` (N > 1) adds a setting with N envs in each process's
DummyVecEnv (rollout 512 // N steps per env, the same 512 in all): the policy's forward pass while collecting
runs on N observations at once. Prints each figure, the on/off ratio, and the env alone (the
rule-based expert's actions, no policy or learning): the ceiling no PPO setting can pass.
"""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import argparse
import json
import multiprocessing as mp
import time
from typing import Any


def make_ppo(suite: str, seed: int, fast_paths: bool = True, envs: int = 1) -> Any:
    """The benchmarked setting: a fresh PPO (Beta policy, ``envs`` envs, one torch thread, rollout 512 in all,
    4 epochs), warmed up by one rollout (town rasters, caches, first reset)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from dtcp_bench.experts.roach.distributions import BetaActorCriticPolicy
    from dtcp_bench.experts.roach.env_wrapper import RoachEnv, RoachEnvConfig
    from dtcp_bench.experts.roach.train import policy_kwargs

    torch.set_num_threads(1)
    config = RoachEnvConfig(suite=suite, env_config={"fast_paths": fast_paths})
    made = [
        RoachEnv(config, seed=seed * 100 + k) if envs > 1 else RoachEnv(config, seed=seed)
        for k in range(envs)
    ]
    model = PPO(
        BetaActorCriticPolicy,
        DummyVecEnv([lambda e=e: e for e in made]),
        n_steps=512 // envs,
        batch_size=256,
        n_epochs=4,
        policy_kwargs=policy_kwargs(),
        seed=seed,
        device="cpu",
    )
    model.learn(512)
    return model


def _train_fps(args: tuple[bool, int, str, int, int]) -> float:
    fast_paths, steps, suite, seed, envs = args
    model = make_ppo(suite, seed, fast_paths, envs)
    t0 = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - t0)


def _env_fps(args: tuple[bool, int, str, int, int]) -> float:
    """The ceiling PPO cannot pass: RoachEnv steps/s alone (world, BEV, reward planner), no policy at all."""
    fast_paths, steps, suite, seed, _ = args
    from dtcp_bench.experts.roach.env_wrapper import RoachEnv, RoachEnvConfig

    env = RoachEnv(RoachEnvConfig(suite=suite, env_config={"fast_paths": fast_paths}), seed=seed)
    env.reset()
    for _ in range(256):  # warm-up, as for PPO
        env.step(env.expert_action)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.expert_action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t0)


def _run(fn: Any, jobs: list[tuple[bool, int, str, int, int]]) -> list[float]:
    if len(jobs) == 1:
        return [fn(jobs[0])]
    with mp.get_context("spawn").Pool(len(jobs)) as pool:
        return pool.map(fn, jobs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2048, help="timed env steps per setting")
    parser.add_argument("--suite", default="train")
    parser.add_argument("--processes", type=int, default=1, help="independent trainings at once")
    parser.add_argument("--envs", type=int, default=1, help="> 1: also time this many envs per process")
    parser.add_argument("--json", default=None, help="also write the figures here")
    args = parser.parse_args()
    result: dict[str, Any] = {"steps": args.steps, "suite": args.suite, "processes": args.processes}
    settings = [("fast_paths_on", True, 1), ("fast_paths_off", False, 1)]
    settings += [(f"fast_paths_on_{args.envs}_envs", True, args.envs)] if args.envs > 1 else []
    for key, fast, envs in settings:
        jobs = [(fast, args.steps, args.suite, 2021 + k, envs) for k in range(args.processes)]
        fps = _run(_train_fps, jobs)
        result[key] = {"per_process": fps, "total": sum(fps)}
        print(f"{key}: {sum(fps):.0f} env steps/s ({args.processes} process(es): {[round(f) for f in fps]})")
    env_fps = _run(_env_fps, [(True, args.steps, args.suite, 2021 + k, 1) for k in range(args.processes)])
    result["env_only"] = {"per_process": env_fps, "total": sum(env_fps)}
    print(
        f"env alone (speed layer on, no policy, no learning): {sum(env_fps):.0f} env steps/s; PPO reaches "
        f"{result['fast_paths_on']['total'] / sum(env_fps):.0%} of it"
    )
    ratio = result["fast_paths_on"]["total"] / result["fast_paths_off"]["total"]
    result["ratio"] = ratio
    print(f"speed layer on/off: {ratio:.2f}x")
    if args.envs > 1:
        batched = result[f"fast_paths_on_{args.envs}_envs"]["total"] / result["fast_paths_on"]["total"]
        result["envs_ratio"] = batched
        print(f"{args.envs} envs per process against 1: {batched:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
