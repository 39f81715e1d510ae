"""The one config idiom (dtcp_bench.config): every config family refuses an unknown key and a wrong-typed
value with the file/key/expected/got message, and validation never changes a value it accepts."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from dtcp_bench.config import build
from dtcp_bench.data.collect import PerturbConfig
from dtcp_bench.errors import ConfigError
from dtcp_bench.experts.roach import train as roach_train
from dtcp_bench.experts.roach.env_wrapper import RoachEnvConfig
from dtcp_bench.experts.rule_based import RuleBasedConfig
from dtcp_bench.models.checkpoint import CheckpointError, model_config_from_dict
from dtcp_bench.models.config import LossWeights, TCPConfig
from dtcp_bench.policy.controllers import ControllerConfig
from dtcp_bench.study import get_profile
from dtcp_bench.train.loop import TrainConfig

MEM = "<in-memory>: "

# (family, how a user's values reach it, the exact message)
CONFIG_MISTAKES: list[tuple[str, Callable[[], Any], str]] = [
    (
        "rule-based expert: unknown key",
        lambda: RuleBasedConfig.from_kwargs(time_gapp=1.0),
        MEM + "key 'kwargs.time_gapp': expected a RuleBasedConfig field, got 'time_gapp'. "
        'Did you mean "time_gap"?',
    ),
    (
        "rule-based expert: wrong type",
        lambda: RuleBasedConfig.from_kwargs(time_gap="fast"),
        MEM + "key 'kwargs.time_gap': expected a number, got 'fast'.",
    ),
    (
        "controller: unknown key",
        lambda: ControllerConfig.from_dict({"turn_kpp": 1.0}, "kwargs.controller"),
        MEM + "key 'kwargs.controller.turn_kpp': expected a ControllerConfig field, got 'turn_kpp'. "
        'Did you mean "turn_kp"?',
    ),
    (
        "controller: wrong type",
        lambda: ControllerConfig.from_dict({"turn_window": 2.5}),
        MEM + "key 'controller.turn_window': expected an integer, got 2.5.",
    ),
    (
        "study profile override: unknown key",
        lambda: get_profile("smoke", {"epoch": 3}),
        MEM + "key 'epoch': expected a StudyProfile field, got 'epoch'. Did you mean \"epochs\"?",
    ),
    (
        "study profile override: wrong type",
        lambda: get_profile("smoke", {"lr": "fast"}),
        MEM + "key 'lr': expected a number, got 'fast'.",
    ),
    (
        "Roach env: unknown key",
        lambda: RoachEnvConfig.from_dict({"w_sped": 1.0}),
        MEM + "key 'env.w_sped': expected a RoachEnvConfig field, got 'w_sped'. Did you mean \"w_speed\"?",
    ),
    (
        "Roach env: a name not allowed",
        lambda: RoachEnvConfig.from_dict({"routes": "randm"}),
        MEM + "key 'env.routes': expected one of 'suite', 'random' or 'mixed', got 'randm'. "
        'Did you mean "random"?',
    ),
    (
        "Roach trainer: unknown nested key",
        lambda: roach_train.TrainConfig.from_dict({"ppo": {"n_step": 3}}),
        MEM + "key 'ppo.n_step': expected a PPOConfig field, got 'n_step'. Did you mean \"n_steps\"?",
    ),
    (
        "Roach trainer: wrong nested type",
        lambda: roach_train.TrainConfig.from_dict({"bc": {"learning_rate": "fast"}}),
        MEM + "key 'bc.learning_rate': expected a number, got 'fast'.",
    ),
    (
        "student trainer: unknown key",
        lambda: build(TrainConfig, {"lrr": 1e-3}, "--set"),
        MEM + "key '--set.lrr': expected a TrainConfig field, got 'lrr'. Did you mean \"lr\"?",
    ),
    (
        "student trainer: wrong type",
        lambda: build(TrainConfig, {"lr": "fast"}, "--set"),
        MEM + "key '--set.lr': expected a number, got 'fast'.",
    ),
    (
        "student trainer: wrong type inside a table",
        lambda: build(TrainConfig, {"reason_weights": {"passing": "x"}}, "--set"),
        MEM + "key '--set.reason_weights.passing': expected a number, got 'x'.",
    ),
    (
        "network: unknown key, nested in the trainer",
        lambda: build(TrainConfig, {"network": {"base_widht": 8}}, "--set"),
        MEM + "key '--set.network.base_widht': expected a TCPConfig field, got 'base_widht'. "
        'Did you mean "base_width"?',
    ),
    (
        "network: wrong type",
        lambda: build(TCPConfig, {"base_width": "8"}, "network"),
        MEM + "key 'network.base_width': expected an integer, got '8'.",
    ),
    (
        "loss weights: wrong type",
        lambda: build(LossWeights, {"speed": None}),
        MEM + "key 'speed': expected a number, got None.",
    ),
    (
        "perturbation: unknown key",
        lambda: build(PerturbConfig, {"rat": 1}, "--perturb"),
        MEM + "key '--perturb.rat': expected a PerturbConfig field, got 'rat'. Did you mean \"rate\"?",
    ),
    (
        "perturbation: wrong type",
        lambda: build(PerturbConfig, {"rate": True}, "--perturb"),
        MEM + "key '--perturb.rate': expected a number, got True.",
    ),
]


@pytest.mark.parametrize(("family", "make", "message"), CONFIG_MISTAKES, ids=[c[0] for c in CONFIG_MISTAKES])
def test_a_config_mistake_names_key_expected_and_got(
    family: str, make: Callable[[], Any], message: str
) -> None:
    with pytest.raises(ConfigError) as info:
        make()
    assert str(info.value) == message


def test_the_file_is_named_when_given() -> None:
    with pytest.raises(ConfigError) as info:
        build(ControllerConfig, {"turn_kp": "high"}, "kwargs.controller", file=Path("agents/tcp.toml"))
    assert (
        str(info.value) == "agents/tcp.toml: key 'kwargs.controller.turn_kp': expected a number, got 'high'."
    )
    assert info.value.file == "agents/tcp.toml" and info.value.key == "kwargs.controller.turn_kp"


@pytest.mark.parametrize(
    ("load", "message"),
    [
        (
            lambda: TrainConfig.from_dict({"lr": "fast"}, "run/last.pt"),
            "run/last.pt: refused checkpoint: train_config is invalid: key 'train_config.lr': expected a "
            "number, got 'fast'.",
        ),
        (
            lambda: TrainConfig.from_dict({"network": {"base_widht": 3}}, "run/last.pt"),
            "run/last.pt: refused checkpoint: train_config is invalid: key "
            "'train_config.network.base_widht': expected a TCPConfig field, got 'base_widht'. "
            'Did you mean "base_width"?',
        ),
        (
            lambda: model_config_from_dict({"dropout": "0.5"}, "run/last.pt"),
            "run/last.pt: refused checkpoint: model_config is invalid: key 'model_config.dropout': "
            "expected a number, got '0.5'.",
        ),
    ],
)
def test_a_recorded_config_that_does_not_fit_is_a_checkpoint_error(
    load: Callable[[], Any], message: str
) -> None:
    with pytest.raises(CheckpointError) as info:
        load()
    assert str(info.value) == message


def test_validation_records_values_as_given() -> None:
    """An int given for a float field stays an int (hashes and resume checks compare the JSON), a str path
    stays a str; nothing is coerced ("3" is not 3, a list is not a tuple)."""
    student = build(TrainConfig, {"data": "data/x", "lr": 1, "reason_weights": {"passing": 3}})
    assert json.dumps(dataclasses.asdict(student)["reason_weights"]) == '{"passing": 3}'
    assert student.lr == 1 and type(student.lr) is int and student.data == "data/x"
    assert type(ControllerConfig(creep_after=8).creep_after) is int
    assert type(RuleBasedConfig.from_kwargs(time_gap=2).time_gap) is float  # the expert's own rule: floats
    assert type(get_profile("smoke", {"lr": 1}).lr) is int
    with pytest.raises(ConfigError, match="expected an integer, got '3'"):
        build(TCPConfig, {"pred_len": "3"})
    with pytest.raises(ConfigError, match=r"expected a tuple, got \[64, 64\]"):
        build(TCPConfig, {"image_size": [64, 64]})


def test_configs_stay_dataclasses_and_frozen() -> None:
    config = TrainConfig()
    assert dataclasses.is_dataclass(config)
    assert dataclasses.replace(config, lr=1e-3).lr == 1e-3
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.lr = 1.0  # type: ignore[misc]
    assert TrainConfig.from_dict(config.to_dict()) == config
    roach = roach_train.TrainConfig(bc=roach_train.BCConfig())
    assert roach_train.TrainConfig.from_dict(json.loads(json.dumps(roach.to_dict()))) == roach
