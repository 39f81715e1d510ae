"""The machine a benchmark ran on, printed and saved beside its figures: the CPU, its core count and whether
it computes bfloat16 natively (the study recipe's ``bf16 = "auto"``). Figures from machines that differ here
are not comparable; a benchmark's ratios against its own baseline, measured in the same run, are."""

from __future__ import annotations

from typing import Any

import torch


def describe() -> dict[str, Any]:
    from dtcp_bench.provenance import machine
    from dtcp_bench.train.loop import native_bf16

    return {
        **machine(),
        "torch": torch.__version__,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "native_bf16": native_bf16(torch.device("cpu")),
    }


def line() -> str:
    m = describe()
    bf16 = "native bfloat16" if m["native_bf16"] else "no native bfloat16 (emulated: slow)"
    return f"machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']} {m['torch_cpu_capability']}, {bf16}"
