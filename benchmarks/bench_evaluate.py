"""Evaluation throughput: the same grid with ``--workers 1`` and ``--workers N`` (default 2), in the same run.

Run: ``python benchmarks/bench_evaluate.py [--suite PATH] [--seeds 0-3] [--workers 2] [--json PATH]``.
Without ``--suite`` it evaluates a built-in short suite (four routes of town01_grid with light traffic) with
the pure-pursuit ``RouteFollower`` from ``agents/scripted.py``. Prints route runs per second for each and
the ratio (target >= 1.8x on 2 free cores). It also checks that both runs gave the same records.
"""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

from dtcp_bench.evaluate import evaluate, parse_seeds, strip_nondeterministic

REPO = Path(__file__).resolve().parents[1]
SUITE = """
name = "bench_short"
[defaults]
vehicles = 6
cyclists = 1
pedestrians = 6
[[routes]]
id = "west_exit"
town = "town01_grid"
start = ["A2.W.out", "A1.E.in"]
turns = ["straight"]
weather = "ClearNoon"
[[routes]]
id = "long_west"
town = "town01_grid"
start = ["A4.W.out", "A3.E.in"]
turns = ["straight", "straight", "straight"]
weather = "HardRainNight"
[[routes]]
id = "short_west"
town = "town01_grid"
start = ["A1.W.out", "T_W.E.in"]
weather = "SoftRainDawn"
[[routes]]
id = "east_exit"
town = "town01_grid"
start = ["C3.E.out", "C4.W.in"]
turns = ["straight"]
weather = "CloudySunset"
"""
AGENT = f"""name = "bench_follower"
entry_point = "{REPO / "agents" / "scripted.py"}:RouteFollower"
privileged = true
"""


def timed(
    agent: Path, suite: Path, seeds: list[int], out: Path, workers: int, backend: str = "local"
) -> tuple[float, dict]:
    start = time.perf_counter()
    summary = evaluate(
        agent, suite, seeds, out, workers=workers, progress=False, overwrite=True, backend=backend
    )
    return time.perf_counter() - start, summary


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--suite", type=Path, default=None, help="route suite (default: a built-in short one)"
    )
    parser.add_argument("--agent", type=Path, default=None, help="agent spec (default: RouteFollower)")
    parser.add_argument("--seeds", default="0-3")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument(
        "--ray",
        action="store_true",
        help="also time --workers N with --backend ray on a local Ray (started before the clock)",
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    seeds = parse_seeds(args.seeds)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        suite = args.suite
        if suite is None:
            suite = root / "bench_short.toml"
            suite.write_text(SUITE)
        agent = args.agent
        if agent is None:
            agent = root / "bench_follower.toml"
            agent.write_text(AGENT)
        t1, s1 = timed(agent, suite, seeds, root / "w1", 1)
        tn, sn = timed(agent, suite, seeds, root / "wn", args.workers)
        ray_figures: dict[str, float | bool] = {}
        if args.ray:
            from dtcp_bench.rollout.workers import ensure_ray

            t0 = time.perf_counter()
            ensure_ray(args.workers)
            start_s = time.perf_counter() - t0
            tr, sr = timed(agent, suite, seeds, root / "ray", args.workers, backend="ray")
            same_ray = [strip_nondeterministic(r) for r in sr["_checkpoint"]["records"]] == [
                strip_nondeterministic(r) for r in sn["_checkpoint"]["records"]
            ]
            ray_figures = {"ray_start_s": start_s, "seconds_ray": tr, "ray_identical": same_ray}
    n = len(s1["_checkpoint"]["records"])
    same = [strip_nondeterministic(r) for r in s1["_checkpoint"]["records"]] == [
        strip_nondeterministic(r) for r in sn["_checkpoint"]["records"]
    ]
    result = {
        "route_runs": n,
        "cpu_count": os.cpu_count(),
        "workers": args.workers,
        "seconds_1": t1,
        f"seconds_{args.workers}": tn,
        "runs_per_s_1": n / t1,
        f"runs_per_s_{args.workers}": n / tn,
        "ratio": t1 / tn,
        "identical_records": same,
        **ray_figures,
    }
    print(
        f"evaluate {n} route runs: workers=1 {t1:.2f} s ({n / t1:.2f} runs/s), "
        f"workers={args.workers} {tn:.2f} s ({n / tn:.2f} runs/s); ratio {t1 / tn:.2f}x (target >= 1.8x); "
        f"identical records: {same}"
    )
    if ray_figures:
        tr = float(ray_figures["seconds_ray"])
        print(
            f"--backend ray, {args.workers} workers: {tr:.2f} s ({n / tr:.2f} runs/s), "
            f"{100 * (tr / tn - 1):+.0f} % against the process pool (target within 10 %), plus "
            f"{ray_figures['ray_start_s']:.1f} s to start Ray once; "
            f"identical records: {ray_figures['ray_identical']}"
        )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
