"""How far does flight control's shield, reading perception's OBSTACLE_DISTANCE scan, think the body can fly straight
on, against how far it really can? By sector layout: 72 sectors across the view (perception's) or 5 deg round the circle.

    python scripts/obstacle_scan.py [--houses 5] [--poses 60] [--increments 0,5] [--slice-half-m 0.15] [--out results/obstacle-scan.md]

From random start poses of training houses (house_1 ...; never a validation or held-out house) at random yaws, one
depth frame each; for the nose and 20 deg either side, the straight run the shield allows (services.shield.free_run_m:
the body's centre kept ``--shield-margin-m``, 0.15 m, from every point of the scan, each sector's return on its
edges and centre) against the run of the drone's collision sphere (sim.world.World.sphere_collides, 1 cm steps) less
the margin's 3 cm beyond the body. "Short": the shield stops over 8 cm before it must, what a false veto is made of;
"long": it allows over 2 cm more than the body has, where a contact could come from. Chooses nothing a table reports.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents.cli import float_in, int_in  # noqa: E402
from agents.features import LEVEL_SLICE_HALF_M, OBSTACLE_MAX_CM, DepthGeometry, ObstacleScan  # noqa: E402
from agents.files import write_text  # noqa: E402
from agents.provenance import run  # noqa: E402
from aion_msgs import Header, ObstacleDistance  # noqa: E402
from services.shield import Pose, free_run_m, scan_points_ned  # noqa: E402
from sim.clearance import BODY_CLEARANCE_M  # noqa: E402
from sim.envs import load_scene  # noqa: E402
from sim.navgrid import NavGrid  # noqa: E402
from sim.world import DRONE_RADIUS_M, CameraConfig, World  # noqa: E402

HEADINGS_DEG = (0.0, 20.0, -20.0)
"""Straight on and 20 deg either side (counter-clockwise positive), all inside the view at the body's height."""
REACH_M = 1.2
"""How far each run is followed: past a Forward's reach (1.06 m, sim.clearance.FORWARD_REACH_M)."""
SHORT_M, LONG_M = 0.08, 0.02
"""A shield run this much shorter than the body's is "short", this much longer "long"."""
AT_BODY = Pose(0, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0))
"""Scans read in the body's frame: north is the nose, east its right."""


def true_run_m(world: World, xyz: np.ndarray, heading_rad: float) -> float:
    """How far the collision sphere goes along the heading before touching anything, up to REACH_M (1 cm steps)."""
    step = np.array([math.cos(heading_rad), math.sin(heading_rad), 0.0]) * 0.01
    for k in range(1, int(REACH_M / 0.01) + 1):
        if world.sphere_collides(xyz + step * k):
            return (k - 1) * 0.01
    return REACH_M


def shield_run_m(scan: ObstacleScan, cm: np.ndarray, turn_rad: float) -> float:
    msg = ObstacleDistance(Header(0, 0, "obstacle_scan"), 0, 0, 0, cm, scan.increment_deg, scan.angle_offset_deg, 5, OBSTACLE_MAX_CM)
    heading_body = np.array([math.cos(turn_rad), -math.sin(turn_rad)])  # a left turn is west of the nose
    return free_run_m(scan_points_ned(msg, AT_BODY), heading_body, BODY_CLEARANCE_M, REACH_M)


def measure(houses: int, poses: int, increments: list[float], seed: int, slice_half_m: float) -> dict[float, list[tuple[float, float]]]:
    """Per layout, (shield run, the body's run less the margin's slack), one per pose and heading."""
    rng = np.random.default_rng(seed)
    cam = CameraConfig()
    geo = DepthGeometry(cam.width_px, cam.height_px, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, cam.pitch_rad)
    scans = {inc: ObstacleScan(geo, increment_deg=inc or None, slice_half_m=slice_half_m) for inc in increments}
    errors: dict[float, list[tuple[float, float]]] = {inc: [] for inc in increments}
    slack_m = BODY_CLEARANCE_M - DRONE_RADIUS_M
    for h in range(1, houses + 1):
        spec = load_scene(f"house_{h}")
        grid, world = NavGrid.build(spec), World(spec, cam)
        try:
            starts = grid.start_nodes()
            for _ in range(poses):
                xyz = grid.node_xyz(np.array([rng.choice(starts)]))[0]
                yaw = float(rng.uniform(-math.pi, math.pi))
                _, depth, _ = world.render(xyz, yaw)
                for turn_deg in HEADINGS_DEG:
                    turn = math.radians(turn_deg)
                    body = true_run_m(world, xyz, yaw + turn) - slack_m
                    for inc, scan in scans.items():
                        errors[inc].append((shield_run_m(scan, scan(depth, float(xyz[2])), turn), body))
        finally:
            world.close()
        print(f"house_{h}: {poses} poses", flush=True)
    return errors


def report(errors: dict[float, list[tuple[float, float]]], scans: dict[float, str], args: argparse.Namespace) -> str:
    r = run()
    lines = [f"# Obstacle scan against the body's true clearance ({args.houses} training houses, {args.poses} poses each, "
             f"headings {', '.join(f'{d:+g}' for d in HEADINGS_DEG)} deg, slice +-{args.slice_half_m:g} m)", "",
             f"Written by `{r['run_command']}` at commit {r['run_commit']} ({r['run_date']}), seed {args.seed}.", "",
             f"| sectors | runs | short (> {SHORT_M * 100:.0f} cm before the body must stop) | long (> {LONG_M * 100:.0f} cm past it) | median shield - body where met, m |",
             "|---|---|---|---|---|"]
    for inc, e in errors.items():
        shield, body = np.array(e).T
        met = body < REACH_M - (BODY_CLEARANCE_M - DRONE_RADIUS_M) - 1e-9  # the sphere touched something within reach
        err = shield - body
        lines.append(f"| {scans[inc]} | {len(err)} ({int(met.sum())} meet something) | {100 * np.mean(err < -SHORT_M):.1f} % | "
                     f"{100 * np.mean(err[met] > LONG_M) if met.any() else 0:.1f} % of those | {np.median(err[met]) if met.any() else 0:+.3f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python scripts/obstacle_scan.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--houses", type=int_in(1, 200), default=5, help="training houses house_1 .. house_N (default %(default)s)")
    ap.add_argument("--poses", type=int_in(1, 10_000), default=60, help="random start poses per house (default %(default)s)")
    ap.add_argument("--increments", default="0,5", help="sector widths in deg, 0 = the view over 72 (perception's); default %(default)s")
    ap.add_argument("--slice-half-m", type=float_in(0.05, 1.0), default=LEVEL_SLICE_HALF_M,
                    help="how far above and below the camera a point counts (default %(default)s, the shield's level scan; "
                         "0.25: f_dist's, the scan until 2026-12-25)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the poses (default %(default)s)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "obstacle-scan.md", help="table (default %(default)s)")
    args = ap.parse_args(argv)
    try:
        increments = [float(x) for x in args.increments.split(",") if x]
    except ValueError:
        ap.error(f"--increments {args.increments!r}: comma-separated degrees, e.g. 0,5")
    if not increments or any(not (x == 0 or 1.0 <= x <= 5.0) for x in increments):
        ap.error(f"--increments {args.increments!r}: each 0 (the view over 72) or 1 to 5 deg, as OBSTACLE_DISTANCE allows")
    cam = CameraConfig()
    geo = DepthGeometry(cam.width_px, cam.height_px, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, cam.pitch_rad)
    names = {}
    for inc in increments:
        s = ObstacleScan(geo, increment_deg=inc or None)
        names[inc] = f"72 x {s.increment_deg:.2f} deg ({'the view' if s.angle_offset_deg else 'the circle'}, {int(s.known.sum())} known)"
    text = report(measure(args.houses, args.poses, increments, args.seed, args.slice_half_m), names, args)
    write_text(args.out, text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
