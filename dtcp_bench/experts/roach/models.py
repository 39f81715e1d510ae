"""Roach's shared trunk (protocol.md §3.4): a CNN over the BEV masks and an MLP over the 6-d measurements,
joined into the 256-d feature vector that the policy and value heads read (and that TCP distils).

The CNN is Roach's (Conv 8-16-32-64-128-256, kernels 5-5-5-3-3-3, strides 2-2-2-2-2-1, ReLU), truncated to
the layers a smaller BEV allows: a layer is kept only while its input is at least its kernel wide. At
Roach's 192 px all six are used (flatten 1024); at the env's default 64 px the first four (flatten 256).
"""

from __future__ import annotations

import gymnasium as gym
import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

CONV_CHANNELS = (8, 16, 32, 64, 128, 256)
CONV_KERNELS = (5, 5, 5, 3, 3, 3)
CONV_STRIDES = (2, 2, 2, 2, 2, 1)
STATE_HIDDEN = 256  # state MLP width
JOIN_HIDDEN = 512  # first FC after the concatenation
FEATURE_DIM = 256  # the shared feature vector
MASK_SCALE = 255.0  # BEV masks are uint8 {0, 255}; the CNN sees masks / 255


def conv_layers(in_channels: int, size: int) -> tuple[nn.Sequential, int]:
    """Roach's CNN truncated to what ``size`` px allows; returns it and its flattened output width."""
    layers: list[nn.Module] = []
    c, s = in_channels, size
    for out, k, stride in zip(CONV_CHANNELS, CONV_KERNELS, CONV_STRIDES, strict=True):
        if s < k:
            break
        layers += [nn.Conv2d(c, out, kernel_size=k, stride=stride), nn.ReLU()]
        c, s = out, (s - k) // stride + 1
    if not layers:
        raise ValueError(f"a BEV of {size} px is too small for Roach's CNN (needs >= {CONV_KERNELS[0]} px)")
    layers.append(nn.Flatten())
    return nn.Sequential(*layers), c * s * s


class RoachFeaturesExtractor(BaseFeaturesExtractor):
    """Dict(bev (C, H, W) uint8, measurements (6,) float32) → (B, 256) features (see the module docstring)."""

    def __init__(self, observation_space: gym.spaces.Dict, features_dim: int = FEATURE_DIM) -> None:
        super().__init__(observation_space, features_dim)
        bev_space = observation_space["bev"]
        state_space = observation_space["measurements"]
        assert bev_space.shape is not None and state_space.shape is not None
        channels, height, width = bev_space.shape
        if height != width:
            raise ValueError(f"Roach's CNN expects a square BEV, got {height}x{width}")
        self.cnn, flat = conv_layers(channels, height)
        self.state_mlp = nn.Sequential(
            nn.Linear(state_space.shape[0], STATE_HIDDEN),
            nn.ReLU(),
            nn.Linear(STATE_HIDDEN, STATE_HIDDEN),
            nn.ReLU(),
        )
        self.join = nn.Sequential(
            nn.Linear(flat + STATE_HIDDEN, JOIN_HIDDEN),
            nn.ReLU(),
            nn.Linear(JOIN_HIDDEN, features_dim),
            nn.ReLU(),
        )

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:  # type: ignore[override]
        bev = observations["bev"].float() / MASK_SCALE
        return self.join(th.cat([self.cnn(bev), self.state_mlp(observations["measurements"])], dim=1))
