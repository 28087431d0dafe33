"""f_map: an egocentric top-down memory of what the drone has seen and where it has been (not in the paper).

Why: the imitated explorer copies its teacher about 70 % of the time, and a
quarter of its misses are turns the wrong way (scripts/label_confusion.py):
its teacher chooses which side to explore from a map, and one camera view does
not show which side is unexplored. This map rebuilds that from the drone's own
sensing: each depth image is cast over the floor plan (sim.metrics.RayCaster,
the rays FCR is counted on), placed by the drone's odometry (the pose relative
to where the episode started, as a PX4 EKF's local position gives it; never the
simulator's free-space map; ``Odometry`` can make it drift). The policy sees a window around the drone, its
nose up, of three layers:

- seen: floor a camera ray passed over within 3 m (what FCR counts, as far as the drone knows);
- obstacle: depth hits within the f_dist height slice of the flight altitude;
- visited: cells the drone has flown through.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from sim.drone import wrap_rad
from sim.metrics import RayCaster

from .features import GROUND_EPS_M, SLICE_HALF_M

MAP_CELL_M = 0.25
MAP_CELLS = 48
"""The window is MAP_CELLS x MAP_CELLS cells of MAP_CELL_M (12 m across), the drone at its centre."""
WORLD_CELLS = 200
"""The scratch map around the start: 50 m across, larger than any house; what falls outside is dropped."""
LAYERS = ("seen", "obstacle", "visited")
SEEN, OBSTACLE, VISITED = range(len(LAYERS))


def reads_map(policy: object) -> bool:
    """Whether a policy's network takes f_map, so its env must be AionFeatures(memory=True)."""
    return "f_map" in getattr(policy, "keys", ())


class EgoMap:
    """The world-frame scratch map of one episode and its egocentric window (see the module docstring)."""

    def __init__(self, caster: RayCaster, cell_m: float = MAP_CELL_M, window: int = MAP_CELLS, world: int = WORLD_CELLS) -> None:
        self.caster, self.cell_m, self.window, self.world = caster, cell_m, window, world
        self.grid = np.zeros((world, world, len(LAYERS)), dtype=np.uint8)
        """[iy, ix, layer], 1 where the layer holds."""
        self.origin_m = np.zeros(2)

    def reset(self, position_m: np.ndarray) -> None:
        """A new episode: an empty map centred on the start."""
        self.grid[:] = 0
        self.origin_m = np.asarray(position_m[:2], dtype=np.float64) - self.world * self.cell_m / 2

    def _mark(self, xy: np.ndarray, layer: int) -> None:
        ij = np.floor((xy - self.origin_m) / self.cell_m).astype(np.int64)
        ok = ((ij >= 0) & (ij < self.world)).all(axis=1)
        self.grid[ij[ok, 1], ij[ok, 0], layer] = 1

    def update(self, position_m: np.ndarray, yaw_rad: float, depth_m: np.ndarray) -> None:
        """Add one depth image taken at this pose (position x, y, altitude in m; yaw in rad)."""
        track, hits, up_m = self.caster.cast(position_m, yaw_rad, depth_m)
        self._mark(track, SEEN)
        in_slice = (np.abs(up_m) <= SLICE_HALF_M) & (position_m[2] + up_m > GROUND_EPS_M)
        self._mark(hits[in_slice], OBSTACLE)
        self._mark(np.asarray(position_m[:2], dtype=np.float64)[None], VISITED)

    def egocentric(self, position_m: np.ndarray, yaw_rad: float) -> np.ndarray:
        """(layer, row, col) uint8 window: the drone at the centre, its nose towards row 0, its left towards col 0."""
        c = (self.window - 1) / 2.0
        cos, sin = math.cos(yaw_rad), math.sin(yaw_rad)
        gx, gy = (np.asarray(position_m[:2]) - self.origin_m) / self.cell_m - 0.5  # pixel centres sit at +0.5
        # window (col, row) -> world grid (ix, iy): forward = c - row, left = c - col, in cells
        m = np.array([[sin, -cos, gx - sin * c + cos * c], [-cos, -sin, gy + cos * c + sin * c]], dtype=np.float64)
        out = cv2.warpAffine(self.grid, m, (self.window, self.window), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        return np.ascontiguousarray(out.transpose(2, 0, 1))


class Odometry:
    """The pose the map is placed by: the true motion between two frames, each step's move and turn off by
    a seeded random fraction ``drift`` (1 sigma) of the step, so the error grows along the path as dead
    reckoning's does; the heading also wanders by ``drift`` rad per metre flown. Altitude is kept (a range
    finder). drift 0: the true pose relative to the start."""

    def __init__(self, drift: float = 0.0) -> None:
        if not drift >= 0.0:
            raise ValueError(f"odometry drift {drift}: must be >= 0 (a fraction of each step, 0 = exact)")
        self.drift = drift
        self.rng = np.random.default_rng(0)
        self.true_m, self.true_yaw = np.zeros(3), 0.0
        self.est_m, self.est_yaw = np.zeros(3), 0.0

    def reset(self, position_m: np.ndarray, yaw_rad: float, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 7])  # its own stream beside the detector's noise
        self.true_m, self.true_yaw = np.array(position_m, dtype=np.float64), float(yaw_rad)
        self.est_m, self.est_yaw = self.true_m.copy(), self.true_yaw

    def update(self, position_m: np.ndarray, yaw_rad: float) -> tuple[np.ndarray, float]:
        """The estimated (position, yaw) after the drone moved to this true pose."""
        if not self.drift:
            return np.array(position_m, dtype=np.float64), float(yaw_rad)
        step = np.array(position_m, dtype=np.float64) - self.true_m
        c, s = math.cos(self.true_yaw), math.sin(self.true_yaw)
        fwd, left = c * step[0] + s * step[1], -s * step[0] + c * step[1]  # the move in the body frame
        turn = wrap_rad(float(yaw_rad) - self.true_yaw)
        dist = math.hypot(fwd, left)
        fwd, left = fwd + self.rng.normal(0.0, self.drift * dist), left + self.rng.normal(0.0, self.drift * dist)
        turn += self.rng.normal(0.0, self.drift * (abs(turn) + dist))
        c, s = math.cos(self.est_yaw), math.sin(self.est_yaw)
        self.est_m = self.est_m + np.array([c * fwd - s * left, s * fwd + c * left, step[2]])
        self.est_yaw = wrap_rad(self.est_yaw + turn)
        self.true_m, self.true_yaw = np.array(position_m, dtype=np.float64), float(yaw_rad)
        return self.est_m.copy(), self.est_yaw
