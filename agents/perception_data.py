"""Labelled frames for the learned detector (agents.detector), rendered from the simulator's scenes.

    python -m agents.perception_data --scenes train-rooms --frames 4800 --out runs/perception/train-rooms.npz

Labels come from the instance masks: one box per visible instance and a per-pixel class map (for the
patch targets). Poses are free nav-grid nodes at 0.6-1.8 m; most frames look towards an object (yaw
jittered), the rest anywhere, so small targets appear often enough to learn. Lighting is each scene's
own (about one scene in five is dim, sim.layout.draw_lighting). A frame set depends only on its scene
set, frame count and seed.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim import catalog, houses, rooms
from sim.envs import load_scene
from sim.navgrid import NavGrid
from sim.world import CameraConfig, World

from .cli import HelpFormatter, int_in
from .files import atomic_write

MIN_BOX_PX = 12
"""Instances with fewer visible pixels give no box: too small to label reliably at 128x128 (they are ignored
by the detector's loss and by AP, neither positive nor negative)."""
AIM_FRACTION = 0.7
"""Share of frames whose yaw points at an object."""
AIM_RANGE_M = (0.5, 4.0)

SCENE_SETS: dict[str, tuple[str, ...]] = {
    "train-rooms": tuple(rooms.room_ids("train")),
    "train-houses": tuple(houses.house_ids(60)),
    "val-houses": tuple(f"house_{i}" for i in range(houses.N_TRAIN_HOUSES, houses.N_TRAIN_HOUSES + 10)),
    "test-rooms": tuple(rooms.room_ids("test")),
    "eval-houses": tuple(houses.EVAL_HOUSES),
}
"""Where frames come from: training rooms 1-20 and training houses train the detector; generated houses
outside the training ids (those of the validation episodes and the next six) choose its threshold; test
rooms 21-30 and the held-out houses measure it (results/perception.md)."""


@dataclass
class FrameSet:
    """Frames and their labels. ``boxes`` rows: frame index, class index, x0, y0, x1, y1 (px), visible pixels."""

    rgb: np.ndarray  # N x H x W x 3 uint8
    depth_m: np.ndarray  # N x H x W float16
    semantic: np.ndarray  # N x H x W int8, catalog class index, -1 structure
    altitude_m: np.ndarray  # N float32
    boxes: np.ndarray  # M x 7 float32
    scene_ids: np.ndarray  # N str

    def save(self, path: Path) -> Path:
        def write(p: Path) -> None:
            with p.open("wb") as f:  # a file object: np.savez would add .npz to the temporary name
                np.savez_compressed(f, **self.__dict__)

        return atomic_write(path, write)

    @classmethod
    def load(cls, path: Path) -> FrameSet:
        with np.load(path) as z:
            return cls(**{k: z[k] for k in cls.__dataclass_fields__})

    def __len__(self) -> int:
        return len(self.rgb)

    def boxes_of(self, i: int) -> np.ndarray:
        return self.boxes[self.boxes[:, 0] == i]


def instance_boxes(inst: np.ndarray, inst_to_class: np.ndarray) -> list[tuple[int, float, float, float, float, int]]:
    """(class, x0, y0, x1, y1, pixels) per visible instance with at least MIN_BOX_PX pixels (x1, y1 exclusive)."""
    out = []
    ids, counts = np.unique(inst[inst >= 0], return_counts=True)
    for iid, n in zip(ids, counts, strict=True):
        if n < MIN_BOX_PX:
            continue
        ys, xs = np.nonzero(inst == iid)
        out.append((int(inst_to_class[iid + 1]), float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1), int(n)))
    return out


def _poses(spec_objects: list, grid: NavGrid, n: int, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
    nodes = grid.node_xyz(grid.start_nodes(0.6, 1.8))
    out = []
    for _ in range(n):
        if spec_objects and rng.random() < AIM_FRACTION:
            o = spec_objects[rng.integers(len(spec_objects))]
            c = np.array(o.center_m)
            d = np.hypot(nodes[:, 0] - c[0], nodes[:, 1] - c[1])
            near = np.flatnonzero((d >= AIM_RANGE_M[0]) & (d <= AIM_RANGE_M[1]))
            if len(near):
                p = nodes[near[rng.integers(len(near))]]
                yaw = math.atan2(c[1] - p[1], c[0] - p[0]) + rng.normal(0.0, math.radians(15))
                out.append((p, float(yaw)))
                continue
        out.append((nodes[rng.integers(len(nodes))], float(rng.uniform(-math.pi, math.pi))))
    return out


def render_frames(scene_ids: tuple[str, ...], n_frames: int, seed: int, aim_classes: tuple[str, ...] | None = None,
                  camera: CameraConfig | None = None, progress: bool = True) -> FrameSet:
    """``n_frames`` spread evenly over ``scene_ids``; ``aim_classes`` limits which objects frames aim at (None: any)."""
    camera = camera or CameraConfig()
    per_scene = [n_frames // len(scene_ids) + (i < n_frames % len(scene_ids)) for i in range(len(scene_ids))]
    rgb: list[np.ndarray] = []
    depth: list[np.ndarray] = []
    sem: list[np.ndarray] = []
    alt: list[float] = []
    boxes: list[tuple] = []
    sids: list[str] = []
    bar = _bar(n_frames, progress)
    for sid, k in zip(scene_ids, per_scene, strict=True):
        if not k:
            continue
        spec = load_scene(sid)
        world = World(spec, camera)
        try:
            rng = np.random.default_rng([seed, *map(ord, sid)])
            objs = [o for o in spec.objects if aim_classes is None or o.class_name in aim_classes]
            for pos, yaw in _poses(objs, NavGrid.build(spec), k, rng):
                c, d, inst = world.render(pos, yaw)
                i = len(rgb)
                rgb.append(c)
                depth.append(d.astype(np.float16))
                sem.append(world.class_seg(inst).astype(np.int8))
                alt.append(pos[2])
                sids.append(sid)
                boxes += [(i, *b) for b in instance_boxes(inst, world.instance_to_class)]
                bar.update(1)
        finally:
            world.close()
    bar.close()
    return FrameSet(np.stack(rgb), np.stack(depth), np.stack(sem), np.array(alt, np.float32),
                    np.array(boxes, np.float32).reshape(-1, 7), np.array(sids))


def cached_frames(data: Path, name: str, n: int, seed: int, aim_classes: tuple[str, ...] | None = None) -> FrameSet:
    """The frame set ``name`` (a SCENE_SETS key) of ``n`` frames and ``seed``, rendered into ``data`` on first use."""
    path = data / f"{name}-{n}-s{seed}.npz"
    if not path.exists():
        print(f"perception_data: rendering {n} frames from {name} -> {path}", flush=True)
        render_frames(SCENE_SETS[name], n, seed, aim_classes).save(path)
    return FrameSet.load(path)


def _bar(total: int, on: bool):  # noqa: ANN202 - tqdm's type
    from tqdm import tqdm

    return tqdm(total=total, desc="frames", unit="fr", disable=not on, mininterval=2.0)


def trainable_classes(split: str) -> tuple[str, ...]:
    """Every catalog class but the split's unseen targets: what the detector may learn from."""
    unseen = set(catalog.split_classes(split, "unseen"))
    return tuple(c for c in catalog.CLASS_NAMES if c not in unseen)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m agents.perception_data", description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--scenes", choices=sorted(SCENE_SETS), required=True, help="scene set to render from")
    p.add_argument("--frames", type=int_in(1, 1_000_000), default=1000, help="frames in all")
    p.add_argument("--seed", type=int_in(0), default=0, help="pose seed")
    p.add_argument("--out", type=Path, required=True, help=".npz to write (atomically)")
    a = p.parse_args(argv)
    fs = render_frames(SCENE_SETS[a.scenes], a.frames, a.seed)
    fs.save(a.out)
    print(f"perception_data: {len(fs)} frames, {len(fs.boxes)} boxes -> {a.out}")


if __name__ == "__main__":
    main()
