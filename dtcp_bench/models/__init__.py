"""TCP and DTCP policies: the ResNet image encoder, the two-branch TCP network and its losses.

DTCP is TCP plus one loss term (the feature diversity loss), chosen by ``LossWeights.for_model("dtcp")``.
"""

from dtcp_bench.models.config import (
    DTCP_DIVERSITY_WEIGHT,
    MODEL_KINDS,
    SPEED_SCALE,
    LossWeights,
    ModelKind,
    TCPConfig,
)
from dtcp_bench.models.losses import compute_losses, feature_diversity_loss, feature_diversity_loss_torch
from dtcp_bench.models.resnet import ResNetEncoder, feature_map_size
from dtcp_bench.models.tcp import TCP, TCPOutputs

__all__ = [
    "DTCP_DIVERSITY_WEIGHT",
    "MODEL_KINDS",
    "SPEED_SCALE",
    "TCP",
    "LossWeights",
    "ModelKind",
    "ResNetEncoder",
    "TCPConfig",
    "TCPOutputs",
    "compute_losses",
    "feature_diversity_loss",
    "feature_diversity_loss_torch",
    "feature_map_size",
]
