"""What every output records about where it came from: package versions, the source tree's git SHA and
canonical JSON hashes of configs (sorted keys, no whitespace, NaN as null). Imports nothing of the project."""

from __future__ import annotations

import hashlib
import json
import math
import platform
import subprocess
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

RESULT_PACKAGES = ("dtcp-bench", "highway-env", "gymnasium", "numpy")  # what a route run's result depends on
GIT_TIMEOUT = 10  # [s]


def package_versions(names: Sequence[str] = RESULT_PACKAGES) -> dict[str, str]:
    """``{package: version}`` for ``names`` ("unknown" when not installed), then ``python``."""
    out: dict[str, str] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "unknown"
    out["python"] = platform.python_version()
    return out


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what ``platform`` reports."""
    cpuinfo = Path("/proc/cpuinfo")
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    """The machine an output was made on, recorded beside it and never compared: the same seeds give the
    same numbers on one CPU, but not bit for bit across CPUs (a GEMM's rounding, bfloat16 where it is
    native; README, *Speed*)."""
    import os

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "platform": platform.platform()}


def git_sha() -> str | None:
    """``git rev-parse HEAD`` of the source tree, or None outside a git checkout (or without git)."""
    try:
        result = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=GIT_TIMEOUT,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if result.returncode != 0:
        return None
    return result.stdout.strip() or None


def json_default(obj: Any) -> Any:
    """JSON for the values results hold beside plain ones: numpy scalars and arrays, paths, sets, enums."""
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if hasattr(obj, "value"):  # enums
        return obj.value
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def nan_to_none(obj: Any) -> Any:
    """JSON has no NaN: write None (LB writes the string 'NaN' for a single record's std; we use null)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [nan_to_none(v) for v in obj]
    return obj


def dumps(obj: Any, indent: int | None = None) -> str:
    """The results' JSON: NaN as null, numpy and enums as plain values; keys sorted on one line."""
    return json.dumps(nan_to_none(obj), default=json_default, indent=indent, sort_keys=indent is None)


def canonical_hash(obj: Any) -> str:
    """sha256 of the canonical JSON of ``obj`` (sorted keys, no whitespace)."""
    text = json.dumps(nan_to_none(obj), default=json_default, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()
