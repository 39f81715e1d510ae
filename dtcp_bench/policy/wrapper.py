"""``AgentWrapper``: drive a RouteDrive env with any Agent inside your own loop.

    env = AgentWrapper(gym.make("dtcp_bench/RouteDrive-v0"), TCPAgent("runs/.../best.pt"))
    obs, info = env.reset(seed=0, options={"route": {"town": "town05_mixed"}})
    while True:
        obs, reward, terminated, truncated, info = env.step()   # the agent acts
        if terminated or truncated:
            break

``step()`` (or ``step(None)``) lets the agent choose from the last observation; ``step(action)`` overrides
it for that step (the agent still sees the observation, so its controllers stay in step). The action the
agent chose is in ``info["agent_action"]``. A privileged agent (``agent.privileged = True``) gets
``obs["privileged"]`` from the same :class:`~dtcp_bench.rollout.env.PrivilegedObservation` wrapper the
evaluator uses, with the BEV when ``agent.needs_bev`` (or ``bev=True``) asks for it; the observations this
wrapper returns then carry it too.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from dtcp_bench.rollout.env import for_agent
from dtcp_bench.types import Agent


class AgentWrapper(gym.Wrapper):
    """See the module docstring."""

    def __init__(self, env: gym.Env, agent: Agent, bev: bool | None = None) -> None:
        privileged = bool(getattr(agent, "privileged", False))
        bev = bool(getattr(agent, "needs_bev", False)) if bev is None else bool(bev)
        super().__init__(for_agent(env, privileged, bev))
        self.agent = agent
        self.privileged, self.bev = privileged, bev
        self._obs: dict[str, Any] | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):  # type: ignore[override]
        obs, info = self.env.reset(seed=seed, options=options)
        self.agent.reset(seed=seed)
        self._obs = obs
        return obs, info

    def step(self, action: Any = None):  # type: ignore[override]
        if self._obs is None:
            raise RuntimeError("AgentWrapper.step() before reset()")
        chosen = np.asarray(self.agent.act(self._obs), dtype=np.float32)
        applied = chosen if action is None else np.asarray(action, dtype=np.float32)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        self._obs = obs
        info = {**info, "agent_action": chosen}
        return obs, reward, terminated, truncated, info
