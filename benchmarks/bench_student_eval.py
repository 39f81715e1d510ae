"""Closed-loop speed of a student: route steps per second (env + scorer + agent) on one core, the code before
issue 14 against lockstep evaluation, measured in the same run.

Run: ``python benchmarks/bench_student_eval.py [--steps 600] [--width 8] [--suite lav-quick]``.

- *before*: what evaluating a student cost before: one route at a time, one batch-1 forward per step with
  the control branch's four future steps (training signal only), image normalised per frame;
- *sequential*: one route at a time with today's agent (step 0 only, ``batch_width`` 1);
- *lockstep*: ``--width`` routes in lockstep on one core, one batched forward per tick
  (``TCPAgent(batch_width=K)``, what ``evaluate`` does for such a spec); and the same with the forward pass in
  bfloat16 (``bf16 = true``, fast on CPUs with AMX; skipped on a CPU without native bfloat16, where it is
  emulated and slow).

The network is the default TCP at random initialisation (its cost does not depend on its weights); routes are
the suite's first ones, with their traffic and scenarios, driven for ``--steps`` ticks each by the agent (a
random network drives badly, so a route may end early: the figure counts the ticks actually stepped).
"""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from machine import describe, line  # the benchmarks folder is not a package: scripts run from it

from dtcp_bench.data.dataset import command_one_hot
from dtcp_bench.policy.agent import TCPAgent
from dtcp_bench.train.loop import native_bf16


class BeforeAgent(TCPAgent):
    """TCPAgent as it drove before issue 14: a batch-1 forward with the future control steps, the image
    normalised per frame in the default memory layout."""

    def __init__(self, checkpoint: Path) -> None:
        super().__init__(checkpoint)
        self.model.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]

    @torch.no_grad()
    def predict_batch(self, observations: Any) -> Any:
        (obs,) = observations
        pixels = self.normalise(np.asarray(obs["image"], dtype=np.uint8))[None]
        speed = float(np.asarray(obs["speed"]).reshape(-1)[0])
        return self.model(
            pixels,
            torch.tensor([speed], dtype=torch.float32),
            torch.as_tensor(np.asarray(obs["target_point"], dtype=np.float32)[None]),
            command_one_hot(int(obs["command"]))[None],
        )


def checkpoint(folder: Path) -> Path:
    from dataclasses import asdict

    from dtcp_bench.models import TCP, TCPConfig
    from dtcp_bench.models.checkpoint import save_atomic, versions

    torch.manual_seed(0)
    config = TCPConfig()
    path = folder / "student.pt"
    save_atomic(
        {
            "model": TCP(config).state_dict(),
            "model_config": asdict(config),
            "train_config": {"model": "tcp"},
            "versions": versions(),
            "epoch": 0,
            "optimizer": {},
            "scheduler": None,
            "scaler": {},
            "state": {},
        },
        path,
    )
    return path


def drive(agent: Any, requests: list[Any], steps: int, lockstep: bool) -> tuple[int, float]:
    """(ticks stepped over all routes, seconds): each route for ``steps`` ticks or until it ends."""
    from dtcp_bench.rollout.scorer import RouteScorer
    from dtcp_bench.world.env import RouteDriveEnv

    envs = [RouteDriveEnv() for _ in requests]
    obs = []
    scorers = []
    for k, (env, request) in enumerate(zip(envs, requests, strict=True)):
        o, _ = env.reset(seed=k, options={"route": request})
        obs.append(o)
        scorers.append(RouteScorer(env))
        if lockstep:
            agent.reset_slot(k, seed=k)
    ticks = 0
    start = time.perf_counter()
    if lockstep:
        live = list(range(len(envs)))
        for _ in range(steps):
            live = [k for k in live if not scorers[k].done]
            if not live:
                break
            actions = agent.act_batch([obs[k] for k in live], live)
            for k, action in zip(live, actions, strict=True):
                obs[k], _, _, _, info = envs[k].step(np.asarray(action, dtype=np.float64))
                scorers[k].update(info.get("events", ()))
                ticks += 1
    else:
        for k, env in enumerate(envs):
            agent.reset(seed=k)
            for _ in range(steps):
                if scorers[k].done:
                    break
                obs[k], _, _, _, info = env.step(np.asarray(agent.act(obs[k]), dtype=np.float64))
                scorers[k].update(info.get("events", ()))
                ticks += 1
    return ticks, time.perf_counter() - start


def main() -> None:
    from dtcp_bench.world.suite import load_suite

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600, help="ticks per route")
    parser.add_argument("--width", type=int, default=8, help="routes in lockstep (the agent's batch_width)")
    parser.add_argument("--suite", default="lav-quick")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    print(line(), flush=True)
    torch.set_num_threads(1)
    routes = list(load_suite(args.suite).routes)
    requests = [routes[k % len(routes)][1] for k in range(args.width)]
    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = checkpoint(Path(tmp))
        runs = [
            ("before", BeforeAgent(ckpt), requests[:2], False),
            ("sequential", TCPAgent(ckpt), requests[:2], False),
            ("lockstep", TCPAgent(ckpt, batch_width=args.width), requests, True),
        ]
        if native_bf16(torch.device("cpu")):
            runs.append(("lockstep_bf16", TCPAgent(ckpt, batch_width=args.width, bf16=True), requests, True))
        else:
            print("lockstep_bf16: skipped (this CPU has no native bfloat16)", flush=True)
        for name, agent, reqs, lockstep in runs:
            ticks, seconds = drive(agent, reqs, args.steps, lockstep)
            figures[name] = ticks / seconds
            print(
                f"{name:>10}: {ticks} route steps in {seconds:.1f} s = {figures[name]:.0f} steps/s",
                flush=True,
            )
    for name in (n for n in ("sequential", "lockstep", "lockstep_bf16") if n in figures):
        print(f"{name} / before: {figures[name] / figures['before']:.2f}x (target for lockstep: >= 3x)")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"steps_per_s": figures, "width": args.width, "machine": describe()}, indent=2) + "\n"
        )


if __name__ == "__main__":
    main()
