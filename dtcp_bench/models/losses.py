"""TCP's training loss as named terms (spec §2) and DTCP's feature diversity loss (spec §5.2-5.3).

One :func:`compute_losses` serves training and validation; the total is summed in one place.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable
from torch.distributions import Beta, kl_divergence

from dtcp_bench.data.dataset import FrameItem
from dtcp_bench.models.config import SPEED_SCALE, LossWeights
from dtcp_bench.models.tcp import TCPOutputs

# loss term -> the FrameItem targets it needs (always-present fields are not listed)
TERM_TARGETS: dict[str, tuple[str, ...]] = {
    "action": ("alpha", "beta"),
    "future_action": ("future_alpha", "future_beta"),
    "feature": ("latent",),
    "future_feature": ("future_latent",),
    "value": ("value",),
}


def feature_diversity_loss(maps: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """DTCP's diversity loss of non-negative maps (B, C, H, W); in [−min(C, H·W), −1] per sample.

    Per channel: a spatial softmax, scaled by the channel's mean over the max channel mean; then the
    negative sum over positions of the max over channels, averaged over the batch. No detach, no temperature.
    On the CPU in float32/float64 the max and the backward run compiled (:mod:`dtcp_bench.models.kernels`,
    2-3x faster); elsewhere :func:`feature_diversity_loss_torch`, the same function in torch.
    """
    if maps.dim() != 4:
        raise ValueError(f"feature_diversity_loss expects (B, C, H, W) maps, got shape {tuple(maps.shape)}")
    if maps.device.type != "cpu" or maps.dtype not in (torch.float32, torch.float64) or not len(maps):
        return feature_diversity_loss_torch(maps, eps)
    return _CompiledDiversity.apply(maps, eps)  # type: ignore[no-any-return]


def feature_diversity_loss_torch(maps: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """:func:`feature_diversity_loss` in torch operations (any device, any dtype; the reference of the
    compiled CPU path)."""
    flat = maps.flatten(2)  # (B, C, H·W)
    means = flat.mean(dim=2)  # (B, C)
    scale = means / (means.max(dim=1, keepdim=True).values + eps)
    scaled = flat.softmax(dim=2) * scale.unsqueeze(2)
    return -scaled.max(dim=1).values.sum(dim=1).mean()


class _CompiledDiversity(torch.autograd.Function):
    """feature_diversity_loss with torch's softmax and mean and the compiled max and backward."""

    @staticmethod
    def forward(ctx: Any, maps: torch.Tensor, eps: float) -> torch.Tensor:
        from dtcp_bench.models.kernels import diversity_forward

        flat = maps.detach().reshape(maps.shape[0], maps.shape[1], -1).contiguous()  # (R, C, N)
        p = flat.softmax(dim=2).numpy()
        means = flat.mean(dim=2).numpy()
        rows, _, positions = p.shape
        arg = np.empty((rows, positions), np.int64)
        top = np.empty(rows, np.int64)
        values = np.empty(rows, np.float64)
        diversity_forward(p, means, eps, arg, top, values)
        ctx.saved = (p, means, eps, arg, top, maps.shape)
        return torch.tensor(-values.mean(), dtype=maps.dtype)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        from dtcp_bench.models.kernels import diversity_backward

        p, means, eps, arg, top, shape = ctx.saved
        per_row = np.full(p.shape[0], -float(grad) / p.shape[0])  # d(−mean_r v_r) / d v_r
        out = np.empty_like(p)
        diversity_backward(p, means, eps, arg, top, per_row, out)
        return torch.from_numpy(out).view(shape), None


def beta_kl(
    target_alpha: torch.Tensor, target_beta: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor
) -> torch.Tensor:
    """Mean of KL(expert Beta ‖ predicted Beta) over every element (batch, steps, action dims)."""
    return kl_divergence(Beta(target_alpha, target_beta), Beta(alpha, beta)).mean()


def decode_beta_actions(alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """Beta(α, β) on [0, 1] per element → the action in [-1, 1] TCP's agent takes (spec §4.1): the mode when
    α, β > 1; 0 or 1 where the density piles up at one end; the mean when both are ≤ 1. The torch twin of
    :func:`dtcp_bench.policy.controllers.decode_beta`, for batches (validation metrics)."""
    mode = (alpha - 1) / (alpha + beta - 2).clamp_min(1e-12)
    mean = alpha / (alpha + beta).clamp_min(1e-5)
    x = torch.where(
        (alpha > 1) & (beta > 1),
        mode,
        torch.where(
            (alpha <= 1) & (beta > 1),
            torch.zeros_like(alpha),
            torch.where((alpha > 1) & (beta <= 1), torch.ones_like(alpha), mean),
        ),
    )
    return 2.0 * x - 1.0


def actions_to_controls(actions: torch.Tensor) -> torch.Tensor:
    """(..., 2) (acc, steer) in [-1, 1] → (..., 3) (throttle, brake, steer); acc < 0 is brake = −acc."""
    acc, steer = actions[..., 0], actions[..., 1]
    return torch.stack([acc.clamp(0, 1), (-acc).clamp(0, 1), steer.clamp(-1, 1)], dim=-1)


def tcp_val_loss(outputs: TCPOutputs, batch: FrameItem) -> torch.Tensor:
    """TCP's checkpoint-selection metric per frame (spec §2, ``train.py`` validation): waypoint L1 plus the
    decoded control branch's L1 to the executed expert control, L1(throttle) + 5·L1(steer) + L1(brake)."""
    controls = actions_to_controls(decode_beta_actions(outputs.alpha, outputs.beta))
    error = (controls - batch.action).abs()
    waypoint = (outputs.waypoints - batch.future_waypoints).abs().mean(dim=(1, 2))
    return waypoint + error[:, 0] + 5.0 * error[:, 2] + error[:, 1]


def _missing_targets(batch: FrameItem) -> set[str]:
    off = set()
    for term, fields in TERM_TARGETS.items():
        absent = [name for name in fields if getattr(batch, name) is None]
        if absent:
            warnings.warn(
                f"loss term '{term}' switched off: the batch has no {', '.join(absent)}",
                stacklevel=3,
            )
            off.add(term)
    return off


def compute_losses(
    outputs: TCPOutputs,
    batch: FrameItem,
    weights: LossWeights | None = None,
    speed_scale: float = SPEED_SCALE,
) -> dict[str, torch.Tensor]:
    """Weighted loss terms by name, plus ``"total"``, their sum.

    A term whose expert targets are None in the batch is left out (with a warning), never fit to zeros.
    ``diversity``/``future_diversity`` appear only when ``weights.diversity`` > 0 (DTCP).
    """
    weights = weights or LossWeights()
    off = _missing_targets(batch)
    terms: dict[str, torch.Tensor] = {
        "waypoints": weights.waypoints * F.l1_loss(outputs.waypoints, batch.future_waypoints),
        "speed": weights.speed * F.l1_loss(outputs.speed, batch.speed / speed_scale),
    }
    if "action" not in off:
        assert batch.alpha is not None and batch.beta is not None
        terms["action"] = weights.action * beta_kl(batch.alpha, batch.beta, outputs.alpha, outputs.beta)
    if "future_action" not in off:
        assert batch.future_alpha is not None and batch.future_beta is not None
        kl = beta_kl(batch.future_alpha, batch.future_beta, outputs.future_alpha, outputs.future_beta)
        terms["future_action"] = weights.future_action * kl
    if "feature" not in off:
        assert batch.latent is not None
        terms["feature"] = weights.feature * (
            F.mse_loss(outputs.feature_traj, batch.latent) + F.mse_loss(outputs.feature_ctrl, batch.latent)
        )
    if "future_feature" not in off:
        assert batch.future_latent is not None
        terms["future_feature"] = weights.future_feature * F.mse_loss(
            outputs.future_feature, batch.future_latent
        )
    if "value" not in off:
        assert batch.value is not None
        terms["value"] = weights.value * (
            F.mse_loss(outputs.value_traj, batch.value) + F.mse_loss(outputs.value_ctrl, batch.value)
        )
    if weights.semantic > 0 and outputs.semantic is not None and batch.semantic is not None:
        terms["semantic"] = weights.semantic * F.cross_entropy(outputs.semantic, batch.semantic)
    if weights.diversity > 0:
        terms["diversity"] = weights.diversity * feature_diversity_loss(outputs.weighted_map)
        # the mean over future steps of each step's batch mean is the mean over all (sample, step) rows
        future_maps = outputs.future_weighted_maps.flatten(0, 1)
        terms["future_diversity"] = weights.diversity * feature_diversity_loss(future_maps)
    terms["total"] = torch.stack(list(terms.values())).sum()
    return terms
