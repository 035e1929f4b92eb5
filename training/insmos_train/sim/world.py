"""The static world: roads with their cross-sections, the ground they make, and everything built on it.

The ground is piecewise flat at two heights: the low level (z = 0: road, parking, lane markings) and
the raised level (z = curb height: sidewalks, terrain, islands). Which class lies at (x, y) is decided
analytically from the roads' paths and cross-sections, so a ray meets the ground in closed form: it
hits the raised plane if there is raised ground under that hit, else the low plane if that is low
ground, else it went down a curb face (found by bisection along the ray).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import Path
from .raycast import PartSet, RangeImage

# SemanticKITTI ids used by the simulator.
UNLABELED, OUTLIER = 0, 1
CAR, BICYCLE, PERSON, BICYCLIST = 10, 11, 30, 31
ROAD, PARKING, SIDEWALK, OTHER_GROUND = 40, 44, 48, 49
BUILDING, FENCE, LANE_MARKING = 50, 51, 60
VEGETATION, TRUNK, TERRAIN, POLE, TRAFFIC_SIGN = 70, 71, 72, 80, 81
MOVING_CAR, MOVING_BICYCLIST, MOVING_PERSON = 252, 253, 254
MOVING_ID = {CAR: MOVING_CAR, PERSON: MOVING_PERSON, BICYCLIST: MOVING_BICYCLIST}

# Ground classes on the raised level (the rest lie at z = 0).
RAISED_CLASSES = (SIDEWALK, OTHER_GROUND, TERRAIN)
_RAISED = np.zeros(256, bool)
_RAISED[list(RAISED_CLASSES)] = True

# Base reflectivity of the ground materials (the LiDAR's intensity before incidence falloff).
GROUND_REFLECTIVITY = np.zeros(256, np.float32)
for _sem, _r in {ROAD: 0.12, PARKING: 0.16, SIDEWALK: 0.28, OTHER_GROUND: 0.24, TERRAIN: 0.34,
                 LANE_MARKING: 0.75}.items():
    GROUND_REFLECTIVITY[_sem] = _r

# Ranks: where the areas of several roads overlap, the higher rank wins (an intersection's road
# surface cuts through the crossing road's sidewalks).
RANK_BEYOND, RANK_ISLAND, RANK_SIDEWALK, RANK_PARKING, RANK_ROAD = 1, 2, 3, 4, 5

MARK_WIDTH = 0.15  # lane line width
DASH, DASH_PERIOD = 3.0, 9.0  # dashed lane separators
CROSSWALK_HALF = 1.5  # half width (along the road) of a zebra crossing
STOP_LINE_WIDTH = 0.4


@dataclass(frozen=True)
class CrossSection:
    """Lateral layout of a road, symmetric about its centreline (metres, per side)."""

    lanes: int = 1  # lanes per direction
    lane_width: float = 3.5
    median: float = 0.0  # half width of a raised median
    shoulder: float = 0.0  # paved shoulder outside the lanes
    bike: float = 0.0  # bike lane outside the lanes
    parking: float = 0.0  # parking strip at the curb
    perpendicular_parking: bool = False  # bays across the strip (a parking lot) instead of along it
    sidewalk: float = 0.0
    markings: bool = True

    @property
    def lanes_edge(self) -> float:
        return self.median + self.lanes * self.lane_width

    @property
    def bike_centre(self) -> float:
        return self.lanes_edge + self.shoulder + self.bike / 2

    @property
    def parking_centre(self) -> float:
        return self.lanes_edge + self.shoulder + self.bike + self.parking / 2

    @property
    def curb(self) -> float:
        """Half width of the low (z = 0) part: lanes, shoulder, bike lane and parking."""
        return self.lanes_edge + self.shoulder + self.bike + self.parking

    @property
    def outer(self) -> float:
        """Half width including the sidewalks."""
        return self.curb + self.sidewalk

    def lane_offset(self, k: int) -> float:
        """Lateral offset of the k-th lane (0 = innermost) of the forward direction (right-hand traffic)."""
        return -(self.median + (k + 0.5) * self.lane_width)


@dataclass
class Road:
    path: Path
    section: CrossSection
    crosswalks: list = field(default_factory=list)  # arc lengths of zebra crossings
    stop_lines: list = field(default_factory=list)  # (arc length, +1 forward lanes | -1 backward lanes)

    def classify(self, s, lat, dist):
        """(semantic, rank, low): ground class and rank at points with road coordinates, and whether
        the point lies on this road's low (z = 0) area."""
        sec = self.section
        a = dist  # |lat| beside the road, distance to the end beyond it
        sem = np.full(a.shape, TERRAIN, np.uint16)
        rank = np.full(a.shape, RANK_BEYOND, np.int8)

        sidewalk = (a >= sec.curb) & (a < sec.outer)
        sem[sidewalk], rank[sidewalk] = SIDEWALK, RANK_SIDEWALK
        parking = (a >= sec.curb - sec.parking) & (a < sec.curb)
        sem[parking], rank[parking] = PARKING, RANK_PARKING
        road = (a >= sec.median) & (a < sec.curb - sec.parking)
        sem[road], rank[road] = ROAD, RANK_ROAD
        island = a < sec.median
        sem[island], rank[island] = TERRAIN, RANK_ISLAND
        low = road | parking
        if sec.markings:
            sem[road & self._marked(s, lat, a)] = LANE_MARKING
        if sec.perpendicular_parking:
            bay_line = parking & ((s % 2.6) < 0.12)
            sem[bay_line] = LANE_MARKING
        if self.crosswalks or self.stop_lines:
            sem[low & self._crossing_marks(s, lat)] = LANE_MARKING
        return sem, rank, low

    def _marked(self, s, lat, a):
        sec = self.section
        half = MARK_WIDTH / 2
        marks = np.zeros(a.shape, bool)
        if sec.median == 0:
            marks |= a < half  # centre line
        else:
            marks |= np.abs(a - sec.median - 0.3) < half  # inner edge line beside the median
        dashed = (s % DASH_PERIOD) < DASH
        for k in range(1, sec.lanes):
            marks |= (np.abs(a - sec.median - k * sec.lane_width) < half) & dashed
        if sec.shoulder or sec.bike or sec.parking:
            marks |= np.abs(a - sec.lanes_edge) < half  # edge line
        if sec.bike and sec.parking:
            marks |= np.abs(a - (sec.lanes_edge + sec.shoulder + sec.bike)) < half
        return marks

    def _crossing_marks(self, s, lat):
        marks = np.zeros(s.shape, bool)
        for s_cw in self.crosswalks:
            marks |= (np.abs(s - s_cw) < CROSSWALK_HALF) & ((lat % 1.0) < 0.5)
        for s_stop, direction in self.stop_lines:
            approach = (lat * direction < 0) & (np.abs(lat) < self.section.lanes_edge)
            marks |= approach & (np.abs(s - s_stop) < STOP_LINE_WIDTH / 2)
        return marks


@dataclass
class Area:
    """A rectangle of ground with its own class (a plaza, a forecourt), overriding lower ranks."""

    cx: float
    cy: float
    yaw: float
    length: float
    width: float
    semantic: int
    rank: int = RANK_ISLAND


@dataclass
class StaticObject:
    """A movable object that stands still for the whole sequence (parked car, standing person...)."""

    instance: int
    semantic: int  # CAR, PERSON, BICYCLE
    x: float
    y: float
    z: float  # ground height under it
    yaw: float
    dims: tuple  # (l, w, h) of its ground-truth box


@dataclass
class World:
    roads: list
    areas: list = field(default_factory=list)
    curb_height: float = 0.15
    parts: PartSet = field(default_factory=PartSet.empty)  # static solids in the world frame
    static_objects: list = field(default_factory=list)

    def classify_ground(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """SemanticKITTI id of the ground at (x, y)."""
        sem = np.full(x.shape, TERRAIN, np.uint16)
        rank = np.zeros(x.shape, np.int8)
        low_count = np.zeros(x.shape, np.int8)
        for road in self.roads:
            s, lat, dist = road.path.project(x, y)
            r_sem, r_rank, low = road.classify(s, lat, dist)
            better = r_rank > rank
            sem = np.where(better, r_sem, sem)
            rank = np.maximum(rank, r_rank)
            low_count += low
        # Inside an intersection no road's lane lines are painted.
        sem[(low_count >= 2) & (sem == LANE_MARKING)] = ROAD
        for area in self.areas:
            c, s_ = math.cos(area.yaw), math.sin(area.yaw)
            dx, dy = x - area.cx, y - area.cy
            inside = (np.abs(dx * c + dy * s_) < area.length / 2) & (np.abs(-dx * s_ + dy * c) < area.width / 2)
            inside &= area.rank >= rank
            sem[inside] = area.semantic
        return sem

    def is_raised(self, x, y) -> np.ndarray:
        return _RAISED[self.classify_ground(np.asarray(x, float), np.asarray(y, float))]

    def ground_height(self, x, y) -> np.ndarray:
        return np.where(self.is_raised(x, y), self.curb_height, 0.0)

    def cast_ground(self, image: RangeImage, origin: np.ndarray, dirs: np.ndarray, max_range: float,
                    index: np.ndarray | None = None) -> None:
        """Intersect rays (flat (n, 3) world directions from ``origin``) with the ground; ``index``:
        the rays' flat indices in ``image`` (None: all of its rays, in order)."""
        h = self.curb_height
        dz = dirs[:, 2]
        down = np.flatnonzero(dz < -1e-4)
        t_raised = (h - origin[2]) / dz[down]
        down = down[t_raised <= max_range]
        d = dirs[down].astype(np.float64)
        t_hi = (h - origin[2]) / d[:, 2]
        t_lo = (0.0 - origin[2]) / d[:, 2]

        def at(t, rows=slice(None)):
            return origin[0] + t * d[rows, 0], origin[1] + t * d[rows, 1]

        sem_hi = self.classify_ground(*at(t_hi))
        raised = _RAISED[sem_hi]
        t = np.where(raised, t_hi, np.inf)
        sem = np.where(raised, sem_hi, 0).astype(np.uint16)
        cos = np.abs(d[:, 2])

        rest = np.flatnonzero(~raised & (t_lo <= max_range))
        sem_lo = self.classify_ground(*at(t_lo[rest], rest))
        low = ~_RAISED[sem_lo]
        t[rest[low]] = t_lo[rest[low]]
        sem[rest[low]] = sem_lo[low]

        # Down a curb: the ray passes over low ground at curb height and reaches raised ground below
        # it, so it hit the curb's vertical face; bisect for where it crosses onto raised ground.
        curb = rest[~low]
        if curb.size:
            a, b = t_hi[curb], t_lo[curb]
            for _ in range(7):
                mid = 0.5 * (a + b)
                up = self.is_raised(*at(mid, curb))
                b = np.where(up, mid, b)
                a = np.where(up, a, mid)
            t[curb] = b
            sem[curb] = self.classify_ground(*at(b, curb))
            cos[curb] = 0.6 * np.hypot(d[curb, 0], d[curb, 1])
        hit = np.isfinite(t)
        rows = down[hit] if index is None else index[down[hit]]
        hx, hy = at(t[hit], np.flatnonzero(hit))
        reflectivity = GROUND_REFLECTIVITY[sem[hit]] * _ground_texture(hx, hy)
        image.update(rows, t[hit].astype(np.float32), sem[hit], np.uint16(0), reflectivity,
                     cos[hit].astype(np.float32), np.float32(0.0))


def _ground_texture(x, y) -> np.ndarray:
    """A fixed 0.5 m patchwork of reflectivity factors (worn asphalt, grass patches), so that the
    ground's intensity is the same in every scan that sees it."""
    ix = np.floor(x * 2.0).astype(np.int64)
    iy = np.floor(y * 2.0).astype(np.int64)
    h = (ix * 73856093) ^ (iy * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return (0.75 + 0.5 * ((h >> 7) & 0xFFFF) / 65535.0).astype(np.float32)
