"""Episode metrics: SR, SPL, CR and FCR (paper Sec. IV, docs/reference.md section 5)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .navgrid import STEP_M, NavGrid
from .world import CameraConfig

CR_DEFINITION = (
    "CR (collision rate) = collisions / move actions x 100 %, where a move action is Ascend, Descend or "
    "Forward and a collision is a move that could not be made (discrete mode) or a contact that began "
    "during the action's hold (dynamic mode)."
)
SPL_DEFINITION = (
    "SPL = mean over episodes of S_i * l_i / max(p_i, l_i); l_i is the true geodesic over the 0.15 m action "
    "lattice from the start to the nearest pose from which Done succeeds, p_i the path flown."
)
FCR_DEFINITION = (
    "FCR = observed free-space cells / all free-space cells of the top-down 0.15 m occupancy map; a cell is "
    "observed when a camera ray passes over it inside the frustum, in line of sight and within 3 m."
)
COVERAGE_RANGE_M = 3.0


@dataclass(frozen=True)
class EpisodeRecord:
    success: bool
    shortest_path_m: float
    path_length_m: float
    collisions: int
    move_steps: int
    fcr: float | None = None


def success_rate(records: Sequence[EpisodeRecord]) -> float:
    return 100.0 * float(np.mean([r.success for r in records])) if records else math.nan


def spl(records: Sequence[EpisodeRecord]) -> float:
    """Anderson et al. 2018; an episode starting inside the success region has l = 0 and counts S."""
    vals = []
    for r in records:
        if not r.success:
            vals.append(0.0)
        elif r.shortest_path_m <= 0.0:
            vals.append(1.0)
        else:
            vals.append(r.shortest_path_m / max(r.path_length_m, r.shortest_path_m))
    return 100.0 * float(np.mean(vals)) if vals else math.nan


def collision_rate(records: Iterable[EpisodeRecord]) -> float:
    recs = list(records)
    moves = sum(r.move_steps for r in recs)
    return 100.0 * sum(r.collisions for r in recs) / moves if moves else 0.0


def summarize(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    out = {"episodes": float(len(records)), "sr": success_rate(records), "spl": spl(records), "cr": collision_rate(records)}
    f = [r.fcr for r in records if r.fcr is not None]
    if f:
        out["fcr"] = 100.0 * float(np.mean(f))
    return out


class Pinhole(Protocol):
    """What a ray caster needs of a camera: sim.world.CameraConfig, or agents.features.DepthGeometry from a frame's intrinsics."""

    @property
    def width_px(self) -> int: ...
    @property
    def height_px(self) -> int: ...
    @property
    def fx_px(self) -> float: ...
    @property
    def fy_px(self) -> float: ...
    @property
    def cx_px(self) -> float: ...
    @property
    def cy_px(self) -> float: ...
    @property
    def pitch_rad(self) -> float: ...


class RayCaster:
    """Camera rays of a subsampled pixel grid, cast from a pose over the floor plan: what the camera saw
    from above, for the coverage map FCR counts and for a drone's own memory map (agents.memory)."""

    def __init__(self, camera: Pinhole, stride_u: int = 4, stride_v: int = 8, step_m: float = STEP_M / 2) -> None:
        us = np.arange(stride_u // 2, camera.width_px, stride_u)
        vs = np.arange(stride_v // 2, camera.height_px, stride_v)
        self._uv = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2)
        # unit-depth camera rays (OpenCV frame) for the sampled pixels
        self._rays = np.stack(
            [(self._uv[:, 0] - camera.cx_px) / camera.fx_px, (self._uv[:, 1] - camera.cy_px) / camera.fy_px, np.ones(len(self._uv))], axis=1
        )
        self._fracs = np.arange(step_m, COVERAGE_RANGE_M + 1e-9, step_m)
        self._pitch = camera.pitch_rad

    def cast(self, position_m: np.ndarray, yaw_rad: float, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y) world points every ``step_m`` along each ray's horizontal track, up to its hit and
        COVERAGE_RANGE_M (line of sight); the (x, y) and height above the camera (m) of each hit within range."""
        d = depth_m[self._uv[:, 1], self._uv[:, 0]].astype(np.float64)
        hit = np.isfinite(d)
        d = np.where(hit, d, COVERAGE_RANGE_M)
        pts_c = self._rays * d[:, None]  # hit points, camera frame
        # camera (x right, y down, z fwd) -> body FLU with pitch down, then world by yaw
        cp, sp = math.cos(self._pitch), math.sin(self._pitch)
        fwd = pts_c[:, 2] * cp - pts_c[:, 1] * sp
        up = -pts_c[:, 2] * sp - pts_c[:, 1] * cp
        left = -pts_c[:, 0]
        horiz = np.hypot(fwd, left)
        rng3 = np.sqrt(horiz**2 + up**2)
        cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
        dx, dy = cy * fwd - sy * left, sy * fwd + cy * left
        dir_xy = np.stack([dx, dy], axis=1) / np.maximum(rng3, 1e-9)[:, None]
        t = self._fracs[None, :]
        valid = t <= np.minimum(rng3, COVERAGE_RANGE_M)[:, None]
        track = np.stack([(position_m[0] + dir_xy[:, 0:1] * t)[valid], (position_m[1] + dir_xy[:, 1:2] * t)[valid]], axis=1)
        near = hit & (rng3 <= COVERAGE_RANGE_M)
        hits = np.stack([position_m[0] + dx[near], position_m[1] + dy[near]], axis=1)
        return track, hits, up[near]


class CoverageMap:
    """Top-down coverage for FCR, updated from each depth image by ray marching (RayCaster)."""

    def __init__(self, grid: NavGrid, camera: CameraConfig, stride_u: int = 4, stride_v: int = 8, step_m: float = STEP_M / 2) -> None:
        self.grid = grid
        self.free = grid.horizontal_free()
        self.observed = np.zeros_like(self.free)
        self.caster = RayCaster(camera, stride_u, stride_v, step_m)

    def reset(self) -> None:
        self.observed[:] = False

    def update(self, position_m: np.ndarray, yaw_rad: float, depth_m: np.ndarray) -> None:
        track = self.caster.cast(position_m, yaw_rad, depth_m)[0]
        ix = np.round((track[:, 0] - self.grid.origin[0]) / STEP_M).astype(int)
        iy = np.round((track[:, 1] - self.grid.origin[1]) / STEP_M).astype(int)
        ok = (ix >= 0) & (ix < self.grid.nx) & (iy >= 0) & (iy < self.grid.ny)
        self.observed[iy[ok], ix[ok]] = True
        # the cell under the drone is observed too
        ix0 = int(round((position_m[0] - self.grid.origin[0]) / STEP_M))
        iy0 = int(round((position_m[1] - self.grid.origin[1]) / STEP_M))
        if 0 <= ix0 < self.grid.nx and 0 <= iy0 < self.grid.ny:
            self.observed[iy0, ix0] = True

    def observed_free_m2(self) -> float:
        """Area of the free space seen so far (the numerator of FCR, in m^2)."""
        return float((self.observed & self.free).sum()) * STEP_M**2

    def fcr(self) -> float:
        n = int(self.free.sum())
        return float((self.observed & self.free).sum()) / n if n else 0.0
