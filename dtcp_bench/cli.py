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
    """Write a camera frame, its semantic map, its instance map, the expert's BEV and a town map as PNGs."""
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


if __name__ == "__main__":  # pragma: no cover
    app()
