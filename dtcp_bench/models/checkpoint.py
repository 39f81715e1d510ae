"""Checkpoint files of a TCP/DTCP training run: written atomically (tmp + os.replace), read back strictly.

Here (not in ``train``) so that the student agent (``policy``) can load one without importing training.

A checkpoint carries everything needed to rebuild the network from the file alone: its weights, the
``TCPConfig`` it was built with, the train config, library versions, the epoch and the optimiser state.
"""

from __future__ import annotations

import io
import platform
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

import dtcp_bench
from dtcp_bench.config import build
from dtcp_bench.errors import ConfigError, DtcpBenchError
from dtcp_bench.fileio import atomic_write_bytes
from dtcp_bench.models.config import TCPConfig, model_config_values
from dtcp_bench.models.tcp import TCP
from dtcp_bench.provenance import cpu_model

CHECKPOINT_KEYS = frozenset(
    {
        "model",
        "model_config",
        "train_config",
        "versions",
        "epoch",
        "optimizer",
        "scheduler",
        "scaler",
        "state",
    }
)


class CheckpointError(DtcpBenchError):
    """A checkpoint file that cannot be read or does not fit the network it describes."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path}: refused checkpoint: {reason}")


def versions() -> dict[str, str]:
    """Library versions saved with every checkpoint."""
    return {
        "dtcp_bench": dtcp_bench.__version__,
        "torch": str(torch.__version__),
        "numpy": str(np.__version__),
        "python": platform.python_version(),
        "cpu": cpu_model(),  # informational: the same seed trains the same weights on one CPU only
    }


def model_config_to_dict(config: TCPConfig) -> dict[str, Any]:
    return asdict(config)


def model_config_from_dict(data: dict[str, Any], path: str | Path) -> TCPConfig:
    """The checkpoint's ``model_config`` as a TCPConfig; an unknown key or a wrong value is a
    CheckpointError naming the file and the key."""
    try:
        return build(TCPConfig, model_config_values(data), "model_config")
    except ConfigError as exc:
        raise CheckpointError(path, f"model_config is invalid: {exc.detail}") from None


def save_atomic(payload: dict[str, Any], path: Path) -> None:
    """``torch.save`` into memory, then one atomic, fsynced write: a kill never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(path, buffer.getvalue(), fsync=True)


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint's dict, loaded with ``weights_only=True``; refuses a file missing required keys."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt or foreign file
        raise CheckpointError(path, f"cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict):
        raise CheckpointError(path, f"expected a dict, got {type(payload).__name__}")
    missing = sorted(CHECKPOINT_KEYS - set(payload))
    if missing:
        raise CheckpointError(path, f"missing keys {missing}")
    return payload


def load_state_strict(model: torch.nn.Module, state: dict[str, Any], path: str | Path) -> None:
    """``load_state_dict(strict=True)``; a missing, unexpected or misshapen key names the file."""
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(path, f"weights do not fit the network: {exc}") from None


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[TCP, dict[str, Any]]:
    """Rebuild the network from the checkpoint's own config, load its weights strictly, onto ``device``.

    Returns the network (in eval mode) and the checkpoint's dict (train config, versions, epoch, ...).
    """
    payload = read_checkpoint(path, map_location=device)
    model = TCP(model_config_from_dict(payload["model_config"], path))
    load_state_strict(model, payload["model"], path)
    return model.to(device).eval(), payload
