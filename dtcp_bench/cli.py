"""`dtcp-bench <stage> ...`: each command parses its options, loads config and calls one stage function."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import typer

from dtcp_bench.errors import DtcpBenchError

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

app = typer.Typer(
    name="dtcp-bench",
    help="A benchmark harness for end-to-end driving by imitation learning (TCP vs DTCP) on highway-env.",
    no_args_is_help=True,
    add_completion=False,
)
log = logging.getLogger("dtcp_bench")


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
        paths = render_town_views(town, seed, weather, out, steps=steps, size=size)
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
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
) -> None:
    """Evaluate an agent on every route x seed of a suite, scored as CARLA Leaderboard 1.0."""
    from dtcp_bench.evaluate import evaluate, parse_seeds
    from dtcp_bench.evaluate.tables import render_tables

    try:
        from dtcp_bench.study import parse_overrides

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
        )
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(render_tables(summary))
    typer.echo(f"results: {out / 'summary.json'}")


@app.command("collect")
def collect_cmd(
    agent: Path = typer.Option(..., help="Agent spec (agents/NAME.toml) of the expert that drives."),
    suite: str = typer.Option(..., help="Route suite: routes/NAME.toml, or a suite name."),
    episodes: int = typer.Option(..., help="Episodes to record; episode k drives route k mod len(suite)."),
    seed: int = typer.Option(0, help="Collection seed: episode k is seeded seed * 1000003 + k."),
    out: Path = typer.Option(
        ..., help="Dataset root (data/NAME): re-running resumes and skips finished episodes."
    ),
    workers: int = typer.Option(1, help="Parallel worker processes, each on its own episodes."),
    semantic: bool = typer.Option(False, "--semantic", help="Also record semantic and instance maps."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
) -> None:
    """Record expert demonstrations (camera, measurements, expert actions and outputs) into a dataset."""
    from dtcp_bench.data.collect import collect

    try:
        summary = collect(
            agent, suite, episodes, seed, out, workers=workers, semantic=semantic, progress=progress
        )
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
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
        path = export_minari(root, dataset_id, out)
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"minari dataset: {path}")


@data_app.command("import-minari")
def data_import_minari_cmd(
    source: str = typer.Option(..., help="Minari dataset folder, or a local id under MINARI_DATASETS_PATH."),
    out: Path = typer.Option(..., help="Dataset root to write (data/NAME)."),
) -> None:
    """Read a Minari dataset written by export-minari back into a dataset root."""
    from dtcp_bench.data.minari_io import import_minari

    try:
        path = import_minari(source, out)
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"dataset: {path}")


@data_app.command("verify")
def data_verify_cmd(
    root: Path = typer.Option(..., help="Dataset root (data/NAME)."),
    checksums: bool = typer.Option(True, help="Also check every file's sha256."),
) -> None:
    """Check a dataset on disk; exit 1 listing the problems found."""
    from dtcp_bench.data.verify import verify

    problems = verify(root, checksums=checksums)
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
    batch_size: int = typer.Option(32, help="Frames per optimiser step (TCP: 32 per GPU)."),
    workers: int = typer.Option(0, help="DataLoader worker processes."),
    device: str = typer.Option("auto", help="auto (CUDA when present), cpu, cuda or cuda:N."),
    amp: bool = typer.Option(False, "--amp", help="float16 mixed precision (CUDA only)."),
    diversity_weight: float | None = typer.Option(
        None, help="DTCP's λ_div (default 5e-5); only with --model dtcp."
    ),
) -> None:
    """Train TCP or DTCP on a dataset; keeps the top-3 checkpoints by validation loss."""
    from dtcp_bench.train import TrainConfig, train

    try:
        config = TrainConfig(
            data=data,
            model=model,  # type: ignore[arg-type]  # checked by TrainConfig
            seed=seed,
            epochs=epochs,
            batch_size=batch_size,
            num_workers=workers,
            device=device,
            amp=amp,
            diversity_weight=diversity_weight,
        )
        best = train(config, out)
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"best checkpoint: {best}")


@app.command("study")
def study_cmd(
    profile: str = typer.Option(
        "quick", help="smoke (CI, minutes), quick (2 cores, about 45 minutes) or paper."
    ),
    out: Path | None = typer.Option(
        None, help="Study folder (default runs/study/PROFILE); re-running resumes."
    ),
    workers: int | None = typer.Option(None, help="Processes for evaluation and training (profile: 2)."),
    set_: list[str] = typer.Option(
        [], "--set", help="Override a profile field, KEY=VALUE (JSON values), e.g. --set epochs=5."
    ),
    progress: bool = typer.Option(True, help="Show progress bars."),
) -> None:
    """Expert -> dataset -> TCP and DTCP x training seeds -> selection -> held-out evaluation -> report."""
    import time

    from dtcp_bench.study import get_profile, parse_overrides, run_study

    start = time.perf_counter()
    try:
        overrides = parse_overrides(set_)
        if workers is not None:
            overrides["workers"] = workers
        prof = get_profile(profile, overrides)
        ledger = run_study(prof, out or Path("runs/study") / prof.name, progress=progress, echo=typer.echo)
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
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
        path = build_report(results, out, n_boot=n_boot, seed=seed)
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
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
    threshold: float = typer.Option(0.5, help="Saliency mask: pixels >= this fraction of the map's max."),
    driver: str = typer.Option(
        "rule_based", help="Who drives: rule_based (the expert), first (the first agent) or a spec path."
    ),
    progress: bool = typer.Option(True, help="Show a progress bar."),
) -> None:
    """EigenCam of every agent on the same frames: Shared Interest (Table 3), concept IoU, saliency-steering
    correlation with Fisher's z (Table 4) and a figure."""
    from dtcp_bench.evaluate import parse_seeds
    from dtcp_bench.evaluate.interpret_run import TABLES_MD, interpret
    from dtcp_bench.report.interpret import InterpretConfig

    try:
        interpret(
            [Path(p.strip()) for p in agents.split(",") if p.strip()],
            suite,
            out,
            seeds=parse_seeds(seeds),
            max_routes=max_routes,
            max_steps=max_steps,
            stride=stride,
            config=InterpretConfig(threshold=threshold),
            driver=driver,
            progress=progress,
        )
    except DtcpBenchError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo((out / TABLES_MD).read_text())
    typer.echo(f"results: {out / 'interpret.json'}")


def _mount_expert() -> None:
    from dtcp_bench.experts.roach.cli import app as expert_app

    app.add_typer(expert_app, name="expert", help="The Roach-style RL expert: train, qualify.")


_mount_expert()


if __name__ == "__main__":  # pragma: no cover
    app()
