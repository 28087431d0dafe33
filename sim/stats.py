"""Benchmark difficulty statistics of the generated scenes.

    python -m sim.stats [--rooms-per-type N] [--houses N] [--starts N] [--json PATH]

Per room type and for the houses: objects per room, free area, mean geodesic
start-to-target distance (over the action lattice) and the share of starts
with the target out of view (no target pixel in the first frame).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import catalog, houses, rooms
from .navgrid import STEP_M, NavGrid
from .scene import SceneSpec
from .world import CameraConfig, World


def scene_stats(spec: SceneSpec, rng: np.random.Generator, n_starts: int, camera: CameraConfig) -> dict[str, float]:
    grid = NavGrid.build(spec)
    world = World(spec, camera)
    starts = grid.start_nodes()
    geo, out_of_view = [], []
    try:
        for t in spec.target_classes():
            d = grid.distances_from(grid.success_nodes(t, camera.pitch_rad, math.radians(camera.fov_deg)))
            tid = catalog.CLASS_INDEX[t]
            for node in rng.choice(starts, size=min(n_starts, len(starts)), replace=False):
                pos = grid.node_xyz(np.array([node]))[0]
                yaw = float(rng.integers(12)) * math.pi / 6
                _, _, inst = world.render(pos, yaw)
                out_of_view.append(not (world.class_seg(inst) == tid).any())
                if np.isfinite(d[node]):
                    geo.append(float(d[node]))
    finally:
        world.close()
    free_area = float(grid.horizontal_free().sum()) * STEP_M**2
    return {
        "objects": len(spec.objects) / len(spec.rooms),
        "floor_area_m2": spec.floor_area_m2,
        "free_area_m2": free_area,
        "geodesic_m": float(np.mean(geo)) if geo else math.nan,
        "out_of_view": float(np.mean(out_of_view)) if out_of_view else math.nan,
    }


def collect(rooms_per_type: int, n_houses: int, n_starts: int, seed: int = 0) -> dict[str, dict[str, float]]:
    rng = np.random.default_rng(seed)
    cam = CameraConfig()
    groups: dict[str, list[str]] = {rt: rooms.room_ids("all", rt)[:: max(1, 30 // rooms_per_type)][:rooms_per_type] for rt in catalog.ROOM_TYPES}
    groups["houses (train)"] = houses.house_ids(n_houses)
    groups["houses (eval)"] = list(houses.EVAL_HOUSES)
    out = {}
    total = sum(len(v) for v in groups.values())
    with tqdm(total=total, desc="scenes", unit="scene") as bar:
        for name, ids in groups.items():
            rows = []
            for sid in ids:
                spec = houses.make_house(sid) if houses.is_house_id(sid) else rooms.make_room(sid)
                rows.append(scene_stats(spec, rng, n_starts, cam))
                bar.update()
            out[name] = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]} | {"scenes": float(len(rows))}
    return out


def format_table(stats: dict[str, dict[str, float]]) -> str:
    lines = [
        "| scenes | n | objects/room | floor m2 | free m2 | geodesic start-target m | target out of view at start |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in stats.items():
        lines.append(
            f"| {name} | {int(s['scenes'])} | {s['objects']:.1f} | {s['floor_area_m2']:.1f} | {s['free_area_m2']:.1f} | "
            f"{s['geodesic_m']:.2f} | {100 * s['out_of_view']:.0f} % |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m sim.stats", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rooms-per-type", type=int, default=30, help="rooms sampled per type (default %(default)s = all)")
    ap.add_argument("--houses", type=int, default=10, help="training houses sampled (default %(default)s)")
    ap.add_argument("--starts", type=int, default=5, help="random starts per scene and target (default %(default)s)")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON here")
    args = ap.parse_args()
    for name in ("rooms_per_type", "houses", "starts"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    stats = collect(args.rooms_per_type, args.houses, args.starts)
    print(format_table(stats))
    if args.json:
        fd, tmp = tempfile.mkstemp(dir=args.json.parent or ".", suffix=".json")
        with os.fdopen(fd, "w") as f:
            json.dump(stats, f, indent=2)
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
