"""Training of the TCP/DTCP students: a seeded, resumable loop with atomic top-k checkpoints."""

from dtcp_bench.models.checkpoint import CheckpointError, load_checkpoint
from dtcp_bench.train.loop import NonFiniteLossError, TrainConfig, TrainingError, split_episodes, train

__all__ = [
    "CheckpointError",
    "NonFiniteLossError",
    "TrainConfig",
    "TrainingError",
    "load_checkpoint",
    "split_episodes",
    "train",
]
