"""Furnishing: turns a room outline into a cluttered, iTHOR-like room.

Shared by the single rooms (sim.rooms) and the multi-room houses
(sim.houses). Every draw comes from the numpy Generator passed in, so a
scene id always gives the same scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import catalog
from .catalog import ObjectClass
from .scene import Lighting, Part, SceneObject, box_extent_xy

WALL_T_M = 0.10  # wall thickness; walls are centred on room edges
CLEARANCE_M = 0.08  # gap kept between objects
DOOR_KEEP_M = 1.0  # floor kept clear in front of doors


def make_parts(look: str, size: tuple[float, float, float]) -> tuple[Part, ...]:
    """Primitives of a look preset, base at z=0, back towards -y."""
    w, h, d = size
    hw, hd = w / 2, d / 2
    if look == "cylinder":
        return (Part((0, 0, h / 2), (hw, hd, h / 2), "cylinder"),)
    if look == "sphere":
        return (Part((0, 0, h / 2), (hw, hd, h / 2), "sphere"),)
    if look == "table":
        t, leg = 0.05, 0.03
        parts = [Part((0, 0, h - t / 2), (hw, hd, t / 2))]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(Part((sx * (hw - leg), sy * (hd - leg), (h - t) / 2), (leg, leg, (h - t) / 2)))
        return tuple(parts)
    if look == "chair":
        seat = 0.45
        back = 0.08
        return (
            Part((0, 0, seat / 2), (hw, hd, seat / 2)),
            Part((0, -hd + back / 2, (seat + h) / 2), (hw, back / 2, (h - seat) / 2)),
        )
    if look == "sofa":
        seat, back, arm = 0.45, 0.22, 0.15
        return (
            Part((0, back / 2, seat / 2), (hw - arm, hd - back / 2, seat / 2)),
            Part((0, -hd + back / 2, h / 2), (hw, back / 2, h / 2)),
            Part((-hw + arm / 2, back / 2, 0.31), (arm / 2, hd - back / 2, 0.31)),
            Part((hw - arm / 2, back / 2, 0.31), (arm / 2, hd - back / 2, 0.31)),
        )
    if look == "bed":
        head = 1.0
        return (
            Part((0, 0.04, h / 2), (hw, hd - 0.04, h / 2)),
            Part((0, -hd + 0.04, head / 2), (hw, 0.04, head / 2), color=(0.35, 0.25, 0.2)),
        )
    if look == "toilet":
        tank_d = 0.22
        return (
            Part((0, tank_d / 2, 0.21), (hw * 0.8, hd - tank_d / 2, 0.21)),
            Part((0, -hd + tank_d / 2, h / 2), (hw, tank_d / 2, h / 2)),
        )
    if look == "lamp":
        shade_h = min(0.25, h * 0.4)
        pole_h = h - shade_h
        return (
            Part((0, 0, 0.015), (hw * 0.7, hd * 0.7, 0.015), "cylinder"),
            Part((0, 0, pole_h / 2), (0.015, 0.015, pole_h / 2), "cylinder", color=(0.3, 0.3, 0.3)),
            Part((0, 0, pole_h + shade_h / 2), (hw, hd, shade_h / 2), "cylinder"),
        )
    if look == "screen":
        foot_h = 0.06
        return (
            Part((0, 0, foot_h / 2), (0.15, hd * 0.8, foot_h / 2), color=(0.2, 0.2, 0.2)),
            Part((0, 0, foot_h + (h - foot_h) / 2), (hw, 0.04, (h - foot_h) / 2)),
        )
    if look == "laptop":
        base_t = 0.02
        return (
            Part((0, 0.02, base_t / 2), (hw, hd - 0.02, base_t / 2)),
            Part((0, -hd + 0.01, h / 2), (hw, 0.01, h / 2), color=(0.1, 0.1, 0.15)),
        )
    if look == "plant":
        pot_h = 0.35
        return (
            Part((0, 0, pot_h / 2), (0.15, 0.15, pot_h / 2), "cylinder", color=(0.55, 0.3, 0.2)),
            Part((0, 0, pot_h + (h - pot_h) / 2), (hw, hd, (h - pot_h) / 2), "sphere"),
        )
    # box and panel
    return (Part((0, 0, h / 2), (hw, hd, h / 2)),)


@dataclass
class Wall:
    """A straight run of wall bounding one room: from p0 to p1, ``normal`` into the room."""

    p0: np.ndarray
    p1: np.ndarray
    normal: np.ndarray

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.p1 - self.p0))

    @property
    def yaw(self) -> float:
        # object's local +y (front) points along the inward normal
        return math.atan2(self.normal[1], self.normal[0]) - math.pi / 2


class Furnisher:
    """Places furniture, targets and props inside one room, avoiding overlaps and door zones."""

    def __init__(
        self,
        rng: np.random.Generator,
        room_index: int,
        rects: list[tuple[float, float, float, float]],
        walls: list[Wall],
        ceiling_m: float,
        keep_clear: list[tuple[float, float, float, float]],
        next_id: int,
    ) -> None:
        self.rng = rng
        self.room = room_index
        self.rects = rects
        self.walls = walls
        self.ceiling_m = ceiling_m
        self.keep_clear = keep_clear
        self.objects: list[SceneObject] = []
        self.boxes: list[tuple[np.ndarray, np.ndarray]] = []  # AABBs of placed objects
        self.wall_of: dict[int, Wall] = {}
        self.next_id = next_id

    # -- geometry checks ------------------------------------------------------
    def _inside(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        xs = np.linspace(lo[0], hi[0], max(2, int((hi[0] - lo[0]) / 0.1) + 2))
        ys = np.linspace(lo[1], hi[1], max(2, int((hi[1] - lo[1]) / 0.1) + 2))
        gx, gy = np.meshgrid(xs, ys)
        ok = np.zeros(gx.shape, dtype=bool)
        m = WALL_T_M / 2
        for r in self.rects:
            ok |= (gx >= r[0] + m - 1e-9) & (gx <= r[2] - m + 1e-9) & (gy >= r[1] + m - 1e-9) & (gy <= r[3] - m + 1e-9)
        return bool(ok.all())

    def _free(self, lo: np.ndarray, hi: np.ndarray, ignore: int = -1, floor_zone: bool = True) -> bool:
        for i, (blo, bhi) in enumerate(self.boxes):
            if i == ignore:
                continue
            if np.all(lo < bhi + CLEARANCE_M) and np.all(hi > blo - CLEARANCE_M):
                return False
        if floor_zone and lo[2] < 2.0:
            for z in self.keep_clear:
                if lo[0] < z[2] and hi[0] > z[0] and lo[1] < z[3] and hi[1] > z[1]:
                    return False
        return hi[2] < self.ceiling_m - 0.05

    def _add(self, cls: ObjectClass, pos: np.ndarray, yaw: float, size: tuple[float, float, float], parent: int = -1) -> SceneObject:
        obj = SceneObject(
            instance_id=self.next_id,
            class_name=cls.name,
            position_m=(float(pos[0]), float(pos[1]), float(pos[2])),
            yaw_rad=float(yaw),
            size_m=size,
            color=_jitter_color(self.rng, cls.color),
            texture=cls.texture,
            parts=make_parts(cls.look, size),
            parent_id=parent,
            room=self.room,
        )
        self.next_id += 1
        self.objects.append(obj)
        self.boxes.append(obj.aabb())
        return obj

    def _size(self, cls: ObjectClass) -> tuple[float, float, float]:
        s = self.rng.uniform(0.9, 1.1)
        w, h, d = cls.size_m
        return (w * s, h * s, d * s)

    @staticmethod
    def _aabb_at(size: tuple[float, float, float], pos: np.ndarray, yaw: float, z0: float) -> tuple[np.ndarray, np.ndarray]:
        ex, ey = box_extent_xy((size[0] / 2, size[2] / 2), yaw)
        return np.array([pos[0] - ex, pos[1] - ey, z0]), np.array([pos[0] + ex, pos[1] + ey, z0 + size[1]])

    # -- placement strategies ---------------------------------------------------
    def place_floor(self, cls: ObjectClass, tries: int = 60) -> SceneObject | None:
        size = self._size(cls)
        for _ in range(tries):
            if cls.against_wall or self.rng.random() < 0.3:
                wall = self.walls[self.rng.integers(len(self.walls))]
                if wall.length < size[0] + 0.2:
                    continue
                t = self.rng.uniform(size[0] / 2 + 0.05, wall.length - size[0] / 2 - 0.05)
                along = (wall.p1 - wall.p0) / wall.length
                pos = wall.p0 + along * t + wall.normal * (WALL_T_M / 2 + size[2] / 2 + 0.02)
                yaw = wall.yaw
            else:
                wall = None
                r = self.rects[self.rng.integers(len(self.rects))]
                pos = np.array([self.rng.uniform(r[0] + 0.6, r[2] - 0.6), self.rng.uniform(r[1] + 0.6, r[3] - 0.6)]) if (
                    r[2] - r[0] > 1.2 and r[3] - r[1] > 1.2
                ) else None
                if pos is None:
                    continue
                yaw = float(self.rng.integers(4)) * math.pi / 2 + (self.rng.uniform(-0.4, 0.4) if cls.name == "ArmChair" else 0.0)
            lo, hi = self._aabb_at(size, pos, yaw, 0.0)
            if self._inside(lo, hi) and self._free(lo, hi):
                obj = self._add(cls, np.array([pos[0], pos[1], 0.0]), yaw, size)
                if wall is not None:
                    self.wall_of[obj.instance_id] = wall
                return obj
        return None

    def place_wall(self, cls: ObjectClass, height_m: float, near: SceneObject | None = None, tries: int = 60) -> SceneObject | None:
        """Hang on a wall with centre at ``height_m``; above ``near`` (on its wall) when given."""
        size = self._size(cls) if near is None else cls.size_m
        for _ in range(tries):
            if near is not None:
                wall = self.wall_of.get(near.instance_id)
                if wall is None:
                    return None
                along = (wall.p1 - wall.p0) / wall.length
                base = np.array(near.position_m[:2]) - wall.normal * (WALL_T_M / 2 + near.size_m[2] / 2 + 0.02)
                t = float(np.dot(base - wall.p0, along)) + self.rng.uniform(-0.15, 0.15)
            else:
                wall = self.walls[self.rng.integers(len(self.walls))]
                along = (wall.p1 - wall.p0) / wall.length
                if wall.length < size[0] + 0.3:
                    continue
                t = self.rng.uniform(size[0] / 2 + 0.1, wall.length - size[0] / 2 - 0.1)
            t = float(np.clip(t, size[0] / 2 + 0.05, wall.length - size[0] / 2 - 0.05))
            pos = wall.p0 + along * t + wall.normal * (WALL_T_M / 2 + size[2] / 2 + 0.005)
            z0 = height_m - size[1] / 2
            lo, hi = self._aabb_at(size, pos, wall.yaw, z0)
            ignore = self.objects.index(near) if near is not None and near.class_name == "Window" else -1
            if self._inside(lo, hi) and self._free(lo, hi, ignore=ignore, floor_zone=False):
                obj = self._add(cls, np.array([pos[0], pos[1], z0]), wall.yaw, size, parent=near.instance_id if near else -1)
                self.wall_of[obj.instance_id] = wall
                return obj
            if near is not None and _ >= 8:
                return None
        return None

    def place_on(self, cls: ObjectClass, parent: SceneObject, tries: int = 30) -> SceneObject | None:
        pcls = catalog.ALL_CLASSES[parent.class_name]
        assert pcls.surface_m is not None
        size = self._size(cls)
        if cls.mount == "attached":  # e.g. a towel folded on a bathtub rim: lay it flat
            size = (size[0] * 0.8, 0.06, size[1] * 0.5)
        top = parent.position_m[2] + parent.size_m[1] * (pcls.surface_m / pcls.size_m[1])
        pw, pd = parent.size_m[0], parent.size_m[2]
        back = 0.22 if pcls.look in ("sofa",) else 0.0
        c, s = math.cos(parent.yaw_rad), math.sin(parent.yaw_rad)
        keep_yaw = cls.look in ("screen", "laptop", "lamp")
        ex = max(0.0, pw / 2 - size[0] / 2 - 0.03)
        ey_lo, ey_hi = -pd / 2 + back + size[2] / 2 + 0.03, pd / 2 - size[2] / 2 - 0.03
        if ey_lo > ey_hi or pw < size[0]:
            return None
        for _ in range(tries):
            lx = self.rng.uniform(-ex, ex)
            ly = self.rng.uniform(ey_lo, ey_hi)
            pos = np.array([parent.position_m[0] + c * lx - s * ly, parent.position_m[1] + s * lx + c * ly])
            yaw = parent.yaw_rad if keep_yaw else parent.yaw_rad + float(self.rng.uniform(-math.pi, math.pi))
            lo, hi = self._aabb_at(size, pos, yaw, top)
            if self._free(lo, hi, ignore=self.objects.index(parent), floor_zone=False):
                return self._add(cls, np.array([pos[0], pos[1], top]), yaw, size, parent=parent.instance_id)
        return None

    # -- whole-room recipe ------------------------------------------------------
    def furnish(self, room_type: str, max_floor_objects: int | None = None) -> None:
        n_floor = 0
        for name, lo_n, hi_n in catalog.ROOM_FURNITURE[room_type]:
            cls = catalog.FURNITURE[name]
            for _ in range(int(self.rng.integers(lo_n, hi_n + 1))):
                is_floor = cls.mount == "floor"
                if is_floor and max_floor_objects is not None and n_floor >= max_floor_objects:
                    break
                placed = self.place_wall(cls, cls.mount_height_m) if cls.mount == "wall" else self.place_floor(cls)
                n_floor += int(placed is not None and is_floor)
                if name == "Nightstand" and placed is None:
                    break
        targets = list(catalog.ROOM_TARGETS[room_type])
        targets += list(self.rng.choice(catalog.ROOM_TARGETS[room_type], size=int(self.rng.integers(0, 3))))
        for t in targets:
            self.place_target(catalog.TARGETS[t])
        area = sum((r[2] - r[0]) * (r[3] - r[1]) for r in self.rects)
        n_props = int(self.rng.integers(6, 10) + 0.35 * area)
        n_placed = 0
        for _ in range(2 * n_props):
            if n_placed >= n_props:
                break
            n_placed += self.place_prop(catalog.PROPS[str(self.rng.choice(catalog.ROOM_PROPS[room_type]))]) is not None

    def _present(self, name: str) -> list[SceneObject]:
        return [o for o in self.objects if o.class_name == name]

    def place_target(self, cls: ObjectClass) -> SceneObject | None:
        if cls.mount == "floor":
            return self.place_floor(cls)
        priors = catalog.PARENT_PRIORS[cls.name]
        names = [p for p in priors if p == "Wall" or self._present(p)]
        order: list[str] = []
        if names:
            w = np.array([priors[n] for n in names])
            order = list(self.rng.choice(names, size=len(names), replace=False, p=w / w.sum()))
        for pname in order:
            if pname == "Wall":
                obj = self.place_wall(cls, cls.mount_height_m)
            else:
                candidates = self._present(pname)
                parent = candidates[int(self.rng.integers(len(candidates)))]
                pcls = catalog.FURNITURE[pname]
                if cls.mount in ("wall", "attached") and (pcls.surface_m is None or pcls.name in ("Sink", "Sofa", "TVStand")):
                    obj = self.place_wall(cls, cls.mount_height_m, near=parent)
                elif pcls.surface_m is not None:
                    obj = self.place_on(cls, parent)
                else:
                    obj = None
            if obj is not None:
                return obj
        if cls.mount in ("wall", "attached"):
            return self.place_wall(cls, cls.mount_height_m)
        return self._on_any_surface(cls)

    def _on_any_surface(self, cls: ObjectClass) -> SceneObject | None:
        surfaces = [o for o in self.objects if catalog.ALL_CLASSES[o.class_name].surface_m is not None and o.parent_id < 0]
        surfaces = [surfaces[i] for i in self.rng.permutation(len(surfaces))]
        for parent in surfaces:
            obj = self.place_on(cls, parent)
            if obj is not None:
                return obj
        return None

    def place_prop(self, cls: ObjectClass) -> SceneObject | None:
        """On a surface, else (or for bigger props, sometimes first) on the floor."""
        floor_cls = catalog.ObjectClass(cls.name, cls.size_m, cls.color, cls.look, "floor", texture=cls.texture, against_wall=False)
        if cls.size_m[1] >= 0.2 and self.rng.random() < 0.4:
            obj = self.place_floor(floor_cls, tries=20)
            if obj is not None:
                return obj
        return self._on_any_surface(cls) or self.place_floor(floor_cls, tries=10)


def _jitter_color(rng: np.random.Generator, color: tuple[float, float, float]) -> tuple[float, float, float]:
    c = np.clip(np.asarray(color) * rng.uniform(0.85, 1.15) + rng.uniform(-0.04, 0.04, 3), 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))


def draw_lighting(rng: np.random.Generator) -> Lighting:
    """Varied lighting; about one scene in five is dim (the paper's failure case)."""
    az = rng.uniform(0, 2 * math.pi)
    el = rng.uniform(0.5, 1.3)
    direction = (math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el))
    tint = rng.uniform(-0.08, 0.08)
    color = (1.0, 1.0 - abs(tint) / 2, 1.0 - tint)
    if rng.random() < 0.2:
        return Lighting(direction, color, float(rng.uniform(0.18, 0.3)), float(rng.uniform(0.1, 0.22)))
    return Lighting(direction, color, float(rng.uniform(0.45, 0.7)), float(rng.uniform(0.3, 0.5)))


def rect_walls(r: tuple[float, float, float, float]) -> list[Wall]:
    x0, y0, x1, y1 = r
    return [
        Wall(np.array([x0, y0]), np.array([x1, y0]), np.array([0.0, 1.0])),
        Wall(np.array([x1, y1]), np.array([x0, y1]), np.array([0.0, -1.0])),
        Wall(np.array([x0, y1]), np.array([x0, y0]), np.array([1.0, 0.0])),
        Wall(np.array([x1, y0]), np.array([x1, y1]), np.array([-1.0, 0.0])),
    ]
