"""Scenarios: the roads, what stands along them, and who moves on them.

A ``SceneBuilder`` collects the world (roads, static solids, parked/standing objects) and the agents
(ego included). Shared steps are methods (lanes, furnishing a road side, parking, sidewalk traffic,
signalised intersections); each scenario function composes them with its own numbers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import Path, rect_corners, rects_overlap, rot_z
from .objects import (BICYCLE_DIMS, CYCLIST_DIMS, bicycle_parts, building_parts, bush_parts, car_parts,
                          fence_parts, guardrail_parts, hedge_parts, person_box_dims, person_parts,
                          random_car_shape, sign_parts, street_light_parts, traffic_light_parts, tree_parts)
from .raycast import PartSet
from .traffic import CYCLIST, PEDESTRIAN, VEHICLE, Agent, SignalPlan, Source, StopRule
from .world import (BICYCLE, CAR, LANE_MARKING, OTHER_GROUND, PARKING, PERSON, SIDEWALK, TERRAIN,
                        Area, CrossSection, Road, StaticObject, World)

ALL_RED = 4.0  # seconds between one road's green and the other's
# Agents are placed (and enter) only where the ego could see them: within this distance of the part
# of its route it can reach (the longest sensor range plus a margin, so nobody pops up in view).
VISIBLE_RADIUS = 230.0


class _Footprints:
    """Rectangles already taken on the ground; overlap queries test only the nearby ones."""

    def __init__(self):
        self._rects, self._centres, self._radii = [], [], []
        self._arrays = None

    def append(self, corners: np.ndarray) -> None:
        self._rects.append(corners)
        self._centres.append(corners.mean(axis=0))
        self._radii.append(float(np.max(np.linalg.norm(corners - corners.mean(axis=0), axis=1))))
        self._arrays = None

    def overlaps(self, corners: np.ndarray) -> bool:
        if not self._rects:
            return False
        if self._arrays is None:
            self._arrays = np.array(self._centres), np.array(self._radii)
        centres, radii = self._arrays
        centre = corners.mean(axis=0)
        radius = np.max(np.linalg.norm(corners - centre, axis=1))
        near = np.flatnonzero(np.hypot(*(centres - centre).T) < radii + radius)
        return any(rects_overlap(corners, self._rects[k]) for k in near)


@dataclass
class Scene:
    world: World
    agents: list  # traffic.Agent, the ego first
    sources: list
    warmup: float = 20.0


@dataclass
class Intersection:
    roads: tuple  # (index_a, index_b)
    s_on: tuple  # arc length of the crossing point on each road
    signals: tuple = (None, None)  # SignalPlan for the vehicles of each road


@dataclass
class FurnishStyle:
    building_prob: float = 0.8
    building_height: tuple = (6.0, 22.0)
    building_depth: tuple = (10.0, 20.0)
    setback: tuple = (0.0, 4.0)
    background_buildings: float = 0.5  # probability of a second row further back
    tree_spacing: tuple = (8.0, 14.0)
    tree_prob: float = 0.6
    light_spacing: float = 30.0
    sign_prob: float = 0.15
    bike_rack_prob: float = 0.12
    standing_people_per_100m: float = 2.5
    fence_prob: float = 0.5  # in a gap between buildings


class SceneBuilder:
    def __init__(self, rng: np.random.Generator, duration: float, curb_height: float = 0.15, warmup: float = 20.0):
        self.rng = rng
        self.duration = duration
        self.warmup = warmup  # seconds of traffic simulated before scan 0
        self.world = World(roads=[], curb_height=curb_height)
        self.parts = []
        self.footprints = _Footprints()  # buildings, furniture, parked things
        self.agents = []
        self.sources = []
        self.intersections = []
        self._next_instance = 1
        self._reversed = {}
        self._rule_cache = {}
        self._ego_samples = None  # (k, 2) points of the ego's reachable route

    # ------------------------------------------------------------ identities and roads
    def new_instance(self) -> int:
        self._next_instance += 1
        if self._next_instance > 0xFFFF:
            raise ValueError("more than 65535 objects in one sequence")
        return self._next_instance - 1

    def add_road(self, path: Path, section: CrossSection) -> Road:
        road = Road(path, section)
        self.world.roads.append(road)
        return road

    def route(self, road: Road, direction: int) -> Path:
        """The road's path in the driving direction (+1 along it, -1 against it); one object per
        direction, so agents sharing it follow each other by arc length."""
        if direction > 0:
            return road.path
        key = id(road)
        if key not in self._reversed:
            self._reversed[key] = road.path.reversed()
        return self._reversed[key]

    def add_intersection(self, road_a: Road, road_b: Road, signals=None) -> Intersection:
        ia, ib = self.world.roads.index(road_a), self.world.roads.index(road_b)
        # Crossing point: where b's centreline meets a's.
        s_b = np.linspace(0, road_b.path.length, int(road_b.path.length * 2) + 2)
        xb, yb, _ = road_b.path.pose_at(s_b)
        _, lat, dist = road_a.path.project(xb, yb)
        k = int(np.argmin(np.where(np.isfinite(dist) & (dist < 1e3), np.abs(lat), np.inf)))
        sa, _, _ = road_a.path.project(xb[k:k + 1], yb[k:k + 1])
        inter = Intersection((ia, ib), (float(sa[0]), float(s_b[k])), signals or (None, None))
        self.intersections.append(inter)
        # Zebra crossings on each arm just outside the crossing box, stop lines before them.
        for road, s0, other in ((road_a, inter.s_on[0], road_b), (road_b, inter.s_on[1], road_a)):
            offset = other.section.curb + 2.1
            road.crosswalks += [s0 - offset, s0 + offset]
            road.stop_lines += [(s0 - offset - 2.5, +1), (s0 + offset + 2.5, -1)]
        return inter

    def signal_plan(self, green_a: float, green_b: float, offset: float) -> tuple:
        period = green_a + green_b + 2 * ALL_RED
        return (SignalPlan(period, ((0.0, green_a),), offset),
                SignalPlan(period, ((green_a + ALL_RED, green_a + ALL_RED + green_b),), offset))

    # ------------------------------------------------------------ rules along a route
    def vehicle_stops(self, route: Path, lat: float) -> list:
        """Stop rules at every signalised stop line that this route (with offset) drives over."""
        key = ("vehicle", id(route), round(lat, 3))
        if key not in self._rule_cache:
            self._rule_cache[key] = self._vehicle_stops(route, lat)
        return self._rule_cache[key]

    def _vehicle_stops(self, route: Path, lat: float) -> list:
        rules = []
        for inter in self.intersections:
            for k in (0, 1):
                road = self.world.roads[inter.roads[k]]
                signal = inter.signals[k]
                if signal is None:
                    continue
                sec = road.section
                # Lanes and the bike lane: cyclists stop at red lights too.
                offsets = [sec.lane_offset(k) for k in range(sec.lanes)] + ([-sec.bike_centre] if sec.bike else [])
                for s_stop, direction in road.stop_lines:
                    for offset in offsets:
                        lane_lat = offset * direction
                        x, y, h = road.path.pose_at(np.array([s_stop]), lane_lat)
                        heading = h[0] + (0 if direction > 0 else math.pi)
                        s, l_, dist = route.project(x, y)
                        if abs(l_[0] - lat) < 1.0 and 0 < s[0] < route.length:
                            _, _, rh = route.pose_at(s)
                            if math.cos(rh[0] - heading) > 0.7:
                                rules.append(StopRule(float(s[0]), signal=signal))
        return rules

    def crossing_stops(self, route: Path, lat: float) -> list:
        """Where a walking route steps onto a road's low area: wait at the curb for the walk signal
        (if the crossing is signalised) and for a gap in the traffic."""
        key = ("crossing", id(route), round(lat, 3))
        if key not in self._rule_cache:
            self._rule_cache[key] = self._crossing_stops(route, lat, speed=0.9)
        return self._rule_cache[key]

    def _crossing_stops(self, route: Path, lat: float, speed: float) -> list:
        s = np.arange(0.0, route.length, 0.25)
        x, y, _ = route.pose_at(s, lat)
        rules = []
        for index, road in enumerate(self.world.roads):
            _, _, dist = road.path.project(x, y)
            low = dist < road.section.curb
            enters = np.flatnonzero(low[1:] & ~low[:-1]) + 1
            for e in enters:
                leaves = e + np.argmax(~low[e:]) if (~low[e:]).any() else len(s) - 1
                mid = (e + leaves) // 2
                walk_time = (s[leaves] - s[e]) / max(speed, 0.5) + 1.0
                # The line is a little past the curb: people keep ~0.6 m to it, so they wait at
                # the curb's edge, clear of the walking bands of the sidewalk behind them.
                rules.append(StopRule(float(s[e] + 0.25), signal=self._walk_signal(index),
                                      crossing_point=(float(x[mid]), float(y[mid])), walk_time=walk_time))
        return rules

    def _walk_signal(self, road_index: int):
        """People crossing a road walk while the crossing road's vehicles have green."""
        for inter in self.intersections:
            if road_index in inter.roads and inter.signals[0] is not None:
                k = inter.roads.index(road_index)
                return inter.signals[1 - k]
        return None

    # ------------------------------------------------------------ agents
    def watch(self, route: Path, lat: float, s0: float, reach: float) -> None:
        """Remember where the ego can go (arc lengths s0 .. s0 + reach of its route)."""
        s = np.arange(s0, min(route.length, s0 + reach) + 5.0, 5.0)
        x, y, _ = route.pose_at(s, lat)
        self._ego_samples = np.column_stack([x, y])

    def window(self, route: Path, lat: float) -> tuple | None:
        """The arc-length interval of a route that lies within VISIBLE_RADIUS of the ego's reach."""
        if self._ego_samples is None:
            return 0.0, route.length
        s = np.arange(0.0, route.length, 2.0)
        x, y, _ = route.pose_at(s, lat)
        d2 = ((x[:, None] - self._ego_samples[None, :, 0]) ** 2 + (y[:, None] - self._ego_samples[None, :, 1]) ** 2)
        inside = np.flatnonzero(d2.min(axis=1) < VISIBLE_RADIUS ** 2)
        if not inside.size:
            return None
        return float(s[inside[0]]), float(min(s[inside[-1]] + 2.0, route.length))

    def car_agent(self, route: Path, lat: float, s: float, v0: float, v=None, pauses=(), is_ego=False,
                  t_spawn=-math.inf) -> Agent:
        shape = random_car_shape(self.rng)
        agent = Agent(VEHICLE, route, s, v0, shape.length, shape.width, lat=lat, v=v,
                      a_max=self.rng.uniform(1.2, 2.2), b_comf=self.rng.uniform(1.8, 2.8),
                      headway=self.rng.uniform(1.0, 1.8), min_gap=self.rng.uniform(1.5, 3.0),
                      pauses=list(pauses), model=dict(shape=shape), is_ego=is_ego, t_spawn=t_spawn)
        agent.stops = self.vehicle_stops(route, lat)
        agent.instance = 0 if is_ego else self.new_instance()
        return agent

    def person_agent(self, route: Path, lat: float, s: float, v0: float, pauses=(), t_spawn=-math.inf) -> Agent:
        height = float(np.clip(self.rng.normal(1.72, 0.09), 1.5, 1.95))
        stride = 0.3 + 0.12 * v0
        box = person_box_dims(height, stride)
        agent = Agent(PEDESTRIAN, route, s, v0, 0.5, 0.55, lat=lat, a_max=1.0, b_comf=1.5, headway=1.0,
                      min_gap=0.6, pauses=list(pauses), t_spawn=t_spawn,
                      model=dict(height=height, stride=stride, box=box, step=1.3 * height / 1.75))
        agent.stops = self.crossing_stops(route, lat)
        agent.instance = self.new_instance()
        return agent

    def cyclist_agent(self, route: Path, lat: float, s: float, v0: float, t_spawn=-math.inf) -> Agent:
        agent = Agent(CYCLIST, route, s, v0, CYCLIST_DIMS[0], 0.7, lat=lat, a_max=1.0, b_comf=2.0,
                      headway=1.2, min_gap=1.5, t_spawn=t_spawn, model=dict(box=CYCLIST_DIMS))
        agent.stops = self.vehicle_stops(route, lat)
        agent.instance = self.new_instance()
        return agent

    def populate_lane(self, route: Path, lat: float, speed: tuple, spacing: tuple, start=0.0, end=None,
                      pause_prob=0.0, slow_prob=0.0, rate=None, skip=(), pause_window=(0.0, 20.0)):
        """Cars along a lane, spaced randomly, plus a source at its start that keeps traffic coming.
        ``skip``: arc-length intervals to leave empty (where the ego is)."""
        span = self.window(route, lat)
        if span is None:
            return
        start, end = max(start, span[0]), min(route.length - 10.0 if end is None else end, span[1])
        s = start + self.rng.uniform(0, spacing[1])
        while s < end:
            if not any(a <= s <= b for a, b in skip):
                self.agents.append(self._lane_car(route, lat, s, speed, pause_prob, slow_prob, pause_window))
            s += self.rng.uniform(*spacing)
        rate = rate if rate is not None else 1.0 / (np.mean(spacing) / np.mean(speed))
        entry = span[0]
        self.sources.append(Source(lambda rng, t: self._lane_car(route, lat, entry, speed, pause_prob, 0.0,
                                                                 pause_window, t_spawn=t), rate, route, entry))

    def _lane_car(self, route, lat, s, speed, pause_prob, slow_prob, pause_window, t_spawn=-math.inf):
        rng = self.rng
        v0 = rng.uniform(0.5, 2.0) if rng.random() < slow_prob else rng.uniform(*speed)
        pauses = []
        if rng.random() < pause_prob:  # stop-and-go: halts for a while, then drives on
            pauses.append((rng.uniform(*pause_window), rng.uniform(3.0, 9.0)))
        return self.car_agent(route, lat, s, v0, pauses=pauses, t_spawn=t_spawn)

    def populate_walkway(self, route: Path, lat: float, spacing: tuple, pause_prob=0.3, rate=0.05,
                         pause_window=(-10.0, 20.0)):
        span = self.window(route, lat)
        if span is None:
            return
        s = span[0] + self.rng.uniform(0, spacing[1])
        while s < span[1] - 5:
            self.agents.append(self._walker(route, lat, s, pause_prob, pause_window))
            s += self.rng.uniform(*spacing)
        entry = span[0]
        self.sources.append(Source(lambda rng, t: self._walker(route, lat, entry, pause_prob, pause_window, t),
                                   rate, route, entry))

    def _walker(self, route, lat, s, pause_prob, pause_window, t_spawn=-math.inf):
        pauses = []
        if self.rng.random() < pause_prob:  # stands for a while (a shop window, a phone call)
            pauses.append((self.rng.uniform(*pause_window), self.rng.uniform(3.0, 12.0)))
        return self.person_agent(route, lat, s, self.rng.uniform(0.9, 1.6), pauses=pauses, t_spawn=t_spawn)

    def populate_bike_lane(self, route: Path, lat: float, spacing: tuple, rate=0.04):
        span = self.window(route, lat)
        if span is None:
            return
        s = span[0] + self.rng.uniform(0, spacing[1])
        while s < span[1] - 10:
            self.agents.append(self.cyclist_agent(route, lat, s, self.rng.uniform(3.0, 6.5)))
            s += self.rng.uniform(*spacing)
        entry = span[0]
        self.sources.append(Source(lambda rng, t: self.cyclist_agent(route, lat, entry, rng.uniform(3.0, 6.5), t),
                                   rate, route, entry))

    # ------------------------------------------------------------ static objects
    def add_parts(self, parts: PartSet) -> None:
        self.parts.append(parts)

    def add_static(self, semantic: int, parts: PartSet, x, y, z, yaw, dims) -> None:
        """A movable object standing still all sequence: its parts (object frame) placed in the world."""
        instance = self.new_instance()
        placed = parts.transformed(rot_z(yaw), np.array([x, y, z])).with_identity(semantic, instance)
        self.parts.append(placed)
        self.world.static_objects.append(StaticObject(instance, semantic, x, y, z, yaw, tuple(dims)))

    def ground_is(self, xy: np.ndarray, classes) -> bool:
        sem = self.world.classify_ground(xy[:, 0], xy[:, 1])
        return bool(np.isin(sem, classes).all())

    def free(self, corners: np.ndarray) -> bool:
        return not self.footprints.overlaps(corners)

    def clear_of_walkways(self, x: float, y: float, own: Road) -> bool:
        """Not on another road's sidewalk band (where that road's people walk past corners)."""
        for road in self.world.roads:
            if road is own:
                continue
            _, _, dist = road.path.project(np.array([x]), np.array([y]))
            if dist[0] < road.section.outer + 1.0:
                return False
        return True

    def _sample_rect(self, corners: np.ndarray) -> np.ndarray:
        centre = corners.mean(axis=0)
        mids = (corners + np.roll(corners, 1, axis=0)) / 2
        return np.vstack([corners, mids, centre[None]])

    def furnish_side(self, road: Road, side: int, style: FurnishStyle, s_range=None) -> None:
        """Buildings, street trees, lights, signs, bike racks and people standing along one side
        (side +1 = left of the road's direction)."""
        rng = self.rng
        sec = road.section
        s0, s1 = s_range or (0.0, road.path.length)
        # Buildings in lots along the street, with gaps (alleys, yards with fences or hedges).
        s = s0 + rng.uniform(0, 8)
        while s < s1:
            lot = rng.uniform(10.0, 28.0)
            if rng.random() < style.building_prob:
                setback = rng.uniform(*style.setback)
                self._try_building(road, side, s + lot / 2, lot, sec.outer + setback, style)
                if rng.random() < style.background_buildings:
                    self._try_building(road, side, s + lot / 2, lot * rng.uniform(0.8, 1.3),
                                       sec.outer + setback + rng.uniform(22, 35), style, taller=True)
                if setback > 1.5 and rng.random() < 0.5:  # a paved forecourt
                    x, y, h = road.path.pose_at(np.array([s + lot / 2]), side * (sec.outer + setback / 2))
                    self.world.areas.append(Area(x[0], y[0], h[0], lot, setback, OTHER_GROUND))
            else:
                self._gap_feature(road, side, s + lot / 2, lot, style)
            s += lot + (rng.uniform(2.0, 8.0) if rng.random() < 0.35 else rng.uniform(0.0, 0.6))
        if sec.sidewalk >= 2.0:
            self._street_furniture(road, side, style, s0, s1)
            self._standing_people(road, side, style, s0, s1)

    def _try_building(self, road, side, s_mid, length, front, style, taller=False) -> None:
        rng = self.rng
        depth = rng.uniform(*style.building_depth)
        height = rng.uniform(*style.building_height) * (1.4 if taller else 1.0)
        x, y, h = road.path.pose_at(np.array([s_mid]), side * (front + depth / 2))
        corners = rect_corners(x[0], y[0], h[0], length, depth)
        if self.ground_is(self._sample_rect(corners), [TERRAIN]) and self.free(corners):
            self.footprints.append(corners)
            self.add_parts(building_parts(rng, x[0], y[0], self.world.curb_height, h[0], length, depth, height))

    def _gap_feature(self, road, side, s_mid, length, style) -> None:
        rng = self.rng
        sec = road.section
        lat = side * (sec.outer + 1.0)
        x, y, h = road.path.pose_at(np.array([s_mid]), lat)
        z = self.world.curb_height
        corners = rect_corners(x[0], y[0], h[0], length, 1.0)
        if not (self.ground_is(self._sample_rect(corners), [TERRAIN]) and self.free(corners)):
            return
        choice = rng.random()
        if choice < style.fence_prob:
            self.add_parts(fence_parts(x[0], y[0], z, h[0], length, rng.uniform(1.0, 2.0)))
        elif choice < style.fence_prob + 0.25:
            self.add_parts(hedge_parts(x[0], y[0], z, h[0], length * 0.9, rng.uniform(0.8, 1.8)))
        else:
            for k in range(int(length // 6)):
                bx, by, _ = road.path.pose_at(np.array([s_mid - length / 2 + 3 + 6 * k]),
                                              side * (sec.outer + rng.uniform(2, 8)))
                parts = tree_parts(rng, bx[0], by[0], z) if rng.random() < 0.5 else bush_parts(rng, bx[0], by[0], z)
                self.add_parts(parts)
        self.footprints.append(corners)

    def _street_furniture(self, road, side, style, s0, s1) -> None:
        """Trees, lights, signs and bike racks in the strip next to the curb."""
        rng = self.rng
        sec = road.section
        lat = side * (sec.curb + 0.6)
        z = self.world.curb_height
        s = s0 + rng.uniform(2, 10)
        next_light = s0 + rng.uniform(0, style.light_spacing)
        while s < s1:
            x, y, h = road.path.pose_at(np.array([s]), lat)
            x, y, h = x[0], y[0], h[0]
            ok = self.ground_is(np.array([[x, y]]), [SIDEWALK]) and self.clear_of_walkways(x, y, road)
            step = rng.uniform(*style.tree_spacing)
            if ok:
                if s >= next_light:
                    self.add_parts(street_light_parts(x, y, z, h - side * math.pi / 2, rng.uniform(6.5, 8.5)))
                    next_light = s + style.light_spacing * rng.uniform(0.8, 1.2)
                elif rng.random() < style.sign_prob:
                    self.add_parts(sign_parts(x, y, z, h, rng))  # the plate faces along the road
                elif rng.random() < style.bike_rack_prob:
                    self._bike_rack(road, side, s, lat)
                    step = max(step, 5.0)
                elif rng.random() < style.tree_prob:
                    self.add_parts(tree_parts(rng, x, y, z))
                self.footprints.append(rect_corners(x, y, h, 1.0, 1.0))
            s += step

    def _bike_rack(self, road, side, s, lat) -> None:
        for k in range(int(self.rng.integers(2, 6))):
            x, y, h = road.path.pose_at(np.array([s + 0.75 * k]), lat)
            if self.ground_is(np.array([[x[0], y[0]]]), [SIDEWALK]):
                yaw = h[0] + math.pi / 2 + (math.pi if self.rng.random() < 0.5 else 0.0)
                self.add_static(BICYCLE, bicycle_parts(), x[0], y[0], self.world.curb_height, yaw, BICYCLE_DIMS)

    def _standing_people(self, road, side, style, s0, s1) -> None:
        """Small groups standing near the building line, turned towards each other."""
        rng = self.rng
        sec = road.section
        n_groups = rng.poisson(style.standing_people_per_100m * (s1 - s0) / 100.0 / 1.8)
        for _ in range(n_groups):
            s = rng.uniform(s0, s1)
            size = int(rng.integers(1, 4))
            for k in range(size):
                lat = side * (sec.outer - 0.45 - 0.1 * k)
                x, y, h = road.path.pose_at(np.array([s + 0.9 * k]), lat)
                x, y = x[0], y[0]
                corners = rect_corners(x, y, h[0], 0.7, 0.7)
                if not (self.ground_is(np.array([[x, y]]), [SIDEWALK]) and self.free(corners)
                        and self.clear_of_walkways(x, y, road)):
                    continue
                self.footprints.append(corners)
                self.add_standing_person(x, y, self.world.curb_height, h[0] + math.pi / 2 * (1 if k % 2 else -1)
                                         + rng.normal(0, 0.4))

    def add_standing_person(self, x, y, z, yaw) -> None:
        height = float(np.clip(self.rng.normal(1.72, 0.09), 1.5, 1.95))
        self.add_static(PERSON, person_parts(height, 0.0, 0.0), x, y, z, yaw, person_box_dims(height, 0.0))

    def park_cars(self, road: Road, side: int, occupancy: float, s_range=None) -> None:
        """Parked cars in the road's parking strip, parallel (street) or in bays (parking lot)."""
        rng = self.rng
        sec = road.section
        s0, s1 = s_range or (0.0, road.path.length)
        allowed = [PARKING, LANE_MARKING]
        if sec.perpendicular_parking:
            bay = 2.6
            s = s0 + 1.3
            while s < s1:
                if rng.random() < occupancy:
                    shape = random_car_shape(rng)
                    lat = side * (sec.curb - sec.parking + shape.length / 2 + rng.uniform(0.2, 0.5))
                    x, y, h = road.path.pose_at(np.array([s]), lat)
                    yaw = h[0] + math.pi / 2 * (1 if rng.random() < 0.5 else -1)
                    self._place_parked(shape, x[0], y[0], yaw, allowed)
                s += bay
            return
        s = s0 + rng.uniform(0, 5)
        while s < s1:
            shape = random_car_shape(rng)
            if rng.random() < occupancy:
                x, y, h = road.path.pose_at(np.array([s + shape.length / 2]), side * sec.parking_centre)
                # Cars park facing the traffic of their side (right-hand traffic).
                yaw = h[0] + (math.pi if side > 0 else 0.0) + rng.normal(0, 0.02)
                self._place_parked(shape, x[0], y[0], yaw, allowed, keep_clear=8.0)
            s += shape.length + rng.uniform(0.7, 2.5) + (rng.uniform(3, 10) if rng.random() < 0.15 else 0.0)

    def _place_parked(self, shape, x, y, yaw, allowed, keep_clear=0.0) -> bool:
        corners = rect_corners(x, y, yaw, shape.length, shape.width)
        probe = self._sample_rect(corners)
        if keep_clear:  # no parking close to a crossing road
            c, s = math.cos(yaw), math.sin(yaw)
            ahead = np.array([[x + c * (shape.length / 2 + keep_clear), y + s * (shape.length / 2 + keep_clear)],
                              [x - c * (shape.length / 2 + keep_clear), y - s * (shape.length / 2 + keep_clear)]])
            probe = np.vstack([probe, ahead])
        if not (self.ground_is(probe, allowed) and self.free(corners)):
            return False
        self.footprints.append(corners)
        self.add_static(CAR, car_parts(shape), x, y, 0.0, yaw, shape.box_dims)
        return True

    def build(self) -> Scene:
        self.world.parts = PartSet.concat(self.parts)
        ego = [a for a in self.agents if a.is_ego]
        others = [a for a in self.agents if not a.is_ego]
        return Scene(self.world, ego + others, self.sources, self.warmup)


# ================================================================ scenarios
def _ego_on(builder: SceneBuilder, route: Path, v0: float, lat=0.0, s=None, pauses=()) -> Agent:
    """The ego vehicle: a car agent like the others (it queues, yields and follows), but not drawn.

    ``s``: where it should be at scan 0 (default: ``warmup * v0`` into the route). It starts the
    warm-up that far earlier at its desired speed, on a lane kept clear (see ``ego_clearance``), so
    it drives there free-flowing.
    """
    lead_in = builder.warmup * v0
    s = lead_in if s is None else s
    if s < lead_in - 1e-6:
        raise ValueError("the ego's route is too short behind its start for the warm-up")
    ego = builder.car_agent(route, lat, s - lead_in, v0, pauses=pauses, is_ego=True)
    builder.watch(route, lat, s, v0 * builder.duration + 20.0)
    builder.agents.append(ego)
    return ego


def _ego_clearance(builder: SceneBuilder, s: float, v0: float) -> list:
    """Arc-length interval of the ego's lane to leave free of other cars (the ego's warm-up run)."""
    return [(s - builder.warmup * v0 - 25.0, s + 15.0)]


def _sidewalk_traffic(b: SceneBuilder, road: Road, spacing: tuple, pause_prob=0.3) -> None:
    """People walking both ways on both sidewalks, each way in its own band (between the people
    waiting at the curb to cross and those standing by the buildings)."""
    sec = road.section
    for side in (-1, 1):
        for direction, band in ((+1, 0.42), (-1, 0.65)):
            lat = side * (sec.curb + band * sec.sidewalk) * direction
            b.populate_walkway(b.route(road, direction), lat, spacing, pause_prob)


def _turn_route(x0, y0, heading, straight1, radius, angle, straight2) -> Path:
    """Straight, a circular turn (angle > 0 left), straight."""
    return Path(x0, y0, heading, [(straight1, 0.0), (radius * abs(angle), math.copysign(1.0 / radius, angle)),
                                  (straight2, 0.0)])


def urban(rng: np.random.Generator, duration: float) -> Scene:
    """A two-lane city street with bike lanes, parking and shops; the ego queues at a red light at an
    intersection, then turns right into a side street."""
    b = SceneBuilder(rng, duration)
    main = CrossSection(lanes=1, lane_width=3.5, bike=1.5, parking=2.2, sidewalk=4.0)
    side_street = CrossSection(lanes=1, lane_width=3.25, parking=2.2, sidewalk=3.5)
    margin = 250.0
    x_int = rng.uniform(60.0, 85.0)
    ego_v0 = rng.uniform(8.0, 11.0)
    after = ego_v0 * duration + margin
    road_a = b.add_road(Path.straight(-margin, 0.0, 0.0, x_int + 2 * margin), main)
    road_b = b.add_road(Path.straight(x_int, margin, -math.pi / 2, margin + after), side_street)
    green_a, green_b = rng.uniform(12, 18), rng.uniform(8, 12)
    # The ego reaches the stop line after about (distance / speed) s; give its road green a few
    # seconds after that so that it waits at the red light.
    t_arrive = (x_int - side_street.curb - 6.1) / ego_v0 + 1.0
    red_until = t_arrive + rng.uniform(3.0, 7.0)
    period = green_a + green_b + 2 * ALL_RED
    b.add_intersection(road_a, road_b, b.signal_plan(green_a, green_b, offset=red_until % period))

    radius = 10.0
    lane_a, lane_b = main.lane_offset(0), side_street.lane_offset(0)
    lead_in = b.warmup * ego_v0
    ego_route = _turn_route(-lead_in, lane_a, 0.0, lead_in + x_int + lane_b - radius, radius, -math.pi / 2, after)
    _ego_on(b, ego_route, ego_v0)

    style = FurnishStyle()
    for road in (road_a, road_b):
        for side in (-1, 1):
            b.park_cars(road, side, occupancy=rng.uniform(0.55, 0.85))
    for road in (road_a, road_b):
        for side in (-1, 1):
            b.furnish_side(road, side, style)

    # Vehicles: the ego's lane (leaving room around the ego), the opposite lanes, the side street.
    fwd_a, bwd_a = b.route(road_a, +1), b.route(road_a, -1)
    ego_s = margin
    b.populate_lane(fwd_a, lane_a, (8.0, 13.0), (25.0, 60.0), pause_prob=0.15, skip=_ego_clearance(b, ego_s, ego_v0))
    b.populate_lane(bwd_a, lane_a, (8.0, 14.0), (20.0, 50.0), pause_prob=0.2, slow_prob=0.15)
    for direction in (+1, -1):
        b.populate_lane(b.route(road_b, direction), lane_b, (6.0, 12.0), (25.0, 60.0), pause_prob=0.2,
                        slow_prob=0.1)
        b.populate_bike_lane(b.route(road_a, direction), -main.bike_centre, (40.0, 120.0))
    for road in (road_a, road_b):
        _sidewalk_traffic(b, road, (6.0, 25.0))
    return b.build()


def intersection(rng: np.random.Generator, duration: float) -> Scene:
    """A downtown crossroads of two four-lane streets: the ego waits in a queue at a long red light
    while cross traffic and people pass, then drives straight on."""
    b = SceneBuilder(rng, duration)
    avenue = CrossSection(lanes=2, lane_width=3.25, bike=1.5, sidewalk=4.5)
    cross = CrossSection(lanes=2, lane_width=3.25, parking=2.2, sidewalk=4.0)
    margin = 250.0
    x_int = rng.uniform(40.0, 60.0)
    ego_v0 = rng.uniform(8.0, 11.0)
    length_a = x_int + margin + ego_v0 * duration + margin
    road_a = b.add_road(Path.straight(-margin, 0.0, 0.0, length_a), avenue)
    road_b = b.add_road(Path.straight(x_int, margin, -math.pi / 2, 2 * margin), cross)
    green_a, green_b = rng.uniform(14, 20), rng.uniform(14, 20)
    t_arrive = (x_int - cross.curb - 6.1) / ego_v0 + 2.0
    red_until = t_arrive + rng.uniform(6.0, 11.0)
    period = green_a + green_b + 2 * ALL_RED
    b.add_intersection(road_a, road_b, b.signal_plan(green_a, green_b, offset=red_until % period))

    _ego_on(b, b.route(road_a, +1), ego_v0, lat=avenue.lane_offset(1), s=margin)
    style = FurnishStyle(building_prob=0.9, building_height=(12.0, 35.0), setback=(0.0, 2.0),
                         standing_people_per_100m=5.0, tree_prob=0.45)
    for side in (-1, 1):
        b.park_cars(road_b, side, occupancy=rng.uniform(0.6, 0.9))
    for road in (road_a, road_b):
        for side in (-1, 1):
            b.furnish_side(road, side, style)
    ego_s = margin
    for k in range(avenue.lanes):
        lat = avenue.lane_offset(k)
        skip = _ego_clearance(b, ego_s, ego_v0) if k == 1 else []
        b.populate_lane(b.route(road_a, +1), lat, (9.0, 14.0), (18.0, 45.0), pause_prob=0.1, skip=skip)
        b.populate_lane(b.route(road_a, -1), lat, (9.0, 14.0), (18.0, 45.0), pause_prob=0.1)
        for direction in (+1, -1):
            b.populate_lane(b.route(road_b, direction), cross.lane_offset(k), (8.0, 13.0), (15.0, 40.0),
                            pause_prob=0.1, slow_prob=0.1)
    for direction in (+1, -1):
        b.populate_bike_lane(b.route(road_a, direction), -avenue.bike_centre, (30.0, 90.0))
    for road in (road_a, road_b):
        _sidewalk_traffic(b, road, (6.0, 20.0), pause_prob=0.35)
    return b.build()


def highway(rng: np.random.Generator, duration: float) -> Scene:
    """A six-lane motorway with a median and a long bend: dense fast traffic, a jam on the other
    carriageway, a broken-down car on the shoulder with its driver beside it."""
    b = SceneBuilder(rng, duration, curb_height=0.08, warmup=15.0)
    sec = CrossSection(lanes=3, lane_width=3.75, median=2.0, shoulder=2.5, sidewalk=0.0)
    ego_v0 = rng.uniform(20.0, 25.0)
    margin = 250.0 + b.warmup * ego_v0
    travel = ego_v0 * duration
    bend = rng.uniform(0.25, 0.45) * (1 if rng.random() < 0.5 else -1)
    radius = rng.uniform(600.0, 900.0)
    first = margin + rng.uniform(50, 150)
    rest = margin + travel + margin
    path = Path(0.0, 0.0, 0.0, [(first, 0.0), (radius * abs(bend), math.copysign(1 / radius, bend)), (rest, 0.0)])
    road = b.add_road(path, sec)
    ego_s = margin
    fwd, bwd = b.route(road, +1), b.route(road, -1)

    _ego_on(b, fwd, ego_v0, lat=sec.lane_offset(1), s=ego_s)

    speeds = [(26.0, 32.0), (21.0, 26.0), (17.0, 22.0)]  # inner (fast) to outer (slow) lanes
    for k in range(sec.lanes):
        lat = sec.lane_offset(k)
        skip = _ego_clearance(b, ego_s, ego_v0) if k == 1 else []
        b.populate_lane(fwd, lat, speeds[k], (35.0, 80.0), skip=skip)
        # Other carriageway: a stop-and-go jam on part of it.
        jam = rng.random() < 0.7
        if jam:  # ahead of the ego, so that it drives past the queue
            b.populate_lane(bwd, lat, (0.5, 3.0), (9.0, 16.0), pause_prob=0.5, pause_window=(-10.0, 25.0),
                            start=road.path.length - ego_s - travel - 100.0, end=road.path.length - ego_s + 50.0,
                            rate=1e-4)
        else:
            b.populate_lane(bwd, lat, speeds[k], (35.0, 80.0))

    # A broken-down car on the shoulder ahead, its driver standing behind it.
    s_bd = ego_s + rng.uniform(60.0, 140.0)
    lat_bd = -(sec.lanes_edge + sec.shoulder / 2 + 0.2)
    shape = random_car_shape(rng)
    x, y, h = path.pose_at(np.array([s_bd]), lat_bd)
    b.add_static(CAR, car_parts(shape), x[0], y[0], 0.0, h[0], shape.box_dims)
    for k in range(int(rng.integers(1, 3))):
        px, py, _ = path.pose_at(np.array([s_bd - shape.length / 2 - 1.2 - 0.8 * k]), lat_bd - 0.4 + 0.8 * k)
        b.add_standing_person(px[0], py[0], 0.0, h[0] + rng.normal(0, 1.0))

    # Guard rails beside the median and outside the shoulders; lights in the median; trees beyond.
    z = b.world.curb_height
    for s in np.arange(4.0, path.length, 8.0):
        for lat in (sec.median - 0.4, -(sec.median - 0.4), sec.curb + 0.8, -(sec.curb + 0.8)):
            x, y, h = path.pose_at(np.array([s]), lat)
            b.add_parts(guardrail_parts(x[0], y[0], z, h[0], 8.0))
    for s in np.arange(rng.uniform(0, 50), path.length, 50.0):
        for side in (-1, 1):
            x, y, h = path.pose_at(np.array([s]), side * 0.3)
            b.add_parts(street_light_parts(x[0], y[0], z, h[0] + side * math.pi / 2, 10.0))
    for s in np.arange(rng.uniform(0, 150), path.length, 150.0):
        x, y, h = path.pose_at(np.array([s]), -(sec.curb + 2.0))
        b.add_parts(sign_parts(x[0], y[0], z, h[0] + math.pi, rng))
    for side in (-1, 1):
        s = rng.uniform(0, 10)
        while s < path.length:
            x, y, _ = path.pose_at(np.array([s]), side * (sec.curb + rng.uniform(6.0, 30.0)))
            b.add_parts(tree_parts(rng, x[0], y[0], z) if rng.random() < 0.6 else bush_parts(rng, x[0], y[0], z))
            s += rng.uniform(4.0, 15.0)
        style = FurnishStyle(building_prob=0.25, building_height=(8.0, 15.0), building_depth=(20.0, 40.0),
                             setback=(40.0, 70.0), background_buildings=0.0)
        b.furnish_side(road, side, style)
    return b.build()


def parking(rng: np.random.Generator, duration: float) -> Scene:
    """A supermarket car park: rows of bays between aisles, the ego crawling through them in a
    serpentine, other cars looking for a space, people walking to and from their cars."""
    b = SceneBuilder(rng, duration, warmup=10.0)
    aisle = CrossSection(lanes=1, lane_width=3.0, parking=5.0, perpendicular_parking=True, sidewalk=0.75,
                         markings=False)
    spacing = 2 * aisle.outer  # 17.5 m between aisle centrelines
    n_aisles = 4
    ego_v0 = rng.uniform(3.0, 4.5)
    length = max(60.0, ego_v0 * duration / (n_aisles - 1) + 25.0)
    aisle_y = [-k * spacing for k in range(n_aisles)]
    # The outer aisles run on out of the lot as access roads; the inner ones end at the connectors.
    access = 150.0
    x_start = [-access if k in (0, n_aisles - 1) else 0.0 for k in range(n_aisles)]
    aisles = [b.add_road(Path.straight(x_start[k], y, 0.0, length - 2 * x_start[k]), aisle)
              for k, y in enumerate(aisle_y)]
    connector = CrossSection(lanes=1, lane_width=6.0, sidewalk=3.0, markings=False)
    y_top, y_bottom = aisle_y[0] + spacing, aisle_y[-1] - spacing
    for x in (-6.0, length + 6.0):
        b.add_road(Path.straight(x, y_top + 20, -math.pi / 2, y_top - y_bottom + 40), connector)
    # Walkways across all rows (bays kept free), with zebra crossings over the aisles.
    walkway_x = sorted(rng.uniform(15.0, length - 15.0, size=2))
    for k, road in enumerate(aisles):
        road.crosswalks += [w - x_start[k] for w in walkway_x]

    # The ego's serpentine: along an aisle, U-turn into the next (right at the far end, left at the
    # near end). Lane centres are 1.5 m right of each aisle's centreline in its driving direction.
    lane = aisle.lane_offset(0)
    x0 = rng.uniform(5.0, 15.0)
    lead_in = b.warmup * ego_v0  # driven on the access road during the warm-up
    pieces = []
    for k in range(n_aisles):
        pieces.append((length - x0 + lead_in if k == 0 else length, 0.0))
        if k < n_aisles - 1:
            turn = -1 if k % 2 == 0 else 1
            radius = (spacing + 2 * lane * (1 if k % 2 == 0 else -1)) / 2
            pieces.append((math.pi * radius, turn / radius))
    ego_route = Path(x0 - lead_in, aisle_y[0] + lane, 0.0, pieces)
    _ego_on(b, ego_route, ego_v0)
    # Others cruise the same serpentine looking for a space (slowly), ahead of the ego.
    for s in (lead_in + rng.uniform(18, 30), lead_in + rng.uniform(45, 70)):
        b.agents.append(b.car_agent(ego_route, 0.0, s, rng.uniform(1.0, 3.0)))

    # Parked cars in the bays, except on the walkways.
    for k, road in enumerate(aisles):
        edges = [0.0] + [e for w in walkway_x for e in (w - 1.8, w + 1.8)] + [length]
        for side in (-1, 1):
            for a, c in zip(edges[::2], edges[1::2]):
                b.park_cars(road, side, rng.uniform(0.65, 0.9), s_range=(a - x_start[k], c - x_start[k]))
    # Slow movers on the outer aisles, against the ego's direction there.
    for k in (0, n_aisles - 1):
        direction = -1 if k % 2 == 0 else 1
        b.populate_lane(b.route(aisles[k], direction), lane, (0.8, 2.5), (25.0, 50.0), rate=0.02)
    # People: on the walkways, along the aisles' far edges, and standing in empty bays.
    for w in walkway_x:
        for direction, dx in ((+1, -0.5), (-1, 0.5)):
            route = Path.straight(w + dx, y_top + 15, -math.pi / 2, y_top - y_bottom + 30)
            b.populate_walkway(route if direction > 0 else route.reversed(), 0.0, (6.0, 20.0), pause_prob=0.2)
    for k in range(1, n_aisles - 1):
        b.populate_walkway(b.route(aisles[k], -1), -(aisle.lanes_edge - 0.35), (10.0, 30.0), pause_prob=0.3,
                           rate=0.02)
    for k, road in enumerate(aisles):
        for _ in range(int(rng.integers(1, 4))):
            s = rng.uniform(5, length - 5) - x_start[k]
            side = 1 if rng.random() < 0.5 else -1
            x, y, h = road.path.pose_at(np.array([s]), side * (aisle.lanes_edge + 1.2))
            corners = rect_corners(x[0], y[0], h[0], 0.8, 0.8)
            if b.free(corners) and b.ground_is(corners, [PARKING, LANE_MARKING]):
                b.footprints.append(corners)
                b.add_standing_person(x[0], y[0], 0.0, rng.uniform(-math.pi, math.pi))
    # Islands between the rows: trees and lights, away from the walkways.
    z = b.world.curb_height

    def off_walkways(x, clearance=3.0):
        return all(abs(x - w) > clearance for w in walkway_x)

    for k in range(n_aisles - 1):
        y_island = aisle_y[k] - spacing / 2
        for x in np.arange(rng.uniform(5, 12), length - 3, rng.uniform(14.0, 20.0)):
            if off_walkways(x):
                b.add_parts(street_light_parts(x, y_island, z, math.pi / 2, 8.0) if rng.random() < 0.4
                            else tree_parts(rng, x, y_island, z, min_trunk=2.6))
    # The store on one long side (people walk in and out), hedges and trees on the other.
    b.add_parts(building_parts(rng, length / 2, y_bottom - 25.0, z, 0.0, length * 1.1, 30.0, rng.uniform(7, 11)))
    for x in np.arange(0.0, length, 12.0):
        if off_walkways(x + 6.0, 7.0):
            b.add_parts(hedge_parts(x + 6.0, y_top - 3.0, z, 0.0, 11.0))
        tx = x + rng.uniform(0, 12)
        if off_walkways(tx):
            b.add_parts(tree_parts(rng, tx, y_top + rng.uniform(3, 12), z))
    return b.build()


SCENARIO_BUILDERS = {"urban": urban, "highway": highway, "parking": parking, "intersection": intersection}
SCENARIOS = list(SCENARIO_BUILDERS)
