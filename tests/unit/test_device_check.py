"""The GPU device check (benchmarks/device_check.py) runs its checks on the CPU too, and fails on a loss
that disagrees beyond its tolerance."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "device_check.py"
SMALL = ["--device", "cpu", "--steps", "1", "--batch", "4", "--workers", "0", "--episodes", "1"]


@pytest.mark.slow
def test_device_check_on_the_cpu_agrees_and_reports(tmp_path: Path) -> None:
    out = tmp_path / "device.json"
    done = subprocess.run(
        [sys.executable, str(SCRIPT), *SMALL, "--json", str(out)], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads(out.read_text())
    assert report["device"] == "cpu" and report["ok"] == {"fp32": True, "amp": True}
    # the same device in float32: bit-identical losses; bfloat16 autocast: close, not equal
    assert report["loss"]["device_fp32_max_rel_diff"] == 0.0
    assert 0.0 < report["loss"]["device_amp_max_rel_diff"] < 3e-2
    assert set(report["loss"]["cpu_fp32"]) >= {"total", "waypoints", "action", "diversity"}
    for name in ("fp32", "amp"):
        assert report["speed"][name]["samples_per_s"] > 0 and 0 <= report["speed"][name]["loader_share"] < 1
    # a tolerance the bfloat16 losses cannot meet fails the check
    strict = subprocess.run(
        [sys.executable, str(SCRIPT), *SMALL, "--tol-amp", "0"], capture_output=True, text=True
    )
    assert strict.returncode == 1 and "FAILED" in strict.stdout
