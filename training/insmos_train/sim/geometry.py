"""Planar geometry of the simulated world: paths made of straight and circular pieces, rotations.

Roads, lanes, sidewalks and the routes of every moving agent are ``Path``s. A path is analytic, so
the projection of a hundred thousand ground hits onto a road (arc length ``s`` and signed lateral
offset ``lat``, positive to the left) costs a few vectorised operations per piece.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(a):
    """Angle(s) in [-pi, pi)."""
    return (np.asarray(a) + math.pi) % TWO_PI - math.pi


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(pitch: float) -> np.ndarray:
    """Rotation about y; positive pitch turns +z towards +x."""
    c, s = math.cos(pitch), math.sin(pitch)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(roll: float) -> np.ndarray:
    c, s = math.cos(roll), math.sin(roll)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def pose_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rot_z(yaw)
    m[:3, 3] = (x, y, z)
    return m


@dataclass(frozen=True)
class Piece:
    """One piece of a path: straight (curvature 0) or a circular arc (curvature = +-1/radius, + = left)."""

    x0: float
    y0: float
    heading0: float
    length: float
    curvature: float = 0.0

    def end(self) -> tuple:
        x, y, h = self.pose_at(np.array([self.length]))
        return float(x[0]), float(y[0]), float(h[0])

    def pose_at(self, s: np.ndarray):
        """(x, y, heading) at arc lengths s in [0, length] from the piece start."""
        s = np.asarray(s, np.float64)
        k = self.curvature
        h = self.heading0 + k * s
        if abs(k) < 1e-12:
            return self.x0 + s * math.cos(self.heading0), self.y0 + s * math.sin(self.heading0), h
        return (self.x0 + (np.sin(h) - math.sin(self.heading0)) / k,
                self.y0 - (np.cos(h) - math.cos(self.heading0)) / k, h)

    def project(self, x: np.ndarray, y: np.ndarray):
        """(s_local, lat, inside): arc length along the piece, signed lateral offset, whether the
        foot point lies within the piece (points beyond its ends are not "beside" it)."""
        k = self.curvature
        if abs(k) < 1e-12:
            c, s = math.cos(self.heading0), math.sin(self.heading0)
            dx, dy = x - self.x0, y - self.y0
            along = dx * c + dy * s
            lat = -dx * s + dy * c
            return along, lat, (along >= 0) & (along <= self.length)
        radius = 1.0 / abs(k)
        side = math.copysign(1.0, k)  # +1: centre on the left
        cx = self.x0 - side * radius * math.sin(self.heading0)
        cy = self.y0 + side * radius * math.cos(self.heading0)
        phi0 = math.atan2(self.y0 - cy, self.x0 - cx)
        dx, dy = x - cx, y - cy
        dist = np.hypot(dx, dy)
        swept = (side * (np.arctan2(dy, dx) - phi0)) % TWO_PI
        along = swept * radius
        # Points past the end sweep close to 2 pi: count them as before the start when nearer to it.
        past = along > self.length
        nearer_start = (TWO_PI * radius - along) < (along - self.length)
        along = np.where(past & nearer_start, along - TWO_PI * radius, along)
        lat = side * (radius - dist)
        return along, lat, (along >= 0) & (along <= self.length)


class Path:
    """A G1-continuous chain of pieces. ``pose_at(s, lat)`` and ``project(x, y)`` are vectorised."""

    def __init__(self, x0: float, y0: float, heading0: float, pieces: list):
        """pieces: (length, curvature) pairs; curvature 0 = straight, +1/R = left turn, -1/R = right."""
        self.pieces = []
        x, y, h = x0, y0, heading0
        for length, curvature in pieces:
            piece = Piece(x, y, h, float(length), float(curvature))
            self.pieces.append(piece)
            x, y, h = piece.end()
        self.starts = np.cumsum([0.0] + [p.length for p in self.pieces])
        self.length = float(self.starts[-1])

    @classmethod
    def straight(cls, x0, y0, heading, length) -> "Path":
        return cls(x0, y0, heading, [(length, 0.0)])

    def reversed(self) -> "Path":
        x, y, h = self.pieces[-1].end()
        return Path(x, y, h + math.pi, [(p.length, -p.curvature) for p in reversed(self.pieces)])

    def pose_at(self, s, lat=0.0):
        """(x, y, heading) at arc length s (clamped to the path) and lateral offset lat (left +)."""
        s = np.clip(np.asarray(s, np.float64), 0.0, self.length)
        lat = np.broadcast_to(np.asarray(lat, np.float64), s.shape)
        index = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, len(self.pieces) - 1)
        x = np.empty(s.shape)
        y = np.empty(s.shape)
        h = np.empty(s.shape)
        for i, piece in enumerate(self.pieces):
            mask = index == i
            if mask.any():
                x[mask], y[mask], h[mask] = piece.pose_at(s[mask] - self.starts[i])
        return x - lat * np.sin(h), y + lat * np.cos(h), h

    def curvature_at(self, s) -> np.ndarray:
        s = np.clip(np.asarray(s, np.float64), 0.0, self.length)
        index = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, len(self.pieces) - 1)
        return np.array([p.curvature for p in self.pieces])[index]

    def project(self, x, y):
        """(s, lat, dist): arc length of the foot point, signed lateral offset, and the distance to the
        path (|lat| beside it, the distance to the nearer end beyond its ends)."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        best_s = np.zeros(x.shape)
        best_lat = np.zeros(x.shape)
        best_dist = np.full(x.shape, np.inf)
        for i, piece in enumerate(self.pieces):
            along, lat, inside = piece.project(x, y)
            dist = np.where(inside, np.abs(lat), np.inf)
            better = dist < best_dist
            best_s = np.where(better, along + self.starts[i], best_s)
            best_lat = np.where(better, lat, best_lat)
            best_dist = np.where(better, dist, best_dist)
        # Beyond both ends: measure from the nearer end point (and keep s outside [0, length]).
        outside = ~np.isfinite(best_dist)
        if outside.any():
            for end_s in (0.0, self.length):
                ex, ey, eh = self.pose_at(np.array([end_s]))
                dx, dy = x[outside] - ex[0], y[outside] - ey[0]
                dist = np.hypot(dx, dy)
                along = dx * math.cos(eh[0]) + dy * math.sin(eh[0])
                lat = -dx * math.sin(eh[0]) + dy * math.cos(eh[0])
                better = dist < best_dist[outside]
                idx = np.flatnonzero(outside)[better]
                best_dist[idx] = dist[better]
                best_s[idx] = end_s + along[better]
                best_lat[idx] = lat[better]
        return best_s, best_lat, best_dist

    def bounds(self, margin: float = 0.0) -> tuple:
        """Axis-aligned (xmin, ymin, xmax, ymax) of the path, grown by margin."""
        s = np.linspace(0.0, self.length, max(2, int(self.length / 5.0) + 2))
        x, y, _ = self.pose_at(s)
        return x.min() - margin, y.min() - margin, x.max() + margin, y.max() + margin


def rects_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two rectangles given as (4, 2) corner arrays (any winding)."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def rect_corners(cx: float, cy: float, yaw: float, length: float, width: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * (length / 2, width / 2)
    return np.array([cx, cy]) + local @ np.array([[c, s], [-s, c]])
