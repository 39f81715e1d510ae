"""Scoring: hand-computed LB 1.0 values for the criteria table, monitors, route and global scores."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
from dataclasses import replace

import numpy as np
import pytest

from dtcp_bench.errors import RouteError
from dtcp_bench.scoring import (
    DEFAULT_CRITERIA,
    GLOBAL_LABELS,
    INFRACTION_KEYS,
    LB1_CRITERIA,
    PER_KM_SOURCES,
    PER_KM_VARIANTS,
    BlockedMonitor,
    CollisionMonitor,
    Infraction,
    InfractionKind,
    LightLine,
    OffRoadMonitor,
    RedLightMonitor,
    RouteCompletion,
    RouteDeviationMonitor,
    RouteScore,
    StopLine,
    StopSignMonitor,
    TimeoutMonitor,
    aggregate,
    criteria_table_dict,
    densify,
    driving_score,
    get_criteria,
    infraction_penalty,
    infractions_per_km,
    keypoint_length,
    route_status,
    score_route,
    segments_intersect,
)
from dtcp_bench.scoring.monitors import RawCollision
from dtcp_bench.types import ActorKind, CollisionEvent, LightState

DT = 0.05  # [s] one LB tick (20 Hz)


def _counts(**kw: int) -> dict[str, int]:
    out = dict.fromkeys(INFRACTION_KEYS, 0)
    out.update(kw)
    return out


# ------------------------------------------------------------------------------------------------------------
# Criteria table
# ------------------------------------------------------------------------------------------------------------


def test_criteria_table_is_versioned_json_and_keyed_by_the_leaderboard_keys() -> None:
    table = criteria_table_dict()
    assert json.loads(json.dumps(table)) == table
    assert table["version"] == "dtcp-lb1-v1"
    assert table["penalties"] == {
        "collisions_pedestrian": 0.50,
        "collisions_vehicle": 0.60,
        "collisions_layout": 0.65,
        "red_light": 0.70,
        "stop_infraction": 0.80,
    }
    assert set(table["ends_route"]) == {"route_dev", "route_timeout", "vehicle_blocked"}
    assert table["thresholds"]["goal_distance"]["unit"] == "m"
    assert INFRACTION_KEYS == (
        "collisions_pedestrian",
        "collisions_vehicle",
        "collisions_layout",
        "red_light",
        "stop_infraction",
        "outside_route_lanes",
        "route_dev",
        "route_timeout",
        "vehicle_blocked",
    )
    assert len(GLOBAL_LABELS) == 12 and GLOBAL_LABELS[8] == "Off-road infractions"


def test_timeout_formula_and_offroad_distance_come_from_the_table() -> None:
    assert DEFAULT_CRITERIA.route_timeout(100.0) == 85  # int(0.8 * 100 + 5)
    assert DEFAULT_CRITERIA.route_timeout(101.9) == 86  # int(86.52): truncated, as LB
    assert replace(DEFAULT_CRITERIA, timeout_per_metre=1.0).route_timeout(100.0) == 105
    assert DEFAULT_CRITERIA.offroad_distance(3.5) == pytest.approx(3.05)


# ------------------------------------------------------------------------------------------------------------
# Penalty, DS, status
# ------------------------------------------------------------------------------------------------------------


def test_infraction_penalty_multiplies_once_per_event() -> None:
    counts = _counts(collisions_pedestrian=1, collisions_vehicle=2, red_light=1, outside_route_lanes=1)
    ip = infraction_penalty(counts, off_pct=10.0)
    assert ip == pytest.approx(0.5 * 0.6**2 * 0.7 * 0.9, rel=1e-12)
    # terminal kinds carry no factor
    assert infraction_penalty(_counts(route_dev=1, route_timeout=1, vehicle_blocked=1)) == 1.0
    assert infraction_penalty(_counts(collisions_layout=1, stop_infraction=2)) == pytest.approx(0.65 * 0.8**2)
    assert infraction_penalty({InfractionKind.COLLISION_VEHICLE: 1}) == pytest.approx(0.6)


def test_driving_score_is_rc_times_ip_floored_at_zero() -> None:
    assert driving_score(80.0, 0.5) == 40.0
    assert driving_score(0.0, 0.3) == 0.0
    assert driving_score(50.0, -0.1) == 0.0  # a > 100 % off-road share cannot go negative


def test_score_route_from_monitor_events() -> None:
    def ev(kind: InfractionKind, **data: float) -> Infraction:
        return Infraction(kind, 1.0, (0.0, 0.0), f"{kind.value} happened", dict(data))

    events = [
        ev(InfractionKind.COLLISION_PEDESTRIAN),
        ev(InfractionKind.COLLISION_VEHICLE),
        ev(InfractionKind.COLLISION_VEHICLE),
        ev(InfractionKind.RED_LIGHT),
        ev(InfractionKind.OUTSIDE_ROUTE_LANES, percentage=10.0, distance=4.0),
        ev(InfractionKind.ROUTE_TIMEOUT),
    ]
    score = score_route(
        route_id="RouteScenario_3",
        index=3,
        rc=40.0,
        completed=False,
        infractions=events,
        route_length=1500.0,
        odometer_m=700.0,
    )
    expected_ip = 0.5 * 0.6**2 * 0.7 * 0.9
    assert score.ip == pytest.approx(expected_ip, rel=1e-12)
    assert score.ds == pytest.approx(40.0 * expected_ip, rel=1e-12)
    assert score.km_driven == pytest.approx(0.6)  # 40 % of 1.5 km
    assert score.odometer_km == pytest.approx(0.7)
    assert score.off_pct == 10.0
    assert score.counts["collisions_vehicle"] == 2 and score.counts["route_timeout"] == 1
    assert score.status == "Failed - Agent timed out"
    again = RouteScore.from_dict(json.loads(json.dumps(score.to_dict())))
    assert again == score


def test_completed_route_scores_rc_100() -> None:
    score = score_route(route_id="r", index=0, rc=99.4, completed=True, infractions=[], route_length=800.0)
    assert (score.rc, score.ip, score.ds, score.status) == (100.0, 1.0, 100.0, "Completed")


def test_route_status_strings_follow_the_leaderboard() -> None:
    assert route_status(True, ["route_timeout"]) == "Completed"
    assert route_status(False) == "Failed"
    assert route_status(False, ["route_dev"]) == "Failed - Agent deviated from the route"
    assert route_status(False, ["vehicle_blocked"]) == "Failed - Agent got blocked"
    assert route_status(False, ["red_light"], failure="Agent crashed") == "Failed - Agent crashed"
    assert route_status(False, ["route_timeout"], failure="Agent crashed") == "Failed - Agent timed out"


def test_lb_checkpoint_record_can_be_rescored() -> None:
    lb_record = {
        "route_id": "RouteScenario_0",
        "index": 0,
        "status": "Completed",
        "infractions": {
            "collisions_vehicle": ["Agent collided against object with type=vehicle.audi.a2 and id=1 ..."],
            "outside_route_lanes": ["Agent went outside its route lanes for about 5.0 meters (20.0% ...)"],
        },
        "scores": {"score_route": 100.0, "score_penalty": 0.6 * 0.8, "score_composed": 48.0},
        "meta": {"route_length": 500.0},
    }
    r = RouteScore.from_dict(lb_record)
    assert r.counts["collisions_vehicle"] == 1 and r.counts["outside_route_lanes"] == 1
    assert r.off_pct == pytest.approx(20.0)
    assert r.km_driven == pytest.approx(0.5)
    assert infraction_penalty(r.counts, r.off_pct) == pytest.approx(r.ip)


# ------------------------------------------------------------------------------------------------------------
# Dense route and route completion
# ------------------------------------------------------------------------------------------------------------


def test_densify_straight_route() -> None:
    route = densify([[0.0, 0.0], [100.0, 0.0]])
    assert len(route) == 101
    assert route.length == pytest.approx(100.0)
    np.testing.assert_allclose(route.cumulative, np.arange(101.0))
    np.testing.assert_allclose(route.forward, np.tile([1.0, 0.0], (101, 1)))


def test_densify_keeps_the_end_point_and_turns_at_vertices() -> None:
    route = densify([[0.0, 0.0], [3.0, 0.0], [3.0, 2.5], [3.0, 2.5]])  # repeated point dropped
    expected = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 2.0], [3.0, 2.5]])
    np.testing.assert_allclose(route.points[[0, 3, 5, 6]], expected, atol=1e-12)
    np.testing.assert_allclose(route.forward[2], [1.0, 0.0])
    np.testing.assert_allclose(route.forward[3], [0.0, 1.0])  # the outgoing segment at a vertex
    assert len(route) == 7 and route.length == pytest.approx(5.5)
    with pytest.raises(RouteError, match="at least two distinct points"):
        densify([[1.0, 1.0], [1.0, 1.0]])


def test_keypoint_length_is_straight_line_sum() -> None:
    assert keypoint_length([[0, 0], [3, 4], [3, 10]]) == pytest.approx(11.0)
    assert keypoint_length([[0, 0, 0], [0, 0, 2]]) == pytest.approx(2.0)
    assert keypoint_length([[5, 5]]) == 0.0


def test_route_completion_when_the_ego_stops_at_40_5_m() -> None:
    rc = RouteCompletion(densify([[0.0, 0.0], [100.0, 0.0]]))
    advanced = sum(rc.update((x, 0.3)) for x in np.arange(0.0, 40.51, 0.5))
    for _ in range(100):  # standing still changes nothing
        advanced += rc.update((40.5, 0.3))
    assert rc.index == 40  # waypoint 40 passed (0.5 m beyond it), 41 not
    assert rc.rc == pytest.approx(40.0)
    assert advanced == pytest.approx(40.0)
    assert not rc.completed
    rc.update((10.0, 0.0))  # reversing never lowers RC
    assert rc.rc == pytest.approx(40.0)


def test_route_completion_needs_rc_above_99_and_the_goal_within_10_m() -> None:
    rc = RouteCompletion(densify([[0.0, 0.0], [200.0, 0.0]]))
    for x in np.arange(0.0, 199.51, 0.5):
        rc.update((x, 12.0))  # driving 12 m beside the route line
    assert rc.rc == pytest.approx(99.5)
    assert math.dist((199.5, 12.0), (200.0, 0.0)) > 10.0
    assert not rc.completed
    rc.update((199.5, 5.0))  # 5.02 m from the goal
    assert rc.completed and rc.rc == 100.0


def test_route_completion_does_not_lose_track_on_coarse_ticks() -> None:
    rc = RouteCompletion(densify([[0.0, 0.0], [100.0, 0.0]]))
    for x in np.arange(0.0, 50.1, 2.5):  # 2.5 m per tick > the 2-waypoint window
        rc.update((x, 0.0))
    assert rc.index == 49  # x = 50 is not *past* waypoint 50
    assert rc.rc == pytest.approx(49.0)


# ------------------------------------------------------------------------------------------------------------
# Collisions
# ------------------------------------------------------------------------------------------------------------


def _drive_collisions(
    contacts: dict[float, list[tuple[str, int]]], speed: float = 10.0, t_end: float = 10.0
) -> list[Infraction]:
    """Tick a CollisionMonitor at 20 Hz with the ego moving along x; contacts maps tick time -> raw events."""
    monitor = CollisionMonitor()
    out: list[Infraction] = []
    for k in range(round(t_end / DT) + 1):
        t = round(k * DT, 10)
        ego = (speed * t, 0.0)
        raw = [(t, kind, other, ego) for kind, other in contacts.get(t, [])]
        out += monitor.update(t, ego, raw)
    return out


def test_same_actor_within_5_s_counts_once() -> None:
    events = _drive_collisions({2.0: [("vehicle", 7)], 6.0: [("vehicle", 7)]})
    assert [e.time for e in events] == [2.0]
    assert events[0].kind is InfractionKind.COLLISION_VEHICLE
    assert (
        events[0].message
        == "Agent collided against object with type=vehicle and id=7 at (x=20.0, y=0.0, z=0.0)"
    )


def test_same_actor_after_5_s_counts_again() -> None:
    events = _drive_collisions({2.0: [("vehicle", 7)], 8.0: [("vehicle", 7)]})
    assert [e.time for e in events] == [2.0, 8.0]


def test_contact_held_over_many_ticks_counts_once() -> None:
    contacts = {round(2.0 + k * DT, 10): [("pedestrian", 3)] for k in range(40)}
    events = _drive_collisions(contacts, speed=1.0)
    assert len(events) == 1 and events[0].kind is InfractionKind.COLLISION_PEDESTRIAN


def test_different_actors_within_3_m_count_once_until_the_place_is_forgotten() -> None:
    # ego at 1 m/s: vehicle 1 at x=1, vehicle 2 at x=2.5 (1.5 m away: dropped), vehicle 3 at x=7 (the place
    # is forgotten once the ego passed x=6, more than 5 m from x=1; x=2.5 was never remembered)
    contacts = {1.0: [("vehicle", 1)], 2.5: [("vehicle", 2)], 7.0: [("vehicle", 3)]}
    events = _drive_collisions(contacts, speed=1.0)
    assert [e.data["other_id"] for e in events] == [1, 3]


def test_collision_kinds_map_to_leaderboard_groups() -> None:
    monitor = CollisionMonitor()
    raw: list[RawCollision] = [
        CollisionEvent(0.0, ActorKind.CYCLIST, 1, (0.0, 0.0), 3.0),
        (0.0, "obstacle", 2, (10.0, 0.0)),
        (0.0, "pedestrian", 3, (20.0, 0.0)),
        (0.0, "ego", 4, (30.0, 0.0)),  # not an obstacle group: ignored
    ]
    kinds = [e.kind for e in monitor.update(0.0, (0.0, 0.0), raw)]
    assert kinds == [
        InfractionKind.COLLISION_VEHICLE,
        InfractionKind.COLLISION_LAYOUT,
        InfractionKind.COLLISION_PEDESTRIAN,
    ]


# ------------------------------------------------------------------------------------------------------------
# Red lights
# ------------------------------------------------------------------------------------------------------------


def _drive_through_light(
    state: str | LightState, step: float = 0.5, heading: float = 0.0
) -> list[Infraction]:
    monitor = RedLightMonitor(ego_half_length=2.5)
    line = LightLine("L1", (50.0, -2.0), (50.0, 2.0), (1.0, 0.0), state)
    out: list[Infraction] = []
    prev = None
    xs = np.arange(40.0, 60.01, step) if heading == 0.0 else np.arange(60.0, 39.99, -step)
    for k, x in enumerate(xs):
        out += monitor.update(k * DT, prev, (x, 0.0), heading, [line])
        prev = (x, 0.0)
    return out


def test_running_a_red_light_counts_once() -> None:
    events = _drive_through_light("red")
    assert len(events) == 1
    ev = events[0]
    assert ev.kind is InfractionKind.RED_LIGHT and ev.data["id"] == "L1"
    assert ev.data["ego_position"] == [52.0, 0.0]  # the tail (0.8 x 2.5 m behind centre) reaches the line
    assert ev.message == "Agent ran a red light L1 at (x=50.0, y=0.0, z=0.0)"
    assert len(_drive_through_light(LightState.RED)) == 1


def test_yellow_and_green_never_count() -> None:
    assert _drive_through_light("yellow") == []
    assert _drive_through_light(LightState.GREEN) == []


def test_red_light_only_counts_along_the_lane_direction() -> None:
    assert _drive_through_light("red", heading=math.pi) == []


def test_red_light_is_not_stepped_over_on_a_coarse_tick() -> None:
    assert len(_drive_through_light("red", step=8.0)) == 1  # 40 -> 48 -> 56: LB's static tail test misses it


def test_red_light_accepts_tuples() -> None:
    monitor = RedLightMonitor()
    lights = [("L2", (50.0, -2.0), (50.0, 2.0), (1.0, 0.0), "red")]
    assert len(monitor.update(1.0, (52.5, 0.0), (53.0, 0.0), 0.0, lights)) == 1


def test_segments_intersect() -> None:
    assert segments_intersect((0, 0), (2, 0), (1, -1), (1, 1))
    assert segments_intersect((0, 0), (1, 0), (1, -1), (1, 1))  # touching counts
    assert not segments_intersect((0, 0), (0.9, 0), (1, -1), (1, 1))
    assert not segments_intersect((0, 0), (2, 0), (0, 1), (2, 1))  # parallel


# ------------------------------------------------------------------------------------------------------------
# Stop signs
# ------------------------------------------------------------------------------------------------------------

STOP = StopLine("S1", (50.0, -2.0), (50.0, 2.0), (1.0, 0.0))


def _drive_through_stop(speed_at) -> list[Infraction]:  # type: ignore[no-untyped-def]
    """Drive x = 0 -> 70 in 0.25 m steps; ``speed_at(x)`` gives the speed reported at each x [m/s]."""
    monitor = StopSignMonitor([STOP])
    out: list[Infraction] = []
    for k, x in enumerate(np.arange(0.0, 70.01, 0.25)):
        out += monitor.update(k * DT, (x, 0.0), 0.0, speed_at(x))
    return out


def test_running_a_stop_without_a_full_stop_counts_once() -> None:
    events = _drive_through_stop(lambda x: 8.0)
    assert len(events) == 1
    assert events[0].kind is InfractionKind.STOP_SIGN
    assert events[0].message == "Agent ran a stop with id=S1 at (x=50.0, y=0.0, z=0.0)"


def test_a_full_stop_inside_the_window_clears_the_stop() -> None:
    assert _drive_through_stop(lambda x: 0.0 if x == 45.0 else 8.0) == []


def test_slowing_to_2_m_s_is_not_a_stop() -> None:
    assert len(_drive_through_stop(lambda x: 2.0 if 40.0 <= x <= 49.0 else 8.0)) == 1


def test_a_stop_before_the_proximity_window_does_not_count() -> None:
    assert len(_drive_through_stop(lambda x: 0.0 if x == 25.0 else 8.0)) == 1  # 25 m upstream > 20 m


def test_stop_sign_ignores_traffic_driving_the_other_way() -> None:
    monitor = StopSignMonitor([STOP])
    out = []
    for k, x in enumerate(np.arange(70.0, 0.0, -0.5)):
        out += monitor.update(k * DT, (x, 0.0), math.pi, 8.0)
    assert out == []


# ------------------------------------------------------------------------------------------------------------
# Off-road, deviation, blocked, timeout
# ------------------------------------------------------------------------------------------------------------


def test_off_road_share_of_the_completed_route() -> None:
    monitor = OffRoadMonitor()
    for k in range(100):
        monitor.update(1.0, outside_lanes=40 <= k < 45, wrong_lane=45 <= k < 50)
    assert monitor.total_distance == 100.0 and monitor.wrong_distance == 10.0
    [event] = monitor.finish(30.0, (100.0, 0.0))
    assert event.data["percentage"] == pytest.approx(10.0)
    assert (
        event.message
        == "Agent went outside its route lanes for about 10.0 meters (10.0% of the completed route)"
    )
    assert monitor.finish(30.0) == []  # one event per route
    clean = OffRoadMonitor()
    clean.update(5.0, outside_lanes=False)
    assert clean.finish(1.0) == []


def test_route_deviation_hard_distance() -> None:
    route = densify([[0.0, 0.0], [100.0, 0.0]])
    monitor = RouteDeviationMonitor(route)
    assert all(monitor.update(x / 10.0, (x, 0.0)) == [] for x in np.arange(0.0, 10.01, 0.5))
    assert monitor.update(1.0, (10.0, 7.9)) == []
    [event] = monitor.update(1.05, (10.0, 8.1))
    assert event.kind is InfractionKind.ROUTE_DEVIATION
    assert event.message == "Agent deviated from the route at (x=10.0, y=8.1, z=0.0)"
    assert monitor.update(1.1, (10.0, 20.0)) == []  # spent


def test_route_deviation_soft_distance_over_30_percent_of_the_route() -> None:
    route = densify([[0.0, 0.0], [100.0, 0.0]])
    monitor = RouteDeviationMonitor(route)
    events: list[Infraction] = []
    x = 0.0
    while not events and x < 100:
        # 5 m beside the route: beyond soft (4 m), within hard (8 m)
        events = monitor.update(x / 10.0, (x, 5.0))
        x += 0.5
    assert events and events[0].position == (30.5, 5.0)  # waypoint 31 (ties go forward) puts 31 m > 30 % out
    near = RouteDeviationMonitor(route)
    assert all(near.update(x / 10.0, (x, 3.5)) == [] for x in np.arange(0.0, 100.0, 0.5))  # one lane over


def test_blocked_after_60_s_below_0_1_m_s() -> None:
    monitor = BlockedMonitor()
    events: list[Infraction] = []
    for k in range(int(80 / DT)):
        t = round(k * DT, 10)
        speed = 5.0 if t < 10.0 else 0.05  # moving for 10 s, then stuck
        events += monitor.update(t, (0.0, 0.0), speed)
    assert len(events) == 1
    assert events[0].kind is InfractionKind.VEHICLE_BLOCKED
    assert events[0].time == pytest.approx(70.0)  # last moving tick 9.95 s, then more than 60 s
    assert events[0].message == "Agent got blocked at (x=0.0, y=0.0, z=0.0)"


def test_blocked_timer_restarts_when_the_ego_moves() -> None:
    monitor = BlockedMonitor()
    events = []
    for k in range(int(120 / DT)):
        t = round(k * DT, 10)
        events += monitor.update(t, (0.0, 0.0), 1.0 if t == 50.0 else 0.0)
    assert [e.time for e in events] == [pytest.approx(110.05)]  # the first tick more than 60 s after 50 s


def test_route_timeout() -> None:
    monitor = TimeoutMonitor(dense_length=100.0)
    assert monitor.limit == 85
    assert monitor.update(85.0) == []
    [event] = monitor.update(85.05, (1.0, 2.0))
    assert event.kind is InfractionKind.ROUTE_TIMEOUT and event.message == "Route timeout."
    assert monitor.update(90.0) == []


# ------------------------------------------------------------------------------------------------------------
# Global aggregation and per-km tables
# ------------------------------------------------------------------------------------------------------------


def _record(route_id: str, rc: float, ip: float, length: float, **counts: int) -> RouteScore:
    return RouteScore(
        route_id=route_id,
        index=int(route_id[-1]),
        rc=rc,
        ip=ip,
        ds=driving_score(rc, ip),
        counts=_counts(**counts),
        off_pct=0.0,
        route_length=length,
        km_driven=rc / 100.0 * length / 1000.0,
        odometer_km=0.0,
        status="Completed" if rc == 100.0 else "Failed",
    )


MATRIX = [
    _record("r0", 100.0, 0.6, 1000.0, collisions_vehicle=1),
    _record("r1", 50.0, 0.6**2 * 0.7, 2000.0, collisions_vehicle=2, red_light=1),
    _record("r2", 0.0, 0.6**2, 500.0, collisions_vehicle=2),
]


def test_per_km_tcp_leaderboard_variant_uses_rc_in_percent_and_the_0_001_floor() -> None:
    rates = infractions_per_km(MATRIX, "tcp_leaderboard")
    # 1 / (100 * 1000/1000) + 2 / (50 * 2000/1000) + 2 / max(0, 0.001)
    assert rates["collisions_vehicle"] == pytest.approx(0.01 + 0.02 + 2000.0)
    assert rates["red_light"] == pytest.approx(0.01)
    assert rates["collisions_pedestrian"] == 0.0


def test_per_km_variant_is_total_count_over_total_km() -> None:
    rates = infractions_per_km(MATRIX, "per_km")
    # 5 collisions, 1 red light over 1.0 + 1.0 + 0.0 km
    assert rates["collisions_vehicle"] == pytest.approx(2.5)
    assert rates["red_light"] == pytest.approx(0.5)
    assert math.isnan(infractions_per_km([MATRIX[2]], "per_km")["collisions_vehicle"])
    with pytest.raises(ValueError, match="unknown per-km variant"):
        infractions_per_km(MATRIX, "per_route")  # type: ignore[arg-type]


def test_three_per_km_variants_on_the_issue_case_sixteen_one_km_routes_one_collision_each() -> None:
    routes = [_record(f"r{i % 10}", 100.0, 0.6, 1000.0, collisions_vehicle=1) for i in range(16)]
    assert infractions_per_km(routes, "lb1")["collisions_vehicle"] == pytest.approx(16.0)  # sum of 1/km rates
    assert infractions_per_km(routes, "tcp_leaderboard")["collisions_vehicle"] == pytest.approx(0.16)
    assert infractions_per_km(routes, "per_km")["collisions_vehicle"] == pytest.approx(1.0)


def test_per_km_lb1_variant_sums_per_route_rates_with_rc_as_a_fraction_and_the_floor() -> None:
    rates = infractions_per_km(MATRIX, "lb1")
    # 1 / (1.0 x 1 km) + 2 / (0.5 x 2 km) + 2 / max(0 km, 0.001 km)
    assert rates["collisions_vehicle"] == pytest.approx(1.0 + 2.0 + 2000.0)
    assert rates["red_light"] == pytest.approx(1.0)
    assert rates["collisions_pedestrian"] == 0.0
    assert set(PER_KM_SOURCES) == set(PER_KM_VARIANTS) == {"lb1", "tcp_leaderboard", "per_km"}
    assert PER_KM_SOURCES["lb1"] == "CARLA LB 1.0"


def test_missing_records_count_as_zero_in_the_means_and_the_std_as_lb_computes_it() -> None:
    # two records of four planned: LB divides the sums by 4 and the squared deviations by 4 - 1
    g = aggregate(MATRIX[:2], total_routes=4)
    ds = [60.0, 50.0 * 0.252]
    mean = sum(ds) / 4
    assert g.ds == pytest.approx(18.15) == pytest.approx(mean)
    assert g.rc == pytest.approx(37.5)
    assert g.ds_std == pytest.approx(math.sqrt(((60.0 - mean) ** 2 + (12.6 - mean) ** 2) / 3))
    assert g.n_routes == 4 and g.n_records == 2
    assert g.infraction_counts["collisions_vehicle"] == 3  # counts and per-km: over the records there are
    assert g.infractions_per_km["lb1"]["collisions_vehicle"] == pytest.approx(1.0 + 2.0)
    assert g.to_dict()["n_records"] == 2
    with pytest.raises(ValueError, match="3 records for total_routes=2"):
        aggregate(MATRIX, total_routes=2)


def test_global_scores_are_plain_means_not_a_product() -> None:
    g = aggregate(MATRIX)
    ds = [60.0, 50.0 * 0.252, 0.0]
    assert g.ds == pytest.approx(sum(ds) / 3)
    assert g.rc == pytest.approx(50.0)
    assert g.ip == pytest.approx((0.6 + 0.252 + 0.36) / 3)
    assert g.ds == pytest.approx(24.2)
    assert g.rc * g.ip == pytest.approx(20.2)  # the leaderboard's DS is not RC x IP of the means
    assert g.rc_std == pytest.approx(50.0)  # sample std of (100, 50, 0)
    assert g.status == "Failed" and [e[0] for e in g.exceptions] == ["r1", "r2"]
    assert g.infraction_counts["collisions_vehicle"] == 5
    assert g.km_driven == pytest.approx(2.0)
    assert set(g.infractions_per_km) == {"lb1", "tcp_leaderboard", "per_km"}
    as_dict = g.to_dict()
    assert "per_km_variants" in as_dict and as_dict["scores"]["score_route"] == pytest.approx(50.0)


def test_global_std_is_nan_for_one_record_and_records_may_be_dicts() -> None:
    g = aggregate([MATRIX[0].to_dict()])
    assert g.ds == pytest.approx(60.0) and math.isnan(g.ds_std)
    assert g.status == "Completed"
    assert aggregate([MATRIX[0]], total_routes=2).ds == pytest.approx(30.0)  # LB divides by total_routes


# ------------------------------------------------------------------------------------------------------------
# Import hygiene
# ------------------------------------------------------------------------------------------------------------

_HEAVY = ("torch", "gymnasium", "highway_env")


def test_scoring_itself_needs_no_heavy_import() -> None:
    """With torch, gymnasium and highway_env made unimportable, scoring still imports and scores."""
    code = textwrap.dedent(
        f"""
        import importlib.abc, sys
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split('.')[0] in {_HEAVY!r}:
                    raise ImportError('blocked: ' + name)
                return None
        sys.meta_path.insert(0, Block())
        import dtcp_bench.scoring as s
        assert s.driving_score(50.0, 0.5) == 25.0
        """
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_importing_scoring_loads_no_heavy_module() -> None:
    code = (
        "import dtcp_bench.scoring, sys; "
        f"assert not any(m.split('.')[0] in {_HEAVY!r} for m in sys.modules), "
        f"sorted({{m.split('.')[0] for m in sys.modules}} & set({_HEAVY!r}))"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------------------------------------------------
# The lb1 criteria preset
# ------------------------------------------------------------------------------------------------------------


def test_lb1_criteria_take_lb_own_values_where_the_default_rescales_them() -> None:
    assert get_criteria("lb1") is LB1_CRITERIA and get_criteria("dtcp") is DEFAULT_CRITERIA
    assert (DEFAULT_CRITERIA.deviation_hard, DEFAULT_CRITERIA.deviation_soft) == (8.0, 4.0)
    assert (LB1_CRITERIA.deviation_hard, LB1_CRITERIA.deviation_soft) == (30.0, 15.0)
    assert (DEFAULT_CRITERIA.blocked_time, LB1_CRITERIA.blocked_time) == (60.0, 180.0)
    assert (DEFAULT_CRITERIA.tick_frequency, LB1_CRITERIA.tick_frequency) == (10.0, 20.0)
    assert LB1_CRITERIA.version != DEFAULT_CRITERIA.version  # a resume never mixes the two
    same = {"version", "deviation_hard", "deviation_soft", "blocked_time", "tick_frequency"}
    table, lb1 = criteria_table_dict(DEFAULT_CRITERIA), criteria_table_dict(LB1_CRITERIA)
    assert table["penalties"] == lb1["penalties"]
    for name, entry in table["thresholds"].items():
        if name not in same:
            assert lb1["thresholds"][name]["value"] == entry["value"], name
    with pytest.raises(KeyError, match=r"unknown criteria preset 'lb2'.*Did you mean \"lb1\""):
        get_criteria("lb2")


def test_lb1_blocked_monitor_waits_180_s() -> None:
    monitor = BlockedMonitor(LB1_CRITERIA)
    events = [e for k in range(3700) for e in monitor.update(k * DT, (0.0, 0.0), 0.0)]
    assert [round(e.time, 2) for e in events] == [180.05]  # first tick past 180 s at 20 Hz
