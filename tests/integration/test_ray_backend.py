"""`--backend ray`: route runs as Ray tasks on a local Ray with 2 CPUs give the process pool's records, and a
worker that dies costs only its route runs, recorded as crashed and re-run by --resume."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from conftest import tiny_student_checkpoint

from dtcp_bench.evaluate import evaluate
from dtcp_bench.evaluate.results import episode_seed, simulation_crashed

ray = pytest.importorskip("ray")
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "agents"
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module", autouse=True)
def local_ray() -> Any:
    from dtcp_bench.rollout.workers import ensure_ray

    yield ensure_ray(2)
    ray.shutdown()


def _records(out: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """The finished records by (route, seed), wall-clock fields dropped (they differ by construction)."""
    found = {}
    for line in (out / "records.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record.get("status") == "Started":
            continue
        record.pop("wallclock")
        found[(record["route_id"], record["seed"])] = record
    return found


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["rule_based", "student_in_lockstep"])
def test_ray_gives_the_process_pools_records(tmp_path: Path, agent: str) -> None:
    env_config = None
    spec = REPO / "agents" / "rule_based.toml"
    if agent == "student_in_lockstep":  # chunks of 2 route runs driven in lockstep by one Ray worker
        ckpt = tiny_student_checkpoint(tmp_path / "tcp.pt", 64, seed=0, model="tcp")
        spec = tmp_path / "tcp.toml"
        spec.write_text(
            'name = "tcp"\nentry_point = "dtcp_bench.policy.agent:TCPAgent"\n'
            f'checkpoint = "{ckpt.name}"\n[kwargs]\nbatch_width = 2\n'
        )
        env_config = {"camera": {"width": 64, "height": 64}}
    runs: dict[str, Any] = {}
    for backend in ("local", "ray"):
        out = tmp_path / backend
        runs[backend] = evaluate(
            spec, "smoke", [0, 1], out, workers=2, progress=False, env_config=env_config, backend=backend
        )
    local, remote = _records(tmp_path / "local"), _records(tmp_path / "ray")
    assert len(local) == 4 and local == remote
    manifest = {b: json.loads((tmp_path / b / "manifest.json").read_text()) for b in runs}
    for m in manifest.values():
        m.pop("wallclock")
    assert manifest["local"] == manifest["ray"]
    assert runs["local"]["_checkpoint"]["global_record"] == runs["ray"]["_checkpoint"]["global_record"]
    assert runs["local"]["values"] == runs["ray"]["values"]


@pytest.mark.slow
def test_a_dead_worker_is_a_crashed_run_and_resume_runs_it_again(tmp_path: Path) -> None:
    marker = tmp_path / "died"
    doomed = episode_seed(0, 1)  # route 0, evaluation seed 1
    spec = tmp_path / "dying.toml"
    spec.write_text(
        f'name = "dying"\nentry_point = "{FIXTURES / "dying_agent.py"}:DyingAgent"\n'
        f'[kwargs]\ndie_in_episode = {doomed}\nmarker = "{marker}"\n'
    )
    out = tmp_path / "out"
    first = evaluate(spec, "smoke", [0, 1], out, workers=2, progress=False, backend="ray", max_routes=1)
    assert marker.exists()
    records = _records(out)
    crashed = [k for k, r in records.items() if simulation_crashed(r)]
    assert crashed == [("smoke_town01_right", 1)]
    assert records[crashed[0]]["failure"]["where"] == "worker"
    assert not simulation_crashed(records[("smoke_town01_right", 0)])  # the other run is untouched
    assert first["entry_status"] == "Crashed" and not first["eligible"]
    again = evaluate(
        spec, "smoke", [0, 1], out, workers=2, progress=False, backend="ray", max_routes=1, resume=True
    )
    records = _records(out)
    assert not any(simulation_crashed(r) for r in records.values())
    assert again["entry_status"] != "Crashed"


@pytest.mark.slow
def test_collection_and_training_on_ray_give_the_local_dataset_and_weights(tmp_path: Path) -> None:
    import shutil
    from dataclasses import replace

    import torch

    from dtcp_bench.data.collect import collect
    from dtcp_bench.study import get_profile, train_students

    rule_based = REPO / "agents" / "rule_based.toml"
    rows = {}
    for backend in ("local", "ray"):
        summary = collect(
            rule_based, "smoke", 2, 0, tmp_path / backend / "data", workers=2, progress=False, backend=backend
        )
        rows[backend] = [
            {k: r[k] for k in ("episode_id", "num_frames", "driving_score", "written")}
            for r in summary["episodes"]
        ]
    assert rows["local"] == rows["ray"] and all(r["written"] for r in rows["ray"])
    arrays = sorted(p.relative_to(tmp_path / "local") for p in (tmp_path / "local").rglob("*.npy"))
    assert arrays and arrays == sorted(
        p.relative_to(tmp_path / "ray") for p in (tmp_path / "ray").rglob("*.npy")
    )
    for rel in arrays:  # every recorded array, byte for byte
        assert (tmp_path / "local" / rel).read_bytes() == (tmp_path / "ray" / rel).read_bytes(), rel

    # one smoke-sized training run per backend on the same data: the same weights
    profile = replace(
        get_profile("smoke"), methods=("tcp",), train_seeds=(0,), epochs=1, curve_every_epochs=0
    )
    shutil.rmtree(tmp_path / "ray" / "data")
    shutil.copytree(tmp_path / "local" / "data", tmp_path / "ray" / "data")
    for backend in ("local", "ray"):
        train_students(profile, tmp_path / backend, progress=False, backend=backend)
    weights = {
        b: torch.load(tmp_path / b / "train" / "tcp_s0" / "checkpoints" / "last.pt", weights_only=False)[
            "model"
        ]
        for b in ("local", "ray")
    }
    assert weights["local"].keys() == weights["ray"].keys()
    assert all(torch.equal(weights["local"][k], weights["ray"][k]) for k in weights["local"])
