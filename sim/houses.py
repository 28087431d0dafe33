"""ProcTHOR-style multi-room houses from a seed (docs/reference.md section 4).

A grid outline with corner cuts; rooms grown as rectangles, then L-shapes,
from seed cells in proportion to their area ratios; the best of several
candidates kept; doors along a spanning tree of the room adjacency graph
(plus a few extra), so every room is reachable. Training ids are
``house_<n>`` (any n >= 0: 10,000+ distinct houses); the held-out evaluation
houses have names and draw from a separate random stream, so training can
never produce them.
"""

from __future__ import annotations

import math
import zlib
from collections import defaultdict
from functools import lru_cache

import networkx as nx
import numpy as np

from . import catalog
from .layout import DOOR_KEEP_M, WALL_T_M, Furnisher, Wall, draw_lighting
from .rooms import FLOOR_COLORS, WALL_COLORS
from .scene import Door, RoomInfo, SceneSpec, StructureBox

EVAL_HOUSES: tuple[str, ...] = ("Chemistry", "Beechwood", "Ihlen")
"""Held-out houses, named after the paper's IsaacSim scenes (ours are generated stand-ins, each >= 60 m2)."""

N_TRAIN_HOUSES = 10_000
VAL_HOUSES: tuple[str, ...] = tuple(f"house_{N_TRAIN_HOUSES + i}" for i in range(4))
"""Validation houses: generated like the training houses, outside the exploration training ids and never held out;
explorers, the dual policy's rules and the shield are chosen on them (docs/evaluation.md)."""
DOOR_W_M = 0.9
DOOR_H_M = 2.1


def house_ids(n: int = N_TRAIN_HOUSES) -> list[str]:
    return [f"house_{i}" for i in range(n)]


def _rng_for(scene_id: str) -> np.random.Generator:
    if scene_id in EVAL_HOUSES:
        return np.random.default_rng([zlib.crc32(b"procthor-eval"), zlib.crc32(scene_id.encode())])
    head, _, tail = scene_id.partition("_")
    if head != "house" or not tail.isdigit():
        raise ValueError(f"scene id {scene_id!r} is not a house; valid: house_<n> (n >= 0) or one of {list(EVAL_HOUSES)}")
    return np.random.default_rng([zlib.crc32(b"procthor-train"), int(tail)])


def is_house_id(scene_id: str) -> bool:
    try:
        _rng_for(scene_id)
        return True
    except ValueError:
        return False


def _room_types(rng: np.random.Generator, n: int) -> list[str]:
    types = ["living_room", "kitchen", "bedroom", "bathroom", "bedroom", "bathroom", "bedroom", "living_room"]
    return types[:n]


def _grow(rng: np.random.Generator, mask: np.ndarray, n_rooms: int, ratios: np.ndarray) -> np.ndarray | None:
    """Assign every outline cell to a room: seeds, rectangular growth, then L-growth."""
    ny, nx_ = mask.shape
    cells = np.argwhere(mask)
    if len(cells) < n_rooms:
        return None
    label = np.full(mask.shape, -1, dtype=int)
    seeds = [cells[rng.integers(len(cells))]]
    while len(seeds) < n_rooms:  # farthest-point sampling spreads the seeds
        d = np.min([np.abs(cells - s).sum(axis=1) for s in seeds], axis=0).astype(float)
        d += rng.uniform(0, 0.5, len(d))
        seeds.append(cells[int(np.argmax(d))])
    rects = []
    for i, (y, x) in enumerate(seeds):
        label[y, x] = i
        rects.append([y, x, y, x])
    target = ratios / ratios.sum() * len(cells)
    active = set(range(n_rooms))
    while active:
        deficit = {i: target[i] - (rects[i][2] - rects[i][0] + 1) * (rects[i][3] - rects[i][1] + 1) for i in active}
        i = max(deficit, key=lambda k: deficit[k] + rng.uniform(0, 0.5))
        if deficit[i] <= 0:
            active.discard(i)
            continue
        y0, x0, y1, x1 = rects[i]
        grown = False
        for side in rng.permutation(4):
            ny0, nx0, ny1, nx1 = y0 - (side == 0), x0 - (side == 1), y1 + (side == 2), x1 + (side == 3)
            if ny0 < 0 or nx0 < 0 or ny1 >= ny or nx1 >= nx_:
                continue
            block = label[ny0 : ny1 + 1, nx0 : nx1 + 1]
            mblock = mask[ny0 : ny1 + 1, nx0 : nx1 + 1]
            if np.all(mblock) and np.all((block == -1) | (block == i)):
                label[ny0 : ny1 + 1, nx0 : nx1 + 1] = i
                rects[i] = [ny0, nx0, ny1, nx1]
                grown = True
                break
        if not grown:
            active.discard(i)
    # L-growth: hand leftover cells to the neediest neighbouring room
    while True:
        left = np.argwhere(mask & (label == -1))
        if len(left) == 0:
            break
        progress = False
        counts = np.bincount(label[label >= 0], minlength=n_rooms)
        for y, x in left:
            nbrs = {label[yy, xx] for yy, xx in ((y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)) if 0 <= yy < ny and 0 <= xx < nx_ and label[yy, xx] >= 0}
            if nbrs:
                label[y, x] = max(nbrs, key=lambda k: target[k] - counts[k])
                progress = True
        if not progress:
            return None
    return label


def _outline(rng: np.random.Generator, n_cells: int) -> np.ndarray:
    aspect = rng.uniform(1.0, 1.8)
    nx_ = max(2, round(math.sqrt(n_cells * aspect)))
    ny = max(2, math.ceil(n_cells / nx_))
    mask = np.ones((ny, nx_), dtype=bool)
    for _ in range(int(rng.integers(0, 3))):  # corner cuts
        cy, cx = int(rng.integers(1, max(2, ny // 3 + 1))), int(rng.integers(1, max(2, nx_ // 3 + 1)))
        corner = int(rng.integers(4))
        ys = slice(0, cy) if corner in (0, 1) else slice(ny - cy, ny)
        xs = slice(0, cx) if corner in (0, 2) else slice(nx_ - cx, nx_)
        trial = mask.copy()
        trial[ys, xs] = False
        if trial.sum() >= 0.7 * mask.size:
            mask = trial
    return mask


def _layout(rng: np.random.Generator, min_area_m2: float) -> tuple[np.ndarray, float, list[str]]:
    n_rooms = int(rng.integers(2, 9)) if min_area_m2 <= 0 else int(rng.integers(4, 9))
    types = _room_types(rng, n_rooms)
    cell = float(rng.uniform(1.6, 2.2))
    ratios = np.array([catalog.ROOM_AREA_M2[t][0] for t in types]) * rng.uniform(0.8, 1.2, n_rooms)
    total = max(ratios.sum() * rng.uniform(0.8, 1.1), min_area_m2 * 1.1)
    n_cells = max(n_rooms * 2, round(total / cell**2))
    best, best_score = None, math.inf
    for _ in range(8):  # best of several candidates
        mask = _outline(rng, n_cells)
        label = _grow(rng, mask, n_rooms, ratios)
        if label is None:
            continue
        counts = np.bincount(label[label >= 0], minlength=n_rooms)
        if counts.min() < 2 or mask.sum() * cell**2 < min_area_m2:
            continue
        target = ratios / ratios.sum() * mask.sum()
        score = float(np.abs(counts - target).sum())
        if score < best_score:
            best, best_score = label, score
    if best is None:
        return _layout(rng, min_area_m2)
    return best, cell, types


def _edges(label: np.ndarray) -> dict[tuple[int, int], list[tuple[str, int, int]]]:
    """Cell edges between different labels (-1 = outside): key (a, b) a<b -> [(axis, i, j)].

    ("x", y, x): horizontal edge at grid line y between cells (y-1, x) and (y, x).
    ("y", y, x): vertical edge at grid line x between cells (y, x-1) and (y, x).
    """
    ny, nx_ = label.shape
    pad = np.full((ny + 2, nx_ + 2), -1)
    pad[1:-1, 1:-1] = label
    out: dict[tuple[int, int], list[tuple[str, int, int]]] = defaultdict(list)
    for y in range(ny + 1):
        for x in range(nx_):
            a, b = pad[y, x + 1], pad[y + 1, x + 1]
            if a != b:
                out[(min(a, b), max(a, b))].append(("x", y, x))
    for y in range(ny):
        for x in range(nx_ + 1):
            a, b = pad[y + 1, x], pad[y + 1, x + 1]
            if a != b:
                out[(min(a, b), max(a, b))].append(("y", y, x))
    return out


def _wall_boxes(edges: list[tuple[str, int, int]], cell: float, doors: dict[tuple[str, int, int], float], ceiling: float, color: tuple[float, float, float]) -> list[StructureBox]:
    boxes = []
    t = WALL_T_M / 2
    hz = ceiling / 2
    for e in edges:
        axis, i, j = e
        if axis == "x":
            x0, x1, y = j * cell, (j + 1) * cell, i * cell
            spans = [(x0 - t, x1 + t)]
        else:
            y0, y1, x = i * cell, (i + 1) * cell, j * cell
            spans = [(y0 - t, y1 + t)]
        if e in doors:
            c = doors[e]
            a, b = spans[0]
            spans = [(a, c - DOOR_W_M / 2), (c + DOOR_W_M / 2, b)]
            lintel = (c, (ceiling - DOOR_H_M) / 2)
        for a, b in spans:
            if b - a < 1e-3:
                continue
            if axis == "x":
                boxes.append(StructureBox(((a + b) / 2, y, hz), ((b - a) / 2, t, hz), color, "wall"))
            else:
                boxes.append(StructureBox((x, (a + b) / 2, hz), (t, (b - a) / 2, hz), color, "wall"))
        if e in doors:
            c, half_h = lintel
            zc = DOOR_H_M + half_h
            if axis == "x":
                boxes.append(StructureBox((c, y, zc), (DOOR_W_M / 2, t, half_h), color, "wall"))
            else:
                boxes.append(StructureBox((x, c, zc), (t, DOOR_W_M / 2, half_h), color, "wall"))
    return boxes


def _room_walls(label: np.ndarray, room: int, cell: float, edges: dict, doors: dict) -> list[Wall]:
    """Wall runs of one room with inward normals, split at doors (furniture never blocks a door)."""
    walls = []
    for (a, b), es in edges.items():
        if room not in (a, b):
            continue
        for axis, i, j in es:
            if axis == "x":
                inside_below = i - 1 >= 0 and label[i - 1, j] == room
                p0, p1 = np.array([j * cell, i * cell]), np.array([(j + 1) * cell, i * cell])
                normal = np.array([0.0, -1.0]) if inside_below else np.array([0.0, 1.0])
            else:
                inside_left = j - 1 >= 0 and label[i, j - 1] == room
                p0, p1 = np.array([j * cell, i * cell]), np.array([j * cell, (i + 1) * cell])
                normal = np.array([-1.0, 0.0]) if inside_left else np.array([1.0, 0.0])
            if (axis, i, j) in doors:
                continue  # a cell edge with a door carries no furniture
            walls.append(Wall(p0, p1, normal))
    return walls


@lru_cache(maxsize=64)
def make_house(scene_id: str) -> SceneSpec:
    """The house with this id; the same id always gives the same house."""
    rng = _rng_for(scene_id)
    held_out = scene_id in EVAL_HOUSES
    label, cell, types = _layout(rng, 60.0 if held_out else 0.0)
    n_rooms = len(types)
    edges = _edges(label)
    graph = nx.Graph()
    graph.add_nodes_from(range(n_rooms))
    for a, b in edges:
        if a >= 0:
            graph.add_edge(a, b, weight=float(rng.random()))
    tree = nx.minimum_spanning_tree(graph)
    door_pairs = set(tree.edges())
    for a, b in graph.edges():
        if (a, b) not in door_pairs and (b, a) not in door_pairs and rng.random() < 0.25:
            door_pairs.add((a, b))
    doors: dict[tuple[str, int, int], float] = {}
    door_list = []
    for a, b in sorted(door_pairs):
        es = edges[(min(a, b), max(a, b))]
        e = es[int(rng.integers(len(es)))]
        axis, i, j = e
        lo = (j if axis == "x" else i) * cell
        c = lo + cell / 2 + float(rng.uniform(-1, 1)) * max(0.0, cell / 2 - DOOR_W_M / 2 - 0.15)
        doors[e] = c
        center = (c, i * cell) if axis == "x" else (j * cell, c)
        door_list.append(Door(center, axis, DOOR_W_M, (int(a), int(b))))
    ceiling = float(rng.uniform(2.5, 3.2))
    wall_color = WALL_COLORS[int(rng.integers(len(WALL_COLORS)))]
    all_edges = [e for es in edges.values() for e in es]
    structure = _wall_boxes(all_edges, cell, doors, ceiling, wall_color)
    ny, nx_ = label.shape
    rooms, objects = [], []
    keep = []
    for d in door_list:
        cx, cy = d.center_m
        if d.axis == "x":
            keep.append((cx - DOOR_W_M / 2 - 0.1, cy - DOOR_KEEP_M, cx + DOOR_W_M / 2 + 0.1, cy + DOOR_KEEP_M))
        else:
            keep.append((cx - DOOR_KEEP_M, cy - DOOR_W_M / 2 - 0.1, cx + DOOR_KEEP_M, cy + DOOR_W_M / 2 + 0.1))
    next_id = 1
    for r in range(n_rooms):
        cells = np.argwhere(label == r)
        rects = tuple((float(x * cell), float(y * cell), float((x + 1) * cell), float((y + 1) * cell)) for y, x in cells)
        rooms.append(RoomInfo(r, types[r], rects))
        floor_color = FLOOR_COLORS[int(rng.integers(len(FLOOR_COLORS)))]
        for x0, y0, x1, y1 in rects:
            structure.append(StructureBox(((x0 + x1) / 2, (y0 + y1) / 2, -0.05), ((x1 - x0) / 2 + 0.001, (y1 - y0) / 2 + 0.001, 0.05), floor_color, "floor", "checker"))
        f = Furnisher(rng, r, list(rects), _room_walls(label, r, cell, edges, doors), ceiling, keep, next_id)
        f.furnish(types[r], max_floor_objects=7)
        objects += f.objects
        next_id = f.next_id
    structure.append(StructureBox((nx_ * cell / 2, ny * cell / 2, ceiling + 0.05), (nx_ * cell / 2, ny * cell / 2, 0.05), (0.95, 0.95, 0.95), "ceiling"))
    return SceneSpec(
        scene_id=scene_id,
        kind="house",
        rooms=tuple(rooms),
        ceiling_m=ceiling,
        objects=tuple(objects),
        structure=tuple(structure),
        doors=tuple(door_list),
        lighting=draw_lighting(rng),
    )
