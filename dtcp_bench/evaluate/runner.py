"""The evaluation grid: one agent over every route x seed of a suite, with failure isolation, resume and
parallel workers.

Each (route, seed) run is independent: the env is reset with :func:`~dtcp_bench.evaluate.results.episode_seed`
and the agent with the same seed, so a run's record depends only on (agent, route, seed, env config) and the
grid can be split over processes in any order. A run where the agent raises or returns a malformed action is
recorded as "Failed - Agent crashed" (with the reason) and the grid goes on; an exception inside the simulator
is "Failed - Simulation crashed": as in LB 1.0 that run is not a result (the entry is "Crashed") and
``--resume`` runs it again. The grid still goes on with the other routes (here a route cannot take a simulator
server down with it; the env is rebuilt for the next route).

The criteria decide how often the world is looked at (:attr:`Criteria.tick_frequency`): the env is stepped
at that rate and the agent is asked at its own rate (the env config's ``policy_frequency``, 10 Hz by
default), its action repeated on the ticks between.

Backends: a spawn process pool of ``workers`` (``local``), or Ray (``ray``: :func:`run_chunks`, on the
cluster at ``RAY_ADDRESS`` or a local Ray). Each worker loads the agent once and runs chunks of route runs
with the same :class:`RouteRunner` (in lockstep when the agent drives several routes at once), so a record
depends only on (agent, route, seed, env config), whichever backend ran it. Ray records come back to this
process, which appends them to ``records.jsonl``; a chunk whose Ray worker died is recorded as "Failed -
Simulation crashed" (re-run by ``--resume``) and a fresh worker takes the next chunk. A cluster's nodes
must see the agent spec, its checkpoint and the suite at the paths this process uses.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from dtcp_bench.errors import ConfigError, DtcpBenchError, ResultsError, check_out_dir
from dtcp_bench.evaluate.results import (
    EPISODE_SEED_RULE,
    MANIFEST_FILE,
    RECORDS_FILE,
    RESULTS_FORMAT,
    STATUS_STARTED,
    SUMMARY_FILE,
    TABLES_FILE,
    VIDEOS_DIR,
    append_jsonl,
    build_summary,
    episode_seed,
    finished_records,
    read_records,
    simulation_crashed,
    write_json,
)
from dtcp_bench.provenance import canonical_hash, machine, package_versions
from dtcp_bench.rollout.agent_spec import AgentSpec, instantiate, load_agent_spec
from dtcp_bench.rollout.drive import Drive, DriveResult, StepHook, crashed_score, drive, exception_detail
from dtcp_bench.rollout.env import for_agent, make_env
from dtcp_bench.rollout.seeds import check_seeds
from dtcp_bench.rollout.workers import check_backend, iter_on_actors, limit_threads, single_threaded_pool
from dtcp_bench.scoring import DEFAULT_CRITERIA, Criteria, criteria_table_dict
from dtcp_bench.scoring.records_file import set_torn_tail_aside
from dtcp_bench.scoring.scores import FAILURE_SIMULATION_CRASHED
from dtcp_bench.types import Agent

log = logging.getLogger(__name__)


class EvaluationError(DtcpBenchError):
    """The evaluation cannot start as asked (a resume against a different run, an occupied out_dir, ...)."""


@dataclass(frozen=True)
class RouteTask:
    """One cell of the grid."""

    route_index: int  # 0-based position in the suite
    route_id: str
    request: Any  # RouteRequest
    seed: int  # evaluation seed

    @property
    def episode_seed(self) -> int:
        return episode_seed(self.route_index, self.seed)


# ------------------------------------------------------------------------------------------------------------
# One route run
# ------------------------------------------------------------------------------------------------------------


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _record_base(task: RouteTask, header: dict[str, Any]) -> dict[str, Any]:
    """The identity fields every record of a route run starts with."""
    return {
        "route_id": task.route_id,
        "index": task.route_index,
        "seed": task.seed,
        "episode_seed": task.episode_seed,
        **header,
    }


class RouteRunner:
    """Runs grid cells with one agent (one per worker process): one after the other (:meth:`run`), or, for
    an agent that drives several episodes at once (``act_batch``, ``batch_width`` > 1), that many in
    lockstep with one env each (:meth:`run_many`): every tick, one batched call for all of them."""

    def __init__(
        self,
        spec: AgentSpec,
        agent: Agent,
        env_config: dict[str, Any],
        header: dict[str, Any],
        records_path: Path | None,
        criteria: Criteria = DEFAULT_CRITERIA,
        render_mode: str | None = None,
        agent_period: int = 1,
    ) -> None:
        if agent_period < 1:
            raise ValueError(f"agent_period must be >= 1 tick, got {agent_period}")
        self.spec = spec
        self.agent = agent
        self.env_config = env_config
        self.header = header  # identity fields copied into every record
        self.records_path = records_path
        self.criteria = criteria
        self.render_mode = render_mode
        self.agent_period = int(agent_period)  # env ticks per agent decision
        self._envs: dict[int, Any] = {}

    @property
    def lanes(self) -> int:
        """Episodes this runner drives at once: the agent's ``batch_width`` when it has ``act_batch``."""
        width = int(getattr(self.agent, "batch_width", 1))
        return width if width > 1 and hasattr(self.agent, "act_batch") else 1

    def _env(self, lane: int = 0) -> Any:
        if lane not in self._envs:
            env = make_env(self.env_config, render_mode=self.render_mode)
            self._envs[lane] = for_agent(env, self.spec.privileged, self.spec.bev, self.agent_period)
        return self._envs[lane]

    @property
    def env(self) -> Any:
        return self._env(0)

    def _close_lane(self, lane: int) -> None:
        env = self._envs.pop(lane, None)
        if env is not None:
            env.close()

    def close(self) -> None:
        for lane in list(self._envs):
            self._close_lane(lane)

    def _base(self, task: RouteTask) -> dict[str, Any]:
        return _record_base(task, self.header)

    def _started(self, task: RouteTask) -> tuple[str, float]:
        """Write the "Started" line of a cell (when writing); (its start time, its clock)."""
        started_at = _now()
        if self.records_path is not None:
            append_jsonl(
                self.records_path,
                {**self._base(task), "status": STATUS_STARTED, "wallclock": {"started_at": started_at}},
            )
        return started_at, time.perf_counter()

    def _record(self, task: RouteTask, result: DriveResult, started: tuple[str, float]) -> dict[str, Any]:
        """The full record of a finished drive, written (when writing)."""
        extra = dict(result.extra)
        meta_extra = extra.pop("meta", {})
        record = {**self._base(task), **result.score.to_dict(), **extra}
        record["meta"] = {**record["meta"], **meta_extra}
        record["wallclock"] = {
            "duration_system": time.perf_counter() - started[1],
            "started_at": started[0],
            "finished_at": _now(),
        }
        if self.records_path is not None:
            append_jsonl(self.records_path, record)
        return record

    def run(self, task: RouteTask, on_step: StepHook | None = None) -> dict[str, Any]:
        """Run one cell; writes the "Started" line before and the full record after (when writing)."""
        started = self._started(task)
        result = drive(
            self.env,
            self.agent,
            route_id=task.route_id,
            index=task.route_index,
            seed=task.episode_seed,
            options={"route": task.request},
            criteria=self.criteria,
            agent_period=self.agent_period,
            on_step=on_step,
        )
        record = self._record(task, result, started)
        if result.world_failed:  # a world that failed is not reused: the next route builds a fresh one
            self._close_lane(0)
        return record

    def run_many(self, tasks: Sequence[RouteTask]) -> Iterator[dict[str, Any]]:
        """Run cells ``lanes`` at a time in lockstep, each in its own env; yields each record as it finishes.
        An exception from the batched ``act_batch`` fails every cell that was in it ("Agent crashed")."""
        agent: Any = self.agent
        queue = list(tasks)
        lanes: dict[int, tuple[RouteTask, Drive, tuple[str, float]]] = {}

        def load(lane: int) -> None:
            while queue:
                task = queue.pop(0)
                started = self._started(task)
                run = Drive(
                    self._env(lane), task.route_id, task.route_index, self.criteria, self.agent_period
                )
                if run.start(task.episode_seed, {"route": task.request}):
                    try:
                        agent.reset_slot(lane, seed=task.episode_seed)
                    except Exception as exc:
                        run.fail("reset", exc)
                lanes[lane] = (task, run, started)
                return

        for lane in range(self.lanes):
            load(lane)
        while lanes:
            for lane in [k for k, (_, run, _) in lanes.items() if run.done]:
                task, run, started = lanes.pop(lane)
                result = run.finish()
                yield self._record(task, result, started)
                if result.world_failed:
                    self._close_lane(lane)
                load(lane)
            if not lanes:
                break
            deciding = sorted(k for k, (_, run, _) in lanes.items() if run.wants_action)
            actions: dict[int, Any] = {}
            if deciding:
                try:
                    chosen = agent.act_batch([lanes[k][1].obs for k in deciding], deciding)
                    actions = dict(zip(deciding, chosen, strict=True))
                except Exception as exc:
                    for k in deciding:
                        lanes[k][1].fail("act", exc)
                    continue
            for k, (_, run, _) in lanes.items():
                run.step(actions.get(k))


# ------------------------------------------------------------------------------------------------------------
# Worker processes
# ------------------------------------------------------------------------------------------------------------

_WORKER: RouteRunner | None = None
_WORKER_ERROR: Exception | None = None


def _init_worker(
    spec_path: str,
    env_config: dict[str, Any],
    header: dict[str, Any],
    records_path: str,
    criteria: Criteria,
    agent_period: int = 1,
) -> None:
    global _WORKER, _WORKER_ERROR
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    try:
        spec = load_agent_spec(spec_path)
        agent = instantiate(spec)
    except Exception as exc:  # raised from the first task instead: a failing initializer respawns forever
        _WORKER_ERROR = exc
        return
    limit_threads()
    _WORKER = RouteRunner(
        spec, agent, env_config, header, Path(records_path), criteria, agent_period=agent_period
    )


def _run_in_worker(tasks: list[RouteTask]) -> list[dict[str, Any]]:
    """A chunk of cells in this worker: in lockstep when its agent drives several at once, else in turn."""
    if _WORKER_ERROR is not None:
        raise _WORKER_ERROR
    assert _WORKER is not None, "worker not initialised"
    if _WORKER.lanes > 1:
        return list(_WORKER.run_many(tasks))
    return [_WORKER.run(task) for task in tasks]


class _RouteWorker:
    """One Ray worker: the agent loaded once, route runs in turn or in lockstep (never writes files)."""

    def __init__(
        self,
        spec_path: str,
        env_config: dict[str, Any],
        header: dict[str, Any],
        criteria: Any,
        agent_period: int,
    ) -> None:
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        spec = load_agent_spec(spec_path)
        agent = instantiate(spec)
        limit_threads()
        self.runner = RouteRunner(spec, agent, env_config, header, None, criteria, agent_period=agent_period)

    def run(self, tasks: Sequence[Any]) -> list[dict[str, Any]]:
        if self.runner.lanes > 1:
            return list(self.runner.run_many(tasks))
        return [self.runner.run(task) for task in tasks]


def run_chunks(
    chunks: Sequence[Sequence[Any]],
    spec_path: str,
    env_config: dict[str, Any],
    header: dict[str, Any],
    criteria: Any,
    agent_period: int,
    workers: int,
    on_record: Callable[[dict[str, Any]], None],
    lost: Callable[[Any, BaseException], dict[str, Any]],
) -> None:
    """Every chunk of route runs on Ray workers; ``on_record`` gets each record as its chunk finishes; a
    chunk whose worker died gets ``lost(task, error)`` records instead."""

    for records in iter_on_actors(
        _RouteWorker,
        (spec_path, env_config, header, criteria, agent_period),
        chunks,
        workers,
        lambda chunk, exc: [lost(task, exc) for task in chunk],
    ):
        for record in records:
            on_record(record)


# ------------------------------------------------------------------------------------------------------------
# The grid
# ------------------------------------------------------------------------------------------------------------


def _load_suite(suite: Any) -> tuple[str, str, list[tuple[str, Any]], str | None]:
    """(name, hash, [(route_id, request)], path) from a suite path/name or an already loaded RouteSuite."""
    from dtcp_bench.world.suite import load_suite, suite_hash

    if isinstance(suite, (str, Path)):
        loaded = load_suite(suite)
        path: str | None = str(Path(loaded.path).resolve()) if loaded.path is not None else str(suite)
    else:
        loaded, path = suite, None
    routes = [(str(rid), req) for rid, req in loaded.routes]
    return str(loaded.name), suite_hash(loaded), routes, path


def _prepare_out_dir(out: Path, manifest: dict[str, Any], resume: bool, overwrite: bool) -> None:
    records = out / RECORDS_FILE
    manifest_path = out / MANIFEST_FILE
    if overwrite:
        for name in (RECORDS_FILE, MANIFEST_FILE, SUMMARY_FILE, TABLES_FILE):
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / VIDEOS_DIR, ignore_errors=True)
        return
    has_records = records.exists() and records.stat().st_size > 0
    if not resume:
        if has_records or manifest_path.exists():
            raise EvaluationError(
                f"{out} already holds an evaluation run ({RECORDS_FILE}/{MANIFEST_FILE}); pass --resume to "
                "continue it or --overwrite to start fresh"
            )
        return
    if not manifest_path.exists():
        if has_records:
            raise EvaluationError(
                f"cannot resume in {out}: {RECORDS_FILE} exists but {MANIFEST_FILE} is missing, so the run "
                "cannot be identified; pass --overwrite to start fresh"
            )
        return
    old = _read_old_manifest(manifest_path)
    checks = [
        ("suite hash", old.get("suite", {}).get("hash"), manifest["suite"]["hash"]),
        ("agent spec hash", old.get("agent", {}).get("spec_hash"), manifest["agent"]["spec_hash"]),
        ("env-config hash", old.get("env_config_hash"), manifest["env_config_hash"]),
        ("criteria version", old.get("criteria_version"), manifest["criteria_version"]),
    ]
    diffs = [f"{what}: run has {a!r}, now {b!r}" for what, a, b in checks if a != b]
    if diffs:
        raise EvaluationError(
            f"refusing to resume in {out}: it holds a different run ({'; '.join(diffs)}). "
            "Use another --out, or --overwrite to start fresh"
        )


def _read_old_manifest(path: Path) -> dict[str, Any]:
    """The manifest of the run being resumed, or a ResultsError saying what is wrong with it."""
    import json

    remedy = "Pass --overwrite to start fresh (or restore the file)."
    try:
        old = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResultsError(
            path, MANIFEST_FILE, "the JSON manifest of an evaluation run", f"{exc}", remedy
        ) from None
    if not isinstance(old, dict):
        raise ResultsError(
            path, MANIFEST_FILE, "a JSON object (the run's manifest)", type(old).__name__, remedy
        )
    for key in ("suite", "agent"):
        if not isinstance(old.get(key), dict):
            raise ResultsError(path, key, "a JSON object", old.get(key, "missing"), remedy)
    return old


def ticked_env_config(env_config: dict[str, Any], criteria: Criteria) -> tuple[dict[str, Any], int]:
    """(the env config stepped at the criteria's tick rate, env ticks per agent decision).

    The agent keeps the rate of ``env_config`` (its ``policy_frequency``); when the criteria tick faster (LB's
    20 Hz), the env's policy and simulation frequencies become the tick rate and the agent acts every
    ``tick / policy_frequency`` ticks. At the default 10 Hz criteria the config is returned unchanged.
    """
    agent_hz = float(env_config["policy_frequency"])
    sim_hz = float(env_config["simulation_frequency"])
    tick = float(criteria.tick_frequency)
    if tick == agent_hz:
        return env_config, 1
    period = tick / agent_hz
    if tick < agent_hz or abs(period - round(period)) > 1e-9:
        raise ConfigError(
            None,
            "criteria.tick_frequency",
            f"a multiple of the agent's policy_frequency ({agent_hz:g} Hz)",
            tick,
        )
    new_sim = sim_hz if sim_hz >= tick and abs(sim_hz / tick - round(sim_hz / tick)) < 1e-9 else tick
    as_config = int if float(tick).is_integer() else float
    ticked = {**env_config, "policy_frequency": as_config(tick), "simulation_frequency": as_config(new_sim)}
    return ticked, round(period)


def evaluate(
    agent_spec_path: str | Path,
    suite_path: Any,
    seeds: Sequence[int],
    out_dir: str | Path,
    workers: int = 1,
    resume: bool = False,
    record_worst: int = 0,
    env_config: dict[str, Any] | None = None,
    *,
    overwrite: bool = False,
    max_routes: int | None = None,
    progress: bool = True,
    criteria: Criteria = DEFAULT_CRITERIA,
    tags: dict[str, Any] | None = None,
    backend: str = "local",
) -> dict[str, Any]:
    """Evaluate one agent on every route x seed of a suite; returns the summary written to summary.json.

    ``backend``: "local" (a process pool of ``workers``) or "ray" (route runs as Ray tasks on ``workers``
    Ray workers, :func:`run_chunks`); the records are the same either way.

    ``tags`` are free labels stored in the manifest and summary (the study writes ``method`` and
    ``train_seed``; the report groups by them).

    ``suite_path`` is a suite name, a path, or a loaded RouteSuite. ``env_config`` overrides the RouteDrive
    config (its resolved form is hashed into the manifest). Files: see :mod:`dtcp_bench.evaluate.results`.
    """
    from dtcp_bench.world.env import resolve_config

    seeds = [int(s) for s in seeds]
    _check_options(seeds, workers, backend, record_worst, resume, overwrite)
    spec = load_agent_spec(agent_spec_path)
    agent = instantiate(spec)  # fail fast, in this process, with the spec's own error message
    suite_name, suite_digest, routes, suite_file = _load_suite(suite_path)
    if max_routes is not None:
        if max_routes < 1:
            raise ConfigError(None, "max_routes", "an integer >= 1", max_routes)
        routes = routes[:max_routes]
    env_resolved, agent_period = ticked_env_config(resolve_config(dict(env_config or {})), criteria)
    suite_info = {"name": suite_name, "hash": suite_digest, "path": suite_file, "n_routes": len(routes)}
    manifest = _manifest(spec, suite_info, seeds, env_resolved, agent_period, criteria, tags)

    out = Path(out_dir)
    check_out_dir(out, "out_dir")
    out.mkdir(parents=True, exist_ok=True)
    done = _open_run(out, manifest, resume, overwrite)
    records_path = out / RECORDS_FILE

    header = {  # the identity fields copied into every record
        "agent": {"name": spec.name, "spec_hash": spec.spec_hash},
        "suite": {"name": suite_name, "hash": suite_digest},
        **{key: manifest[key] for key in ("env_config_hash", "criteria_version", "versions")},
    }
    grid = [RouteTask(i, rid, req, s) for i, (rid, req) in enumerate(routes) for s in seeds]
    todo = [t for t in grid if (t.route_id, t.seed) not in done]
    if done:
        log.info("resume: %d of %d route runs already finished in %s", len(grid) - len(todo), len(grid), out)

    grid_args = (env_resolved, header, records_path, criteria, workers, progress, agent_period, backend)
    _run_grid(todo, spec, agent, *grid_args)

    records = _grid_records(read_records(records_path), grid)
    summary = build_summary(records, total=len(grid), manifest=manifest, criteria=criteria)
    write_json(out / SUMMARY_FILE, summary)
    from dtcp_bench.evaluate.tables import render_tables

    (out / TABLES_FILE).write_text(render_tables(summary) + "\n")

    results = [r for r in records if not simulation_crashed(r)]  # a crashed run is no result to film
    if record_worst > 0 and results:
        from dtcp_bench.evaluate.video import record_worst_routes

        by_key = {(t.route_id, t.seed): t for t in grid}
        videos = out / VIDEOS_DIR
        args = (spec, agent, env_resolved, videos, record_worst, criteria, agent_period)
        summary["videos"] = record_worst_routes(results, by_key, *args)
        write_json(out / SUMMARY_FILE, summary)
    return summary


def _manifest(
    spec: AgentSpec,
    suite: dict[str, Any],
    seeds: list[int],
    env_resolved: dict[str, Any],
    agent_period: int,
    criteria: Criteria,
    tags: dict[str, Any] | None,
) -> dict[str, Any]:
    """What the run is: a resume must match its hashes (see :func:`_prepare_out_dir`)."""
    return {
        "format": RESULTS_FORMAT,
        "agent": spec.identity(),
        "suite": suite,
        "seeds": seeds,
        "episode_seed_rule": EPISODE_SEED_RULE,
        "env_config": env_resolved,
        "env_config_hash": canonical_hash(env_resolved),
        "agent_period": agent_period,
        "criteria_version": criteria.version,
        "criteria": criteria_table_dict(criteria),
        "versions": package_versions(),
        "machine": machine(),  # informational: a resume on another machine is allowed
        "tags": dict(tags or {}),
    }


def _open_run(
    out: Path, manifest: dict[str, Any], resume: bool, overwrite: bool
) -> dict[tuple[str, int], dict[str, Any]]:
    """Make ``out`` ready for this run and write its manifest; the finished records a resume keeps."""
    _prepare_out_dir(out, manifest, resume, overwrite)
    records_path = out / RECORDS_FILE
    done: dict[tuple[str, int], dict[str, Any]] = {}
    if resume:
        set_torn_tail_aside(records_path)  # else the next append would continue a torn last line
        # a run ended by a simulation crash is not a result: LB re-runs it on resume
        done = {k: r for k, r in finished_records(records_path).items() if not simulation_crashed(r)}
    write_json(out / MANIFEST_FILE, {**manifest, "wallclock": {"written_at": _now()}})
    return done


def _check_options(
    seeds: list[int], workers: int, backend: str, record_worst: int, resume: bool, overwrite: bool
) -> None:
    """Refuse options :func:`evaluate` cannot run with, naming the option."""
    check_seeds(seeds)
    if workers < 1:
        raise ConfigError(None, "workers", "an integer >= 1", workers)
    check_backend(backend)
    if record_worst < 0:
        raise ConfigError(None, "record_worst", "an integer >= 0", record_worst)
    if resume and overwrite:
        raise ConfigError(None, "resume/overwrite", "at most one of --resume and --overwrite", "both")


def _grid_records(
    latest: dict[tuple[str, int], dict[str, Any]], grid: list[RouteTask]
) -> list[dict[str, Any]]:
    """The finished record of every grid cell that has one, in grid order."""
    found = (latest.get((t.route_id, t.seed)) for t in grid)
    return [r for r in found if r is not None and r.get("status") != STATUS_STARTED]


def _run_grid(
    todo: list[RouteTask],
    spec: AgentSpec,
    agent: Agent,
    env_config: dict[str, Any],
    header: dict[str, Any],
    records_path: Path,
    criteria: Criteria,
    workers: int,
    progress: bool,
    agent_period: int = 1,
    backend: str = "local",
) -> None:
    from tqdm import tqdm

    bar = tqdm(total=len(todo), unit="route", desc=f"evaluate {spec.name}", disable=not progress)
    runner = RouteRunner(spec, agent, env_config, header, records_path, criteria, agent_period=agent_period)
    # route runs a chunk drives in lockstep: the agent's width; in the local pool, which this evaluation has
    # to itself, split so that every worker gets a chunk when there are fewer route runs than workers x
    # width (four routes on two workers: two each, not four on one). On Ray, where evaluations share the
    # cluster, chunks keep the full width (a narrower one pays the same padded batch for fewer routes)
    lanes = runner.lanes
    if backend != "ray":
        lanes = max(1, min(lanes, math.ceil(len(todo) / max(1, workers))))
    try:
        if backend == "ray" and todo:

            def keep(record: dict[str, Any]) -> None:
                append_jsonl(records_path, record)
                _report(record, bar)

            def lost(task: RouteTask, exc: BaseException) -> dict[str, Any]:
                return _lost_record(task, header, criteria, exc)

            chunks = [todo[i : i + lanes] for i in range(0, len(todo), lanes)]
            run_chunks(
                chunks, str(spec.path), env_config, header, criteria, agent_period, workers, keep, lost
            )
            return
        if workers == 1 or len(todo) <= 1:
            try:
                records = runner.run_many(todo) if lanes > 1 else (runner.run(task) for task in todo)
                for record in records:
                    _report(record, bar)
            finally:
                runner.close()
            return
        # a worker takes `lanes` cells at a time (one each when the agent drives one episode at once)
        chunks = [todo[i : i + lanes] for i in range(0, len(todo), lanes)]
        initargs = (str(spec.path), env_config, header, str(records_path), criteria, agent_period)
        pool = single_threaded_pool(min(workers, len(chunks)), _init_worker, initargs)
        with pool:
            for finished in pool.imap_unordered(_run_in_worker, chunks, chunksize=1):
                for record in finished:
                    _report(record, bar)
    finally:
        bar.close()


def _lost_record(
    task: RouteTask, header: dict[str, Any], criteria: Criteria, exc: BaseException
) -> dict[str, Any]:
    """The record of a route run whose worker died under it: "Failed - Simulation crashed", so the entry
    is "Crashed" and ``--resume`` runs it again, as LB 1.0 does with a run its simulator lost."""
    detail = {"reason": FAILURE_SIMULATION_CRASHED, "where": "worker", **exception_detail(exc)}
    score = crashed_score(task.route_id, task.route_index, criteria).to_dict()
    record = {**_record_base(task, header), **score, "failure": detail, "infraction_events": []}
    record["meta"] = {**record.get("meta", {}), "duration_game": 0.0}
    record["wallclock"] = {"duration_system": 0.0, "started_at": _now(), "finished_at": _now()}
    return record


def _report(record: dict[str, Any], bar: Any) -> None:
    bar.update(1)
    ds = record["scores"]["score_composed"]
    bar.set_postfix_str(
        f"{record['route_id']} s{record['seed']}: DS {ds:.1f} {record['status']}", refresh=False
    )
