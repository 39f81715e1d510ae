"""``dtcp-bench expert ...``: train and qualify the Roach expert. Each command parses options and calls one
function (:func:`~dtcp_bench.experts.roach.train.train_expert`,
:func:`~dtcp_bench.evaluate.qualify.qualify`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from dtcp_bench.errors import DtcpBenchError

app = typer.Typer(
    help="The Roach-style RL expert: train it, qualify it.", no_args_is_help=True, add_completion=False
)


@app.command()
def train(
    out: Path | None = typer.Option(
        None,
        help="Output folder (checkpoints/, tb/, roach_expert.zip); default: the config's, else runs/roach.",
    ),
    total_timesteps: int = typer.Option(200_000, help="Env steps in total (a resumed run continues to it)."),
    seed: int = typer.Option(2021, help="Seed of PPO and of the episode generators (env i: seed·1000 + i)."),
    n_envs: int = typer.Option(1, help="Envs in one DummyVecEnv. For the second core, start a second run."),
    suite: str = typer.Option("train", help="Route suite the episodes are drawn from."),
    random_routes: bool = typer.Option(
        False, help="Random routes in the training towns instead of the suite."
    ),
    checkpoint_every: int = typer.Option(20_000, help="Env steps between checkpoints."),
    n_steps: int = typer.Option(1024, help="PPO rollout length per env per update."),
    learning_rate: float = typer.Option(1e-4, help="Adam learning rate."),
    bc_steps: int = typer.Option(0, help="Behaviour-cloning warm start: rule-based expert steps (0: off)."),
    bc_epochs: int = typer.Option(8, help="Behaviour-cloning epochs over the demonstrations."),
    dagger_rounds: int = typer.Option(0, help="DAgger rounds after the first cloning fit (0: plain BC)."),
    dagger_steps: int = typer.Option(5000, help="Env steps driven by the policy per DAgger round."),
    init_policy: Path | None = typer.Option(
        None, help="Start from this trained checkpoint's policy (e.g. more DAgger rounds, --bc-steps 0)."
    ),
    config: Path | None = typer.Option(
        None, help="A JSON TrainConfig (overrides every option above but an explicit --out)."
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue from the newest checkpoint in --out."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
) -> None:
    """Train a Roach expert with PPO (Beta policy) on BEV + measurements; writes roach_expert.zip/.toml."""
    from dtcp_bench.experts.roach.env_wrapper import RoachEnvConfig
    from dtcp_bench.experts.roach.train import BCConfig, PPOConfig, TrainConfig, train_expert

    try:
        if config is not None:
            raw = json.loads(config.read_text())
            cfg = TrainConfig.from_dict(raw if out is None else {**raw, "out": str(out)})
        else:
            cfg = TrainConfig(
                out=str(out) if out is not None else TrainConfig().out,
                seed=seed,
                total_timesteps=total_timesteps,
                n_envs=n_envs,
                checkpoint_every=checkpoint_every,
                progress_bar=progress,
                env=RoachEnvConfig(suite=suite, routes="random" if random_routes else "suite"),
                ppo=PPOConfig(n_steps=n_steps, learning_rate=learning_rate),
                init_policy=str(init_policy) if init_policy is not None else None,
                bc=(
                    BCConfig(
                        steps=bc_steps,
                        epochs=bc_epochs,
                        dagger_rounds=dagger_rounds,
                        dagger_steps=dagger_steps,
                    )
                    if bc_steps > 0 or (init_policy is not None and dagger_rounds > 0)
                    else None
                ),
            )
        path = train_expert(cfg, resume=resume)
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(str(path))


@app.command("qualify")
def qualify_cmd(
    agent: Path = typer.Argument(..., help="Agent spec of the expert (e.g. runs/roach/roach_expert.toml)."),
    suite: str = typer.Option("routes/train.toml", help="Suite name or path."),
    seeds: str = typer.Option("0", help="Evaluation seeds: '0', '0,1,2' or '0-4'."),
    threshold_ds: float = typer.Option(80.0, help="Global driving score needed to qualify."),
    workers: int = typer.Option(1, help="Evaluation worker processes."),
    max_routes: int | None = typer.Option(None, help="Only the first N routes of the suite (quick checks)."),
    heldout_suite: str = typer.Option(
        "select", help="The held-out gate: a suite in towns the expert never trained in ('none': no gate)."
    ),
    heldout_threshold_ds: float = typer.Option(80.0, help="Global driving score needed on the gate."),
    out: Path | None = typer.Option(
        None, help="Evaluation results folder (default: next to the checkpoint)."
    ),
) -> None:
    """Evaluate the expert on the suite and the held-out gate; refuse it (exit code 1) below either
    driving-score threshold."""
    from dtcp_bench.evaluate.qualify import qualify
    from dtcp_bench.rollout.seeds import parse_seeds

    try:
        ready, verdict = qualify(
            agent,
            suite,
            parse_seeds(seeds),
            threshold_ds,
            out_dir=out,
            workers=workers,
            max_routes=max_routes,
            heldout_suite=None if heldout_suite.lower() == "none" else heldout_suite,
            heldout_threshold_ds=heldout_threshold_ds,
        )
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(verdict["message"])
    if not ready:
        raise typer.Exit(1)


@app.command("curve")
def curve_cmd(
    run: Path = typer.Argument(..., help="A training run folder (checkpoints/, config.json, tb/)."),
    suite: str = typer.Option("select", help="Suite the checkpoints drive (default: the held-out gate's)."),
    seeds: str = typer.Option("0", help="Evaluation seeds: '0', '0,1,2' or '0-4'."),
    every: int = typer.Option(1, help="Drive every N-th checkpoint (the last one always)."),
    workers: int = typer.Option(1, help="Evaluation worker processes."),
    max_routes: int | None = typer.Option(None, help="Only the first N routes of the suite."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
) -> None:
    """Drive a run's checkpoints (and the policy it started from) on a suite: DS/RC/IP against PPO steps
    beside its return, reward parts and episode ends, in RUN/curve/SUITE.csv, .png and TensorBoard."""
    from dtcp_bench.evaluate.expert_curve import CurvePoint, expert_curve
    from dtcp_bench.experts.roach.train import curve_points
    from dtcp_bench.rollout.seeds import parse_seeds

    try:
        points = [CurvePoint(n, s, spec) for n, s, spec in curve_points(run, every)]
        table = expert_curve(run, points, suite, parse_seeds(seeds), workers, max_routes, progress)
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(table[["point", "ppo_steps", "ds", "rc", "ip"]].to_string(index=False))
