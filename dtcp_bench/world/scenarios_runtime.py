"""Spawning and running the route scenarios of dtcp_bench.world.scenarios inside a RouteDrive episode.

Each scenario is resolved against the planned route at reset (where it stands, which junction it uses) and
refused with a RouteError when the route cannot host it (``at`` beyond the route, no turn after it, a one-lane
road for a cut-in). Static props are spawned at reset; moving actors when the ego comes within the scenario's
trigger distance. Everything random is drawn from the episode seed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dtcp_bench.errors import RouteError
from dtcp_bench.types import JunctionKind, RoadOption
from dtcp_bench.world.actors import Pedestrian, ScriptedCyclist, StaticObstacle, TownVehicle
from dtcp_bench.world.road import TownRoad
from dtcp_bench.world.route import PlannedRoute
from dtcp_bench.world.scenarios import (
    CutIn,
    CyclistAfterTurn,
    LeadVehicleBrake,
    ObstacleInLane,
    PedestrianOccluded,
    RedLightRunner,
    UnprotectedLeftTurn,
)
from dtcp_bench.world.town_layout import DIRECTIONS, direction_name, node_in, right_of
from dtcp_bench.world.town_model import Town

KERB_STEP = 1.0  # [m] walkers and cyclists wait this far beyond the kerb
OCCLUDER_SIZE = (4.8, 2.1)  # [m] the parked van hiding a walker (length, width)
SCRIPTED_CLEAR_TIME = 5.0  # [s] a scripted cyclist leaves this long after finishing its crossing
BRAKE_HOLD = 3.0  # [s] a braking lead car stays stopped this long before driving on
CUT_IN_LEAD = 2.0  # [m] bumper gap ahead of the ego at which the cut-in car changes lane


@dataclass(frozen=True)
class ScenarioWorld:
    """What the scenario runner may use of its episode: the road it spawns actors on, the town and the planned
    route, the episode's actor numbering and the ego's progress along the route."""

    road: TownRoad
    town: Town
    route: PlannedRoute
    new_actor_id: Callable[[], int]  # the next free actor id of the episode
    ego_progress_s: Callable[[], float]  # [m] the ego's progress along the route


@dataclass
class _Active:
    spec: Any
    trigger_s: float  # [m] along the route: the ego's progress that starts it
    data: dict[str, Any] = field(default_factory=dict)
    triggered: bool = False
    done: bool = False
    actors: list[Any] = field(default_factory=list)


class ScenarioRunner:
    """The scenarios of one episode: resolved against the route at reset, triggered and run step by step."""

    def __init__(self, world: ScenarioWorld, specs: list, rng: np.random.Generator) -> None:
        self.world = world
        self.rng = rng
        self.items: list[_Active] = []
        route = world.route
        for k, spec in enumerate(specs):
            if spec.at > route.length:
                raise RouteError(
                    None, f"route.scenarios.{k}.at", f"at most the route length {route.length:.0f} m", spec.at
                )
            try:
                item = self._resolve(spec)
            except ValueError as exc:
                raise RouteError(
                    None, f"route.scenarios.{k}", f"a route that can host {spec.kind}", str(exc)
                ) from None
            self.items.append(item)

    # ------------------------------------------------------------------ geometry helpers
    def _pose(self, s: float) -> tuple[np.ndarray, float, int]:
        route = self.world.route
        i = route.index_at(s)
        return route.points[i].copy(), float(route.headings[i]), int(route.edge_index[i])

    def _kerb_offsets(self, edge_idx: int) -> tuple[float, float]:
        """Distances [m] from the route lane's centre to its right kerb and to the far (left) kerb."""
        world = self.world
        a, b, lane_id = world.route.lanes[edge_idx]
        net = world.town.network
        n = len(net.graph[a][b])
        w = world.town.lane_width
        back = len(net.graph.get(b.replace(".in", ".out"), {}).get(a.replace(".out", ".in"), [])) or n
        return (n - 1 - lane_id + 0.5) * w, (lane_id + 0.5) * w + back * w

    def _next_junction_edge(
        self,
        s: float,
        want: set[str],
        turns: set[RoadOption] | None = None,
        kinds: set[JunctionKind] | None = None,
    ) -> int:
        route, town = self.world.route, self.world.town
        start = int(route.edge_index[route.index_at(s)])
        for e in range(start, len(route.edges)):
            info = town.edges[route.edges[e]]
            if info.kind not in want:
                continue
            if turns is not None and info.turn not in turns:
                continue
            if kinds is not None and (
                info.junction is None or town.junctions[info.junction].kind not in kinds
            ):
                continue
            return e
        raise ValueError(f"no suitable junction on the route after {s:.0f} m")

    # ------------------------------------------------------------------ resolution at reset
    def _resolve(self, spec) -> _Active:
        """Where a scenario stands on the route and when it starts; static props are spawned now."""
        resolvers: list[tuple[type, Callable[[Any], _Active]]] = [
            (ObstacleInLane, self._resolve_obstacle),
            (PedestrianOccluded, self._resolve_pedestrian),
            (CyclistAfterTurn, self._resolve_cyclist),
            (RedLightRunner, self._resolve_red_light_runner),
            (UnprotectedLeftTurn, self._resolve_left_turn),
            (LeadVehicleBrake, self._resolve_lead_brake),
            (CutIn, self._resolve_cut_in),
        ]
        for kind, resolve in resolvers:
            if isinstance(spec, kind):
                return resolve(spec)
        raise ValueError(f"unsupported scenario {spec!r}")

    def _resolve_obstacle(self, spec: ObstacleInLane) -> _Active:
        world = self.world
        p, h, _ = self._pose(spec.at)
        u = np.array([math.cos(h), math.sin(h)])
        pos = p + right_of(u) * spec.lateral
        item = _Active(spec, trigger_s=-1.0)
        ob = StaticObstacle(world.road, pos, h, spec.length, spec.width, actor_id=world.new_actor_id())
        world.road.objects.append(ob)
        item.actors.append(ob)
        item.triggered = item.done = True
        return item

    def _resolve_pedestrian(self, spec: PedestrianOccluded) -> _Active:
        world = self.world
        p, h, e = self._pose(spec.at)
        u = np.array([math.cos(h), math.sin(h)])
        kerb_right, kerb_left = self._kerb_offsets(e)
        side = right_of(u) if spec.side == "right" else -right_of(u)
        near, far = (kerb_right, kerb_left) if spec.side == "right" else (kerb_left, kerb_right)
        start = p + side * (near + KERB_STEP)
        end = p - side * (far + KERB_STEP)
        item = _Active(
            spec,
            trigger_s=spec.at - spec.trigger_distance,
            data={"start": start, "end": end, "point_s": spec.at},
        )
        if spec.occluder:
            van_pos = p - u * (OCCLUDER_SIZE[0] / 2 + 0.8) + side * (near + OCCLUDER_SIZE[1] / 2 + 0.2)
            van = StaticObstacle(world.road, van_pos, h, *OCCLUDER_SIZE, actor_id=world.new_actor_id())
            world.road.objects.append(van)
            item.data["occluder"] = van
        return item

    def _resolve_cyclist(self, spec: CyclistAfterTurn) -> _Active:
        route, town = self.world.route, self.world.town
        e = self._next_junction_edge(spec.at, {"connector", "exit"}, turns=None)
        while town.edges[route.edges[e]].kind == "connector" and town.edges[route.edges[e]].turn not in (
            RoadOption.LEFT,
            RoadOption.RIGHT,
        ):
            e = self._next_junction_edge(route.edge_start_s(e + 1), {"connector", "exit"})
        if e + 1 >= len(route.edges):
            raise ValueError("the turn is the route's last edge: no road after it for the cyclist")
        s_exit = route.edge_start_s(e + 1)
        s_wait = s_exit + 8.0
        if s_wait > route.length:
            raise ValueError("the route ends too soon after its turn")
        q, hq, e_out = self._pose(s_wait)
        uq = np.array([math.cos(hq), math.sin(hq)])
        kerb_right, kerb_left = self._kerb_offsets(e_out)
        start = q + right_of(uq) * (kerb_right + KERB_STEP)
        end = q - right_of(uq) * (kerb_left + KERB_STEP)
        return _Active(
            spec,
            trigger_s=s_wait - spec.trigger_distance,
            data={"start": start, "end": end, "point_s": s_wait},
        )

    def _resolve_red_light_runner(self, spec: RedLightRunner) -> _Active:
        route, town = self.world.route, self.world.town
        e = self._next_junction_edge(spec.at, {"connector"}, kinds={JunctionKind.SIGNALISED})
        info = town.edges[route.edges[e]]
        junction = town.junctions[info.junction or ""]
        arm_in = info.arm_in or "E"
        d_in = DIRECTIONS[arm_in]
        crossing = [a for a in junction.arms if abs(float(np.dot(DIRECTIONS[a], d_in))) < 1e-6]
        if not crossing:
            raise ValueError(f"junction {junction.id} has no crossing arm")
        arm = crossing[int(self.rng.integers(len(crossing)))]
        s_box = route.edge_start_s(e)
        return _Active(
            spec,
            trigger_s=s_box - spec.trigger_distance,
            data={"junction": junction.id, "arm": arm, "s_box": s_box},
        )

    def _resolve_left_turn(self, spec: UnprotectedLeftTurn) -> _Active:
        route, town = self.world.route, self.world.town
        e = self._next_junction_edge(spec.at, {"connector"}, turns={RoadOption.LEFT})
        info = town.edges[route.edges[e]]
        junction = town.junctions[info.junction or ""]
        arm_in = info.arm_in or "E"
        opposite = direction_name(-DIRECTIONS[arm_in])
        if opposite not in junction.arms:
            raise ValueError(f"junction {junction.id} has no oncoming arm opposite {arm_in}")
        s_box = route.edge_start_s(e)
        return _Active(
            spec,
            trigger_s=s_box - spec.trigger_distance,
            data={"junction": junction.id, "arm": opposite, "s_box": s_box},
        )

    def _resolve_lead_brake(self, spec: LeadVehicleBrake) -> _Active:
        return _Active(spec, trigger_s=max(0.0, spec.at - spec.trigger_distance))

    def _resolve_cut_in(self, spec: CutIn) -> _Active:
        route, town = self.world.route, self.world.town
        _, _, e = self._pose(spec.at)
        a, b, _ = route.lanes[e]
        if len(town.network.graph[a][b]) < 2:
            raise ValueError(
                f"a cut-in needs a multi-lane road at {spec.at:.0f} m; edge {a}->{b} has one lane"
            )
        return _Active(spec, trigger_s=max(0.0, spec.at - spec.trigger_distance))

    # ------------------------------------------------------------------ per step
    def update(self) -> None:
        world = self.world
        s_ego = world.ego_progress_s()
        speed = float(world.road.ego.speed)
        for item in self.items:
            if item.done:
                continue
            lead = getattr(item.spec, "trigger_time", 0.0) * speed  # [m] a time-based trigger's reach
            trigger_s = min(item.trigger_s, item.data.get("point_s", item.trigger_s) - lead)
            if not item.triggered and s_ego >= trigger_s:
                item.triggered = True
                self._trigger(item, s_ego)
            elif item.triggered:
                self._run(item, s_ego)

    def status(self) -> list[dict[str, Any]]:
        return [{"kind": it.spec.kind, "at": it.spec.at, "triggered": it.triggered} for it in self.items]

    def _spawn_vehicle(self, lane_index, s: float, speed: float, route_edges: list, **attrs) -> TownVehicle:
        road = self.world.road
        lane = road.network.get_lane(lane_index)
        v = TownVehicle(
            road,
            lane.position(s, 0.0),
            lane.heading_at(s),
            speed,
            target_lane_index=lane_index,
            target_speed=attrs.pop("target_speed", speed),
            actor_id=self.world.new_actor_id(),
            enable_lane_change=attrs.pop("enable_lane_change", False),
        )
        v.route = [lane_index] + [(a, b, None) for a, b in route_edges]
        for k, val in attrs.items():
            setattr(v, k, val)
        road.vehicles.append(v)
        return v

    def _trigger(self, item: _Active, s_ego: float) -> None:
        """Start a scenario: spawn its moving actors where the ego's progress ``s_ego`` [m] puts them."""
        spec = item.spec
        if isinstance(spec, (PedestrianOccluded, CyclistAfterTurn)):
            self._trigger_crosser(item)
        elif isinstance(spec, (RedLightRunner, UnprotectedLeftTurn)):
            self._trigger_crossing_traffic(item, s_ego)
        elif isinstance(spec, LeadVehicleBrake):
            self._trigger_lead_brake(item, s_ego)
        elif isinstance(spec, CutIn):
            self._trigger_cut_in(item)

    def _trigger_crosser(self, item: _Active) -> None:
        """A walker crosses and then wanders on; a cyclist crosses and is cleared away by _run."""
        road, spec = self.world.road, item.spec
        walker = isinstance(spec, PedestrianOccluded)
        cls = Pedestrian if walker else ScriptedCyclist
        crosser = cls(
            road,
            item.data["start"],
            actor_id=self.world.new_actor_id(),
            speed=spec.speed,
            path=[item.data["end"]],
            crossing=[-1],
            wander=walker,
        )
        delta = item.data["end"] - item.data["start"]
        crosser.heading = math.atan2(delta[1], delta[0])
        road.vehicles.append(crosser)
        item.actors.append(crosser)
        item.done = walker

    def _trigger_crossing_traffic(self, item: _Active, s_ego: float) -> None:
        """Traffic from the crossing (red-light runner) or oncoming (left turn) arm of the junction."""
        town, spec, ego = self.world.town, item.spec, self.world.road.ego
        jid, arm = item.data["junction"], item.data["arm"]
        edge_in = next(k for k in town.edges if k[1] == node_in(jid, arm) and town.edges[k].kind == "road")
        options = town.turn_options(edge_in[1])
        path = options.get(RoadOption.STRAIGHT) or next(iter(options.values()))
        lanes = town.network.graph[edge_in[0]][edge_in[1]]
        lane_id = len(lanes) - 1
        length = lanes[lane_id].length
        if isinstance(spec, RedLightRunner):
            d_ego = max(item.data["s_box"] - s_ego, 1.0)
            t_arrive = max(d_ego / max(float(ego.speed), 4.0), 1.0)
            s0 = float(np.clip(length - spec.speed * t_arrive, 5.0, length - 5.0))
            v = self._spawn_vehicle((*edge_in, lane_id), s0, spec.speed, path, ignores_rules=True)
            item.actors.append(v)
        else:
            speed = 0.8 * (lanes[lane_id].speed_limit or 10.0)
            for k in range(spec.vehicles):
                s0 = length - 15.0 - k * spec.gap
                if s0 < 5.0:
                    break
                item.actors.append(self._spawn_vehicle((*edge_in, lane_id), s0, speed, path))
        item.done = True

    def _trigger_lead_brake(self, item: _Active, s_ego: float) -> None:
        """A car spawned ahead of the ego in its lane, driving the rest of the route (it brakes in _run)."""
        route, town, spec, ego = self.world.route, self.world.town, item.spec, self.world.road.ego
        s_spawn = s_ego + spec.spawn_ahead
        if s_spawn >= route.length - 10.0:
            item.done = True
            return
        i = route.index_at(s_spawn)
        e = int(route.edge_index[i])
        lane_index = route.lanes[e]
        lane = town.network.get_lane(lane_index)
        s_lane = lane.local_coordinates(route.points[i])[0]
        speed = max(float(ego.speed), 5.0)
        v = self._spawn_vehicle(
            lane_index,
            s_lane,
            speed,
            list(route.edges[e + 1 :]),
            target_speed=min(lane.speed_limit or 10.0, speed + 1.0),
        )
        item.actors.append(v)
        item.data.update(progress=i, phase="drive", stopped_at=None)

    def _trigger_cut_in(self, item: _Active) -> None:
        """A faster car beside and behind the ego, in the neighbouring lane (it cuts in in _run)."""
        town, spec, ego = self.world.town, item.spec, self.world.road.ego
        edge = (ego.lane_index[0], ego.lane_index[1])
        lanes = town.network.graph[edge[0]][edge[1]]
        if len(lanes) < 2:
            item.done = True  # the ego is not on the multi-lane road (yet): nothing to cut in from
            return
        own = ego.lane_index[2]
        other = own - 1 if own > 0 else own + 1
        lane = lanes[other]
        s_ego_lane = lane.local_coordinates(ego.position)[0]
        speed = float(ego.speed) + spec.speed_margin
        v = self._spawn_vehicle((*edge, other), max(s_ego_lane - 8.0, 1.0), speed, [], target_speed=speed)
        item.actors.append(v)
        item.data.update(target=(*edge, own), cut=False)

    def _run(self, item: _Active, s_ego: float) -> None:
        road = self.world.road
        spec = item.spec
        t = road.time
        if isinstance(spec, CyclistAfterTurn):
            bike = item.actors[0]
            if not bike.path:
                item.data.setdefault("finished_at", t)
                if t - item.data["finished_at"] > SCRIPTED_CLEAR_TIME and bike in road.vehicles:
                    road.vehicles.remove(bike)
                    item.done = True
        elif isinstance(spec, LeadVehicleBrake):
            v = item.actors[0]
            if v not in road.vehicles:
                item.done = True
                return
            route = self.world.route
            i0 = item.data["progress"]
            window = route.points[i0 : i0 + 30]
            if len(window):
                item.data["progress"] = i0 + int(np.argmin(np.linalg.norm(window - v.position, axis=1)))
            s_lead = float(route.cumulative[item.data["progress"]])
            phase = item.data["phase"]
            if phase == "drive" and s_lead >= spec.at:
                item.data["phase"] = "brake"
                v.override_acceleration = -spec.deceleration
            elif phase == "brake" and v.speed <= 0.05:
                item.data.update(phase="hold", stopped_at=t)
                v.override_acceleration = 0.0
            elif phase == "hold" and t - item.data["stopped_at"] >= BRAKE_HOLD:
                v.override_acceleration = None
                item.done = True
        elif isinstance(spec, CutIn):
            v = item.actors[0]
            if v not in road.vehicles:
                item.done = True
                return
            ego = road.ego
            lane = road.network.get_lane(item.data["target"])
            lead = lane.local_coordinates(v.position)[0] - lane.local_coordinates(ego.position)[0]
            if lead > (v.LENGTH + ego.LENGTH) / 2 + CUT_IN_LEAD:
                v.target_lane_index = item.data["target"]
                v.target_speed = max(float(ego.speed) - 1.0, 3.0)
                item.done = True
