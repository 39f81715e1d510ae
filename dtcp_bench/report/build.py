"""``build_report``: results folders → report.md, tables (CSV + LaTeX), figures (PNG) and stats.json.

Reads only results files (never simulates); the same folders, ``n_boot`` and ``seed`` give the same files.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pandas as pd

from dtcp_bench.errors import ConfigError
from dtcp_bench.report import diagnostics, plots, stats, tables
from dtcp_bench.report.analysis import DEFAULT_BASELINE, DEFAULT_TREATMENT, Analysis, analyse, display_name
from dtcp_bench.report.load import RunInfo, load_runs

log = logging.getLogger(__name__)

REPORT_FORMAT = "dtcp-report-v1"
REPORT_FILE = "report.md"
STATS_FILE = "stats.json"
TABLES_DIR = "tables"
FIGURES_DIR = "figures"
DTCP_PRESET_LAMBDA = 5e-5  # dtcp_bench.models.config.DTCP_DIVERSITY_WEIGHT (not imported: it pulls torch)


def _clean(obj: Any) -> Any:
    """JSON-ready: NaN/inf → None, numpy and pandas scalars → Python, tuples → lists."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if obj is pd.NA or obj is None:
        return None
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _records(table: pd.DataFrame) -> list[dict[str, Any]]:
    return [_clean(r) for r in table.to_dict(orient="records")]


def _runs_table(runs: Iterable[RunInfo]) -> pd.DataFrame:
    runs = list(runs)
    learned = any(r.demonstrator for r in runs)  # the column only where a study recorded it
    rows = [
        {
            "Folder": r.folder,
            "Method": display_name(r.method),
            **({"Learned from": r.demonstrator or "—"} if learned else {}),
            "Train seed": "expert" if r.train_seed is None else str(r.train_seed),
            "Suite": r.suite,
            "Eval seeds": ",".join(str(s) for s in r.eval_seeds),
            "Finished": f"{r.n_finished} / {r.n_expected}",
        }
        for r in runs
    ]
    return pd.DataFrame(rows)


def _section(title: str, body: str) -> str:
    return f"## {title}\n\n{body.rstrip()}\n"


def _write_table(out: Path, name: str, numeric: pd.DataFrame, shown: pd.DataFrame, caption: str) -> None:
    (out / TABLES_DIR).mkdir(parents=True, exist_ok=True)
    numeric.to_csv(out / TABLES_DIR / f"{name}.csv", index=False)
    (out / TABLES_DIR / f"{name}.tex").write_text(tables.to_latex(shown, caption, f"tab:{name}"))


def _render(
    runs: tuple[RunInfo, ...],
    analysis: Analysis,
    shown: dict[str, pd.DataFrame],
    figures: dict[str, str],
    n_folders: int,
) -> str:
    c = analysis.comparison
    la, lb = display_name(c.a), display_name(c.b)
    parts = [
        f"# {la} vs {lb}: evaluation report\n",
        f"From {n_folders} results folder(s), read only (nothing was simulated). "
        f"Bootstrap: {analysis.n_boot} replicates, seed {analysis.seed}.\n",
        _section("Verdict", c.verdict.sentence),
    ]
    inputs = tables.to_markdown(shown["runs"])
    incomplete = [r for r in runs if not r.complete]
    if incomplete:
        inputs += "\n**Incomplete folders** (fewer finished route runs than routes x evaluation seeds):\n\n"
        inputs += "".join(f"- {r.folder}: {r.n_finished} of {r.n_expected}\n" for r in incomplete)
    dropped = [(m.label, d) for m in analysis.methods for d in m.dropped]
    if dropped:
        inputs += "\n**Left out of the statistics** (they need a complete grid):\n\n"
        inputs += "".join(f"- {label}: {d}\n" for label, d in dropped)
    parts.append(_section("Inputs", inputs))
    parts.append(
        _section(
            "Table 1: driving score, route completion, infraction penalty",
            tables.to_markdown(shown["scores"]) + "\n" + tables.SPREAD_NOTE,
        )
    )
    parts.append(
        _section(
            "Table 2: infractions per km",
            tables.to_markdown(shown["infractions"]) + "\n" + tables.PER_KM_NOTE,
        )
    )
    parts.append(_section("DS per town", tables.to_markdown(shown["ds_by_town"]) + "\n" + tables.SPREAD_NOTE))
    parts.append(
        _section("DS per weather", tables.to_markdown(shown["ds_by_weather"]) + "\n" + tables.SPREAD_NOTE)
    )
    method_notes = "".join(
        f"- {line}\n"
        for line in (
            "Mean CIs: hierarchical bootstrap (training seeds, then routes, with replacement; evaluation "
            f"seeds averaged within route), percentile, {analysis.n_boot} replicates.",
            f"{la} − {lb}: per route, each method averaged over its training and evaluation seeds; bootstrap "
            "over routes and, independently, each method's training seeds. Wilcoxon and t-test p treat "
            "routes as the paired units and ignore training-seed spread.",
            f"P({la} > {lb}): over all pairs of training runs (run mean DS), ties count 0.5 "
            "(Agarwal et al. 2021).",
            "Variance split: two-way random-effects ANOVA (method of moments, clipped at 0) of the mean DS "
            "of each (training seed, evaluation seed).",
            f"{stats.MDE_FORMULA}.",
        )
    )
    if c.available:
        method_notes = (
            f"- {la} − {lb} is paired on the {len(c.routes)} route(s) both finished in every run.\n"
            + method_notes
        )
    parts.append(_section("Statistics", tables.to_markdown(shown["statistics"]) + "\n" + method_notes))
    if "design_plan" in shown:
        plan = c.plan
        parts.append(
            _section(
                f"How large a study must be to detect {plan.target:g} DS",
                f"Planned MDE [DS] of {la} − {lb} (α={plan.alpha:g} two-sided, power {plan.power:g}) "
                "against training seeds per method (rows) and routes (columns):\n\n"
                + tables.to_markdown(shown["design_plan"])
                + "\n"
                + tables.design_plan_note(plan)
                + f"\n\n- {stats.PLAN_FORMULA}.\n",
            )
        )
    if "diversity_sweep" in shown:
        parts.append(
            _section(
                "λ_div sweep (DTCP's diversity weight; TCP is λ = 0)",
                tables.to_markdown(shown["diversity_sweep"]) + "\n" + tables.SPREAD_NOTE,
            )
        )
    figs = "".join(f"![{name}]({rel})\n\n" for name, rel in figures.items())
    if not c.available:
        figs += f"No paired-difference figure: {c.note}.\n"
    parts.append(_section("Figures", figs))
    return "\n".join(parts)


SWEEP_METHOD = re.compile(r"^dtcp_l(?P<lam>[0-9.eE+-]+)$")


def diversity_sweep_table(scores: pd.DataFrame) -> pd.DataFrame | None:
    """Rows of Table 1 that belong to the λ_div sweep (methods ``dtcp_l{λ}``, plus ``dtcp`` at the preset
    5e-5 and ``tcp`` at 0), sorted by λ; None when the results hold no sweep run."""
    rows = []
    for _, row in scores.iterrows():
        method = str(row["method"])
        match = SWEEP_METHOD.match(method)
        if match:
            lam = float(match.group("lam"))
        elif method == "dtcp":
            lam = DTCP_PRESET_LAMBDA
        elif method == "tcp":
            lam = 0.0
        else:
            continue
        rows.append({"lambda_div": lam, **{k: row[k] for k in scores.columns}})
    if not any(SWEEP_METHOD.match(str(m)) for m in scores["method"]):
        return None
    return pd.DataFrame(rows).sort_values("lambda_div", ascending=False).reset_index(drop=True)


def format_diversity_sweep(sweep: pd.DataFrame) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "λ_div": [f"{v:g}" for v in sweep["lambda_div"]],
            "Method": sweep["label"],
            "DS": [f"{m:.2f} ± {s:.2f}" for m, s in zip(sweep["ds_mean"], sweep["ds_std"], strict=True)],
            "RC": [f"{m:.2f} ± {s:.2f}" for m, s in zip(sweep["rc_mean"], sweep["rc_std"], strict=True)],
            "IP": [f"{m:.3f} ± {s:.3f}" for m, s in zip(sweep["ip_mean"], sweep["ip_std"], strict=True)],
            "Runs": sweep["runs"],
        }
    )


def _interpret_section(folder: Path, out: Path) -> str:
    """The interpretability tables of ``dtcp-bench interpret``'s output, and its figure copied beside the
    report's own."""
    import shutil

    tables_md = folder / "interpret_tables.md"
    if not tables_md.exists():
        return _section(
            "Interpretability", f"No interpretability results in {folder} (no interpret_tables.md)."
        )
    body = tables_md.read_text()
    # demote its headings below this section's
    body = "\n".join(("##" + line) if line.startswith("#") else line for line in body.splitlines())
    figure = folder / "eigencam.png"
    if figure.exists():
        (out / FIGURES_DIR).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(figure, out / FIGURES_DIR / "eigencam.png")
        body += f"\n\n![eigencam]({FIGURES_DIR}/eigencam.png)\n"
    return _section("Interpretability (the paper's Tables 3 and 4)", body)


def _diagnostics_sections(
    frame: pd.DataFrame, diag: dict[str, Any], out: Path, n_boot: int, seed: int
) -> tuple[str, dict[str, Any]]:
    """Markdown of the camera ablation, open-loop metrics, learning curve and the study's notes (what
    differs from the paper), with their tables and figure written under ``out``; and their numbers."""
    parts, numbers = [], {}
    ablation = diagnostics.camera_ablation(frame, n_boot=min(n_boot, 2000), seed=seed)
    if ablation is not None:
        shown = ablation.copy()
        shown["camera worth [DS]"] = [
            f"{m:+.1f} [{lo:+.1f}, {hi:+.1f}]"
            for m, lo, hi in zip(
                ablation["camera worth [DS]"], ablation["low"], ablation["high"], strict=True
            )
        ]
        shown = shown.drop(columns=["low", "high"]).round(1)
        _write_table(out, "camera_ablation", ablation, shown, "DS with and without the camera.")
        parts.append(
            _section(
                "Camera ablation: what the image is worth",
                tables.to_markdown(shown)
                + "\nThe same students driven with every camera image at the normalisation mean (an all-zero "
                "input tensor), on the same routes and evaluation seeds: the difference is what they take "
                "from the camera; 95% bootstrap interval over routes and training seeds.\n",
            )
        )
        numbers["camera_ablation"] = _records(ablation)
    open_loop = diagnostics.open_loop_table(diag.get("train_runs", {}))
    if open_loop is not None:
        _write_table(out, "open_loop", open_loop, open_loop, "Open-loop metrics on held-out episodes.")
        parts.append(
            _section(
                "Open-loop metrics (held-out training episodes)",
                tables.to_markdown(open_loop)
                + "\nPer run, the epoch of its selected checkpoint, on the episodes it held out; mean ± std "
                "over runs. Control metrics are the decoded control branch's; brake recall counts the frames "
                "where the expert brakes (brake > 0.1) and the student's control branch does too, per the "
                "rule-based expert's binding reason; go recall: standstill frames where the expert moves "
                "off and the student gives throttle.\n",
            )
        )
        numbers["open_loop"] = _records(open_loop)
    curve_info = diag.get("curve")
    if curve_info:
        curve = diagnostics.learning_curve(curve_info["run"], curve_info.get("points", {}))
        if curve is not None:
            _write_table(out, "learning_curve", curve, curve.round(3), "Learning curve of one run.")
            name = Path(curve_info["run"]).name
            fig = diagnostics.plot_learning_curve(
                curve, out / FIGURES_DIR / "learning_curve.png", f"learning curve: {name}"
            )
            parts.append(
                _section(
                    f"Learning curve ({name})",
                    tables.to_markdown(curve.round(3))
                    + "\nDS: the checkpoint of that epoch driven on the evaluation suite (closed loop); the "
                    "other columns are the run's validation figures of each epoch (open loop).\n\n"
                    f"![learning curve]({fig.relative_to(out).as_posix()})\n",
                )
            )
            numbers["learning_curve"] = _records(curve)
    notes = diag.get("notes")
    if notes:
        parts.append(_section("What differs from the paper", "".join(f"- {n}\n" for n in notes)))
    return "\n".join(parts), numbers


def _report_tables(
    frame: pd.DataFrame, analysis: Analysis, runs: Iterable[RunInfo], a: str, b: str
) -> tuple[dict[str, Any], dict[str, Any], dict[str, str]]:
    """(numeric tables, the same as shown, captions) by table name; the diversity sweep when there is one."""
    numeric = {
        "scores": tables.scores_table(frame),
        "infractions": tables.infractions_table(frame),
        "ds_by_town": tables.breakdown_table(frame, "town"),
        "ds_by_weather": tables.breakdown_table(frame, "weather"),
        "statistics": tables.statistics_table(analysis),
        "runs": _runs_table(runs),
    }
    plan = tables.design_plan_table(analysis.comparison.plan)
    if not plan.empty:
        numeric["design_plan"] = plan
    sweep = diversity_sweep_table(numeric["scores"])
    if sweep is not None:
        numeric["diversity_sweep"] = sweep
    shown = {
        "scores": tables.format_scores_table(numeric["scores"]),
        "infractions": tables.format_infractions_table(numeric["infractions"]),
        "ds_by_town": tables.format_breakdown_table(numeric["ds_by_town"], "town"),
        "ds_by_weather": tables.format_breakdown_table(numeric["ds_by_weather"], "weather"),
        "statistics": numeric["statistics"],
        "runs": numeric["runs"],
    }
    if "design_plan" in numeric:
        shown["design_plan"] = numeric["design_plan"].map(
            lambda v: f"{v:.1f}" if isinstance(v, float) else str(v)
        )
    if sweep is not None:
        shown["diversity_sweep"] = format_diversity_sweep(sweep)
    captions = {
        "scores": f"Driving score, route completion, infraction penalty. {tables.SPREAD_NOTE}",
        "infractions": tables.PER_KM_NOTE,
        "ds_by_town": f"DS per town. {tables.SPREAD_NOTE}",
        "ds_by_weather": f"DS per weather. {tables.SPREAD_NOTE}",
        "statistics": f"Statistics of {display_name(a)} vs {display_name(b)}.",
        "runs": "Results folders.",
        "diversity_sweep": "DS, RC and IP against DTCP's diversity weight (TCP is 0).",
        "design_plan": "Planned minimum detectable DS difference against training seeds per method (rows) "
        "and routes (columns), from this study's variance components.",
    }
    return numeric, shown, captions


def _report_figures(analysis: Analysis, numeric: dict[str, Any], out: Path) -> dict[str, str]:
    """Draw the report's figures under ``out/figures``; name -> path relative to ``out``."""
    fig_dir = out / FIGURES_DIR
    figures = {
        "scores": plots.plot_scores(analysis, fig_dir / "scores.png"),
        "ds_by_town": plots.plot_breakdown(numeric["ds_by_town"], "town", fig_dir / "ds_by_town.png"),
        "ds_by_weather": plots.plot_breakdown(
            numeric["ds_by_weather"], "weather", fig_dir / "ds_by_weather.png"
        ),
    }
    if analysis.comparison.available:
        figures["paired_difference"] = plots.plot_paired_difference(
            analysis, fig_dir / "paired_difference.png"
        )
    return {name: p.relative_to(out).as_posix() for name, p in figures.items()}


def build_report(
    folders: Iterable[str | Path],
    out_dir: str | Path,
    n_boot: int = stats.DEFAULT_N_BOOT,
    seed: int = 0,
    a: str = DEFAULT_TREATMENT,
    b: str = DEFAULT_BASELINE,
    confidence: float = stats.DEFAULT_CONFIDENCE,
    interpret_dir: str | Path | None = None,
    diagnostics_info: dict[str, Any] | None = None,
) -> Path:
    """Write report.md, tables/*.csv, tables/*.tex, figures/*.png and stats.json under ``out_dir``.

    Returns the path of report.md. ``interpret_dir`` (the output of ``dtcp-bench interpret``) adds its
    tables (Shared Interest, concept IoU, saliency–steering correlation) and EigenCam figure, read as is.
    ``diagnostics_info`` (the study passes it): ``train_runs`` (method → training run folders, for the
    open-loop table), ``curve`` (``{"run": folder, "points": {name: {"epoch", "global_ds"}}}``) and
    ``notes`` (what differs from the paper); the camera ablation comes from blind rows in the results.

    ``a`` − ``b`` is the compared pair (methods as grouped by :func:`dtcp_bench.report.load.load_runs`:
    ``tags.method``, else the agent's name).
    """
    if n_boot < 1:
        raise ConfigError(None, "n_boot", "an integer >= 1", n_boot)
    if seed < 0:
        raise ConfigError(None, "seed", "an integer >= 0", seed)
    if not 0 < confidence < 1:
        raise ConfigError(None, "confidence", "a number in (0, 1)", confidence)
    folders = [Path(f) for f in folders]
    results = load_runs(folders)
    frame = results.frame
    if frame.empty:
        raise ConfigError(folders[0], "records.jsonl", "at least one finished route run", "none finished")
    analysis = analyse(frame, a, b, n_boot, seed, confidence)

    numeric, shown, captions = _report_tables(frame, analysis, results.runs, a, b)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name in numeric:
        _write_table(out, name, numeric[name], shown[name], captions[name])
    rel = _report_figures(analysis, numeric, out)

    diag_text, diag_numbers = _diagnostics_sections(frame, diagnostics_info or {}, out, n_boot, seed)
    payload = {
        "format": REPORT_FORMAT,
        "inputs": [r.to_dict() for r in results.runs],
        "analysis": analysis.to_dict(),
        "tables": {name: _records(t) for name, t in numeric.items() if name not in ("statistics", "runs")},
        "diagnostics": diag_numbers,
        "figures": rel,
    }
    (out / STATS_FILE).write_text(json.dumps(_clean(payload), indent=2, allow_nan=False) + "\n")
    report = out / REPORT_FILE
    text = _render(results.runs, analysis, shown, rel, len(folders))
    if diag_text:
        text += "\n" + diag_text
    if interpret_dir is not None:
        text += "\n" + _interpret_section(Path(interpret_dir), out)
    report.write_text(text)
    log.info("report written to %s", report)
    return report
