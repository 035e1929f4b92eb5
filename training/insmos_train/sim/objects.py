"""Shapes of the things in the simulated world, made of analytic parts in their own frame.

Object frame: origin on the ground under the object's centre, x forward, y left, z up. Models return
a ``PartSet`` (identity filled in later) and, for traffic participants, the size of their
ground-truth box, which contains every part in every pose of their animation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import rot_x, rot_y, rot_z
from .raycast import BOX, CYLINDER, ELLIPSOID, PartSet, make_parts
from .world import BUILDING, FENCE, POLE, TRAFFIC_SIGN, TRUNK, VEGETATION

_WHEEL_AXIS = rot_x(math.pi / 2)  # a cylinder's z axis turned onto the lateral (y) axis
# Ground-truth boxes are as loose as annotated ones: this much beyond the object on each side and on
# top (never below the ground), so that range noise does not push an object's points out of its box.
BOX_MARGIN = 0.1


def _box_dims(length: float, width: float, height: float) -> tuple:
    return (length + 2 * BOX_MARGIN, width + 2 * BOX_MARGIN, height + BOX_MARGIN)


def _limb(start, end, thickness, width=None) -> tuple:
    """A box from ``start`` to ``end`` (points in the x-z plane of the object, y given): centre,
    half extents and rotation (its local z along the limb)."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    v = end - start
    length = float(np.linalg.norm(v))
    pitch = math.atan2(v[0], v[2])  # rot_y(pitch) turns +z onto v (v has no y component)
    return (start + end) / 2, (thickness / 2, (width or thickness) / 2, length / 2), rot_y(pitch)


def _assemble(pieces: list) -> PartSet:
    """pieces: (kind, centre, half, rot or None, reflectivity, porosity, no_return), built in one go."""
    n = len(pieces)
    kind, centre, half, rot, refl, porosity, no_return = zip(*pieces)
    rot = np.stack([np.eye(3) if r is None else r for r in rot])
    return PartSet(np.array(kind, np.int8), np.array(centre, np.float64), rot, np.array(half, np.float64),
                   np.zeros(n, np.uint16), np.zeros(n, np.uint16), np.array(refl, np.float32),
                   np.array(porosity, np.float32), np.array(no_return, np.float32), np.zeros(n, bool))


# ---------------------------------------------------------------- vehicles
@dataclass(frozen=True)
class CarShape:
    length: float
    width: float
    height: float
    body_top: float  # height of the bonnet/boot line
    cabin_front: float  # cabin x extent as fractions of the length (rear end = -0.5)
    cabin_rear: float
    wheel_radius: float
    paint: float  # reflectivity of the paint

    @property
    def box_dims(self) -> tuple:
        return _box_dims(self.length + 0.03, self.width, self.height)  # plates stick out 1.5 cm


def random_car_shape(rng: np.random.Generator) -> CarShape:
    """A sedan, hatchback, estate or van/SUV of plausible proportions and a random paint."""
    kind = rng.choice(["sedan", "hatchback", "estate", "van"], p=[0.4, 0.25, 0.2, 0.15])
    # Paint: dark cars reflect little, white and silver ones a lot.
    paint = float(np.clip(rng.choice([0.1, 0.3, 0.55, 0.8], p=[0.25, 0.3, 0.25, 0.2]) + rng.normal(0, 0.05),
                          0.05, 0.95))
    if kind == "van":
        length, width, height = rng.uniform(4.4, 5.2), rng.uniform(1.85, 2.0), rng.uniform(1.75, 2.0)
        return CarShape(length, width, height, 1.05, 0.30, -0.48, 0.35, paint)
    length = {"sedan": rng.uniform(4.3, 4.9), "hatchback": rng.uniform(3.7, 4.3), "estate": rng.uniform(4.5, 4.9)}[kind]
    width, height = rng.uniform(1.7, 1.88), rng.uniform(1.42, 1.55)
    rear = {"sedan": -0.33, "hatchback": -0.47, "estate": -0.47}[kind]
    return CarShape(length, width, height, rng.uniform(0.85, 0.95), 0.15, rear, rng.uniform(0.30, 0.34), paint)


def car_parts(shape: CarShape) -> PartSet:
    """Body, glass cabin, four wheels and two licence plates."""
    l, w, h = shape.length, shape.width, shape.height
    clearance = 0.25
    dark_paint_loss = 0.3 if shape.paint < 0.15 else 0.02
    body_h = shape.body_top - clearance
    cabin_len = (shape.cabin_front - shape.cabin_rear) * l
    cabin_x = (shape.cabin_front + shape.cabin_rear) / 2 * l
    pieces = [
        (BOX, (0.0, 0.0, clearance + body_h / 2), (l / 2, w / 2, body_h / 2), None, shape.paint, 0.0,
         dark_paint_loss),
        # The cabin is mostly glass: dim, and often no return at all.
        (BOX, (cabin_x, 0.0, (shape.body_top + h) / 2), (cabin_len / 2, w / 2 - 0.07, (h - shape.body_top) / 2),
         None, 0.12, 0.0, 0.35),
    ]
    r = shape.wheel_radius
    for sx in (-1, 1):
        for sy in (-1, 1):
            pieces.append((CYLINDER, (sx * (l / 2 - 0.8), sy * (w / 2 - 0.11), r), (r, r, 0.11), _WHEEL_AXIS,
                           0.06, 0.0, 0.1))
    for sx in (-1, 1):  # retro-reflective plates light up in intensity
        pieces.append((BOX, (sx * (l / 2 + 0.005), 0.0, 0.5), (0.01, 0.26, 0.06), None, 0.95, 0.0, 0.0))
    return _assemble(pieces)


# ---------------------------------------------------------------- people
def person_parts(height: float, phase: float, stride: float) -> PartSet:
    """A person walking (``stride`` = leg swing amplitude in radians, 0 standing) at gait ``phase``."""
    k = height / 1.75
    hip_z, leg_len = 0.92 * k, 0.9 * k
    swing = stride * math.sin(phase)
    pieces = []
    for side, sign in ((0.1, 1), (-0.1, -1)):
        angle = sign * swing
        foot = (leg_len * math.sin(angle), side * k, hip_z - leg_len * math.cos(angle))
        centre, half, rot = _limb((0, side * k, hip_z), foot, 0.14 * k, 0.15 * k)
        pieces.append((BOX, centre, half, rot, 0.25, 0.0, 0.0))
    shoulder_z = 1.42 * k
    pieces.append((BOX, (0.0, 0.0, (hip_z + shoulder_z) / 2), (0.12 * k, 0.19 * k, (shoulder_z - hip_z) / 2 + 0.03),
                   None, 0.3, 0.0, 0.0))
    for side, sign in ((0.25, -1), (-0.25, 1)):
        angle = sign * 0.6 * swing
        hand = (0.62 * k * math.sin(angle), side * k, shoulder_z - 0.62 * k * math.cos(angle))
        centre, half, rot = _limb((0, side * k, shoulder_z), hand, 0.08 * k)
        pieces.append((BOX, centre, half, rot, 0.3, 0.0, 0.0))
    pieces.append((ELLIPSOID, (0.02, 0.0, height - 0.12 * k), (0.1 * k, 0.085 * k, 0.12 * k), None, 0.35, 0.0, 0.0))
    return _assemble(pieces)


def person_box_dims(height: float, stride: float) -> tuple:
    k = height / 1.75
    reach = 0.9 * k * math.sin(max(stride, 0.15)) + 0.1 * k
    return _box_dims(2 * reach, 0.6 * k, height)


# ---------------------------------------------------------------- bicycles and cyclists
WHEEL_R = 0.34
WHEELBASE = 1.05


def bicycle_parts() -> PartSet:
    """Two spoked wheels (mostly see-through), the frame, saddle and handlebar."""
    hub_z = WHEEL_R
    pieces = [
        (CYLINDER, (sx * WHEELBASE / 2, 0.0, hub_z), (WHEEL_R, WHEEL_R, 0.02), _WHEEL_AXIS, 0.2, 0.6, 0.0)
        for sx in (-1, 1)
    ]
    rear_hub, front_hub = (-WHEELBASE / 2, 0.0, hub_z), (WHEELBASE / 2, 0.0, hub_z)
    crank, seat, head = (0.0, 0.0, 0.3), (-0.18, 0.0, 0.88), (0.38, 0.0, 0.92)
    for a, b in ((crank, seat), (seat, head), (crank, head), (rear_hub, crank), (rear_hub, seat), (front_hub, head)):
        centre, half, rot = _limb(a, b, 0.04)
        pieces.append((BOX, centre, half, rot, 0.45, 0.0, 0.0))
    pieces.append((BOX, (head[0], 0.0, 1.0), (0.03, 0.28, 0.02), None, 0.3, 0.0, 0.0))
    pieces.append((BOX, (seat[0], 0.0, 0.93), (0.13, 0.07, 0.03), None, 0.15, 0.0, 0.0))
    return _assemble(pieces)


BICYCLE_DIMS = _box_dims(WHEELBASE + 2 * WHEEL_R, 0.6, 1.05)
CYCLIST_DIMS = _box_dims(WHEELBASE + 2 * WHEEL_R, 0.7, 1.78)


def cyclist_parts(phase: float) -> PartSet:
    """A bicycle with a rider pedalling at crank angle ``phase``."""
    seat = np.array([-0.18, 0.0, 0.98])
    shoulder_z, shoulder_x = 1.45, 0.12
    pieces = []
    # Torso leaning forward from the saddle to the shoulders; head above; arms to the handlebar.
    centre, half, rot = _limb(seat, (shoulder_x, 0.0, shoulder_z), 0.24, 0.38)
    pieces.append((BOX, centre, half, rot, 0.3, 0.0, 0.0))
    pieces.append((ELLIPSOID, (shoulder_x + 0.07, 0.0, shoulder_z + 0.2), (0.1, 0.085, 0.12), None, 0.35, 0.0, 0.0))
    for side in (0.2, -0.2):
        centre, half, rot = _limb((shoulder_x, side, shoulder_z - 0.05), (0.38, side, 1.0), 0.08)
        pieces.append((BOX, centre, half, rot, 0.3, 0.0, 0.0))
    # Legs from the hips to the pedals, which circle the crank half a turn apart.
    for side, offset in ((0.1, 0.0), (-0.1, math.pi)):
        a = phase + offset
        pedal = (0.17 * math.cos(a), side, 0.3 + 0.17 * math.sin(a))
        centre, half, rot = _limb((seat[0], side, seat[2] - 0.05), pedal, 0.13)
        pieces.append((BOX, centre, half, rot, 0.25, 0.0, 0.0))
    return PartSet.concat([bicycle_parts(), _assemble(pieces)])


# ---------------------------------------------------------------- street furniture and buildings
def tree_parts(rng: np.random.Generator, x: float, y: float, z: float, min_trunk: float = 1.8) -> PartSet:
    trunk_h = rng.uniform(min_trunk, max(min_trunk, 3.2) + 0.4)
    trunk_r = rng.uniform(0.1, 0.22)
    crown_r = rng.uniform(1.6, 3.2)
    crown_h = crown_r * rng.uniform(0.8, 1.3)
    trunk = make_parts(CYLINDER, (x, y, z + (trunk_h + 0.8) / 2), (trunk_r, trunk_r, (trunk_h + 0.8) / 2),
                       semantic=TRUNK, reflectivity=rng.uniform(0.25, 0.4))
    crown = make_parts(ELLIPSOID, (x, y, z + trunk_h + crown_h * 0.85), (crown_r, crown_r, crown_h),
                       semantic=VEGETATION, reflectivity=rng.uniform(0.4, 0.55), porosity=0.25)
    return PartSet.concat([trunk, crown])


def bush_parts(rng: np.random.Generator, x: float, y: float, z: float) -> PartSet:
    r = rng.uniform(0.5, 1.2)
    return make_parts(ELLIPSOID, (x, y, z + r * 0.7), (r, r * rng.uniform(0.8, 1.2), r * 0.8), semantic=VEGETATION,
                      reflectivity=rng.uniform(0.4, 0.55), porosity=0.15)


def hedge_parts(x, y, z, yaw, length, height=1.2, depth=0.8) -> PartSet:
    return make_parts(BOX, (x, y, z + height / 2), (length / 2, depth / 2, height / 2), semantic=VEGETATION,
                      reflectivity=0.45, porosity=0.2, rot=rot_z(yaw)[None])


def street_light_parts(x, y, z, yaw_to_road, height=7.0) -> PartSet:
    """A pole with an arm and a lamp head reaching over the road (direction ``yaw_to_road``)."""
    r = rot_z(yaw_to_road)
    arm = np.array([x, y, z]) + r @ np.array([0.9, 0.0, height - 0.1])
    lamp = np.array([x, y, z]) + r @ np.array([1.7, 0.0, height - 0.25])
    return PartSet.concat([
        make_parts(CYLINDER, (x, y, z + height / 2), (0.1, 0.1, height / 2), semantic=POLE, reflectivity=0.4),
        make_parts(BOX, arm, (0.9, 0.05, 0.05), semantic=POLE, reflectivity=0.4, rot=r[None]),
        make_parts(BOX, lamp, (0.3, 0.15, 0.08), semantic=POLE, reflectivity=0.5, rot=r[None]),
    ])


def sign_parts(x, y, z, facing_yaw, rng: np.random.Generator) -> PartSet:
    """A thin post with a retro-reflective plate facing the traffic."""
    height = rng.uniform(2.2, 2.8)
    size = rng.uniform(0.55, 0.8)
    r = rot_z(facing_yaw)
    return PartSet.concat([
        make_parts(CYLINDER, (x, y, z + height / 2), (0.04, 0.04, height / 2), semantic=POLE, reflectivity=0.4),
        make_parts(BOX, (x, y, z + height + size / 2 - 0.05), (0.02, size / 2, size / 2), semantic=TRAFFIC_SIGN,
                   reflectivity=0.95, rot=r[None]),
    ])


def traffic_light_parts(x, y, z, facing_yaw) -> PartSet:
    r = rot_z(facing_yaw)
    return PartSet.concat([
        make_parts(CYLINDER, (x, y, z + 1.7), (0.08, 0.08, 1.7), semantic=POLE, reflectivity=0.4),
        make_parts(BOX, (x, y, z + 3.85), (0.15, 0.18, 0.45), semantic=TRAFFIC_SIGN, reflectivity=0.6, rot=r[None]),
    ])


def building_parts(rng, cx, cy, z, yaw, length, depth, height) -> PartSet:
    return make_parts(BOX, (cx, cy, z + height / 2 - 0.2), (length / 2, depth / 2, height / 2 + 0.2),
                      semantic=BUILDING, reflectivity=rng.uniform(0.25, 0.6), facade=True, rot=rot_z(yaw)[None])


def fence_parts(cx, cy, z, yaw, length, height=1.4) -> PartSet:
    """A mesh fence: thin, and most rays pass through it."""
    return make_parts(BOX, (cx, cy, z + height / 2), (length / 2, 0.03, height / 2), semantic=FENCE,
                      reflectivity=0.35, porosity=0.45, rot=rot_z(yaw)[None])


def guardrail_parts(cx, cy, z, yaw, length) -> PartSet:
    """A steel crash barrier: a rail on posts."""
    r = rot_z(yaw)[None]
    return PartSet.concat([
        make_parts(BOX, (cx, cy, z + 0.62), (length / 2, 0.05, 0.17), semantic=FENCE, reflectivity=0.55, rot=r),
        make_parts(BOX, (cx, cy, z + 0.22), (length / 2, 0.04, 0.22), semantic=FENCE, reflectivity=0.4,
                   porosity=0.85, rot=r),
    ])
