"""`make bench`: run every benchmark in turn; each prints its figures as ratios against a baseline measured in
the same run. Figures also go to runs/bench/*.json, and the machine they ran on to runs/bench/machine.json."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from machine import describe, line

HERE = Path(__file__).resolve().parent
OUT = HERE.parent / "runs" / "bench"
BENCHMARKS = [
    ("bench_env.py", ["--json", str(OUT / "env.json")]),
    ("bench_camera.py", ["--town", "town05_mixed"]),
    ("bench_camera.py", ["--town", "town06_ring"]),
    ("bench_fast_paths.py", []),
    ("bench_loader.py", []),
    # the training step before issue 14 against today's (and with bfloat16), two runs at once on the two cores
    ("bench_train.py", ["--processes", "2", "--threads", "1", "--json", str(OUT / "train.json")]),
    # a student's closed-loop route steps/s: before issue 14, sequential today, 8 routes in lockstep
    ("bench_student_eval.py", ["--json", str(OUT / "student_eval.json")]),
    # PPO env-steps/s of the Roach expert's training, two independent runs on the two cores
    ("bench_ppo.py", ["--processes", "2", "--envs", "4", "--json", str(OUT / "ppo.json")]),
    # the rule-based expert on val x 2 seeds: real route lengths, so worker start-up (imports, town rasters)
    # is amortised as in real evaluations; on the 200 m smoke routes it is 1.7-1.8x
    (
        "bench_evaluate.py",
        ["--suite", "routes/val.toml", "--seeds", "0-1", "--agent", "agents/rule_based.toml", "--ray"],
    ),
]


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    print(line(), flush=True)  # figures from another CPU are not comparable (ratios in one run are)
    (OUT / "machine.json").write_text(json.dumps(describe(), indent=2) + "\n")
    failed = []
    for script, args in BENCHMARKS:
        print(f"\n=== {script} ===", flush=True)
        rc = subprocess.call([sys.executable, str(HERE / script), *args], cwd=HERE.parent)
        if rc:
            failed.append(script)
    if failed:
        print(f"\nfailed: {failed}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
