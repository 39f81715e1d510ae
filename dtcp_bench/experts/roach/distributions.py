"""Roach's Beta action head for stable-baselines3 2.9: a per-dimension Beta on [0, 1] mapped to [-1, 1].

α, β = softplus(x) + 1 (both > 1, so every Beta is unimodal and its mode is defined, protocol.md §3.5); the
log-probability of an action is that of ``(a + 1) / 2`` clamped into ``[ε, 1 - ε]`` (finite at the bounds;
the constant Jacobian of the affine map cancels in PPO's ratio), summed over dimensions. The deterministic
action is the mode ``(α - 1) / (α + β - 2)``.

Log-probabilities and entropies are computed in float64. A cloned policy's Betas are sharp (α + β up to
~3e5 for the shipped clone), and torch's float32 ``log B(α, β) = lgamma(α) + lgamma(β) - lgamma(α + β)``
then cancels terms of ~1e6: the same policy's log-probability of the same action moved by up to 0.5 nats
between the rollout's batch of 4 and the update's batch of 256, so 11 % of PPO's ratios fell outside its
clip range with the policy unchanged. In float64 it is below 1e-3 (from α's own float32 rounding).
"""

from __future__ import annotations

from typing import Any

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.distributions import Distribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

LOG_PROB_EPS = 1e-7  # [-] actions are clamped into [ε, 1 - ε] on [0, 1] before log_prob (Roach: 1e-7)
CONCENTRATION_OFFSET = 1.0  # α, β = softplus(x) + this


class BetaDistribution(Distribution):
    """Independent Beta per action dimension, actions in [-1, 1] (see the module docstring)."""

    def __init__(self, action_dim: int) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.alpha: th.Tensor | None = None
        self.beta: th.Tensor | None = None
        self.beta_dist: th.distributions.Beta | None = None
        self._beta64: th.distributions.Beta | None = None

    def proba_distribution_net(self, latent_dim: int) -> nn.Module:  # type: ignore[override]
        """One linear layer giving the 2·action_dim pre-softplus parameters (α first, then β)."""
        return nn.Linear(latent_dim, 2 * self.action_dim)

    def proba_distribution(self, params: th.Tensor) -> BetaDistribution:  # type: ignore[override]
        if not bool(th.isfinite(params).all()):  # what torch's argument validation would catch
            raise FloatingPointError("the Beta policy's parameters are not finite (NaN or inf): it diverged")
        a, b = th.chunk(params, 2, dim=-1)
        self.alpha = F.softplus(a) + CONCENTRATION_OFFSET
        self.beta = F.softplus(b) + CONCENTRATION_OFFSET
        # α, β > 1 by construction and log_prob clamps into the support: torch's validation of the
        # arguments and of every sample only costs time (same values, same random draws without it)
        self.beta_dist = th.distributions.Beta(self.alpha, self.beta, validate_args=False)
        self.distribution = self.beta_dist
        self._beta64 = None
        return self

    def _dist64(self) -> th.distributions.Beta:
        """The same Beta in float64, for log_prob and entropy (see the module docstring)."""
        if self._beta64 is None:
            assert self.alpha is not None and self.beta is not None, "call proba_distribution() first"
            self._beta64 = th.distributions.Beta(self.alpha.double(), self.beta.double(), validate_args=False)
        return self._beta64

    def _dist(self) -> th.distributions.Beta:
        assert self.beta_dist is not None, "call proba_distribution() first"
        return self.beta_dist

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        unit = ((actions.double() + 1.0) / 2.0).clamp(LOG_PROB_EPS, 1.0 - LOG_PROB_EPS)
        assert self.alpha is not None, "call proba_distribution() first"
        return self._dist64().log_prob(unit).sum(dim=-1).to(self.alpha.dtype)

    def entropy(self) -> th.Tensor:
        assert self.alpha is not None, "call proba_distribution() first"
        return self._dist64().entropy().sum(dim=-1).to(self.alpha.dtype)

    def sample(self) -> th.Tensor:
        return self._dist().rsample() * 2.0 - 1.0

    def mode(self) -> th.Tensor:
        assert self.alpha is not None and self.beta is not None, "call proba_distribution() first"
        return beta_mode(self.alpha, self.beta) * 2.0 - 1.0

    def actions_from_params(self, params: th.Tensor, deterministic: bool = False) -> th.Tensor:  # type: ignore[override]
        self.proba_distribution(params)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, params: th.Tensor) -> tuple[th.Tensor, th.Tensor]:  # type: ignore[override]
        actions = self.actions_from_params(params)
        return actions, self.log_prob(actions)


def beta_mode(alpha: th.Tensor, beta: th.Tensor) -> th.Tensor:
    """Mode on [0, 1], with Roach's cases for α or β ≤ 1 (kept for targets)."""
    both = (alpha - 1.0) / (alpha + beta - 2.0).clamp_min(1e-12)
    mean = alpha / (alpha + beta)
    out = th.where((alpha > 1) & (beta > 1), both, mean)
    out = th.where((alpha <= 1) & (beta > 1), th.zeros_like(out), out)
    return th.where((beta <= 1) & (alpha > 1), th.ones_like(out), out)


class BetaActorCriticPolicy(ActorCriticPolicy):
    """SB3's actor-critic with :class:`BetaDistribution` as its action head (Box action spaces only)."""

    action_dist: BetaDistribution  # type: ignore[assignment]

    def _build(self, lr_schedule: Schedule) -> None:
        # ActorCriticPolicy._build, minus its switch over SB3's own distributions (it refuses unknown ones)
        self.action_dist = BetaDistribution(int(self.action_space.shape[0]))  # type: ignore[index]
        self._build_mlp_extractor()
        self.action_net = self.action_dist.proba_distribution_net(self.mlp_extractor.latent_dim_pi)
        self.value_net = nn.Linear(self.mlp_extractor.latent_dim_vf, 1)
        if self.ortho_init:
            module_gains: dict[nn.Module, float] = {
                self.features_extractor: 2**0.5,
                self.mlp_extractor: 2**0.5,
                self.action_net: 0.01,
                self.value_net: 1.0,
            }
            if not self.share_features_extractor:
                del module_gains[self.features_extractor]
                module_gains[self.pi_features_extractor] = 2**0.5
                module_gains[self.vf_features_extractor] = 2**0.5
            for module, gain in module_gains.items():
                module.apply(lambda m, g=gain: self.init_weights(m, gain=g))  # type: ignore[misc]
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def _get_action_dist_from_latent(self, latent_pi: th.Tensor) -> BetaDistribution:  # type: ignore[override]
        return self.action_dist.proba_distribution(self.action_net(latent_pi))

    def explain(self, obs: Any) -> dict[str, th.Tensor]:
        """Everything TCP distils for a batch of (preprocessed tensor) observations: the 256-d feature, α, β
        (shapes (B, 2)), value (B,), the mode action (B, 2)."""
        features = self.extract_features(obs)  # type: ignore[arg-type]
        latent_pi, latent_vf = self.mlp_extractor(features)
        dist = self._get_action_dist_from_latent(latent_pi)
        assert dist.alpha is not None and dist.beta is not None
        return {
            "feature": features,
            "alpha": dist.alpha,
            "beta": dist.beta,
            "value": self.value_net(latent_vf).squeeze(-1),
            "action": dist.mode(),
        }
