"""The stopping distance, the sector maths and flight control's shield against hand-worked cases, then through the stack."""

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agents.features import LEVEL_SLICE_HALF_M, DepthGeometry, ObstacleScan, forward_blocked
from aion_msgs import OBSTACLE_UNKNOWN_CM, Geofence, Header, ObstacleDistance
from services.shield import Pose, SeenSpace, Shield
from sim.clearance import (
    FORWARD_REACH_M,
    brake_distance_m,
    corridor_clearance_m,
    lag_step,
    stop_distance_m,
    sweep_distance_m,
    travel_m,
)
from sim.drone import MAX_ACCEL_XY_M_S2, TAU_XY_S

H = Header(0, 0, "test")


def lag_travel(v_cmd: float, v0: float, hold_s: float, dt: float = 1 / 2400) -> float:
    """The lag of sim.drone integrated step by step: v_cmd held, then zero until at rest."""
    v, x, t = v0, 0.0, 0.0
    while t < hold_s + 20 * TAU_XY_S:
        target = v_cmd if t < hold_s else 0.0
        dv = (target - v) * dt / TAU_XY_S
        dv = max(-MAX_ACCEL_XY_M_S2 * dt, min(MAX_ACCEL_XY_M_S2 * dt, dv))
        v += dv
        x += v * dt
        t += dt
    return x


def test_stopping_distance_by_hand():
    assert stop_distance_m(0.8) == pytest.approx(0.8 * 0.67)
    # above a * tau = 2.01 m/s the first part is flown at 3 m/s^2: (9 - 2.01^2) / 6 + 3 * 0.67^2
    assert stop_distance_m(3.0) == pytest.approx((9 - 2.01 ** 2) / 6 + 3 * 0.67 ** 2)
    assert travel_m(0.8, 0.8, 0.5) == pytest.approx(0.4 + 0.536)
    assert FORWARD_REACH_M == pytest.approx(1.056)


@pytest.mark.parametrize("v_cmd,v0", [(0.8, 0.0), (0.8, 0.8), (0.4, 0.8), (0.0, 0.8), (3.0, 0.0), (3.0, 3.0)])
def test_travel_matches_the_integrated_lag(v_cmd, v0):
    # the acceleration-limited cases are bounded from above (the shield must never under-estimate)
    exact = lag_travel(v_cmd, v0, 0.5)
    assert travel_m(v_cmd, v0, 0.5) == pytest.approx(exact, rel=0.01) if max(v_cmd, v0) < 2 else travel_m(v_cmd, v0, 0.5) >= exact * 0.99


def test_corridor_and_the_forward_guard_agree():
    assert corridor_clearance_m(np.array([1.0, 0.5]), np.array([0.1, 0.2])) == pytest.approx(1.0)  # 0.2 m aside is outside 0.15
    assert corridor_clearance_m(np.array([0.5]), np.array([0.2])) == math.inf
    wall = np.full(30, 1.0 / 3.0)  # a wall 1 m ahead in every sector (f_dist scaled by 3 m)
    assert forward_blocked(wall, 0.15, 1.06) and not forward_blocked(wall, 0.15, 0.9)


def test_sweep_distance_by_hand():
    pts = np.array([[0.5, 0.5], [2.0, 0.0], [-1.0, 0.0], [0.5, 1.5]])
    d = sweep_distance_m(pts, np.array([1.0, 0.0]), np.array([0.0, 1.0]))  # the unit square
    assert d == pytest.approx([0.0, 1.0, 1.0, 0.5])
    d = sweep_distance_m(np.array([[0.5, 0.3]]), np.zeros(2), np.array([0.0, 1.0]))  # no momentum: a segment
    assert d == pytest.approx([0.5])


def test_obstacle_scan_from_depth():
    geo = DepthGeometry(128, 128, 64.0, 64.0, 63.5, 63.5, 0.0)
    obstacles = ObstacleScan(geo)
    assert obstacles.increment_deg == pytest.approx(1.25) and obstacles.angle_offset_deg == pytest.approx(-44.375)  # 90 deg / 72
    scan = obstacles(np.full((128, 128), 2.0, np.float32), altitude_m=1.0)  # a wall 2 m ahead
    assert scan[35] == 200 and scan[36] == 200  # either side of the nose, inner edge on it
    assert scan[0] == math.floor(200 / math.cos(math.radians(43.75))) + 1 and (scan != OBSTACLE_UNKNOWN_CM).all()  # nearest pixel 0.35 deg in
    floor = obstacles(np.full((128, 128), 2.0, np.float32), altitude_m=0.2)
    assert floor[36] == 200  # the slice keeps the wall at the body's height, not only the floor
    pitched = ObstacleScan(DepthGeometry(128, 128, 64.0, 64.0, 63.5, 63.5, math.radians(30)))
    assert pitched.known.all() and pitched.increment_deg * 72 == pytest.approx(81.79, abs=0.01)  # at the body's height 90 deg narrows
    circle = ObstacleScan(geo, increment_deg=5.0)(np.full((128, 128), 2.0, np.float32), altitude_m=1.0)  # MAVLink's usual layout
    assert circle[0] == 200 and circle[1] == 200 and circle[2] == 201  # 2 / cos(2.5 deg) = 2.0019 m
    assert circle[9] == OBSTACLE_UNKNOWN_CM and circle[36] == OBSTACLE_UNKNOWN_CM and circle[71] == 200  # 45 deg half-seen; behind unseen
    assert ObstacleScan(pitched.geo, increment_deg=5.0).known.sum() == 15


def test_seen_space_ends_at_a_partial_scan_s_last_sector():
    """72 sectors of 1 deg centred on the nose see +-36 deg; bearings beyond are unseen, not wrapped round to a sector."""
    d = np.full(72, 1001, np.uint16)
    seen = SeenSpace([(ObstacleDistance(H, 1, 0, 0, d, 1.0, -35.5, 5, 1000), Pose(0, 0.0, 0.0, -1.0, 0.0, (0.0, 0.0, 0.0)))])
    ahead = lambda deg: np.array([[math.cos(math.radians(deg)), math.sin(math.radians(deg))]])  # noqa: E731
    assert seen.seen(ahead(0)) and seen.seen(ahead(35.9)) and seen.seen(ahead(-35.9))
    assert not seen.seen(ahead(36.6)) and not seen.seen(ahead(-36.6)) and not seen.seen(ahead(90)) and not seen.seen(ahead(180))


def test_would_collide_resimulates_without_moving_the_body():
    """0.1 m short of a wall: a held Forward (0.8 m/s for 0.5 s) reaches it, a turn in place or a short hold does not;
    0.25 m short, the hold does not, the stop after it does."""
    from sim.drone import TAU_XY_S, DynamicMotion
    from sim.envs import load_scene
    from sim.navgrid import NavGrid
    from sim.world import World

    scene = load_scene("Beechwood")
    world = World(scene)
    try:
        motion = DynamicMotion(world)
        grid = NavGrid.build(scene)
        start = grid.node_xyz(np.array([grid.start_nodes()[0]]))[0]
        for _ in range(3000):  # walk along +x until a wall is 0.1 m ahead (a house is less than 30 m across)
            if world.sphere_collides(start + [0.1, 0.0, 0.0]):
                break
            start = start + [0.01, 0.0, 0.0]
        motion.reset(start, 0.0)  # nose along +x
        assert motion.would_collide((0.8, 0.0, 0.0, 0.0), 0.5)
        assert not motion.would_collide((0.0, 0.0, 0.0, 0.5), 0.5)
        assert not motion.would_collide((0.8, 0.0, 0.0, 0.0), 0.05)
        assert np.allclose(motion.position_m, start) and motion.collisions == 0
        for _ in range(30):  # back off until the wall is 0.25 m ahead: from rest a hold flies 0.12 m, the stop after it 0.28 m more
            start = start - [0.01, 0.0, 0.0]
            if not world.sphere_collides(start + [0.25, 0.0, 0.0]):
                break
        motion.reset(start, 0.0)
        assert not motion.would_collide((0.8, 0.0, 0.0, 0.0), 0.5)
        assert motion.would_collide((0.8, 0.0, 0.0, 0.0), 0.5, coast_s=4 * TAU_XY_S)
    finally:
        world.close()


def scan_at(distance_cm: int, stamp_ns: int = 0) -> ObstacleDistance:
    d = np.full(72, OBSTACLE_UNKNOWN_CM, np.uint16)
    d[list(range(0, 9)) + list(range(64, 72))] = distance_cm
    return ObstacleDistance(H, 1, 0, stamp_ns, d, 5.0, 0.0, 5, 1000)


def shield_with(scan: ObstacleDistance | None, velocity=(0.0, 0.0, 0.0), yaw=0.0, down=-1.0, fence=None, t_ns=0, guide_deg=0.0) -> Shield:
    s = Shield(fence=fence, guide_deg=guide_deg)
    s.on_pose(Pose(t_ns, 0.0, 0.0, down, yaw, velocity))
    if scan is not None:
        s.on_scan(scan)
    return s


def wall_scan(wall_m: float, north_m: float, stamp_ns: int, half_fov_deg: float = 37.5) -> ObstacleDistance:
    """What the camera sees of a flat wall at north = ``wall_m`` from ``north_m``, nose north: each sector wholly
    in view at its nearest range, the rest unseen."""
    d = np.full(72, OBSTACLE_UNKNOWN_CM, np.uint16)
    for i in range(72):
        centre = i * 5.0 if i <= 36 else i * 5.0 - 360.0
        if abs(centre) + 2.5 <= half_fov_deg:
            d[i] = min(1001, int(100 * (wall_m - north_m) / math.cos(math.radians(max(0.0, abs(centre) - 2.5)))))
    return ObstacleDistance(H, 1, 0, stamp_ns, d, 5.0, 0.0, 5, 1000)


def fly_closed_loop(shield: Shield, scan_of, ref=(0.8, 0.0, 0.0, 0.0), seconds: float = 6.0, v0: float = 0.0):
    """The shield at 20 Hz over the lag of sim.drone integrated at 2400 Hz, flying north along a line, the asked
    ``ref`` every setpoint; ``scan_of(north_m, t_ns)`` is the camera's view then (None: no new frame). Returns
    (north, speed) at every setpoint and the kinds of intervention."""
    north, v, out, kinds = 0.0, v0, [], []
    for k in range(int(seconds * 20)):
        t_ns = int(k * 0.05e9)
        shield.on_pose(Pose(t_ns, north, 0.0, -1.0, 0.0, (v, 0.0, 0.0)))
        if (scan := scan_of(north, t_ns)) is not None:
            shield.on_scan(scan)
        flown, kind = shield.limit(ref, t_ns)
        kinds.append(kind)
        for _ in range(120):
            dv = (flown[0] - v) / 2400 / TAU_XY_S
            v += max(-MAX_ACCEL_XY_M_S2 / 2400, min(MAX_ACCEL_XY_M_S2 / 2400, dv))
            north += v / 2400
        out.append((north, v))
    return np.array(out), kinds


def test_brake_distance_matches_the_integrated_lag():
    assert brake_distance_m(0.8) == pytest.approx(0.8 * 0.67 - 0.8 * 0.67 * math.log(2.0))  # 0.165 m, a third of coasting
    for v0 in (0.3, 0.8, 2.5):  # the last one decelerates at the 3 m/s^2 limit first
        v, x = v0, 0.0
        while v > 0:
            v += max(-MAX_ACCEL_XY_M_S2 / 24000, (-0.8 - v) / 24000 / TAU_XY_S)
            x += max(v, 0.0) / 24000
        assert brake_distance_m(v0) == pytest.approx(x, rel=1e-3)
    p1, v1 = lag_step(np.array([0.8, 0.0]), np.zeros(2), 0.05)  # a tick of coasting
    assert p1[0] == pytest.approx(0.8 * 0.67 * (1 - math.exp(-0.05 / 0.67))) and v1[0] == pytest.approx(0.8 * math.exp(-0.05 / 0.67))


def test_shield_flies_as_asked_while_it_can_still_brake():
    # at rest half a metre from a wall: a tick of Forward and a brake cover 1.5 mm, so the Forward goes out unchanged
    assert shield_with(scan_at(50)).limit((0.8, 0.0, 0.0, 0.0), 0) == ((0.8, 0.0, 0.0, 0.0), None)
    # at 0.8 m/s: a tick (0.04 m) and the brake (0.165 m) reach 0.2 m, so the margin holds from 0.36 m on, not from 0.3 m
    assert shield_with(scan_at(40), velocity=(0.8, 0.0, 0.0)).limit((0.8, 0.0, 0.0, 0.0), 0) == ((0.8, 0.0, 0.0, 0.0), None)
    ref, kind = shield_with(scan_at(30), velocity=(0.8, 0.0, 0.0)).limit((0.8, 0.0, 0.0, 0.1), 0)
    assert kind == "stopped" and ref == pytest.approx((-0.8, 0.0, 0.0, 0.1))  # braking hard, still turning
    ref, kind = shield_with(scan_at(35), velocity=(0.8, 0.0, 0.0)).limit((0.8, 0.0, 0.0, 0.0), 0)
    assert kind == "clamped" and 0.0 < ref[0] < 0.8


def test_shield_brakes_momentum_whatever_is_asked():
    # a turn asked at 0.8 m/s, 0.3 m from the wall: the shield brakes; far from it, the turn goes out as asked
    ref, kind = shield_with(scan_at(30), velocity=(0.8, 0.0, 0.0)).limit((0.0, 0.0, 0.0, 0.4), 0)
    assert kind == "stopped" and ref[0] == pytest.approx(-0.8) and ref[3] == 0.4
    assert shield_with(scan_at(300), velocity=(0.8, 0.0, 0.0)).limit((0.0, 0.0, 0.0, 0.4), 0) == ((0.0, 0.0, 0.0, 0.4), None)
    # slow enough that a tick of the hardest brake would reverse it: just enough to be at rest at the next setpoint
    ref, _ = shield_with(scan_at(13), velocity=(0.02, 0.0, 0.0)).limit((0.8, 0.0, 0.0, 0.0), 0)
    decay = math.exp(-0.05 / TAU_XY_S)
    assert ref[0] == pytest.approx(-0.02 * decay / (1 - decay))


def test_reckless_forward_stops_short_of_a_wall_and_not_sooner():
    # Forward asked for 6 s toward a wall 1.5 m ahead, a new frame every 0.1 s: the body keeps the margin and comes to
    # rest within a few centimetres of it, not a stopping distance away
    track, kinds = fly_closed_loop(Shield(), lambda n, t: wall_scan(1.5, n, t) if t % int(0.1e9) == 0 else None)
    gap = 1.5 - track[:, 0]
    assert gap.min() >= 0.15 - 0.01 and gap[-1] <= 0.15 + 0.06 and abs(track[-1, 1]) < 0.02
    assert kinds[0] is None and {"clamped", "stopped"} & set(kinds)


def scan_of_points(points_ne: np.ndarray, north_m: float, east_m: float, stamp_ns: int, half_fov_deg: float = 37.5) -> ObstacleDistance:
    """What the camera, nose north at (north, east), sees of obstacle points: the nearest per 5 deg sector in view,
    no return (beyond the 10 m range) elsewhere in view, the rest unseen."""
    d = np.full(72, OBSTACLE_UNKNOWN_CM, np.uint16)
    centres = np.array([i * 5.0 if i <= 36 else i * 5.0 - 360.0 for i in range(72)])
    d[np.abs(centres) + 2.5 <= half_fov_deg] = 1001
    rel = points_ne - [north_m, east_m]
    bearing = np.degrees(np.arctan2(rel[:, 1], rel[:, 0]))  # clockwise from the nose
    for b, r in zip(bearing, np.linalg.norm(rel, axis=1), strict=True):
        i = int(np.rint(b / 5.0)) % 72
        if d[i] != OBSTACLE_UNKNOWN_CM:
            d[i] = min(d[i], int(100 * r))
    return ObstacleDistance(H, 1, 0, stamp_ns, d, 5.0, 0.0, 5, 1000)


def fly_past(shield: Shield, points_ne: np.ndarray, seconds: float = 4.0) -> tuple[np.ndarray, list]:
    """Forward asked at 20 Hz, nose north, over the lag of sim.drone in both axes, a frame every 0.1 s."""
    pos, v, track, kinds = np.zeros(2), np.zeros(2), [], []
    for k in range(int(seconds * 20)):
        t_ns = int(k * 0.05e9)
        shield.on_pose(Pose(t_ns, float(pos[0]), float(pos[1]), -1.0, 0.0, (float(v[0]), float(v[1]), 0.0)))
        if k % 2 == 0:
            shield.on_scan(scan_of_points(points_ne, float(pos[0]), float(pos[1]), t_ns))
        (fwd, left, _, _), kind = shield.limit((0.8, 0.0, 0.0, 0.0), t_ns)
        kinds.append(kind)
        ref = np.array([fwd, -left])  # nose north: forward is north, left is west
        for _ in range(120):
            dv = (ref - v) / 2400 / TAU_XY_S
            n = float(np.linalg.norm(dv))
            v = v + (dv if n <= MAX_ACCEL_XY_M_S2 / 2400 else dv / n * MAX_ACCEL_XY_M_S2 / 2400)
            pos = pos + v / 2400
            track.append(pos.copy())
    return np.array(track), kinds


def test_guidance_slides_past_a_door_jamb_that_a_slowing_shield_stops_at():
    # a jamb 0.6 m ahead reaching to 0.05 m right of the path (inside the 0.15 m margin), open space left of it:
    # turned up to 30 deg (PX4's CP_GUIDE_ANG), Forward slides past it and goes on; only slowed, it stops short
    jamb = np.array([[0.6, e] for e in np.linspace(0.05, 1.0, 40)])
    guided, kinds = fly_past(Shield(guide_deg=30.0), jamb)
    gaps = np.min(np.linalg.norm(guided[:, None, :] - jamb[None], axis=2), axis=1)
    assert gaps.min() >= 0.15 - 0.01 and guided[-1, 0] > 1.5 and "guided" in kinds
    stopped, kinds = fly_past(Shield(guide_deg=0.0), jamb)
    assert stopped[-1, 0] < 0.6 - 0.12 and "guided" not in kinds and {"clamped", "stopped"} & set(kinds)


def test_late_setpoints_lengthen_the_plan():
    # 0.8 m/s, 0.4 m from a wall: at 20 Hz a tick and the brake fit; after setpoints 0.2 s apart the shield plans
    # for one that late, and cuts the command
    s = shield_with(scan_at(40), velocity=(0.8, 0.0, 0.0))
    assert s.limit((0.8, 0.0, 0.0, 0.0), 0) == ((0.8, 0.0, 0.0, 0.0), None)
    for k in (1, 2):
        s.on_pose(Pose(int(k * 0.2e9), 0.0, 0.0, -1.0, 0.0, (0.8, 0.0, 0.0)))
        s.on_scan(scan_at(40, stamp_ns=int(k * 0.2e9)))
        ref, kind = s.limit((0.8, 0.0, 0.0, 0.0), int(k * 0.2e9))
    assert kind in ("clamped", "stopped") and ref[0] < 0.8


def test_shield_refuses_stale_and_unseen():
    assert shield_with(scan_at(300, stamp_ns=0), t_ns=int(0.6e9)).limit((0.8, 0, 0, 0), int(0.6e9))[1] == "stale"
    assert shield_with(None).limit((0.8, 0, 0, 0), 0) == ((0.0, 0.0, 0.0, 0.0), "stale")
    # the drone turned 90 deg since the capture: its nose points where the camera never looked
    s = Shield()
    s.on_pose(Pose(0, 0.0, 0.0, -1.0, 0.0, (0.0, 0.0, 0.0)))
    s.on_scan(scan_at(300))
    s.on_pose(Pose(int(0.1e9), 0.0, 0.0, -1.0, math.pi / 2, (0.0, 0.0, 0.0)))
    assert s.limit((0.8, 0, 0, 0), int(0.1e9)) == ((0.0, 0.0, 0.0, 0.0), "stopped")


def test_shield_remembers_what_it_saw_before_a_turn():
    # a wall 0.3 m north seen at t=0 while flying north at 0.8 m/s; turned to face east, the camera sees open space;
    # the remembered wall still brakes the slide north, and once that scan is memory_s old north is unseen space
    s = Shield(memory_s=0.5)
    s.on_pose(Pose(0, 0.0, 0.0, -1.0, 0.0, (0.8, 0.0, 0.0)))
    s.on_scan(scan_at(30, stamp_ns=0))
    s.on_pose(Pose(int(0.1e9), 0.0, 0.0, -1.0, math.pi / 2, (0.8, 0.0, 0.0)))
    s.on_scan(scan_at(300, stamp_ns=int(0.1e9)))
    ref, kind = s.limit((0.0, 0.8, 0.0, 0.0), int(0.1e9))
    assert kind == "stopped" and ref[1] == pytest.approx(-0.8)  # left is north now: braking against it
    s2 = Shield(memory_s=0.5, near_memory_s=0.0)
    s2.on_pose(Pose(0, 0.0, 0.0, -1.0, 0.0, (0.8, 0.0, 0.0)))
    s2.on_scan(scan_at(300, stamp_ns=0))
    s2.on_pose(Pose(int(0.1e9), 0.0, 0.0, -1.0, math.pi / 2, (0.8, 0.0, 0.0)))
    s2.on_scan(scan_at(300, stamp_ns=int(0.1e9)))
    assert s2.limit((0.0, 0.8, 0.0, 0.0), int(0.1e9)) == ((0.0, 0.8, 0.0, 0.0), None)  # remembered free: flown
    assert s2.limit((0.0, 0.8, 0.0, 0.0), int(0.55e9))[1] == "stopped"  # forgotten: momentum into unseen space brakes
    assert s2.limit((0.8, 0.0, 0.0, 0.0), int(0.61e9))[1] == "stale"  # the newest scan is over 0.5 s old
    s2.on_pose(Pose(int(0.56e9), 5.0, 0.0, -1.0, math.pi / 2, (0.0, 0.0, 0.0)))  # a reset: the map is another place's
    assert s2.limit((0.8, 0.0, 0.0, 0.0), int(0.56e9)) == ((0.0, 0.0, 0.0, 0.0), "stale")


def test_a_corner_out_of_view_is_still_avoided():
    # the Chemistry contact: a corner 0.19 m away 35 deg right of the nose (0.11 m aside of the path, inside the
    # body's margin), seen once, then out of the camera's view; Forward asked from rest
    def scan(north_m: float, stamp_ns: int) -> ObstacleDistance:
        d = scan_at(300, stamp_ns).distances_cm.copy()
        if stamp_ns == 0:
            d[7] = 19
        return ObstacleDistance(H, 1, 0, stamp_ns, d, 5.0, 0.0, 5, 1000)

    corner = np.array([0.19 * math.cos(math.radians(35)), 0.19 * math.sin(math.radians(35))])
    for memory_s, near_memory_s, kept in ((0.5, 0.0, False), (3.0, 0.0, True), (0.5, 30.0, True)):
        track, _ = fly_closed_loop(Shield(memory_s=memory_s, near_memory_s=near_memory_s), lambda n, t: scan(n, t) if t % int(0.1e9) == 0 else None,
                                   seconds=1.5)
        aside = np.hypot(track[:, 0] - corner[0], corner[1])
        assert (aside.min() >= 0.12) == kept  # remembered 3 s (or as a near point) the body never touches it; after PX4's 0.5 s it does


def test_near_points_outlast_the_memory_window_while_the_body_is_near():
    # a roll seen once 0.3 m ahead, then 10 s of scans from 0.15 m on that do not show it (out of the camera's sight
    # in the Table 5 case; here its sector reads free): the kept point still holds it, so a Forward stops
    def seen_from(north_m: float, stamp_ns: int, roll_cm: int | None) -> tuple[Pose, ObstacleDistance]:
        d = np.full(72, 1001, np.uint16)
        if roll_cm:
            d[35:37] = roll_cm
        return Pose(stamp_ns, north_m, 0.0, -1.0, 0.0, (0.0, 0.0, 0.0)), ObstacleDistance(H, 1, 0, stamp_ns, d, 1.136, -40.3, 5, 1000)

    def fly(s: Shield, sightings: list[tuple[float, int | None]]) -> int:
        for k, (north_m, roll_cm) in enumerate(sightings):
            pose, scan = seen_from(north_m, int(k * 0.1e9), roll_cm)
            s.on_pose(pose)
            s.on_scan(scan)
            s.limit((0.0, 0.0, 0.0, 0.0), pose.t_ns)
        return pose.t_ns

    for near_memory_s, roll_cm, stops in ((30.0, 30, True), (0.0, 30, False), (30.0, 75, False)):  # 0.75 m off: not near
        s = Shield(near_memory_s=near_memory_s)
        t_ns = fly(s, [(-0.15, roll_cm)] + [(0.0, None)] * 100)
        _, kind = s.limit((0.8, 0.0, 0.0, 0.0), t_ns)
        assert (kind in ("stopped", "clamped")) == stops, (near_memory_s, roll_cm, kind)
    s = Shield(near_memory_s=30.0)
    t_ns = fly(s, [(0.0, 30)] * 50)  # seen 50 times from one place: one point per cell
    assert 0 < len(s._near_points(t_ns, s.poses[-1])) <= 6
    assert len(s._near_points(t_ns + int(31e9), s.poses[-1])) == 0  # 30 s at most
    s = Shield(near_memory_s=30.0)
    fly(s, [(0.0, 30)] + [(0.1 * k, None) for k in range(1, 18)])  # flown on past the roll at 0.3 m: 1.7 m north
    assert len(s._near_points(int(1.8e9), s.poses[-1])) == 0  # over 1 m behind: dropped


def test_level_flight_reads_the_level_slice_and_climbs_the_band():
    """A seat 0.2 m under the camera, 0.1 m ahead: outside the level slice (the body, flying level, passes over it),
    inside the band: a Forward flies, a descent is held."""
    geo = DepthGeometry(128, 128, 64.0, 64.0, 63.5, 63.5, math.radians(30))
    f = geo.factors
    depth = np.full((128, 128), 9.0, np.float32)  # far, or under the floor
    seat = (f["up"] < 0) & (np.abs(np.arctan2(geo.rays[0], f["fwd"])) < 0.3)
    depth[seat] = np.minimum(9.0, 0.2 / -f["up"][seat])  # a plane 0.2 m under the camera
    level, band = ObstacleScan(geo, slice_half_m=LEVEL_SLICE_HALF_M), ObstacleScan(geo)
    assert level(depth, 1.0).min() > 100 and band(depth, 1.0).min() < 15
    s = Shield()
    s.on_pose(Pose(0, 0.0, 0.0, -1.0, 0.0, (0.0, 0.0, 0.0)))
    for scan, on in ((level, s.on_scan), (band, s.on_band_scan)):
        on(ObstacleDistance(H, 1, 0, 0, scan(depth, 1.0), scan.increment_deg, scan.angle_offset_deg, 5, 1000))
    assert s.limit((0.8, 0.0, 0.0, 0.0), 0) == ((0.8, 0.0, 0.0, 0.0), None)
    assert s.limit((0.0, 0.0, -0.15, 0.0), 0) == ((0.0, 0.0, 0.0, 0.0), "stopped")


def test_no_climb_or_descent_over_something_under_the_body():
    # a return 10 cm ahead, inside the body's footprint at some height the scan does not keep: no vertical motion
    assert shield_with(scan_at(10)).limit((0.0, 0.0, -0.15, 0.0), 0) == ((0.0, 0.0, 0.0, 0.0), "stopped")
    assert shield_with(scan_at(10)).limit((0.0, 0.0, 0.15, 0.2), 0) == ((0.0, 0.0, 0.0, 0.2), "stopped")
    assert shield_with(scan_at(50)).limit((0.0, 0.0, -0.15, 0.0), 0) == ((0.0, 0.0, -0.15, 0.0), None)


def test_the_fence_tops_out_under_a_door_lintel():
    # the Table 5 contacts at 2ceac1b: AION-g climbing in a doorway met the lintel (2.1 m), which the camera, 15 deg
    # above the horizon at most, never saw over the body; the sim's band ends the margin under it in a house
    from services.sim import altitude_band_m
    from sim.envs import load_scene

    house, room = load_scene("Ihlen"), load_scene("kitchen_1")
    assert house.headroom_m == pytest.approx(2.1) and room.headroom_m == room.ceiling_m
    assert altitude_band_m(house) == pytest.approx((0.3, 1.95)) and altitude_band_m(room) == pytest.approx((0.3, room.ceiling_m - 0.3))
    fence = Geofence(H, 1, -5.0, 5.0, -5.0, 5.0, *altitude_band_m(house))
    ref, kind = shield_with(scan_at(1001), fence=fence, down=-1.9).limit((0.0, 0.0, 0.15, 0.0), 0)
    assert kind == "fenced" and 0.0 <= ref[2] < 0.15 and 1.9 + ref[2] * 0.5 <= 1.95 + 1e-9  # held, then dropped, under 1.95


def test_geofence_box_and_band():
    fence = Geofence(H, 1, -1.0, 0.19, -5.0, 5.0, 0.3, 2.1)  # nothing seen; the fence 0.19 m ahead, between a tick's coast and brake
    ref, kind = shield_with(scan_at(1001), fence=fence, velocity=(0.8, 0.0, 0.0)).limit((0.8, 0, 0, 0), 0)  # and a Forward's
    assert kind == "fenced" and 0.0 < ref[0] < 0.8
    ref, kind = shield_with(scan_at(1001), fence=Geofence(H, 1, -1.0, 0.1, -5.0, 5.0, 0.3, 2.1), velocity=(0.8, 0.0, 0.0)).limit((0.8, 0, 0, 0), 0)
    assert kind == "fenced" and ref[0] == pytest.approx(-0.8)
    assert shield_with(scan_at(1001), down=-2.0, fence=fence).limit((0, 0, 0.15, 0), 0) == ((0, 0, 0.15, 0), None)
    ref, kind = shield_with(scan_at(1001), down=-2.05, fence=fence).limit((0, 0, 0.15, 0), 0)
    assert kind == "fenced" and ref[2] == pytest.approx(0.05 / 0.5)
    outside = Shield(fence=fence)
    outside.on_pose(Pose(0, 3.0, 0.0, -1.0, 0.0, (0.0, 0.0, 0.0)))
    assert outside.limit((0.8, 0, 0.15, 0.4), 0) == ((0.0, 0.0, 0.0, 0.0), "fenced")


@pytest.mark.parametrize("ref", [(math.nan, 0, 0, 0), (0, 0, math.inf, 0), (5.0, 0, 0, 0), (0, 0, 0, -3.0)])
def test_bad_setpoints_get_a_hover(ref):
    assert shield_with(scan_at(300)).limit(ref, 0) == ((0.0, 0.0, 0.0, 0.0), "bad_input")


# -- through the running stack ------------------------------------------------------------------------------------

ROOT = Path(__file__).resolve().parent.parent


def run_stack(tmp_path, *args):
    from services.common import free_port

    out = subprocess.run([sys.executable, "-m", "services.run_stack", "--impl", "reckless", "--episodes", "1", "--out", str(tmp_path),
                          "--ns", f"shield{os.getpid()}", "--zenoh-port", str(free_port()), "--mavlink-port", str(free_port()), *args],
                         capture_output=True, text=True, timeout=400, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout, json.loads((tmp_path / "summary.json").read_text()), json.loads((tmp_path / "episodes.json").read_text())["episodes"]


@pytest.mark.parametrize("backend", ["pymavlink", pytest.param("mavsdk", marks=pytest.mark.slow)])
def test_reckless_forward_never_touches_a_wall_with_the_shield(tmp_path, backend):
    """Always Forward for 12 s (up to 9.6 m in a house a few metres across): the shield stops it short, on either backend."""
    stdout, summary, rows = run_stack(tmp_path, "--max-steps", "24", "--flight-backend", backend, "--record")
    assert "shield on: interventions" in stdout
    from aion_msgs import VelocitySetpoint
    from services.recording import messages

    recorded = [r.msg for r in messages(next((tmp_path / "logs").glob("recording-*.mcap"))) if isinstance(r.msg, VelocitySetpoint)]
    assert {"clamped", "stopped"} & {sp.shield for sp in recorded}  # each intervention is in the recording, beside what was asked
    assert any(sp.shield and sp.asked_forward_m_s > sp.forward_m_s for sp in recorded)
    assert rows[0]["collisions"] == 0 and rows[0]["path_m"] > 0.3, rows  # it flew, and stopped short
    hits = summary["interventions"]
    assert hits["clamped"] + hits["stopped"] > 0 and hits["bad_input"] == 0, hits
    assert summary["vehicle"]["obstacle_distances"] > 0  # OBSTACLE_DISTANCE reached the vehicle over MAVLink
    assert 0 < hits["vetoes"] <= hits["clamped"] + hits["stopped"] and 0 <= hits["needless_vetoes"] <= hits["false_vetoes"] <= hits["vetoes"], hits
    assert "false vetoes" in stdout  # the sim re-simulated each veto's asked setpoint


@pytest.mark.slow
def test_reckless_forward_collides_without_the_shield(tmp_path):
    stdout, summary, rows = run_stack(tmp_path, "--max-steps", "24", "--shield", "off")
    assert "shield off" in stdout and rows[0]["collisions"] > 0, rows


@pytest.mark.parametrize("backend", ["pymavlink", pytest.param("mavsdk", marks=pytest.mark.slow)])
def test_geofence_holds_a_policy_that_climbs_and_flies_on(tmp_path, backend):
    """Forward and Ascend in turn toward a configured fence 1.5 m around the start and 0.3 m above it (Ihlen, seed 7:
    5.9 m clear ahead, so the fence, not a wall, is what stops it)."""
    from aion_msgs import Action, EpisodeCommand, Health, Telemetry
    from aion_msgs import keys as K
    from services.common import Node, ServiceConfig
    from services.stack import Stack, StackSpec
    from sim.drone import ASCEND, FORWARD
    from sim.envs import load_scene
    from sim.navgrid import NavGrid

    grid = NavGrid.build(load_scene("Ihlen"))
    nodes = grid.start_nodes()
    x, y, z = grid.node_xyz(np.array([nodes[np.random.default_rng(7).integers(len(nodes))]]))[0]  # as services.sim draws it
    n0, e0 = float(x), float(-y)
    fence = f"{n0 - 1.5},{n0 + 1.5},{e0 - 1.5},{e0 + 1.5},0.3,{z + 0.3}"
    spec = StackSpec(log_dir=tmp_path / "logs", extra={"flight_control": ["--backend", backend, "--fence", fence]})
    with Stack(spec) as st:
        pilot = Node("policy", ServiceConfig(instance="policy-fence", ns=spec.ns, connect=spec.endpoint, log_level="WARNING"))
        try:
            pilot.ready()
            time.sleep(1.0)
            ack = st.command(EpisodeCommand(header=st.node.header("cmd"), command="reset", scene_id="Ihlen", target_class="Laptop", seed=7, max_steps=200))
            tel = st.node.subscribe(K.telemetry(spec.ns), Telemetry, latest=False)
            health = st.node.subscribe(K.health("flight_control", "*", spec.ns), Health, latest=False)
            t_end, seen, last, i = time.monotonic() + 10.0, [], None, 0
            while time.monotonic() < t_end:
                i += 1
                pilot.publish(K.actions(spec.ns), Action(header=pilot.header("action"), episode_id=ack.episode_id, action=FORWARD if i % 10 < 5 else ASCEND,
                                                         policy="fence", frame_seq=i, frame_stamp_ns=0))
                time.sleep(0.1)
                seen += tel.poll()
                last = (health.poll() or [last])[-1]
        finally:
            pilot.close()
    assert seen and last is not None
    assert max(abs(t.north_m - n0) for t in seen) <= 1.5 + 0.02 and max(abs(t.east_m - e0) for t in seen) <= 1.5 + 0.02
    assert max(float(np.hypot(t.north_m - n0, t.east_m - e0)) for t in seen) > 1.2  # it flew up to the fence
    assert max(t.altitude_m for t in seen) <= z + 0.3 + 0.02 and max(t.altitude_m for t in seen) > z + 0.15
    assert last.counters["shield_fenced"] > 0 and min(t.collisions for t in seen) == 0
