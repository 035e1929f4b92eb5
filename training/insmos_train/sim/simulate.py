"""LiDAR sequence simulator: ray-cast spinning LiDAR scans of simulated streets, in the SemanticKITTI layout.

``simulate_sequence`` builds a scenario (roads, buildings, vegetation, street furniture, parked
cars and bicycles, standing people; traffic of cars, cyclists and pedestrians with the ego vehicle
among them), runs the traffic at 20 Hz, and ray-casts one scan every 0.1 s from the ego's LiDAR::

    out_dir/sequences/<seq>/velodyne/NNNNNN.bin   float32 x, y, z, intensity (sensor frame)
                           labels/NNNNNN.label    semantic | instance << 16 (SemanticKITTI ids)
                           boxes/NNNNNN.txt       ground-truth boxes of the visible Car/Pedestrian/Cyclist
                           poses.txt calib.txt times.txt

Random streams are keyed by (seed, purpose[, scan]) so the output is byte-identical for the same
arguments. The pieces live beside it in insmos_train/sim/: sensors (profiles), geometry (paths),
world (ground, labels), objects (shapes), raycast (culling and intersections), traffic (motion)
and scenes (scenarios). docs/SIMULATOR.md describes what is simulated.
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path as FsPath

import numpy as np

from ..data import boxes as box_io
from ..data import kitti
from .geometry import pose_matrix, rot_z
from .objects import car_parts, cyclist_parts, person_parts
from .raycast import PartSet, RangeImage, cast_parts
from .scenes import SCENARIO_BUILDERS, SCENARIOS
from .sensors import PROFILES, SENSORS, LidarProfile, get_profile
from .traffic import CYCLIST, PEDESTRIAN, simulate_traffic
from .world import (BICYCLIST, CAR, MOVING_ID, OUTLIER, PERSON, UNLABELED, World)

__all__ = ["simulate_sequence", "SENSORS", "SCENARIOS", "PROFILES", "SCAN_PERIOD"]

SCAN_PERIOD = 0.1  # 10 Hz
# A sweep (simulate --sweep) is cast in this many azimuth slices of the revolution, each at its own
# time: 1.6 ms apart, 4 cm of ego travel at 25 m/s, below the range noise of a far return.
SWEEP_SLICES = 64
_SEMANTIC_OF_KIND = {"vehicle": CAR, PEDESTRIAN: PERSON, CYCLIST: BICYCLIST}
_BOX_CLASS = {CAR: box_io.CAR, PERSON: box_io.PEDESTRIAN, BICYCLIST: box_io.CYCLIST}

# Random stream keys.
_SCENE, _TRAFFIC, _SENSOR_CAL, _SCAN = 0, 1, 2, 3

# Sensor effects.
SPURIOUS_RATE = 1e-3  # share of rays without a return that report a spurious near return (dust, rain)
MIXED_PIXEL_PROB = 0.2  # chance that a ray at a depth edge returns a range between the two surfaces
WEAK_RETURN_REFERENCE = 0.3  # reflectivity x incidence at which a target is seen to max range


def simulate_sequence(out_dir, sequence="00", scans=200, seed=1, sensor="hdl64", scenario="urban",
                      progress=True, sweep=False) -> FsPath:
    """Simulate ``scans`` scans into ``out_dir/sequences/<sequence>/``; returns that folder.

    ``sweep``: cast every scan over its 0.1 s revolution (rolling shutter, not de-skewed) and write
    each point's time after the scan's stamp to ``times/NNNNNN.bin`` (float32 seconds)."""
    if scenario not in SCENARIO_BUILDERS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    if scans < 1:
        raise ValueError("scans must be at least 1")
    profile = get_profile(sensor)
    seq_dir = FsPath(out_dir) / "sequences" / str(sequence)
    started = time.perf_counter()

    times = np.arange(scans) * SCAN_PERIOD
    scene = SCENARIO_BUILDERS[scenario](np.random.default_rng([seed, _SCENE]), scans * SCAN_PERIOD)
    tracks = simulate_traffic(scene.agents, scene.sources, times, np.random.default_rng([seed, _TRAFFIC]),
                              warmup=scene.warmup)
    renderer = ScanRenderer(profile, scene.world, tracks, np.random.default_rng([seed, _SENSOR_CAL]))
    if progress:
        print(f"simulate: {scenario} with {sensor}, {len(scene.world.parts)} static parts, "
              f"{len(tracks) - 1} agents, scene ready in {time.perf_counter() - started:.1f} s", file=sys.stderr)

    for i in range(scans):
        scan = renderer.render(i, np.random.default_rng([seed, _SCAN, i]), sweep=sweep)
        name = f"{i:06d}"
        if sweep:
            write_point_times(seq_dir / "times" / f"{name}.bin", scan.times)
        kitti.write_scan(seq_dir / "velodyne" / f"{name}.bin", scan.points)
        kitti.write_label(seq_dir / "labels" / f"{name}.label", scan.semantic, scan.instance)
        box_io.write_boxes(seq_dir / "boxes" / f"{name}.txt", scan.boxes, scan.box_labels,
                           np.ones(len(scan.boxes)), scan.box_moving)
        if progress and (i + 1) % 10 == 0 or progress and i + 1 == scans:
            elapsed = time.perf_counter() - started
            print(f"simulate: {i + 1}/{scans} scans, {len(scan.points)} points, {elapsed:.1f} s", file=sys.stderr)

    kitti.write_calib(seq_dir / "calib.txt")
    kitti.write_poses(seq_dir / "poses.txt", renderer.lidar_poses, kitti.KITTI_TR)
    kitti.write_times(seq_dir / "times.txt", times)
    return seq_dir


def sweep_bounds(columns: int) -> np.ndarray:
    """Column bounds of the sweep's slices: slice s is columns bounds[s] .. bounds[s + 1] - 1."""
    return np.linspace(0, columns, min(SWEEP_SLICES, columns) + 1).round().astype(np.int64)


def write_point_times(path, times: np.ndarray) -> None:
    """``times/NNNNNN.bin``: float32 seconds after the scan's stamp, one per point of the scan."""
    path = FsPath(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.ascontiguousarray(times, np.float32).tofile(path)


def read_point_times(path, points: int | None = None) -> np.ndarray:
    times = np.fromfile(path, np.float32)
    if points is not None and len(times) != points:
        raise ValueError(f"{path}: {len(times)} point times for {points} points")
    return times


class Scan:
    def __init__(self, points, semantic, instance, boxes, box_labels, box_moving):
        self.points, self.semantic, self.instance = points, semantic, instance
        self.boxes, self.box_labels, self.box_moving = boxes, box_labels, box_moving
        self.times = None  # per-point seconds after the scan's stamp (sweep only)


class ScanRenderer:
    """Ray-casts the world as seen from the ego's LiDAR at each scan."""

    def __init__(self, profile: LidarProfile, world: World, tracks: list, calibration_rng: np.random.Generator):
        self.profile = profile
        self.world = world
        self.ego = tracks[0]
        self.others = tracks[1:]
        self.directions = profile.ray_directions()
        self.elevations = profile.elevations
        # Every laser has its own gain: the rings differ slightly in intensity, as in real scans.
        self.beam_gain = calibration_rng.uniform(0.85, 1.15, profile.beams).astype(np.float32)
        parts = world.parts
        self._static_xy = parts.centre[:, :2]
        self._static_reach = np.linalg.norm(parts.half, axis=1)
        self._car_parts = {}
        self.lidar_poses = np.stack([self.lidar_pose(i) for i in range(len(self.ego.x))])

    def lidar_pose(self, i: int) -> np.ndarray:
        return pose_matrix(self.ego.x[i], self.ego.y[i], self.profile.mount_height, self.ego.heading[i])

    # ------------------------------------------------------------ the scene at scan i
    def _agent_parts(self, track, i: int, semantic: int) -> PartSet:
        agent = track.agent
        moving = track.moving(i)
        if agent.kind == PEDESTRIAN:
            m = agent.model
            phase = 2 * math.pi * track.travelled[i] / m["step"]
            local = person_parts(m["height"], phase, m["stride"] if moving else 0.0)
        elif agent.kind == CYCLIST:
            local = cyclist_parts(2 * math.pi * track.travelled[i] / 4.5)
        else:
            if agent.instance not in self._car_parts:
                self._car_parts[agent.instance] = car_parts(agent.model["shape"])
            local = self._car_parts[agent.instance]
        label = MOVING_ID[semantic] if moving else semantic
        return local.with_identity(label, agent.instance)

    def _visible_agents(self, i: int, sensor_xy: np.ndarray):
        reach = self.profile.max_range + 5.0
        return [t for t in self.others if t.active[i]
                and math.hypot(t.x[i] - sensor_xy[0], t.y[i] - sensor_xy[1]) < reach]

    def state_at(self, track, i: int, tau: float):
        """(x, y, heading) of a track ``tau`` seconds after scan i: linear between the recorded scans
        (from the scan before where there is no later one, along its heading where there is neither)."""
        j, k = (i, i + 1) if i + 1 < len(track.x) and track.active[i + 1] else (i - 1, i)
        if j < 0 or not track.active[j]:
            h = track.heading[i]
            return (track.x[i] + track.speed[i] * math.cos(h) * tau, track.y[i] + track.speed[i] * math.sin(h) * tau, h)
        f = tau / SCAN_PERIOD
        dh = (track.heading[k] - track.heading[j] + math.pi) % (2 * math.pi) - math.pi
        return (track.x[i] + f * (track.x[k] - track.x[j]), track.y[i] + f * (track.y[k] - track.y[j]),
                track.heading[i] + f * dh)

    def render(self, i: int, rng: np.random.Generator, sweep: bool = False) -> Scan:
        """Scan i. With ``sweep`` the columns are cast over the 0.1 s revolution (SWEEP_SLICES
        slices, each from the ego's pose and with the objects where they are at its time), like
        an un-deskewed real scan; the points stay in the sensor frame of their own time."""
        prof = self.profile
        pose = self.lidar_pose(i)
        rot, origin = pose[:3, :3], pose[:3, 3]
        to_sensor_rot, to_sensor_t = rot.T, -rot.T @ origin

        image = RangeImage(prof.beams, prof.columns)
        near = np.hypot(*(self._static_xy - origin[:2]).T) < prof.max_range + self._static_reach
        static_world = self.world.parts.subset(np.flatnonzero(near))
        agents = self._visible_agents(i, origin[:2])
        ground_z = self.world.ground_height(np.array([t.x[i] for t in agents]), np.array([t.y[i] for t in agents])) \
            if agents else np.zeros(0)
        local = [self._agent_parts(track, i, _SEMANTIC_OF_KIND[track.agent.kind]) for track in agents]

        if not sweep:
            self._cast(image, rot, origin, static_world, agents, ground_z, local,
                       [(t.x[i], t.y[i], t.heading[i]) for t in agents], None, rng)
            times = None
        else:
            bounds = sweep_bounds(prof.columns)
            slice_times = 0.5 * (bounds[:-1] + bounds[1:]) / prof.columns * SCAN_PERIOD
            for (c0, c1), tau in zip(zip(bounds[:-1], bounds[1:]), slice_times):
                x, y, h = self.state_at(self.ego, i, tau)
                p = pose_matrix(x, y, prof.mount_height, h)
                self._cast(image, p[:3, :3], p[:3, 3], static_world, agents, ground_z, local,
                           [self.state_at(t, i, tau) for t in agents], (int(c0), int(c1)), rng)
            column_slice = np.searchsorted(bounds, np.arange(prof.columns), side="right") - 1
            times = slice_times[column_slice].astype(np.float32)

        points, semantic, instance, index = self._returns(image, rng)
        boxes, labels, moving = self._boxes(i, instance, agents, ground_z, to_sensor_rot, to_sensor_t)
        scan = Scan(points, semantic, instance, boxes, labels, moving)
        scan.times = None if times is None else times[index % prof.columns]
        return scan

    def _cast(self, image, rot, origin, static_world, agents, ground_z, local, states, window, rng):
        """Ground, static parts and agents (at ``states``: x, y, heading) seen from the sensor pose
        (rot, origin), into the columns ``window`` = (c0, c1) of ``image`` (None: all)."""
        prof = self.profile
        to_sensor_rot, to_sensor_t = rot.T, -rot.T @ origin
        dirs = self.directions if window is None else self.directions[:, window[0]:window[1]]
        world_dirs = dirs.reshape(-1, 3) @ rot.T
        index = None if window is None else (np.arange(prof.beams)[:, None] * prof.columns
                                             + np.arange(window[0], window[1])[None, :]).ravel()
        self.world.cast_ground(image, origin, world_dirs, prof.max_range, index=index)
        static = static_world.transformed(to_sensor_rot, to_sensor_t)
        dynamic = []
        for (x, y, heading), z, parts in zip(states, ground_z, local):
            dynamic.append(parts.transformed(to_sensor_rot @ rot_z(heading),
                                             to_sensor_rot @ np.array([x, y, z]) + to_sensor_t))
        cast_parts(image, PartSet.concat([static] + dynamic), self.directions, self.elevations, prof.max_range, rng,
                   window=window)

    # ------------------------------------------------------------ sensor effects
    def _returns(self, image: RangeImage, rng: np.random.Generator):
        """Turn the z-buffer into returns: weak-target and random dropouts, mixed pixels at depth
        edges, spurious returns, range noise, intensity."""
        prof = self.profile
        n = image.range.size
        t = image.range.astype(np.float64)
        semantic = image.semantic.copy()
        instance = image.instance.copy()
        hit = np.isfinite(t) & (t <= prof.max_range) & (t >= prof.min_range)
        # The vehicle's own body: those rays end on it, inside the blind zone (no return, no dust).
        blocked = prof.blocked_mask().ravel()
        hit &= ~blocked

        # A dark target at grazing incidence is seen only up to a shorter range.
        strength = image.reflectivity * (0.3 + 0.7 * image.cos_incidence)
        reach = prof.max_range * np.clip(np.sqrt(strength / WEAK_RETURN_REFERENCE), 0.1, 1.0)
        p_far = np.clip((t - 0.8 * reach) / (0.2 * reach), 0.0, 1.0)
        no_return = image.no_return if prof.no_return_scale == 1.0 else image.no_return * prof.no_return_scale
        p_drop = np.clip(prof.dropout + no_return + p_far, 0.0, 1.0)
        hit &= rng.random(n) >= p_drop

        # Mixed pixels: a beam straddling a depth edge reports a range in between (left unlabeled).
        grid = np.where(hit, t, np.inf).reshape(prof.beams, prof.columns)
        a, b = grid[:, :-1], grid[:, 1:]
        with np.errstate(invalid="ignore"):
            edge = np.isfinite(a) & np.isfinite(b) & (np.abs(a - b) > np.maximum(1.0, 0.05 * np.minimum(a, b)))
        edge &= rng.random(edge.shape) < MIXED_PIXEL_PROB
        rows, cols = np.nonzero(edge)
        far_cols = np.where(a[rows, cols] > b[rows, cols], cols, cols + 1)
        far = rows * prof.columns + far_cols
        near_t = np.minimum(a[rows, cols], b[rows, cols])
        far_t = np.maximum(a[rows, cols], b[rows, cols])
        t[far] = near_t + rng.uniform(0.1, 0.9, len(far)) * (far_t - near_t)
        semantic[far], instance[far] = UNLABELED, 0

        # Spurious returns on rays that saw nothing (labelled outlier).
        empty = np.flatnonzero(~hit & ~blocked)
        spurious = empty[rng.random(len(empty)) < SPURIOUS_RATE]
        t[spurious] = rng.uniform(prof.min_range, 25.0, len(spurious))
        semantic[spurious], instance[spurious] = OUTLIER, 0
        hit[spurious] = True

        index = np.flatnonzero(hit)
        ranges = t[index] + rng.normal(0.0, prof.range_noise, len(index))
        if prof.surface_texture > 0:
            # Texture along the surface normal moves the range by texture / cos(incidence): far
            # ground, seen at grazing incidence, is noisy (KITTI's ground: 0.9 cm at 10 m, 4 cm at 55 m).
            cos = np.maximum(image.cos_incidence[index], 0.02)
            ranges += rng.normal(0.0, prof.surface_texture, len(index)) / cos
        xyz = self.directions.reshape(-1, 3)[index] * ranges[:, None]
        beam = index // prof.columns
        is_spurious = np.isin(index, spurious)
        response = image.reflectivity[index] * self.beam_gain[beam] * (0.25 + 0.75 * image.cos_incidence[index])
        if prof.remission is None:
            intensity = response * (1.0 - 0.25 * ranges / prof.max_range)
            intensity[is_spurious] = rng.uniform(0.0, 0.05, is_spurious.sum())
            intensity = np.clip(intensity + rng.normal(0.0, 0.02, len(index)), 0.0, 1.0)
        else:
            vehicle = np.isin(semantic[index], (CAR, MOVING_ID[CAR]))
            intensity = prof.remission(response, ranges, vehicle, rng)
            intensity[is_spurious] = 0.0  # dust and rain: the weakest returns
        points = np.column_stack([xyz, intensity]).astype(np.float32)
        return points, semantic[index], instance[index], index

    # ------------------------------------------------------------ ground truth boxes
    def _boxes(self, i, instance, agents, ground_z, to_sensor_rot, to_sensor_t):
        seen = set(np.unique(instance[instance > 0]).tolist())
        ego_yaw = self.ego.heading[i]
        rows, labels, moving = [], [], []

        def add(semantic, x, y, z, yaw, dims, is_moving):
            centre = to_sensor_rot @ np.array([x, y, z + dims[2] / 2]) + to_sensor_t
            rows.append([*centre, *dims, box_io.normalize_half_pi(yaw - ego_yaw)])
            labels.append(_BOX_CLASS[semantic])
            moving.append(is_moving)

        for obj in self.world.static_objects:
            if obj.instance in seen and obj.semantic in _BOX_CLASS:
                add(obj.semantic, obj.x, obj.y, obj.z, obj.yaw, obj.dims, False)
        for track, z in zip(agents, ground_z):
            agent = track.agent
            if agent.instance not in seen:
                continue
            dims = agent.model["shape"].box_dims if "shape" in agent.model else agent.model["box"]
            add(_SEMANTIC_OF_KIND[agent.kind], track.x[i], track.y[i], z, track.heading[i], dims, track.moving(i))
        return np.array(rows, np.float64).reshape(-1, 7), np.array(labels, np.int64), np.array(moving, bool)
