"""The paper-style tables as DataFrames (numeric, for CSV) and their markdown and LaTeX renderings.

Table 1: DS, RC, IP as mean ± std over training seeds (experts: over evaluation seeds); Table 2: infractions
per km (total count / total route-progress km); DS per town and per weather; the statistics block. The
markdown and LaTeX writers are small and local, so neither ``tabulate`` nor ``jinja2`` is needed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import pandas as pd

from dtcp_bench.report.analysis import METRIC_LABELS, METRICS, Analysis, display_name, method_order
from dtcp_bench.report.stats import DesignPlan
from dtcp_bench.scoring import INFRACTION_KEYS

INFRACTION_SHORT: dict[str, str] = {
    "collisions_pedestrian": "Ped. coll.",
    "collisions_vehicle": "Veh. coll.",
    "collisions_layout": "Layout coll.",
    "red_light": "Red light",
    "stop_infraction": "Stop sign",
    "outside_route_lanes": "Off-road",
    "route_dev": "Route dev.",
    "route_timeout": "Timeout",
    "vehicle_blocked": "Agent blocked",
}
PER_KM_NOTE = (
    "Infractions per km: total count over all runs / total route-progress km (sum of RC/100 x route length), "
    "the scorer's `per_km` variant. Off-road counts routes with any driving outside the route lanes (one "
    "event per route; its size enters IP as the factor 1 - off_pct/100)."
)
SPREAD_NOTE = (
    "mean ± std: std (ddof=1) over the per-training-seed means; experts (one training run): over the "
    "per-evaluation-seed means."
)


def _fmt(value: float, digits: int) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _pm(mean: float, std: float, digits: int) -> str:
    return f"{_fmt(mean, digits)} ± {_fmt(std, digits)}"


def _digits(metric: str) -> int:
    return 3 if metric == "ip" else 2


# ------------------------------------------------------------------------------------------------------------
# Per-run means
# ------------------------------------------------------------------------------------------------------------


def _spread(sub: pd.DataFrame, column: str) -> tuple[float, float, int, str]:
    """Mean and std (ddof=1) of the per-run means of ``column``: over training seeds when there are two or
    more, else over evaluation seeds. Returns (mean, std, n runs the std is over, what they are)."""
    seeds = sub["train_seed"].dropna().unique()
    key, over = ("train_seed", "training seeds") if len(seeds) >= 2 else ("eval_seed", "evaluation seeds")
    per_run = sub.groupby(key)[column].mean()
    std = float(per_run.std(ddof=1)) if len(per_run) >= 2 else math.nan
    return float(per_run.mean()), std, len(per_run), over


def scores_table(frame: pd.DataFrame) -> pd.DataFrame:
    """Table 1, numeric: per method (experts first), the mean and std of DS, RC and IP (see SPREAD_NOTE)."""
    rows: list[dict[str, Any]] = []
    for method in method_order(frame):
        sub = frame[frame["method"] == method]
        n_train = int(sub["train_seed"].dropna().nunique())
        row: dict[str, Any] = {
            "method": method,
            "label": display_name(method),
            "runs": max(n_train, 1),  # training runs; an expert is one
            "records": len(sub),
            "demonstrator": ", ".join(sorted({d for d in sub["demonstrator"] if d})),
        }
        for metric in METRICS:
            mean, std, n, over = _spread(sub, metric)
            row[f"{metric}_mean"], row[f"{metric}_std"] = mean, std
            row["std_over"], row["std_n"] = over, n
        rows.append(row)
    return pd.DataFrame(rows)


def format_scores_table(table: pd.DataFrame) -> pd.DataFrame:
    out = pd.DataFrame({"Method": table["label"]})
    for metric in METRICS:
        d = _digits(metric)
        out[METRIC_LABELS[metric]] = [
            _pm(m, s, d) for m, s in zip(table[f"{metric}_mean"], table[f"{metric}_std"], strict=True)
        ]
    if table["demonstrator"].astype(bool).any():  # which expert each student row learned from
        out["Learned from"] = [d or "—" for d in table["demonstrator"]]
    out["Runs"] = table["runs"].astype(str)
    out["± std over"] = [f"{n} {over}" for n, over in zip(table["std_n"], table["std_over"], strict=True)]
    return out


def infractions_table(frame: pd.DataFrame) -> pd.DataFrame:
    """Table 2, numeric: per method, total km and each infraction's total count / total km (NaN at 0 km)."""
    rows: list[dict[str, Any]] = []
    for method in method_order(frame):
        sub = frame[frame["method"] == method]
        km = float(sub["km"].sum())
        row: dict[str, Any] = {"method": method, "label": display_name(method), "km": km}
        for key in INFRACTION_KEYS:
            row[key] = float(sub[key].sum()) / km if km > 0 else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def format_infractions_table(table: pd.DataFrame) -> pd.DataFrame:
    out = pd.DataFrame({"Method": table["label"], "km": [_fmt(v, 2) for v in table["km"]]})
    for key in INFRACTION_KEYS:
        out[INFRACTION_SHORT[key]] = [_fmt(v, 3) for v in table[key]]
    return out


def breakdown_table(frame: pd.DataFrame, by: str, metric: str = "ds") -> pd.DataFrame:
    """Long numeric table: per method and value of ``by`` ("town" or "weather"), mean ± std of ``metric``."""
    rows: list[dict[str, Any]] = []
    groups = sorted(str(g) for g in frame[by].unique())
    for method in method_order(frame):
        sub = frame[frame["method"] == method]
        for group in groups:
            part = sub[sub[by].astype(str) == group]
            if part.empty:
                continue
            mean, std, n, over = _spread(part, metric)
            rows.append(
                {
                    "method": method,
                    "label": display_name(method),
                    by: group,
                    "mean": mean,
                    "std": std,
                    "std_n": n,
                    "std_over": over,
                    "records": len(part),
                }
            )
    return pd.DataFrame(rows, columns=["method", "label", by, "mean", "std", "std_n", "std_over", "records"])


def format_breakdown_table(table: pd.DataFrame, by: str, metric: str = "ds") -> pd.DataFrame:
    """Methods x values of ``by``; each cell "mean ± std" (empty where a method has no run there)."""
    if table.empty:
        return pd.DataFrame({"Method": []})
    labels = list(dict.fromkeys(table["label"]))
    groups = list(dict.fromkeys(sorted(table[by])))
    cells = {(r["label"], r[by]): _pm(r["mean"], r["std"], _digits(metric)) for _, r in table.iterrows()}
    out = pd.DataFrame({"Method": labels})
    for group in groups:
        out[group] = [cells.get((label, group), "") for label in labels]
    return out


# ------------------------------------------------------------------------------------------------------------
# The statistics block
# ------------------------------------------------------------------------------------------------------------


def _ci(low: float, high: float, digits: int = 2) -> str:
    return f"[{_fmt(low, digits)}, {_fmt(high, digits)}]"


def _p(value: float) -> str:
    if not math.isfinite(value):
        return "n/a"
    return f"{value:.4f}" if value >= 1e-4 else f"{value:.1e}"


def statistics_table(analysis: Analysis) -> pd.DataFrame:
    """One row per quantity: the bootstrap CIs of each method's mean, A − B, P(A > B), variance split, MDE."""
    pct = f"{100 * analysis.confidence:g}%"
    rows: list[dict[str, str]] = []

    def add(quantity: str, value: str, note: str = "") -> None:
        rows.append({"Quantity": quantity, "Value": value, "Note": note})

    for m in analysis.methods:
        for metric in METRICS:
            ci, d = m.ci[metric], _digits(metric)
            grid = f"{m.n_train} train x {m.n_eval} eval seeds x {m.n_routes} routes"
            add(
                f"{m.label} mean {METRIC_LABELS[metric]} [{pct} CI]",
                f"{_fmt(ci.point, d)} {_ci(ci.low, ci.high, d)}",
                "; ".join(x for x in (grid, ci.note) if x),
            )
    c = analysis.comparison
    la, lb = display_name(c.a), display_name(c.b)
    paired_default = "bootstrap over routes and each method's training seeds"
    for metric in METRICS:
        pdiff, d = c.paired[metric], _digits(metric)
        add(
            f"{la} − {lb} {METRIC_LABELS[metric]}, paired per route [{pct} CI]",
            f"{_fmt(pdiff.mean, d)} {_ci(pdiff.ci.low, pdiff.ci.high, d)}",
            c.note or f"{pdiff.n_routes} routes; " + (pdiff.ci.note or paired_default),
        )
    ds = c.paired["ds"]
    test_default = "two-sided; routes as paired units"
    add("Wilcoxon signed-rank p (DS, per route)", _p(ds.wilcoxon_p), c.note or ds.test_note or test_default)
    add("Paired t-test p (DS, per route)", _p(ds.t_p), c.note or ds.test_note or test_default)
    poi = c.improvement
    add(
        f"P({la} > {lb}) over training-run pairs [{pct} CI]",
        f"{_fmt(poi.value, 3)} {_ci(poi.ci.low, poi.ci.high, 3)}",
        c.note or poi.note or f"{poi.n_a} x {poi.n_b} pairs of run mean DS",
    )
    for m in analysis.methods:
        v = m.variance
        add(
            f"{m.label} DS variance: training seed / evaluation seed (incl. residual)",
            f"{_fmt(v.var_train, 2)} / {_fmt(v.var_eval_total, 2)} (shares {_fmt(v.share_train, 2)} / "
            f"{_fmt(v.share_eval_total, 2)})",
            v.note or "two-way random-effects ANOVA of per-(train seed, eval seed) mean DS",
        )
    mde = c.mde
    add(
        "Minimum detectable DS difference (α=0.05 two-sided, power 0.8)",
        _fmt(mde.value, 2),
        c.note or mde.note or f"SE {_fmt(mde.se, 2)}; (z_0.975 + z_0.8) x SE",
    )
    add("Verdict", c.verdict.sentence)
    return pd.DataFrame(rows)


def design_plan_table(plan: DesignPlan) -> pd.DataFrame:
    """The planned MDE [DS]: one row per training-seed count T (per method), one column per route count R."""
    if not plan.grid:
        return pd.DataFrame()
    table = pd.DataFrame(plan.grid, columns=["T", "R", "MDE"]).pivot(index="T", columns="R", values="MDE")
    table.columns = [f"R = {r}" for r in table.columns]
    return table.reset_index().rename(columns={"T": "training seeds per method"})


def design_plan_note(plan: DesignPlan, unit: str = "DS") -> str:
    """One paragraph: the components, the MDE they give at this design, and the design a target needs."""
    if plan.note:
        return f"No plan: {plan.note}."
    sd = {
        k: math.sqrt(v)
        for k, v in (
            ("delta", plan.var_delta),
            ("eps_a", plan.var_eps_a),
            ("eps_b", plan.var_eps_b),
            ("tau_a", plan.var_tau_a),
            ("tau_b", plan.var_tau_b),
        )
    }
    reach = [f"R >= {r} at T = {t} ({t * r} route runs per method)" for t, r in plan.routes_needed if r]
    where = (
        f"MDE <= {plan.target:g} {unit} needs " + "; ".join(reach)
        if reach
        else f"no number of routes reaches MDE <= {plan.target:g} {unit} at these training-seed counts"
    )
    names = {"delta": "method x route", "tau_a": "training seed (A)", "tau_b": "training seed (B)"}
    clipped = (
        f" The {', '.join(names[c] for c in plan.clipped)} "
        + (
            "estimates came out negative and are"
            if len(plan.clipped) > 1
            else "estimate came out negative and is"
        )
        + " set to 0: the "
        "seed means (or route differences) vary less than independent route-run noise of that size would "
        "make them. With this few seeds and routes that happens by chance about half the time when the true "
        "component is small; it may also mean the route runs are not independent, which the plan assumes. "
        "Re-measure at the planned size before relying on it."
        if plan.clipped
        else ""
    )
    return (
        f"Variance components from this study ({plan.n_train_a} and {plan.n_train_b} training seeds, "
        f"{plan.n_routes} routes): SD of a route-run beyond its route and seed {_fmt(sd['eps_a'], 1)} / "
        f"{_fmt(sd['eps_b'], 1)}, of the training seed {_fmt(sd['tau_a'], 1)} / {_fmt(sd['tau_b'], 1)}, of "
        f"the method x route interaction {_fmt(sd['delta'], 1)} {unit}. At this design they give an MDE of "
        f"{_fmt(plan.mde_observed, 1)} {unit} (the Statistics table's, from the observed spreads without "
        f"the split, is the verdict's); {where}. R counts routes; repeating the same routes under more "
        "evaluation seeds shrinks only the episode-noise part of the route-run SD. Estimated from few "
        f"routes and seeds, the plan is a first guide, not a guarantee.{clipped}"
    )


# ------------------------------------------------------------------------------------------------------------
# Writers
# ------------------------------------------------------------------------------------------------------------


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return _fmt(value, 3)
    return str(value)


def to_markdown(table: pd.DataFrame, cell: Callable[[Any], str] | None = None) -> str:
    """A GitHub-flavoured markdown table ("|" in cells escaped); ``cell`` formats each value (default:
    the report's own rounding)."""
    header = [str(c) for c in table.columns]
    show = _cell if cell is None else cell

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    rows = [line(header), line(["---"] * len(header))]
    rows += [line([show(v) for v in record]) for record in table.itertuples(index=False)]
    return "\n".join(rows) + "\n"


_LATEX_ESCAPES: dict[str, str] = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "±": r"$\pm$",
    "−": r"$-$",
    "×": r"$\times$",
    "≈": r"$\approx$",
    "α": r"$\alpha$",
    "<": r"$<$",
    ">": r"$>$",
}


def latex_escape(text: str) -> str:
    return "".join(_LATEX_ESCAPES.get(ch, ch) for ch in text)


def to_latex(table: pd.DataFrame, caption: str = "", label: str = "") -> str:
    """A booktabs ``table`` environment (``\\usepackage{booktabs}``); first column left, the others right."""
    cols = "l" + "r" * (len(table.columns) - 1)
    esc: Callable[[Any], str] = lambda v: latex_escape(_cell(v))  # noqa: E731
    lines = [r"\begin{table}[t]", r"\centering"]
    if caption:
        lines.append(rf"\caption{{{latex_escape(caption)}}}")
    if label:
        lines.append(rf"\label{{{label}}}")
    lines += [rf"\begin{{tabular}}{{{cols}}}", r"\toprule"]
    lines.append(" & ".join(esc(c) for c in table.columns) + r" \\")
    lines.append(r"\midrule")
    lines += [" & ".join(esc(v) for v in record) + r" \\" for record in table.itertuples(index=False)]
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"
