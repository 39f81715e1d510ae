"""Named training recipes: TrainConfig values, the same for TCP and DTCP (DTCP only adds its loss).

- ``tcp``: TCP's own recipe (spec ``tcp_dtcp.md`` §2), the TrainConfig defaults: Adam at 1e-4, StepLR,
  batch 32, every frame, no extra loss. On this world's CPU budgets its students do not learn to use the
  camera.
- ``study``: what the study profiles train with, each part measured (README, *The training recipe*): a
  cosine schedule at 1e-3 with warm-up, batch 64, one frame in two, standstill frames rebalanced (the
  inertia failure), speed-input noise, mild photometric augmentation, rare events drawn more often (by the
  rule-based expert's reasons), the auxiliary semantic loss (the network gets a semantic head; the data
  needs ``collect --semantic``), TCP's own validation metric, bfloat16 autocast where the device computes
  it natively (``bf16 = "auto"``; float32 elsewhere). Data: collect with ``--perturb '{}' --semantic``
  (recovery data and the class map).
"""

from __future__ import annotations

from typing import Any

from dtcp_bench.errors import UnknownNameError

STUDY_RECIPE: dict[str, Any] = {
    "lr": 1e-3,
    "batch_size": 64,
    "schedule": "cosine",
    "warmup_steps": 300,
    "min_lr_factor": 0.05,
    "val_metric": "tcp",
    "val_fraction": 0.1,
    "frame_stride": 2,
    "standstill_weight": 0.15,
    "restart_weight": 4.0,
    "speed_input_noise": 0.5,
    "augment_prob": 0.2,
    "semantic_weight": 0.5,
    "reason_weights": {"passing": 3, "obstacle": 3, "pedestrian": 3, "cyclist": 2, "red": 2, "stop_sign": 2},
    "bf16": "auto",  # bfloat16 where the device has it natively (12x slower emulated on an AVX2 CPU)
}
# the auxiliary head (14 = len(SemanticClass)), its refine conv on the layer-4 map's 8x8 grid: 1.16x the
# training step of the first head (refine at 32x32) with the same open-loop metrics and DS (README)
STUDY_NETWORK: dict[str, Any] = {"semantic_classes": 14, "semantic_refine_size": (8, 8)}

RECIPES: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "tcp": ({}, {}),
    "study": (STUDY_RECIPE, STUDY_NETWORK),
}


def recipe(name: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(TrainConfig fields, TCPConfig fields) of a named recipe."""
    if name not in RECIPES:
        raise UnknownNameError("training recipe", name, RECIPES)
    train_fields, network_fields = RECIPES[name]
    return dict(train_fields), dict(network_fields)
