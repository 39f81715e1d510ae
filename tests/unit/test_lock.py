"""requirements.lock is the tested set: it admits pyproject.toml's requirements and is what is installed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load_tool():
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import lock
    finally:
        sys.path.pop(0)
    return lock


def test_the_lock_is_current():
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "lock.py"), "check"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr


def test_check_names_a_requirement_the_lock_does_not_admit(tmp_path, monkeypatch):
    lock = _load_tool()
    pins = lock.read_lock()
    bad = tmp_path / "requirements.lock"
    lines = [f"{name}=={version}" for name, version in pins.items() if name != "highway-env"]
    bad.write_text("\n".join([*lines, "highway-env==1.11.0"]) + "\n")
    monkeypatch.setattr(lock, "LOCK", bad)
    problems = lock.check()
    assert any(p.startswith("highway-env: locked at 1.11.0, which pyproject.toml's") for p in problems)
    assert any("installed 1.12" in p and p.startswith("highway-env") for p in problems)


def test_check_names_an_unlocked_dependency(tmp_path, monkeypatch):
    lock = _load_tool()
    pins = lock.read_lock()
    bad = tmp_path / "requirements.lock"
    bad.write_text("".join(f"{n}=={v}\n" for n, v in pins.items() if n not in ("numpy", "cloudpickle")))
    monkeypatch.setattr(lock, "LOCK", bad)
    problems = lock.check()
    assert "numpy: required by pyproject.toml (numpy<3,>=2.0) but not locked" in problems
    assert "cloudpickle: installed as a dependency but not locked" in problems  # via gymnasium, not pyproject


def test_a_malformed_lock_line_is_refused_with_its_number(tmp_path):
    lock = _load_tool()
    bad = tmp_path / "requirements.lock"
    bad.write_text("# header\nnumpy==2.4.6\nscipy>=1.11\n")
    with pytest.raises(SystemExit, match=r"requirements.lock:3: expected 'name==version', got 'scipy>=1.11'"):
        lock.read_lock(bad)
