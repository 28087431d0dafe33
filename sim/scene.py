"""Scene description: plain data that the PyBullet world, the navigation
lattice and the statistics all read, so they agree on the same geometry.

Frames: world x/y horizontal, z up, metres. An object's local frame has x
along its width, y along its depth with -y its back (the side against a
wall), z up from its base; ``yaw_rad`` rotates local into world about +z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Part:
    """One primitive of an object. ``shape`` is box, cylinder or sphere; the
    collision geometry is always the part's box (``half_m``), so PyBullet's
    contacts and the analytic lattice see the same solid."""

    center_m: tuple[float, float, float]
    half_m: tuple[float, float, float]
    shape: str = "box"
    color: tuple[float, float, float] | None = None  # None: the object's colour


@dataclass(frozen=True)
class SceneObject:
    instance_id: int
    class_name: str
    position_m: tuple[float, float, float]  # base centre (bottom of the object)
    yaw_rad: float
    size_m: tuple[float, float, float]  # W x H x D
    color: tuple[float, float, float]
    texture: str
    parts: tuple[Part, ...]
    parent_id: int = -1
    room: int = 0

    @property
    def center_m(self) -> tuple[float, float, float]:
        x, y, z = self.position_m
        return (x, y, z + self.size_m[1] / 2.0)

    @property
    def aim_point_m(self) -> np.ndarray:
        """Centre of the largest part: a point inside the solid, for line-of-sight tests."""
        boxes = self.world_boxes()
        return max(boxes, key=lambda b: float(np.prod(b[1])))[0]

    def world_boxes(self) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """(centre, half extents, yaw) of every collision box in world coordinates."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        out = []
        for p in self.parts:
            lx, ly, lz = p.center_m
            wc = np.array([self.position_m[0] + c * lx - s * ly, self.position_m[1] + s * lx + c * ly, self.position_m[2] + lz])
            out.append((wc, np.array(p.half_m), self.yaw_rad))
        return out

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for wc, h, yaw in self.world_boxes():
            ext = box_extent_xy(h, yaw)
            e = np.array([ext[0], ext[1], h[2]])
            lo = np.minimum(lo, wc - e)
            hi = np.maximum(hi, wc + e)
        return lo, hi


def box_extent_xy(half: np.ndarray | tuple[float, ...], yaw: float) -> tuple[float, float]:
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    return (c * half[0] + s * half[1], s * half[0] + c * half[1])


@dataclass(frozen=True)
class StructureBox:
    """Walls, floors, ceilings, door lintels: axis-aligned boxes, class -1."""

    center_m: tuple[float, float, float]
    half_m: tuple[float, float, float]
    color: tuple[float, float, float]
    kind: str  # wall, floor, ceiling
    texture: str = ""


@dataclass(frozen=True)
class Door:
    center_m: tuple[float, float]
    axis: str  # "x": the wall runs along x; "y": along y
    width_m: float
    rooms: tuple[int, int]


@dataclass(frozen=True)
class Lighting:
    """TinyRenderer light: direction towards the light, colour, coefficients."""

    direction: tuple[float, float, float]
    color: tuple[float, float, float]
    ambient: float
    diffuse: float
    specular: float = 0.05

    @property
    def dim(self) -> bool:
        return self.ambient + self.diffuse < 0.6


@dataclass(frozen=True)
class RoomInfo:
    index: int
    room_type: str
    rects: tuple[tuple[float, float, float, float], ...]  # (xmin, ymin, xmax, ymax)

    @property
    def area_m2(self) -> float:
        return sum((r[2] - r[0]) * (r[3] - r[1]) for r in self.rects)


@dataclass(frozen=True)
class SceneSpec:
    scene_id: str
    kind: str  # "room" (iTHOR-style) or "house" (ProcTHOR-style)
    rooms: tuple[RoomInfo, ...]
    ceiling_m: float
    objects: tuple[SceneObject, ...]
    structure: tuple[StructureBox, ...]
    doors: tuple[Door, ...] = ()
    lighting: Lighting = field(default_factory=lambda: Lighting((0.3, 0.2, 1.0), (1.0, 1.0, 1.0), 0.6, 0.4))

    @property
    def headroom_m(self) -> float:
        """The lowest underside of structure over the floor: a door's lintel (2.1 m in sim.houses), else the ceiling."""
        bottoms = [b.center_m[2] - b.half_m[2] for b in self.structure if b.kind != "floor"]
        return min([z for z in bottoms if 0.05 < z < self.ceiling_m], default=self.ceiling_m)

    @property
    def floor_rects(self) -> tuple[tuple[float, float, float, float], ...]:
        return tuple(r for room in self.rooms for r in room.rects)

    @property
    def bounds_xy(self) -> tuple[float, float, float, float]:
        rs = np.array(self.floor_rects)
        return (float(rs[:, 0].min()), float(rs[:, 1].min()), float(rs[:, 2].max()), float(rs[:, 3].max()))

    @property
    def floor_area_m2(self) -> float:
        return sum(r.area_m2 for r in self.rooms)

    def instances_of(self, class_name: str) -> list[SceneObject]:
        return [o for o in self.objects if o.class_name == class_name]

    def target_classes(self) -> list[str]:
        from .catalog import TARGETS

        return sorted({o.class_name for o in self.objects if o.class_name in TARGETS})

    def signature(self) -> tuple:
        """Hashable summary used to test that generated scenes are distinct/identical."""
        return (
            tuple(np.round(self.floor_rects, 3).ravel()),
            tuple((o.class_name, *np.round(o.position_m, 3), round(o.yaw_rad, 3)) for o in self.objects),
        )
