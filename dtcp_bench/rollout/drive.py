"""One episode, one way: an agent drives a RouteDrive env until the leaderboard's rules end the route.

:func:`drive` is the loop every stage runs (evaluation, collection, interpretation, the worst-route GIFs,
expert qualification through the evaluator): reset the world, reset the agent, then every tick ask the
agent on its decision ticks, check its action, step the world, feed the route scorer; finally score the run.
:class:`Drive` is the same loop taken one tick at a time from outside, so that an agent that drives several
episodes at once (``act_batch``) can step them in lockstep.

Failures are isolated, as the leaderboard does: an agent that raises or returns a malformed action ends the
run as "Failed - Agent crashed"; an exception inside the world is "Failed - Simulation crashed". The
exception itself is kept (:attr:`DriveResult.error`) for callers that must stop instead (collection).
"""

from __future__ import annotations

import logging
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from dtcp_bench.rollout.scorer import RouteScorer
from dtcp_bench.scoring import DEFAULT_CRITERIA, Criteria, RouteScore, score_route
from dtcp_bench.scoring.scores import FAILURE_AGENT_CRASHED, FAILURE_SIMULATION_CRASHED
from dtcp_bench.types import Agent

log = logging.getLogger(__name__)

ACTION_LOW = np.array([0.0, 0.0, -1.0])  # throttle, brake, steer
ACTION_HIGH = np.array([1.0, 1.0, 1.0])
ACTION_TOLERANCE = 1e-6  # float32 rounding of a value at a bound is still in range
TRACEBACK_LINES = 25  # lines of the traceback tail kept in a failed record

StepHook = Callable[[Any], None]  # called with env.unwrapped after reset and after every tick
ExecuteHook = Callable[[np.ndarray, Any], np.ndarray]  # (agent's action, its observation) -> action executed
EndRule = Literal["route", "env"]


def check_action(action: Any) -> str | None:
    """Why an agent's action is malformed (wrong shape, NaN/inf, out of range), or None when it is fine."""
    try:
        a = np.asarray(action, dtype=float)
    except (TypeError, ValueError) as exc:
        return f"action is not numeric: {type(action).__name__} ({exc})"
    if a.shape != (3,):
        return f"action has shape {a.shape}; expected (3,) = [throttle, brake, steer]"
    if not np.all(np.isfinite(a)):
        return f"action has non-finite values {a.tolist()}"
    if np.any(a < ACTION_LOW - ACTION_TOLERANCE) or np.any(a > ACTION_HIGH + ACTION_TOLERANCE):
        return f"action {a.tolist()} out of range [0,1] x [0,1] x [-1,1] (throttle, brake, steer)"
    return None


def exception_detail(exc: BaseException) -> dict[str, Any]:
    """The exception's type, message and traceback tail, as a failed record keeps them."""
    lines = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)).splitlines()
    return {
        "exception": type(exc).__name__,
        "message": str(exc),
        "traceback": "\n".join(lines[-TRACEBACK_LINES:]),
    }


def crashed_score(route_id: str, index: int, criteria: Criteria = DEFAULT_CRITERIA) -> RouteScore:
    """The score of a run the simulator lost before driving anything: "Failed - Simulation crashed"."""
    return score_route(
        route_id=route_id,
        index=index,
        rc=0.0,
        completed=False,
        infractions=[],
        route_length=0.0,
        failure=FAILURE_SIMULATION_CRASHED,
        criteria=criteria,
    )


@dataclass(frozen=True)
class DriveResult:
    """A finished run: its leaderboard score and what a record keeps beside it.

    ``extra`` holds ``failure`` (None, or reason/where/exception/message/traceback/step/time),
    ``infraction_events``, ``route`` (town, weather, lengths; absent when the world failed at reset) and
    ``meta`` (simulated duration, steps, lengths, timeout limit)."""

    score: RouteScore
    extra: dict[str, Any]
    error: BaseException | None  # the exception that ended the run, if one did
    world_failed: bool  # the world raised (at reset or in a step): do not reuse this env

    @property
    def failure(self) -> dict[str, Any] | None:
        return self.extra["failure"]


class Drive:
    """One run driven tick by tick from outside (see the module docstring).

    ``start(seed, options)`` resets the world (a failure there ends the run at once); then, while not
    :attr:`done`: when :attr:`wants_action`, give the agent :attr:`obs` and pass its action to :meth:`step`
    (or :meth:`fail` with why the agent could not act); :meth:`finish` scores the run. The action holds on
    the ticks between decisions (``agent_period`` ticks apart).

    ``until="route"`` (evaluation, collection): the route ends by the leaderboard's rules (completion or a
    route-ending monitor) or at the scorer's timeout; ``until="env"``: it ends when the env says
    terminated/truncated, whatever the monitors say (interpretation samples a fixed stretch of driving).
    ``max_steps`` caps the ticks either way. ``execute`` turns the agent's checked action into the action
    the world executes (collection's recovery perturbations).
    """

    def __init__(
        self,
        env: Any,
        route_id: str,
        index: int,
        criteria: Criteria = DEFAULT_CRITERIA,
        agent_period: int = 1,
        *,
        on_step: StepHook | None = None,
        execute: ExecuteHook | None = None,
        until: EndRule = "route",
        max_steps: int | None = None,
    ) -> None:
        if agent_period < 1:
            raise ValueError(f"agent_period must be >= 1 tick, got {agent_period}")
        if until not in ("route", "env"):
            raise ValueError(f"until must be 'route' or 'env', got {until!r}")
        self.env, self.route_id, self.index, self.criteria = env, route_id, index, criteria
        self.agent_period, self.on_step, self.execute = int(agent_period), on_step, execute
        self.until, self.step_cap = until, max_steps
        self.failure: dict[str, Any] | None = None
        self.error: BaseException | None = None
        self.crashed_at_reset = False
        self.env_ended = False
        self.scorer: RouteScorer | None = None
        self.obs: Any = None
        self.action: Any = None
        self.max_steps = 0

    def start(self, seed: int, options: Mapping[str, Any] | None = None) -> bool:
        """Reset the world; False when it could not build the route (nothing was driven)."""
        try:
            self.obs, _ = self.env.reset(seed=seed, options=dict(options or {}))
            self.scorer = RouteScorer(self.env.unwrapped, self.criteria)
        except Exception as exc:  # the world could not build this route: nothing was driven
            self.crashed_at_reset, self.error = True, exc
            self.failure = {"reason": FAILURE_SIMULATION_CRASHED, "where": "reset", **exception_detail(exc)}
            log.warning("route %s seed %d: simulation crashed at reset: %s", self.route_id, seed, exc)
            return False
        if self.on_step is not None:
            self.on_step(self.env.unwrapped)
        limit = self.scorer.max_steps(float(self.env.unwrapped.config["policy_frequency"]))
        if self.step_cap is None:
            self.max_steps = limit
        else:  # the env's own episode end is not the scorer's timeout: the cap alone bounds it there
            self.max_steps = self.step_cap if self.until == "env" else min(limit, self.step_cap)
        return True

    @property
    def steps(self) -> int:
        return 0 if self.scorer is None else self.scorer.steps

    @property
    def done(self) -> bool:
        if self.crashed_at_reset or self.failure is not None:
            return True
        assert self.scorer is not None
        if self.scorer.steps >= self.max_steps:
            return True
        return self.env_ended if self.until == "env" else self.scorer.done

    @property
    def wants_action(self) -> bool:
        """Whether this tick is one of the agent's decisions (its own rate)."""
        return self.steps % self.agent_period == 0

    def fail(self, where: str, exc: BaseException) -> None:
        """The agent raised ("reset" or "act"): the run ends as "Agent crashed"."""
        self.error = exc
        self.failure = {"reason": FAILURE_AGENT_CRASHED, "where": where, **exception_detail(exc)}

    def step(self, action: Any) -> None:
        """Tick the world once with ``action`` (the new decision, or None to hold the last one)."""
        assert self.scorer is not None, "Drive.step() before a successful start()"
        if action is not None:
            problem = check_action(action)
            if problem is not None:
                self.failure = {
                    "reason": FAILURE_AGENT_CRASHED,
                    "where": "action",
                    "exception": "MalformedAction",
                    "message": problem,
                    "traceback": "",
                }
                return
            self.action = action
        executed = np.asarray(self.action, dtype=np.float64)
        try:
            if self.execute is not None:
                executed = self.execute(executed, self.obs)
            self.obs, _, terminated, truncated, info = self.env.step(executed)
        except Exception as exc:
            self.error = exc
            self.failure = {"reason": FAILURE_SIMULATION_CRASHED, "where": "step", **exception_detail(exc)}
            return
        self.env_ended = bool(terminated or truncated)
        self.scorer.update(info.get("events", ()))
        if self.on_step is not None:
            self.on_step(self.env.unwrapped)

    def finish(self) -> DriveResult:
        """The run's score and record fields (call once :attr:`done`)."""
        if self.crashed_at_reset:
            extra: dict[str, Any] = {
                "failure": self.failure,
                "infraction_events": [],
                "meta": {"duration_game": 0.0},
            }
            score = crashed_score(self.route_id, self.index, self.criteria)
            return DriveResult(score, extra, self.error, world_failed=True)
        scorer, failure = self.scorer, self.failure
        assert scorer is not None
        if failure is not None:
            failure = {**failure, "step": scorer.steps, "time": scorer.time}
            log.warning(
                "route %s: %s (%s: %s)",
                self.route_id,
                failure["reason"],
                failure.get("exception"),
                failure.get("message"),
            )
        score = scorer.finish(self.route_id, self.index, failure["reason"] if failure else "")
        unwrapped = self.env.unwrapped
        extra = {
            "failure": failure,
            "infraction_events": [inf.to_dict() for inf in scorer.infractions],
            "route": {
                "town": unwrapped.town.name if unwrapped.town is not None else None,
                "weather": unwrapped.weather.value,
                "dense_length": scorer.dense.length,
                "keypoint_length": scorer.keypoint_length,
            },
            "meta": {
                "duration_game": scorer.time,
                "total_steps": scorer.steps,
                "dense_length": scorer.dense.length,
                "timeout_limit": scorer.timeout.limit,
            },
        }
        world_failed = failure is not None and failure["reason"] == FAILURE_SIMULATION_CRASHED
        return DriveResult(score, extra, self.error, world_failed)


def drive(
    env: Any,
    agent: Agent,
    *,
    route_id: str,
    index: int,
    seed: int,
    options: Mapping[str, Any] | None = None,
    criteria: Criteria = DEFAULT_CRITERIA,
    agent_period: int = 1,
    on_step: StepHook | None = None,
    execute: ExecuteHook | None = None,
    until: EndRule = "route",
    max_steps: int | None = None,
) -> DriveResult:
    """Drive one run of route ``route_id`` (position ``index`` in its suite): the env and the agent are
    reset with ``seed``; ``options`` go to ``env.reset`` (``{"route": request}``). See :class:`Drive`."""
    run = Drive(
        env,
        route_id,
        index,
        criteria,
        agent_period,
        on_step=on_step,
        execute=execute,
        until=until,
        max_steps=max_steps,
    )
    if run.start(seed, options):
        try:
            agent.reset(seed=seed)
        except Exception as exc:
            run.fail("reset", exc)
    while not run.done:
        action = None
        if run.wants_action:
            try:
                action = agent.act(run.obs)
            except Exception as exc:
                run.fail("act", exc)
                break
        run.step(action)
    return run.finish()
