"""Depth and box features of AION (paper Sec. III-C, docs/reference.md section 2).

Camera frame is OpenCV's (x right, y down, z forward); the body frame is
FLU. ``pitch_rad`` > 0 tilts the camera down. Sector 0 of ``f_dist`` is the
left edge of the field of view, sector N-1 the right edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from aion_msgs import obstacle_sector
from sim.clearance import BODY_CLEARANCE_M, corridor_clearance_m

N_SECTORS = 30
DIST_MAX_M = 3.0
SLICE_HALF_M = 0.25
GROUND_EPS_M = 0.05
ROI_MIN_M, ROI_MAX_M = 2.0, 10.0
ROI_QUANTILE = 0.65
ROI_MIN_AREA = 0.01
ROI_DEPTH_SCALE_M = 10.0
FAR_M = 20.0
"""Invalid depth (NaN, inf, <= 0) is replaced by this far value, as the reference does."""

NO_ROI = (-1.0, -1.0, -1.0)
NO_RANGE_M = -1.0
"""target_range_m when no target box is detected."""
MAX_RANGE_M = 50.0
"""target_range_m's upper bound (a finite observation space): beyond any indoor range; the simulator's far
plane (20 m) along its widest ray stays under 36 m."""


@dataclass(frozen=True)
class DepthGeometry:
    """Per-camera constants for back-projection, computed once."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    pitch_rad: float
    n_sectors: int = N_SECTORS

    @cached_property
    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """(x/z, y/z) of every pixel in the camera frame."""
        u = (np.arange(self.width_px, dtype=np.float32) - self.cx_px) / self.fx_px
        v = (np.arange(self.height_px, dtype=np.float32) - self.cy_px) / self.fy_px
        return np.broadcast_to(u[None, :], (self.height_px, self.width_px)), np.broadcast_to(v[:, None], (self.height_px, self.width_px))

    @cached_property
    def hfov_rad(self) -> float:
        return 2.0 * math.atan((self.width_px / 2.0) / self.fx_px)

    @cached_property
    def horizon_v_px(self) -> float:
        """Image row where points at the flight altitude far ahead project."""
        return self.cy_px - self.fy_px * math.tan(self.pitch_rad)

    @cached_property
    def factors(self) -> dict[str, np.ndarray]:
        """Per-pixel multipliers of depth: body forward, up and horizontal range.

        The camera only pitches about its x axis, so a pixel's azimuth and the
        ratios forward/depth, up/depth, range/depth are fixed per pixel."""
        ru, rv = self.rays
        cp, sp = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        fwd = (cp - rv * sp).astype(np.float32)
        up = (-sp - rv * cp).astype(np.float32)
        rho = np.hypot(fwd, ru).astype(np.float32)
        half = self.hfov_rad / 2
        sector = np.floor((np.arctan2(ru, fwd) + half) / (2 * half) * self.n_sectors).astype(np.int64)
        ok = (fwd > 0) & (sector >= 0) & (sector < self.n_sectors)
        sector = np.where(ok, sector, self.n_sectors)  # n_sectors = "outside the scan"
        order = np.argsort(sector.ravel(), kind="stable")
        counts = np.bincount(sector.ravel(), minlength=self.n_sectors + 1)
        return {"fwd": fwd, "up": up, "rho": rho, "order": order, "counts": counts}

    @cached_property
    def ray_scale(self) -> np.ndarray:
        """Per pixel, 3D range / depth: sqrt(1 + (x/z)^2 + (y/z)^2)."""
        ru, rv = self.rays
        return np.sqrt(1.0 + ru * ru + rv * rv).astype(np.float32)

    @staticmethod
    def valid_depth(depth_m: np.ndarray) -> np.ndarray:
        return np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, FAR_M).astype(np.float32)


def f_dist(geo: DepthGeometry, depth_m: np.ndarray, altitude_m: float, z: np.ndarray | None = None) -> np.ndarray:
    """Laser-scan-like minimum horizontal range per sector, clipped at 3 m, divided by 3.
    Sectors run left to right across the image; AION's public code runs them right to left (the same values
    reversed, checked on rendered depth images): reverse one to compare with the other (docs/reference.md section 2).
    ``z``: ``geo.valid_depth(depth_m)`` when the caller already has it."""
    z = geo.valid_depth(depth_m) if z is None else z
    f = geo.factors
    up = z * f["up"]
    keep = (np.abs(up) <= SLICE_HALF_M) & (altitude_m + up > GROUND_EPS_M)
    counts = f["counts"][: geo.n_sectors]
    in_scan = f["order"][: int(counts.sum())]  # pixels sorted by sector, outside-FOV ones dropped
    rho = np.where(keep, z * f["rho"], DIST_MAX_M).ravel()[in_scan]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out = np.full(geo.n_sectors, DIST_MAX_M, dtype=np.float32)
    has = counts > 0
    out[has] = np.minimum.reduceat(rho, starts[has])
    return np.minimum(out, DIST_MAX_M) / np.float32(DIST_MAX_M)  # ranges are >= 0 already


HELD_BACK = "forward_held_back"
"""Observation key the stack adds (policy --shield-aware): 1 when flight control's shield held the last action, a
Forward, back (services.policy.HELD_BACK_SHARE). Not a feature of training: a trained seat masks Forward on it (agents.aion_policy)."""


def held_back(obs: dict[str, np.ndarray]) -> bool:
    """Whether the stack says the last Forward did not fly: the view is then what it was, and a greedy policy would ask
    the same Forward again (traced on the validation houses: 45 stopped Forwards in a row)."""
    flag = obs.get(HELD_BACK)
    return flag is not None and bool(flag[0] > 0)


def forward_blocked(f_dist_scaled: np.ndarray, half_width_m: float, ahead_m: float, hfov_rad: float = math.pi / 2) -> bool:
    """Whether the scan (f_dist as the policy sees it, ranges / DIST_MAX_M) has a return inside the corridor
    ``half_width_m`` either side of the body's path over the next ``ahead_m`` straight on. Each sector is
    placed at its edge nearest dead ahead, the conservative reading of its minimum range. ``hfov_rad``: the
    field of view f_dist was cut from (DepthGeometry.hfov_rad; 90 degrees for sim.world.CameraConfig's default)."""
    n = len(f_dist_scaled)
    edges = np.linspace(-hfov_rad / 2, hfov_rad / 2, n + 1)
    lo, hi = edges[:-1], edges[1:]
    inner = np.where(lo * hi < 0, 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    rho = np.asarray(f_dist_scaled, dtype=np.float64) * DIST_MAX_M
    hit = rho < DIST_MAX_M * (1 - 1e-6)  # a sector at the clip saw nothing
    return corridor_clearance_m((rho * np.cos(inner))[hit], (rho * np.sin(inner))[hit], half_width_m) < ahead_m


def f_roi(geo: DepthGeometry, depth_m: np.ndarray, altitude_m: float, z: np.ndarray | None = None) -> np.ndarray:
    """Farthest open region: [dx, dy, mean depth / 10, H], or [-1, -1, -1, H] when none.

    dx, dy are the signed offsets of the ROI box centre from the image point
    of the flight-altitude horizon straight ahead, as fractions of the image
    width/height (clipped to [-1, 1]); 0 means dead ahead at this altitude.
    """
    z = geo.valid_depth(depth_m) if z is None else z
    f = geo.factors
    ground = altitude_m + z * f["up"] <= GROUND_EPS_M
    dimg = np.where(ground, np.float32(0.0), z * f["fwd"])
    blurred = cv2.medianBlur(dimg, 5)
    valid = (blurred >= ROI_MIN_M) & (blurred <= ROI_MAX_M)
    if not valid.any():
        return np.array([*NO_ROI, altitude_m], dtype=np.float32)
    vals = blurred[valid]
    k = int(ROI_QUANTILE * (len(vals) - 1))
    thr = np.partition(vals, k)[k]
    mask = (valid & (blurred > thr)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return np.array([*NO_ROI, altitude_m], dtype=np.float32)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = stats[best, cv2.CC_STAT_AREA]
    if area < ROI_MIN_AREA * geo.width_px * geo.height_px:
        return np.array([*NO_ROI, altitude_m], dtype=np.float32)
    x, y, w, h = (stats[best, i] for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
    u_c, v_c = x + (w - 1) / 2.0, y + (h - 1) / 2.0
    dx = min(max((u_c - geo.cx_px) / geo.width_px, -1.0), 1.0)
    dy = min(max((v_c - geo.horizon_v_px) / geo.height_px, -1.0), 1.0)
    mean_depth = float(blurred[labels == best].mean())
    return np.array([dx, dy, min(mean_depth / ROI_DEPTH_SCALE_M, 1.0), altitude_m], dtype=np.float32)


def target_range_m(geo: DepthGeometry, z: np.ndarray, box: np.ndarray | None) -> float:
    """Median 3D range (m, from the camera) of the valid-depth pixels inside the detected pixel box
    (x0, y0, x1, y1), or NO_RANGE_M: how far the detection is, which a range stop compares with the
    success distance (agents.aion_policy). The median holds while the object fills most of its box, whatever
    the background or an occluder at the edges reads; ``z`` is ``geo.valid_depth(depth_m)``, so invalid depth reads far."""
    if box is None:
        return NO_RANGE_M
    x0, y0 = max(int(box[0]), 0), max(int(box[1]), 0)
    x1, y1 = min(math.ceil(box[2]), geo.width_px), min(math.ceil(box[3]), geo.height_px)
    if x1 <= x0 or y1 <= y0:
        return NO_RANGE_M
    return min(float(np.median(z[y0:y1, x0:x1] * geo.ray_scale[y0:y1, x0:x1])), MAX_RANGE_M)


def bbox_from_mask(mask: np.ndarray, altitude_m: float) -> np.ndarray:
    """[cx, cy, w, h, area ratio, H] of the box around ``mask`` (all normalised), zeros when empty."""
    if not mask.any():
        return np.array([0, 0, 0, 0, 0, altitude_m], dtype=np.float32)
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return bbox_feature(cols[0], rows[0], cols[-1] + 1, rows[-1] + 1, mask.shape[1], mask.shape[0], altitude_m)


def bbox_feature(x0: float, y0: float, x1: float, y1: float, width: int, height: int, altitude_m: float) -> np.ndarray:
    """f_bbox from pixel box corners (x1, y1 exclusive)."""
    w = (x1 - x0) / width
    h = (y1 - y0) / height
    cx = (x0 + x1) / 2 / width
    cy = (y0 + y1) / 2 / height
    return np.array([cx, cy, w, h, w * h, altitude_m], dtype=np.float32)


OBSTACLE_MIN_INCREMENT_DEG = 1.0
"""OBSTACLE_DISTANCE's finest sector (aion_msgs.ObstacleDistance.increment_deg)."""
OBSTACLE_MIN_CM, OBSTACLE_MAX_CM = 5, 1000
"""The depth camera's near plane (sim.world.CameraConfig, 5 cm) and the range the scan reports out to (10 m)."""


LEVEL_SLICE_HALF_M = BODY_CLEARANCE_M
"""A point farther above or below the camera than the shield's margin (the body's 0.12 m radius and 3 cm) is one the
body cannot meet flying level. f_dist's 0.25 m slice made the shield stop short of where the collision sphere must in
8.2 % of straight runs, this one in 5.0 % (scripts/obstacle_scan.py --slice-half-m), as often 2 cm too long (4.4 %)."""


class ObstacleScan:
    """Depth -> MAVLink OBSTACLE_DISTANCE sectors (body FRD, clockwise): the nearest horizontal range per sector of
    the points in a slice (within ``slice_half_m`` of the camera's height, the floor excluded; f_dist's by default). The 72 sectors
    span the view at the body's height, centred on the nose (``increment_deg``, ``angle_offset_deg``; the message
    allows any increment from 1 deg, as MAVLink's increment_f does): 1.14 deg each for the 30 deg pitched camera.
    5 deg sectors round the circle knew 15 of 72 and put each return anywhere across 5 deg, so the shield stopped
    short of where the body could fly in 13.9 % of straight runs against 8.2 % (scripts/obstacle_scan.py; chosen on
    validation, docs/stack.md). Sectors beyond the view are OBSTACLE_UNKNOWN_CM, which flight control's shield
    treats as unseen space, as it does any bearing outside the span."""

    def __init__(self, geo: DepthGeometry, bins: int = 72, increment_deg: float | None = None, slice_half_m: float = SLICE_HALF_M) -> None:
        """``increment_deg``: the sector width (default: the view over ``bins``); 72 x 5 deg is the whole circle with
        sector 0 on the nose, MAVLink's usual layout (scripts/obstacle_scan.py compares the two). ``slice_half_m``:
        how far above and below the camera a point counts (LEVEL_SLICE_HALF_M: what level flight can meet)."""
        self.geo, self.bins, self.slice_half_m = geo, bins, slice_half_m
        f = geo.factors
        ru, _ = geo.rays
        azimuth_deg = np.degrees(np.arctan2(ru, f["fwd"])).ravel()
        # at the body's height the view is narrower than hfov when the camera pitches: atan(tan(hfov/2) cos(pitch))
        half_fov_deg = math.degrees(math.atan(math.tan(geo.hfov_rad / 2) * math.cos(geo.pitch_rad)))
        inc = self.increment_deg = increment_deg or max(OBSTACLE_MIN_INCREMENT_DEG, 2 * half_fov_deg / bins)
        self.angle_offset_deg = 0.0 if bins * inc >= 360.0 - 1e-6 else -(bins - 1) / 2 * inc
        centres = np.mod(self.angle_offset_deg + np.arange(bins) * inc + 180.0, 360.0) - 180.0
        self.known = np.abs(centres) + inc / 2 <= half_fov_deg + 1e-6
        bin_ = obstacle_sector(azimuth_deg, self.angle_offset_deg, inc)
        self.ahead = (f["fwd"] > 0).ravel() & (bin_ < bins)
        self.bin = np.minimum(bin_, bins - 1)

    def __call__(self, depth_m: np.ndarray, altitude_m: float) -> np.ndarray:
        """uint16 cm per sector (OBSTACLE_UNKNOWN_CM unseen, OBSTACLE_MAX_CM + 1 seen free)."""
        z = self.geo.valid_depth(depth_m)
        f = self.geo.factors
        up = z * f["up"]
        keep = ((np.abs(up) <= self.slice_half_m) & (altitude_m + up > GROUND_EPS_M)).ravel() & self.ahead
        rho_cm = (z * f["rho"]).ravel()[keep] * 100.0
        near = np.full(self.bins, OBSTACLE_MAX_CM + 1.0)
        np.minimum.at(near, self.bin[keep], rho_cm)
        out = np.clip(np.floor(near), OBSTACLE_MIN_CM, OBSTACLE_MAX_CM + 1)
        return np.where(self.known, out, 65535).astype(np.uint16)
