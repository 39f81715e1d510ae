"""Envs for rollouts: made through ``gymnasium.make`` on the registered id (so gymnasium's env checker and
order enforcing run), wrapped with the privileged observation an agent's spec asks for."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from dtcp_bench.world.registration import ROUTE_DRIVE_ID as ENV_ID
from dtcp_bench.world.registration import register_envs


def make_env(config: Mapping[str, Any] | None = None, render_mode: str | None = None) -> gym.Env:
    """A RouteDrive env from ``gymnasium.make`` with ``config`` (overrides of its defaults)."""
    register_envs()
    return gym.make(ENV_ID, config=dict(config or {}), render_mode=render_mode)


class PrivilegedObservation(gym.ObservationWrapper):  # type: ignore[type-arg]
    """Adds ``obs["privileged"] = env.unwrapped.privileged(bev=bev)`` (what a privileged agent may know)
    on reset and on every ``period``-th step after it: the ticks an agent acting every ``period`` ticks
    decides on. The BEV keeps its history from the frames it renders, so rendering it on the ticks between
    decisions would change what the agent sees. ``privileged`` is outside the observation space, as in the
    evaluator since the first version; the student's keys are untouched."""

    def __init__(self, env: gym.Env, bev: bool = False, period: int = 1) -> None:
        super().__init__(env)
        if period < 1:
            raise ValueError(f"period must be >= 1 tick, got {period}")
        self.bev, self.period = bool(bev), int(period)
        self._ticks = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        self._ticks = 0
        return super().reset(seed=seed, options=options)

    def step(self, action: Any) -> Any:
        self._ticks += 1
        return super().step(action)

    def observation(self, observation: Any) -> Any:
        if self._ticks % self.period:
            return observation
        return {**observation, "privileged": self.env.unwrapped.privileged(bev=self.bev)}  # type: ignore[attr-defined]


def for_agent(env: gym.Env, privileged: bool, bev: bool = False, period: int = 1) -> gym.Env:
    """``env`` as an agent sees it: with :class:`PrivilegedObservation` when it is privileged."""
    return PrivilegedObservation(env, bev=bev, period=period) if privileged else env
