"""Vectorised ray casting of analytic parts (boxes, capped cylinders, ellipsoids) into a range image.

Every solid in the world is a *part*: a shape with a centre, a rotation (columns = the part's axes)
and half extents, plus what a hit on it means (semantic id, instance id, reflectivity, how porous it
is, how often it gives no return). Parts are stored column-wise in a ``PartSet`` so that a whole scene
is transformed and culled with a few array operations.

Culling: rays are organised as ``beams x columns``. For each part the azimuth interval of its oriented
bounding box (from its corners) and its elevation interval (from its height range and horizontal
distance) give a small block of rays; only those are intersected. A z-buffer keeps the nearest hit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

BOX, CYLINDER, ELLIPSOID = 0, 1, 2

_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)


@dataclass
class PartSet:
    kind: np.ndarray  # (P,) int8: BOX, CYLINDER (axis = local z, radius = half[0]), ELLIPSOID
    centre: np.ndarray  # (P, 3)
    rot: np.ndarray  # (P, 3, 3), columns are the part's axes in the parent frame
    half: np.ndarray  # (P, 3) half extents (box), (r, r, half height) (cylinder), radii (ellipsoid)
    semantic: np.ndarray  # (P,) uint16 SemanticKITTI id of a hit
    instance: np.ndarray  # (P,) uint16, 0 for stuff
    reflectivity: np.ndarray  # (P,) float32 in [0, 1]
    porosity: np.ndarray  # (P,) probability that a ray passes through (foliage, fences, spokes)
    no_return: np.ndarray  # (P,) probability that a hit gives no return (glass, black paint)
    facade: np.ndarray  # (P,) bool: box with a grid of windows on its vertical faces

    def __len__(self) -> int:
        return len(self.kind)

    @staticmethod
    def empty() -> "PartSet":
        return PartSet(np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)),
                       np.zeros(0, np.uint16), np.zeros(0, np.uint16), np.zeros(0, np.float32),
                       np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros(0, bool))

    @staticmethod
    def concat(sets: list) -> "PartSet":
        sets = [s for s in sets if len(s)]
        if not sets:
            return PartSet.empty()
        return PartSet(*(np.concatenate([getattr(s, f) for s in sets]) for f in _FIELDS))

    def subset(self, index) -> "PartSet":
        return PartSet(*(getattr(self, f)[index] for f in _FIELDS))

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "PartSet":
        """The parts moved by a rigid transform p -> rotation @ p + translation."""
        return PartSet(self.kind, self.centre @ rotation.T + translation, rotation @ self.rot, self.half,
                       self.semantic, self.instance, self.reflectivity, self.porosity, self.no_return,
                       self.facade)

    def with_identity(self, semantic: int, instance: int) -> "PartSet":
        n = len(self)
        return PartSet(self.kind, self.centre, self.rot, self.half, np.full(n, semantic, np.uint16),
                       np.full(n, instance, np.uint16), self.reflectivity, self.porosity, self.no_return,
                       self.facade)

    def corners(self) -> np.ndarray:
        """(P, 8, 3) corners of each part's oriented bounding box."""
        local = _CORNER_SIGNS[None] * self.half[:, None, :]
        return self.centre[:, None, :] + np.einsum("pij,pkj->pki", self.rot, local)


_FIELDS = ("kind", "centre", "rot", "half", "semantic", "instance", "reflectivity", "porosity", "no_return",
           "facade")


def make_parts(kind, centre, half, semantic=0, instance=0, reflectivity=0.3, porosity=0.0, no_return=0.0,
               facade=False, rot=None) -> PartSet:
    """A PartSet from per-part values (scalars broadcast); rot None = axis-aligned."""
    centre = np.atleast_2d(np.asarray(centre, np.float64))
    n = len(centre)

    def col(value, dtype):
        return np.broadcast_to(np.asarray(value, dtype), (n,)).copy()

    half = np.broadcast_to(np.asarray(half, np.float64), (n, 3)).copy()
    rot = np.tile(np.eye(3), (n, 1, 1)) if rot is None else np.broadcast_to(np.asarray(rot, np.float64),
                                                                             (n, 3, 3)).copy()
    return PartSet(col(kind, np.int8), centre, rot, half, col(semantic, np.uint16), col(instance, np.uint16),
                   col(reflectivity, np.float32), col(porosity, np.float32), col(no_return, np.float32),
                   col(facade, bool))


# ---------------------------------------------------------------- range image (z-buffer)
class RangeImage:
    """Nearest hit of every ray: range, what it hit, and how the surface was seen."""

    def __init__(self, beams: int, columns: int):
        n = beams * columns
        self.beams, self.columns = beams, columns
        self.range = np.full(n, np.inf, np.float32)
        self.semantic = np.zeros(n, np.uint16)
        self.instance = np.zeros(n, np.uint16)
        self.reflectivity = np.zeros(n, np.float32)
        self.cos_incidence = np.ones(n, np.float32)
        self.no_return = np.zeros(n, np.float32)

    def update(self, index, t, semantic, instance, reflectivity, cos_incidence, no_return) -> None:
        """Keep the hits (flat ray index, range, ...) that are nearer than what the rays hold."""
        nearer = t < self.range[index]
        if not nearer.any():
            return
        index = index[nearer]
        self.range[index] = t[nearer]
        for name, value in (("semantic", semantic), ("instance", instance), ("reflectivity", reflectivity),
                            ("cos_incidence", cos_incidence), ("no_return", no_return)):
            target = getattr(self, name)
            target[index] = value[nearer] if np.ndim(value) else value


# ---------------------------------------------------------------- culling
def cull(parts: PartSet, elevations: np.ndarray, columns: int, max_range: float):
    """For each part the block of rays that can hit it.

    Returns (visible part indices, beam_lo, beam_hi, col_lo, col_count); beams are inclusive
    [lo, hi] into ``elevations`` (sorted high to low); columns are col_lo .. col_lo + count - 1 modulo
    ``columns``.
    """
    if not len(parts):
        empty = np.zeros(0, np.int64)
        return empty, empty, empty, empty, empty
    corners = parts.corners()
    centre = parts.centre
    radius = np.linalg.norm(parts.half, axis=1)
    near_enough = np.linalg.norm(centre, axis=1) - radius < max_range

    # Azimuth interval: corner azimuths relative to the centre's. If they span half a turn or more,
    # the sensor is inside the footprint and every column may see the part.
    az_centre = np.arctan2(centre[:, 1], centre[:, 0])
    rel = (np.arctan2(corners[..., 1], corners[..., 0]) - az_centre[:, None] + math.pi) % (2 * math.pi) - math.pi
    lo, hi = rel.min(axis=1), rel.max(axis=1)
    full = (hi - lo) >= math.pi * 0.98
    scale = columns / (2 * math.pi)
    col_lo = np.floor((az_centre + lo + math.pi) * scale - 0.5).astype(np.int64) - 1
    col_hi = np.ceil((az_centre + hi + math.pi) * scale - 0.5).astype(np.int64) + 1
    col_count = np.minimum(col_hi - col_lo + 1, columns)
    col_lo = np.where(full, 0, col_lo % columns)
    col_count = np.where(full, columns, col_count)

    # Elevation interval from the height range and the horizontal distance range of the part.
    rho_c = np.hypot(centre[:, 0], centre[:, 1])
    r_xy = np.max(np.hypot(corners[..., 0] - centre[:, None, 0], corners[..., 1] - centre[:, None, 1]), axis=1)
    rho_lo = np.maximum(rho_c - r_xy, 1e-3)
    rho_hi = rho_c + r_xy
    z_lo, z_hi = corners[..., 2].min(axis=1), corners[..., 2].max(axis=1)
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, rho_lo, rho_hi)) + 1e-3
    el_lo = np.arctan2(z_lo, np.where(z_lo < 0, rho_lo, rho_hi)) - 1e-3
    ascending = elevations[::-1]
    n = len(elevations)
    # Beams (high to low) with el_lo <= elevation <= el_hi.
    beam_lo = n - np.searchsorted(ascending, el_hi, side="right")
    beam_hi = n - 1 - np.searchsorted(ascending, el_lo, side="left")
    visible = near_enough & (beam_lo <= beam_hi)
    idx = np.flatnonzero(visible)
    return idx, beam_lo[idx], beam_hi[idx], col_lo[idx], col_count[idx]


# ---------------------------------------------------------------- intersections (part frame)
def _safe(d):
    return np.where(np.abs(d) < 1e-12, 1e-12, d)


def intersect_box(o, d, half):
    """Slab test. Returns (t, cos_incidence, face_axis); t = inf for misses."""
    inv = 1.0 / _safe(d)
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    near_axes = np.minimum(t1, t2)
    t_near = near_axes.max(axis=1)
    t_far = np.maximum(t1, t2).min(axis=1)
    axis = near_axes.argmax(axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    cos = np.abs(d[np.arange(len(d)), axis])
    return np.where(hit, t_near, np.inf), cos, axis


def intersect_cylinder(o, d, radius, half_height):
    """Capped cylinder along the local z axis."""
    with np.errstate(invalid="ignore", over="ignore"):
        return _intersect_cylinder(o, d, radius, half_height)


def _intersect_cylinder(o, d, radius, half_height):
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2.0 * (o[0] * d[:, 0] + o[1] * d[:, 1])
    c = o[0] ** 2 + o[1] ** 2 - radius ** 2
    disc = b * b - 4.0 * a * c
    ok = (disc >= 0) & (a > 1e-12)
    t_side = np.where(ok, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * np.maximum(a, 1e-12)), np.inf)
    z_side = o[2] + t_side * d[:, 2]
    t_side = np.where((t_side > 0) & (np.abs(z_side) <= half_height), t_side, np.inf)
    t = t_side
    cos = np.abs((o[0] + t_side * d[:, 0]) * d[:, 0] + (o[1] + t_side * d[:, 1]) * d[:, 1]) / radius
    if abs(o[2]) > half_height:  # the cap facing the sensor
        cap_z = math.copysign(half_height, o[2])
        t_cap = (cap_z - o[2]) / _safe(d[:, 2])
        x, y = o[0] + t_cap * d[:, 0], o[1] + t_cap * d[:, 1]
        t_cap = np.where((t_cap > 0) & (x * x + y * y <= radius ** 2), t_cap, np.inf)
        use_cap = t_cap < t
        t = np.where(use_cap, t_cap, t)
        cos = np.where(use_cap, np.abs(d[:, 2]), cos)
    return t, np.clip(np.nan_to_num(cos, nan=1.0), 0.0, 1.0)


def intersect_ellipsoid(o, d, radii):
    """Returns (t_entry, t_exit, cos_incidence)."""
    os_, ds = o / radii, d / radii
    a = np.einsum("ij,ij->i", ds, ds)
    b = 2.0 * ds @ os_
    c = os_ @ os_ - 1.0
    disc = b * b - 4.0 * a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    t0 = (-b - root) / (2.0 * a)
    t1 = (-b + root) / (2.0 * a)
    hit = (disc >= 0) & (t0 > 0)
    normal = (os_[None, :] + t0[:, None] * ds) / radii
    cos = np.abs(np.einsum("ij,ij->i", d, normal)) / np.maximum(np.linalg.norm(normal, axis=1), 1e-12)
    return np.where(hit, t0, np.inf), t1, np.clip(cos, 0.0, 1.0)


# Facade window grid (metres): bays along the facade and storeys up it; glass gives few returns.
WINDOW_BAY, WINDOW_WIDTH = 3.1, 1.5
STOREY, WINDOW_SILL, WINDOW_HEIGHT = 3.2, 0.9, 1.5
WINDOW_NO_RETURN = 0.65


def _window_mask(o, d, t, axis, half):
    """Rays whose hit on a facade box falls on a window (on the vertical faces only)."""
    p = o[None, :] + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    along = np.where(axis == 0, p[:, 1] + half[1], p[:, 0] + half[0])
    extent = np.where(axis == 0, 2 * half[1], 2 * half[0])
    up = p[:, 2] + half[2]
    in_bay = (along % WINDOW_BAY) < WINDOW_WIDTH
    in_storey = ((up - WINDOW_SILL) % STOREY) < WINDOW_HEIGHT
    away_from_edges = (along > 0.6) & (along < extent - 0.6) & (up > WINDOW_SILL) & (up < 2 * half[2] - 0.8)
    return (axis < 2) & in_bay & in_storey & away_from_edges


def cast_parts(image: RangeImage, parts: PartSet, directions: np.ndarray, elevations: np.ndarray,
               max_range: float, rng: np.random.Generator, window: tuple | None = None) -> None:
    """Intersect every visible part with its block of rays and z-buffer the hits into ``image``.

    ``directions``: (beams, columns, 3) unit rays in the frame of ``parts`` (origin at the sensor).
    ``window`` = (c0, c1): only the columns c0 .. c1 - 1 (a slice of a sweep); None: all.
    Random draws (porosity, foliage depth) come from ``rng`` in part order, so a scan is reproducible.
    """
    beams, columns = directions.shape[:2]
    visible, beam_lo, beam_hi, col_lo, col_count = cull(parts, elevations, columns, max_range)
    if window is not None:
        w0, w1 = window
        meets = ((w0 - col_lo) % columns < col_count) | ((col_lo - w0) % columns < w1 - w0)
        visible, beam_lo, beam_hi, col_lo, col_count = (a[meets] for a in (visible, beam_lo, beam_hi, col_lo,
                                                                           col_count))
    for p, b0, b1, c0, nc in zip(visible, beam_lo, beam_hi, col_lo, col_count):
        cols = np.arange(c0, c0 + nc) % columns
        if window is not None:
            cols = cols[(cols >= w0) & (cols < w1)]
        rows = np.arange(b0, b1 + 1)
        index = (rows[:, None] * columns + cols[None, :]).ravel()
        rot = parts.rot[p]
        d = directions[b0:b1 + 1][:, cols].reshape(-1, 3) @ rot  # rays in the part frame
        o = -parts.centre[p] @ rot
        half = parts.half[p]
        kind = parts.kind[p]
        no_return = parts.no_return[p]
        if kind == BOX:
            t, cos, axis = intersect_box(o, d, half)
            if parts.facade[p]:
                no_return = np.where(_window_mask(o, d, t, axis, half), WINDOW_NO_RETURN, no_return)
        elif kind == CYLINDER:
            t, cos = intersect_cylinder(o, d, half[0], half[2])
        else:
            t, t_exit, cos = intersect_ellipsoid(o, d, half)
            if parts.porosity[p] > 0:
                # Foliage: returns come from anywhere in the outer third of the crown.
                depth = rng.random(len(t)) * 0.35 * np.maximum(t_exit - t, 0.0)
                t = np.where(np.isfinite(t), t + depth, t)
        hit = np.isfinite(t)
        if not hit.any():
            continue
        if parts.porosity[p] > 0:
            hit &= rng.random(len(t)) >= parts.porosity[p]
        if np.ndim(no_return):
            no_return = no_return[hit]
        image.update(index[hit], t[hit].astype(np.float32), parts.semantic[p], parts.instance[p],
                     parts.reflectivity[p], cos[hit].astype(np.float32), no_return)
