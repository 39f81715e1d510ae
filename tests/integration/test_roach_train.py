"""Roach training end to end on the smoke suite: a tiny PPO run learns, checkpoints resume, the CLI parses."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")


def _mean_return(model, config, seeds=(11, 12), max_steps=300) -> float:
    from dtcp_bench.experts.roach.env_wrapper import RoachEnv

    env = RoachEnv(config, seed=0)
    returns = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        total = 0.0
        for _ in range(max_steps):
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += reward
            if terminated or truncated:
                break
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def _cloned_parent(out):
    """A tiny behaviour-cloned policy on the smoke suite (0 PPO steps): the start of a fine-tuning test."""
    from dtcp_bench.experts.roach.env_wrapper import RoachEnvConfig
    from dtcp_bench.experts.roach.train import BCConfig, TrainConfig, train_expert

    config = TrainConfig(
        out=str(out),
        total_timesteps=0,
        progress_bar=False,
        env=RoachEnvConfig(suite="smoke"),
        bc=BCConfig(steps=60, epochs=1, batch_size=32),
    )
    return train_expert(config)


@pytest.mark.slow
def test_tiny_seeded_ppo_run_raises_mean_return() -> None:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from dtcp_bench.experts.roach.distributions import BetaActorCriticPolicy
    from dtcp_bench.experts.roach.env_wrapper import RoachEnv, RoachEnvConfig
    from dtcp_bench.experts.roach.train import policy_kwargs

    torch.set_num_threads(1)
    config = RoachEnvConfig(suite="smoke", desired_speed="limit", blocked_seconds=10.0)
    env = RoachEnv(config, seed=7)
    model = PPO(
        BetaActorCriticPolicy,
        DummyVecEnv([lambda: env]),
        n_steps=512,
        batch_size=128,
        n_epochs=4,
        learning_rate=3e-4,
        gamma=0.95,
        policy_kwargs=policy_kwargs(),
        seed=0,
        device="cpu",
    )
    before = _mean_return(model, config)
    model.learn(4096)
    after = _mean_return(model, config)
    assert after > before + 1.0, (before, after)


@pytest.mark.slow
def test_train_expert_checkpoints_and_resumes(tmp_path) -> None:
    from dtcp_bench.experts.roach.agent import RoachAgent
    from dtcp_bench.experts.roach.env_wrapper import RoachEnvConfig
    from dtcp_bench.experts.roach.train import (
        BCConfig,
        PPOConfig,
        TrainConfig,
        TrainingError,
        latest_checkpoint,
        train_expert,
    )

    config = TrainConfig(
        out=str(tmp_path / "run"),
        total_timesteps=256,
        checkpoint_every=128,
        progress_bar=False,
        env=RoachEnvConfig(suite="smoke"),
        ppo=PPOConfig(n_steps=128, batch_size=64, n_epochs=1),
        bc=BCConfig(steps=100, epochs=1, batch_size=64, dagger_rounds=1, dagger_steps=50),
    )
    final = train_expert(config)
    assert final.name == "roach_expert.zip" and final.with_suffix(".toml").is_file()
    latest = latest_checkpoint(config.out)
    assert latest is not None and latest.name == "ckpt_000000256.zip"
    assert not list((tmp_path / "run" / "checkpoints").glob(".*tmp*"))  # atomic writes leave no temporaries
    agent = RoachAgent(final)
    assert agent.meta["num_timesteps"] == 256
    assert agent.meta["bc"]["bc_samples"] == 150 and agent.meta["bc"]["bc_dagger_rounds"] == 1  # 100 + 50
    assert (tmp_path / "run" / "checkpoints" / "ckpt_000000000.zip").is_file()  # the warm start, kept

    longer = TrainConfig(**{**config.__dict__, "total_timesteps": 384})
    resumed = train_expert(longer, resume=True)
    assert RoachAgent(resumed).meta["num_timesteps"] == 384

    changed = TrainConfig(**{**config.__dict__, "seed": 1})
    with pytest.raises(TrainingError, match="different config"):
        train_expert(changed, resume=True)


def test_cli_help() -> None:
    from typer.testing import CliRunner

    from dtcp_bench.expert_cli import app

    runner = CliRunner()
    for command in ("train", "qualify"):
        result = runner.invoke(app, [command, "--help"])
        assert result.exit_code == 0, result.output
        assert "--" in result.output


def test_train_cli_takes_out_from_the_config_unless_given(tmp_path, monkeypatch) -> None:
    import json

    from typer.testing import CliRunner

    from dtcp_bench.expert_cli import app
    from dtcp_bench.experts.roach import train as roach_train

    seen: list[str] = []
    monkeypatch.setattr(roach_train, "train_expert", lambda cfg, resume=False: seen.append(cfg.out) or "x")
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"out": "runs/from_config", "seed": 5}))
    runner = CliRunner()
    assert runner.invoke(app, ["train", "--config", str(config)]).exit_code == 0
    assert runner.invoke(app, ["train", "--config", str(config), "--out", "runs/given"]).exit_code == 0
    assert runner.invoke(app, ["train", "--total-timesteps", "0"]).exit_code == 0
    assert seen == ["runs/from_config", "runs/given", "runs/roach"]


@pytest.mark.slow
def test_an_interrupted_warm_start_resumes_to_the_uninterrupted_weights(tmp_path, monkeypatch) -> None:
    import torch

    from dtcp_bench.experts.roach import train as roach_train
    from dtcp_bench.experts.roach.env_wrapper import RoachEnvConfig

    def config(name: str):
        return roach_train.TrainConfig(
            out=str(tmp_path / name),
            total_timesteps=0,
            progress_bar=False,
            env=RoachEnvConfig(suite="smoke"),
            bc=roach_train.BCConfig(steps=60, epochs=1, batch_size=32, dagger_rounds=2, dagger_steps=30),
        )

    whole = roach_train.train_expert(config("whole"))

    real = roach_train.collect_demonstrations
    calls = []

    def dies_in_round_two(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:  # fit 0 and DAgger round 1 are done and saved
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(roach_train, "collect_demonstrations", dies_in_round_two)
    with pytest.raises(KeyboardInterrupt):
        roach_train.train_expert(config("cut"))
    state = (tmp_path / "cut" / "bc" / "state.json").read_text()
    assert '"fits": 2' in state and '"rows": 90' in state
    monkeypatch.setattr(roach_train, "collect_demonstrations", real)
    resumed = roach_train.train_expert(config("cut"), resume=True)

    from dtcp_bench.experts.roach.agent import load_policy

    a, meta_a = load_policy(whole)
    b, meta_b = load_policy(resumed)
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), name
    assert meta_a["bc"] == meta_b["bc"] and meta_b["bc"]["bc_samples"] == 120
    assert not list((tmp_path / "cut" / "bc").glob("*.npy"))  # demonstrations deleted once checkpointed
    assert (tmp_path / "cut" / "bc" / "state.json").is_file()


@pytest.mark.slow
def test_dagger_rounds_continue_from_a_trained_policy_and_record_it(tmp_path) -> None:
    import hashlib

    from dtcp_bench.errors import ConfigError
    from dtcp_bench.experts.roach.agent import load_policy
    from dtcp_bench.experts.roach.env_wrapper import RoachEnvConfig
    from dtcp_bench.experts.roach.train import BCConfig, TrainConfig, train_expert

    base = TrainConfig(
        out=str(tmp_path / "parent"),
        total_timesteps=0,
        progress_bar=False,
        env=RoachEnvConfig(suite="smoke"),
        bc=BCConfig(steps=60, epochs=1, batch_size=32),
    )
    parent = train_expert(base)
    more = TrainConfig(
        **{
            **base.__dict__,
            "out": str(tmp_path / "child"),
            "init_policy": str(parent),
            "bc": BCConfig(steps=0, epochs=1, batch_size=32, dagger_rounds=1, dagger_steps=40),
        }
    )
    child = train_expert(more)
    _, meta = load_policy(child)
    assert meta["bc"]["bc_samples"] == 40  # the DAgger round alone: no second cloning of the expert
    assert meta["parent"]["sha256"] == hashlib.sha256(parent.read_bytes()).hexdigest()
    assert meta["parent"]["bc"]["bc_samples"] == 60 and meta["parent"]["config"]["out"] == base.out

    with pytest.raises(ConfigError, match=r"bc\.steps"):
        train_expert(TrainConfig(**{**more.__dict__, "init_policy": None}))


@pytest.mark.slow
def test_value_warmup_trains_only_the_critic_then_everything(tmp_path) -> None:
    import torch

    from dtcp_bench.errors import ConfigError
    from dtcp_bench.experts.roach.agent import load_policy
    from dtcp_bench.experts.roach.env_wrapper import RoachEnvConfig
    from dtcp_bench.experts.roach.train import (
        VALUE_PARAMETERS,
        PPOConfig,
        TrainConfig,
        train_expert,
    )

    parent = _cloned_parent(tmp_path / "parent")

    def fine_tune(name: str, total: int) -> dict[str, torch.Tensor]:
        child = train_expert(
            TrainConfig(
                out=str(tmp_path / name),
                total_timesteps=total,
                checkpoint_every=10_000,
                progress_bar=False,
                init_policy=str(parent),
                env=RoachEnvConfig(suite="smoke"),
                ppo=PPOConfig(
                    n_steps=64, batch_size=32, n_epochs=1, learning_rate=1e-3, value_warmup_steps=64
                ),
            )
        )
        return load_policy(child)[0].state_dict()

    before = load_policy(parent)[0].state_dict()
    warm = fine_tune("warm", 64)  # one update, inside the warm-up
    after = fine_tune("after", 128)  # a second update, past it
    moved = {k for k in before if not torch.equal(before[k], warm[k])}
    assert moved and all(k.startswith(VALUE_PARAMETERS) for k in moved), sorted(moved)
    assert not torch.equal(before["action_net.weight"], after["action_net.weight"])
    assert not torch.equal(
        before["features_extractor.join.0.weight"], after["features_extractor.join.0.weight"]
    )
    with pytest.raises(ConfigError, match="value_warmup_steps"):
        train_expert(TrainConfig(out=str(tmp_path / "bad"), ppo=PPOConfig(value_warmup_steps=-1)))


@pytest.mark.slow
def test_the_curve_drives_the_parent_and_each_checkpoint_and_plots_them(tmp_path) -> None:
    import shutil

    import pandas as pd
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from typer.testing import CliRunner

    from dtcp_bench.evaluate.expert_curve import read_training_scalars
    from dtcp_bench.expert_cli import app
    from dtcp_bench.experts.roach.env_wrapper import RoachEnvConfig
    from dtcp_bench.experts.roach.train import (
        PPOConfig,
        TrainConfig,
        TrainingError,
        curve_points,
        train_expert,
    )

    parent = _cloned_parent(tmp_path / "parent")
    parent_spec = parent.with_suffix(".toml").read_bytes()
    run = tmp_path / "ppo"
    train_expert(
        TrainConfig(
            out=str(run),
            total_timesteps=128,
            checkpoint_every=64,
            progress_bar=False,
            init_policy=str(parent),
            env=RoachEnvConfig(suite="smoke"),
            ppo=PPOConfig(n_steps=64, batch_size=32, n_epochs=1),
        )
    )
    # checkpoints fall between updates: at the second rollout's start (64) and at the end (128), which
    # holds the final policy's weights, so the final is not a point of its own
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "ckpt_000000064.zip",
        "ckpt_000000128.zip",
    ]
    args = ["curve", str(run), "--suite", "smoke", "--max-routes", "1", "--every", "2", "--no-progress"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    table = pd.read_csv(run / "curve" / "smoke.csv")
    assert table["point"].tolist() == ["parent", "ckpt_000000128"]  # every 2nd checkpoint, the last kept
    assert table["ppo_steps"].tolist() == [0, 128]
    assert table["route_runs"].tolist() == [1, 1] and table["ds"].between(0, 100).all()
    assert (run / "curve" / "smoke.png").stat().st_size > 10_000
    assert parent.with_suffix(".toml").read_bytes() == parent_spec  # specs go to RUN/curve/specs only
    assert not list((run / "checkpoints").glob("*.toml"))
    scalars = read_training_scalars(run / "tb")
    assert {"time/fps", "train/value_loss"} <= set(scalars["tag"])  # (128 steps end no episode)
    events = EventAccumulator(str(run / "tb" / "curve_smoke"))
    events.Reload()
    assert [e.step for e in events.Scalars("curve/smoke_ds")] == [0, 128]
    assert [round(e.value, 4) for e in events.Scalars("curve/smoke_ds")] == table["ds"].round(4).tolist()

    records = sorted((run / "curve" / "smoke").glob("*/records.jsonl"))
    stamps = [(p.stat().st_mtime_ns, p.stat().st_size) for p in records]
    again = CliRunner().invoke(app, args)  # resumable: nothing is driven twice
    assert again.exit_code == 0, again.output
    assert [(p.stat().st_mtime_ns, p.stat().st_size) for p in records] == stamps
    assert pd.read_csv(run / "curve" / "smoke.csv").equals(table)

    moved = tmp_path / "moved"  # specs name their checkpoints relative to themselves: a moved run resumes
    shutil.move(run, moved)
    assert CliRunner().invoke(app, [*args[:1], str(moved), *args[2:]]).exit_code == 0

    # a run with its own step-0 checkpoint and a final that is not its last checkpoint
    other = tmp_path / "other"
    (other / "checkpoints").mkdir(parents=True)
    shutil.copy(parent, other / "checkpoints" / "ckpt_000000000.zip")
    for steps in (64, 128):
        shutil.copy(moved / "checkpoints" / f"ckpt_{steps:09d}.zip", other / "checkpoints")
    shutil.copy(moved / "checkpoints" / "ckpt_000000064.zip", other / "roach_expert.zip")
    points = [(name, steps) for name, steps, _ in curve_points(other, every=2)]
    assert points == [("ckpt_000000000", 0), ("roach_expert_64", 64), ("ckpt_000000128", 128)]

    with parent.open("ab") as f:  # the parent's bytes changed since the run started from it: refused
        f.write(b"\0")
    with pytest.raises(TrainingError, match="has changed"):
        curve_points(moved)


@pytest.mark.slow
def test_the_exploration_loss_trains_and_resumes(tmp_path) -> None:
    from dtcp_bench.evaluate.expert_curve import read_training_scalars
    from dtcp_bench.experts.roach.env_wrapper import RoachEnvConfig
    from dtcp_bench.experts.roach.exploration import RoachPPO
    from dtcp_bench.experts.roach.train import PPOConfig, TrainConfig, _algorithm, train_expert

    config = TrainConfig(
        out=str(tmp_path / "run"),
        total_timesteps=192,
        checkpoint_every=64,
        progress_bar=False,
        # 5 cm off the route ends an episode: the untrained policy's episodes end in failures to label
        env=RoachEnvConfig(suite="smoke", max_lateral_deviation=0.05),
        ppo=PPOConfig(n_steps=64, batch_size=32, n_epochs=1, exploration_coef=0.05),
    )
    assert _algorithm(config) is RoachPPO
    train_expert(config)
    resumed = train_expert(TrainConfig(**{**config.__dict__, "total_timesteps": 320}), resume=True)
    assert resumed.is_file()
    scalars = read_training_scalars(tmp_path / "run" / "tb")
    kl = scalars[scalars["tag"] == "train/exploration_kl"]["value"]
    share = scalars[scalars["tag"] == "roach/exploration_share"]["value"]
    assert len(kl) >= 2 and (kl >= 0).all()
    assert share.max() > 0 and kl.max() > 0  # some failure was labelled and pulled on
