"""``train.py autolabel SEQDIR --out DIR``: offline moving labels, boxes and a per-point confidence
for an unlabelled sequence (scans + poses), from past **and future** scans.

Offline every scan has neighbours on both sides, so the free-space check of ``baseline.py`` (a
place is moving when another scan *saw through* it) runs both ways: earlier scans see through the
part of an object that moved into free space (the front of a car, a car approaching), later scans
through the part it is about to leave (the back of a car driving away). Then, per scan t:

1. **Evidence per point.** For each scan j of t - window .. t + window (j != t, those that exist):
   j's range image (``baseline.RangeImage``, its own sensor frame) says of every point of t,
   moved into j's frame with the poses, whether j saw *through* it (moving evidence) or saw a
   surface *at* it (static evidence). ``ratio = through / (through + surface + 1)`` (the 1 keeps a
   single vote from deciding). A point is *evident* when ``through >= min_through`` and
   ``ratio >= min_ratio``.
2. **Ground** (height above the lowest return of the surrounding ``ground_cell`` cells, in the
   sensor frame) is never evident and never clustered: grazing rays see through it.
3. **Candidates.** The non-ground points are split into connected components of ``voxel`` x
   ``voxel`` x ``voxel_z`` cells (26-neighbourhood). The evident points are linked the same way;
   each linked group of at least ``min_seed_points`` takes its whole component, unless that
   component is longer than ``max_object_length``, wider than ``max_object_width`` or more than
   ``max_static_share`` clearly static (never seen through, a surface for ``min_static_surface``
   scans): then (a cyclist passing a parked car, a car touching a hedge) only its points within
   ``grow`` of the group. A candidate's *share* is its share of evident points. Candidates of
   fewer than ``ego_max_points`` centred within ``ego_radius`` of the sensor are dropped: on real
   scans, returns of the ego vehicle (and of the air around it) travel with it and look like a
   mover (a car passing close by has far more points).
4. **Tracks.** Candidates are chained across scans by nearest centroid in the odometry frame (the
   poses compensate the ego motion), predicted with the track's velocity, within ``track_gate``
   metres, across gaps of up to ``max_gap`` scans. A track is *moving* when it has at least
   ``min_track_scans`` candidates, a mean share of at least ``min_track_share`` and its centroid
   travels at least ``min_travel`` m at ``min_speed`` m/s or more (static pockets on bushes and
   poles come and go in place), and its candidates are on average at most
   ``max_track_static_share`` clearly static (a parked car that a sparse sensor's rings see
   through here and there is a surface for most scans elsewhere); each of its candidates counts
   only where the track's speed over ``speed_window`` s each side is ``min_speed`` or more (a car
   waiting at a light is static there).
5. **Labels and boxes.** Each moving candidate gets an oriented box (heading from the track's
   travel, tight extents, down to the lowest points within ``floor_search`` of it; class guessed
   from the track's size) and every point inside it (``box_margin`` larger) at least ``box_floor``
   above that floor is moving, with the class's moving id (252 car, 253 cyclist, 254 person) and
   the track number as instance id.

Output (``DIR`` is itself a sequence folder that ``fit --train DIR`` and ``evaluate --predictions
DIR`` read): ``labels/NNNNNN.label`` (9 static, 252-254 moving, 0 for points out of range),
``boxes/NNNNNN.txt`` (the moving tracks' boxes, score = track confidence), ``confidence/NNNNNN.bin``
(float32 a point, 0..1: how sure the label is; ``fit --min-label-confidence C`` ignores points
below C in the loss), ``velodyne`` (a link to the scans), ``poses.txt``, ``calib.txt``,
``times.txt`` (copies) and ``autolabel.json`` (the parameters and a summary).

Confidence: a moving point has its track's confidence, ``0.5 + 0.5 * min(1, share / (2
min_track_share)) * min(1, travel / (2 min_travel))``; a static point ``1 - ratio`` (lower where
other scans saw through it), at most ``1 - share`` in a candidate that was not confirmed, and
``unobserved_confidence`` where no other scan saw anything there.

It finds what moves at least ~0.5 m/s past something behind it; it misses objects moving along
their rays with nothing behind them, and objects that stop for the whole window. docs/TRAINING.md
("Autolabel") has the measured IoU and the parameter choice.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .baseline import FreeSpaceConfig, RangeImage, min_filter
from .data import boxes as box_io
from .data.kitti import PRED_STATIC_ID, Sequence, read_times, write_label
from .scan_window import transform_points, valid_mask

# Moving semantic ids of the guessed classes (SemanticKITTI: moving-car, -bicyclist, -person).
MOVING_ID_OF_CLASS = {box_io.CAR: 252, box_io.CYCLIST: 253, box_io.PEDESTRIAN: 254}


@dataclass(frozen=True)
class AutolabelConfig:
    window: int = 10             # scans before and after scan t that give evidence
    free_space: FreeSpaceConfig = field(default_factory=lambda: FreeSpaceConfig(margin=0.3, margin_rel=0.02))
    max_range: float = 150.0     # m: farther points are not labelled (0)
    min_through: int = 2         # scans that saw through a point for it to be evident ...
    min_ratio: float = 0.3       # ... and its through / (through + surface + 1)
    ground_cell: float = 1.0     # m: BEV cells of the ground estimate ...
    ground_halo: int = 2         # ... the lowest return of (2 halo + 1)^2 of them is the ground
    ground_height: float = 0.25  # m: points lower above it are ground
    voxel: float = 0.3           # m: BEV size of the cells of the connected components ...
    voxel_z: float = 1.0         # ... and their height (bridges the ring gaps of sparse sensors)
    min_seed_points: int = 3     # evident points of a candidate
    max_object_length: float = 8.0  # m: longer or ...
    max_object_width: float = 2.8   # ... wider components (objects touching walls, hedges, cars) are cut
    max_static_share: float = 0.5  # ... and so are those with more static points (never seen through,
    min_static_surface: int = 3       # seen on a surface by this many scans): a cyclist passing a parked car
    grow: float = 0.3            # m: around the evident points of a cut component
    track_gate: float = 2.0      # m: from the predicted centroid
    max_gap: int = 2             # scans a track may miss
    min_track_scans: int = 3
    min_track_share: float = 0.1
    max_track_static_share: float = 0.45  # a track more clearly static than this on average is not
                                          # moving (parked cars that a sparse sensor's rings see through)
    min_travel: float = 0.5      # m: centroid travel over the track
    min_speed: float = 0.3       # m/s: over the track, and over speed_window s each side of a scan
    speed_window: float = 0.3    # s
    ego_radius: float = 3.0      # m: small candidates centred this near the sensor (BEV) are returns of
    ego_max_points: int = 50     # the ego vehicle or the air around it that travel with it (real scans)
    box_floor: float = 0.1       # m above the ground: lower points in a moving box stay static
    box_margin: float = 0.1      # m: a moving box takes the points this far outside it too
    floor_search: float = 0.5    # m around a box where its ground is looked for
    unobserved_confidence: float = 0.6

    def with_values(self, **values) -> "AutolabelConfig":
        free = {k[len("free_space."):]: values.pop(k) for k in list(values) if k.startswith("free_space.")}
        known = set(self.__dataclass_fields__) | {f"free_space.{k}" for k in FreeSpaceConfig.__dataclass_fields__}
        unknown = set(values) - known
        if unknown:
            raise KeyError(f"unknown autolabel parameter(s) {', '.join(sorted(unknown))} (known: {', '.join(sorted(known))})")
        cfg = AutolabelConfig(**{**{k: getattr(self, k) for k in self.__dataclass_fields__}, **values})
        if free:
            cfg = AutolabelConfig(**{**{k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
                                     "free_space": FreeSpaceConfig(**{**asdict(cfg.free_space), **free})})
        return cfg


# ---------------------------------------------------------------- input checks
def checked_sequence(seq_dir) -> Sequence:
    """The sequence, after the checks that name the offending scan: a pose for every scan (12
    numbers a line), consecutive scan numbers, increasing times."""
    seq_dir = Path(seq_dir)
    if not (seq_dir / "velodyne").is_dir():
        raise FileNotFoundError(f"{seq_dir}: no velodyne/ folder (not a SemanticKITTI sequence)")
    frames = sorted(p.stem for p in (seq_dir / "velodyne").glob("*.bin"))
    if not frames:
        raise FileNotFoundError(f"{seq_dir / 'velodyne'}: no .bin scans")
    if not all(f.isdigit() for f in frames):
        bad = next(f for f in frames if not f.isdigit())
        raise ValueError(f"{seq_dir / 'velodyne' / (bad + '.bin')}: scan names must be numbers (000000.bin, ...)")
    numbers = [int(f) for f in frames]
    for a, b, name in zip(numbers, numbers[1:], frames[1:]):
        if b != a + 1:
            raise ValueError(f"{seq_dir / 'velodyne'}: scan {a + 1:06d} is missing (scans jump from {a:06d} to {name})")
    pose_file = seq_dir / "poses.txt"
    if not pose_file.exists():
        raise FileNotFoundError(f"{pose_file}: no poses (autolabel needs the pose of every scan)")
    lines = [line for line in pose_file.read_text().splitlines() if line.strip()]
    for k, line in enumerate(lines):
        if len(line.split()) != 12:
            raise ValueError(f"{pose_file}:{k + 1}: the pose of scan {k:06d} has {len(line.split())} numbers, not 12")
    if len(lines) <= numbers[-1]:
        raise ValueError(f"{pose_file}: scan {max(len(lines), numbers[0]):06d} has no pose "
                         f"({len(lines)} pose lines, scans up to {frames[-1]})")
    times_file = seq_dir / "times.txt"
    if times_file.exists():
        times = read_times(times_file)
        if len(times) <= numbers[-1]:
            raise ValueError(f"{times_file}: scan {len(times):06d} has no time ({len(times)} lines)")
        t = times[numbers]
        for k in range(1, len(t)):
            if not t[k] > t[k - 1]:
                raise ValueError(f"{times_file}: scan {frames[k]} (t = {t[k]:.6f} s) is not after scan "
                                 f"{frames[k - 1]} (t = {t[k - 1]:.6f} s): scans out of order")
    return Sequence(seq_dir)


# ---------------------------------------------------------------- geometry
def height_above_ground(xyz: np.ndarray, cfg: AutolabelConfig) -> np.ndarray:
    """Height of each point above the lowest return of the (2 halo + 1)^2 BEV cells around it
    (sensor frame). The grid has an empty border of ``halo`` cells, so min_filter's wrap-around
    in one axis brings in nothing."""
    halo, cell = cfg.ground_halo, cfg.ground_cell
    n = int(math.ceil(2 * cfg.max_range / cell)) + 2 * halo + 1
    ix = np.clip(np.floor((xyz[:, 0] + cfg.max_range) / cell).astype(np.int64) + halo, 0, n - 1)
    iy = np.clip(np.floor((xyz[:, 1] + cfg.max_range) / cell).astype(np.int64) + halo, 0, n - 1)
    lowest = np.full(n * n, np.inf, np.float32)
    np.minimum.at(lowest, iy * n + ix, xyz[:, 2].astype(np.float32))
    lowest = min_filter(lowest.reshape(n, n), halo, halo)
    return xyz[:, 2] - lowest[iy, ix]


def _encode(cells: np.ndarray) -> np.ndarray:
    # 21 bits an axis: +-1e6 cells, far beyond any sensor's range at any voxel size used here.
    c = cells + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


_NEIGHBOURS = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)], np.int64)
_HALF_NEIGHBOURS = _NEIGHBOURS[[tuple(o) > (0, 0, 0) for o in _NEIGHBOURS]]


def voxel_cells(xyz: np.ndarray, cfg: AutolabelConfig) -> np.ndarray:
    return np.floor(xyz / np.array([cfg.voxel, cfg.voxel, cfg.voxel_z])).astype(np.int64)


def connected_components(cells: np.ndarray) -> np.ndarray:
    """(N,) component id (0 .. K-1) of each point of voxel ``cells`` (N, 3): points in
    26-neighbouring voxels are linked."""
    if len(cells) == 0:
        return np.zeros(0, np.int64)
    codes, point_voxel = np.unique(_encode(cells), return_inverse=True)
    voxel_cells = cells[np.unique(point_voxel, return_index=True)[1]]
    a, b = [], []
    for offset in _HALF_NEIGHBOURS:
        neighbour = _encode(voxel_cells + offset)
        at = np.minimum(np.searchsorted(codes, neighbour), len(codes) - 1)
        hit = codes[at] == neighbour
        a.append(np.flatnonzero(hit))
        b.append(at[hit])
    a, b = np.concatenate(a), np.concatenate(b)
    parent = np.arange(len(codes))
    while True:  # hook the larger root under the smaller, then jump pointers to the roots
        ra, rb = parent[a], parent[b]
        differ = ra != rb
        if not differ.any():
            break
        np.minimum.at(parent, np.maximum(ra, rb)[differ], np.minimum(ra, rb)[differ])
        while True:
            jumped = parent[parent]
            if np.array_equal(jumped, parent):
                break
            parent = jumped
    return np.unique(parent, return_inverse=True)[1][point_voxel]


def heading_box(xyz: np.ndarray, yaw: float | None) -> np.ndarray:
    """Box [x y z l w h yaw] around points with the given heading (the principal axis without)."""
    if yaw is None:
        return box_io.fit_box(xyz)
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = xyz[:, 0] * c + xyz[:, 1] * s, -xyz[:, 0] * s + xyz[:, 1] * c
    uc, vc, zc = (u.min() + u.max()) / 2, (v.min() + v.max()) / 2, (xyz[:, 2].min() + xyz[:, 2].max()) / 2
    return np.array([uc * c - vc * s, uc * s + vc * c, zc, np.ptp(u) + 1e-3, np.ptp(v) + 1e-3,
                     np.ptp(xyz[:, 2]) + 1e-3, yaw])


def guess_class(length: float, width: float) -> int:
    """Class from a track's BEV size: cars are long or wide, cyclists long and narrow."""
    if length >= 2.5 or width >= 1.4:
        return box_io.CAR
    return box_io.CYCLIST if length >= 1.2 else box_io.PEDESTRIAN


# ---------------------------------------------------------------- per scan
@dataclass
class ScanEvidence:
    """What the free-space check says of the valid points of one scan (uint8 counts: the window
    is at most 127 scans each side; 2 bytes a point keep long sequences in memory)."""

    through_past: np.ndarray    # (V,) earlier scans that saw through the point
    through_future: np.ndarray  # (V,) later scans that did
    surface: np.ndarray         # (V,) scans that saw a surface at it

    @property
    def through(self) -> np.ndarray:
        return self.through_past.astype(np.int32) + self.through_future

    @property
    def ratio(self) -> np.ndarray:
        return self.through / (self.through + self.surface + 1.0)

    def confidence(self, cfg: "AutolabelConfig") -> np.ndarray:
        """Confidence of the static label: 1 - ratio, unobserved_confidence where no scan saw it."""
        observed = self.through + self.surface > 0
        return np.where(observed, 1.0 - self.ratio, cfg.unobserved_confidence).astype(np.float32)


def load_scan(seq: Sequence, i: int, cfg: AutolabelConfig) -> tuple[np.ndarray, np.ndarray]:
    """(points, mask of the points that get a label: finite, from min_range to max_range)."""
    points = seq.scan(i)
    if len(points) == 0:
        raise ValueError(f"{seq.dir / 'velodyne' / (seq.frames[i] + '.bin')}: scan {seq.frames[i]} is empty")
    with np.errstate(invalid="ignore"):
        near = np.linalg.norm(points[:, :3], axis=1) < cfg.free_space.min_range
    return points, valid_mask(points, cfg.max_range) & ~near


class ScanCache:
    """Valid points and range images of the scans around the current one (the window each side)."""

    def __init__(self, seq: Sequence, cfg: AutolabelConfig):
        self.seq, self.cfg = seq, cfg
        self._scans, self._images = {}, {}

    def scan(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if i not in self._scans:
            self._scans[i] = load_scan(self.seq, i, self.cfg)
        return self._scans[i]

    def image(self, j: int) -> RangeImage:
        if j not in self._images:
            points, valid = self.scan(j)
            self._images[j] = RangeImage(points[valid, :3], self.cfg.free_space)
        return self._images[j]

    def forget_before(self, i: int) -> None:
        for store in (self._scans, self._images):
            for k in [k for k in store if k < i]:
                del store[k]


def scan_evidence(cache: ScanCache, t: int, cfg: AutolabelConfig) -> ScanEvidence:
    points, valid = cache.scan(t)
    xyz = points[valid, :3].astype(np.float64)
    pose = cache.seq.pose(t)
    counts = {"past": np.zeros(len(xyz), np.uint8), "future": np.zeros(len(xyz), np.uint8)}
    surface = np.zeros(len(xyz), np.uint8)
    for j in range(max(0, t - cfg.window), min(len(cache.seq), t + cfg.window + 1)):
        if j == t:
            continue
        to_j = np.linalg.inv(cache.seq.pose(j)) @ pose
        through, on_surface = cache.image(j).evidence(transform_points(xyz, to_j))
        counts["past" if j < t else "future"] += through
        surface += on_surface
    return ScanEvidence(counts["past"], counts["future"], surface)


def collect_evidence(seq: Sequence, cfg: AutolabelConfig, progress: bool = False) -> list[ScanEvidence]:
    """The evidence of every scan (each range image is built once, while in the window)."""
    if not 1 <= cfg.window <= 127:
        raise ValueError(f"window {cfg.window}: must be 1 to 127 scans")
    cache = ScanCache(seq, cfg)
    out = []
    for t in tqdm(range(len(seq)), desc=f"autolabel {seq.name} evidence", disable=not progress, unit="scan"):
        cache.forget_before(t - cfg.window)
        out.append(scan_evidence(cache, t, cfg))
    return out


@dataclass
class Candidate:
    scan: int
    members: np.ndarray   # indices into the scan's valid points
    centroid: np.ndarray  # (3,) odometry frame
    share: float          # evident share of its points
    static_share: float   # share of its points clearly static (never seen through, a surface for
                          # min_static_surface scans)


def scan_candidates(t: int, xyz: np.ndarray, ground: np.ndarray, evidence: ScanEvidence, pose: np.ndarray,
                    cfg: AutolabelConfig) -> list[Candidate]:
    """Candidates of one scan; ``xyz``, ``ground`` of its valid points, members index them."""
    evident = (evidence.through >= cfg.min_through) & (evidence.ratio >= cfg.min_ratio) & ~ground
    if evident.sum() < cfg.min_seed_points:
        return []
    objects = np.flatnonzero(~ground)
    cells = voxel_cells(xyz, cfg)
    component = np.full(len(xyz), -1, np.int64)
    component[objects] = connected_components(cells[objects])
    static = (evidence.through == 0) & (evidence.surface >= cfg.min_static_surface)
    seeds = np.flatnonzero(evident)
    groups = connected_components(cells[seeds])
    taken, out = set(), []
    for g in range(groups.max() + 1):
        seed = seeds[groups == g]
        if len(seed) < cfg.min_seed_points:
            continue
        comp = int(np.bincount(component[seed]).argmax())
        members = np.flatnonzero(component == comp)
        footprint = box_io.fit_box(xyz[members])[3:5]
        if (footprint[0] > cfg.max_object_length or footprint[1] > cfg.max_object_width
                or static[members].mean() > cfg.max_static_share):
            # an object touching something large: keep the points within ``grow`` of its seeds
            grow_cells = lambda p: np.floor(p / cfg.grow).astype(np.int64)
            around = np.unique(_encode((grow_cells(xyz[seed])[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 3)))
            members = members[np.isin(_encode(grow_cells(xyz[members])), around)]
        elif comp in taken:  # two seed groups of one object: one candidate
            continue
        taken.add(comp)
        if len(members) < cfg.ego_max_points and np.linalg.norm(xyz[members, :2].mean(axis=0)) < cfg.ego_radius:
            continue
        world = transform_points(xyz[members], pose)
        out.append(Candidate(t, members, world.mean(axis=0), float(evident[members].mean()),
                             float(static[members].mean())))
    return out


# ---------------------------------------------------------------- tracks
@dataclass
class Track:
    candidates: list
    times: list
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def predicted(self, time: float) -> np.ndarray:
        return self.candidates[-1].centroid[:2] + self.velocity * (time - self.times[-1])

    def add(self, cand: Candidate, time: float) -> None:
        dt = time - self.times[-1]
        step = (cand.centroid[:2] - self.candidates[-1].centroid[:2]) / max(dt, 1e-6)
        # the first step sets the velocity, later ones blend in (centroids of partial views jitter)
        self.velocity = step if len(self.candidates) == 1 else 0.5 * self.velocity + 0.5 * step
        self.candidates.append(cand)
        self.times.append(time)

    def travel(self) -> tuple[float, float]:
        """(metres, m/s): centroid travel between the means of the first and the last two."""
        c = np.array([k.centroid[:2] for k in self.candidates])
        t = np.array(self.times)
        k = min(2, len(c) // 2) or 1
        metres = float(np.linalg.norm(c[-k:].mean(axis=0) - c[:k].mean(axis=0)))
        span = float(t[-k:].mean() - t[:k].mean())
        return metres, metres / span if span > 0 else 0.0

    def local_speed(self, k: int, half_window: float) -> float:
        """m/s of the centroid over the candidates within ``half_window`` s of candidate k (the
        whole track's when they span less than half of it)."""
        t = np.array(self.times)
        near = np.flatnonzero(np.abs(t - t[k]) <= half_window + 1e-6)
        span = t[near[-1]] - t[near[0]]
        if span < half_window:
            return self.travel()[1]
        step = self.candidates[near[-1]].centroid[:2] - self.candidates[near[0]].centroid[:2]
        return float(np.linalg.norm(step) / span)

    def share(self) -> float:
        return float(np.mean([k.share for k in self.candidates]))

    def moving(self, cfg: AutolabelConfig) -> bool:
        metres, speed = self.travel()
        return (len(self.candidates) >= cfg.min_track_scans and self.share() >= cfg.min_track_share
                and self.static_share() <= cfg.max_track_static_share
                and metres >= cfg.min_travel and speed >= cfg.min_speed)

    def static_share(self) -> float:
        return float(np.mean([c.static_share for c in self.candidates]))

    def confidence(self, cfg: AutolabelConfig) -> float:
        metres, _ = self.travel()
        return 0.5 + 0.5 * min(1.0, self.share() / (2 * cfg.min_track_share)) * min(1.0, metres / (2 * cfg.min_travel))


def track_candidates(per_scan: list[list[Candidate]], times: np.ndarray, cfg: AutolabelConfig) -> list[Track]:
    """Greedy nearest-centroid chaining, scan by scan, of the candidates into tracks."""
    tracks: list[Track] = []
    open_tracks: list[Track] = []
    for t, cands in enumerate(per_scan):
        open_tracks = [k for k in open_tracks if t - k.candidates[-1].scan <= cfg.max_gap + 1]
        pairs = sorted((float(np.linalg.norm(c.centroid[:2] - k.predicted(times[t]))), a, b)
                       for a, k in enumerate(open_tracks) for b, c in enumerate(cands))
        used_t, used_c = set(), set()
        for distance, a, b in pairs:
            if distance > cfg.track_gate:
                break
            if a in used_t or b in used_c:
                continue
            open_tracks[a].add(cands[b], times[t])
            used_t.add(a)
            used_c.add(b)
        for b, c in enumerate(cands):
            if b not in used_c:
                track = Track([c], [times[t]])
                tracks.append(track)
                open_tracks.append(track)
    return tracks


# ---------------------------------------------------------------- the command
@dataclass
class ScanLabels:
    semantic: np.ndarray    # (N,) uint32
    instance: np.ndarray    # (N,) uint32
    confidence: np.ndarray  # (N,) float32
    boxes: dict             # data.boxes.make_boxes


def label_sequence(seq: Sequence, evidence: list[ScanEvidence], cfg: AutolabelConfig):
    """(tracks, moving tracks, iterator of ScanLabels scan by scan) from the collected evidence."""
    times = np.array([seq.time(i) for i in range(len(seq))])
    per_scan = []
    for t in range(len(seq)):
        points, valid = load_scan(seq, t, cfg)
        xyz = points[valid, :3].astype(np.float64)
        ground = height_above_ground(xyz, cfg) < cfg.ground_height
        per_scan.append(scan_candidates(t, xyz, ground, evidence[t], seq.pose(t), cfg))
    tracks = track_candidates(per_scan, times, cfg)
    moving_tracks = [k for k in tracks if k.moving(cfg)]
    by_scan: dict[int, list] = {}
    for number, track in enumerate(moving_tracks, 1):
        cls = guess_class(*_track_size(track, seq, cfg))
        for k, cand in enumerate(track.candidates):
            # a moving track's object may stand still for a while (at a red light): static then
            if track.local_speed(k, cfg.speed_window) >= cfg.min_speed:
                by_scan.setdefault(cand.scan, []).append((number, track, cls, cand))
    doubtful: dict[int, list] = {}  # candidates not confirmed: static, only as sure as their share says
    labelled = {id(entry[3]) for entries in by_scan.values() for entry in entries}
    for track in tracks:
        for cand in track.candidates:
            if id(cand) not in labelled:
                doubtful.setdefault(cand.scan, []).append(cand)
    return tracks, moving_tracks, (_scan_labels(seq, t, evidence[t], by_scan.get(t, []), doubtful.get(t, []), cfg)
                                   for t in range(len(seq)))


def _scan_labels(seq: Sequence, t: int, evidence: ScanEvidence, entries: list, doubtful: list,
                 cfg: AutolabelConfig) -> ScanLabels:
    points, valid = load_scan(seq, t, cfg)
    valid_index = np.flatnonzero(valid)
    semantic = np.where(valid, PRED_STATIC_ID, 0).astype(np.uint32)
    instance = np.zeros(len(points), np.uint32)
    conf_valid = evidence.confidence(cfg)
    for cand in doubtful:
        conf_valid[cand.members] = np.minimum(conf_valid[cand.members], 1.0 - cand.share)
    conf = np.zeros(len(points), np.float32)
    conf[valid] = conf_valid
    boxes, labels, scores = [], [], []
    if entries:
        xyz = points[valid, :3].astype(np.float64)
        pose = seq.pose(t)
        for number, track, cls, cand in entries:
            box, inside = _moving_box(xyz, cand, track, pose, cfg)
            inside = valid_index[inside]
            semantic[inside] = MOVING_ID_OF_CLASS[cls]
            instance[inside] = number
            conf[inside] = track.confidence(cfg)
            boxes.append(box)
            labels.append(cls)
            scores.append(track.confidence(cfg))
    return ScanLabels(semantic, instance, conf,
                      box_io.make_boxes(np.array(boxes).reshape(-1, 7), labels, scores, np.ones(len(boxes), bool)))


def autolabel_sequence(seq_dir, out_dir, cfg: AutolabelConfig = AutolabelConfig(), progress: bool = True) -> dict:
    """Labels, boxes and confidence of every scan of ``seq_dir`` into ``out_dir`` (module doc)."""
    seq = checked_sequence(seq_dir)
    out = Path(out_dir)
    evidence = collect_evidence(seq, cfg, progress)
    tracks, moving_tracks, scans = label_sequence(seq, evidence, cfg)
    for sub in ("labels", "boxes", "confidence"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    summary = dict(sequence=str(seq_dir), scans=len(seq), tracks=len(tracks), moving_tracks=len(moving_tracks),
                   moving_points=0, boxes=0, config=asdict(cfg))
    for t, scan in enumerate(tqdm(scans, total=len(seq), desc=f"autolabel {seq.name} labels", disable=not progress,
                                  unit="scan")):
        frame = seq.frames[t]
        write_label(out / "labels" / f"{frame}.label", scan.semantic, scan.instance)
        b = scan.boxes
        box_io.write_boxes(out / "boxes" / f"{frame}.txt", b["boxes"], b["labels"], b["scores"], b["moving"])
        scan.confidence.tofile(out / "confidence" / f"{frame}.bin")
        summary["moving_points"] += int((scan.semantic >= 251).sum())
        summary["boxes"] += len(b["boxes"])
    _link_sequence(seq, out)
    (out / "autolabel.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    return summary


def _track_heading(track: Track) -> float | None:
    """World heading of the track's travel (None when it barely moves)."""
    c = np.array([k.centroid[:2] for k in track.candidates])
    d = c[-1] - c[0]
    return math.atan2(d[1], d[0]) if np.linalg.norm(d) > 0.5 else None


def _track_size(track: Track, seq: Sequence, cfg: AutolabelConfig) -> tuple[float, float]:
    """80th percentile BEV length and width of the track's candidates (partial views understate)."""
    yaw = _track_heading(track)
    sizes = []
    for cand in track.candidates:
        points, valid = load_scan(seq, cand.scan, cfg)
        pose = seq.pose(cand.scan)
        world = transform_points(points[valid][cand.members], pose)
        sizes.append(heading_box(world, yaw)[3:5])
    length, width = np.percentile(np.array(sizes), 80, axis=0)
    if yaw is None:  # no heading: the longer side is the length
        length, width = max(length, width), min(length, width)
    return float(length), float(width)


def _moving_box(xyz, cand: Candidate, track: Track, pose, cfg: AutolabelConfig):
    """The candidate's box in the sensor frame (down to the ground) and the points (indices of
    ``xyz``, the valid points) moving in it."""
    world_yaw = _track_heading(track)
    yaw = None if world_yaw is None else world_yaw - math.atan2(pose[1, 0], pose[0, 0])
    box = heading_box(xyz[cand.members], yaw)
    # the ground it stands on: the low points around its footprint (a sidewalk is not the road)
    around = box.copy()
    around[3:5] += 2 * cfg.floor_search
    around[2], around[5] = 0.0, np.inf
    near = box_io.near_box(xyz, around)
    near = near[box_io.inside_box(xyz[near], around)]
    floor = float(np.percentile(xyz[near, 2], 2))
    top = box[2] + box[5] / 2
    box[2], box[5] = (floor + top) / 2, top - floor
    grown = box.copy()
    grown[3:6] += cfg.box_margin * 2
    near = box_io.near_box(xyz, grown, xyz[:, 2] >= floor + cfg.box_floor)
    inside = near[box_io.inside_box(xyz[near], grown)]
    box[6] = box_io.normalize_half_pi(box[6])
    return box, inside


def _link_sequence(seq: Sequence, out: Path) -> None:
    """The output is a sequence folder: the scans linked, poses, calibration and times copied."""
    link = out / "velodyne"
    target = (seq.dir / "velodyne").resolve()
    if link.is_symlink() or link.exists():
        if link.resolve() != target:
            raise FileExistsError(f"{link} exists and is not a link to {target}")
    else:
        os.symlink(target, link)
    for name in ("poses.txt", "calib.txt", "times.txt"):
        if (seq.dir / name).exists():
            shutil.copyfile(seq.dir / name, out / name)


def format_summary(summary: dict) -> str:
    return (f"{summary['scans']} scans: {summary['moving_tracks']} moving tracks of {summary['tracks']}, "
            f"{summary['moving_points']} moving points, {summary['boxes']} boxes")
