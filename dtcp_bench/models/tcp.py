"""The TCP network (spec ``tcp_dtcp.md`` §1): image encoder, measurement encoder, trajectory branch and
control branch with trajectory-guided attention. DTCP uses it unchanged (its loss reads the weighted maps).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import torch
from torch import nn

from dtcp_bench.models.config import TCPConfig
from dtcp_bench.models.resnet import ResNetEncoder, feature_map_size

__all__ = ["TCP", "TCPConfig", "TCPOutputs"]


class TCPOutputs(NamedTuple):
    """Everything the losses and the agent read. T = pred_len, C×H'×W' = the layer4 map."""

    waypoints: torch.Tensor  # (B, T, 2) [m], same ego frame as the target point
    alpha: torch.Tensor  # (B, 2) Beta concentration α of (acc, steer), current step
    beta: torch.Tensor  # (B, 2) Beta concentration β
    future_alpha: torch.Tensor  # (B, T, 2)
    future_beta: torch.Tensor  # (B, T, 2)
    value_traj: torch.Tensor  # (B,) value head on j_traj
    value_ctrl: torch.Tensor  # (B,) value head on j_ctrl
    feature_traj: torch.Tensor  # (B, feature_dim) j_traj, regressed to the expert latent
    feature_ctrl: torch.Tensor  # (B, feature_dim) j_ctrl
    future_feature: torch.Tensor  # (B, T, feature_dim) control features of the future steps
    speed: torch.Tensor  # (B,) predicted speed / speed_scale (image only)
    feature_map: torch.Tensor  # (B, C, H', W') layer4 map, non-negative
    attention: torch.Tensor  # (B, H', W') init_att, softmax over positions
    future_attention: torch.Tensor  # (B, T, H', W') wp_att per future step
    weighted_map: torch.Tensor  # (B, C, H', W') feature_map ⊙ attention (DTCP's cnn_ctrl_weighted)
    future_weighted_maps: torch.Tensor  # (B, T, C, H', W') feature_map ⊙ future_attention
    semantic: torch.Tensor | None = None  # (B, classes, *semantic_size) logits of the auxiliary head


class RowStableLinear(nn.Linear):
    """nn.Linear whose input width is zero-padded to a multiple of 8 in the forward pass: the same weights
    and state-dict keys, the same sum (the padding adds exact zeros), but a row's result no longer depends on
    its position in the batch. On an AVX2 CPU, torch's GEMM for a 9-wide input (TCP's speed, target point and
    command) gave row 0 and row 2 of the same values results differing by 1e-7, so a route driven in
    lockstep depended on which slot it had (README: *Drive with a student*, ``batch_width``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pad = -self.in_features % 8
        if not pad:
            return super().forward(x)
        return nn.functional.linear(
            nn.functional.pad(x, (0, pad)), nn.functional.pad(self.weight, (0, pad)), self.bias
        )


def _mlp(sizes: list[int], final_relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
        layers.append(RowStableLinear(n_in, n_out))
        if final_relu or i < len(sizes) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def _head(in_dim: int, hidden: int, out_dim: int, dropout: float) -> nn.Sequential:
    """TCP's value/speed head: Linear, ReLU, Linear, Dropout, ReLU, Linear."""
    return nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, hidden),
        nn.Dropout(dropout),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, out_dim),
    )


class SemanticHead(nn.Module):
    """The auxiliary decoder: layer-4 map → per-cell class logits at ``size``: a 3×3 conv and ReLU, bilinear
    resizing to ``refine_size``, a second 3×3 conv and ReLU, a 1×1 conv to the classes, bilinear resizing to
    ``size`` (``refine_size`` None: ``size``, one resizing). It only trains the encoder; driving never reads
    it.

    The 1×1 conv comes before the last resizing (it used to come after). Both are linear and the bilinear
    weights of each output cell sum to 1, so the order gives the same logits to rounding, with 14 channels
    resized instead of 64."""

    def __init__(
        self, channels: int, classes: int, size: tuple[int, int], refine_size: tuple[int, int] | None = None
    ) -> None:
        super().__init__()
        self.size = tuple(size)
        self.refine_size = tuple(refine_size or size)
        hidden = max(channels // 2, classes)
        self.reduce = nn.Sequential(nn.Conv2d(channels, hidden, 3, padding=1), nn.ReLU(inplace=True))
        self.refine = nn.Sequential(nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True))
        self.classify = nn.Conv2d(hidden, classes, 1)

    def forward(self, feature_map: torch.Tensor) -> torch.Tensor:
        x = self.reduce(feature_map)
        if tuple(x.shape[2:]) != self.refine_size:
            x = nn.functional.interpolate(x, size=self.refine_size, mode="bilinear", align_corners=False)
        logits = self.classify(self.refine(x))
        if self.refine_size != self.size:  # after the 1x1 conv, the same: bilinear weights sum to 1
            logits = nn.functional.interpolate(logits, size=self.size, mode="bilinear", align_corners=False)
        return logits


class TCP(nn.Module):
    """Trajectory-guided control prediction. ``forward(image, speed, target_point, command)``."""

    def __init__(self, config: TCPConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or TCPConfig()
        self.map_size = feature_map_size(cfg.image_size, cfg.layer4_stride)
        positions = self.map_size[0] * self.map_size[1]
        feat, hidden, joint = cfg.feature_dim, cfg.head_hidden_dim, cfg.joint_hidden_dim
        self.perception = ResNetEncoder(
            cfg.resnet_depth, cfg.base_width, cfg.layer4_stride, cfg.image_embedding_dim
        )
        channels = self.perception.out_channels
        self.measurements = _mlp([cfg.state_dim, cfg.measurement_dim, cfg.measurement_dim])
        self.join_traj = _mlp([cfg.image_embedding_dim + cfg.measurement_dim, joint, joint, feat])
        self.join_ctrl = _mlp([channels + cfg.measurement_dim, joint, joint, feat])
        self.speed_branch = _head(cfg.image_embedding_dim, hidden, 1, cfg.dropout)
        self.value_branch_traj = _head(feat, hidden, 1, cfg.dropout)
        self.value_branch_ctrl = _head(feat, hidden, 1, cfg.dropout)
        self.policy_head = nn.Sequential(
            nn.Linear(feat, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.Dropout(cfg.dropout),
            nn.ReLU(inplace=True),
        )
        self.decoder_ctrl = nn.GRUCell(input_size=feat + 2 * cfg.action_dim, hidden_size=feat)
        self.output_ctrl = _mlp([feat, feat, feat])
        self.dist_alpha = nn.Sequential(nn.Linear(hidden, cfg.action_dim), nn.Softplus())
        self.dist_beta = nn.Sequential(nn.Linear(hidden, cfg.action_dim), nn.Softplus())
        self.decoder_traj = nn.GRUCell(input_size=4, hidden_size=feat)
        self.output_traj = nn.Linear(feat, 2)
        self.init_att = nn.Sequential(
            *_mlp([cfg.measurement_dim, cfg.attention_hidden_dim, positions], final_relu=False),
            nn.Softmax(dim=1),
        )
        self.wp_att = nn.Sequential(
            *_mlp([2 * feat, cfg.attention_hidden_dim, positions], final_relu=False), nn.Softmax(dim=1)
        )
        self.merge = _mlp([feat + channels, joint, feat], final_relu=False)
        self.semantic_head: nn.Module | None = None
        if cfg.semantic_classes:
            self.semantic_head = SemanticHead(
                channels, cfg.semantic_classes, cfg.semantic_size, cfg.semantic_refine_size
            )

    def state(self, speed: torch.Tensor, target_point: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        """The 9-d measurement vector: [speed / speed_scale, target x, target y, command one-hot]."""
        return torch.cat([speed.reshape(-1, 1) / self.config.speed_scale, target_point, command], dim=1)

    def _dist(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        policy = self.policy_head(feature)
        return self.dist_alpha(policy), self.dist_beta(policy)

    def _trajectory(
        self, j_traj: torch.Tensor, target_point: torch.Tensor
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The trajectory branch: a GRU over waypoints, the target point fed at every step. Returns the
        waypoints (B, pred_len, 2) and the hidden state of each step (the future attention reads them)."""
        h_traj, position = j_traj, j_traj.new_zeros(j_traj.shape[0], 2)
        waypoints, traj_hidden = [], []
        for _ in range(self.config.pred_len):
            h_traj = self.decoder_traj(torch.cat([position, target_point], dim=1), h_traj)
            position = position + self.output_traj(h_traj)
            waypoints.append(position)
            traj_hidden.append(h_traj)
        return torch.stack(waypoints, dim=1), traj_hidden

    def _future_control(
        self,
        j_ctrl: torch.Tensor,
        alpha: torch.Tensor,
        beta: torch.Tensor,
        traj_hidden: list[torch.Tensor],
        feature_map: torch.Tensor,
        future: bool,
    ) -> dict[str, torch.Tensor]:
        """The control branch's future steps, attention from the control and trajectory GRU hidden states:
        feature, alpha, beta, attention and weighted map per step, stacked on dim 1 (0 steps unless
        ``future``)."""
        batch = j_ctrl.shape[0]
        x, step_alpha, step_beta = j_ctrl, alpha, beta
        h_ctrl = j_ctrl.new_zeros(batch, self.config.feature_dim)
        future_out: dict[str, list[torch.Tensor]] = {
            "feature": [],
            "alpha": [],
            "beta": [],
            "attention": [],
            "weighted": [],
        }
        for t in range(self.config.pred_len if future else 0):
            h_ctrl = self.decoder_ctrl(torch.cat([x, step_alpha, step_beta], dim=1), h_ctrl)
            att_t = self.wp_att(torch.cat([h_ctrl, traj_hidden[t]], dim=1)).view(batch, 1, *self.map_size)
            weighted_t = feature_map * att_t
            merged = self.merge(torch.cat([h_ctrl, weighted_t.sum(dim=(2, 3))], dim=1))
            x = x + self.output_ctrl(merged)
            step_alpha, step_beta = self._dist(x)
            for key, value in zip(
                future_out, (x, step_alpha, step_beta, att_t[:, 0], weighted_t), strict=True
            ):
                future_out[key].append(value)
        if future:
            return {k: torch.stack(v, dim=1) for k, v in future_out.items()}
        steps = j_ctrl.new_zeros(batch, 0)
        return {
            "feature": steps[:, :, None].expand(batch, 0, self.config.feature_dim),
            "alpha": steps[:, :, None].expand(batch, 0, self.config.action_dim),
            "beta": steps[:, :, None].expand(batch, 0, self.config.action_dim),
            "attention": steps[:, :, None, None].expand(batch, 0, *self.map_size),
            "weighted": steps[:, :, None, None, None].expand(batch, 0, *feature_map.shape[1:]),
        }

    def forward(
        self,
        image: torch.Tensor,  # (B, 3, H, W) normalised
        speed: torch.Tensor,  # (B,) [m/s]
        target_point: torch.Tensor,  # (B, 2) [m] ego frame
        command: torch.Tensor,  # (B, num_commands) one-hot
        future: bool = True,
    ) -> TCPOutputs:
        """All outputs; ``future=False`` skips the control branch's future steps (training signal only: the
        agent acts on step 0), so ``future_*`` come back with 0 steps. Step-0 outputs are the same."""
        batch = image.shape[0]
        embedding, feature_map = self.perception(image)
        if tuple(feature_map.shape[2:]) != self.map_size:
            raise ValueError(
                f"image {tuple(image.shape[2:])} gives a {tuple(feature_map.shape[2:])} feature map; "
                f"this TCP was built for image_size={self.config.image_size} (map {self.map_size})"
            )
        m = self.measurements(self.state(speed, target_point, command))

        j_traj = self.join_traj(torch.cat([embedding, m], dim=1))
        waypoints, traj_hidden = self._trajectory(j_traj, target_point)

        # control branch, current step: attention from the measurements
        attention = self.init_att(m).view(batch, 1, *self.map_size)
        weighted_map = feature_map * attention
        j_ctrl = self.join_ctrl(torch.cat([weighted_map.sum(dim=(2, 3)), m], dim=1))
        alpha, beta = self._dist(j_ctrl)
        stack = self._future_control(j_ctrl, alpha, beta, traj_hidden, feature_map, future)
        return TCPOutputs(
            waypoints=waypoints,
            alpha=alpha,
            beta=beta,
            future_alpha=stack["alpha"],
            future_beta=stack["beta"],
            value_traj=self.value_branch_traj(j_traj).squeeze(1),
            value_ctrl=self.value_branch_ctrl(j_ctrl).squeeze(1),
            feature_traj=j_traj,
            feature_ctrl=j_ctrl,
            future_feature=stack["feature"],
            speed=self.speed_branch(embedding).squeeze(1),
            feature_map=feature_map,
            attention=attention[:, 0],
            future_attention=stack["attention"],
            weighted_map=weighted_map,
            future_weighted_maps=stack["weighted"],
            semantic=None if self.semantic_head is None or not future else self.semantic_head(feature_map),
        )
