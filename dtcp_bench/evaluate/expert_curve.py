"""The Roach expert's learning curve: checkpoints of one training run driven on a suite (DS, RC, IP, the
ends of its route runs) beside the run's own TensorBoard curves (episode return, reward parts, the share of
each termination), in one table, one PNG and TensorBoard.

Files, for ``RUN`` and suite ``S``:

* ``RUN/curve/S/<point>/``: the evaluator's results of each point (resumable: a rerun drives only what
  is missing; a changed checkpoint is refused by the evaluator's hashes);
* ``RUN/curve/S.csv``: one row per point (``point``, ``ppo_steps``, ``ds``, ``rc``, ``ip``, the route
  runs by status ``runs_<status>``, the infraction counts ``n_<kind>`` and their per-km rates
  ``per_km_<kind>``);
* ``RUN/curve/S.png``: DS / RC / IP against PPO env steps, return, reward parts and termination shares;
* ``RUN/tb/curve_S/``: the same DS / RC / IP as TensorBoard scalars (``curve/S_ds`` ...) at each point's
  PPO step, so they sit beside PPO's own curves.

The points come from the caller (:func:`dtcp_bench.experts.roach.train.curve_points`): this module drives
agent specs and never imports the experts.
"""

from __future__ import annotations

import logging
import re
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from dtcp_bench.fileio import atomic_write_text

log = logging.getLogger(__name__)

CURVE_DIR = "curve"
TB_DIR = "tb"
TB_PREFIX = "ppo"  # SB3's tb_log_name folders (ppo_1, ...)
SCORE_COLUMNS = ("ds", "rc", "ip")
SMOOTH_ROLLOUTS = 5  # the training curves are drawn as a running mean over this many logged rollouts


@dataclass(frozen=True)
class CurvePoint:
    """One policy on the curve: ``name`` (its results folder), ``ppo_steps`` (PPO env steps it has had) and
    the agent ``spec`` that drives it."""

    name: str
    ppo_steps: int
    spec: Path


def status_slug(status: str) -> str:
    """A leaderboard status as a column name: "Failed - Agent got blocked" → "agent_got_blocked"."""
    slug = re.sub(r"[^a-z0-9]+", "_", status.lower()).strip("_")
    return slug.removeprefix("failed_") or "unknown"


def _row(point: CurvePoint, summary: dict[str, Any]) -> dict[str, Any]:
    record = summary.get("_checkpoint", {}).get("global_record", {}) or {}
    scores = record.get("scores", {})
    statuses: dict[str, int] = {}
    for entry in summary.get("_checkpoint", {}).get("records", []):
        status = status_slug(str(entry.get("status", "unknown")))
        statuses[status] = statuses.get(status, 0) + 1
    return {
        "point": point.name,
        "ppo_steps": point.ppo_steps,
        "ds": float(scores.get("score_composed", 0.0)),
        "rc": float(scores.get("score_route", 0.0)),
        "ip": float(scores.get("score_penalty", 0.0)),
        "route_runs": sum(statuses.values()),
        **{f"runs_{k}": v for k, v in sorted(statuses.items())},
        **{f"n_{k}": int(v) for k, v in (record.get("infraction_counts") or {}).items()},
        **{
            f"per_km_{k}": float(v)
            for k, v in ((record.get("infractions_per_km") or {}).get("per_km") or {}).items()
        },
    }


def expert_curve(
    run_dir: str | Path,
    points: Sequence[CurvePoint],
    suite: str | Path = "select",
    seeds: Sequence[int] = (0,),
    workers: int = 1,
    max_routes: int | None = None,
    progress: bool = True,
) -> pd.DataFrame:
    """Drive every point on ``suite`` × ``seeds``; write the table, the PNG and the TensorBoard scalars."""
    from dtcp_bench.evaluate.runner import evaluate

    run = Path(run_dir)
    label = Path(str(suite)).stem
    folder = run / CURVE_DIR / label
    rows = []
    for point in sorted(points, key=lambda p: p.ppo_steps):
        log.info("curve: %s (%d PPO steps) on %s", point.name, point.ppo_steps, label)
        summary = evaluate(
            point.spec,
            suite,
            list(seeds),
            folder / point.name,
            workers=workers,
            resume=True,
            max_routes=max_routes,
            progress=progress,
            tags={"ppo_steps": point.ppo_steps, "curve_point": point.name},
        )
        rows.append(_row(point, summary))
    table = pd.DataFrame(rows)
    for column in [c for c in table.columns if c.startswith("runs_")]:
        table[column] = table[column].fillna(0).astype(int)
    atomic_write_text(run / CURVE_DIR / f"{label}.csv", table.to_csv(index=False))
    _write_tensorboard(run / TB_DIR / f"curve_{label}", table, label)
    plot_expert_curve(table, read_training_scalars(run / TB_DIR), run / CURVE_DIR / f"{label}.png", label)
    return table


def _write_tensorboard(folder: Path, table: pd.DataFrame, label: str) -> None:
    """The points as scalars; the folder is rewritten whole, so a rerun never duplicates a point."""
    from torch.utils.tensorboard import SummaryWriter

    shutil.rmtree(folder, ignore_errors=True)
    writer = SummaryWriter(str(folder))
    for row in table.itertuples(index=False):
        for column in SCORE_COLUMNS:
            writer.add_scalar(f"curve/{label}_{column}", float(getattr(row, column)), int(row.ppo_steps))
    writer.close()


def read_training_scalars(tb_dir: str | Path) -> pd.DataFrame:
    """Every scalar PPO logged under ``tb_dir/ppo_*`` as a long table (tag, step, value, wall_time [s since
    the epoch]). A step logged twice
    (a resumed run appends to its folder; a restart without ``--resume`` opens ``ppo_<n+1>``) keeps the
    value written last: the later folder's, else the later event."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    frames = []
    folders = sorted(
        (p for p in Path(tb_dir).glob(f"{TB_PREFIX}_*") if p.is_dir()),
        key=lambda p: int(p.name.rsplit("_", 1)[-1]) if p.name.rsplit("_", 1)[-1].isdigit() else 0,
    )
    for order, folder in enumerate(folders):
        events = EventAccumulator(str(folder), size_guidance={"scalars": 0})
        events.Reload()
        for tag in events.Tags().get("scalars", []):
            frames.append(
                pd.DataFrame(
                    [
                        (tag, e.step, e.value, e.wall_time, order, i)
                        for i, e in enumerate(events.Scalars(tag))
                    ],
                    columns=["tag", "step", "value", "wall_time", "order", "seq"],
                )
            )
    if not frames:
        return pd.DataFrame(columns=["tag", "step", "value", "wall_time"])
    long = pd.concat(frames).sort_values(["tag", "step", "order", "seq"])
    last = long.drop_duplicates(["tag", "step"], keep="last")
    return last.drop(columns=["order", "seq"]).reset_index(drop=True)


def plot_expert_curve(table: pd.DataFrame, scalars: pd.DataFrame, path: Path, label: str) -> Path:
    """Four panels against PPO env steps: the suite's DS / RC / IP; the mean episode return; the mean
    reward parts per episode; the share of each episode end (from ``roach/end_*``)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 7))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True)
    ax = axes[0, 0]
    ax.plot(table["ppo_steps"], table["ds"], "o-", label="DS")
    ax.plot(table["ppo_steps"], table["rc"], "s--", label="RC")
    ax.plot(table["ppo_steps"], 100 * table["ip"], "^:", label="IP × 100")
    ax.set(title=f"driving on {label}", ylabel="score", ylim=(0, 105))
    ax.legend(loc="lower right")

    def lines(axis: Any, prefix: str, title: str, ylabel: str, strip: str, fill: bool = False) -> None:
        """The tags under ``prefix`` as a mean over SMOOTH_ROLLOUTS logged rollouts; ``fill``: a tag not
        logged at a step where another was is 0 there (an end that did not happen)."""
        chosen = scalars[scalars["tag"].str.startswith(prefix)] if len(scalars) else scalars
        if not len(chosen):
            axis.text(0.5, 0.5, "no TensorBoard scalars", ha="center", va="center", transform=axis.transAxes)
        else:
            wide = chosen.pivot_table(index="step", columns="tag", values="value").sort_index()
            wide = wide.fillna(0.0) if fill else wide
            smooth = wide.rolling(SMOOTH_ROLLOUTS, min_periods=1).mean()
            for tag in smooth.columns:
                axis.plot(smooth.index, smooth[tag], label=str(tag)[len(strip) :] or str(tag))
            axis.legend(fontsize=7, loc="best")
        axis.set(title=f"{title} ({SMOOTH_ROLLOUTS}-rollout mean)", ylabel=ylabel)

    lines(axes[0, 1], "rollout/ep_rew_mean", "episode return", "return", "rollout/")
    lines(axes[1, 0], "roach/part_", "reward parts per episode", "sum per episode", "roach/part_")
    lines(axes[1, 1], "roach/end_", "episode ends", "share of episodes", "roach/end_", fill=True)
    for axis in axes[1]:
        axis.set_xlabel("PPO env steps")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, metadata={"Software": None})
    return path
