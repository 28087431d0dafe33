"""iTHOR-style single rooms: 4 room types x 30 rooms, generated from their id.

Scene ids read ``<room_type>_<n>`` with n in 1..30 (e.g. ``kitchen_7``);
rooms 1-20 of each type are for training, 21-30 for testing (docs/reference.md section 4).
"""

from __future__ import annotations

import math
import zlib
from functools import lru_cache

import numpy as np

from . import catalog
from .layout import WALL_T_M, Furnisher, draw_lighting, rect_walls
from .scene import RoomInfo, SceneSpec, StructureBox

ROOMS_PER_TYPE = 30
TRAIN_ROOMS = range(1, 21)
TEST_ROOMS = range(21, 31)

WALL_COLORS = ((0.85, 0.82, 0.75), (0.75, 0.8, 0.85), (0.9, 0.88, 0.86), (0.8, 0.75, 0.7), (0.7, 0.78, 0.7))
FLOOR_COLORS = ((0.55, 0.42, 0.3), (0.6, 0.6, 0.62), (0.45, 0.35, 0.28), (0.7, 0.68, 0.6))


def room_id(room_type: str, n: int) -> str:
    return f"{room_type}_{n}"


def parse_room_id(scene_id: str) -> tuple[str, int]:
    head, _, tail = scene_id.rpartition("_")
    if head not in catalog.ROOM_TYPES or not tail.isdigit() or not 1 <= int(tail) <= ROOMS_PER_TYPE:
        raise ValueError(
            f"scene id {scene_id!r} is not a room; valid: <type>_<1..{ROOMS_PER_TYPE}> with type in {list(catalog.ROOM_TYPES)}"
        )
    return head, int(tail)


def room_ids(split: str = "all", room_type: str | None = None) -> list[str]:
    """Room ids of ``split`` ("train", "test" or "all"), optionally one type only."""
    ranges = {"train": TRAIN_ROOMS, "test": TEST_ROOMS, "all": range(1, ROOMS_PER_TYPE + 1)}
    if split not in ranges:
        raise ValueError(f"split {split!r} unknown; valid: {sorted(ranges)}")
    types = catalog.ROOM_TYPES if room_type is None else (room_type,)
    for t in types:
        if t not in catalog.ROOM_TYPES:
            raise ValueError(f"room type {t!r} unknown; valid: {list(catalog.ROOM_TYPES)}")
    return [room_id(t, n) for t in types for n in ranges[split]]


def _rng(*key: str | int) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(str(k).encode()) for k in key])


def room_structure(
    rect: tuple[float, float, float, float], ceiling_m: float, wall_color: tuple[float, float, float], floor_color: tuple[float, float, float]
) -> list[StructureBox]:
    x0, y0, x1, y1 = rect
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    hx, hy = (x1 - x0) / 2 + WALL_T_M / 2, (y1 - y0) / 2 + WALL_T_M / 2
    hz = ceiling_m / 2
    t = WALL_T_M / 2
    return [
        StructureBox((cx, cy, -0.05), (hx, hy, 0.05), floor_color, "floor", "checker"),
        StructureBox((cx, cy, ceiling_m + 0.05), (hx, hy, 0.05), (0.95, 0.95, 0.95), "ceiling"),
        StructureBox((cx, y0, hz), (hx, t, hz), wall_color, "wall"),
        StructureBox((cx, y1, hz), (hx, t, hz), wall_color, "wall"),
        StructureBox((x0, cy, hz), (t, hy, hz), wall_color, "wall"),
        StructureBox((x1, cy, hz), (t, hy, hz), wall_color, "wall"),
    ]


@lru_cache(maxsize=256)
def make_room(scene_id: str) -> SceneSpec:
    """The room with this id; the same id always gives the same room.

    Draws are repeated (from the same stream) until every target class in
    the room can be reached and seen from free space."""
    from .navgrid import NavGrid  # navgrid imports world; keep rooms importable alone

    room_type, n = parse_room_id(scene_id)
    rng = _rng("ithor", room_type, n)
    for _ in range(20):
        spec = _draw_room(scene_id, room_type, rng)
        grid = NavGrid.build(spec)
        if all(len(grid.success_nodes(t, math.radians(30), math.radians(90))) for t in catalog.ROOM_TARGETS[room_type]):
            return spec
    raise RuntimeError(f"could not draw a valid room for {scene_id}")


def _draw_room(scene_id: str, room_type: str, rng: np.random.Generator) -> SceneSpec:
    mean_area, spread = catalog.ROOM_AREA_M2[room_type]
    area = mean_area * float(np.exp(rng.normal(0.0, spread)))
    area = float(np.clip(area, mean_area * 0.6, mean_area * 1.6))
    aspect = rng.uniform(1.0, 1.7)
    w = math.sqrt(area * aspect)
    d = area / w
    if rng.random() < 0.5:
        w, d = d, w
    rect = (0.0, 0.0, round(w, 3), round(d, 3))
    ceiling = float(rng.uniform(2.5, 3.0))
    walls = rect_walls(rect)
    f = Furnisher(rng, 0, [rect], walls, ceiling, keep_clear=[], next_id=1)
    f.furnish(room_type)
    structure = room_structure(rect, ceiling, WALL_COLORS[rng.integers(len(WALL_COLORS))], FLOOR_COLORS[rng.integers(len(FLOOR_COLORS))])
    return SceneSpec(
        scene_id=scene_id,
        kind="room",
        rooms=(RoomInfo(0, room_type, (rect,)),),
        ceiling_m=ceiling,
        objects=tuple(f.objects),
        structure=tuple(structure),
        lighting=draw_lighting(rng),
    )
