"""Record what an agent saw and did into an :class:`EpisodeWriter`, from outside the agent.

:class:`RecordingWrapper` wraps a RouteDrive env; the agent never sees it (it gets the same observations).
Each ``step(action)`` first records the frame the agent acted on: the observation returned by the previous
``reset``/``step`` (image, speed, command, target point), the ego pose at that moment, the camera's semantic
map when ``semantic`` is true and its instance map too when ``semantic="instance"``
(``env.unwrapped.camera_frame()``, cached per step, so free), the
action, and the expert's ``alpha``/``beta``/``value``/``latent`` when the agent exposes them through
``last_outputs`` (Roach does; the rule-based expert has no such attribute and those fields are absent). Then
it steps the env. :meth:`RecordingWrapper.end_episode` writes the episode with its metadata.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from dtcp_bench.data.schema import DatasetError, EpisodeMetadata, reason_code
from dtcp_bench.data.writer import EpisodeWriter

# expert output name in the dataset -> attribute names tried on ``agent.last_outputs`` (first found wins)
EXPERT_OUTPUTS: dict[str, tuple[str, ...]] = {
    "alpha": ("alpha",),
    "beta": ("beta",),
    "value": ("value",),
    "latent": ("latent", "feature"),
}


def expert_outputs(agent: Any) -> dict[str, np.ndarray]:
    """The distillation targets an agent exposes for its last ``act`` (empty when it exposes none)."""
    outputs = getattr(agent, "last_outputs", None)
    if outputs is None:
        return {}
    found: dict[str, np.ndarray] = {}
    for name, attributes in EXPERT_OUTPUTS.items():
        for attribute in attributes:
            value = (
                outputs.get(attribute) if isinstance(outputs, Mapping) else getattr(outputs, attribute, None)
            )
            if value is not None:
                found[name] = np.asarray(value, dtype=np.float32)
                break
    return found


class RecordingWrapper(gymnasium.Wrapper):  # type: ignore[type-arg]
    """Writes every step of an episode into ``root`` (see the module docstring).

    Use: ``begin(episode_id, route_id, seeds)``, ``reset(...)``, ``step(action)`` after each ``agent.act``,
    then ``end_episode(outcome, driving_score)`` (or ``discard()``).
    """

    def __init__(
        self,
        env: gymnasium.Env,  # type: ignore[type-arg]
        root: str | Path,
        agent: Any = None,
        semantic: bool | str = False,
        agent_name: str = "",
    ) -> None:
        super().__init__(env)
        self.root = Path(root)
        self.agent = agent
        self.semantic = semantic
        self.agent_name = agent_name
        self._writer: EpisodeWriter | None = None
        self._route_id = ""
        self._seeds: dict[str, int] = {}
        self._extra: dict[str, Any] = {}
        self._obs: dict[str, Any] | None = None
        self._label: tuple[np.ndarray, bool] | None = None

    @property
    def recording(self) -> bool:
        return self._writer is not None

    @property
    def num_frames(self) -> int:
        return len(self._writer) if self._writer is not None else 0

    def begin(
        self,
        episode_id: str,
        route_id: str,
        seeds: Mapping[str, int],
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        """Start recording the next episode under ``episode_id`` (call before ``reset``)."""
        if self._writer is not None:
            raise DatasetError(f"episode {self._writer.episode_id!r} is still open; end_episode() it first")
        self._writer = EpisodeWriter(self.root, episode_id)
        self._route_id = route_id
        self._seeds = {str(k): int(v) for k, v in seeds.items()}
        self._extra = dict(extra or {})
        self._obs = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def label_next(self, action: Any, perturbed: bool) -> None:
        """Record ``action`` (the expert's clean action) and the ``perturbed`` flag for the next ``step``,
        whose executed action differs (recovery data, ``collect --perturb``)."""
        self._label = (np.asarray(action, dtype=np.float32), bool(perturbed))

    def step(self, action: Any) -> Any:
        if self._writer is not None:
            if self._obs is None:
                raise DatasetError("RecordingWrapper.step() before reset()")
            frame = self._frame(self._obs, action)
            if self._label is not None:
                frame["action"], flag = self._label
                frame["perturbed"] = np.uint8(flag)
                self._label = None
            self._writer.add(frame)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._obs = obs
        return obs, reward, terminated, truncated, info

    def _frame(self, obs: Mapping[str, Any], action: Any) -> dict[str, Any]:
        env = self.env.unwrapped
        ego = env.road.ego  # type: ignore[attr-defined]
        frame: dict[str, Any] = {
            "image": obs["image"],
            "speed": obs["speed"],
            "command": int(obs["command"]),
            "target_point": obs["target_point"],
            "ego_pose": np.array([ego.position[0], ego.position[1], ego.heading], dtype=np.float32),
            "action": np.asarray(action, dtype=np.float32),
        }
        if self.semantic:
            camera = env.camera_frame()  # type: ignore[attr-defined]
            frame["semantic"] = camera.semantic
            if self.semantic == "instance":
                frame["instance"] = camera.instance
        frame.update(expert_outputs(self.agent))
        reason = getattr(self.agent, "debug", {}).get("reason") if self.agent is not None else None
        if isinstance(reason, str):
            frame["expert_reason"] = np.int8(reason_code(reason))
        return frame

    def end_episode(
        self, outcome: str, driving_score: float | None = None, extra: Mapping[str, Any] | None = None
    ) -> Path:
        """Write the recorded episode with its metadata; returns its folder."""
        if self._writer is None:
            raise DatasetError("end_episode() without begin()")
        env = self.env.unwrapped
        town = getattr(env, "town", None)
        weather = getattr(env, "weather", None)
        policy_hz = float(env.config["policy_frequency"])  # type: ignore[attr-defined]
        metadata = EpisodeMetadata(
            route_id=self._route_id,
            town=str(town.name) if town is not None else "",
            weather=str(weather.value) if weather is not None else "",
            seeds=self._seeds,
            outcome=outcome,
            driving_score=driving_score,
            agent=self.agent_name,
            frame_rate_hz=policy_hz,
            extra={**self._extra, **dict(extra or {})},
        )
        writer, self._writer = self._writer, None
        return writer.close(metadata)

    def discard(self) -> None:
        """Drop the open episode without writing anything."""
        self._writer = None
