"""Flight control's safety shield: every setpoint is limited so the drone can stop short of what the depth camera
saw, stays inside the geofence, and is never malformed, whatever the policy asks.

PX4's own collision prevention (CP_DIST, src/lib/collision_prevention/CollisionPrevention.cpp) acts in Position
mode only, never in Offboard, so an offboard policy is protected here, between it and MAVLink, or not at all.
As PX4 does there, it keeps an obstacle map from OBSTACLE_DISTANCE sectors, allows no motion when the newest data
is older than a timeout (RANGE_STREAM_TIMEOUT_US, 0.5 s: ``max_age_s``), and refuses motion toward space it has no
data for (CP_GO_NO_DATA = 0). PX4's map is body-frame and each sector expires after that timeout, which suits a
360 deg sensor; the camera here sees +-37.5 deg, so a corner passed within half a second is forgotten while
still beside the body (a contact in Chemistry did exactly that: seen 0.19 m away at 35 deg, out of view as the
drone crept on, forgotten 0.5 s later, met at 77 deg). Each scan stays for ``memory_s`` where it was captured,
placed by the vehicle's own odometry, and the map is every scan of that window: 3 s by default, chosen on the
validation houses, where 0.5 s (PX4's) and 1.5 s each left two side contacts with corners out of view and 3 s
none (docs/stack.md); the scenes are static and the odometry exact, so an old scan is no less true. A drone that
creeps in place for longer forgets what it passed: in Table 5 (2ceac1b) one grazed a toilet-paper roll 52 deg
right of its nose, 0.12 m off, seen last when it was at the view's edge and out of the camera's sight since (at
that height the pitched camera sees past 46 deg only lower down). So the points a scan saw within
NEAR_CAPTURE_M of the body can be kept for ``near_memory_s`` while the body stays within NEAR_KEEP_M of them. Off by
default: on the validation houses 30 s of them (with one 0.25 m scan) lost an episode and added vetoes, nearly all
needless, as whole scans kept 30 s (keyframes, until 2026-12-25) had (docs/stack.md).

Flight control asks at every setpoint (20 Hz), so the shield plans one setpoint period ahead (the longest recent
interval between setpoints, when a loaded host stretches them), not a whole action hold: the commanded velocity is
flown until the next setpoint (the vehicle's velocity-tracking lag, sim.clearance), then the vehicle brakes at
its hardest, a reference of BRAKE_M_S against the motion (0.165 m from a Forward's
speed, against 0.536 m for letting go). The largest fraction of the command whose plan keeps ``margin_m`` from
every obstacle point, stays in seen space and inside the fence is flown; when even a hover's plan does not, the
shield brakes now. Planning the hold instead (as this module did until 2026-12-24) vetoed Forwards half a metre
from anything, most of them needless: the drone can brake later than it can coast to rest. Like PX4, which slows
by ``MPC_XY_P * distance`` with a ``v * (CP_DELAY + data age)`` lead, it acts on the vehicle's velocity; unlike
PX4 it moves each scan by the odometry since its capture and asks the vehicle's own tracking model where the
body can still stop.

PX4 also turns a blocked setpoint up to CP_GUIDE_ANG toward free space (_adaptSetpointDirection); ``guide_deg`` does
that here, off by default: on the validation houses it won as many episodes as it lost and most of its turns were of
setpoints that would have touched nothing (docs/stack.md).

Horizontal motion is planned against perception's level scans (points within 0.15 m of the camera's height: what
level flight can meet), climb and descent against its band scans (0.25 m): one 0.25 m scan for both stopped the
shield short of where the body could fly in 8.2 % of straight runs against 5.0 % (docs/stack.md).
The camera sees 90 degrees ahead at the body's height; above and below the body it sees nothing, so climb and
descent are held inside the geofence's altitude band instead (the simulator's: the floor's margin, and the
ceiling's or the lowest door lintel's, since the camera never sees a lintel over the body: three Table 5 contacts at
2ceac1b were the goal seat climbing in a doorway).
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from aion_msgs import OBSTACLE_UNKNOWN_CM, SHIELD_KINDS, Geofence, ObstacleDistance, obstacle_sector
from sim.clearance import BODY_CLEARANCE_M, FORWARD_REACH_M, brake_distance_m, lag_step, sweep_distance_m
from sim.drone import ACTION_HOLD_S, FORWARD_M_S, TAU_XY_S, TAU_Z_S, VERTICAL_M_S, YAW_RATE_RAD_S
from sim.world import DRONE_RADIUS_M

log = logging.getLogger("aion.shield")

KINDS = SHIELD_KINDS
"""Interventions, most severe last (aion_msgs.SHIELD_KINDS)."""
LIMITS = (FORWARD_M_S, FORWARD_M_S, VERTICAL_M_S, YAW_RATE_RAD_S)
"""The largest |forward|, |left|, |up| (m/s) and |yaw rate| (rad/s) an action asks for (sim.drone, paper Sec. V)."""
SEARCH_STEPS = 8
"""Bisection steps on the fraction of the commanded horizontal velocity: 1/256 of it, 1.6 mm of a Forward's hold."""
BRAKE_M_S = FORWARD_M_S
"""How hard the shield brakes: a reference this fast against the motion (2.4 m/s^2 from a Forward's speed, under the
acceleration limit)."""
GAP_WINDOW = 40
"""Setpoint intervals the horizon looks back over: 2 s at 20 Hz."""
MIN_SPEED_M_S = 0.02
"""A horizontal setpoint slower than this is none: the search's last steps only creep."""
TELEPORT_M = 1.0
"""A jump between two odometry samples longer than this is a reset, not flight (0.8 m/s at 50 Hz is 1.6 cm)."""
FLOOR_ALT_M = BODY_CLEARANCE_M
"""Without a geofence, descent stops this far above the floor."""
GUIDE_DEG = 30.0
"""How far left or right of a command the shield turns it when asked to guide: PX4's CP_GUIDE_ANG default
(src/lib/collision_prevention/collisionprevention_params.c), which _adaptSetpointDirection uses to guide through gaps."""
GUIDE_LOOKAHEAD_M = FORWARD_REACH_M
"""How far ahead guidance compares directions: what one Forward's hold and coast cover."""
GUIDE_STEP_DEG = 5.0
"""The directions tried: PX4's collision-prevention bins (BIN_SIZE, 5 deg)."""
NEAR_CAPTURE_M = 0.5
"""A scan's points this near the body when captured are kept past ``memory_s``: what a creeping drone can meet."""
NEAR_KEEP_M = 1.0
"""A kept point leaves the map once the body is this far from it (under a Forward's reach, 1.06 m)."""
NEAR_CELL_M = 0.01
"""Kept points are merged to the newest one per cell of this size: at 20 Hz a hovering drone sees the same points."""


@dataclass
class Pose:
    """The vehicle's odometry as flight control received it (stack clock)."""

    t_ns: int
    north_m: float
    east_m: float
    down_m: float
    yaw_rad: float
    """Clockwise from north."""
    velocity_ned_m_s: tuple[float, float, float]


def valid_setpoint(ref: tuple[float, float, float, float]) -> bool:
    """Finite and within what an action asks for (LIMITS)."""
    return len(ref) == 4 and all(math.isfinite(v) and abs(v) <= lim * (1 + 1e-6) for v, lim in zip(ref, LIMITS, strict=True))


def rotate_flu(forward_m_s: float, left_m_s: float, turn_rad: float) -> tuple[float, float]:
    """A body-frame horizontal velocity turned ``turn_rad`` counter-clockwise (to the left)."""
    c, s = math.cos(turn_rad), math.sin(turn_rad)
    return forward_m_s * c - left_m_s * s, forward_m_s * s + left_m_s * c


def body_to_ned(forward_m_s: float, left_m_s: float, yaw_rad: float) -> np.ndarray:
    """Body FLU (forward, left) -> (north, east) for a NED yaw (clockwise from north)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([forward_m_s * c + left_m_s * s, forward_m_s * s - left_m_s * c])


def scan_points_ned(scan: ObstacleDistance, at: Pose) -> np.ndarray:
    """The scan's obstacles as (north, east) points: each sector with a return, at its range, on its two edges
    and its centre (perception's 1.14 deg sectors: 3 cm apart at 3 m; 5 deg ones 0.13 m, under the body's width),
    seen from the capture pose."""
    d = scan.distances_cm.astype(np.float64)
    hit = (d < scan.max_distance_cm + 1) & (d != OBSTACLE_UNKNOWN_CM)
    idx = np.nonzero(hit)[0]
    if not len(idx):
        return np.zeros((0, 2))
    centre = np.radians(scan.angle_offset_deg + idx * scan.increment_deg)
    half = math.radians(scan.increment_deg) / 2
    angles = np.concatenate([centre - half, centre, centre + half]) + at.yaw_rad
    r = np.tile(d[idx] / 100.0, 3)
    return np.stack([at.north_m + r * np.cos(angles), at.east_m + r * np.sin(angles)], axis=1)


class SeenSpace:
    """The map's scans as arrays: whether points lie in a sector some scan has data for is one vectorized look-up
    (each point's bearing from every capture pose, rounded to that scan's sector)."""

    def __init__(self, scans: list[tuple[ObstacleDistance, Pose]]) -> None:
        self.origin_ned_m = np.array([[at.north_m, at.east_m] for _, at in scans]).reshape(-1, 2)
        self.yaw_rad = np.array([at.yaw_rad for _, at in scans])
        self.offset_deg = np.array([scan.angle_offset_deg for scan, _ in scans])
        self.increment_deg = np.array([scan.increment_deg for scan, _ in scans])
        self.known = np.array([scan.distances_cm != OBSTACLE_UNKNOWN_CM for scan, _ in scans]).reshape(len(scans), -1)

    def seen(self, points_ned: np.ndarray) -> bool:
        """Whether every point lies in a sector that at least one of the scans has data for; a bearing past a
        scan's last sector (one that spans less than the circle) is outside it."""
        rel = points_ned[None] - self.origin_ned_m[:, None]
        bearing_deg = np.degrees(np.arctan2(rel[..., 1], rel[..., 0]) - self.yaw_rad[:, None])
        idx = obstacle_sector(bearing_deg, self.offset_deg[:, None], self.increment_deg[:, None])
        n = self.known.shape[1]
        inside = idx < n
        known = np.take_along_axis(self.known, np.minimum(idx, n - 1), axis=1) & inside
        return bool(known.any(axis=0).all())


def free_run_m(points_m: np.ndarray, heading: np.ndarray, margin_m: float, cap_m: float) -> float:
    """How far the body's centre can go straight along the unit ``heading`` before coming within ``margin_m`` of a
    point (relative to it), up to ``cap_m``; 0 when one is already that near ahead of it."""
    if not len(points_m):
        return cap_m
    along = points_m @ heading
    across = np.abs(points_m[:, 0] * heading[1] - points_m[:, 1] * heading[0])
    ahead = (across < margin_m) & (along > -margin_m)
    if not ahead.any():
        return cap_m
    hits = along[ahead] - np.sqrt(margin_m ** 2 - across[ahead] ** 2)
    return float(min(cap_m, max(0.0, hits.min())))


def largest_fraction(ok: Callable[[float], bool]) -> float:
    """The largest fraction in [0, 1] of the commanded velocity that ``ok`` accepts (ok grows monotonically
    safer as the fraction falls); 0 when even none of it is (the momentum alone is too much)."""
    if ok(1.0):
        return 1.0
    if not ok(0.0):
        return 0.0
    lo, hi = 0.0, 1.0
    for _ in range(SEARCH_STEPS):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


class Shield:
    """Limits each setpoint (forward, left, up, yaw rate; body FLU, m/s and rad/s) and says which kind of
    intervention, if any, it made."""

    def __init__(self, margin_m: float = BODY_CLEARANCE_M, max_age_s: float = 0.5, hold_s: float = ACTION_HOLD_S,
                 fence: Geofence | None = None, memory_s: float = 3.0, setpoint_s: float = 0.05, delay_s: float = 0.0,
                 guide_deg: float = 0.0, near_memory_s: float = 0.0) -> None:
        """``setpoint_s``: the setpoint period; ``delay_s``: the odometry's age on arrival and the vehicle's reaction;
        ``guide_deg``: how far the shield may turn a command's direction past an obstacle (0: never; GUIDE_DEG is PX4's);
        ``near_memory_s``: how long points seen within NEAR_CAPTURE_M stay in the map (0: none, the map is ``memory_s``
        alone)."""
        self.margin_m, self.max_age_ns, self.hold_s, self.setpoint_s = margin_m, int(max_age_s * 1e9), hold_s, setpoint_s
        self.delay_s = delay_s
        steps = int(guide_deg // GUIDE_STEP_DEG)
        self.guide_offsets_rad = sorted((math.radians(k * GUIDE_STEP_DEG) for k in range(-steps, steps + 1) if k), key=abs)
        self.gaps_s: deque[float] = deque(maxlen=GAP_WINDOW)
        """The intervals between the latest setpoints: a loaded host stretches them, and a setpoint is flown until the next."""
        self._last_t_ns: int | None = None
        self.memory_ns = int(max(memory_s, max_age_s) * 1e9)
        self.configured_fence = fence
        self.fence: Geofence | None = fence
        self.scans: deque[ObstacleDistance] = deque(maxlen=256)
        """Recent scans of the level slice, oldest first; those within ``memory_s`` of the setpoint form the obstacle map."""
        self.band_scans: deque[ObstacleDistance] = deque(maxlen=256)
        """The same of the wider band (perception's obstacles_band), which climb and descent are held by; none: the level map."""
        self.poses: deque[Pose] = deque(maxlen=1024)
        self._placed: dict[int, tuple[Pose, np.ndarray]] = {}
        """Per level scan (by capture stamp), the odometry nearest its capture and its points, once no later sample can be nearer."""
        self._band_placed: dict[int, tuple[Pose, np.ndarray]] = {}
        self.near_ns = int(near_memory_s * 1e9)
        self.near_ned = np.zeros((0, 2))
        self.near_stamp_ns = np.zeros(0, np.int64)
        """Points placed within NEAR_CAPTURE_M of their capture pose (north, east) and their capture stamps."""
        self._logged: set[str] = set()

    def on_scan(self, scan: ObstacleDistance) -> None:
        if not self.scans or scan.frame_stamp_ns > self.scans[-1].frame_stamp_ns:
            self.scans.append(scan)

    def on_band_scan(self, scan: ObstacleDistance) -> None:
        if not self.band_scans or scan.frame_stamp_ns > self.band_scans[-1].frame_stamp_ns:
            self.band_scans.append(scan)

    def _map(self, t_ns: int, band: bool = False) -> list[tuple[ObstacleDistance, Pose, np.ndarray]]:
        """The level (or ``band``) scans no older than ``memory_s`` at ``t_ns``, each with the odometry nearest its
        capture and its points (scan_points_ned); none at all when the newest is older than ``max_age_s`` (stale: no
        horizontal motion)."""
        scans, cache = (self.band_scans, self._band_placed) if band else (self.scans, self._placed)
        if not scans or t_ns - scans[-1].frame_stamp_ns > self.max_age_ns:
            return []
        kept = []
        for scan in scans:
            if t_ns - scan.frame_stamp_ns > self.memory_ns:
                continue
            if (placed := cache.get(scan.frame_stamp_ns)) is None:
                at = self._pose_at(scan.frame_stamp_ns)
                if at is None or abs(at.t_ns - scan.frame_stamp_ns) > self.max_age_ns:
                    continue
                placed = (at, scan_points_ned(scan, at))
                if self.poses[-1].t_ns >= scan.frame_stamp_ns:  # odometry arrives in time order: none later is nearer
                    cache[scan.frame_stamp_ns] = placed
                    if not band:
                        self._remember_near(scan.frame_stamp_ns, *placed)
            kept.append((scan, *placed))
        if len(cache) > 2 * len(scans):
            oldest = scans[0].frame_stamp_ns
            for k in [k for k in cache if k < oldest]:
                del cache[k]
        if not kept or kept[-1][0] is not scans[-1]:
            return []
        return kept

    def _remember_near(self, stamp_ns: int, at: Pose, points: np.ndarray) -> None:
        """Adds the scan's points within NEAR_CAPTURE_M of its capture pose to the kept points (newest per cell)."""
        if not self.near_ns or not len(points):
            return
        near = points[np.hypot(points[:, 0] - at.north_m, points[:, 1] - at.east_m) <= NEAR_CAPTURE_M]
        pts = np.concatenate([near, self.near_ned])
        stamps = np.concatenate([np.full(len(near), stamp_ns, np.int64), self.near_stamp_ns])
        _, first = np.unique(np.floor(pts / NEAR_CELL_M).astype(np.int64), axis=0, return_index=True)
        self.near_ned, self.near_stamp_ns = pts[first], stamps[first]

    def _near_points(self, t_ns: int, now: Pose) -> np.ndarray:
        """The kept points no older than ``near_memory_s`` and within NEAR_KEEP_M of the body (the rest dropped)."""
        keep = ((t_ns - self.near_stamp_ns <= self.near_ns)
                & (np.hypot(self.near_ned[:, 0] - now.north_m, self.near_ned[:, 1] - now.east_m) <= NEAR_KEEP_M))
        self.near_ned, self.near_stamp_ns = self.near_ned[keep], self.near_stamp_ns[keep]
        return self.near_ned

    def on_geofence(self, fence: Geofence) -> None:
        """The scene's fence, unless one was configured."""
        if self.configured_fence is None:
            self.fence = fence

    def on_pose(self, pose: Pose) -> None:
        last = self.poses[-1] if self.poses else None
        if last is not None and math.hypot(pose.north_m - last.north_m, pose.east_m - last.east_m) > TELEPORT_M:
            self.scans.clear()  # an episode reset moved the vehicle: the map belongs to another place
            self.band_scans.clear()
            self._placed.clear()
            self._band_placed.clear()
            self.near_ned, self.near_stamp_ns = np.zeros((0, 2)), np.zeros(0, np.int64)
            self.poses.clear()
            self.gaps_s.clear()
        self.poses.append(pose)

    def _pose_at(self, t_ns: int) -> Pose | None:
        """The odometry sample nearest ``t_ns`` (samples arrive in time order)."""
        if not self.poses:
            return None
        i = bisect.bisect_left(self.poses, t_ns, key=lambda p: p.t_ns)
        return min((self.poses[j] for j in (i - 1, i) if 0 <= j < len(self.poses)), key=lambda p: abs(p.t_ns - t_ns))

    def limit(self, ref: tuple[float, float, float, float], t_ns: int) -> tuple[tuple[float, float, float, float], str | None]:
        """The setpoint to fly and the intervention made (None: flown as asked)."""
        if self._last_t_ns is not None and t_ns > self._last_t_ns:
            self.gaps_s.append(min((t_ns - self._last_t_ns) / 1e9, self.max_age_ns / 1e9))  # a stream that stopped is not a gap
        self._last_t_ns = t_ns
        if not valid_setpoint(ref):
            self._log_once("bad_input", f"setpoint {ref} is not finite or exceeds {LIMITS}: hovering")
            return (0.0, 0.0, 0.0, 0.0), "bad_input"
        fwd, left, up, yaw_rate = ref
        now = self.poses[-1] if self.poses else None
        if now is None:
            return ((0.0, 0.0, 0.0, yaw_rate), "stale") if (fwd, left, up) != (0.0, 0.0, 0.0) else (ref, None)
        if self._breached(now):
            self._log_once("fenced", f"outside the geofence at north {now.north_m:.2f} east {now.east_m:.2f} altitude {-now.down_m:.2f} m: holding")
            return (0.0, 0.0, 0.0, 0.0), "fenced"
        placed = self._map(t_ns)
        scans = [(scan, at) for scan, at, _ in placed]
        here = np.array([now.north_m, now.east_m])
        points = np.concatenate([self._near_points(t_ns, now), *(pts for _, _, pts in placed)]) - here
        band = self._map(t_ns, band=True) if self.band_scans else placed
        up_ok, up_kind = self._vertical(up, now, np.concatenate([np.zeros((0, 2)), *(pts for _, _, pts in band)]) - here)
        (fwd_ok, left_ok), xy_kind = self._horizontal(fwd, left, now, t_ns, scans, points)
        kinds = [k for k in (up_kind, xy_kind) if k]
        kind = max(kinds, key=KINDS.index) if kinds else None
        return (fwd_ok, left_ok, up_ok, yaw_rate), kind

    def _breached(self, now: Pose) -> bool:
        f = self.fence
        return f is not None and not (f.north_min_m <= now.north_m <= f.north_max_m and f.east_min_m <= now.east_m <= f.east_max_m
                                      and f.alt_min_m - 0.05 <= -now.down_m <= f.alt_max_m + 0.05)

    def _vertical(self, up_m_s: float, now: Pose, obstacles: np.ndarray) -> tuple[float, str | None]:
        """Climb or descent such that, held for the hold and then dropped, the body stays in the altitude band; none
        while the band's map holds an obstacle under the body's footprint: its slice reaches 0.25 m above and below
        the camera (a climb or descent covers up to 0.11 m in an action) and keeps no height, so a seat or a shelf
        there may be what the body would meet (a reckless descent onto a sofa in Beechwood did)."""
        if up_m_s == 0.0:
            return 0.0, None
        if len(obstacles) and float(np.linalg.norm(obstacles, axis=1).min()) < self.margin_m:
            return 0.0, "stopped"
        alt = -now.down_m
        lo, hi = (self.fence.alt_min_m, self.fence.alt_max_m) if self.fence else (FLOOR_ALT_M, math.inf)
        coast = -now.velocity_ned_m_s[2] * TAU_Z_S  # + up
        room = (hi - alt - coast) if up_m_s > 0 else (alt - lo + coast)
        allowed = max(0.0, room / self.hold_s)
        if allowed >= abs(up_m_s):
            return up_m_s, None
        return math.copysign(allowed, up_m_s), "fenced"

    def _horizontal(self, fwd: float, left: float, now: Pose, t_ns: int, scans: list[tuple[ObstacleDistance, Pose]],
                    obstacles: np.ndarray) -> tuple[tuple[float, float], str | None]:
        """Forward and left such that, flown until the next setpoint and then braked to rest, the body keeps
        ``margin_m`` from every obstacle point (``obstacles``: the map's, relative to the body), stays in seen space
        and inside the fence; a brake when not even a hover does (the drone already moves too fast to stop later)."""
        v0 = np.array(now.velocity_ned_m_s[:2])
        speed0 = float(np.linalg.norm(v0))
        if fwd == 0.0 and left == 0.0 and speed0 < MIN_SPEED_M_S:
            return (0.0, 0.0), None
        if not scans:
            return (0.0, 0.0), ("stale" if (fwd, left) != (0.0, 0.0) else None)
        # until the next setpoint (as late as one came lately), from the odometry's time
        horizon_s = max([self.setpoint_s, *self.gaps_s]) + self.delay_s + max(0.0, (t_ns - now.t_ns) / 1e9)
        v_cmd = body_to_ned(fwd, left, now.yaw_rad)
        here = np.array([now.north_m, now.east_m])
        reachable = (speed0 + float(np.linalg.norm(v_cmd))) * horizon_s + brake_distance_m(max(speed0, float(np.linalg.norm(v_cmd)))) + self.margin_m
        near = obstacles[np.linalg.norm(obstacles, axis=1) < reachable]  # no fraction of the command gets near the rest
        seen = SeenSpace(scans)

        def plan(v: np.ndarray) -> np.ndarray:
            """The corners of the tick's parallelogram (v0 h, v h), where the tick ends, and where the brake from there
            comes to rest; relative to the body."""
            p1, v1 = lag_step(v0, v, horizon_s)
            speed1 = float(np.linalg.norm(v1))
            brake = v1 / speed1 * brake_distance_m(speed1) if speed1 > 1e-6 else np.zeros(2)
            return np.array([v0 * horizon_s, v * horizon_s, p1, p1 + brake])

        def clear(v: np.ndarray) -> bool:
            corners = plan(v)
            if len(near) and min(float(sweep_distance_m(near, corners[0], corners[1]).min()),
                                 float(sweep_distance_m(near - corners[2], corners[3] - corners[2], np.zeros(2)).min())) < self.margin_m:
                return False
            # a hover's drift may reach the margin's slack (3 cm) into unseen space (braking the last millimetres of a
            # turn's drift protects nothing); a command may not, or it could creep on without end
            slack_m = self.margin_m - DRONE_RADIUS_M if not v.any() else 1e-3
            moved = np.linalg.norm(corners, axis=1) > slack_m
            return not moved.any() or seen.seen(here + corners[moved])

        def fenced_in(v: np.ndarray) -> bool:
            return self._inside_box(here + plan(v))

        def scale_of(ok: Callable[[np.ndarray], bool], v: np.ndarray) -> float:
            return largest_fraction(lambda f: ok(v * f))

        hover = np.zeros(2)
        hover_clear = clear(hover)
        if not (hover_clear and fenced_in(hover)):  # coasting one more tick is already too far: brake now
            return self._brake(v0, now.yaw_rad), ("stopped" if not hover_clear else "fenced")
        if fwd == 0.0 and left == 0.0:
            return (0.0, 0.0), None
        proposed = self._turn(v_cmd, obstacles) if self.guide_offsets_rad else 0.0
        for turn in dict.fromkeys((proposed, 0.0)):  # the turned command; the asked one when that cannot move
            fwd_try, left_try = rotate_flu(fwd, left, turn)
            v_try = body_to_ned(fwd_try, left_try, now.yaw_rad)
            by_obstacles, by_fence = scale_of(clear, v_try), scale_of(fenced_in, v_try)
            if min(by_obstacles, by_fence) * float(np.linalg.norm(v_try)) >= MIN_SPEED_M_S:
                break
        fraction = min(by_obstacles, by_fence)
        if fraction >= 1.0:
            return (fwd_try, left_try), ("guided" if turn else None)
        if fraction * float(np.linalg.norm(v_try)) < MIN_SPEED_M_S:
            fraction = 0.0
        kind = "fenced" if by_fence <= by_obstacles else ("clamped" if fraction > 0 else "stopped")
        return (fwd_try * fraction, left_try * fraction), kind

    def _turn(self, v_cmd_ned: np.ndarray, obstacles: np.ndarray) -> float:
        """PX4's _adaptSetpointDirection (src/lib/collision_prevention/CollisionPrevention.cpp): within ``guide_deg``
        of a command, the direction with the most room along it: the straight run free of the margin, up to
        GUIDE_LOOKAHEAD_M, times the cosine of the turn (nearest first on a tie). Radians counter-clockwise; 0 while
        the command itself has that room. A Forward past a door jamb or the edge of a table thus slides on, as an
        unshielded body does along what it touches, instead of stopping and being asked again and again."""
        heading = v_cmd_ned / float(np.linalg.norm(v_cmd_ned))
        best, best_room = 0.0, free_run_m(obstacles, heading, self.margin_m, GUIDE_LOOKAHEAD_M)
        if best_room >= GUIDE_LOOKAHEAD_M:
            return 0.0
        for offset in self.guide_offsets_rad:
            c, s = math.cos(offset), math.sin(offset)  # counter-clockwise in FLU is clockwise in NED
            room = free_run_m(obstacles, np.array([[c, s], [-s, c]]) @ heading, self.margin_m, GUIDE_LOOKAHEAD_M) * c
            if room > best_room + 1e-3:
                best, best_room = offset, room
        return best

    def _brake(self, v0_ned: np.ndarray, yaw_rad: float) -> tuple[float, float]:
        """The body-frame reference that stops the drone hardest without reversing it: against the motion at
        BRAKE_M_S, or, once a tick of that would overshoot, just enough to be at rest at the next setpoint."""
        speed = float(np.linalg.norm(v0_ned))
        if speed < 1e-6:
            return (0.0, 0.0)
        decay = math.exp(-self.setpoint_s / TAU_XY_S)
        ref = -v0_ned / speed * min(BRAKE_M_S, speed * decay / (1.0 - decay))
        fwd, left = body_to_ned(float(ref[0]), float(ref[1]), yaw_rad)  # the FLU <-> NED reflection is its own inverse
        return (float(fwd), float(left))

    def _inside_box(self, points_ned: np.ndarray) -> bool:
        f = self.fence
        if f is None:
            return True
        n, e = points_ned[:, 0], points_ned[:, 1]
        return bool(np.all((n >= f.north_min_m) & (n <= f.north_max_m) & (e >= f.east_min_m) & (e <= f.east_max_m)))

    def _log_once(self, kind: str, text: str) -> None:
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning("shield: %s (further ones of this kind are only counted)", text)
