"""Tidy frame → score matrix (training seeds × evaluation seeds × routes) of one method and one metric.

The statistics need a complete crossed grid; an incomplete folder loses the evaluation seeds or routes it
lacks, and the matrix says which (``dropped``) so the report can print it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pandas as pd

EXPERT_SEED = -1  # stands for the missing training seed of an expert inside a matrix


class ScoreMatrix(NamedTuple):
    """``values[t, e, r]``: the metric of ``train_seeds[t]`` under ``eval_seeds[e]`` on ``routes[r]``."""

    values: np.ndarray
    train_seeds: tuple[int | None, ...]  # None: an expert's single run
    eval_seeds: tuple[int, ...]
    routes: tuple[str, ...]
    dropped: tuple[str, ...]  # why evaluation seeds or routes were left out of the grid


def route_keys(frame: pd.DataFrame) -> pd.Series:
    """A route's key: its id, or "suite/id" when the frame holds more than one suite."""
    if frame["suite"].nunique() > 1:
        return frame["suite"].astype(str) + "/" + frame["route_id"].astype(str)
    return frame["route_id"].astype(str)


def route_order(frame: pd.DataFrame) -> list[str]:
    """Route keys in suite order (suite, route index, id)."""
    keyed = frame.assign(_route=route_keys(frame))
    order = keyed.groupby("_route")[["suite", "route_index"]].min().reset_index()
    order = order.sort_values(["suite", "route_index", "_route"])
    return [str(r) for r in order["_route"]]


def score_matrix(
    frame: pd.DataFrame,
    method: str,
    metric: str = "ds",
    routes: Sequence[str] | None = None,
) -> ScoreMatrix | None:
    """The (T, E, R) matrix of ``metric`` for ``method``; None when the frame holds no run of it.

    Only evaluation seeds that every training seed has are kept, then only routes finished in every
    (training seed, evaluation seed); ``routes`` restricts (and orders) the routes, e.g. to those two
    methods share.
    """
    keyed = frame.assign(_route=route_keys(frame))
    sub = keyed[keyed["method"] == method]
    if sub.empty:
        return None
    dropped: list[str] = []
    train = sub["train_seed"].astype("Int64").fillna(EXPERT_SEED).astype(int)
    sub = sub.assign(_train=train)
    order = [r for r in route_order(frame) if r in set(sub["_route"])]
    if routes is not None:
        missing = [r for r in routes if r not in order]
        if missing:
            dropped.append(f"{len(missing)} requested route(s) never finished: {', '.join(missing)}")
        order = [r for r in routes if r in order]
    train_seeds = sorted(set(sub["_train"]))
    per_train = [set(sub.loc[sub["_train"] == t, "eval_seed"]) for t in train_seeds]
    all_eval = sorted(set().union(*per_train))
    eval_seeds = sorted(set.intersection(*per_train))
    if len(eval_seeds) < len(all_eval):
        lost = sorted(set(all_eval) - set(eval_seeds))
        dropped.append(f"evaluation seed(s) {lost} not run by every training seed")
    grid = sub.pivot_table(index=["_train", "eval_seed"], columns="_route", values=metric, aggfunc="mean")
    full = pd.MultiIndex.from_product([train_seeds, eval_seeds], names=["_train", "eval_seed"])
    grid = grid.reindex(index=full, columns=order)
    complete = [r for r in order if grid[r].notna().all()]
    if len(complete) < len(order):
        lost_routes = [r for r in order if r not in complete]
        dropped.append(f"{len(lost_routes)} route(s) not finished in every run: {', '.join(lost_routes)}")
    values = grid[complete].to_numpy(dtype=float).reshape(len(train_seeds), len(eval_seeds), len(complete))
    seeds = tuple(None if t == EXPERT_SEED else int(t) for t in train_seeds)
    return ScoreMatrix(values, seeds, tuple(int(e) for e in eval_seeds), tuple(complete), tuple(dropped))
