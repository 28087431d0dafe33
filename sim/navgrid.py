"""The free-space lattice of the discrete actions, geodesics and coverage.

Nodes sit every 0.15 m (one Forward/Ascend/Descend step) in x, y and z,
between the floor and ceiling margins. A node is free when the drone's
collision sphere there touches no solid (the same boxes PyBullet collides
with). Horizontal edges join the 16 neighbours of a node (straight,
diagonal and knight moves, so geodesics follow any heading closely);
vertical edges join the levels. Distances come from scipy's Dijkstra,
components from scipy's connected_components.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from .scene import SceneSpec
from .world import DRONE_RADIUS_M

STEP_M = 0.15
MIN_ALT_M = 0.3
CEILING_MARGIN_M = 0.3
SUCCESS_DIST_M = 1.5
CENTRAL_FRACTION = 0.8


def all_boxes(spec: SceneSpec) -> list[tuple[np.ndarray, np.ndarray, float, int]]:
    """(centre, half extents, yaw, instance id) of every solid; structure has id -1."""
    out = [(np.array(sb.center_m), np.array(sb.half_m), 0.0, -1) for sb in spec.structure]
    for o in spec.objects:
        out += [(c, h, yaw, o.instance_id) for c, h, yaw in o.world_boxes()]
    return out


def box_distance(points: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: float) -> np.ndarray:
    """Euclidean distance from each point (N,3) to a z-axis-rotated box (0 inside)."""
    d = points - center
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    q = np.maximum(np.abs(local) - half, 0.0)
    return np.sqrt((q * q).sum(axis=1))


def segment_hits_box(p0: np.ndarray, p1: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: float) -> np.ndarray:
    """Slab test: parameter t in [0, 1] where segments p0->p1 (N,3) first enter the box, inf if never."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    o = (p0 - center) @ rot.T
    dvec = (p1 - p0) @ rot.T
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dvec
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin <= 1.0)
    return np.where(hit, np.maximum(tmin, 0.0), np.inf)


_H_OFFSETS = [(1, 0), (0, 1), (1, 1), (1, -1), (2, 1), (1, 2), (2, -1), (1, -2)]


@dataclass
class NavGrid:
    spec: SceneSpec
    origin: np.ndarray  # world xy of node (0, 0)
    nx: int
    ny: int
    z_levels: np.ndarray
    free: np.ndarray  # (nz, ny, nx) bool
    inside: np.ndarray  # (ny, nx) bool: column lies on the scene's floor

    @classmethod
    def build(cls, spec: SceneSpec) -> NavGrid:
        x0, y0, x1, y1 = spec.bounds_xy
        origin = np.array([x0 + STEP_M / 2, y0 + STEP_M / 2])
        nx = int(math.floor((x1 - x0) / STEP_M))
        ny = int(math.floor((y1 - y0) / STEP_M))
        z_levels = np.arange(MIN_ALT_M, spec.ceiling_m - CEILING_MARGIN_M + 1e-6, STEP_M)
        xs = origin[0] + STEP_M * np.arange(nx)
        ys = origin[1] + STEP_M * np.arange(ny)
        gx, gy = np.meshgrid(xs, ys)
        inside = np.zeros((ny, nx), dtype=bool)
        for r in spec.floor_rects:
            inside |= (gx > r[0]) & (gx < r[2]) & (gy > r[1]) & (gy < r[3])
        free = np.broadcast_to(inside, (len(z_levels), ny, nx)).copy()
        for center, half, yaw, _ in all_boxes(spec):
            ext = np.abs(np.array([[math.cos(yaw), math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])) @ half[:2]
            rad = DRONE_RADIUS_M
            ix = slice(max(0, int((center[0] - ext[0] - rad - origin[0]) / STEP_M)), min(nx, int((center[0] + ext[0] + rad - origin[0]) / STEP_M) + 2))
            iy = slice(max(0, int((center[1] - ext[1] - rad - origin[1]) / STEP_M)), min(ny, int((center[1] + ext[1] + rad - origin[1]) / STEP_M) + 2))
            iz = np.nonzero((z_levels > center[2] - half[2] - rad) & (z_levels < center[2] + half[2] + rad))[0]
            if ix.start >= ix.stop or iy.start >= iy.stop or len(iz) == 0:
                continue
            sub = free[iz[0] : iz[-1] + 1, iy, ix]
            zz, yy, xx = np.meshgrid(z_levels[iz], ys[iy], xs[ix], indexing="ij")
            pts = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
            blocked = (box_distance(pts, center, half, yaw) <= rad).reshape(sub.shape)
            sub &= ~blocked
        return cls(spec, origin, nx, ny, z_levels, free, inside)

    # -- indexing ---------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        nz, ny, nx = self.free.shape
        return (nz, ny, nx)

    def node_xyz(self, flat: np.ndarray) -> np.ndarray:
        iz, iy, ix = np.unravel_index(flat, self.shape)
        return np.stack([self.origin[0] + STEP_M * ix, self.origin[1] + STEP_M * iy, self.z_levels[iz]], axis=-1)

    def nearest_node(self, xyz: np.ndarray) -> int:
        """Flat index of the free node closest to a world point."""
        ix = int(np.clip(round((xyz[0] - self.origin[0]) / STEP_M), 0, self.nx - 1))
        iy = int(np.clip(round((xyz[1] - self.origin[1]) / STEP_M), 0, self.ny - 1))
        iz = int(np.clip(round((xyz[2] - self.z_levels[0]) / STEP_M), 0, len(self.z_levels) - 1))
        flat = int(np.ravel_multi_index((iz, iy, ix), self.shape))
        if self.reachable.flat[flat]:
            return flat
        idx = np.flatnonzero(self.reachable)
        d = np.linalg.norm(self.node_xyz(idx) - xyz, axis=1)
        return int(idx[np.argmin(d)])

    def free_nodes(self) -> np.ndarray:
        return np.flatnonzero(self.free)

    @cached_property
    def reachable(self) -> np.ndarray:
        """(nz, ny, nx) mask of the largest connected free component: where the drone can fly.
        Pockets sealed off by furniture are free but never used as starts or goals."""
        free = self.free_nodes()
        _, labels = connected_components(self.graph[free][:, free], directed=False)
        mask = np.zeros(self.free.size, dtype=bool)
        if len(free):
            mask[free[labels == np.bincount(labels).argmax()]] = True
        return mask.reshape(self.free.shape)

    # -- graph ----------------------------------------------------------------------
    @cached_property
    def graph(self) -> csr_matrix:
        nz, ny, nx = self.shape
        f = self.free
        rows, cols, w = [], [], []
        idx = np.arange(f.size).reshape(f.shape)
        for dx, dy in _H_OFFSETS:
            ok = f & _shifted(f, dx, dy)
            for sx, sy in _swept(dx, dy):  # every cell the move sweeps must be free too
                ok &= _shifted(f, sx, sy)
            ia = idx[ok]
            rows.append(ia)
            cols.append(ia + dy * nx + dx)
            w.append(np.full(len(ia), STEP_M * math.hypot(dx, dy)))
        up = f[:-1] & f[1:]
        ia = idx[:-1][up]
        rows.append(ia)
        cols.append(ia + ny * nx)
        w.append(np.full(len(ia), STEP_M))
        r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        m = coo_matrix((np.concatenate([ww, ww]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(f.size, f.size))
        return m.tocsr()

    def distances_from(self, sources: np.ndarray) -> np.ndarray:
        """Geodesic metres from the nearest of ``sources`` to every node (inf where unreachable)."""
        if len(sources) == 0:
            return np.full(self.free.size, np.inf)
        return dijkstra(self.graph, directed=False, indices=sources, min_only=True)

    # -- success region ---------------------------------------------------------------
    def success_nodes(self, class_name: str, pitch_rad: float, vfov_rad: float) -> np.ndarray:
        """Free nodes from which Done can succeed: within 1.5 m of an instance centre, with an
        unobstructed line of sight, and the centre inside the central 80 % band vertically at
        the camera's fixed pitch (any heading can be turned to, 30 deg at a time)."""
        instances = self.spec.instances_of(class_name)
        if not instances:
            return np.zeros(0, dtype=np.int64)
        free = np.flatnonzero(self.reachable)
        xyz = self.node_xyz(free)
        half_band = math.atan(CENTRAL_FRACTION * math.tan(vfov_rad / 2))
        boxes = all_boxes(self.spec)
        good = np.zeros(len(free), dtype=bool)
        for inst in instances:
            c = np.array(inst.center_m)
            near = np.linalg.norm(xyz - c, axis=1) <= SUCCESS_DIST_M
            cand = np.flatnonzero(near & ~good)
            if len(cand) == 0:
                continue
            p0 = xyz[cand]
            d = inst.aim_point_m - p0
            elev = np.arctan2(d[:, 2], np.linalg.norm(d[:, :2], axis=1))
            ok = (elev >= -pitch_rad - half_band) & (elev <= -pitch_rad + half_band)
            p1 = np.broadcast_to(inst.aim_point_m, p0.shape)
            t_target = np.full(len(cand), np.inf)
            t_block = np.full(len(cand), np.inf)
            for bc, bh, yaw, iid in boxes:
                t = segment_hits_box(p0, p1, bc, bh, yaw)
                if iid == inst.instance_id:
                    t_target = np.minimum(t_target, t)
                else:
                    t_block = np.minimum(t_block, t)
            ok &= t_block > t_target - 1e-6
            good[cand[ok]] = True
        return free[good]

    def horizontal_free(self) -> np.ndarray:
        """Top-down free-space map (ny, nx): a column where the drone can be at some height."""
        return np.asarray(self.reachable.any(axis=0))

    def start_nodes(self, min_alt_m: float = 0.6, max_alt_m: float = 1.8) -> np.ndarray:
        """Free nodes at plausible start heights (episode starts are uniform over these)."""
        iz = np.nonzero((self.z_levels >= min_alt_m - 1e-6) & (self.z_levels <= max_alt_m + 1e-6))[0]
        mask = np.zeros_like(self.free)
        mask[iz] = self.reachable[iz]
        return np.flatnonzero(mask)


def _swept(dx: int, dy: int) -> list[tuple[int, int]]:
    """Offsets (relative to the move's start) of cells a diagonal or knight move passes."""
    if abs(dx) + abs(dy) <= 1:
        return []
    if abs(dx) == 1 and abs(dy) == 1:
        return [(dx, 0), (0, dy)]
    if abs(dx) == 2:
        return [(int(math.copysign(1, dx)), 0), (int(math.copysign(1, dx)), dy)]
    return [(0, int(math.copysign(1, dy))), (dx, int(math.copysign(1, dy)))]


def _shifted(f: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """g[z, y, x] = f[z, y + dy, x + dx], False outside the grid."""
    g = np.zeros_like(f)
    ny, nx = f.shape[1:]
    ys, yd = (slice(dy, ny), slice(0, ny - dy)) if dy >= 0 else (slice(0, ny + dy), slice(-dy, ny))
    xs, xd = (slice(dx, nx), slice(0, nx - dx)) if dx >= 0 else (slice(0, nx + dx), slice(-dx, nx))
    g[:, yd, xd] = f[:, ys, xs]
    return g
