"""Privileged teachers on the simulator's own maps: an explorer (frontiers) and a goal-reacher (geodesics).

It reads what no drone has: the true free-space lattice (``env.grid``), the
coverage map FCR is computed from (``env.coverage``) and the exact pose. So
it is never a policy to deploy; it is a teacher for imitation (the student
sees only its usual inputs, as in "learning by cheating") and an upper
reference row in Table 4 that says how much of a house 150 steps can see.

Each step it keeps a goal cell that is free at the drone's height and not yet
seen, chosen by geodesic distance plus the turn needed to face it (a turn
costs steps as a move does), among cells with enough unseen floor around
them to be worth the trip. It flies the shortest path there: it turns while
the next waypoint is off to one side, else Forward. A goal is dropped as soon
as the camera has seen it. The constants were chosen on training-distribution
houses (house_11-14), not on the held-out ones.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.ndimage import distance_transform_edt, uniform_filter
from scipy.sparse import diags
from scipy.sparse.csgraph import dijkstra

from sim.drone import ASCEND, DESCEND, DONE, FORWARD, TURN_LEFT, TURN_RIGHT, wrap_rad
from sim.navgrid import STEP_M, SUCCESS_DIST_M

TURN_COST_M_PER_RAD = 1.8  # dynamic mode: a step turns 12.5 deg or flies 0.4 m
LOOKAHEAD_M = 0.45  # the waypoint on the path the drone heads for
HEADING_TOL_RAD = math.radians(15.0)  # fly Forward once the waypoint is this close to the nose
GAIN_WINDOW = 7  # cells (about 1 m): a goal needs unseen floor around it, not a sliver behind a chair leg
MIN_GAIN = 0.2  # fraction of that window unseen
CLEARANCE_CELLS = 2  # entering a cell this close to an obstacle costs more (velocity tracking drifts)
CLEARANCE_PENALTY = 2.0  # cost factor added at the obstacle's edge, falling off to 0 at CLEARANCE_CELLS


def _steer(pos: np.ndarray, yaw: float, xyz: np.ndarray, tol_rad: float = HEADING_TOL_RAD) -> int:
    """Turn toward ``xyz`` while it is more than ``tol_rad`` off the nose, else Forward."""
    err = wrap_rad(math.atan2(xyz[1] - pos[1], xyz[0] - pos[0]) - yaw)
    if abs(err) > tol_rad:
        return TURN_LEFT if err > 0 else TURN_RIGHT
    return FORWARD


class OracleExplorer:
    """Frontier explorer with the true map; ``attach(env)`` before each run (see the module docstring)."""

    name = "oracle explorer"
    privileged = True

    def __init__(self) -> None:
        self._env: Any = None
        self._grid: Any = None  # the grid _levels was built on (held, so it is never confused with a new one)
        self._levels: dict[int, Any] = {}
        self.reset()

    def attach(self, env: Any) -> None:
        """The unwrapped ExplorationEnv whose grid, coverage and pose this explorer reads."""
        self._env = env.unwrapped

    def reset(self) -> None:
        self.goal: int | None = None

    # -- planning ----------------------------------------------------------------------
    def _level_graph(self, iz: int) -> Any:
        grid = self._env.grid
        if grid is not self._grid:  # a new scene
            self._grid, self._levels = grid, {}
        if iz not in self._levels:
            n = grid.nx * grid.ny
            nodes = iz * n + np.arange(n)
            edt = distance_transform_edt(grid.reachable[iz]).ravel()
            factor = 1.0 + CLEARANCE_PENALTY * np.clip((CLEARANCE_CELLS + 1 - edt) / CLEARANCE_CELLS, 0.0, 1.0)
            self._levels[iz] = grid.graph[nodes][:, nodes].multiply(factor[None, :]).tocsr()  # cost of entering a cell
        return self._levels[iz]

    def _cell(self, grid: Any, free2d: np.ndarray, xy: np.ndarray) -> int:
        ix = int(np.clip(round((xy[0] - grid.origin[0]) / STEP_M), 0, grid.nx - 1))
        iy = int(np.clip(round((xy[1] - grid.origin[1]) / STEP_M), 0, grid.ny - 1))
        if free2d[iy, ix]:
            return iy * grid.nx + ix
        ys, xs = np.nonzero(free2d)
        k = int(np.argmin((xs - ix) ** 2 + (ys - iy) ** 2))
        return int(ys[k] * grid.nx + xs[k])

    def _cell_xy(self, grid: Any, cell: int) -> np.ndarray:
        iy, ix = divmod(cell, grid.nx)
        return grid.origin + STEP_M * np.array([ix, iy])

    def _choose_goal(self, grid: Any, dist: np.ndarray, unseen: np.ndarray, pos: np.ndarray, yaw: float) -> int | None:
        gain = uniform_filter(unseen.astype(np.float32), size=GAIN_WINDOW, mode="constant")
        cand = np.flatnonzero(unseen.ravel() & np.isfinite(dist) & (gain.ravel() >= MIN_GAIN))
        if len(cand) == 0:
            cand = np.flatnonzero(unseen.ravel() & np.isfinite(dist))
        if len(cand) == 0:
            return None
        iy, ix = np.divmod(cand, grid.nx)
        bearing = np.arctan2(grid.origin[1] + STEP_M * iy - pos[1], grid.origin[0] + STEP_M * ix - pos[0])
        turn = np.abs((bearing - yaw + np.pi) % (2 * np.pi) - np.pi)
        return int(cand[np.argmin(dist[cand] + TURN_COST_M_PER_RAD * turn)])

    def act(self, obs: dict[str, np.ndarray]) -> int:
        if self._env is None:
            raise RuntimeError("OracleExplorer needs attach(env) before act(): it reads the simulator's maps")
        env = self._env
        grid = env.grid
        pos, yaw = np.asarray(env.motion.position_m), float(env.motion.yaw_rad)
        iz = int(np.clip(round((pos[2] - grid.z_levels[0]) / STEP_M), 0, len(grid.z_levels) - 1))
        free2d = grid.reachable[iz]
        start = self._cell(grid, free2d, pos[:2])
        dist, pred = dijkstra(self._level_graph(iz), directed=True, indices=start, return_predecessors=True)
        unseen = free2d & ~env.coverage.observed
        if self.goal is None or not unseen.flat[self.goal] or not np.isfinite(dist[self.goal]):
            self.goal = self._choose_goal(grid, dist, unseen, pos, yaw)
        if self.goal is None:  # everything reachable at this height is seen: keep turning
            return TURN_LEFT
        path = [self.goal]
        while path[-1] != start and pred[path[-1]] >= 0:
            path.append(int(pred[path[-1]]))
        path.reverse()  # start ... goal
        waypoint = self._cell_xy(grid, path[-1])
        for cell in path[1:]:
            xy = self._cell_xy(grid, cell)
            if np.linalg.norm(xy - pos[:2]) >= LOOKAHEAD_M:
                waypoint = xy
                break
        return _steer(pos, yaw, waypoint)


class GoalOracle:
    """Goal-reaching with the true map (privileged, a teacher for AION-g like OracleExplorer for AION-e).

    Done exactly when the environment would judge it a success; otherwise it
    flies the geodesic the environment's SPL is measured on (env.geodesic_field,
    descending to the nearest node Done can succeed from): Ascend/Descend on a
    vertical step, else turn toward the look-ahead waypoint and Forward. At a
    success node it turns to the target, then closes in (or levels with it)
    until the judge agrees. ``attach(env)`` before each run.

    ``done_within_m``: a teacher's Done waits, while it can still close in, until
    the nearest target instance is this near (the judge allows 1.5 m). A student
    copies a Done on the judge's edge as a Done a little beyond it, which fails
    (docs/experiments.md, "AION-g in the dynamic mode").
    """

    name = "geodesic oracle"
    privileged = True

    def __init__(self, done_within_m: float | None = None) -> None:
        if done_within_m is not None and not 0.0 < done_within_m <= SUCCESS_DIST_M:
            raise ValueError(f"done_within_m={done_within_m}: must be in (0, {SUCCESS_DIST_M}] m, the judge's range")
        self.done_within_m = done_within_m
        self._env: Any = None
        self.reset()

    def attach(self, env: Any) -> None:
        """The unwrapped ObjectNavEnv whose grid, target and pose this oracle reads."""
        self._env = env.unwrapped

    def reset(self) -> None:
        self._blocked: set[int] = set()
        self._field: np.ndarray | None = None
        self._key: tuple | None = None

    def _geodesics(self) -> np.ndarray:
        """The environment's field, or, once a node the lattice calls free has turned out to collide (the lattice
        and the physics differ by a few cm near furniture), the field re-planned around the nodes found so."""
        env = self._env
        key = (env.world.spec.scene_id, env.target)
        if key != self._key:
            self._key, self._blocked, self._field = key, set(), None
        if not self._blocked:
            return env.geodesic_field(*key)
        if self._field is None:
            graph = env.grid.graph
            keep = np.ones(graph.shape[0])
            keep[list(self._blocked)] = 0.0
            mask = diags(keep)
            goals = np.setdiff1d(np.flatnonzero(env.geodesic_field(*key) == 0), list(self._blocked))  # the success nodes
            self._field = dijkstra((mask @ graph @ mask).tocsr(), directed=False, indices=goals, min_only=True)
        return self._field

    def _path(self, field: np.ndarray, node: int, n: int) -> list[int]:
        """Up to ``n`` nodes down the geodesic field from ``node`` (each the neighbour it is measured through)."""
        graph = self._env.grid.graph
        path = [node]
        while len(path) <= n and field[path[-1]] > 0:
            lo, hi = graph.indptr[path[-1]], graph.indptr[path[-1] + 1]
            nbrs, w = graph.indices[lo:hi], graph.data[lo:hi]
            if len(nbrs) == 0:
                break
            path.append(int(nbrs[np.argmin(field[nbrs] + w)]))
        return path

    def _forward_collides(self, pos: np.ndarray, yaw: float) -> bool:
        """Would one Forward hit something? (The simulator's own check, at the discrete step.)"""
        return bool(self._env.world.sphere_collides(pos + STEP_M * np.array([math.cos(yaw), math.sin(yaw), 0.0])))

    def _done_or_closer(self) -> int:
        """Done, unless ``done_within_m`` asks to be nearer and a turn or a free Forward towards the target gets there."""
        env = self._env
        pos, yaw = np.asarray(env.motion.position_m), float(env.motion.yaw_rad)
        nearest = min(env.world.spec.instances_of(env.target), key=lambda o: math.dist(o.center_m, pos))
        if self.done_within_m is None or math.dist(nearest.center_m, pos) <= self.done_within_m:
            return DONE
        closer = _steer(pos, yaw, nearest.aim_point_m)
        return DONE if closer == FORWARD and self._forward_collides(pos, yaw) else closer

    def act(self, obs: dict[str, np.ndarray]) -> int:
        if self._env is None:
            raise RuntimeError("GoalOracle needs attach(env) before act(): it reads the simulator's maps")
        env = self._env
        if env._judge():
            return self._done_or_closer()
        grid = env.grid
        field = self._geodesics()
        pos, yaw = np.asarray(env.motion.position_m), float(env.motion.yaw_rad)
        node = grid.nearest_node(pos)
        if not np.isfinite(field[node]):
            return TURN_LEFT  # no success pose reachable from here: nothing to follow
        if field[node] > 0:
            path = self._path(field, node, round(LOOKAHEAD_M / STEP_M) + 1)
            if len(path) < 2:
                return TURN_LEFT  # an isolated node (only after re-planning): nowhere to step
            xyz = grid.node_xyz(np.array(path))
            if abs(xyz[1, 2] - xyz[0, 2]) > STEP_M / 2:  # the next step is vertical
                return ASCEND if xyz[1, 2] > xyz[0, 2] else DESCEND
            horizontal = []
            for p, q in zip(xyz[1:], xyz[:-1], strict=True):
                if abs(p[2] - q[2]) > STEP_M / 2:
                    break
                horizontal.append(p)
            far = [p for p in horizontal if np.linalg.norm(p[:2] - pos[:2]) >= LOOKAHEAD_M]
            action = _steer(pos, yaw, far[0] if far else horizontal[-1])
            if action == FORWARD and self._forward_collides(pos, yaw):  # cutting a corner: head for the next node
                action = _steer(pos, yaw, horizontal[0], tol_rad=1e-3)
                if action == FORWARD:  # the next node itself collides: plan around it from now on
                    self._blocked.add(path[1])
                    self._field = None
                    return self.act(obs) if len(self._blocked) < 50 else TURN_LEFT
            return action
        aim = min((inst.aim_point_m for inst in env.world.spec.instances_of(env.target)), key=lambda a: np.linalg.norm(a - pos))
        action = _steer(pos, yaw, aim)
        if action != FORWARD or (np.linalg.norm(aim[:2] - pos[:2]) > 0.6 and not self._forward_collides(pos, yaw)):
            return action
        return ASCEND if aim[2] > pos[2] else DESCEND  # facing it, close, still not judged: level with it
