"""The worker pools every grid of episodes runs on: a spawn-context process pool and Ray actors, both with one
numeric thread per worker.

Ray is an optional extra (``pip install -e ".[ray]"``). With ``RAY_ADDRESS`` set the work goes to that
cluster; otherwise a local Ray is started with ``workers`` CPUs. :func:`iter_on_actors` runs items on Ray
actors that each build their state once (an agent, an env), as the process pool's initializer does.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from dtcp_bench.errors import ConfigError, DtcpBenchError

log = logging.getLogger(__name__)

BACKENDS = ("local", "ray")
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")  # one thread each per worker


class RayUnavailableError(DtcpBenchError):
    """``--backend ray`` without Ray installed."""


def check_backend(backend: str) -> None:
    if backend not in BACKENDS:
        raise ConfigError(None, "backend", "'local' or 'ray'", backend)


@contextmanager
def environ_set(values: dict[str, str]) -> Iterator[None]:
    """``os.environ`` with ``values`` set for the block (child processes started in it inherit them),
    restored afterwards."""
    saved = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def limit_threads() -> None:
    """One thread per worker for numeric libraries; torch only if the agent already imported it."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def single_threaded_pool(processes: int, initializer: Any, initargs: tuple[Any, ...]) -> Any:
    """A spawn-context ``multiprocessing.Pool`` whose workers use one numeric thread per library.

    Spawned children import numpy (and maybe torch) before the initializer runs, so the limit goes through
    the environment they inherit (``THREAD_VARS``), which is restored in this process afterwards.
    """
    with environ_set(dict.fromkeys(THREAD_VARS, "1")):
        return mp.get_context("spawn").Pool(processes, initializer=initializer, initargs=initargs)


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
