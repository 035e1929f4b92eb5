"""Traffic: every moving participant (the ego vehicle too) follows a route with the Intelligent
Driver Model, so that cars keep their gaps, queue at red lights and behind stopped cars, yield to
people crossing, and people wait at the curb for a gap.

An agent's state is its arc length ``s`` along its route and its speed. Leaders are found among all
agents at once with (n, n) arrays: another agent is ahead of ``i`` if it lies in a corridor along
i's heading (bent by i's route curvature). Stop lines (red lights, a crossing's curb, a scripted
stop) act as standing leaders.

Speeds are never tiny: an agent is either at rest (speed exactly 0, position unchanged) or moves at
0.05 m/s or more, so "moving" is a clean property of every recorded instant.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import Path

VEHICLE, PEDESTRIAN, CYCLIST = "vehicle", "pedestrian", "cyclist"
MIN_SPEED = 0.05  # below this an agent is at rest
DT = 0.05  # integration step (two per 10 Hz scan)


@dataclass
class SignalPlan:
    """A fixed-time traffic signal: green during windows of a repeating cycle (seconds)."""

    period: float
    greens: tuple  # ((start, end), ...) within [0, period)
    offset: float = 0.0

    def green(self, t: float) -> bool:
        phase = (t - self.offset) % self.period
        return any(a <= phase < b for a, b in self.greens)


@dataclass
class StopRule:
    """A stop line at arc length ``s`` of an agent's route.

    Red while ``signal`` shows red (vehicles), or, for people at a crossing, unless the signal gives
    them ``walk_time`` seconds of green and no vehicle is about to pass ``point``.
    """

    s: float
    signal: SignalPlan | None = None
    crossing_point: tuple | None = None  # (x, y) of the crossing, for the gap check
    walk_time: float = 0.0

    def red(self, t: float, vehicles_xy, vehicles_heading, vehicles_speed) -> bool:
        if self.signal is not None:
            if not self.signal.green(t) or (self.walk_time and not self.signal.green(t + self.walk_time)):
                return True
        if self.crossing_point is None or not len(vehicles_xy):
            return False
        rel = np.asarray(self.crossing_point) - vehicles_xy
        along = rel[:, 0] * np.cos(vehicles_heading) + rel[:, 1] * np.sin(vehicles_heading)
        lateral = np.abs(-rel[:, 0] * np.sin(vehicles_heading) + rel[:, 1] * np.cos(vehicles_heading))
        # A vehicle within 5 s (or 8 m) of the crossing, or on it, keeps people on the curb.
        coming = (along > -3.0) & (along < np.maximum(8.0, 5.0 * vehicles_speed)) & (lateral < 5.0)
        return bool(coming.any())


@dataclass
class Agent:
    kind: str  # VEHICLE, PEDESTRIAN, CYCLIST
    route: Path
    s: float
    v0: float  # desired speed
    length: float
    width: float
    lat: float = 0.0  # lateral offset from the route (left +)
    v: float = None  # initial speed (None: v0)
    a_max: float = 1.5
    b_comf: float = 2.0
    headway: float = 1.4
    min_gap: float = 2.0
    t_spawn: float = -math.inf  # enters the world at this time
    stops: list = field(default_factory=list)  # StopRule
    pauses: list = field(default_factory=list)  # (time, duration): stop for a while, then go on
    model: dict = field(default_factory=dict)  # what the renderer needs (shape, height, ...)
    instance: int = 0
    is_ego: bool = False

    def __post_init__(self):
        if self.v is None:
            self.v = self.v0


@dataclass
class Track:
    """An agent's recorded state at every scan: position, heading, speed, distance travelled
    (for gait and pedalling), and whether it exists at that scan."""

    agent: Agent
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    travelled: np.ndarray
    active: np.ndarray

    def moving(self, i: int) -> bool:
        return bool(self.speed[i] >= MIN_SPEED)


@dataclass
class Source:
    """Agents entering a route at its start, at random times (Poisson), when there is room."""

    make_agent: object  # callable(rng, t) -> Agent starting at s = entry
    rate: float  # per second
    route: Path
    entry: float = 0.0  # arc length where agents enter


def simulate_traffic(agents: list, sources: list, scan_times: np.ndarray, rng: np.random.Generator,
                     warmup: float = 20.0) -> list:
    """Run all agents from ``scan_times[0] - warmup`` to the last scan; returns one Track per agent
    (agents created by sources included), in creation order."""
    agents = list(agents)
    t0, t_end = scan_times[0] - warmup, scan_times[-1]
    arrivals = []
    for k, src in enumerate(sources):
        t = t0
        while True:
            t += rng.exponential(1.0 / src.rate)
            if t > t_end:
                break
            arrivals.append((t, k))
    arrivals.sort()
    pending = list(arrivals)

    n_scans = len(scan_times)
    rec = {name: [] for name in ("x", "y", "heading", "speed", "travelled", "active")}

    def grow_records():
        for name in rec:
            while len(rec[name]) < len(agents):
                rec[name].append(np.zeros(n_scans, bool if name == "active" else np.float64))

    state_s = [a.s for a in agents]
    state_v = [a.v for a in agents]
    travelled = [0.0 for _ in agents]
    gone = [False for _ in agents]
    pause_lines = [dict() for _ in agents]  # pause index -> stop-line arc length while it lasts

    table = _route_table(agents)
    steps = int(round((t_end - t0) / DT))
    scan_step = {int(round((ts - t0) / DT)): i for i, ts in enumerate(scan_times)}
    for step in range(steps + 1):
        t = t0 + step * DT
        # New agents from the sources, if their entry is free.
        while pending and pending[0][0] <= t:
            t_arr, k = pending[0]
            src = sources[k]
            newcomer = src.make_agent(rng, t)
            room = newcomer.length + newcomer.min_gap + newcomer.v0 * newcomer.headway
            clear = all(gone[j] or agents[j].route is not src.route or abs(agents[j].lat - newcomer.lat) > 0.3
                        or abs(state_s[j] - src.entry) - agents[j].length / 2 > room
                        for j in range(len(agents)))
            if not clear:
                pending[0] = (t + 0.5, k)  # try again shortly
                pending.sort()
                break
            pending.pop(0)
            newcomer.t_spawn = t
            agents.append(newcomer)
            state_s.append(newcomer.s)
            state_v.append(newcomer.v)
            travelled.append(0.0)
            gone.append(False)
            pause_lines.append(dict())

        if len(table["route"]) < len(agents):
            table = _route_table(agents)
        active = np.array([(not gone[j]) and agents[j].t_spawn <= t for j in range(len(agents))])
        s = np.array(state_s)
        v = np.array(state_v)
        pos, heading, curvature = _poses(agents, table, s)

        if step in scan_step:
            i = scan_step[step]
            grow_records()
            for j in range(len(agents)):
                rec["x"][j][i], rec["y"][j][i], rec["heading"][j][i] = pos[j, 0], pos[j, 1], heading[j]
                rec["speed"][j][i] = v[j] if active[j] else 0.0
                rec["travelled"][j][i] = travelled[j]
                rec["active"][j][i] = active[j]
        if step == steps:
            break

        gap, lead_v = _leaders(table, curvature, pos, heading, v, s, active)
        vehicles = ~table["is_ped"] & active
        for j, a in enumerate(agents):
            if not active[j]:
                continue
            # Stop lines ahead act as standing leaders.
            for rule in a.stops:
                ahead = rule.s - s[j] - a.length / 2
                if -0.5 < ahead < gap[j] and rule.red(t, pos[vehicles & (np.arange(len(agents)) != j)],
                                                      heading[vehicles & (np.arange(len(agents)) != j)],
                                                      v[vehicles & (np.arange(len(agents)) != j)]):
                    gap[j], lead_v[j] = max(ahead, 0.0), 0.0
            for k, (t_pause, duration) in enumerate(a.pauses):
                if t_pause <= t < t_pause + duration:
                    if k not in pause_lines[j]:  # brake comfortably to a stop from here
                        pause_lines[j][k] = s[j] + v[j] ** 2 / (2 * a.b_comf) + a.min_gap + a.length / 2
                    ahead = pause_lines[j][k] - s[j] - a.length / 2
                    if ahead < gap[j]:
                        gap[j], lead_v[j] = max(ahead, 0.0), 0.0
            acc = _idm(a, v[j], gap[j], lead_v[j])
            v_new = max(0.0, v[j] + acc * DT)
            if v_new < MIN_SPEED:
                # Either at rest, or starting off: never creep.
                v_new = MIN_SPEED if (acc > 0.2 and gap[j] > a.min_gap * 0.5) else 0.0
            ds = 0.5 * (v[j] + v_new) * DT if v_new > 0 else 0.0
            state_s[j] = s[j] + ds
            state_v[j] = v_new
            travelled[j] += ds
            if state_s[j] >= a.route.length - 0.5:
                gone[j] = True

    grow_records()
    return [Track(a, *(np.array(rec[name][j]) for name in ("x", "y", "heading", "speed", "travelled", "active")))
            for j, a in enumerate(agents)]


def _idm(a: Agent, v: float, gap: float, lead_v: float) -> float:
    free = 1.0 - (v / max(a.v0, 0.1)) ** 4
    if not math.isfinite(gap):
        return a.a_max * free
    s_star = a.min_gap + max(0.0, v * a.headway + v * (v - lead_v) / (2.0 * math.sqrt(a.a_max * a.b_comf)))
    acc = a.a_max * (free - (s_star / max(gap, 0.05)) ** 2)
    return max(acc, -9.0)


def _route_table(agents) -> dict:
    """Per-agent constants as arrays: route index (among the distinct routes), lateral offset, size."""
    routes = {}
    return dict(route=np.array([routes.setdefault(id(a.route), len(routes)) for a in agents], np.int64),
                lat=np.array([a.lat for a in agents]), length=np.array([a.length for a in agents]),
                width=np.array([a.width for a in agents]), is_ped=np.array([a.kind == PEDESTRIAN for a in agents]))


def _poses(agents, table, s):
    """Positions, headings and route curvatures of all agents, one vectorised call per route."""
    n = len(agents)
    route_of, lats = table["route"], table["lat"]
    pos, heading, curvature = np.zeros((n, 2)), np.zeros(n), np.zeros(n)
    for r in np.unique(route_of):
        members = np.flatnonzero(route_of == r)
        route = agents[members[0]].route
        x, y, h = route.pose_at(s[members], lats[members])
        pos[members, 0], pos[members, 1], heading[members] = x, y, h
        curvature[members] = route.curvature_at(s[members])
    return pos, heading, curvature


def _leaders(table, curvature, pos, heading, v, s, active):
    """Bumper-to-bumper gap to, and speed of, the nearest agent ahead of each agent (inf, 0 if none).

    Vehicles and cyclists look for anything in a corridor ahead; people only keep their distance
    to the person ahead in their own walking band (at crossings they wait for a gap instead).
    """
    n = len(pos)
    gap, lead_v = np.full(n, np.inf), np.zeros(n)
    route_of, lats = table["route"], table["lat"]
    lengths, widths, is_ped = table["length"], table["width"], table["is_ped"]

    # People: sort each band (route, offset) by arc length; the leader is the next one.
    walkers = np.flatnonzero(is_ped & active)
    if walkers.size > 1:
        band = route_of[walkers] * 1000 + np.round(lats[walkers] * 10).astype(np.int64)
        order = walkers[np.lexsort((s[walkers], band))]
        band_sorted = route_of[order] * 1000 + np.round(lats[order] * 10).astype(np.int64)
        same = band_sorted[1:] == band_sorted[:-1]
        follower, leader = order[:-1][same], order[1:][same]
        gap[follower] = s[leader] - s[follower] - (lengths[leader] + lengths[follower]) / 2
        lead_v[follower] = v[leader]
        # Someone crossing one's path (another band, e.g. a queue at a crossing) within a metre:
        # wait for them. When two block each other, the one created first goes on.
        c, sn = np.cos(heading[walkers]), np.sin(heading[walkers])
        rel = pos[walkers][None, :, :] - pos[walkers][:, None, :]
        along = rel[..., 0] * c[:, None] + rel[..., 1] * sn[:, None]
        lateral = -rel[..., 0] * sn[:, None] + rel[..., 1] * c[:, None]
        crossing = np.cos(heading[walkers][None, :] - heading[walkers][:, None]) < 0.5
        blocking = crossing & (along > 0) & (along < 1.3) & (np.abs(lateral) < 0.6)
        blocking &= ~(blocking.T & (walkers[:, None] < walkers[None, :]))
        blocked_gap = np.where(blocking, along - 0.5, np.inf).min(axis=1)
        closer = blocked_gap < gap[walkers]
        gap[walkers[closer]] = np.maximum(blocked_gap[closer], 0.0)
        lead_v[walkers[closer]] = 0.0

    drivers = np.flatnonzero(~is_ped & active)
    if not drivers.size:
        return gap, lead_v
    c, sn = np.cos(heading[drivers]), np.sin(heading[drivers])
    rel = pos[None, :, :] - pos[drivers, None, :]  # [i, j] = pos_j - pos_i
    along = rel[..., 0] * c[:, None] + rel[..., 1] * sn[:, None]
    lateral = -rel[..., 0] * sn[:, None] + rel[..., 1] * c[:, None]
    lateral = lateral - 0.5 * curvature[drivers, None] * along ** 2
    # On the same route (and offset), the arc length is exact on any curve.
    exact = (route_of[drivers, None] == route_of[None, :]) & (np.abs(lats[drivers, None] - lats[None, :]) < 0.3)
    along = np.where(exact, s[None, :] - s[drivers, None], along)
    lateral = np.where(exact, 0.0, lateral)
    cos_rel = np.cos(heading[None, :] - heading[drivers, None])
    lookahead = np.maximum(30.0, 4.0 * v[drivers])
    corridor = np.abs(lateral) < (widths[drivers, None] + widths[None, :]) / 2 + 0.3
    candidate = active[None, :] & (np.arange(n)[None, :] != drivers[:, None])
    candidate &= (along > 0) & (along < lookahead[:, None]) & corridor
    # Follow traffic going the same way; stop for anything crossing close ahead.
    candidate &= (cos_rel > 0.5) | (along < 15.0)
    gaps = np.where(candidate, along - (lengths[drivers, None] + lengths[None, :]) / 2, np.inf)
    nearest = np.argmin(gaps, axis=1)
    rows = np.arange(len(drivers))
    gap[drivers] = gaps[rows, nearest]
    lead_v[drivers] = np.where(np.isfinite(gap[drivers]), np.maximum(0.0, v[nearest] * cos_rel[rows, nearest]), 0.0)
    return gap, lead_v
