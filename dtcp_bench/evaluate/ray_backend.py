"""Route runs as Ray tasks: ``evaluate --backend ray`` (and ``study --backend ray``).

Ray is an optional extra (``pip install -e ".[ray]"``). With ``RAY_ADDRESS`` set the grid goes to that
cluster; otherwise a local Ray is started with ``workers`` CPUs. Each Ray worker is an actor that loads the
agent once and runs chunks of route runs with the same :class:`~dtcp_bench.evaluate.runner.RouteRunner` the
local process pool uses (in lockstep when the agent drives several routes at once), so a run's record is
the same whichever backend ran it: it depends only on (agent, route, seed, env config). Records come back to
this process, which appends them to ``records.jsonl`` as they finish; a chunk whose worker dies is recorded
as "Failed - Simulation crashed" (re-run by ``--resume``, as LB 1.0 re-runs a crashed route) and a fresh
worker takes the next chunk.

The cluster's nodes must see the agent spec, its checkpoint and the suite at the paths this process uses
(a shared file system, or the same checkout on every node).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from dtcp_bench.errors import DtcpBenchError

log = logging.getLogger(__name__)

BACKENDS = ("local", "ray")


class RayUnavailableError(DtcpBenchError):
    """``--backend ray`` without Ray installed."""


def import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RayUnavailableError(
            "--backend ray needs Ray: pip install -e '.[ray]' (or pip install ray)"
        ) from exc
    return ray


def ensure_ray(workers: int) -> Any:
    """Ray, initialised: the cluster at ``RAY_ADDRESS`` when set, else a local instance of ``workers`` CPUs
    (kept for the rest of this process, so a study's many evaluations start it once)."""
    from dtcp_bench.evaluate.runner import THREAD_VARS, environ_set

    ray = import_ray()
    if not ray.is_initialized():
        one_thread = dict.fromkeys(THREAD_VARS, "1")
        address = os.environ.get("RAY_ADDRESS")
        if address:  # a cluster's workers get the thread limits through the job's runtime environment
            env = {"env_vars": {**one_thread, "SDL_VIDEODRIVER": "dummy"}}
            ray.init(address=address, runtime_env=env, log_to_driver=False)
        else:  # a local Ray's workers inherit this environment (a runtime_env would forgo its warm workers)
            display = os.environ.get("SDL_VIDEODRIVER", "dummy")
            with environ_set({**one_thread, "SDL_VIDEODRIVER": display}):
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    return ray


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
        from dtcp_bench.evaluate.agent_spec import instantiate, load_agent_spec
        from dtcp_bench.evaluate.runner import RouteRunner, _limit_threads

        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        spec = load_agent_spec(spec_path)
        agent = instantiate(spec)
        _limit_threads()
        self.runner = RouteRunner(spec, agent, env_config, header, None, criteria, agent_period=agent_period)

    def run(self, tasks: Sequence[Any]) -> list[dict[str, Any]]:
        if self.runner.lanes > 1:
            return list(self.runner.run_many(tasks))
        return [self.runner.run(task) for task in tasks]


def iter_on_actors(
    worker_class: type,
    init_args: tuple[Any, ...],
    items: Sequence[Any],
    workers: int,
    lost: Callable[[Any, BaseException], Any],
) -> Iterator[Any]:
    """``worker.run(item)`` for every item on at most ``workers`` Ray actors of ``worker_class`` (built from
    ``init_args``), yielding each result as it comes. An item whose actor died yields ``lost(item, error)``
    and a fresh actor takes the next item; an actor that cannot start (its ``__init__`` raised) or a task
    that raised stops the run with that error. An actor is let go as soon as no item is left for it, so
    evaluations running side by side never hold idle CPUs while another waits for one."""
    ray = ensure_ray(workers)
    actor_class = ray.remote(num_cpus=1)(worker_class)
    queue = list(items)
    pending: dict[Any, tuple[Any, Any]] = {}
    actors: list[Any] = []

    def submit(actor: Any) -> None:
        if queue:
            item = queue.pop(0)
            pending[actor.run.remote(item)] = (actor, item)
        else:
            ray.kill(actor, no_restart=True)

    for _ in range(min(max(1, workers), len(queue))):
        actors.append(actor_class.remote(*init_args))
        submit(actors[-1])
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            actor, item = pending.pop(ref)
            try:
                result = ray.get(ref)
            except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError) as exc:
                if getattr(exc, "actor_init_failed", False):  # it never ran anything: a setup error
                    raise DtcpBenchError(f"a Ray worker could not start: {exc}") from None
                log.warning("a Ray worker died: %s", exc)
                result = lost(item, exc)
                ray.kill(actor, no_restart=True)
                actor = actor_class.remote(*init_args)
                actors.append(actor)
            except ray.exceptions.RayTaskError as exc:  # a bug, not a lost worker: raise it here
                raise exc.as_instanceof_cause() from None
            yield result
            submit(actor)
    finally:
        for actor in actors:  # killing an actor also ends the task it runs
            ray.kill(actor, no_restart=True)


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


class _CollectWorker:
    """One Ray worker of ``collect --backend ray``: the expert loaded once; episodes written where the
    dataset is (a path every node sees)."""

    def __init__(self, spec_path: str, root: str, seed: int, semantic: Any, perturb: Any) -> None:
        from pathlib import Path

        from dtcp_bench.data.collect import Collector
        from dtcp_bench.evaluate.runner import _limit_threads

        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        self.collector = Collector(spec_path, Path(root), seed, semantic, perturb)
        _limit_threads()

    def run(self, task: Any) -> dict[str, Any]:
        return self.collector.run(task)


def collect_on_ray(
    todo: Sequence[Any],
    spec_path: str,
    root: str,
    seed: int,
    semantic: Any,
    perturb: Any,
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

    yield from iter_on_actors(_CollectWorker, (spec_path, root, seed, semantic, perturb), todo, workers, lost)
