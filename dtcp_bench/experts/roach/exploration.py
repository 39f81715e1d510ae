"""Roach's exploration loss (protocol.md §3.7): after a failure, pull the policy towards what would have
avoided it.

When an episode ends by a terminal event, its last ``EXPLORATION_STEPS`` steps in the current rollout are
labelled with a suggestion per action dimension, a Beta on [0, 1] (acc is dimension 0, steer 1):

* ``blocked``: acc ~ Beta(2.5, 1) ("go");
* ``route_deviation`` (and ``off_road``, which Roach does not have): acc "go" and steer ~ Beta(1, 1) ("turn");
* ``collision``, ``red_light``, ``stop_sign``: acc ~ Beta(1, 1.5) ("stop").

PPO's loss then adds ``exploration_coef · mean over samples of Σ_labelled dims KL(π_θ(·|s) ‖ suggestion)``
(Roach: 0.05); unlabelled dimensions add nothing. Unlike Roach's buffer, a window never reaches back into
the previous episode of the same env.

:class:`RoachPPO` is SB3's PPO with that term; its ``train`` follows SB3 2.9's ``PPO.train`` for what this
project uses (Box actions, advantage normalisation, no value clipping).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import DictRolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback

from dtcp_bench.experts.roach.distributions import BetaDistribution

EXPLORATION_STEPS = 100  # [env steps] before a terminal event that get its suggestion (Roach)
GO, STOP, TURN = (2.5, 1.0), (1.0, 1.5), (1.0, 1.0)  # (α, β) on [0, 1]
SUGGESTIONS: dict[str, dict[int, tuple[float, float]]] = {
    "blocked": {0: GO},
    "route_deviation": {0: GO, 1: TURN},
    "off_road": {0: GO, 1: TURN},
    "collision": {0: STOP},
    "red_light": {0: STOP},
    "stop_sign": {0: STOP},
}


class ExplorationSamples(NamedTuple):
    observations: dict[str, th.Tensor]
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    suggestion: th.Tensor  # (batch, action_dim, 2) (α, β)
    suggested: th.Tensor  # (batch, action_dim) 1.0 where a suggestion applies


class ExplorationRolloutBuffer(DictRolloutBuffer):
    """SB3's dict rollout buffer with a suggestion (α, β) and a mask per step, env and action dimension."""

    def reset(self) -> None:
        super().reset()
        dims = int(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        self.suggestion = np.ones((self.buffer_size, self.n_envs, dims, 2), dtype=np.float32)
        self.suggested = np.zeros((self.buffer_size, self.n_envs, dims), dtype=np.float32)

    def suggest(self, env: int, first: int, last: int, termination: str) -> int:
        """Label rows first..last (inclusive) of ``env`` after it ended by ``termination``; rows labelled."""
        rows = SUGGESTIONS.get(termination)
        if not rows:
            return 0
        lo = max(first, last - EXPLORATION_STEPS + 1)
        for dim, prior in rows.items():
            self.suggestion[lo : last + 1, env, dim] = prior
            self.suggested[lo : last + 1, env, dim] = 1.0
        return last + 1 - lo

    def get(self, batch_size: int | None = None):  # type: ignore[override]
        if not self.generator_ready:
            self.suggestion = self.swap_and_flatten(self.suggestion)
            self.suggested = self.swap_and_flatten(self.suggested)
        yield from super().get(batch_size)

    def _get_samples(self, batch_inds: np.ndarray, env: Any = None) -> ExplorationSamples:  # type: ignore[override]
        base = super()._get_samples(batch_inds, env)
        return ExplorationSamples(
            *base,
            suggestion=self.to_torch(self.suggestion[batch_inds]),
            suggested=self.to_torch(self.suggested[batch_inds]),
        )


class SuggestAfterFailure(BaseCallback):
    """Labels the buffer as episodes end: called before each step is added, so the step's row is ``pos``."""

    def _on_rollout_start(self) -> None:
        self._first = [0] * self.training_env.num_envs
        self._labelled = 0

    def _on_step(self) -> bool:
        buffer = getattr(self.model, "rollout_buffer", None)
        assert isinstance(buffer, ExplorationRolloutBuffer), "SuggestAfterFailure needs RoachPPO's buffer"
        for env, (done, info) in enumerate(zip(self.locals["dones"], self.locals["infos"], strict=True)):
            if done:
                self._labelled += buffer.suggest(
                    env, self._first[env], buffer.pos, str(info.get("termination"))
                )
                self._first[env] = buffer.pos + 1
        return True

    def _on_rollout_end(self) -> None:
        self.logger.record("roach/exploration_share", self._labelled / max(buffer_rows(self.model), 1))


def buffer_rows(model: Any) -> int:
    return int(model.rollout_buffer.buffer_size * model.rollout_buffer.n_envs)


def suggestion_kl(
    alpha: th.Tensor, beta: th.Tensor, suggestion: th.Tensor, suggested: th.Tensor
) -> th.Tensor:
    """Mean over samples of Σ over suggested dimensions of KL(Beta(α, β) ‖ suggestion), in float64."""
    policy = th.distributions.Beta(alpha.double(), beta.double())
    prior = th.distributions.Beta(suggestion[..., 0].double(), suggestion[..., 1].double())
    kl = th.distributions.kl_divergence(policy, prior) * suggested.double()
    return kl.sum(dim=-1).mean().to(alpha.dtype)


class RoachPPO(PPO):
    """PPO + ``exploration_coef`` × the suggestion KL (see the module docstring)."""

    def __init__(self, *args: Any, exploration_coef: float = 0.05, **kwargs: Any) -> None:
        kwargs.setdefault("rollout_buffer_class", ExplorationRolloutBuffer)
        self.exploration_coef = exploration_coef
        super().__init__(*args, **kwargs)

    def train(self) -> None:
        assert isinstance(self.action_space, spaces.Box) and self.clip_range_vf is None
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        logs: dict[str, list[float]] = {k: [] for k in ("entropy", "pg", "value", "clip", "explore")}
        approx_kl_divs: list[float] = []
        continue_training = True
        loss = th.zeros(())
        for _ in range(self.n_epochs):
            approx_kl_divs = []
            for data in self.rollout_buffer.get(self.batch_size):
                assert isinstance(data, ExplorationSamples)
                values, log_prob, entropy = self.policy.evaluate_actions(data.observations, data.actions)
                assert entropy is not None  # the Beta's is analytic
                values = values.flatten()
                advantages = data.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                ratio = th.exp(log_prob - data.old_log_prob)
                policy_loss = -th.min(
                    advantages * ratio, advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                ).mean()
                value_loss = F.mse_loss(data.returns, values)
                entropy_loss = -th.mean(entropy)
                dist = self.policy.action_dist  # set to this batch's Betas by evaluate_actions
                assert isinstance(dist, BetaDistribution) and dist.alpha is not None and dist.beta is not None
                explore = suggestion_kl(dist.alpha, dist.beta, data.suggestion, data.suggested)
                loss = (
                    policy_loss
                    + self.ent_coef * entropy_loss
                    + self.vf_coef * value_loss
                    + self.exploration_coef * explore
                )
                logs["pg"].append(policy_loss.item())
                logs["value"].append(value_loss.item())
                logs["entropy"].append(entropy_loss.item())
                logs["explore"].append(explore.item())
                logs["clip"].append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
                with th.no_grad():
                    log_ratio = log_prob - data.old_log_prob
                    approx_kl = float(th.mean((th.exp(log_ratio) - 1) - log_ratio))
                    approx_kl_divs.append(approx_kl)
                if self.target_kl is not None and approx_kl > 1.5 * self.target_kl:
                    continue_training = False
                    break
                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += 1
            if not continue_training:
                break
        from stable_baselines3.common.utils import explained_variance

        buffer = self.rollout_buffer
        self.logger.record("train/entropy_loss", float(np.mean(logs["entropy"])))
        self.logger.record("train/policy_gradient_loss", float(np.mean(logs["pg"])))
        self.logger.record("train/value_loss", float(np.mean(logs["value"])))
        self.logger.record("train/exploration_kl", float(np.mean(logs["explore"])))
        self.logger.record("train/approx_kl", float(np.mean(approx_kl_divs)))
        self.logger.record("train/clip_fraction", float(np.mean(logs["clip"])))
        self.logger.record("train/loss", loss.item())
        self.logger.record(
            "train/explained_variance", explained_variance(buffer.values.flatten(), buffer.returns.flatten())
        )
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
