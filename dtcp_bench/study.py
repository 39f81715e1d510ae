"""The whole study in one command: qualified expert → dataset → TCP and DTCP × training seeds → closed-loop
checkpoint selection → evaluation on the held-out suite × evaluation seeds → report.

``dtcp-bench study --profile smoke|quick|paper --out runs/study/NAME`` (``make compare``). Every step is a
stage function the CLI also exposes (``expert qualify``, ``collect``, ``train``, ``evaluate``, ``report``),
called with the profile's settings. Each stage resumes by itself (finished episodes, epochs and route runs
are kept), and the study writes a ledger, ``OUT/study.json``, with each step's inputs hash, outputs and wall
time: a step whose outputs exist with a matching hash is skipped, so an interrupted study continues where it
stopped, and a changed profile is refused rather than mixed with old outputs.

Seeds are separate and recorded: the expert's (its checkpoint JSON), collection (``collect_seed``), student
training (``train_seeds``), evaluation (``eval_seeds``); ``OUT/study.json`` holds all of them.

Layout::

    OUT/study.json                    profile, seeds, steps (hash, wall time, outputs)
    OUT/data/                         the demonstrations (a dataset root)
    OUT/train/{method}_s{seed}/       training runs (checkpoints/, tensorboard/, selected.pt, selection.json)
    OUT/select/{method}_s{seed}/...   closed-loop runs of each run's top-k checkpoints on the select suite
    OUT/agents/{method}_s{seed}.toml  the selected student as an agent spec
    OUT/eval/{name}/                  evaluation results on the held-out suite (students and experts)
    OUT/report/                       tables (md, tex, csv), figures, stats.json
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dtcp_bench.config import CONFIG, Real, build, pydantic_dataclass
from dtcp_bench.errors import ConfigError, DtcpBenchError, UnknownNameError
from dtcp_bench.fileio import atomic_write_bytes, atomic_write_text, sha256_file
from dtcp_bench.provenance import machine

log = logging.getLogger(__name__)

STUDY_FILE = "study.json"
STUDY_FORMAT = "dtcp-study-v1"
STUDENT_ENTRY_POINT = "dtcp_bench.policy.agent:TCPAgent"
REPORT_VERSION = 4  # bump when the report gains sections, so a finished study writes its report again
INTERPRET_DRIVER = "own"  # each student is scored on its own runs (Tables 3-4)


class StudyError(DtcpBenchError):
    """A study cannot go on as asked (an unqualified expert, a changed profile in an existing folder)."""


@pydantic_dataclass(frozen=True, config=CONFIG)
class StudyProfile:
    """Everything a study is made of. Frozen; its hash guards the output folder."""

    name: str
    description: str
    # --- expert
    # the demonstrator: the rule-based expert with synthetic Beta targets (it drives lav far better than the
    # shipped Roach expert, see README); expert=agents/roach.toml distils Roach with every TCP loss on
    expert: str = "agents/rule_based_beta.toml"
    qualify_suite: str = "train"
    qualify_max_routes: int | None = None  # None: the whole suite
    qualify_threshold: Real = 80.0  # [DS]
    qualify_heldout_suite: str | None = "select"  # the held-out gate (towns not trained in); None: none
    qualify_heldout_threshold: Real = 80.0  # [DS]
    # --- collection
    collect_suite: str = "train"
    collect_episodes: int = 28
    collect_seed: int = 0
    collect_perturb: dict[str, Any] | None = None  # recovery data: PerturbConfig fields ({} = its defaults)
    # --- students
    methods: tuple[str, ...] = ("tcp", "dtcp")
    train_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    epochs: int = 60
    batch_size: int = 32
    lr: Real = 1e-4
    keep_top_k: int = 3
    network: dict[str, Any] = field(default_factory=dict)  # TCPConfig overrides
    train: dict[str, Any] = field(
        default_factory=dict
    )  # any other TrainConfig field (schedule, weights, ...)
    diversity_weights: tuple[Real, ...] = ()  # λ_div sweep: extra DTCP runs "dtcp_l{λ}" (paper supplement)
    # --- diagnostics
    blind_seeds: int = 0  # per method, the first this many training seeds are also evaluated blind
    curve_every_epochs: int = 0  # > 0: the first method's first seed keeps a checkpoint this often, and
    # each is driven on the eval suite: the learning curve (DS against optimiser steps and frames seen)
    # --- closed-loop checkpoint selection (the paper keeps the best of the top-3 on a validation suite)
    select_suite: str = "select"  # the selection towns (neither trained on nor held out); "val" is in the
    # training towns, where every checkpoint drives well and the ranking said nothing of the held-out towns
    select_max_routes: int | None = None
    select_seeds: tuple[int, ...] = (0,)
    select_every_epochs: int = 0  # > 0: every run also keeps a checkpoint this often, and those join the
    # top-k as selection candidates (the validation metric keeps falling after the closed-loop DS peaks:
    # README, "What each experiment showed")
    # --- evaluation
    eval_suite: str = "lav"
    eval_max_routes: int | None = None
    eval_seeds: tuple[int, ...] = (0, 1, 2)
    expert_rows: tuple[str, ...] = ("agents/rule_based.toml",)  # Table 1's expert rows
    # --- interpretability (Tables 3–4)
    interpret: bool = True
    interpret_max_routes: int | None = 2
    interpret_max_steps: int = 600
    interpret_stride: int = 10
    # every training seed's student, so the report can average the tables over seeds and compare the
    # methods with the seeds as units; False: the first seed's of each method only (Tables 3-4 as the paper)
    interpret_all_seeds: bool = True
    # --- machine
    workers: int = 2  # processes: evaluations in parallel (one agent each), training runs in parallel
    eval_batch_width: int = 4  # routes a student drives at once per evaluation (its batch_width, lockstep)
    controller: dict[str, Any] = field(default_factory=dict)  # the students' ControllerConfig fields (e.g.
    # the creep rule, creep_after), the same for every student of the study
    n_boot: int = 10_000

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def runs(self) -> list[tuple[str, str, int, float | None]]:
        """(run name, model, training seed, λ_div override) of every student training run."""
        out: list[tuple[str, str, int, float | None]] = [
            (f"{m}_s{s}", m, s, None) for m in self.methods for s in self.train_seeds
        ]
        for lam in self.diversity_weights:
            out += [(f"dtcp_l{lam:g}_s{s}", "dtcp", s, float(lam)) for s in self.train_seeds]
        return out


def _study_recipe(**changes: Any) -> dict[str, Any]:
    """The ``study`` recipe's TrainConfig fields other than those the profile sets itself (lr, batch)."""
    from dtcp_bench.train.recipes import STUDY_RECIPE

    fields = {k: v for k, v in STUDY_RECIPE.items() if k not in ("lr", "batch_size")}
    return {**fields, **changes}


def _study_network() -> dict[str, Any]:
    """The ``study`` recipe's TCPConfig fields (the auxiliary semantic head)."""
    from dtcp_bench.train.recipes import STUDY_NETWORK

    return dict(STUDY_NETWORK)


PROFILES: dict[str, StudyProfile] = {
    "smoke": StudyProfile(
        name="smoke",
        description="CI: every stage on a toy budget (minutes); its numbers mean nothing.",
        qualify_suite="smoke",
        qualify_max_routes=1,
        qualify_threshold=0.0,
        qualify_heldout_suite=None,
        collect_suite="smoke",
        collect_episodes=2,
        train_seeds=(0, 1),
        epochs=2,
        batch_size=16,
        keep_top_k=2,
        network={"base_width": 8},
        train={"schedule": "cosine", "warmup_steps": 2, "val_metric": "tcp", "restart_weight": 2.0},
        collect_perturb={"rate": 0.2},
        blind_seeds=1,
        curve_every_epochs=1,
        controller={"creep_after": 8.0},
        select_suite="smoke",
        select_max_routes=1,
        eval_suite="smoke",
        eval_seeds=(0,),
        interpret_max_routes=1,
        interpret_max_steps=40,
        n_boot=500,
    ),
    "quick": StudyProfile(
        name="quick",
        description=(
            "The README's main command: the whole design (5 training seeds per method, closed-loop "
            "selection on 2 routes, one in each selection town, held-out towns, a blind ablation and a "
            "learning curve) at a budget for 2 CPU cores (README: its measured wall time), with the "
            "recipe that makes the students use their camera (recovery data, an auxiliary semantic "
            "loss, rare-event and standstill weights, bf16)."
        ),
        qualify_max_routes=None,
        collect_episodes=56,
        collect_perturb={},
        epochs=4,
        batch_size=64,
        lr=1e-3,
        keep_top_k=2,
        network=_study_network(),
        train=_study_recipe(samples_per_epoch=15_000, warmup_steps=200),
        blind_seeds=2,
        curve_every_epochs=2,
        select_max_routes=2,  # select.toml interleaves its towns: one route of each
        eval_suite="lav-quick",
        eval_seeds=(0,),
        controller={"creep_after": 8.0},
        interpret_max_routes=1,
        interpret_max_steps=400,
    ),
    "paper": StudyProfile(
        name="paper",
        description=(
            "Full scale (a GPU or a cluster): every training route, TCP's 60 epochs, selection among "
            "the top-3 and every 10th epoch on the whole select suite, lav × 3 evaluation seeds."
        ),
        collect_episodes=112,
        blind_seeds=2,
        curve_every_epochs=10,
        select_every_epochs=10,
        interpret_max_routes=None,
        interpret_max_steps=2000,
    ),
}


def get_profile(name: str, overrides: dict[str, Any] | None = None) -> StudyProfile:
    """A named profile with ``overrides`` (any StudyProfile field) applied and checked."""
    if name not in PROFILES:
        raise UnknownNameError("profile", name, list(PROFILES))
    profile = PROFILES[name]
    if overrides:
        current = {f.name: getattr(profile, f.name) for f in dataclasses.fields(StudyProfile)}
        typed = {  # JSON lists stand for the tuple fields
            key: tuple(value) if isinstance(current.get(key), tuple) and isinstance(value, list) else value
            for key, value in overrides.items()
        }
        profile = build(StudyProfile, {**current, **typed})
    for method in profile.methods:
        if method not in ("tcp", "dtcp"):
            raise ConfigError(None, "methods", "tcp and/or dtcp", method)
    if not profile.train_seeds or len(set(profile.train_seeds)) != len(profile.train_seeds):
        raise ConfigError(None, "train_seeds", "distinct seeds", profile.train_seeds)
    for run, model, seed, lam in profile.runs():  # every TrainConfig value checked before any step
        train_config(profile, Path("."), run, model, seed, lam)
    if profile.collect_perturb is not None:
        from dtcp_bench.data.collect import PerturbConfig

        build(PerturbConfig, profile.collect_perturb, "collect_perturb")
    from dtcp_bench.policy.controllers import ControllerConfig

    build(ControllerConfig, profile.controller, "controller")
    for name in ("select_every_epochs", "curve_every_epochs"):
        value = getattr(profile, name)
        if value < 0:  # the types are StudyProfile's own check
            raise ConfigError(None, name, "an integer >= 0 (epochs; 0: off)", value)
    if profile.eval_batch_width < 1:
        raise ConfigError(None, "eval_batch_width", "an integer >= 1", profile.eval_batch_width)
    return profile


def train_config(profile: StudyProfile, out: Path, run: str, model: str, seed: int, lam: float | None) -> Any:
    """The TrainConfig of one of the study's training runs."""
    from dtcp_bench.models.config import TCPConfig, model_config_values
    from dtcp_bench.train import TrainConfig

    network = model_config_values(profile.network)
    extra = dict(profile.train)
    for name in ("data", "model", "seed", "epochs", "batch_size", "lr", "keep_top_k", "device", "network"):
        if name in extra:
            raise ConfigError(None, f"train.{name}", "a field the profile sets itself, not under train", name)
    curve = profile.curve_every_epochs if run == profile.runs()[0][0] else 0
    keep_every = math.gcd(curve, profile.select_every_epochs)  # gcd(n, 0) = n; 0 when both are off
    return build(
        TrainConfig,
        {
            "data": out / "data",
            "model": model,
            "seed": seed,
            "epochs": profile.epochs,
            "batch_size": profile.batch_size,
            "lr": profile.lr,
            "keep_top_k": profile.keep_top_k,
            "device": "cpu",
            "diversity_weight": lam,
            "network": build(TCPConfig, network, "network"),
            **({"keep_every_epochs": keep_every} if keep_every else {}),
            **extra,
        },
        "train",
    )


def _hash(obj: Any) -> str:
    """A short id of a step's inputs for the ledger. Not :func:`~dtcp_bench.provenance.canonical_hash`:
    finished studies resume by these ids, which hash another JSON text (``default=str``, default spacing)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


# profile fields that do not change a study's results: a study folder resumes across a change of them
# (interpret_all_seeds changes only the interpretation, whose step inputs and the report's record it: a
# change re-runs those two steps, and a study from before the field resumes with either value)
NOT_IDENTITY = ("description", "workers", "interpret_all_seeds")
STUDY_VERDICT = "qualification.json"  # the study's own verdict, in OUT/qualify/
# what a field meant in ledgers written before it existed, where its default is not that old behaviour
PREDATED: dict[str, Any] = {"qualify_heldout_suite": None}  # studies before the held-out gate ran none


def _identity_hash(profile: dict[str, Any]) -> str:
    """The hash of what a study's results depend on. A field the stored profile predates counts as what
    the study did without it: its ``PREDATED`` value, else its default (added to keep the old behaviour)."""
    full = {**{k: v for k, v in PREDATED.items() if k not in profile}, **profile}
    for f in dataclasses.fields(StudyProfile):
        if f.name not in full and f.default is not dataclasses.MISSING:
            full[f.name] = f.default
        elif f.name not in full and f.default_factory is not dataclasses.MISSING:
            full[f.name] = f.default_factory()
    return _hash({k: v for k, v in full.items() if k not in NOT_IDENTITY})


class Ledger:
    """``OUT/study.json``: which steps are done, with what inputs, how long they took. Written atomically.

    A folder holds one study: a profile that differs in anything but ``NOT_IDENTITY`` is refused."""

    def __init__(self, out: Path, profile: StudyProfile) -> None:
        self.path = out / STUDY_FILE
        self.profile = profile
        data: dict[str, Any] = {}
        if self.path.exists():
            try:
                data = json.loads(self.path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise StudyError(f"{self.path}: not valid JSON ({exc}); delete it to start over") from None
            if not isinstance(data, dict):
                raise StudyError(
                    f"{self.path}: expected a JSON object (a study ledger), got {type(data).__name__}; "
                    "delete it to start over"
                )
            if _identity_hash(data.get("profile", {})) != _identity_hash(profile.to_dict()):
                old = data.get("profile", {}).get("name")
                raise StudyError(
                    f"{out} holds a study of another profile (profile {old!r}, hash "
                    f"{data.get('profile_hash')}); use another --out, or delete {self.path} to start over"
                )
        if data:  # the same study: its text and worker count may have changed, the results cannot have
            data["profile"], data["profile_hash"] = profile.to_dict(), _hash(profile.to_dict())
        self.data = data or {
            "format": STUDY_FORMAT,
            "profile": profile.to_dict(),
            "profile_hash": _hash(profile.to_dict()),
            "seeds": {
                "collect": profile.collect_seed,
                "train": list(profile.train_seeds),
                "select": list(profile.select_seeds),
                "eval": list(profile.eval_seeds),
            },
            "steps": {},
        }

    def done(self, step: str, inputs: Any) -> dict[str, Any] | None:
        entry = self.data["steps"].get(step)
        if entry and entry.get("inputs_hash") == _hash(inputs) and entry.get("status") == "done":
            return dict(entry)
        return None

    def record(self, step: str, inputs: Any, outputs: dict[str, Any], seconds: float) -> None:
        self.data["steps"][step] = {
            "status": "done",
            "inputs_hash": _hash(inputs),
            "outputs": outputs,
            "wall_s": round(seconds, 1),
            "machine": machine(),  # a wall time means little without it (README, *Speed*)
        }
        self.save()

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path, json.dumps(self.data, indent=2, default=str) + "\n")


def _step(
    ledger: Ledger, name: str, inputs: Any, fn: Callable[[], dict[str, Any]], echo: Callable[[str], None]
) -> dict[str, Any]:
    """Run ``fn`` unless the ledger has ``name`` done with the same inputs; record outputs and wall time."""
    found = ledger.done(name, inputs)
    if found is not None:
        echo(f"[study] {name}: done earlier ({found['wall_s']} s), skipped")
        return dict(found["outputs"])
    echo(f"[study] {name} ...")
    start = time.perf_counter()
    outputs = fn()
    seconds = time.perf_counter() - start
    ledger.record(name, inputs, outputs, seconds)
    echo(f"[study] {name}: {seconds:.0f} s")
    return outputs


# ------------------------------------------------------------------------------------------------ steps


def _spec_identity(spec_path: str) -> dict[str, Any]:
    from dtcp_bench.rollout.agent_spec import load_agent_spec

    spec = load_agent_spec(spec_path)
    return {"name": spec.name, "spec_hash": spec.spec_hash}


def _demonstrator(profile: StudyProfile) -> str:
    """The expert every student of the study learns from (its spec's name), tagged on their results."""
    return str(_spec_identity(profile.expert)["name"])


def qualify_expert(profile: StudyProfile, out: Path) -> dict[str, Any]:
    """The expert's qualification verdict: reused from a stored verdict (beside its checkpoint, or from an
    earlier run of this study) that measured this spec (same spec hash) on the same suite and, when the
    profile has one, the same held-out gate, judged against this profile's thresholds; otherwise evaluated
    now. The study writes its verdict in its own folder, never over a shipped one."""
    from dtcp_bench.evaluate.qualify import qualify, verdict_path
    from dtcp_bench.rollout.agent_spec import load_agent_spec

    spec = load_agent_spec(profile.expert)
    for stored in dict.fromkeys([verdict_path(spec, out / "qualify"), out / "qualify" / STUDY_VERDICT]):
        if not stored.exists():
            continue
        judged = _judge_stored_verdict(json.loads(stored.read_text()), spec.spec_hash, profile)
        if judged is None:
            continue
        ready, ds, message = judged
        if not ready:
            raise StudyError(f"{profile.expert}: not qualified ({message}); see {stored}")
        return {"ready": True, "global_ds": ds, "source": str(stored), "reused": True}
    ready, verdict = qualify(
        spec.path,
        profile.qualify_suite,
        [0],
        profile.qualify_threshold,
        out_dir=out / "qualify",
        workers=profile.workers,
        max_routes=profile.qualify_max_routes,
        heldout_suite=profile.qualify_heldout_suite,
        heldout_threshold_ds=profile.qualify_heldout_threshold,
        verdict_file=out / "qualify" / STUDY_VERDICT,
    )
    if not ready:
        raise StudyError(f"{profile.expert}: {verdict['message']}")
    return {"ready": True, "global_ds": verdict["global_ds"], "source": str(out / "qualify"), "reused": False}


def _judge_stored_verdict(
    verdict: dict[str, Any], spec_hash: str, profile: StudyProfile
) -> tuple[bool, float, str] | None:
    """(ready under this profile's thresholds, DS, why) from a stored verdict that measured what the
    profile asks for, else None (it must be measured again)."""
    from dtcp_bench.world.suite import load_suite, suite_hash

    max_routes = verdict.get("max_routes")
    # absent in verdicts from before it was recorded: the name decides
    stored_hash = verdict.get("suite_hash")
    if (
        verdict.get("agent", {}).get("spec_hash") != spec_hash
        or Path(str(verdict.get("suite"))).stem != Path(profile.qualify_suite).stem
        or (stored_hash is not None and stored_hash != suite_hash(load_suite(profile.qualify_suite)))
        or (max_routes is not None and max_routes != profile.qualify_max_routes)
    ):
        return None
    ds = float(verdict.get("global_ds", -1.0))
    why = [f"global DS {ds:.1f} on {profile.qualify_suite} (needs {profile.qualify_threshold:g})"]
    ready = ds >= profile.qualify_threshold
    gate = profile.qualify_heldout_suite
    if gate is not None:
        heldout = verdict.get("heldout") or {}
        if (
            Path(str(heldout.get("suite"))).stem != Path(gate).stem
            or "global_ds" not in heldout
            # the held-out suite must be the same file: a held-out verdict without its hash is measured again
            or heldout.get("suite_hash") != suite_hash(load_suite(gate))
        ):
            return None
        held_ds = float(heldout["global_ds"])
        why.append(f"{held_ds:.1f} on {gate} (needs {profile.qualify_heldout_threshold:g})")
        ready = ready and held_ds >= profile.qualify_heldout_threshold
    return ready, ds, ", ".join(why)


def collect_data(profile: StudyProfile, out: Path, progress: bool, backend: str = "local") -> dict[str, Any]:
    from dtcp_bench.data.collect import PerturbConfig, collect

    perturb = None if profile.collect_perturb is None else PerturbConfig(**profile.collect_perturb)
    summary = collect(
        profile.expert,
        profile.collect_suite,
        profile.collect_episodes,
        profile.collect_seed,
        out / "data",
        workers=profile.workers,
        progress=progress,
        perturb=perturb,
        semantic=_needs_semantic(profile),
        backend=backend,
    )
    keep = ("episodes", "frames", "mean_driving_score")
    return {"root": str(out / "data"), **{k: summary[k] for k in keep if k in summary}}


def _needs_semantic(profile: StudyProfile) -> bool:
    """Whether the students' recipe reads the camera's class map (the auxiliary semantic loss)."""
    return float(profile.train.get("semantic_weight", 0.0)) > 0


def _train_one(args: tuple[dict[str, Any], str]) -> str:
    """One training run in a worker process (one torch thread, so two runs share two cores)."""
    import torch

    from dtcp_bench.train import TrainConfig, train

    torch.set_num_threads(1)
    config_dict, out = args
    config = TrainConfig.from_dict(config_dict)
    return str(train(config, out))


def train_students(
    profile: StudyProfile, out: Path, progress: bool, backend: str = "local"
) -> dict[str, Any]:
    """Every training run of the study: ``profile.workers`` at a time in local processes (one torch thread
    each), or with ``backend="ray"`` each a Ray task (one CPU, and one GPU when the cluster has them; the
    runs write under ``out``, a path every node must see)."""
    jobs = []
    for run, model, seed, lam in profile.runs():
        config = train_config(profile, out, run, model, seed, lam)
        jobs.append((config.to_dict(), str(out / "train" / run)))
    workers = max(1, min(profile.workers, len(jobs)))
    if backend == "ray":
        from dtcp_bench.rollout.workers import ensure_ray

        ray = ensure_ray(profile.workers)
        gpus = 1 if ray.cluster_resources().get("GPU", 0) >= 1 else 0
        task = ray.remote(num_cpus=1, num_gpus=gpus)(_train_one)
        refs = [task.remote(job) for job in jobs]
        from tqdm import tqdm

        bar = tqdm(total=len(refs), desc="training runs (Ray)", disable=not progress)
        remaining = list(refs)
        while remaining:
            _, remaining = ray.wait(remaining, num_returns=1)
            bar.update(1)
        bar.close()
        best = ray.get(refs)
    elif workers == 1:
        best = [_train_one(job) for job in jobs]
    else:
        from tqdm import tqdm

        with ProcessPoolExecutor(max_workers=workers) as pool:
            best = list(
                tqdm(pool.map(_train_one, jobs), total=len(jobs), desc="training runs", disable=not progress)
            )
    return {"runs": {run: path for (run, *_), path in zip(profile.runs(), best, strict=True)}}


def write_student_spec(
    path: Path,
    name: str,
    checkpoint: Path,
    description: str,
    blind: bool = False,
    batch_width: int = 1,
    controller: dict[str, Any] | None = None,
) -> Path:
    """An agent spec for a student checkpoint (relative path, so the folder can move); ``blind``: the camera
    ablation (``TCPAgent(blind=True)``); ``batch_width``: routes it drives at once in an evaluation;
    ``controller``: ControllerConfig fields (e.g. the creep rule)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rel = os.path.relpath(checkpoint, path.parent)
    kwargs = [f"blind = {'true' if blind else 'false'}", f"batch_width = {int(batch_width)}"]
    # JSON strings are TOML basic strings: quotes and backslashes in names and paths come out escaped
    text = (
        f"name = {json.dumps(name)}\n"
        f"entry_point = {json.dumps(STUDENT_ENTRY_POINT)}\n"
        f"checkpoint = {json.dumps(rel)}\n"
        f"description = {json.dumps(description)}\n"
        "\n[kwargs]\n" + "".join(f"{line}\n" for line in kwargs)
    )
    if controller:
        text += "\n[kwargs.controller]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in controller.items())
    path.write_text(text)
    return path


def _student_spec(
    profile: StudyProfile, path: Path, name: str, checkpoint: Path, description: str, blind: bool = False
) -> Path:
    return write_student_spec(
        path,
        name,
        checkpoint,
        description,
        blind=blind,
        batch_width=profile.eval_batch_width,
        controller=profile.controller,
    )


def _evaluate_one(job: dict[str, Any], workers: int = 1, backend: str = "local") -> dict[str, Any]:
    """One evaluation: its route runs on ``workers`` processes (one inside a pool's worker; its routes in
    lockstep when the agent allows), or, with ``backend="ray"``, from a driver thread with its route runs
    as Ray tasks on ``workers`` workers."""
    from dtcp_bench.evaluate import evaluate
    from dtcp_bench.evaluate.qualify import global_driving_score

    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    summary = evaluate(**job, workers=workers, resume=True, progress=False, backend=backend)
    return {"results": str(job["out_dir"]), "global_ds": global_driving_score(summary)}


def evaluate_many(
    jobs: dict[str, dict[str, Any]], workers: int, progress: bool, desc: str, backend: str = "local"
) -> dict[str, dict[str, Any]]:
    """Run several evaluations (name → ``evaluate`` keyword arguments); returns name → {"results",
    "global_ds"}. ``backend="local"``: ``workers`` evaluations at a time, each on one core (a lone one on
    all ``workers``). ``"ray"``:
    ``workers`` at a time from driver threads, every route run a Ray task (up to ``workers`` Ray workers
    per evaluation; the cluster schedules them). Each evaluation resumes by itself, so an interrupted batch
    loses only the route runs in flight."""
    from tqdm import tqdm

    results: dict[str, dict[str, Any]] = {}
    bar = tqdm(total=len(jobs), unit="evaluation", desc=desc, disable=not progress)
    try:
        if backend == "ray" and jobs:
            from concurrent.futures import ThreadPoolExecutor

            from dtcp_bench.rollout.workers import ensure_ray

            ensure_ray(workers)  # once, before the threads
            # at most `workers` evaluations at once, each on up to `workers` Ray workers
            with ThreadPoolExecutor(max_workers=max(1, min(len(jobs), workers))) as threads:
                futures = {n: threads.submit(_evaluate_one, jobs[n], workers, "ray") for n in jobs}
                for name, future in futures.items():
                    results[name] = future.result()
                    bar.update(1)
            return results
        if workers <= 1 or len(jobs) <= 1:  # one evaluation: its route runs spread over the workers
            for name, job in jobs.items():
                results[name] = _evaluate_one(job, max(1, workers))
                bar.update(1)
            return results
        from dtcp_bench.rollout.workers import single_threaded_pool

        names = list(jobs)
        pool = single_threaded_pool(min(workers, len(jobs)), None, ())
        with pool:
            for name, result in zip(names, pool.imap(_evaluate_one, [jobs[n] for n in names]), strict=True):
                results[name] = result
                bar.update(1)
    finally:
        bar.close()
    return results


def selection_candidates(run_dir: Path, every_epochs: int = 0) -> list[dict[str, Any]]:
    """A training run's checkpoints to drive for selection: its top-k by the validation metric
    (``checkpoints/index.json``) and, with ``every_epochs`` > 0, the kept ``checkpoints/every/`` ones at
    multiples of it that are not already in the top-k, with their epoch's validation metric from
    ``metrics.jsonl``. Each entry: ``epoch``, ``val_loss``, ``file`` (relative to ``checkpoints/``)."""
    from dtcp_bench.report.diagnostics import METRICS_FILE, read_metrics

    index = json.loads((run_dir / "checkpoints" / "index.json").read_text())
    candidates = [dict(entry) for entry in index["top"]]
    if every_epochs <= 0:
        return candidates
    metric = {int(row["epoch"]): float(row["val_metric"]) for row in read_metrics(run_dir)}
    taken = {int(c["epoch"]) for c in candidates}
    for name in index.get("every", []):
        epoch = _checkpoint_epoch(name)
        if epoch % every_epochs or epoch in taken:
            continue
        if epoch not in metric:
            raise ConfigError(run_dir / METRICS_FILE, f"epoch {epoch}", "its validation metric", "no line")
        candidates.append({"epoch": epoch, "val_loss": metric[epoch], "file": f"every/{name}"})
    return candidates


def _checkpoint_epoch(name: str) -> int:
    """The epoch of a kept checkpoint file, ``epoch_NNN.pt`` → NNN."""
    return int(Path(name).stem.removeprefix("epoch_"))


SELECTION_RULE = "highest global DS on the select suite; ties: lower validation loss, then earlier epoch"


@dataclass(frozen=True)
class SelectionSetup:
    """How a run's candidates are driven: the select suite, its seeds and route cap, which periodic
    checkpoints join the top-k, and the students' evaluation settings (lockstep width, controller)."""

    suite: str = "select"
    seeds: tuple[int, ...] = (0,)
    max_routes: int | None = None
    every_epochs: int = 0
    batch_width: int = 4
    controller: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, profile: StudyProfile) -> SelectionSetup:
        return cls(
            suite=profile.select_suite,
            seeds=tuple(profile.select_seeds),
            max_routes=profile.select_max_routes,
            every_epochs=profile.select_every_epochs,
            batch_width=profile.eval_batch_width,
            controller=dict(profile.controller),
        )


def candidate_jobs(
    run_dir: Path, run: str, drive_dir: Path, setup: SelectionSetup, tags: dict[str, Any] | None = None
) -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
    """One ``evaluate`` job per selection candidate of a training run: (job name, candidate entry, job
    keyword arguments). Agent specs and results go under ``drive_dir/{candidate}``."""
    jobs = []
    for entry in selection_candidates(run_dir, setup.every_epochs):
        ckpt = run_dir / "checkpoints" / entry["file"]
        stem = Path(entry["file"]).stem + ("_every" if entry["file"].startswith("every/") else "")
        spec = write_student_spec(
            drive_dir / f"{stem}.toml",
            f"{Path(run).name}_{stem}",
            ckpt,
            f"{Path(run).name} candidate {stem}",
            batch_width=setup.batch_width,
            controller=setup.controller,
        )
        job = {
            "agent_spec_path": spec,
            "suite_path": setup.suite,
            "seeds": list(setup.seeds),
            "out_dir": drive_dir / stem,
            "max_routes": setup.max_routes,
            "tags": {**(tags or {}), "role": "candidate"},
        }
        jobs.append((f"{run}/{stem}", entry, job))
    return jobs


def choose_checkpoint(
    run_dir: Path, candidates: list[dict[str, Any]], setup: SelectionSetup
) -> dict[str, Any]:
    """Keep the best driven candidate (``SELECTION_RULE``) as ``run_dir/selected.pt`` and write
    ``run_dir/selection.json``; returns the selection record."""
    if not candidates:
        raise ConfigError(run_dir / "checkpoints" / "index.json", "top", "at least one checkpoint", "none")
    best = sorted(candidates, key=lambda c: (-c["global_ds"], c["val_loss"], c["epoch"]))[0]
    atomic_write_bytes(run_dir / "selected.pt", (run_dir / "checkpoints" / best["file"]).read_bytes())
    selection = {
        "selected": best["file"],
        "epoch": best["epoch"],
        "global_ds": best["global_ds"],
        "rule": SELECTION_RULE,
        "select_suite": setup.suite,
        "select_max_routes": setup.max_routes,
        "select_seeds": list(setup.seeds),
        "select_every_epochs": setup.every_epochs,
        "controller": setup.controller,
        "candidates": sorted(candidates, key=lambda c: c["epoch"]),
        "sha256": sha256_file(run_dir / "selected.pt"),
    }
    (run_dir / "selection.json").write_text(json.dumps(selection, indent=2) + "\n")
    return selection


def select_runs(
    run_dirs: dict[str, Path],
    drive_dirs: dict[str, Path],
    setup: SelectionSetup,
    workers: int,
    progress: bool,
    tags: dict[str, dict[str, Any]] | None = None,
    backend: str = "local",
) -> dict[str, dict[str, Any]]:
    """Closed-loop selection of several training runs (name → run folder): every candidate of every run is
    driven (``workers`` evaluations at a time, each resumable), then each run keeps its best. A run's
    candidate results go to ``drive_dirs[run]/{candidate}``. Returns run → selection record."""
    jobs: dict[str, dict[str, Any]] = {}
    entries: dict[str, list[tuple[str, dict[str, Any]]]] = {}
    for run, run_dir in run_dirs.items():
        for key, entry, job in candidate_jobs(run_dir, run, drive_dirs[run], setup, (tags or {}).get(run)):
            jobs[key] = job
            entries.setdefault(run, []).append((key, entry))
    driven = evaluate_many(jobs, workers, progress, "select: candidates", backend)
    return {
        run: choose_checkpoint(run_dir, [{**e, **driven[k]} for k, e in entries.get(run, [])], setup)
        for run, run_dir in run_dirs.items()
    }


def select_checkpoints(
    profile: StudyProfile, out: Path, progress: bool, backend: str = "local"
) -> dict[str, Any]:
    """Closed-loop selection: each run's top-k checkpoints (by validation loss) are driven on the select
    suite; the best global DS wins (ties: the lower validation loss). Writes ``selected.pt`` and
    ``selection.json`` in the run folder and ``OUT/agents/{run}.toml``."""
    runs = profile.runs()
    learned = _demonstrator(profile)
    tags = {
        run: {"method": model, "train_seed": seed, "demonstrator": learned} for run, model, seed, _ in runs
    }
    selections = select_runs(
        {run: out / "train" / run for run, *_ in runs},
        {run: out / "select" / run for run, *_ in runs},
        SelectionSetup.of(profile),
        profile.workers,
        progress,
        tags,
        backend,
    )
    chosen: dict[str, Any] = {}
    for run, model, seed, lam in runs:
        run_dir = out / "train" / run
        label = model if lam is None else f"dtcp λ={lam:g}"
        _student_spec(
            profile,
            out / "agents" / f"{run}.toml",
            run,
            run_dir / "selected.pt",
            f"{label}, training seed {seed}",
        )
        if lam is None and seed in profile.train_seeds[: profile.blind_seeds]:
            _student_spec(
                profile,
                out / "agents" / f"{run}_blind.toml",
                f"{run}_blind",
                run_dir / "selected.pt",
                f"{label}, training seed {seed}, blind (every image at the normalisation mean)",
                blind=True,
            )
        chosen[run] = {"selected": selections[run]["selected"], "global_ds": selections[run]["global_ds"]}
    return chosen


def evaluate_all(profile: StudyProfile, out: Path, progress: bool, backend: str = "local") -> dict[str, Any]:
    results: dict[str, Any] = {}
    entries: list[tuple[str, str, dict[str, Any]]] = []
    learned = _demonstrator(profile)
    for spec_path in profile.expert_rows:
        ident = _spec_identity(spec_path)
        entries.append((f"expert_{ident['name']}", spec_path, {"method": ident["name"], "role": "expert"}))
    for run, model, seed, lam in profile.runs():
        method = model if lam is None else f"dtcp_l{lam:g}"
        tags = {"method": method, "train_seed": seed, "role": "student", "demonstrator": learned}
        if lam is not None:
            tags["diversity_weight"] = lam
        entries.append((run, str(out / "agents" / f"{run}.toml"), tags))
        if lam is None and seed in profile.train_seeds[: profile.blind_seeds]:
            blind_tags = {"method": f"{model}_blind", "train_seed": seed, "role": "ablation", "of": model}
            blind_tags["demonstrator"] = learned
            entries.append((f"{run}_blind", str(out / "agents" / f"{run}_blind.toml"), blind_tags))
    jobs = {
        name: {
            "agent_spec_path": spec_path,
            "suite_path": profile.eval_suite,
            "seeds": list(profile.eval_seeds),
            "out_dir": out / "eval" / name,
            "max_routes": profile.eval_max_routes,
            "tags": tags,
        }
        for name, spec_path, tags in entries
    }
    results.update(evaluate_many(jobs, profile.workers, progress, "evaluate", backend))
    return results


def learning_curve(
    profile: StudyProfile, out: Path, progress: bool, backend: str = "local"
) -> dict[str, Any]:
    """Drive every learning-curve checkpoint of the curve run (``checkpoints/every/``) on the eval suite; the
    report plots their DS against optimiser steps and frames seen, beside the run's open-loop metrics."""
    run, model, seed, _ = profile.runs()[0]
    run_dir = out / "train" / run
    jobs, epochs, reused = {}, {}, {}
    selected = _evaluated_selection(out, run)
    learned = _demonstrator(profile)
    for ckpt in sorted((run_dir / "checkpoints" / "every").glob("epoch_*.pt")):
        epoch = _checkpoint_epoch(ckpt.name)
        if epoch % profile.curve_every_epochs:  # kept for selection only (select_every_epochs)
            continue
        epochs[ckpt.stem] = epoch
        if selected is not None and sha256_file(ckpt) == selected["sha256"]:
            # the selected checkpoint, already driven on this suite and these seeds by `evaluate`
            reused[ckpt.stem] = {**selected, "reused": True}
            continue
        spec = _student_spec(
            profile,
            out / "curve" / f"{ckpt.stem}.toml",
            f"{run}_{ckpt.stem}",
            ckpt,
            f"{run} after epoch {epoch}",
        )
        jobs[ckpt.stem] = {
            "agent_spec_path": spec,
            "suite_path": profile.eval_suite,
            "seeds": list(profile.eval_seeds),
            "out_dir": out / "curve" / ckpt.stem,
            "max_routes": profile.eval_max_routes,
            "tags": {
                "method": model,
                "train_seed": seed,
                "role": "curve",
                "epoch": epoch,
                "demonstrator": learned,
            },
        }
    driven = {**reused, **evaluate_many(jobs, profile.workers, progress, "learning curve", backend)}
    points = {name: {"epoch": epochs[name], **driven[name]} for name in sorted(driven)}
    return {"run": str(run_dir), "points": points}


def _evaluated_selection(out: Path, run: str) -> dict[str, Any] | None:
    """The selected checkpoint of ``run`` (its sha256) and its evaluation (``OUT/eval/run``: results folder,
    global DS), when both are on disk; else None. The learning curve reuses that evaluation for a kept
    checkpoint with the same bytes: same weights, suite, seeds, controller and batch width, so the same
    route runs (the drive is deterministic)."""
    from dtcp_bench.evaluate.qualify import global_driving_score

    selection, summary = out / "train" / run / "selection.json", out / "eval" / run / "summary.json"
    if not (selection.is_file() and summary.is_file()):
        return None
    return {
        "results": str(out / "eval" / run),
        "global_ds": global_driving_score(json.loads(summary.read_text())),
        "sha256": json.loads(selection.read_text())["sha256"],
    }


def run_interpret(profile: StudyProfile, out: Path) -> dict[str, Any]:
    from dtcp_bench.evaluate.interpret_run import interpret

    seeds = profile.train_seeds if profile.interpret_all_seeds else profile.train_seeds[:1]
    specs = [str(out / "agents" / f"{m}_s{s}.toml") for m in profile.methods for s in seeds]
    summary = interpret(
        specs,
        profile.eval_suite,
        out / "interpret",
        seeds=list(profile.eval_seeds[:1]),
        max_routes=profile.interpret_max_routes,
        max_steps=profile.interpret_max_steps,
        stride=profile.interpret_stride,
        driver=INTERPRET_DRIVER,
        workers=profile.workers,
    )
    return {"out": str(out / "interpret"), "n_frames": summary.get("n_frames")}


def paper_differences(profile: StudyProfile, out: Path | None = None) -> list[str]:
    """What this profile does differently from the paper (DTCP, ICCV 2025, on TCP's recipe): the report's
    notes. ``out``: the study folder, whose training runs say which precision ``bf16 = "auto"`` chose."""
    from dtcp_bench.models.config import TCPConfig
    from dtcp_bench.train import TrainConfig

    config = train_config(profile, Path("."), *profile.runs()[0])
    net, paper_net = config.network, TCPConfig(resnet_depth=34, base_width=64, layer4_stride=2)
    notes = [
        f"World: highway-env towns and a top-down camera of {net.image_size[0]}×{net.image_size[1]} px, not "
        "CARLA's 900×256 front camera; the leaderboard's scoring with thresholds scaled to this world.",
        f"Expert: {profile.expert} (the paper distils Roach, an RL expert"
        + (
            "; a rule-based expert has no latent or value, so the feature and value losses are off)."
            if "rule_based" in profile.expert
            else ")."
        ),
        f"Encoder: ResNet-{net.resnet_depth} of base width {net.base_width} from random weights, layer-4 "
        f"map {'8×8' if net.layer4_stride == 1 else 'at stride 2'} (paper: ImageNet "
        f"ResNet-{paper_net.resnet_depth}, width 64, 8×29 map).",
        f"Data: {profile.collect_episodes} episodes of {profile.collect_suite} at 10 Hz"
        + (f", 1 frame in {config.frame_stride}" if config.frame_stride > 1 else "")
        + (
            ", with recovery data (steer offsets, the expert's clean labels)"
            if profile.collect_perturb is not None
            else ""
        )
        + " (paper: 189K frames at 2 Hz from 4 CARLA towns).",
    ]
    tcp = TrainConfig()
    changed = {
        name: getattr(config, name)
        for name in (
            "schedule",
            "warmup_steps",
            "val_metric",
            "samples_per_epoch",
            "standstill_weight",
            "restart_weight",
            "speed_input_noise",
            "augment_prob",
            "semantic_weight",
            "reason_weights",
            "bf16",
        )
        if getattr(config, name) != getattr(tcp, name)
    }
    budget = f"{profile.epochs} epochs, batch {profile.batch_size}, lr {profile.lr:g}"
    notes.append(
        f"Training: {budget} (TCP: 60 epochs, batch 32 per GPU, lr 1e-4, StepLR); also "
        + (", ".join(f"{k} = {v}" for k, v in changed.items()) if changed else "nothing else")
        + ". Every such setting is the same for TCP and DTCP."
    )
    if config.bf16 == "auto":
        notes.append(
            "Precision: bf16 = auto, bfloat16 autocast where the device computes it natively (a CPU with "
            "AMX or AVX512-BF16, a CUDA GPU), float32 elsewhere (emulated bfloat16 ran 12x slower)"
            + (f"; these runs: {_run_precisions(profile, out)}." if out is not None else ".")
        )
    if config.semantic_weight > 0:
        size, refine = net.semantic_size, net.semantic_refine_size or net.semantic_size
        notes.append(
            "Auxiliary loss (not in TCP or DTCP): a semantic head on the layer-4 map (3×3 convs, the second "
            f"at {refine[0]}×{refine[1]}, logits at {size[0]}×{size[1]}) trained on the "
            f"camera's exact class map (weight {config.semantic_weight:g}); it stands in for TCP's feature "
            "loss, which needs an RL expert's latent, and only trains the encoder (driving never reads it)."
        )
    if profile.controller:
        settings = ", ".join(f"{k} = {v}" for k, v in profile.controller.items())
        notes.append(f"Student controller: {settings} (TCP's agent has no creep rule; TransFuser's has one).")
    periodic = (
        f" and of the checkpoints every {profile.select_every_epochs} epochs"
        if profile.select_every_epochs
        else ""
    )
    notes.append(
        f"Selection: the best of the top-{profile.keep_top_k} by the {config.val_metric} validation metric"
        f"{periodic}, driven on {profile.select_suite} (paper: top-3 by val_loss on validation routes)."
    )
    return notes


def _run_precisions(profile: StudyProfile, out: Path) -> str:
    """The precision each training run of the study recorded (metrics.jsonl), e.g. "float32 (10 runs)"."""
    from dtcp_bench.train.loop import read_metrics

    counts: dict[str, int] = {}
    for run, *_ in profile.runs():
        rows = read_metrics(out / "train" / run)
        precision = str(rows[-1].get("precision", "not recorded")) if rows else "not trained"
        counts[precision] = counts.get(precision, 0) + 1
    return ", ".join(f"{name} ({n} run{'s' if n != 1 else ''})" for name, n in sorted(counts.items()))


def make_report(
    profile: StudyProfile, out: Path, eval_outputs: dict[str, Any], curve: dict[str, Any] | None = None
) -> dict[str, Any]:
    from dtcp_bench.report.build import build_report

    folders = [Path(v["results"]) for v in eval_outputs.values()]
    interpret_dir = out / "interpret" if profile.interpret else None
    train_runs: dict[str, list[str]] = {}
    for run, model, _seed, lam in profile.runs():
        method = model if lam is None else f"dtcp_l{lam:g}"
        train_runs.setdefault(method, []).append(str(out / "train" / run))
    diagnostics_info = {"train_runs": train_runs, "curve": curve, "notes": paper_differences(profile, out)}
    path = build_report(
        folders,
        out / "report",
        n_boot=profile.n_boot,
        seed=0,
        interpret_dir=interpret_dir,
        diagnostics_info=diagnostics_info,
    )
    return {"report": str(path)}


def run_study(
    profile: StudyProfile,
    out: str | Path,
    progress: bool = True,
    echo: Callable[[str], None] = print,
    backend: str = "local",
) -> dict[str, Any]:
    """Run (or resume) the study of ``profile`` into ``out``; returns the ledger. ``backend="ray"`` makes the
    collection episodes, the training runs (with a GPU each when the cluster has them) and the route runs
    of selection, evaluation and the learning curve Ray tasks (same results; the backend is not part of
    the profile, so a study may switch between steps)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ledger = Ledger(out, profile)
    ledger.save()
    start = time.perf_counter()
    p = profile.to_dict()
    expert_id = _spec_identity(profile.expert)
    qualify_inputs = [p["expert"], expert_id, p["qualify_suite"], p["qualify_threshold"]]
    if profile.qualify_heldout_suite is not None:  # a study without the gate keeps its step id
        qualify_inputs += [p["qualify_heldout_suite"], p["qualify_heldout_threshold"]]
    _step(ledger, "qualify", qualify_inputs, lambda: qualify_expert(profile, out), echo)
    collect_inputs = [expert_id, p["collect_suite"], p["collect_episodes"], p["collect_seed"]]
    collect_inputs += [p["collect_perturb"]] if p["collect_perturb"] is not None else []
    collect_inputs += ["semantic"] if _needs_semantic(profile) else []
    _step(ledger, "collect", collect_inputs, lambda: collect_data(profile, out, progress, backend), echo)
    train_inputs = [collect_inputs, profile.runs(), p["epochs"], p["batch_size"], p["lr"], p["network"]]
    train_inputs += [p["train"], p["curve_every_epochs"]] if p["train"] or p["curve_every_epochs"] else []
    train_inputs += [p["select_every_epochs"]] if p["select_every_epochs"] else []
    _step(ledger, "train", train_inputs, lambda: train_students(profile, out, progress, backend), echo)
    select_inputs = [train_inputs, p["select_suite"], p["select_max_routes"], p["select_seeds"]]
    _step(ledger, "select", select_inputs, lambda: select_checkpoints(profile, out, progress, backend), echo)
    eval_inputs = [select_inputs, p["eval_suite"], p["eval_max_routes"], p["eval_seeds"], p["expert_rows"]]
    eval_inputs += [p["blind_seeds"]] if p["blind_seeds"] else []
    evaluated = _step(
        ledger, "evaluate", eval_inputs, lambda: evaluate_all(profile, out, progress, backend), echo
    )
    curve = None
    if profile.curve_every_epochs:
        # after `evaluate`, whose drive of the selected checkpoint it reuses
        curve_inputs = [eval_inputs, "reuses-eval"]
        curve = _step(
            ledger, "curve", curve_inputs, lambda: learning_curve(profile, out, progress, backend), echo
        )
    interp_inputs: list[Any] = []
    if profile.interpret:
        from dtcp_bench.report.interpret import InterpretConfig

        interp_inputs = [
            select_inputs,
            p["interpret_max_routes"],
            p["interpret_max_steps"],
            p["interpret_stride"],
            p["interpret_all_seeds"],
            # the definitions and who drives: changing a default re-runs the tables
            {"config": InterpretConfig().to_dict(), "driver": INTERPRET_DRIVER},
        ]
        _step(ledger, "interpret", interp_inputs, lambda: run_interpret(profile, out), echo)
    report_inputs = [eval_inputs, p["n_boot"], p["interpret"], interp_inputs]
    report_inputs += (
        [REPORT_VERSION, p["curve_every_epochs"]] if p["curve_every_epochs"] else [REPORT_VERSION]
    )
    _step(ledger, "report", report_inputs, lambda: make_report(profile, out, evaluated, curve), echo)
    ledger.data["wall_s_this_invocation"] = round(time.perf_counter() - start, 1)
    ledger.data["wall_s_total"] = round(sum(s["wall_s"] for s in ledger.data["steps"].values()), 1)
    ledger.save()
    return ledger.data


def parse_overrides(items: Sequence[str], option: str = "--set") -> dict[str, Any]:
    """``["epochs=2", "train_seeds=[0,1]"]`` → values parsed as JSON where they parse, else strings."""
    overrides: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(None, option, "KEY=VALUE", item)
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    return overrides
