"""What a study profile will cost before it runs: ``dtcp-bench study --profile paper --dry-run``.

The work of each step is counted from the profile and the suites' planned route lengths (expert km driven,
student km driven, training samples), and priced with per-unit costs measured on this machine: core-seconds
per km for the expert (qualification and collection) and for a student, and per training sample. The unit
costs come from a finished study's ledger (``study.json``: each step's wall time and the profile that
produced it, divided by the same work count), by default the quick study measured for the README
(:data:`MEASURED`); ``--calibrate DIR`` re-measures them from any finished study.

Three settings are priced: this machine (the profile's ``workers`` processes, one core each), N one-core
Ray workers (``study --backend ray``: route runs and episodes spread over all of them; training runs, one
per worker, at most as many at once as there are runs), and one GPU box (training
on the GPU at a given samples/s, route runs on its CPU cores). GPU training speed has not been measured
here (no GPU); it is an input, and the table says so.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from dtcp_bench.errors import ConfigError

INTERPRET_METRES_PER_STEP = 0.8  # [m] a student's mean progress per 10 Hz step (~8 m/s), for interpret's cap


@dataclass(frozen=True)
class UnitCosts:
    """Per-unit costs on one core of the machine they were measured on."""

    expert_s_per_km: float  # [core-s / km] the expert driving a route (qualification)
    collect_s_per_km: float  # [core-s / km] the expert driving and recording (collection)
    student_s_per_km: float  # [core-s / km] a student driving (its lockstep width as measured)
    train_s_per_sample: float  # [core-s / sample] one training sample, validation passes included
    frames_per_km: float  # [frames / km] recorded by collection (10 Hz, the expert's pace)
    source: str  # where they were measured


# The quick study of the README (runs/study/quick_s13, commit 35174ff, idle 2-core machine), through
# calibrate(); the one before it (commit e69ef9c) gave 7.96, 9.03, 34.94, 0.00631 and 1644.0
MEASURED = UnitCosts(
    expert_s_per_km=6.54,
    collect_s_per_km=6.29,
    student_s_per_km=24.91,
    train_s_per_sample=0.00582,
    frames_per_km=1644.0,
    source="quick study, commit 35174ff, idle 2-core machine whose CPU has AMX (README)",
)


@dataclass(frozen=True)
class Work:
    """The work of one step."""

    step: str
    units: float  # of `unit`
    unit: str  # "expert km", "collect km", "student km", "samples"
    jobs: int  # independent pieces a distributed backend can spread (route runs, episodes, training runs)
    local_jobs: int  # the pieces the local process pool spreads (whole evaluations, episodes, runs)


@functools.lru_cache(maxsize=16)
def _suite(name: str) -> Any:
    """A suite loaded once per process (the work count reads the eval suite twice, and a town build is
    not free)."""
    from dtcp_bench.world.suite import load_suite

    return load_suite(name)


def _km(suite: str, max_routes: int | None) -> tuple[float, int]:
    """(km of the suite's first ``max_routes`` routes, their number)."""
    loaded = _suite(suite)
    ids = loaded.ids[:max_routes] if max_routes is not None else loaded.ids
    return sum(loaded.lengths[i] for i in ids) / 1000.0, len(ids)


def _collect_km(profile: Any) -> float:
    """km the collection drives: its episodes go round the suite's routes in order."""
    loaded = _suite(profile.collect_suite)
    ids = loaded.ids
    return sum(loaded.lengths[ids[k % len(ids)]] for k in range(profile.collect_episodes)) / 1000.0


def _candidates(profile: Any) -> int:
    """Selection candidates per run: the top-k and the periodic checkpoints not among them (at most)."""
    periodic = profile.epochs // profile.select_every_epochs if profile.select_every_epochs > 0 else 0
    return min(profile.keep_top_k, profile.epochs) + periodic


def samples_per_run(profile: Any, frames: float) -> float:
    """Training samples one run draws: epochs × samples_per_epoch, else every training frame / stride."""
    per_epoch = profile.train.get("samples_per_epoch")
    if per_epoch is None:
        stride = int(profile.train.get("frame_stride", 1))
        val_fraction = float(profile.train.get("val_fraction", 0.1))
        per_epoch = frames * (1.0 - val_fraction) / stride
    return float(profile.epochs) * float(per_epoch)


def work(profile: Any, frames: float | None = None, costs: UnitCosts = MEASURED) -> list[Work]:
    """The work of every step of ``profile``. ``frames``: the dataset's size when known (else estimated
    from the collection's km and ``costs.frames_per_km``)."""
    n_runs = len(profile.runs())
    qualify_km, qualify_routes = _km(profile.qualify_suite, profile.qualify_max_routes)
    if getattr(profile, "qualify_heldout_suite", None) is not None:  # the held-out gate drives its suite too
        heldout_km, heldout_routes = _km(profile.qualify_heldout_suite, None)
        qualify_km, qualify_routes = qualify_km + heldout_km, qualify_routes + heldout_routes
    collect_km = _collect_km(profile)
    frames = collect_km * costs.frames_per_km if frames is None else frames
    select_km, select_routes = _km(profile.select_suite, profile.select_max_routes)
    eval_km, eval_routes = _km(profile.eval_suite, profile.eval_max_routes)
    seeds_sel, seeds_eval = len(profile.select_seeds), len(profile.eval_seeds)
    candidates = n_runs * _candidates(profile)
    blinded = profile.train_seeds[: profile.blind_seeds]
    blind = sum(1 for _, _, seed, lam in profile.runs() if lam is None and seed in blinded)
    students = n_runs + blind
    experts = len(profile.expert_rows)
    curve_points = profile.epochs // profile.curve_every_epochs if profile.curve_every_epochs > 0 else 0
    # Ray jobs of one student evaluation: its route runs in chunks of the lockstep width
    width = max(1, int(profile.eval_batch_width))
    runs_eval = math.ceil(eval_routes * seeds_eval / width)
    runs_sel = math.ceil(select_routes * seeds_sel / width)
    expert_runs = eval_routes * seeds_eval  # the experts drive one route at a time

    def pieces(evaluations: int, route_runs: int) -> int:  # what the local pool spreads of a student step
        return _local_jobs(evaluations, route_runs, profile.workers)

    out = [
        Work("qualify", qualify_km, "expert km", qualify_routes, qualify_routes),
        Work("collect", collect_km, "collect km", profile.collect_episodes, profile.collect_episodes),
        Work("train", n_runs * samples_per_run(profile, frames), "samples", n_runs, n_runs),
        Work(
            "select",
            candidates * select_km * seeds_sel,
            "student km",
            candidates * runs_sel,
            pieces(candidates, select_routes * seeds_sel),
        ),
        Work(
            "evaluate",
            students * eval_km * seeds_eval,
            "student km",
            students * runs_eval,
            pieces(students, eval_routes * seeds_eval),
        ),
        Work("evaluate experts", experts * eval_km * seeds_eval, "expert km", experts * expert_runs, experts),
        Work(
            "curve",
            curve_points * eval_km * seeds_eval,
            "student km",
            curve_points * runs_eval,
            pieces(curve_points, eval_routes * seeds_eval),
        ),
    ]
    if profile.interpret:
        loaded = _suite(profile.eval_suite)
        ids = loaded.ids
        ids = ids[: profile.interpret_max_routes] if profile.interpret_max_routes is not None else ids
        cap = profile.interpret_max_steps * INTERPRET_METRES_PER_STEP
        km = sum(min(loaded.lengths[i], cap) for i in ids) / 1000.0
        students = len(profile.methods) * (len(profile.train_seeds) if profile.interpret_all_seeds else 1)
        # driver "own": one task per student on the study's local pool of `workers` processes, whatever the
        # backend (no Ray path): at most that many at once
        pool = max(1, min(students, profile.workers))
        out.append(Work("interpret", students * km, "student km", pool, pool))
    return out


def _unit_cost(w: Work, costs: UnitCosts) -> float:
    return {
        "expert km": costs.expert_s_per_km,
        "collect km": costs.collect_s_per_km,
        "student km": costs.student_s_per_km,
        "samples": costs.train_s_per_sample,
    }[w.unit]


def _local_jobs(evaluations: int, route_runs: int, workers: int) -> int:
    """The pieces the local pool spreads of a student step: its evaluations, one per worker; a lone one is
    split into chunks of its route runs over the workers (``evaluate`` with fewer route runs than workers x
    lockstep width)."""
    if evaluations == 1:
        return max(1, min(route_runs, workers))
    return evaluations


def _wall(core_s: float, jobs: int, cores: int) -> float:
    """Wall seconds of ``core_s`` split into ``jobs`` equal pieces over ``cores`` cores."""
    if jobs <= 0 or core_s <= 0:
        return 0.0
    return core_s / jobs * math.ceil(jobs / max(1, cores))


@dataclass(frozen=True)
class Estimate:
    step: str
    units: float
    unit: str
    core_s: float  # [core-s] on the measured machine
    here_s: float  # [s] this machine, profile.workers processes
    ray_s: float  # [s] on ray_workers one-core workers
    gpu_s: float  # [s] one GPU box: training on the GPU, route runs on its CPU cores


def estimate(
    profile: Any,
    costs: UnitCosts = MEASURED,
    ray_workers: int = 32,
    gpu_samples_per_s: float = 2000.0,
    gpu_cores: int = 16,
) -> list[Estimate]:
    """Wall time of each step of ``profile`` here, on ``ray_workers`` Ray workers and on one GPU box."""
    for name, value in (("ray_workers", ray_workers), ("gpu_cores", gpu_cores)):
        if int(value) < 1:
            raise ConfigError(None, name, "an integer >= 1", value)
    if not gpu_samples_per_s > 0:
        raise ConfigError(None, "gpu_samples_per_s", "a positive number", gpu_samples_per_s)
    rows = []
    for w in work(profile, costs=costs):
        core_s = w.units * _unit_cost(w, costs)
        here = _wall(core_s, w.local_jobs, profile.workers)
        ray = _wall(core_s, w.jobs, ray_workers)
        gpu = w.units / gpu_samples_per_s if w.step == "train" else _wall(core_s, w.jobs, gpu_cores)
        rows.append(Estimate(w.step, w.units, w.unit, core_s, here, ray, gpu))
    return rows


def calibrate(study_dir: str | Path) -> UnitCosts:
    """Unit costs from a finished study: each step's wall time × its workers / the step's work count.
    The student rate pools selection, evaluation (less its expert rows) and the learning curve."""
    from dtcp_bench.study import StudyProfile

    path = Path(study_dir) / "study.json"
    if not path.is_file():
        raise ConfigError(path, "study.json", "a finished study's ledger", "no such file")
    ledger = json.loads(path.read_text())
    steps = ledger.get("steps", {})
    needed = ("qualify", "collect", "train", "select")
    missing = [s for s in needed if steps.get(s, {}).get("status") != "done"]
    if missing:
        raise ConfigError(path, "steps", f"{list(needed)} done", f"not done: {missing}")
    if steps["qualify"].get("outputs", {}).get("reused"):
        raise ConfigError(path, "steps.qualify", "a qualification that ran", "a reused verdict (no timing)")
    fields = {f.name for f in dataclasses.fields(StudyProfile)}
    raw = {k: v for k, v in ledger["profile"].items() if k in fields}
    kwargs: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
    from dtcp_bench.study import PREDATED

    for key, value in PREDATED.items():  # what a study from before a field did without it
        kwargs.setdefault(key, value)
    profile = StudyProfile(**kwargs)
    frames = float(steps["collect"].get("outputs", {}).get("frames") or 0) or None
    counted = {w.step: w for w in work(profile, frames=frames)}
    cores = profile.workers
    points = (steps.get("curve", {}).get("outputs") or {}).get("points", {})
    reused = sum(1 for point in points.values() if point.get("reused"))
    # a curve point that reused `evaluate`'s drive of its checkpoint drove nothing
    if reused and "curve" in counted:
        w, driven = counted["curve"], len(points) - reused
        route_runs = _km(profile.eval_suite, profile.eval_max_routes)[1] * len(profile.eval_seeds)
        counted["curve"] = Work(
            "curve",
            w.units * driven / len(points),
            w.unit,
            w.jobs * driven // len(points),
            _local_jobs(driven, route_runs, cores),
        )

    def core_seconds(step: str, wall: float | None = None) -> float:
        """A wall time × the cores it kept busy (the inverse of ``_wall`` over the step's local jobs)."""
        w = counted[step]
        measured = float(steps[step]["wall_s"]) if wall is None else wall
        if w.local_jobs <= 0:  # nothing ran (a curve whose every point was reused)
            return 0.0
        return measured * w.local_jobs / math.ceil(w.local_jobs / max(1, cores))

    # a student's cost per km depends on how it drives (a weak one times out, a blocked one stands): pool
    # every student step of the study. `evaluate`'s wall time holds its expert rows too: their wall time,
    # priced at the qualify rate as estimate() prices them, comes off first
    student_steps = [s for s in ("select", "evaluate", "curve") if steps.get(s, {}).get("status") == "done"]
    expert_rate = per_unit(counted["qualify"], core_seconds("qualify"))
    experts = counted["evaluate experts"]
    expert_wall = _wall(experts.units * expert_rate, experts.local_jobs, cores)
    student_core_s = sum(
        core_seconds(s, float(steps[s]["wall_s"]) - expert_wall) if s == "evaluate" else core_seconds(s)
        for s in student_steps
    )
    student_km = sum(counted[s].units for s in student_steps)
    collect_km = counted["collect"].units
    return UnitCosts(
        expert_s_per_km=per_unit(counted["qualify"], core_seconds("qualify")),
        collect_s_per_km=per_unit(counted["collect"], core_seconds("collect")),
        student_s_per_km=student_core_s / student_km,
        train_s_per_sample=per_unit(counted["train"], core_seconds("train")),
        frames_per_km=(frames or 0.0) / collect_km if collect_km else MEASURED.frames_per_km,
        source=f"{path} (profile {profile.name})",
    )


def per_unit(w: Work, core_s: float) -> float:
    return core_s / w.units if w.units > 0 else 0.0


def _hms(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 3600:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def render(
    profile: Any,
    rows: Sequence[Estimate],
    costs: UnitCosts,
    ray_workers: int,
    gpu_samples_per_s: float,
    gpu_cores: int,
) -> str:
    """The cost table as markdown, with its totals, what dominates and where the unit costs come from."""
    head = (
        f"| step | work | core-hours | this machine ({profile.workers} processes) "
        f"| {ray_workers} workers | one GPU ({gpu_samples_per_s:g} samples/s, {gpu_cores} CPU cores) |"
    )
    lines = [
        f"Estimated cost of study profile {profile.name!r} (nothing is run).",
        "",
        head,
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        units = f"{r.units:,.0f} {r.unit}" if r.unit == "samples" else f"{r.units:,.1f} {r.unit}"
        times = " | ".join(_hms(t) for t in (r.here_s, r.ray_s, r.gpu_s))
        lines.append(f"| {r.step} | {units} | {r.core_s / 3600:.2f} | {times} |")
    total = [sum(getattr(r, k) for r in rows) for k in ("core_s", "here_s", "ray_s", "gpu_s")]
    lines.append(
        f"| **total** | | {total[0] / 3600:.1f} | {_hms(total[1])} | {_hms(total[2])} | {_hms(total[3])} |"
    )
    lines.append("")
    for label, key in (("this machine", "here_s"), ("Ray", "ray_s"), ("one GPU", "gpu_s")):
        top = max(rows, key=lambda r: getattr(r, key))
        share = getattr(top, key) / max(sum(getattr(r, k) for r in rows for k in (key,)), 1e-9)
        lines.append(f"- {label}: {top.step} dominates ({100 * share:.0f} % of the wall time).")
    lines += [
        f"- Unit costs from {costs.source}: expert {costs.expert_s_per_km:.1f} core-s/km, collection "
        f"{costs.collect_s_per_km:.1f} core-s/km, student {costs.student_s_per_km:.1f} core-s/km, training "
        f"{1000 * costs.train_s_per_sample:.2f} core-ms/sample ({1 / costs.train_s_per_sample:.0f} samples/s "
        f"per core), {costs.frames_per_km:.0f} frames/km.",
        "- A training sample costs what it cost in the calibrating study's recipe (network, batch, "
        "precision): bench_train measured TCP's float32 batch-32 step 1.6-1.8x slower per sample than the "
        "study recipe's own bfloat16 batch-64 epoch."
        " A student's km costs depend on how it drives (a weak one times out).",
        f"- This machine: {_this_machine()}. The default unit costs come from a CPU with native "
        "bfloat16 (AMX); on a 2-core AMD EPYC without it, training ran 2.7x and route runs 1.2-1.7x "
        "slower (README, *Speed*). `--calibrate DIR` re-prices from a study finished on this machine.",
        f"- The {ray_workers}-worker column prices route runs, episodes and training runs spread over "
        "one-core workers, as `study --backend ray` runs them on a cluster of that size (training runs "
        "stay one core each).",
        f"- The GPU's {gpu_samples_per_s:g} training samples/s is an input (--gpu-samples-per-s), not a "
        "measurement: no GPU has run the device check here. Route runs stay on CPU cores (the simulator "
        "is CPU-bound).",
    ]
    return "\n".join(lines)


def _this_machine() -> str:
    """The CPU the dry run runs on, and whether it computes bfloat16 natively (the recipe's "auto")."""
    import torch

    from dtcp_bench.provenance import cpu_model
    from dtcp_bench.train.loop import native_bf16

    bf16 = "native bfloat16" if native_bf16(torch.device("cpu")) else "no native bfloat16 (trains in float32)"
    return f"{cpu_model()}, {bf16}"


def to_json(rows: Sequence[Estimate], costs: UnitCosts) -> dict[str, Any]:
    return {"unit_costs": asdict(costs), "steps": [asdict(r) for r in rows]}
