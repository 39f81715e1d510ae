"""Route and global scores as LB 1.0 computes them (protocol.md §1.4, §1.10-1.12), from counts and lengths.

Everything here works on :class:`RouteScore` records or the dicts they serialise to (and on LB checkpoint
records), so a results file can be re-scored without simulating anything.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from dtcp_bench.scoring.criteria import (
    CRITERIA_VERSION,
    DEFAULT_CRITERIA,
    INFRACTION_KEYS,
    Criteria,
    InfractionKind,
)
from dtcp_bench.scoring.monitors import Infraction

# Route status strings, exactly as the leaderboard writes them.
STATUS_COMPLETED = "Completed"
STATUS_FAILED = "Failed"
FAILURE_TIMEOUT = "Agent timed out"
FAILURE_DEVIATION = "Agent deviated from the route"
FAILURE_BLOCKED = "Agent got blocked"
FAILURE_AGENT_CRASHED = "Agent crashed"
FAILURE_SIMULATION_CRASHED = "Simulation crashed"
FAILURE_AGENT_SETUP = "Agent couldn't be set up"

PerKmVariant = Literal["lb1", "tcp_leaderboard", "per_km"]
_VARIANTS: tuple[PerKmVariant, ...] = ("lb1", "tcp_leaderboard", "per_km")
PER_KM_VARIANTS: dict[str, str] = {
    "lb1": (
        "protocol.md §1.11 variant B, what CARLA leaderboard 1.0 itself computes (statistics_manager.py "
        "compute_global_statistics at 8956c4e, the commit LAV pins): "
        "sum_i n_i / max(RC_i / 100 * L_i / 1000, 0.001), a SUM of per-route rates (not divided by the "
        "number of routes), L_i the keypoint length [m]; the leaderboard-layout `values`"
    ),
    "tcp_leaderboard": (
        "protocol.md §1.11 variant A, what TCP/DTCP's vendored leaderboard computes: "
        "sum_i n_i / max(RC_i * L_i / 1000, 0.001) with RC_i in PERCENT (each term is 1/100 of a true rate) "
        "and L_i the keypoint length [m]; for comparison with the seed paper only"
    ),
    "per_km": (
        "protocol.md §1.11 variant D (LB 2.x): total count / total route-progress km, "
        "sum_i n_i / sum_i (RC_i / 100 * L_i / 1000); NaN when no distance was driven"
    ),
}
# Where each variant comes from, short enough for a column header.
PER_KM_SOURCES: dict[str, str] = {
    "lb1": "CARLA LB 1.0",
    "tcp_leaderboard": "TCP's LB copy",
    "per_km": "total/total km",
}
LB_KM_FLOOR = 0.001  # [km] LB 1.0's floor on a route's km in the per-route rate (a route with RC = 0)


def _kind(key: str | InfractionKind) -> InfractionKind:
    return key if isinstance(key, InfractionKind) else InfractionKind(key)


def infraction_penalty(
    counts: Mapping[str, int] | Mapping[InfractionKind, int],
    off_pct: float = 0.0,
    criteria: Criteria = DEFAULT_CRITERIA,
) -> float:
    """IP = 0.5^n_ped x 0.6^n_veh x 0.65^n_layout x (1 - off_pct/100) x 0.7^n_red x 0.8^n_stop.

    One multiplication per event, in LB's criteria order (collisions, outside lanes, red light, stop).
    Terminal kinds have no factor. ``off_pct`` is the percentage of the completed route driven outside lanes.
    """
    by_kind = {_kind(k): int(v) for k, v in counts.items()}
    penalties = criteria.penalties
    ip = 1.0
    for kind in (
        InfractionKind.COLLISION_PEDESTRIAN,
        InfractionKind.COLLISION_VEHICLE,
        InfractionKind.COLLISION_LAYOUT,
    ):
        for _ in range(by_kind.get(kind, 0)):
            ip *= penalties[kind]
    if off_pct > 0:
        ip *= 1.0 - off_pct / 100.0
    for kind in (InfractionKind.RED_LIGHT, InfractionKind.STOP_SIGN):
        for _ in range(by_kind.get(kind, 0)):
            ip *= penalties[kind]
    return ip


def driving_score(rc: float, ip: float) -> float:
    """DS = max(RC x IP, 0), RC in [0, 100], IP in [0, 1]."""
    return max(rc * ip, 0.0)


def route_status(completed: bool, kinds: Iterable[str | InfractionKind] = (), failure: str = "") -> str:
    """LB's status string: "Completed", "Failed" or "Failed - <reason>".

    ``failure`` is a reason from outside the criteria ("Agent crashed", "Simulation crashed", ...). As in LB,
    a timeout overrides it, and a deviation or blocked event overrides both (blocked last).
    """
    if completed:
        return STATUS_COMPLETED
    present = {_kind(k) for k in kinds}
    reason = failure
    if InfractionKind.ROUTE_TIMEOUT in present:
        reason = FAILURE_TIMEOUT
    if InfractionKind.ROUTE_DEVIATION in present:
        reason = FAILURE_DEVIATION
    if InfractionKind.VEHICLE_BLOCKED in present:
        reason = FAILURE_BLOCKED
    return f"{STATUS_FAILED} - {reason}" if reason else STATUS_FAILED


def _empty_messages() -> dict[str, list[str]]:
    return {key: [] for key in INFRACTION_KEYS}


@dataclass(frozen=True)
class RouteScore:
    """One route record: the three scores, raw per-kind counts and messages, and the distances for per-km."""

    route_id: str
    index: int
    rc: float  # route completion [%]
    ip: float  # infraction penalty [0, 1]
    ds: float  # driving score [0, 100]
    counts: dict[str, int]  # per result key, all nine keys
    off_pct: float  # [%] of the completed route driven outside route lanes
    route_length: float  # keypoint length [m] (LB meta.route_length)
    km_driven: float  # route-progress km = rc / 100 x route_length / 1000
    odometer_km: float  # distance the ego actually drove [km]
    status: str
    messages: dict[str, list[str]] = field(default_factory=_empty_messages)
    criteria_version: str = CRITERIA_VERSION

    @property
    def completed(self) -> bool:
        return self.status == STATUS_COMPLETED

    def to_dict(self) -> dict[str, Any]:
        return {
            "route_id": self.route_id,
            "index": self.index,
            "status": self.status,
            "scores": {"score_route": self.rc, "score_penalty": self.ip, "score_composed": self.ds},
            "infractions": {key: list(self.messages.get(key, [])) for key in INFRACTION_KEYS},
            "counts": {key: int(self.counts.get(key, 0)) for key in INFRACTION_KEYS},
            "off_pct": self.off_pct,
            "meta": {
                "route_length": self.route_length,
                "km_driven": self.km_driven,
                "odometer_km": self.odometer_km,
            },
            "criteria_version": self.criteria_version,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RouteScore:
        """Read a record written by :meth:`to_dict` or a leaderboard checkpoint record (counts: list lengths).

        An LB record keeps the off-road percentage only inside its message, so ``off_pct`` is recovered from
        the scores instead: 100 x (1 - IP / IP-without-off-road) when an off-road event is present.
        """
        scores = d["scores"]
        rc, ip = float(scores["score_route"]), float(scores["score_penalty"])
        messages = {key: [str(m) for m in d.get("infractions", {}).get(key, [])] for key in INFRACTION_KEYS}
        if "counts" in d:
            counts = {key: int(d["counts"].get(key, 0)) for key in INFRACTION_KEYS}
        else:
            counts = {key: len(messages[key]) for key in INFRACTION_KEYS}
        meta = d.get("meta", {})
        route_length = float(meta.get("route_length", 0.0))
        if "off_pct" in d:
            off_pct = float(d["off_pct"])
        elif counts[InfractionKind.OUTSIDE_ROUTE_LANES.value]:
            without = infraction_penalty(counts, 0.0)
            off_pct = 100.0 * (1.0 - ip / without) if without > 0 else 0.0
        else:
            off_pct = 0.0
        return cls(
            route_id=str(d["route_id"]),
            index=int(d["index"]),
            rc=rc,
            ip=ip,
            ds=float(scores.get("score_composed", driving_score(rc, ip))),
            counts=counts,
            off_pct=off_pct,
            route_length=route_length,
            km_driven=float(meta.get("km_driven", rc / 100.0 * route_length / 1000.0)),
            odometer_km=float(meta.get("odometer_km", 0.0)),
            status=str(d["status"]),
            messages=messages,
            criteria_version=str(d.get("criteria_version", "leaderboard-1.0")),
        )


def score_route(
    *,
    route_id: str,
    index: int,
    rc: float,
    completed: bool,
    infractions: Iterable[Infraction],
    route_length: float,
    odometer_m: float = 0.0,
    failure: str = "",
    criteria: Criteria = DEFAULT_CRITERIA,
) -> RouteScore:
    """Build a route record from the monitors' output.

    ``rc`` [%] is :attr:`RouteCompletion.rc` (100 when ``completed``); ``route_length`` is the keypoint length
    [m]; ``odometer_m`` is the distance the ego drove [m]; ``failure`` an outside reason such as "Agent
    crashed".
    """
    events = list(infractions)
    messages = _empty_messages()
    off_pct = 0.0
    for ev in events:
        messages[ev.kind.value].append(ev.message)
        if ev.kind is InfractionKind.OUTSIDE_ROUTE_LANES:
            off_pct = float(ev.data.get("percentage", 0.0))
    counts = {key: len(msgs) for key, msgs in messages.items()}
    rc_final = 100.0 if completed else float(rc)
    ip = infraction_penalty(counts, off_pct, criteria)
    return RouteScore(
        route_id=route_id,
        index=index,
        rc=rc_final,
        ip=ip,
        ds=driving_score(rc_final, ip),
        counts=counts,
        off_pct=off_pct,
        route_length=float(route_length),
        km_driven=rc_final / 100.0 * route_length / 1000.0,
        odometer_km=odometer_m / 1000.0,
        status=route_status(completed, (ev.kind for ev in events), failure),
        messages=messages,
        criteria_version=criteria.version,
    )


# ------------------------------------------------------------------------------------------------------------
# Global aggregate
# ------------------------------------------------------------------------------------------------------------

RecordLike = RouteScore | Mapping[str, Any]


def _records(records: Iterable[RecordLike]) -> list[RouteScore]:
    return [r if isinstance(r, RouteScore) else RouteScore.from_dict(r) for r in records]


def _lb_std(values: Sequence[float], mean: float, n: int) -> float:
    """LB 1.0's std: sqrt(sum over the records there are of (v - mean)^2 / (n - 1)), n the planned total.

    With every record present it is the sample standard deviation (N - 1). NaN for n < 2 (LB: 'NaN').
    """
    if n < 2:
        return math.nan
    return math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))


def infractions_per_km(records: Iterable[RecordLike], variant: PerKmVariant) -> dict[str, float]:
    """Per-km rate of each of the nine infraction keys over route records, in the named variant.

    The variants are explained in :data:`PER_KM_VARIANTS`. All count every key as events, including
    ``outside_route_lanes`` (0 or 1 per route) and the three terminal keys.
    """
    recs = _records(records)
    if variant in ("lb1", "tcp_leaderboard"):
        # LB 1.0 sums per-route rates; TCP's copy does the same with RC left in percent (no /100)
        rc_scale = 100.0 if variant == "lb1" else 1.0
        out = dict.fromkeys(INFRACTION_KEYS, 0.0)
        for r in recs:
            km = max(r.rc / rc_scale * r.route_length / 1000.0, LB_KM_FLOOR)
            for key in INFRACTION_KEYS:
                out[key] += r.counts.get(key, 0) / km
        return out
    if variant == "per_km":
        total_km = sum(r.rc / 100.0 * r.route_length / 1000.0 for r in recs)
        totals = {key: sum(r.counts.get(key, 0) for r in recs) for key in INFRACTION_KEYS}
        return {key: (n / total_km if total_km > 0 else math.nan) for key, n in totals.items()}
    raise ValueError(f"unknown per-km variant {variant!r}; expected one of {sorted(PER_KM_VARIANTS)}")


@dataclass(frozen=True)
class GlobalScore:
    """LB's global record: plain means over records (so DS != RC x IP), their sample stds, per-km tables."""

    n_routes: int  # the planned route runs the means divide by (LB total_routes)
    ds: float
    rc: float
    ip: float
    ds_std: float
    rc_std: float
    ip_std: float
    infractions_per_km: dict[str, dict[str, float]]  # variant -> key -> rate
    infraction_counts: dict[str, int]  # raw totals over records
    km_driven: float  # route-progress km, summed
    odometer_km: float
    status: str  # "Completed" when every record completed, else "Failed"
    exceptions: list[tuple[str, int, str]]  # (route_id, index, status) of records not completed
    n_records: int = -1  # the records there were (< n_routes when some are missing); -1: not given

    def to_dict(self) -> dict[str, Any]:
        return {
            "route_id": -1,
            "index": -1,
            "status": self.status,
            "n_routes": self.n_routes,
            "n_records": self.n_records,
            "scores": {"score_route": self.rc, "score_penalty": self.ip, "score_composed": self.ds},
            "scores_std_dev": {
                "score_route": self.rc_std,
                "score_penalty": self.ip_std,
                "score_composed": self.ds_std,
            },
            "infractions_per_km": {v: dict(t) for v, t in self.infractions_per_km.items()},
            "per_km_variants": dict(PER_KM_VARIANTS),
            "per_km_sources": dict(PER_KM_SOURCES),
            "infraction_counts": dict(self.infraction_counts),
            "meta": {
                "km_driven": self.km_driven,
                "odometer_km": self.odometer_km,
                "exceptions": [list(e) for e in self.exceptions],
            },
        }


def aggregate(records: Iterable[RecordLike], total_routes: int | None = None) -> GlobalScore:
    """Global record over route records, as LB 1.0's ``compute_global_statistics``.

    Means (and the std's N - 1) use ``total_routes``, the planned number of route runs (default: the records
    given), so a missing record counts as 0 as in LB; the per-km tables and counts are over the records
    there are.
    """
    recs = _records(records)
    n = len(recs) if total_routes is None else int(total_routes)
    if n <= 0:
        raise ValueError("aggregate needs at least one route record (or total_routes > 0)")
    if len(recs) > n:
        raise ValueError(f"aggregate got {len(recs)} records for total_routes={n}")
    ds = [r.ds for r in recs]
    rc = [r.rc for r in recs]
    ip = [r.ip for r in recs]
    exceptions = [(r.route_id, r.index, r.status) for r in recs if not r.completed]
    ds_mean, rc_mean, ip_mean = sum(ds) / n, sum(rc) / n, sum(ip) / n
    return GlobalScore(
        n_routes=n,
        ds=ds_mean,
        rc=rc_mean,
        ip=ip_mean,
        ds_std=_lb_std(ds, ds_mean, n),
        rc_std=_lb_std(rc, rc_mean, n),
        ip_std=_lb_std(ip, ip_mean, n),
        infractions_per_km={v: infractions_per_km(recs, v) for v in _VARIANTS},
        infraction_counts={key: sum(r.counts.get(key, 0) for r in recs) for key in INFRACTION_KEYS},
        km_driven=sum(r.km_driven for r in recs),
        odometer_km=sum(r.odometer_km for r in recs),
        status=STATUS_FAILED if exceptions else STATUS_COMPLETED,  # LB: missing records do not fail it
        exceptions=exceptions,
        n_records=len(recs),
    )
