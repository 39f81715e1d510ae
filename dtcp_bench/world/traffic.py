"""Traffic control: signal phase cycles per junction and the junction manager that grants right of way.

Signals are pure functions of simulated time and a per-junction offset drawn from the episode seed, so the
same seed gives the same phases. The junction manager decides, for background traffic, when a vehicle waiting
at a junction may enter it: the box must be clear of vehicles on conflicting connectors, stop-controlled and
uncontrolled junctions serve waiting vehicles first come first served, and left turns on green yield to
oncoming traffic that is close.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dtcp_bench.types import EdgeKey, JunctionKind, LightState, RoadOption
from dtcp_bench.world.town_model import Junction, Town

CONFLICT_CLEARANCE = 2.6  # [m] two connector centre lines closer than this conflict
ONCOMING_HORIZON = 4.0  # [s] a left turner yields to oncoming traffic that would arrive within this time
ONCOMING_MIN_DISTANCE = 8.0  # [m] ... or that is at least this close to the junction


@dataclass(frozen=True)
class SignalPlan:
    """Two-phase cycle: group 0 (N/S arms) then group 1 (E/W arms), each green → yellow → all-red."""

    green: float  # [s]
    yellow: float  # [s]
    all_red: float  # [s]
    offset: float  # [s] where in the cycle the junction starts at t = 0

    @property
    def cycle(self) -> float:
        return 2 * (self.green + self.yellow + self.all_red)

    def state(self, group: int, time: float) -> LightState:
        phase_len = self.green + self.yellow + self.all_red
        t = (time + self.offset) % self.cycle
        active = 0 if t < phase_len else 1
        if active != group:
            return LightState.RED
        t_in = t - active * phase_len
        if t_in < self.green:
            return LightState.GREEN
        if t_in < self.green + self.yellow:
            return LightState.YELLOW
        return LightState.RED


class TrafficControl:
    """Light states of every approach and junction right-of-way for one episode."""

    def __init__(self, town: Town, rng: np.random.Generator) -> None:
        self.town = town
        self.plans: dict[str, SignalPlan] = {}
        for jid in sorted(town.junctions):
            j = town.junctions[jid]
            if j.kind == JunctionKind.SIGNALISED:
                timing = j.signal
                cycle = 2 * (timing.green + timing.yellow + timing.all_red)
                self.plans[jid] = SignalPlan(
                    timing.green, timing.yellow, timing.all_red, float(rng.uniform(0, cycle))
                )
        self.approach_by_edge = {a.edge: i for i, a in enumerate(town.approaches)}
        self.conflicts = {jid: _conflict_table(town, j) for jid, j in town.junctions.items() if j.connectors}
        # Vehicles waiting at a junction entry, in arrival order: junction -> {vehicle id: arrival time}
        self.waiting: dict[str, dict[int, float]] = {jid: {} for jid in town.junctions}
        self.overrides: dict[int, LightState] = {}  # approach index -> forced state (scenarios)
        self._states_cache: tuple[float, dict[int, LightState], tuple[LightState, ...]] | None = None
        # light_states: approach i reads flat slot 2 * (its junction's plan) + its signal group
        self._plan_list = list(self.plans.values())
        plan_of = {jid: k for k, jid in enumerate(self.plans)}
        self._state_slot = [
            2 * plan_of[a.junction] + a.signal_group if a.junction in plan_of else -1 for a in town.approaches
        ]

    def light_state(self, approach_index: int, time: float) -> LightState:
        if approach_index in self.overrides:
            return self.overrides[approach_index]
        a = self.town.approaches[approach_index]
        plan = self.plans.get(a.junction)
        if plan is None:
            return LightState.GREEN  # stop-sign approaches have no light
        return plan.state(a.signal_group, time)

    def light_states(self, time: float) -> tuple[LightState, ...]:
        """Every approach's :meth:`light_state` at ``time``: each junction's plan is evaluated once and the
        tuple is kept for repeated calls at the same time (the scene, the scorer and the expert all ask)."""
        cached = self._states_cache
        if cached is not None and cached[0] == time and cached[1] == self.overrides:
            return cached[2]
        flat: list[LightState] = []
        for plan in self._plan_list:
            flat += (plan.state(0, time), plan.state(1, time))
        flat.append(LightState.GREEN)  # slot -1: no plan (stop signs, uncontrolled)
        states = tuple([flat[k] for k in self._state_slot])
        if self.overrides:
            states = tuple(self.overrides.get(i, st) for i, st in enumerate(states))
        self._states_cache = (time, dict(self.overrides), states)
        return states

    def may_enter(
        self,
        vehicle_id: int,
        junction: Junction,
        connector: EdgeKey,
        occupants: dict[EdgeKey, list[int]],
        approaching: list[tuple[int, EdgeKey, float, float]],
        time: float,
    ) -> bool:
        """Whether a background vehicle waiting to take ``connector`` may enter ``junction`` now.

        ``occupants``: vehicle ids on each connector of this junction. ``approaching``: (id, connector they
        will take, distance to the box [m], speed [m/s]) of vehicles on this junction's incoming roads.
        """
        conflicts = self.conflicts.get(junction.id, {}).get(connector, set())
        for other_edge in conflicts:
            if any(v != vehicle_id for v in occupants.get(other_edge, [])):
                return False
        option = junction.connectors.get(connector)
        if junction.kind == JunctionKind.SIGNALISED and option == RoadOption.LEFT:
            for vid, edge, dist, speed in approaching:
                if vid == vehicle_id or edge not in conflicts:
                    continue
                if self.town.junctions[junction.id].connectors.get(edge) == RoadOption.LEFT:
                    continue
                state = self._state_of_connector(edge, time)
                if state == LightState.RED:
                    continue
                if dist < ONCOMING_MIN_DISTANCE or dist < speed * ONCOMING_HORIZON:
                    return False
        if junction.kind in (JunctionKind.STOP, JunctionKind.UNCONTROLLED):
            queue = self.waiting[junction.id]
            mine = queue.get(vehicle_id, time)
            for vid, arrived in queue.items():
                if vid == vehicle_id or arrived > mine or (arrived == mine and vid > vehicle_id):
                    continue
                other = next((e for v, e, _, _ in approaching if v == vid), None)
                if other is not None and other in conflicts:
                    return False
        return True

    def _state_of_connector(self, connector: EdgeKey, time: float) -> LightState:
        edge_in = next((e for e in self.approach_by_edge if e[1] == connector[0]), None)
        if edge_in is None:
            return LightState.GREEN
        return self.light_state(self.approach_by_edge[edge_in], time)


def _sample_lane_polyline(lane, step: float = 1.0) -> np.ndarray:
    n = max(2, int(np.ceil(lane.length / step)) + 1)
    return np.array([lane.position(s, 0.0) for s in np.linspace(0.0, lane.length, n)])


def _conflict_table(town: Town, junction: Junction) -> dict[EdgeKey, set[EdgeKey]]:
    """For each connector, the connectors whose paths come within CONFLICT_CLEARANCE of it (same origin
    excluded)."""
    net = town.network
    paths: dict[EdgeKey, list[np.ndarray]] = {}
    for key in junction.connectors:
        paths[key] = [_sample_lane_polyline(lane) for lane in net.graph[key[0]][key[1]]]  # type: ignore[attr-defined]
    table: dict[EdgeKey, set[EdgeKey]] = {k: set() for k in paths}
    keys = sorted(paths)
    for i, a in enumerate(keys):
        for b in keys[i + 1 :]:
            pa = np.concatenate(paths[a])
            pb = np.concatenate(paths[b])
            if a[0] == b[0]:
                # same incoming road: lanes that start together form a queue (car following handles it);
                # lanes that start side by side conflict only where one crosses the other
                starts_a = np.array([p[0] for p in paths[a]])
                starts_b = np.array([p[0] for p in paths[b]])
                if np.linalg.norm(starts_a[:, None] - starts_b[None], axis=-1).min() < 0.5:
                    continue
            d = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=-1)
            if d.min() < CONFLICT_CLEARANCE:
                table[a].add(b)
                table[b].add(a)
    return table
