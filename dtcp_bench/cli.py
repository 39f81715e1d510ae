"""`dtcp-bench <stage> ...`: each command parses its options, loads config and calls one stage function."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
import types
import typing
from pathlib import Path
from typing import Any, NoReturn

import typer

from dtcp_bench.config import build
from dtcp_bench.errors import ConfigError, DtcpBenchError, check_out_dir, did_you_mean

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

app = typer.Typer(
    name="dtcp-bench",
    help="A benchmark harness for end-to-end driving by imitation learning (TCP vs DTCP) on highway-env.",
    no_args_is_help=True,
    add_completion=False,
)
log = logging.getLogger("dtcp_bench")
STUDENTS = ("tcp", "dtcp")  # the --model choices


def _json_object(text: str, option: str) -> dict[str, Any]:
    """The JSON object an option holds, or a ConfigError naming the option."""
    try:
        values = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(None, option, "a JSON object", f"{text!r} ({exc})") from None
    if not isinstance(values, dict):
        raise ConfigError(None, option, "a JSON object", text)
    return values


def _fail(exc: DtcpBenchError) -> NoReturn:
    """Every refused input ends here: one line on stderr, exit status 2, no traceback."""
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(2) from None


def _at_least(value: int | float | None, minimum: float, option: str, what: str = "an integer") -> None:
    if value is not None and not value >= minimum:
        raise ConfigError(None, option, f"{what} >= {minimum:g}", value)


RENDER_SIZES = (16, 4096)  # [px] camera image sizes `render` accepts
DEVICE_PATTERN = re.compile(r"^(auto|cpu|mps|cuda(:\d+)?)$")


def check_device(name: str, option: str = "--device") -> None:
    """Refuse a torch device name that is malformed or not on this machine, before any work starts."""
    if not DEVICE_PATTERN.match(name):
        raise ConfigError(None, option, "auto, cpu, cuda, cuda:N or mps", name)
    if name.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(
                None, option, "a device this machine has (CUDA is not available: use cpu or auto)", name
            )
        index = int(name.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise ConfigError(
                None, option, f"cuda:0 .. cuda:{torch.cuda.device_count() - 1} (the GPUs here)", name
            )
    if name == "mps":
        import torch

        if not torch.backends.mps.is_available():
            raise ConfigError(None, option, "a device this machine has (MPS is not available)", name)


# ------------------------------------------------------------------------------------------------------------
# Study profiles: every field checked before any step runs
# ------------------------------------------------------------------------------------------------------------


def _describe_type(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe_type(a) for a in typing.get_args(tp))
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin is tuple:
        plural = {int: "integers", float: "numbers", str: "strings", bool: "true/false values"}
        item = typing.get_args(tp)[0]
        return f"a list of {plural.get(item, _describe_type(item))}"
    if origin is dict:
        return "a JSON object"
    return {bool: "true or false", int: "an integer", float: "a number", str: "text"}.get(
        tp, "null" if tp is type(None) else str(tp)
    )


def _fits(value: Any, tp: Any) -> bool:
    """Whether ``value`` (as parsed from JSON, tuples for lists) has the declared type ``tp``."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in typing.get_args(tp))
    if origin is typing.Literal:
        return value in typing.get_args(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        return isinstance(value, tuple) and all(_fits(v, args[0]) for v in value)
    if origin is dict:
        return isinstance(value, dict) and all(isinstance(k, str) for k in value)
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if tp is str:
        return isinstance(value, str)
    return True


_POSITIVE = (
    "collect_episodes",
    "epochs",
    "batch_size",
    "keep_top_k",
    "interpret_max_steps",
    "interpret_stride",
    "workers",
    "n_boot",
)
_MAX_ROUTES = ("qualify_max_routes", "select_max_routes", "eval_max_routes", "interpret_max_routes")
_SEED_LISTS = ("train_seeds", "select_seeds", "eval_seeds")


def check_overrides(profile_type: type, overrides: dict[str, Any]) -> None:
    """Refuse a ``--set`` value of the wrong type before the profile is built from it (JSON lists stand for
    tuples); unknown keys are left to ``get_profile``, which suggests the nearest field."""
    hints = typing.get_type_hints(profile_type)
    for key, value in overrides.items():
        if key not in hints:
            continue
        as_field = tuple(value) if isinstance(value, list) else value
        if not _fits(as_field, hints[key]):
            raise ConfigError(None, f"--set {key}", _describe_type(hints[key]), value)


def check_profile(profile: Any) -> None:
    """Refuse a study profile (after ``--set``) with a field of the wrong type or value, a suite that does
    not load, an agent spec that does not read, or network settings TCP does not take: all before the first
    step, so a typo costs seconds, not the minutes of work before the step that reads it."""
    hints = typing.get_type_hints(type(profile))
    for f in dataclasses.fields(profile):
        value = getattr(profile, f.name)
        if not _fits(value, hints[f.name]):
            raise ConfigError(None, f"--set {f.name}", _describe_type(hints[f.name]), value)
    for name in _POSITIVE:
        _at_least(getattr(profile, name), 1, f"--set {name}")
    for name in _MAX_ROUTES:
        _at_least(getattr(profile, name), 1, f"--set {name}", "null or an integer")
    _at_least(profile.collect_seed, 0, "--set collect_seed")
    for name in _SEED_LISTS:
        seeds = getattr(profile, name)
        if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
            raise ConfigError(
                None, f"--set {name}", "a non-empty list of distinct integers >= 0", list(seeds)
            )
    if not profile.lr > 0:
        raise ConfigError(None, "--set lr", "a number > 0", profile.lr)
    if not 0.0 <= profile.qualify_threshold <= 100.0:
        raise ConfigError(
            None, "--set qualify_threshold", "a driving score in [0, 100]", profile.qualify_threshold
        )
    for lam in profile.diversity_weights:
        if not lam >= 0:
            raise ConfigError(
                None, "--set diversity_weights", "numbers >= 0", list(profile.diversity_weights)
            )
    from dtcp_bench.rollout.agent_spec import load_agent_spec
    from dtcp_bench.world.suite import load_suite

    for key in ("qualify_suite", "collect_suite", "select_suite", "eval_suite"):
        try:
            load_suite(getattr(profile, key))
        except DtcpBenchError as exc:
            raise ConfigError(None, f"--set {key}", "a route suite that loads", f"{exc}") from None
    for key, spec in [("expert", profile.expert)] + [("expert_rows", s) for s in profile.expert_rows]:
        try:
            load_agent_spec(spec)
        except DtcpBenchError as exc:
            raise ConfigError(None, f"--set {key}", "an agent spec that loads", f"{exc}") from None
    from dtcp_bench.models.config import TCPConfig, model_config_values

    known = {f.name for f in dataclasses.fields(TCPConfig)}
    for key in profile.network:
        if key not in known:
            raise ConfigError(
                None,
                f"--set network.{key}",
                f"a TCPConfig field ({sorted(known)})",
                key,
                did_you_mean(key, known),
            )
    network = model_config_values(profile.network)
    try:
        TCPConfig(**network)
    except (DtcpBenchError, TypeError, ValueError) as exc:
        raise ConfigError(None, "--set network", "settings TCPConfig accepts", f"{exc}") from None


@app.callback()
def main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Debug logging.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(message)s")


@app.command()
def render(
    town: str = typer.Option(..., help="Town name (routes/towns/NAME.toml) or path to a town file."),
    seed: int = typer.Option(0, help="Episode seed: places the ego, traffic and walkers."),
    weather: str = typer.Option("ClearNoon", help="ClearNoon, CloudySunset, SoftRainDawn or HardRainNight."),
    out: Path = typer.Option(Path("runs/render"), help="Folder for the PNGs."),
    steps: int = typer.Option(20, help="Simulated policy steps (at 10 Hz) before the snapshot, idling."),
    size: int = typer.Option(256, help="Camera image size [px] for the picture (the env default is 128)."),
) -> None:
    """Write a camera frame, its semantic map, its instance map and the expert's BEV as PNGs."""
    from dtcp_bench.world.render import render_town_views

    try:
        check_out_dir(out)
        _at_least(seed, 0, "--seed")
        _at_least(steps, 0, "--steps")
        low, high = RENDER_SIZES
        if not low <= size <= high:
            raise ConfigError(None, "--size", f"an image size in [{low}, {high}] px", size)
        paths = render_town_views(town, seed, weather, out, steps=steps, size=size)
    except DtcpBenchError as exc:
        _fail(exc)
    for p in paths:
        typer.echo(str(p))


@app.command("towns")
def towns_cmd() -> None:
    """List the shipped towns with their split, road length and junctions."""
    from collections import Counter

    from dtcp_bench.world.town import list_towns, load_town

    for name in list_towns():
        t = load_town(name)
        kinds = Counter(j.kind.value for j in t.junctions.values())
        typer.echo(
            f"{name:18s} {t.spec.split:8s} {t.road_length_m / 1000:5.2f} km  {dict(sorted(kinds.items()))}"
        )


@app.command("evaluate")
def evaluate_cmd(
    agent: Path = typer.Option(..., help="Agent spec (agents/NAME.toml): entry point, checkpoint, kwargs."),
    suite: str = typer.Option(..., help="Route suite: routes/NAME.toml, or a suite name."),
    seeds: str = typer.Option("0-4", help="Evaluation seeds: '0-4', '0,2,5' or '3'."),
    out: Path = typer.Option(..., help="Run folder: records.jsonl, manifest.json, summary.json, videos/."),
    workers: int = typer.Option(1, help="Parallel worker processes (routes run in parallel; same records)."),
    resume: bool = typer.Option(False, "--resume", help="Skip route runs already finished in --out."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Delete a previous run in --out first."),
    record_worst: int = typer.Option(0, help="Re-run the K lowest-DS route runs and write GIFs."),
    max_routes: int | None = typer.Option(None, help="Only the first N routes of the suite (debugging)."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
    tag: list[str] = typer.Option(
        [], help="KEY=VALUE label stored in the manifest (repeatable), e.g. method=dtcp, train_seed=0."
    ),
    criteria: str = typer.Option(
        "dtcp",
        help="Criteria table: dtcp (this world's: deviation 8/4 m, blocked 60 s, 10 Hz) or lb1 (LB 1.0's "
        "own: 30/15 m, 180 s, 20 Hz).",
    ),
    backend: str = typer.Option(
        "local",
        help="local (a process pool of --workers) or ray (route runs as Ray tasks on --workers Ray workers; "
        "the cluster at RAY_ADDRESS, else a local Ray). Same records either way.",
    ),
) -> None:
    """Evaluate an agent on every route x seed of a suite, scored as CARLA Leaderboard 1.0."""
    from dtcp_bench.evaluate import evaluate
    from dtcp_bench.evaluate.tables import render_tables
    from dtcp_bench.rollout.seeds import parse_seeds
    from dtcp_bench.scoring import get_criteria

    try:
        from dtcp_bench.study import parse_overrides

        check_out_dir(out)
        table = get_criteria(criteria)
        tags = parse_overrides(tag, option="--tag")  # KEY=VALUE, JSON values (numbers stay numbers)
        summary = evaluate(
            agent,
            suite,
            parse_seeds(seeds),
            out,
            workers=workers,
            resume=resume,
            record_worst=record_worst,
            overwrite=overwrite,
            max_routes=max_routes,
            progress=progress,
            tags=tags,
            criteria=table,
            backend=backend,
        )
    except DtcpBenchError as exc:
        _fail(exc)
    typer.echo(render_tables(summary))
    typer.echo(f"results: {out / 'summary.json'}")


@app.command("collect")
def collect_cmd(
    agent: Path = typer.Option(..., help="Agent spec (agents/NAME.toml) of the expert that drives."),
    suite: str = typer.Option(..., help="Route suite: routes/NAME.toml, or a suite name."),
    episodes: int = typer.Option(
        ..., help="Episodes to record; episode k drives route k mod len(suite), towns taken in turn."
    ),
    seed: int = typer.Option(0, help="Collection seed: episode k is seeded seed * 1000003 + k."),
    out: Path = typer.Option(
        ..., help="Dataset root (data/NAME): re-running resumes and skips finished episodes."
    ),
    workers: int = typer.Option(1, help="Parallel worker processes, each on its own episodes."),
    semantic: bool = typer.Option(
        False, "--semantic", help="Also record the camera's semantic class map (for an auxiliary loss)."
    ),
    instance: bool = typer.Option(False, "--instance", help="Also record semantic and instance maps."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
    perturb: str | None = typer.Option(
        None,
        help="Recovery data: a JSON object of PerturbConfig fields, '{}' for its defaults (a steer offset of "
        "0.1-0.3 for 0.5-1.5 s, 0.1 times per second; the expert's clean action is recorded).",
    ),
    backend: str = typer.Option(
        "local", help="local (a process pool of --workers) or ray (each episode a Ray task; same dataset)."
    ),
    driver: Path | None = typer.Option(
        None,
        help="DAgger-style recovery data: this student (agent spec, e.g. a run's selected.toml) drives and "
        "--agent takes over where they disagree; every frame keeps --agent's clean action. A root of its "
        "own: join it to the expert's data with `dtcp-bench data merge`.",
    ),
    intervene: str = typer.Option(
        "{}",
        help="With --driver: a JSON object of InterventionConfig fields (steer_gap 0.2, brake_on 0.5, "
        "min_speed 1.0, patience 0.3 s, takeover 4.0 s).",
    ),
) -> None:
    """Record expert demonstrations (camera, measurements, expert actions and outputs) into a dataset."""
    from dtcp_bench.data.collect import InterventionConfig, PerturbConfig, collect

    try:
        check_out_dir(out)
        perturb_config = None
        if perturb is not None:
            perturb_config = build(PerturbConfig, _json_object(perturb, "--perturb"), "--perturb")
        intervene_config = None
        if driver is not None:
            values = {**_json_object(intervene, "--intervene"), "driver": str(driver)}
            intervene_config = build(InterventionConfig, values, "--intervene")
        elif intervene != "{}":
            raise ConfigError(None, "--intervene", "--driver beside it", "no --driver")
        summary = collect(
            agent,
            suite,
            episodes,
            seed,
            out,
            workers=workers,
            semantic="instance" if instance else semantic,
            progress=progress,
            perturb=perturb_config,
            backend=backend,
            intervene=intervene_config,
        )
    except DtcpBenchError as exc:
        _fail(exc)
    ds = summary["mean_driving_score"]
    typer.echo(
        f"{summary['written']} episodes written, {summary['skipped']} already finished; "
        f"{summary['frames']} frames, mean DS {ds if ds is None else round(ds, 1)}"
    )
    typer.echo(f"dataset: {out} ({summary['dataset_episodes']} episodes, {summary['dataset_frames']} frames)")


data_app = typer.Typer(help="Datasets: check them, convert to and from Minari.", no_args_is_help=True)
app.add_typer(data_app, name="data")


@data_app.command("export-minari")
def data_export_minari_cmd(
    root: Path = typer.Option(..., help="Dataset root (data/NAME) to export."),
    dataset_id: str = typer.Option(..., help="Minari dataset id, e.g. dtcp/roach-town1-v0."),
    out: Path = typer.Option(..., help="Minari datasets folder (MINARI_DATASETS_PATH); written to OUT/ID."),
) -> None:
    """Write every episode of a dataset losslessly as a Minari (hdf5) dataset."""
    from dtcp_bench.data.minari_io import export_minari

    try:
        check_out_dir(out)
        path = export_minari(root, dataset_id, out)
    except DtcpBenchError as exc:
        _fail(exc)
    typer.echo(f"minari dataset: {path}")


@data_app.command("import-minari")
def data_import_minari_cmd(
    source: str = typer.Option(..., help="Minari dataset folder, or a local id under MINARI_DATASETS_PATH."),
    out: Path = typer.Option(..., help="Dataset root to write (data/NAME)."),
) -> None:
    """Read a Minari dataset written by export-minari back into a dataset root."""
    from dtcp_bench.data.minari_io import import_minari

    try:
        check_out_dir(out)
        path = import_minari(source, out)
    except DtcpBenchError as exc:
        _fail(exc)
    typer.echo(f"dataset: {path}")


@data_app.command("merge")
def data_merge_cmd(
    sources: list[Path] = typer.Argument(..., help="Dataset roots to join (two or more)."),
    out: Path = typer.Option(..., help="Merged dataset root (data/NAME); a re-run finishes a killed merge."),
) -> None:
    """Join dataset roots into one to train on (e.g. the expert's data and a `collect --driver` round):
    episodes hard-linked, the provenance of every source kept."""
    from dtcp_bench.data.merge import merge_datasets

    try:
        check_out_dir(out)
        summary = merge_datasets(sources, out)
    except DtcpBenchError as exc:
        _fail(exc)
    typer.echo(
        f"{summary['linked']} episodes linked, {summary['skipped']} already there; "
        f"dataset: {out} ({summary['episodes']} episodes, {summary['frames']} frames)"
    )


@data_app.command("verify")
def data_verify_cmd(
    root: Path = typer.Option(..., help="Dataset root (data/NAME)."),
    checksums: bool = typer.Option(True, help="Also check every file's sha256."),
) -> None:
    """Check a dataset on disk; exit 1 listing the problems found."""
    from dtcp_bench.data.verify import verify

    try:
        problems = verify(root, checksums=checksums)
    except DtcpBenchError as exc:
        _fail(exc)
    for problem in problems:
        typer.echo(str(problem), err=True)
    if problems:
        raise typer.Exit(1)
    typer.echo(f"{root}: ok")


@app.command("train")
def train_cmd(
    model: str = typer.Option("dtcp", help="Student to train: tcp, or dtcp (TCP + feature diversity loss)."),
    data: Path = typer.Option(..., help="Dataset root (data/NAME)."),
    seed: int = typer.Option(0, help="Seed of the model init, episode split, shuffling and dropout."),
    out: Path = typer.Option(..., help="Run folder (runs/train/NAME): re-running resumes from its last.pt."),
    epochs: int = typer.Option(60, help="Epochs in all (TCP: 60); a resumed run trains up to this many."),
    batch_size: int | None = typer.Option(
        None, help="Frames per optimiser step (default: the recipe's; TCP: 32 per GPU)."
    ),
    workers: int = typer.Option(0, help="DataLoader worker processes."),
    device: str = typer.Option("auto", help="auto (CUDA when present), cpu, cuda or cuda:N."),
    amp: bool = typer.Option(False, "--amp", help="float16 mixed precision (CUDA only)."),
    diversity_weight: float | None = typer.Option(
        None, help="DTCP's λ_div (default 5e-5); only with --model dtcp."
    ),
    recipe: str = typer.Option(
        "tcp",
        help="Named recipe: tcp (TCP's own: lr 1e-4, StepLR, batch 32) or study (what the study trains with; "
        "needs data collected with --perturb '{}' --semantic). --epochs and --set apply on top.",
    ),
    set_: list[str] = typer.Option(
        [],
        "--set",
        help="Any other TrainConfig field, KEY=VALUE (JSON values), e.g. --set schedule=cosine "
        "--set lr=5e-4 --set restart_weight=3; network sizes as --set 'network={\"base_width\": 8}'.",
    ),
) -> None:
    """Train TCP or DTCP on a dataset; keeps the top-k checkpoints by the validation metric."""
    from dtcp_bench.study import parse_overrides
    from dtcp_bench.train import TrainConfig, train
    from dtcp_bench.train.recipes import recipe as named_recipe

    try:
        check_out_dir(out)
        check_device(device)
        _at_least(seed, 0, "--seed")
        _at_least(workers, 0, "--workers")
        if model not in STUDENTS:  # named by its own option, not as a --set key
            raise ConfigError(None, "--model", "'tcp' or 'dtcp'", model, did_you_mean(model, STUDENTS))
        from dtcp_bench.models.config import TCPConfig, model_config_values

        base, network = named_recipe(recipe)
        extra = parse_overrides(set_)
        if "network" in extra:
            if not isinstance(extra["network"], dict):
                raise ConfigError(
                    None, "--set network", "a JSON object of TCPConfig fields", extra["network"]
                )
            network.update(extra.pop("network"))
        network = model_config_values(network)
        values = {
            "data": data,
            "model": model,
            "seed": seed,
            "epochs": epochs,
            "num_workers": workers,
            "device": device,
            "amp": amp,
            "diversity_weight": diversity_weight,
            **base,
            **extra,
            "network": build(TCPConfig, network, "--set network"),
        }
        if batch_size is not None:
            values["batch_size"] = batch_size
        config = build(TrainConfig, values, "--set")
        best = train(config, out)
    except DtcpBenchError as exc:
        _fail(exc)
    typer.echo(f"best checkpoint: {best}")


@app.command("select")
def select_cmd(
    runs: list[Path] = typer.Argument(
        ..., help="Training run folders (runs/train/NAME), each with checkpoints/."
    ),
    suite: str = typer.Option(
        "select",
        help="Select suite: routes/NAME.toml, or a suite name (select: the selection towns, never trained "
        "on, not held out; val: training towns, paths not in train).",
    ),
    seeds: str = typer.Option("0", help="Evaluation seeds of the select suite: '0-2', '0,2' or '0'."),
    max_routes: int | None = typer.Option(None, help="Only the first N routes of the suite."),
    every_epochs: int = typer.Option(
        0,
        help="Periodic checkpoints (checkpoints/every/) at multiples of this join the top-k; 0: top-k only.",
    ),
    creep_after: float | None = typer.Option(
        None,
        help="The students' creep rule (ControllerConfig.creep_after, seconds); the study's profiles use 8.",
    ),
    batch_width: int = typer.Option(
        4, help="Routes a candidate drives at once (lockstep, one batched forward)."
    ),
    workers: int = typer.Option(2, help="Candidate evaluations in parallel, one core each."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
) -> None:
    """Closed-loop checkpoint selection: drive each run's candidates on the select suite and keep the best
    global DS as RUN/selected.pt, with RUN/selection.json (every candidate's DS) and RUN/selected.toml.

    Candidate results go to RUN/select/CANDIDATE and resume when re-run."""
    from dtcp_bench.rollout.seeds import parse_seeds
    from dtcp_bench.study import SelectionSetup, select_runs, write_student_spec

    try:
        _at_least(workers, 1, "--workers")
        _at_least(batch_width, 1, "--batch-width")
        _at_least(every_epochs, 0, "--every-epochs")
        _at_least(max_routes, 1, "--max-routes")
        for run in runs:
            if not (run / "checkpoints" / "index.json").is_file():
                raise ConfigError(
                    run, "checkpoints/index.json", "a training run folder", "no checkpoint index"
                )
        controller = {} if creep_after is None else {"creep_after": creep_after}
        setup = SelectionSetup(
            suite, tuple(parse_seeds(seeds)), max_routes, every_epochs, batch_width, controller
        )
        if len({run.resolve() for run in runs}) != len(runs):
            raise ConfigError(None, "RUNS", "distinct run folders", [str(r) for r in runs])
        names = {str(run): run for run in runs}
        drive = {name: run / "select" for name, run in names.items()}
        selections = select_runs(names, drive, setup, workers, progress)
        for run in runs:
            write_student_spec(
                run / "selected.toml",
                run.name,
                run / "selected.pt",
                f"{run.name}, selected on {suite}",
                batch_width=batch_width,
                controller=controller,
            )
    except DtcpBenchError as exc:
        _fail(exc)
    for name, sel in selections.items():
        rows = ", ".join(f"epoch {c['epoch']} {c['global_ds']:.1f}" for c in sel["candidates"])
        typer.echo(f"{name}: selected {sel['selected']} (DS {sel['global_ds']:.1f} on {suite}); {rows}")


@app.command("study")
def study_cmd(
    profile: str = typer.Option(
        "quick", help="smoke (CI, minutes), quick (2 cores, 54-70 minutes measured) or paper."
    ),
    out: Path | None = typer.Option(
        None, help="Study folder (default runs/study/PROFILE); re-running resumes."
    ),
    workers: int | None = typer.Option(None, help="Processes for evaluation and training (profile: 2)."),
    set_: list[str] = typer.Option(
        [], "--set", help="Override a profile field, KEY=VALUE (JSON values), e.g. --set epochs=5."
    ),
    progress: bool = typer.Option(True, help="Show progress bars."),
    dry_run: bool = typer.Option(
        False,
        "--dry-run",
        help="Print the expected wall time of each step (here, on Ray, on one GPU); run nothing.",
    ),
    calibrate: Path | None = typer.Option(
        None,
        help="--dry-run: unit costs from this finished study folder (default: the README's quick study).",
    ),
    ray_workers: int = typer.Option(
        32, help="--dry-run: one-core Ray workers to price (study --backend ray on a cluster)."
    ),
    gpu_samples_per_s: float = typer.Option(
        2000.0, help="--dry-run: training samples/s of one GPU (an assumption: not measured here)."
    ),
    gpu_cores: int = typer.Option(16, help="--dry-run: CPU cores of the GPU box (route runs)."),
    backend: str = typer.Option(
        "local",
        help="local (process pools) or ray (collection episodes, training runs and every route run as Ray "
        "tasks; RAY_ADDRESS, else a local Ray). Same results either way.",
    ),
) -> None:
    """Expert -> dataset -> TCP and DTCP x training seeds -> selection -> held-out evaluation -> report."""
    import time

    from dtcp_bench.study import StudyProfile, get_profile, parse_overrides, run_study

    start = time.perf_counter()
    try:
        overrides = parse_overrides(set_)
        if workers is not None:
            overrides["workers"] = workers
        check_overrides(StudyProfile, overrides)
        prof = get_profile(profile, overrides)
        check_profile(prof)
        if dry_run:
            from dtcp_bench import cost

            costs = cost.calibrate(calibrate) if calibrate is not None else cost.MEASURED
            rows = cost.estimate(prof, costs, ray_workers, gpu_samples_per_s, gpu_cores)
            typer.echo(cost.render(prof, rows, costs, ray_workers, gpu_samples_per_s, gpu_cores))
            return
        check_out_dir(out or Path("runs/study") / prof.name)
        if backend not in ("local", "ray"):
            raise ConfigError(None, "--backend", "local or ray", backend)
        ledger = run_study(
            prof, out or Path("runs/study") / prof.name, progress=progress, echo=typer.echo, backend=backend
        )
    except DtcpBenchError as exc:
        _fail(exc)
    folder = out or Path("runs/study") / prof.name
    report = ledger["steps"].get("report", {}).get("outputs", {}).get("report")
    if report and Path(report).exists():
        typer.echo(Path(report).read_text())
    typer.echo(
        f"study {prof.name}: {time.perf_counter() - start:.0f} s this run "
        f"({ledger['wall_s_total']:.0f} s of steps in all); ledger {folder / 'study.json'}"
    )


@app.command("report")
def report_cmd(
    results: list[Path] = typer.Argument(
        ..., help="Results folders of `dtcp-bench evaluate` (manifest.json + records.jsonl), one per run."
    ),
    out: Path = typer.Option(..., help="Writes report.md, tables/ (CSV, LaTeX), figures/, stats.json."),
    n_boot: int = typer.Option(10_000, help="Bootstrap replicates of every confidence interval."),
    seed: int = typer.Option(0, help="Seed of the bootstrap: the same seed gives the same report."),
) -> None:
    """Tables (DS/RC/IP, infractions per km, per town/weather), DTCP − TCP statistics and plots.

    Runs are grouped by the manifest's tags (method, train_seed), else by agent name. Reads results only.
    """
    from dtcp_bench.report.build import build_report

    try:
        check_out_dir(out)
        path = build_report(results, out, n_boot=n_boot, seed=seed)
    except DtcpBenchError as exc:
        _fail(exc)
    typer.echo(path.read_text())
    typer.echo(f"report: {path}")


@app.command("interpret")
def interpret_cmd(
    agents: str = typer.Option(..., help="Agent specs, comma-separated: agents/tcp.toml,agents/dtcp.toml."),
    suite: str = typer.Option(..., help="Route suite: routes/NAME.toml, or a suite name."),
    out: Path = typer.Option(..., help="Folder: interpret.json, tables (md, CSV), eigencam.png."),
    seeds: str = typer.Option("0", help="Evaluation seeds: '0-4', '0,2,5' or '3'."),
    max_routes: int | None = typer.Option(None, help="Only the first N routes of the suite."),
    max_steps: int = typer.Option(300, help="Policy steps per route at most (10 Hz)."),
    stride: int = typer.Option(10, help="Score every K-th frame."),
    eigencam: str = typer.Option(
        "grad_cam", help="grad_cam (pytorch-grad-cam's EigenCAM: centred, min-max) or uncentred (sign-fixed)."
    ),
    binarise: str = typer.Option(
        "mean_std", help="Saliency mask: mean_std (Shared Interest: >= mean + N std) or max_fraction."
    ),
    num_std: float = typer.Option(1.0, help="N of binarise=mean_std."),
    threshold: float = typer.Option(0.5, help="binarise=max_fraction: pixels >= this fraction of the max."),
    light_truth: str = typer.Option(
        "signal", help="Traffic-light ground truth: signal (heads) or signal_and_line (heads + stop lines)."
    ),
    statistic: str = typer.Option(
        "mass", help="Table 4's first statistic: mass, lateral_centroid or left_right_balance."
    ),
    driver: str = typer.Option(
        "own",
        help="Who drives: own (each agent its own runs, scored on them), rule_based (the expert; all scored "
        "on its frames), first (the first agent) or a spec path.",
    ),
    workers: int = typer.Option(
        1, help="Processes for driver=own: the agents' runs in parallel (the same outputs as with one)."
    ),
    progress: bool = typer.Option(True, help="Show a progress bar."),
) -> None:
    """EigenCam of every agent on its own runs (or a shared driver's frames): Shared Interest (Table 3),
    concept IoU, saliency-steering correlation with Fisher's z (Table 4) and a figure; agents named
    METHOD_sN (tcp_s0, tcp_s1, ...) also get a table over training seeds, each method against the first."""
    from dtcp_bench.evaluate.interpret_run import TABLES_MD, interpret
    from dtcp_bench.report.interpret import InterpretConfig
    from dtcp_bench.rollout.seeds import parse_seeds

    try:
        check_out_dir(out)
        interpret(
            [Path(p.strip()) for p in agents.split(",") if p.strip()],
            suite,
            out,
            seeds=parse_seeds(seeds),
            max_routes=max_routes,
            max_steps=max_steps,
            stride=stride,
            config=InterpretConfig(
                eigencam=eigencam,  # type: ignore[arg-type]  # checked by InterpretConfig
                binarise=binarise,  # type: ignore[arg-type]
                num_std=num_std,
                threshold=threshold,
                light_truth=light_truth,  # type: ignore[arg-type]
                statistic=statistic,  # type: ignore[arg-type]
            ),
            driver=driver,
            progress=progress,
            workers=workers,
        )
    except DtcpBenchError as exc:
        _fail(exc)
    typer.echo((out / TABLES_MD).read_text())
    typer.echo(f"results: {out / 'interpret.json'}")


def _mount_expert() -> None:
    from dtcp_bench.expert_cli import app as expert_app

    app.add_typer(expert_app, name="expert", help="The Roach-style RL expert: train, qualify.")


_mount_expert()


if __name__ == "__main__":  # pragma: no cover
    app()
