"""Configs of the TCP network and of its loss: every size and weight named, with its unit or meaning.

Defaults follow TCP (spec ``tcp_dtcp.md`` §1-§2) except the image encoder, which is narrow (base width 16)
and keeps an 8×8 map at 128×128 so it trains on a CPU.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Literal, get_args

from dtcp_bench.config import CONFIG, Real, pydantic_dataclass
from dtcp_bench.errors import ConfigError, UnknownNameError

ModelKind = Literal["tcp", "dtcp"]
MODEL_KINDS: tuple[str, ...] = get_args(ModelKind)

SPEED_SCALE = 12.0  # [m/s] TCP feeds and regresses speed / 12
DTCP_DIVERSITY_WEIGHT = 5e-5  # λ_div of DTCP (its config.py div_weight, paper supplementary sweep best)


@pydantic_dataclass(frozen=True, config=CONFIG)
class TCPConfig:
    """Sizes of the TCP network. The MLP sizes are TCP's; the image encoder defaults are CPU-sized."""

    image_size: tuple[int, int] = (128, 128)  # (H, W) [pixels] of the input image
    resnet_depth: int = 18  # 10, 18 or 34 (TCP uses 34): BasicBlock ResNet, torchvision layout
    base_width: int = 16  # channels of conv1/layer1 (torchvision: 64); layer4 has 8× this
    layer4_stride: int = 1  # 2 is torchvision; 1 keeps 128×128 → 8×8 (instead of 4×4) map positions
    image_embedding_dim: int = 1000  # output of the encoder's fc head (torchvision's ImageNet classes)
    num_commands: int = 6  # one-hot command (LEFT, RIGHT, STRAIGHT, LANEFOLLOW, CHANGELANE L/R)
    measurement_dim: int = 128  # measurement encoder output (9-d state → 128 → 128)
    joint_hidden_dim: int = 512  # hidden width of join_traj / join_ctrl / merge MLPs
    feature_dim: int = 256  # j_traj / j_ctrl / GRU hidden; must equal the expert (Roach) latent size
    attention_hidden_dim: int = 256  # hidden width of init_att / wp_att
    head_hidden_dim: int = 256  # hidden width of the policy, value and speed heads
    pred_len: int = 4  # future steps: waypoints at +0.5..+2.0 s, and future control steps
    action_dim: int = 2  # Beta-distributed actions (acc, steer), each on [0, 1] → 2a − 1
    dropout: Real = 0.5  # TCP's Dropout2d(0.5) on vectors, i.e. element-wise dropout
    speed_scale: Real = SPEED_SCALE  # [m/s] state speed = speed / speed_scale; speed head predicts it
    # auxiliary semantic head (not in TCP): a small decoder from the layer-4 map to the camera's semantic
    # classes at semantic_size, trained with the camera's exact class map; 0 classes: no head
    semantic_classes: int = 0  # [-] e.g. 14 = len(SemanticClass)
    semantic_size: tuple[int, int] = (32, 32)  # (H, W) [cells] of the predicted map (image_size / 4)
    # (H, W) [cells] the head's 3x3 refine conv runs at before the bilinear upsampling to semantic_size; None:
    # at semantic_size (the first head: its refine conv at 32x32 cost 5.6 GFLOP per batch of 64, more than
    # half the rest of the network's 9.9). The layer-4 map's size (8, 8) makes it ~1 GFLOP
    semantic_refine_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.resnet_depth not in (10, 18, 34):
            raise ConfigError(None, "resnet_depth", "10, 18 or 34", self.resnet_depth)
        if self.layer4_stride not in (1, 2):
            raise ConfigError(None, "layer4_stride", "1 or 2", self.layer4_stride)
        for name in ("base_width", "measurement_dim", "feature_dim", "pred_len", "image_embedding_dim"):
            if getattr(self, name) < 1:
                raise ConfigError(None, name, "a positive integer", getattr(self, name))
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(None, "dropout", "a probability in [0, 1)", self.dropout)
        if self.semantic_classes < 0:
            raise ConfigError(None, "semantic_classes", "0 (no head) or more", self.semantic_classes)
        if self.semantic_classes and any(
            i % s for i, s in zip(self.image_size, self.semantic_size, strict=True)
        ):
            raise ConfigError(
                None, "semantic_size", f"a divisor of image_size {self.image_size}", self.semantic_size
            )
        refine = self.semantic_refine_size
        if refine is not None and not all(
            1 <= r <= s for r, s in zip(refine, self.semantic_size, strict=True)
        ):
            raise ConfigError(
                None,
                "semantic_refine_size",
                f"None or (H, W) within semantic_size {self.semantic_size}",
                refine,
            )

    @property
    def state_dim(self) -> int:
        """Measurement vector: speed/12 (1), target point x, y [m] (2), command one-hot."""
        return 1 + 2 + self.num_commands


SIZE_FIELDS = ("image_size", "semantic_size", "semantic_refine_size")  # tuples here, lists in JSON


def model_config_values(data: dict[str, Any]) -> dict[str, Any]:
    """TCPConfig values read from JSON or TOML (a checkpoint's ``model_config``, a profile's ``network``,
    ``--set network``): a copy with the size lists made tuples again."""
    return {k: tuple(v) if k in SIZE_FIELDS and isinstance(v, list) else v for k, v in data.items()}


@pydantic_dataclass(frozen=True, config=CONFIG)
class LossWeights:
    """Weights of the named loss terms (TCP's train.py/config.py); ``diversity`` > 0 makes it DTCP."""

    waypoints: Real = 1.0  # L1 of the 4 waypoints [m]
    action: Real = 1.0  # KL(expert Beta ‖ predicted Beta), current step
    future_action: Real = 1.0  # same, mean over the future steps
    feature: Real = 0.05  # MSE of j_traj and j_ctrl to the expert latent (TCP features_weight)
    future_feature: Real = 0.05  # MSE of the future control features to the future expert latents
    value: Real = 0.001  # MSE of both value heads to the expert value (TCP value_weight)
    speed: Real = 0.05  # L1 of the speed head to speed / 12 (TCP speed_weight)
    semantic: Real = 0.0  # cross-entropy of the auxiliary semantic head (not in TCP; needs semantic_classes)
    diversity: Real = 0.0  # λ_div on the attention-weighted maps: current + mean of future (DTCP 5e-5)

    @classmethod
    def for_model(cls, model: str) -> LossWeights:
        """TCP's weights; for ``"dtcp"`` the same plus the diversity loss at λ_div = 5e-5."""
        if model not in MODEL_KINDS:
            raise UnknownNameError("model", model, MODEL_KINDS)
        return cls() if model == "tcp" else replace(cls(), diversity=DTCP_DIVERSITY_WEIGHT)
