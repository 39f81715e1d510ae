"""Plain-text tables of an evaluation summary: DS/RC/IP (global and per seed) and infractions per km."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import pandas as pd

from dtcp_bench.scoring import INFRACTION_KEYS, PER_KM_SOURCES, PER_KM_VARIANTS, infractions_per_km
from dtcp_bench.scoring.criteria import InfractionKind


def _num(x: Any) -> float:
    return float("nan") if x is None else float(x)


def scores_frame(summary: Mapping[str, Any]) -> pd.DataFrame:
    """Rows: each evaluation seed's pass over the suite, then all records (LB's global record).

    Columns DS, RC, IP are means over the row's records; the ``± std`` columns of the last row are LB's
    sample std (N-1) over records, and a "mean over seeds" row gives the paper's mean ± std over runs.
    """
    rows: list[dict[str, Any]] = []
    per_seed = summary.get("per_seed", {})
    for seed, g in per_seed.items():
        s = g["scores"]
        rows.append(
            {
                "run": f"seed {seed}",
                "routes": g["n_routes"],
                "DS": _num(s["score_composed"]),
                "RC": _num(s["score_route"]),
                "IP": _num(s["score_penalty"]),
            }
        )
    if len(per_seed) > 1:
        frame = pd.DataFrame(rows)
        rows.append(
            {
                "run": "mean over seeds",
                "routes": int(frame["routes"].sum()),
                "DS": frame["DS"].mean(),
                "RC": frame["RC"].mean(),
                "IP": frame["IP"].mean(),
                "DS ± std": frame["DS"].std(ddof=1),
                "RC ± std": frame["RC"].std(ddof=1),
                "IP ± std": frame["IP"].std(ddof=1),
            }
        )
    g = summary["_checkpoint"].get("global_record") or {}
    if g:
        s, sd = g["scores"], g["scores_std_dev"]
        rows.append(
            {
                "run": "all records",
                "routes": g["n_routes"],
                "DS": _num(s["score_composed"]),
                "RC": _num(s["score_route"]),
                "IP": _num(s["score_penalty"]),
                "DS ± std": _num(sd["score_composed"]),
                "RC ± std": _num(sd["score_route"]),
                "IP ± std": _num(sd["score_penalty"]),
            }
        )
    columns = ["run", "routes", "DS", "DS ± std", "RC", "RC ± std", "IP", "IP ± std"]
    return pd.DataFrame(rows, columns=columns).set_index("run")


def per_km_column(variant: str) -> str:
    """A per-km column's header: the variant's source, then its key in the summary."""
    return f"{PER_KM_SOURCES.get(variant, variant)} [{variant}]"


def per_km_frame(summary: Mapping[str, Any]) -> pd.DataFrame:
    """Rows: the nine infraction kinds. Columns: raw count, then one column per per-km variant, by source.

    A summary written before a variant existed (no ``lb1`` in older runs) gets it computed from its records.
    """
    g = summary["_checkpoint"].get("global_record") or {}
    stored = g.get("infractions_per_km", {}) if g else {}
    records = summary["_checkpoint"].get("records") or []
    tables: dict[str, dict[str, Any]] = {}
    for variant in PER_KM_VARIANTS:
        if variant in stored:
            tables[variant] = stored[variant]
        elif records:
            tables[variant] = infractions_per_km(records, variant)  # type: ignore[arg-type]
        else:
            tables[variant] = {}
    data: dict[str, list[Any]] = {"count": []}
    for variant in PER_KM_VARIANTS:
        data[per_km_column(variant)] = []
    index = []
    for key in INFRACTION_KEYS:
        index.append(InfractionKind(key).label)
        data["count"].append(int(g.get("infraction_counts", {}).get(key, 0)) if g else 0)
        for variant in PER_KM_VARIANTS:
            data[per_km_column(variant)].append(_num(tables[variant].get(key)))
    frame = pd.DataFrame(data, index=index)
    frame.index.name = "infraction"
    return frame


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return "" if math.isnan(x) else f"{x:.3f}"
    return str(x)


def render_tables(summary: Mapping[str, Any]) -> str:
    """Both tables as text, with a header naming agent, suite and km driven."""
    g = summary["_checkpoint"].get("global_record") or {}
    agent = summary.get("agent", {}).get("name", "?")
    suite = summary.get("suite", {}).get("name", "?")
    done, total = summary["_checkpoint"]["progress"]
    head = f"agent {agent} on suite {suite}: {done}/{total} route runs, {summary.get('entry_status', '')}"
    crashed = summary.get("crashed") or []
    if crashed:
        head += f" ({len(crashed)} simulation crash(es): `evaluate --resume` re-runs them)"
    if summary.get("criteria_version"):
        head += f"; criteria {summary['criteria_version']}"
    if g:
        km = g["meta"]["km_driven"]
        odo = g["meta"]["odometer_km"]
        head += f"; {km:.3f} route-progress km ({odo:.3f} km odometer)"
    scores = scores_frame(summary).to_string(
        formatters={c: _fmt for c in ["DS", "DS ± std", "RC", "RC ± std", "IP", "IP ± std"]}
    )
    per_km = per_km_frame(summary).to_string(formatters={per_km_column(v): _fmt for v in PER_KM_VARIANTS})
    legend = "\n".join(f"  {per_km_column(v)}: {text}" for v, text in PER_KM_VARIANTS.items())
    return f"{head}\n\n{scores}\n\nInfractions per km\n{per_km}\n{legend}"
