"""The interpretability study (paper Tables 3 and 4, the EigenCam figure): drive routes, score each agent's
EigenCam against the renderer's exact masks, write JSON, tables and a figure.

By default (``driver="own"``) each agent drives its own runs of every route x seed and is scored on every
``stride``-th frame of them, as the paper scores each agent on its own driving: the agents' samples are
independent, as Fisher's z assumes. With a shared driver, one agent moves the ego and every agent ``act``s
on every observation (their PID and fusion states evolve as when they drive) and is scored on the same
frames: ``driver="rule_based"`` (the privileged expert, ``agents/rule_based.toml``: neither student's
mistakes shape the frames), ``"first"`` (the first agent drives, the others ride along) or a spec path.

Agents are loaded only through their spec's entry point; the metrics are :mod:`dtcp_bench.report.interpret`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dtcp_bench.errors import ConfigError, DtcpBenchError, did_you_mean
from dtcp_bench.evaluate.results import episode_seed, write_json
from dtcp_bench.provenance import canonical_hash, package_versions
from dtcp_bench.report import interpret as metrics
from dtcp_bench.report.interpret import InterpretConfig
from dtcp_bench.rollout.agent_spec import AgentSpec, load_agent
from dtcp_bench.rollout.drive import drive
from dtcp_bench.rollout.env import PrivilegedObservation, make_env
from dtcp_bench.rollout.seeds import check_seeds
from dtcp_bench.types import Agent

log = logging.getLogger(__name__)

INTERPRET_FORMAT = "dtcp-bench-interpret/1"
INTERPRET_FILE = "interpret.json"
FRAMES_FILE = "interpret_frames.csv"
TABLES_MD = "interpret_tables.md"
TABLE_FILES = {
    "shared_interest": "table3_shared_interest.csv",
    "concepts": "table_concepts.csv",
    "correlation": "table4_correlation.csv",
    "methods": "table_methods.csv",  # over training seeds; header only when no method has two agents
}
FIGURE_FILE = "eigencam.png"
DRIVERS = ("own", "rule_based", "first")
RULE_BASED_SPEC = Path("agents") / "rule_based.toml"
REPO_ROOT = Path(__file__).resolve().parents[2]
DEBUG_KEYS = ("feature_map", "steer_ctrl", "steer_traj")
OVERLAY_ALPHA = 0.5  # [-] heatmap opacity over the camera image in the figure
FIGURE_CELL = 2.4  # [in] side of one image in the figure


class InterpretError(DtcpBenchError):
    """The interpretability run cannot go on as asked (an agent without a feature map, stale frames, ...)."""


@dataclass
class _Loaded:
    spec: AgentSpec
    agent: Agent


@dataclass
class _FigureFrame:
    label: str
    image: np.ndarray  # (H, W, 3) uint8
    truth: np.ndarray  # (H, W) bool, the overall ground-truth mask
    cams: dict[str, np.ndarray]  # agent -> (h, w) EigenCam
    steers: dict[str, tuple[float, float]]  # agent -> (steer_ctrl, steer_traj)


def resolve_driver(driver: str) -> Path | None:
    """None for "own" and "first"; the rule-based spec (./agents, else the repository's) or any spec path."""
    if driver in ("own", "first"):
        return None
    if driver == "rule_based":
        for base in (Path.cwd(), REPO_ROOT):
            if (base / RULE_BASED_SPEC).is_file():
                return base / RULE_BASED_SPEC
        raise ConfigError(None, "driver", f"{RULE_BASED_SPEC} in . or {REPO_ROOT}", "no such file")
    path = Path(driver)
    if path.suffix == ".toml":
        return path
    expected = f"one of {list(DRIVERS)} or an agent spec (.toml)"
    raise ConfigError(None, "driver", expected, driver, did_you_mean(driver, DRIVERS))


def _agent_obs(obs: dict[str, Any], spec: AgentSpec) -> dict[str, Any]:
    """What ``spec``'s agent sees of an observation that may carry the privileged entry."""
    if spec.privileged:
        return obs
    return {k: v for k, v in obs.items() if k != "privileged"}


def _debug(loaded: _Loaded) -> dict[str, Any]:
    debug = getattr(loaded.agent, "debug", None)
    missing = [k for k in DEBUG_KEYS if not isinstance(debug, dict) or k not in debug]
    if missing or not isinstance(debug, dict):
        raise ConfigError(
            loaded.spec.path,
            "entry_point",
            f"an agent whose debug dict has {list(DEBUG_KEYS)} after act (TCPAgent)",
            f"{type(loaded.agent).__name__} without {missing}",
        )
    return debug


def interpret(
    agent_specs: Sequence[str | Path],
    suite: str | Path,
    out_dir: str | Path,
    seeds: Sequence[int] = (0,),
    max_routes: int | None = None,
    max_steps: int = 300,
    stride: int = 10,
    config: InterpretConfig | None = None,
    *,
    driver: str = "own",
    env_config: dict[str, Any] | None = None,
    figure_frames: int = 6,
    progress: bool = True,
    workers: int = 1,
) -> dict[str, Any]:
    """Score every agent's EigenCam; returns what ``out_dir/interpret.json`` holds.

    ``driver``: "own" (default: each agent on its own runs), "rule_based", "first" (the first agent drives,
    all are scored on its frames) or an agent spec path.
    ``env_config`` overrides the RouteDrive config (e.g. ``{"camera": {"width": 64, "height": 64}}`` for
    students trained on 64 x 64 images). Files: interpret.json (every number, per-frame rows included),
    interpret_frames.csv, interpret_tables.md, the table CSVs and eigencam.png.
    ``workers`` > 1 with driver "own": the agents' runs in that many processes, one agent per task (every
    output is the same as with one: the frames are put back in the serial order).
    """
    from dtcp_bench.world.env import resolve_config
    from dtcp_bench.world.suite import load_suite

    config = config or InterpretConfig()
    seeds = [int(s) for s in seeds]
    _check_options(agent_specs, seeds, max_steps, stride, max_routes, figure_frames)
    if int(workers) < 1:
        raise ConfigError(None, "workers", "an integer >= 1", workers)

    driver_path = resolve_driver(driver)
    loaded_suite = load_suite(suite)
    routes = _routes(loaded_suite, max_routes)
    env_resolved = resolve_config(dict(env_config or {}))
    if not env_resolved["render_camera"]:
        raise ConfigError(None, "render_camera", "true (the agents see the camera)", False)

    students = [_Loaded(*load_agent(p)) for p in agent_specs]
    names = [s.spec.name for s in students]
    if len(set(names)) != len(names):
        raise ConfigError(None, "agents", "agent specs with distinct names", names)
    driving = students[0] if driver_path is None else _Loaded(*load_agent(driver_path))
    # (who drives, who is scored) per run of each route x seed
    drives = [(s, [s]) for s in students] if driver == "own" else [(driving, students)]

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if driver == "own" and workers > 1 and len(students) > 1:
        tasks = [
            (Path(path), suite, max_routes, seeds, env_resolved, max_steps, stride, config)
            for path in agent_specs
        ]
        runs = _drive_own_parallel(tasks, workers, progress)
    else:
        runs = _drive_runs(env_resolved, routes, seeds, drives, max_steps, stride, config, progress)
    rows = [row for frames in runs for frame_rows, _ in frames for row in frame_rows]
    figure = [fig for frames in runs for _, fig in frames]

    table = pd.DataFrame.from_records(rows)
    summary = metrics.summarise(table, names)
    tables = {
        "shared_interest": metrics.table_shared_interest(summary),
        "concepts": metrics.table_concepts(summary),
        "correlation": metrics.table_correlation(summary, config.statistic),
        "methods": metrics.table_methods(summary, config.statistic),
    }
    driver_info = (
        {"mode": "own"}
        if driver == "own"
        else {"mode": "first" if driver_path is None else driver, **driving.spec.identity()}
    )
    run = {"seeds": seeds, "max_steps": max_steps, "stride": stride, "env_config": env_resolved}
    result = _result(config, students, driver_info, loaded_suite, len(routes), run, table, summary, rows)
    result["methods"] = tables["methods"].to_dict("records")  # NaN written as null
    write_json(out / INTERPRET_FILE, result)
    table.to_csv(out / FRAMES_FILE, index=False)
    for key, df in tables.items():
        (df if len(df.columns) else pd.DataFrame(columns=["metric"])).to_csv(
            out / TABLE_FILES[key], index=False
        )
    (out / TABLES_MD).write_text(render_tables(tables, config, driver) + "\n")
    _write_figure(out / FIGURE_FILE, _pick(figure, figure_frames), names, config)
    return result


def _routes(loaded_suite: Any, max_routes: int | None) -> list[tuple[str, Any]]:
    routes = [(str(rid), req) for rid, req in loaded_suite.routes]
    return routes[:max_routes] if max_routes is not None else routes


Frames = list[tuple[list[dict[str, Any]], _FigureFrame]]  # a run's sampled frames: rows per agent, figure


def _drive_runs(
    env_config: dict[str, Any],
    routes: list[tuple[str, Any]],
    seeds: list[int],
    drives: list[tuple[_Loaded, list[_Loaded]]],
    max_steps: int,
    stride: int,
    config: InterpretConfig,
    progress: bool,
) -> list[Frames]:
    """Every (who drives, who is scored) run of every route x seed, in that order: each run's frames."""
    from tqdm import tqdm

    runs: list[Frames] = []
    env = make_env(env_config)
    bar = tqdm(
        total=len(drives) * len(routes) * len(seeds) * max_steps,
        unit="step",
        desc="interpret",
        disable=not progress,
    )
    try:
        for index, (route_id, request) in enumerate(routes):
            for seed in seeds:
                for who, scored in drives:
                    runs.append(
                        _drive_route(
                            env, index, route_id, request, seed, scored, who, max_steps, stride, config, bar
                        )
                    )
    finally:
        bar.close()
        env.close()
    return runs


def _drive_own(task: tuple[Any, ...]) -> list[Frames]:
    """A worker's task: one agent (its spec path) on its own runs of every route x seed."""
    spec_path, suite, max_routes, seeds, env_config, max_steps, stride, config = task
    from dtcp_bench.world.suite import load_suite

    loaded = _Loaded(*load_agent(spec_path))
    routes = _routes(load_suite(suite), max_routes)
    return _drive_runs(env_config, routes, seeds, [(loaded, [loaded])], max_steps, stride, config, False)


def _drive_own_parallel(tasks: list[tuple[Any, ...]], workers: int, progress: bool) -> list[Frames]:
    """:func:`_drive_own` of every agent in a process pool, its runs put back in the serial order (route,
    then seed, then agent)."""
    from tqdm import tqdm

    from dtcp_bench.rollout.workers import single_threaded_pool

    pool = single_threaded_pool(min(workers, len(tasks)), None, ())
    try:
        runs = pool.imap(_drive_own, tasks)
        per_agent = list(tqdm(runs, total=len(tasks), unit="agent", desc="interpret", disable=not progress))
    except BaseException:
        pool.terminate()
        raise
    else:
        pool.close()
    finally:
        pool.join()
    n_runs = len(per_agent[0])
    return [agent_runs[i] for i in range(n_runs) for agent_runs in per_agent]


class _Panel:
    """The agent a route run of the interpretation drives with: every scored agent ``act``s on every
    observation (its PID and fusion state evolve as when it drives), every ``stride``-th frame is scored,
    and the driver's action moves the ego (the driver may be one of the scored agents)."""

    def __init__(
        self,
        env: Any,
        students: list[_Loaded],
        driving: _Loaded,
        stride: int,
        config: InterpretConfig,
        label: tuple[str, int, str, str],
        bar: Any,
    ) -> None:
        self.env, self.students, self.driving = env, students, driving
        self.stride, self.config, self.label, self.bar = stride, config, label, bar
        self.separate_driver = all(driving is not s for s in students)
        self.frames: list[tuple[list[dict[str, Any]], _FigureFrame]] = []
        self.steps = 0

    def reset(self, seed: int | None = None) -> None:
        for loaded in [*self.students, self.driving] if self.separate_driver else self.students:
            loaded.agent.reset(seed=seed)

    def act(self, obs: dict[str, Any]) -> Any:
        students, driving = self.students, self.driving
        actions = {s.spec.name: s.agent.act(_agent_obs(obs, s.spec)) for s in students}
        if self.steps % self.stride == 0:
            route_id, seed, town, weather = self.label
            unwrapped = self.env.unwrapped
            scored = _score_frame(
                obs, unwrapped, students, self.config, route_id, seed, self.steps, town, weather
            )
            self.frames.append(scored)
        if self.separate_driver:
            action = driving.agent.act(_agent_obs(obs, driving.spec))
        else:
            action = actions[driving.spec.name]
        self.steps += 1
        self.bar.update(1)
        return action


def _result(
    config: InterpretConfig,
    students: list[_Loaded],
    driver: dict[str, Any],
    suite: Any,
    n_routes: int,
    run: dict[str, Any],
    table: pd.DataFrame,
    summary: dict[str, Any],
    rows: list[dict[str, Any]],
) -> dict[str, Any]:
    """What ``interpret.json`` holds: the run's identity, every number and every frame's row."""
    from dtcp_bench.world.suite import suite_hash

    names = [s.spec.name for s in students]
    return {
        "format": INTERPRET_FORMAT,
        "config": config.to_dict(),
        "definitions": metrics.DEFINITIONS,
        "agents": [s.spec.identity() for s in students],
        "driver": driver,
        "suite": {
            "name": suite.name,
            "hash": suite_hash(suite),
            "path": str(suite.path) if suite.path is not None else None,
            "n_routes": n_routes,
        },
        "seeds": run["seeds"],
        "max_steps": run["max_steps"],
        "stride": run["stride"],
        "env_config": run["env_config"],
        "env_config_hash": canonical_hash(run["env_config"]),
        "versions": package_versions(),
        "n_frames": len(table) // max(len(names), 1),  # per agent (its own runs' frames under driver=own)
        "n_frames_by_agent": {n: int((table["agent"] == n).sum()) if len(table) else 0 for n in names},
        **summary,
        "frames": rows,
    }


def _check_options(
    agent_specs: Sequence[str | Path],
    seeds: list[int],
    max_steps: int,
    stride: int,
    max_routes: int | None,
    figure_frames: int,
) -> None:
    """Refuse options :func:`interpret` cannot run with, naming the option."""
    if not agent_specs:
        raise ConfigError(None, "agents", "at least one agent spec", list(agent_specs))
    check_seeds(seeds)
    for key, value in (("max_steps", max_steps), ("stride", stride)):
        if int(value) < 1:
            raise ConfigError(None, key, "an integer >= 1", value)
    if max_routes is not None and max_routes < 1:
        raise ConfigError(None, "max_routes", "an integer >= 1", max_routes)
    if figure_frames < 0:
        raise ConfigError(None, "figure_frames", "an integer >= 0", figure_frames)


def _drive_route(
    env: Any,
    index: int,
    route_id: str,
    request: Any,
    seed: int,
    students: list[_Loaded],
    driving: _Loaded,
    max_steps: int,
    stride: int,
    config: InterpretConfig,
    bar: Any,
) -> list[tuple[list[dict[str, Any]], _FigureFrame]]:
    """Drive one route run for ``max_steps`` steps or until the env ends it (the leaderboard's route end
    does not cut the sample short); per sampled frame, one row per agent and the figure's material."""
    everyone = [*students, driving]
    privileged = any(s.spec.privileged for s in everyone)
    wrapped = PrivilegedObservation(env, bev=any(s.spec.bev for s in everyone)) if privileged else env
    label = (route_id, seed, "", "")
    panel = _Panel(wrapped, students, driving, stride, config, label, bar)

    def name_frames(world: Any) -> None:  # town and weather are known once the route is built
        if panel.steps == 0:
            town = world.town.name if world.town is not None else ""
            panel.label = (route_id, seed, town, world.weather.value)

    result = drive(
        wrapped,
        panel,
        route_id=route_id,
        index=index,
        seed=episode_seed(index, seed),
        options={"route": request},
        on_step=name_frames,
        until="env",
        max_steps=max_steps,
    )
    if result.error is not None:
        raise result.error
    if result.failure is not None:  # the driver's action was malformed
        message = result.failure["message"]
        raise InterpretError(f"driver {driving.spec.name!r} on route {route_id}: {message}")
    bar.total -= max_steps - panel.steps  # a route that ended early counts only its steps
    bar.refresh()
    return panel.frames


def _score_frame(
    obs: dict[str, Any],
    unwrapped: Any,
    students: list[_Loaded],
    config: InterpretConfig,
    route_id: str,
    seed: int,
    step: int,
    town: str,
    weather: str,
) -> tuple[list[dict[str, Any]], _FigureFrame]:
    frame = unwrapped.camera_frame()
    if not np.array_equal(frame.rgb, obs["image"]):
        raise InterpretError(f"route {route_id} step {step}: the camera frame is not the observed image")
    size = frame.semantic.shape
    truth = metrics.category_masks(frame.semantic, frame.instance, config.gt_mask, config.light_truth)
    base = {"route_id": route_id, "seed": seed, "step": step, "town": town, "weather": weather}
    rows: list[dict[str, Any]] = []
    cams: dict[str, np.ndarray] = {}
    steers: dict[str, tuple[float, float]] = {}
    for loaded in students:
        debug = _debug(loaded)
        name = loaded.spec.name
        cam = metrics.eigencam(np.asarray(debug["feature_map"]), config.eigencam)
        cam_up = metrics.saliency_map(cam, size, config.eigencam)
        steer = (float(debug["steer_ctrl"]), float(debug["steer_traj"]))
        row = {**base, "agent": name, "steer_ctrl": steer[0], "steer_traj": steer[1]}
        row.update(metrics.frame_metrics(cam_up, frame.semantic, frame.instance, config, truth))
        rows.append(row)
        cams[name] = cam.astype(np.float32)
        steers[name] = steer
    label = f"{route_id} s{seed} t{step} ({town}, {weather})"
    return rows, _FigureFrame(label, np.asarray(frame.rgb).copy(), truth[metrics.OVERALL], cams, steers)


def _pick(frames: list[_FigureFrame], k: int) -> list[_FigureFrame]:
    """``k`` frames evenly spread over the run, from those with an infraction-related object when enough."""
    with_objects = [f for f in frames if f.truth.any()]
    pool = with_objects if len(with_objects) >= k else frames
    if k <= 0 or not pool:
        return []
    idx = np.unique(np.linspace(0, len(pool) - 1, min(k, len(pool))).round().astype(int))
    return [pool[i] for i in idx]


def render_tables(tables: dict[str, pd.DataFrame], config: InterpretConfig, driver: str = "own") -> str:
    """The markdown of Table 3, the concept table and Table 4, each with the definitions that produced it."""
    words = config.phrases()
    frames = (
        "each agent on the frames of its own runs"
        if driver == "own"
        else f"every agent on the same frames ({driver} drives)"
    )
    saliency = f"Saliency: {words['cam']}; {words['mask']}; frames: {frames}."
    parts = [
        f"Definitions: {config.describe()}.",
        "",
        "## Table 3: Shared Interest (mean over frames)",
        "",
        f"{saliency} Ground truth: {config.gt_mask} masks of the renderer's instances; traffic lights = "
        f"{words['lights']}.",
        "",
        metrics.to_markdown(tables["shared_interest"]),
        "",
        "## Concept IoU (road, roadline, sidewalk)",
        "",
        f"{saliency} Concepts: the renderer's exact semantic pixels.",
        "",
        metrics.to_markdown(tables["concepts"]),
        "",
        f"## Table 4: saliency-steering Pearson correlation (primary statistic: {config.statistic})",
        "",
        f"{saliency} Statistic per frame: {config.statistic} (the others follow); Fisher's z against the "
        "first agent.",
        "",
        metrics.to_markdown(tables["correlation"]),
    ]
    if not tables["methods"].empty:
        methods = tables["methods"]
        sizes = ", ".join(f"{g} {n}" for g, n in metrics.method_sizes(methods).items())
        parts += [
            "",
            "## Over training seeds: each method's mean, and each method against the first",
            "",
            f"{saliency} Units: the agents ({sizes}); an agent's value is its mean over its frames, all "
            "towns (Tables 3 and 4; for the r rows its correlation over them). SD over agents; the "
            f"difference of means with a 95 % percentile bootstrap CI ({metrics.METHODS_N_BOOT:,} draws, "
            "each method's agents resampled on their own; with n agents a side its standard error is about "
            "√((n − 1) / n) of the usual one, so it is narrow for few agents) and the two-sided Mann–Whitney "
            "p, then that p adjusted by Holm over the table's metrics (one family per comparison). "
            f"{metrics.design_floor(methods)} Table 4's statistic: {config.statistic}. A GTC difference is "
            "read beside the salient fraction: a larger mask covers more of any object.",
            "",
            metrics.to_markdown(tables["methods"]),
        ]
    return "\n".join(parts)


def _write_figure(path: Path, frames: list[_FigureFrame], agents: list[str], config: InterpretConfig) -> None:
    """Rows = frames; columns = the camera image (ground truth outlined), then each agent's EigenCam overlay
    (its saliency mask outlined)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_rows, n_cols = max(len(frames), 1), 1 + len(agents)
    fig, axes = plt.subplots(
        n_rows, n_cols, figsize=(FIGURE_CELL * n_cols, FIGURE_CELL * n_rows + 0.4), squeeze=False
    )
    for ax in axes.ravel():
        ax.set_axis_off()
    if not frames:
        axes[0, 0].text(0.5, 0.5, "no frames sampled", ha="center", va="center")
    for r, f in enumerate(frames):
        ax = axes[r, 0]
        ax.imshow(f.image)
        if f.truth.any():
            ax.contour(f.truth.astype(float), levels=[0.5], colors="cyan", linewidths=0.8)
        ax.set_title(f.label, fontsize=6)
        for c, name in enumerate(agents, start=1):
            ax = axes[r, c]
            if name not in f.cams:  # driver=own: the frame is another agent's run
                ax.text(0.5, 0.5, "another agent's run", ha="center", va="center", fontsize=6)
                continue
            cam_up = metrics.saliency_map(f.cams[name], f.image.shape[:2], config.eigencam)
            ax.imshow(f.image)
            ax.imshow(cam_up, cmap="jet", alpha=OVERLAY_ALPHA, vmin=0.0, vmax=1.0)
            mask = metrics.saliency_mask(cam_up, config)
            if mask.any() and not mask.all():
                ax.contour(mask.astype(float), levels=[0.5], colors="white", linewidths=0.6)
            ctrl, traj = f.steers[name]
            ax.set_title(f"{name}: steer ctrl {ctrl:+.2f} traj {traj:+.2f}", fontsize=6)
    fig.suptitle("EigenCam (layer 4); cyan: ground truth, white: saliency mask", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
