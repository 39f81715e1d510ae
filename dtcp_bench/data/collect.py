"""Collect expert demonstrations: drive an agent over a route suite and record every frame into a dataset.

Episode ``k`` (0-based) drives route ``order[k mod len(suite)]`` of the suite's routes in *stratified order*
(:func:`stratified_order`: round-robin over the towns, each town's routes in file order, so any first ``k``
episodes spread over every town instead of filling up the first town), with the env (and agent) seeded by
:func:`collect_episode_seed` ``= seed * 1_000_003 + k``: every episode of a collection has its own seed, the
same (seed, k) always replays the same episode, and two collection seeds never share an episode seed for
``k < 1_000_003``. Its id is ``<route id>.s<episode seed>`` (:func:`episode_id`), so a re-run of the same
command skips the episodes already finished (``DatasetRoot.finished_episode_ids``), after removing what a
killed run left half-written (``DatasetRoot.cleanup``): a kill -9 loses at most the episodes in flight.

Episodes end when the leaderboard scorer (:class:`~dtcp_bench.rollout.scorer.RouteScorer`) says the route
is over (completed, deviated, blocked, timed out); the outcome status and DS go into each episode's metadata.
The manifest's provenance (agent spec hash, suite hash, seed, env config hash, git SHA, package versions)
must match for a re-run to write into the same root.

Two kinds of recovery data label states the expert alone would not visit with its clean action: random
steer offsets (:class:`PerturbConfig`, DART) and a trained student driving with the expert taking over
where the two disagree (:class:`InterventionConfig`, DAgger with an automatic gate). The second kind goes
into a root of its own (its provenance names the student); ``dtcp-bench data merge`` joins it to the
expert's data for training.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from dtcp_bench.config import CONFIG, Real, pydantic_dataclass
from dtcp_bench.data.recorder import RecordingWrapper
from dtcp_bench.data.writer import DatasetRoot, load_episode
from dtcp_bench.errors import ConfigError, DtcpBenchError
from dtcp_bench.provenance import canonical_hash, git_sha, package_versions
from dtcp_bench.rollout.agent_spec import load_agent, load_agent_spec
from dtcp_bench.rollout.drive import check_action, drive
from dtcp_bench.rollout.env import for_agent, make_env
from dtcp_bench.rollout.workers import (
    check_backend,
    iter_on_actors,
    limit_threads,
    single_threaded_pool,
)

log = logging.getLogger(__name__)

COLLECT_SEED_STRIDE = 1_000_003  # episode indices per collection seed
EPISODE_SEED_RULE = (
    f"episode_seed = seed * {COLLECT_SEED_STRIDE} + k; route = stratified(suite)[k mod len(suite)] "
    "(round-robin over towns, file order within a town)"
)


class CollectionError(DtcpBenchError):
    """A collection cannot go on (an agent returned a malformed action, ...)."""


def collect_episode_seed(seed: int, k: int) -> int:
    """The env and agent seed of episode ``k`` of a collection with ``seed`` (see the module docstring)."""
    if seed < 0:
        raise ValueError(f"collection seeds are non-negative, got {seed}")
    if not 0 <= k < COLLECT_SEED_STRIDE:
        raise ValueError(f"episode index {k} outside [0, {COLLECT_SEED_STRIDE})")
    return int(seed) * COLLECT_SEED_STRIDE + int(k)


def episode_id(route_id: str, episode_seed: int) -> str:
    """Deterministic id of the episode of ``route_id`` driven with ``episode_seed``."""
    return f"{route_id}.s{int(episode_seed)}"


@pydantic_dataclass(frozen=True, config=CONFIG)
class PerturbConfig:
    """Recovery data (DART, Laskey et al. 2017, in the form driving datasets use: LBC, TransFuser): at random
    moments the steer actually executed is the expert's plus a constant offset for a short while; the expert
    keeps driving from the states this leads to, and every frame is labelled with the expert's own clean
    action. Frames recorded while an offset is on carry ``perturbed = 1``; the dataset drops them and every
    frame whose 2 s of future waypoints run through one (those labels show the offset, not the expert), and
    keeps the recovery that follows. Seeded from the episode seed."""

    rate: Real = 0.1  # [1/s] perturbations started per second of driving (at speed)
    min_duration: Real = 0.5  # [s]
    max_duration: Real = 1.5  # [s]
    min_steer: Real = 0.1  # [-] |steer offset| drawn uniformly in [min_steer, max_steer], random sign
    max_steer: Real = 0.3  # [-]
    min_speed: Real = 2.0  # [m/s] no perturbation starts below this speed

    def __post_init__(self) -> None:  # the types are checked already (config.CONFIG)
        for name in ("rate", "min_duration", "max_duration", "min_steer", "max_steer", "min_speed"):
            value = getattr(self, name)
            if not value >= 0:
                raise ConfigError(None, f"perturb.{name}", "a non-negative number", value)
        if self.max_duration < self.min_duration or self.max_steer < self.min_steer:
            raise ConfigError(None, "perturb", "min_* <= max_*", dataclasses.asdict(self))


class Perturber:
    """The offset process of :class:`PerturbConfig` for one episode."""

    def __init__(self, config: PerturbConfig, seed: int, dt: float) -> None:
        self.config, self.dt = config, dt
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xDA27]))
        self.remaining = 0  # steps left of the current offset
        self.offset = 0.0

    def __call__(self, action: np.ndarray, speed: float) -> tuple[np.ndarray, bool]:
        """(executed action, whether an offset is on) for the expert's ``action``."""
        c = self.config
        if self.remaining == 0 and speed >= c.min_speed and self.rng.random() < c.rate * self.dt:
            duration = self.rng.uniform(c.min_duration, c.max_duration)
            self.remaining = max(1, round(duration / self.dt))
            self.offset = float(self.rng.uniform(c.min_steer, c.max_steer) * self.rng.choice([-1.0, 1.0]))
        if self.remaining == 0:
            return action, False
        self.remaining -= 1
        executed = np.array(action, dtype=np.float64)
        executed[2] = float(np.clip(executed[2] + self.offset, -1.0, 1.0))
        return executed, True


@pydantic_dataclass(frozen=True, config=CONFIG)
class InterventionConfig:
    """Recovery data from a student's own mistakes: DAgger (Ross et al. 2011) in HG-DAgger's form (Kelly et
    al. 2019, an expert who takes the wheel), with the expert's disagreement as the gate in place of a
    person's judgement. The student of the agent spec ``driver`` drives; when its action departs from the
    expert's for ``patience`` seconds (steer apart by more than ``steer_gap`` while moving at
    ``min_speed`` or more, or one of the two braking, brake >= ``brake_on``, while the other is not), the
    expert drives for ``takeover`` seconds, then hands back. Every frame is labelled with the expert's clean
    action; frames the student drove carry ``perturbed = 1``, so the dataset keeps the start of each
    takeover (the frames whose 2 s of future waypoints are the expert's driving: the first ``takeover`` − 2
    s), recorded from the states the student's errors led to. The student is asked on every tick, takeovers
    included, so its controllers' state runs on as in evaluation."""

    driver: str  # agent spec (e.g. a training run's selected.toml) of the student that drives
    steer_gap: Real = 0.2  # [-] |student steer - expert steer| above this is a disagreement
    brake_on: Real = 0.5  # [-] brake at or above this is braking
    min_speed: Real = 1.0  # [m/s] below this, steer disagreements do not count (standing still)
    patience: Real = 0.3  # [s] a disagreement this long starts a takeover
    takeover: Real = 4.0  # [s] the expert drives this long, then hands back

    def __post_init__(self) -> None:
        for name in ("steer_gap", "brake_on", "min_speed", "patience", "takeover"):
            value = getattr(self, name)
            if not value >= 0:
                raise ConfigError(None, f"intervene.{name}", "a non-negative number", value)
        if not self.takeover > 0:
            raise ConfigError(None, "intervene.takeover", "a number of seconds > 0", self.takeover)


class Intervener:
    """The gate of :class:`InterventionConfig` for one episode: who drives each tick."""

    def __init__(self, config: InterventionConfig, dt: float) -> None:
        self.config = config
        self.patience = max(1, round(float(config.patience) / dt))  # [ticks] of disagreement
        self.takeover = max(1, round(float(config.takeover) / dt))  # [ticks] the expert drives
        self.disagreeing = 0  # consecutive ticks of disagreement while the student drives
        self.remaining = 0  # ticks left of the current takeover
        self.takeovers = 0
        self.student_ticks = 0

    def disagree(self, expert: np.ndarray, student: np.ndarray, speed: float) -> bool:
        c = self.config
        braking = (float(expert[1]) >= c.brake_on, float(student[1]) >= c.brake_on)
        steer = speed >= c.min_speed and abs(float(expert[2]) - float(student[2])) > c.steer_gap
        return steer or braking[0] != braking[1]

    def __call__(self, expert: np.ndarray, student: np.ndarray, speed: float) -> tuple[np.ndarray, bool]:
        """(executed action, whether the student drove this tick) for the two actions of this tick."""
        if self.remaining > 0:
            self.remaining -= 1
            return expert, False
        self.disagreeing = self.disagreeing + 1 if self.disagree(expert, student, speed) else 0
        if self.disagreeing >= self.patience:  # the expert takes over from this tick on
            self.disagreeing, self.remaining = 0, self.takeover - 1
            self.takeovers += 1
            return expert, False
        self.student_ticks += 1
        return student, True


@dataclass(frozen=True)
class EpisodeTask:
    k: int
    route_index: int
    route_id: str
    request: Any  # RouteRequest
    episode_seed: int

    @property
    def episode_id(self) -> str:
        return episode_id(self.route_id, self.episode_seed)


class Collector:
    """One agent, one env, one recorder: drives episodes one after the other (one per worker process)."""

    def __init__(
        self,
        spec_path: str | Path,
        root: Path,
        seed: int,
        semantic: bool | str,
        perturb: PerturbConfig | None = None,
        intervene: InterventionConfig | None = None,
    ) -> None:
        self.spec, self.agent = load_agent(spec_path)
        self.root = root
        self.seed = seed
        self.perturb = perturb
        self.intervene = intervene
        self.driver = None if intervene is None else load_agent(intervene.driver)
        self.dataset = DatasetRoot(root)  # provenance already written by the parent
        self.recorder = RecordingWrapper(
            make_env(), root, agent=self.agent, semantic=semantic, agent_name=self.spec.name
        )
        self.env = for_agent(self.recorder, self.spec.privileged, self.spec.bev)  # privileges unrecorded

    def close(self) -> None:
        self.env.close()

    def run(self, task: EpisodeTask) -> dict[str, Any]:
        """Drive and record one episode. An agent that raises or returns a malformed action stops the
        collection (a dataset must not hold a half-driven episode); the episode is discarded."""
        recorder = self.recorder
        seeds = {"env": task.episode_seed, "agent": task.episode_seed, "collect": self.seed, "k": task.k}
        recorder.begin(task.episode_id, task.route_id, seeds, extra={"route_index": task.route_index})
        try:
            execute = None
            hz = float(recorder.unwrapped.config["policy_frequency"])  # type: ignore[attr-defined]
            if self.perturb is not None:
                perturber = Perturber(self.perturb, task.episode_seed, 1.0 / hz)

                def execute(label: np.ndarray, obs: Any) -> np.ndarray:
                    executed, on = perturber(label, _speed(obs))
                    recorder.label_next(label, perturbed=on)
                    return executed

            gate = None
            if self.intervene is not None and self.driver is not None:
                driver_spec, driver = self.driver
                driver.reset(seed=task.episode_seed)
                gate = Intervener(self.intervene, 1.0 / hz)

                def execute(label: np.ndarray, obs: Any) -> np.ndarray:
                    assert gate is not None
                    student = np.asarray(driver.act(obs), dtype=np.float64)
                    problem = check_action(student)
                    if problem is not None:
                        raise CollectionError(f"driver {driver_spec.path}: {problem}")
                    executed, on = gate(label, student, _speed(obs))
                    recorder.label_next(label, perturbed=on)
                    return executed

            result = drive(
                self.env,
                self.agent,
                route_id=task.route_id,
                index=task.route_index,
                seed=task.episode_seed,
                options={"route": task.request},
                execute=execute,
            )
            if result.error is not None:
                raise result.error
            if result.failure is not None:  # a malformed action
                step, message = result.failure["step"], result.failure["message"]
                raise CollectionError(f"episode {task.episode_id}, step {step}: {message}")
            score = result.score
            extra: dict[str, Any] = {"route_completion": score.rc}
            if gate is not None:  # how much the student drove, and how often the expert took over
                extra["intervention"] = {"takeovers": gate.takeovers, "driver_ticks": gate.student_ticks}
            path = recorder.end_episode(score.status, score.ds, extra=extra)
        except BaseException:
            recorder.discard()
            raise
        self.dataset.update_manifest()
        return _episode_row(load_episode(path).record, written=True)


def _speed(obs: Any) -> float:
    return float(np.asarray(obs["speed"]).reshape(-1)[0])


def _episode_row(record: dict[str, Any], written: bool) -> dict[str, Any]:
    meta = record["metadata"]
    return {
        "episode_id": record["episode_id"],
        "route_id": meta["route_id"],
        "episode_seed": meta["seeds"].get("env"),
        "outcome": meta["outcome"],
        "driving_score": meta["driving_score"],
        "num_frames": record["num_frames"],
        "written": written,
    }


# ------------------------------------------------------------------------------------------------------------
# Worker processes
# ------------------------------------------------------------------------------------------------------------

_WORKER: Collector | None = None
_WORKER_ERROR: Exception | None = None


def _init_worker(
    spec_path: str,
    root: str,
    seed: int,
    semantic: bool | str,
    perturb: PerturbConfig | None,
    intervene: InterventionConfig | None,
) -> None:
    global _WORKER, _WORKER_ERROR
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    try:
        _WORKER = Collector(spec_path, Path(root), seed, semantic, perturb, intervene)
    except Exception as exc:  # raised from the first task instead: a failing initializer respawns forever
        _WORKER_ERROR = exc


def _run_in_worker(task: EpisodeTask) -> dict[str, Any]:
    if _WORKER_ERROR is not None:
        raise _WORKER_ERROR
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(task)


# ------------------------------------------------------------------------------------------------------------
# The collection
# ------------------------------------------------------------------------------------------------------------


def provenance(
    spec: Any,
    suite: Any,
    seed: int,
    semantic: bool | str,
    perturb: PerturbConfig | None = None,
    intervene: InterventionConfig | None = None,
    driver: Any = None,
) -> dict[str, Any]:
    """What the dataset is, for the manifest; a re-run must produce the same to write into the same root.
    ``driver``: the loaded spec of ``intervene.driver`` where the caller has it (loaded here otherwise)."""
    from dtcp_bench.world.env import resolve_config
    from dtcp_bench.world.suite import suite_hash

    versions = package_versions()
    try:
        versions["torch"] = metadata.version("torch")
    except metadata.PackageNotFoundError:
        versions["torch"] = "unknown"
    return {
        "kind": "expert_demonstrations",
        "agent": {"name": spec.name, "spec_hash": spec.spec_hash, "entry_point": spec.entry_point},
        "suite": {"name": suite.name, "hash": suite_hash(suite), "n_routes": len(suite.routes)},
        "seed": int(seed),
        "episode_seed_rule": EPISODE_SEED_RULE,
        "env_config_hash": canonical_hash(resolve_config({})),
        "semantic": semantic if isinstance(semantic, str) else bool(semantic),
        **({} if perturb is None else {"perturb": dataclasses.asdict(perturb)}),
        **({} if intervene is None else {"intervene": _intervene_provenance(intervene, driver)}),
        "git_sha": git_sha(),
        "versions": versions,
    }


def _intervene_provenance(intervene: InterventionConfig, driver: Any = None) -> dict[str, Any]:
    """The gate's settings and the student that drove (its spec and checkpoint hash, not only the path)."""
    if driver is None:
        driver = load_agent_spec(intervene.driver)
    return {**dataclasses.asdict(intervene), "driver_agent": driver.identity()}


def stratified_order(towns: list[str]) -> list[int]:
    """Indices of a suite's routes (given their towns, in file order) in round-robin order over the towns:
    the first route of each town (towns in order of first appearance), then the second of each, ...

    >>> stratified_order(["a", "a", "a", "b", "c", "c"])
    [0, 3, 4, 1, 5, 2]
    """
    by_town: dict[str, list[int]] = {}
    for index, town in enumerate(towns):
        by_town.setdefault(town, []).append(index)
    order: list[int] = []
    for rank in range(max((len(v) for v in by_town.values()), default=0)):
        order += [indices[rank] for indices in by_town.values() if rank < len(indices)]
    return order


def plan(suite: Any, episodes: int, seed: int) -> list[EpisodeTask]:
    """The episodes of a collection, in order (see the module docstring)."""
    routes = list(suite.routes)
    order = stratified_order([str(route.request.town) for route in routes])
    tasks = []
    for k in range(episodes):
        index = order[k % len(routes)]
        route_id, request = routes[index]
        tasks.append(EpisodeTask(k, index, str(route_id), request, collect_episode_seed(seed, k)))
    return tasks


def collect(
    agent_spec: str | Path,
    suite: str | Path,
    episodes: int,
    seed: int,
    out: str | Path,
    workers: int = 1,
    semantic: bool | str = False,
    progress: bool = True,
    perturb: PerturbConfig | None = None,
    backend: str = "local",
    intervene: InterventionConfig | None = None,
) -> dict[str, Any]:
    """Record ``episodes`` episodes of the agent of ``agent_spec`` on ``suite`` into the dataset ``out``.

    ``backend="ray"``: each episode a Ray task on at most ``workers`` Ray workers, which write into ``out``
    (a path every node must see); the dataset is the local pool's.

    Resumes: finished episodes of the same plan are skipped and half-written ones removed first. Returns a
    summary: counts (requested, written now, skipped), frames, mean DS and one row per planned episode.
    ``perturb``: record recovery data (:class:`PerturbConfig`); it is part of the dataset's provenance.
    ``intervene``: a student drives and the agent takes over where the two disagree
    (:class:`InterventionConfig`); the student's spec and checkpoint hash join the provenance. Not with
    ``perturb``.
    ``semantic``: also record the camera's semantic class map (True), and its instance ids ("instance").
    """
    from tqdm import tqdm

    from dtcp_bench.world.suite import load_suite

    if episodes < 1:
        raise ConfigError(None, "episodes", "an integer >= 1", episodes)
    if seed < 0:
        raise ConfigError(None, "seed", "a non-negative integer", seed)
    if workers < 1:
        raise ConfigError(None, "workers", "an integer >= 1", workers)
    check_backend(backend)
    if perturb is not None and intervene is not None:
        raise ConfigError(None, "perturb / intervene", "one kind of recovery data", "both")
    spec = load_agent_spec(agent_spec)
    # a bad driver spec is refused before any episode
    driver = None if intervene is None else load_agent_spec(intervene.driver)
    loaded = load_suite(suite)
    if not loaded.routes:
        raise ConfigError(loaded.path, "routes", "at least one route", "none")
    root = Path(out)
    dataset = DatasetRoot(root, provenance(spec, loaded, seed, semantic, perturb, intervene, driver))
    removed = dataset.cleanup()
    if removed:
        log.warning("removed %d unfinished episode write(s) from a previous run", len(removed))
    tasks = plan(loaded, episodes, seed)
    finished = set(dataset.finished_episode_ids())
    todo = [t for t in tasks if t.episode_id not in finished]
    if len(todo) < len(tasks):
        log.info("resume: %d of %d episodes already finished in %s", len(tasks) - len(todo), len(tasks), root)

    rows: dict[str, dict[str, Any]] = {}
    bar = tqdm(total=len(todo), unit="episode", desc=f"collect {spec.name}", disable=not progress)
    try:
        for row in _run(todo, spec.path, root, seed, semantic, workers, perturb, backend, intervene):
            rows[row["episode_id"]] = row
            bar.update(1)
            ds = row["driving_score"]
            shown = "–" if ds is None else f"{ds:.1f}"
            bar.set_postfix_str(f"{row['route_id']}: DS {shown} {row['outcome']}", refresh=False)
    finally:
        bar.close()
        manifest = dataset.update_manifest()

    for task in tasks:
        if task.episode_id not in rows:
            rows[task.episode_id] = _episode_row(
                load_episode(root / "episodes" / task.episode_id).record, written=False
            )
    table = [rows[t.episode_id] for t in tasks]
    scores = [r["driving_score"] for r in table if r["driving_score"] is not None]
    return {
        "root": str(root),
        "requested": len(tasks),
        "written": sum(r["written"] for r in table),
        "skipped": sum(not r["written"] for r in table),
        "removed_partial": len(removed),
        "frames": int(sum(r["num_frames"] for r in table)),
        "mean_driving_score": float(np.mean(scores)) if scores else None,
        "dataset_episodes": manifest["num_episodes"],
        "dataset_frames": manifest["num_frames"],
        "episodes": table,
    }


def _run(
    todo: list[EpisodeTask],
    spec_path: Path,
    root: Path,
    seed: int,
    semantic: bool | str,
    workers: int,
    perturb: PerturbConfig | None,
    backend: str = "local",
    intervene: InterventionConfig | None = None,
) -> Iterable[dict[str, Any]]:
    if not todo:
        return
    if backend == "ray":
        args = (str(spec_path), str(root), seed, semantic, perturb, intervene)
        yield from collect_on_ray(todo, *args, workers=workers)
        return
    if workers == 1 or len(todo) == 1:
        collector = Collector(spec_path, root, seed, semantic, perturb, intervene)
        try:
            for task in todo:
                yield collector.run(task)
        finally:
            collector.close()
        return
    pool = single_threaded_pool(
        min(workers, len(todo)),
        _init_worker,
        (str(spec_path), str(root), seed, semantic, perturb, intervene),
    )
    with pool:
        yield from pool.imap_unordered(_run_in_worker, todo, chunksize=1)


class _CollectWorker:
    """One Ray worker of ``collect --backend ray``: the expert loaded once; episodes written where the
    dataset is (a path every node sees)."""

    def __init__(
        self, spec_path: str, root: str, seed: int, semantic: Any, perturb: Any, intervene: Any = None
    ) -> None:
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        self.collector = Collector(spec_path, Path(root), seed, semantic, perturb, intervene)
        limit_threads()

    def run(self, task: Any) -> dict[str, Any]:
        return self.collector.run(task)


def collect_on_ray(
    todo: Sequence[Any],
    spec_path: str,
    root: str,
    seed: int,
    semantic: Any,
    perturb: Any,
    intervene: Any = None,
    *,
    workers: int,
) -> Iterator[dict[str, Any]]:
    """Every collection episode a Ray task, each row yielded as it finishes; an episode whose worker died
    is left unwritten (its row says so) and ``--resume`` collects it again."""

    def lost(task: Any, exc: BaseException) -> dict[str, Any]:
        return {
            "episode_id": task.episode_id,
            "route_id": task.route_id,
            "episode_seed": task.episode_seed,
            "outcome": f"Failed - worker died ({type(exc).__name__})",
            "driving_score": None,
            "num_frames": 0,
            "written": False,
        }

    args = (spec_path, root, seed, semantic, perturb, intervene)
    yield from iter_on_actors(_CollectWorker, args, todo, workers, lost)
