"""Closed-loop speed of a student: route steps per second (env + scorer + agent) on one core, the code before
issue 14 against lockstep evaluation, measured in the same run.

Run: ``python benchmarks/bench_student_eval.py [--seconds 30] [--slice 1] [--width 8] [--suite lav-quick]``.

- *before*: what evaluating a student cost before: one route at a time, one batch-1 forward per step with
  the control branch's four future steps (training signal only), image normalised per frame, eager module;
- *sequential*: one route at a time with today's agent (step 0 only, ``batch_width`` 1, traced forward);
- *lockstep_eager*: ``--width`` routes in lockstep on one core, one batched forward per tick
  (``TCPAgent(batch_width=K, traced=False)``), the forward run module by module;
- *lockstep*: the same with the default traced forward (a TorchScript graph, the same outputs bit for bit:
  what ``evaluate`` does for such a spec); and the same in bfloat16 (``bf16 = true``, fast on CPUs with AMX
  or AVX512-BF16; skipped on a CPU without native bfloat16, where it is emulated and slow).

The variants take turns, ``--slice`` seconds each, until each has driven ``--seconds`` (or finished its
routes), and each figure is its route steps over its time: on a shared machine whose speed swings 2x within
a minute (measured: a fixed Python loop took 9.5-22 ms), a slow spell then lands on every variant rather
than on one. Every variant drives the same ``--width`` routes (one after the other, or in lockstep): the
suite's first ones, with their traffic and scenarios, for at most ``--steps`` ticks each. The network is the
default TCP at random initialisation (its cost does not depend on its weights); it drives badly, so a route
may end early: the figure counts the ticks actually stepped.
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
        super().__init__(checkpoint, traced=False)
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


class Drive:
    """One variant's routes, driven a slice at a time (:meth:`advance`) so that variants can alternate: each
    route for ``steps`` ticks or until it ends; one route after the other, or all in lockstep."""

    def __init__(self, agent: Any, requests: list[Any], steps: int, lockstep: bool) -> None:
        from dtcp_bench.rollout.scorer import RouteScorer
        from dtcp_bench.world.env import RouteDriveEnv

        self.agent, self.steps, self.lockstep = agent, steps, lockstep
        self.envs = [RouteDriveEnv() for _ in requests]
        self.obs = []
        self.scorers = []
        for k, (env, request) in enumerate(zip(self.envs, requests, strict=True)):
            o, _ = env.reset(seed=k, options={"route": request})
            self.obs.append(o)
            self.scorers.append(RouteScorer(env))
            agent.reset_slot(k if lockstep else 0, seed=k)
        self.ticks_of = [0] * len(self.envs)  # ticks stepped per route
        self.current = 0  # the route a sequential drive is on
        self.seconds = 0.0

    def _live(self, k: int) -> bool:
        return not self.scorers[k].done and self.ticks_of[k] < self.steps

    def _step(self, k: int, action: Any) -> None:
        self.obs[k], _, _, _, info = self.envs[k].step(np.asarray(action, dtype=np.float64))
        self.scorers[k].update(info.get("events", ()))
        self.ticks_of[k] += 1

    @property
    def ticks(self) -> int:
        """Route steps driven so far, over every route."""
        return sum(self.ticks_of)

    @property
    def finished(self) -> bool:
        return not any(self._live(k) for k in range(len(self.envs)))

    def advance(self, seconds: float) -> None:
        """Drive on for about ``seconds`` (whole lockstep ticks), timed."""
        start = time.perf_counter()
        while time.perf_counter() - start < seconds and not self.finished:
            if self.lockstep:
                live = [k for k in range(len(self.envs)) if self._live(k)]
                actions = self.agent.act_batch([self.obs[k] for k in live], live)
                for k, action in zip(live, actions, strict=True):
                    self._step(k, action)
            else:
                k = self.current
                if not self._live(k):
                    self.current += 1
                    self.agent.reset(seed=self.current)
                    continue
                self._step(k, self.agent.act(self.obs[k]))
        self.seconds += time.perf_counter() - start


def main() -> None:
    from dtcp_bench.world.suite import load_suite

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600, help="ticks per route at most")
    parser.add_argument("--seconds", type=float, default=30.0, help="driving time of each variant")
    parser.add_argument("--slice", type=float, default=1.0, help="seconds a variant drives before the next")
    parser.add_argument("--width", type=int, default=8, help="routes in lockstep (the agent's batch_width)")
    parser.add_argument("--suite", default="lav-quick")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    print(line(), flush=True)
    torch.set_num_threads(1)
    routes = list(load_suite(args.suite).routes)
    requests = [routes[k % len(routes)][1] for k in range(args.width)]
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = checkpoint(Path(tmp))
        runs = [
            ("before", BeforeAgent(ckpt), False),
            ("sequential", TCPAgent(ckpt), False),
            ("lockstep_eager", TCPAgent(ckpt, batch_width=args.width, traced=False), True),
            ("lockstep", TCPAgent(ckpt, batch_width=args.width), True),
        ]
        if native_bf16(torch.device("cpu")):
            runs.append(("lockstep_bf16", TCPAgent(ckpt, batch_width=args.width, bf16=True), True))
        else:
            print("lockstep_bf16: skipped (this CPU has no native bfloat16)", flush=True)
        drives = {name: Drive(agent, requests, args.steps, lockstep) for name, agent, lockstep in runs}
        while any(not d.finished and d.seconds < args.seconds for d in drives.values()):
            for d in drives.values():  # a slice of each in turn: a slow spell of the machine hits all of them
                if not d.finished and d.seconds < args.seconds:
                    d.advance(args.slice)
    figures = {name: d.ticks / d.seconds for name, d in drives.items()}
    for name, d in drives.items():
        print(f"{name:>14}: {d.ticks} route steps in {d.seconds:.1f} s = {figures[name]:.0f} steps/s")
    for name in (n for n in figures if n != "before"):
        print(f"{name} / before: {figures[name] / figures['before']:.2f}x (target for lockstep: >= 3x)")
    traced = figures["lockstep"] / figures["lockstep_eager"]
    print(f"lockstep / lockstep_eager: {traced:.2f}x (the traced forward)")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {"steps_per_s": figures, "width": args.width, "seconds": args.seconds, "machine": describe()},
                indent=2,
            )
            + "\n"
        )


if __name__ == "__main__":
    main()
