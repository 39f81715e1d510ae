"""Fixtures shared by every test: a headless display, tiny town files in tmp_path, the shipped towns."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from dtcp_bench.world.town import TOWNS_DIR, Town, list_towns, load_town


@pytest.fixture(autouse=True, scope="session")
def headless_display() -> Iterator[None]:
    """pygame renders off-screen: no window opens, and tests run on machines without a display."""
    previous = os.environ.get("SDL_VIDEODRIVER")
    os.environ["SDL_VIDEODRIVER"] = "dummy"
    yield
    if previous is None:
        os.environ.pop("SDL_VIDEODRIVER", None)
    else:
        os.environ["SDL_VIDEODRIVER"] = previous


def town_toml(spec: dict[str, Any]) -> str:
    """TOML text of a town given as a dict: top-level scalars, then ``[[junctions]]`` and ``[[roads]]``."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        return repr(v)

    lines = [f"{k} = {value(v)}" for k, v in spec.items() if not isinstance(v, list)]
    for table in ("junctions", "roads"):
        for row in spec.get(table, []):
            lines.append(f"\n[[{table}]]")
            lines += [f"{k} = {value(v)}" for k, v in row.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture
def write_town(tmp_path: Path) -> Callable[..., Path]:
    """Write a town (a dict, or raw TOML text) to ``tmp_path/NAME.toml`` and return the path."""

    def write(spec: dict[str, Any] | str, name: str = "tiny_town") -> Path:
        path = tmp_path / f"{name}.toml"
        path.write_text(spec if isinstance(spec, str) else town_toml(spec))
        return path

    return write


@pytest.fixture
def tiny_town_spec() -> dict[str, Any]:
    """A valid two-junction town (a signalised T-junction and a stop T-junction, three terminals) to break."""
    return {
        "name": "tiny_town",
        "description": "two T-junctions",
        "split": "train",
        "junctions": [
            {"id": "A", "kind": "signalised", "x": 0.0, "y": 0.0},
            {"id": "B", "kind": "stop", "x": 150.0, "y": 0.0},
            {"id": "T_W", "kind": "terminal", "x": -80.0, "y": 0.0},
            {"id": "T_S", "kind": "terminal", "x": 0.0, "y": 90.0},
            {"id": "T_E", "kind": "terminal", "x": 230.0, "y": 0.0},
            {"id": "T_N", "kind": "terminal", "x": 150.0, "y": -90.0},
        ],
        "roads": [
            {"from": "A", "to": "B", "lanes": 2},
            {"from": "T_W", "to": "A"},
            {"from": "A", "to": "T_S"},
            {"from": "B", "to": "T_E"},
            {"from": "T_N", "to": "B"},
        ],
    }


SHIPPED_TOWNS = list_towns(TOWNS_DIR)


@pytest.fixture(scope="session", params=SHIPPED_TOWNS)
def shipped_town(request: pytest.FixtureRequest) -> Town:
    """Each town in ``routes/towns`` in turn, built once per session."""
    return load_town(request.param)


def tiny_student_checkpoint(path: Path, size: int = 64, seed: int = 0, model: str = "dtcp") -> Path:
    """A randomly initialised narrow TCP saved as a training checkpoint (for agent and driver tests)."""
    from dataclasses import asdict

    import torch

    from dtcp_bench.models import TCP, TCPConfig
    from dtcp_bench.models.checkpoint import save_atomic, versions

    torch.manual_seed(seed)
    cfg = TCPConfig(image_size=(size, size), base_width=8, layer4_stride=1)
    save_atomic(
        {
            "model": TCP(cfg).state_dict(),
            "model_config": asdict(cfg),
            "train_config": {"model": model, "seed": seed},
            "versions": versions(),
            "epoch": 1,
            "optimizer": {},
            "scheduler": {},
            "scaler": None,
            "state": {},
        },
        path,
    )
    return path
