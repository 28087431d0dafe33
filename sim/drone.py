"""Drone motion behind one interface, in two modes.

* :class:`DiscreteMotion` (AI2-THOR-like): 0.15 m moves, fixed-angle turns;
  a move whose destination touches a solid, or leaves the altitude band, is
  not made and counts as a collision.
* :class:`DynamicMotion` (IsaacSim/PX4-like): velocity setpoints in the body
  frame tracked through first-order lags (0.67 s horizontal, 0.25 s vertical,
  docs/reference.md section 6) with a 3 m/s^2 horizontal acceleration limit, physics at
  a fixed rate in PyBullet, contacts counted. It is stepped by sim time
  (:meth:`DynamicMotion.advance`), which is what the MAVLink vehicle drives.

Both keep the camera level in roll and pitch (a gimbal-stabilised camera);
yaw is counter-clockwise about +z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from .navgrid import CEILING_MARGIN_M, MIN_ALT_M, STEP_M
from .world import DRONE_RADIUS_M, World, yaw_quat

ASCEND, DESCEND, FORWARD, TURN_LEFT, TURN_RIGHT, DONE = range(6)
MOVE_ACTIONS = (ASCEND, DESCEND, FORWARD)

# Paper Sec. V: the velocity references of each discrete action.
FORWARD_M_S = 0.8
VERTICAL_M_S = 0.15
YAW_RATE_RAD_S = math.radians(25.0)
ACTION_HOLD_S = 0.5

TAU_XY_S = 0.67
TAU_Z_S = 0.25
TAU_YAW_S = 0.15
MAX_ACCEL_XY_M_S2 = 3.0


@dataclass(frozen=True)
class MoveResult:
    moved_m: float
    collided: bool
    tried_to_move: bool


class DiscreteMotion:
    def __init__(self, world: World, turn_deg: float = 30.0, step_m: float = STEP_M) -> None:
        self.world = world
        self.turn_rad = math.radians(turn_deg)
        self.step_m = step_m
        self.position_m = np.zeros(3)
        self.yaw_rad = 0.0
        self.z_min = MIN_ALT_M - 1e-6
        self.z_max = world.spec.ceiling_m - CEILING_MARGIN_M + 1e-6

    def reset(self, position_m: np.ndarray, yaw_rad: float) -> None:
        self.position_m = np.array(position_m, dtype=float)
        self.yaw_rad = float(yaw_rad)

    def act(self, action: int) -> MoveResult:
        if action in (TURN_LEFT, TURN_RIGHT):
            self.yaw_rad = wrap_rad(self.yaw_rad + (self.turn_rad if action == TURN_LEFT else -self.turn_rad))
            return MoveResult(0.0, False, False)
        if action not in MOVE_ACTIONS:
            return MoveResult(0.0, False, False)
        delta = {
            FORWARD: np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0]) * self.step_m,
            ASCEND: np.array([0.0, 0.0, self.step_m]),
            DESCEND: np.array([0.0, 0.0, -self.step_m]),
        }[action]
        new = self.position_m + delta
        if not (self.z_min <= new[2] <= self.z_max) or self.world.sphere_collides(new):
            return MoveResult(0.0, True, True)
        self.position_m = new
        return MoveResult(self.step_m, False, True)


def action_velocity(action: int) -> tuple[float, float, float]:
    """(forward_m_s, up_m_s, yaw_rate_rad_s) reference of a discrete action (paper Sec. V)."""
    return {
        FORWARD: (FORWARD_M_S, 0.0, 0.0),
        ASCEND: (0.0, VERTICAL_M_S, 0.0),
        DESCEND: (0.0, -VERTICAL_M_S, 0.0),
        TURN_LEFT: (0.0, 0.0, YAW_RATE_RAD_S),
        TURN_RIGHT: (0.0, 0.0, -YAW_RATE_RAD_S),
    }.get(action, (0.0, 0.0, 0.0))


class DynamicMotion:
    """Velocity-tracking drone in PyBullet physics, advanced by sim time."""

    def __init__(self, world: World, physics_hz: float = 240.0, hold_s: float = ACTION_HOLD_S) -> None:
        if physics_hz < 50:
            raise ValueError(f"physics_hz={physics_hz} too low; use >= 50 so contacts do not tunnel")
        self.world = world
        self.bc = world.bc
        self.dt_s = 1.0 / physics_hz
        self.hold_s = hold_s
        self.bc.setTimeStep(self.dt_s)
        self._shape = self.bc.createCollisionShape(p.GEOM_SPHERE, radius=DRONE_RADIUS_M)
        self.body = self._new_body([0.0, 0.0, -5.0], 0.0)
        self.time_s = 0.0
        self.velocity_m_s = np.zeros(3)  # world frame
        self.yaw_rate_rad_s = 0.0
        self.setpoint = (0.0, 0.0, 0.0, 0.0)  # forward, left, up, yaw rate (body FLU)
        self.collisions = 0
        self._in_contact = False
        self._owed_s = 0.0
        """Time asked of ``advance`` that no whole substep has run yet (wall-clock steps are rarely whole substeps)."""
        self.z_max = world.spec.ceiling_m - CEILING_MARGIN_M

    @property
    def position_m(self) -> np.ndarray:
        return np.array(self.bc.getBasePositionAndOrientation(self.body)[0])

    @property
    def yaw_rad(self) -> float:
        q = self.bc.getBasePositionAndOrientation(self.body)[1]
        return float(p.getEulerFromQuaternion(q)[2])

    def _new_body(self, position_m: list[float], yaw_rad: float) -> int:
        body = self.bc.createMultiBody(1.0, self._shape, -1, position_m, yaw_quat(yaw_rad))
        self.bc.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, restitution=0.0, lateralFriction=0.0)
        return body

    def reset(self, position_m: np.ndarray, yaw_rad: float) -> None:
        """A fresh body: no contact cache or solver state carries over, so episodes replay exactly."""
        self.bc.removeBody(self.body)
        self.body = self._new_body(list(map(float, position_m)), float(yaw_rad))
        self.velocity_m_s = np.zeros(3)
        self.yaw_rate_rad_s = 0.0
        self.setpoint = (0.0, 0.0, 0.0, 0.0)
        self.collisions = 0
        self._in_contact = False
        self._owed_s = 0.0

    def set_velocity_body(self, forward_m_s: float, left_m_s: float, up_m_s: float, yaw_rate_rad_s: float) -> None:
        self.setpoint = (float(forward_m_s), float(left_m_s), float(up_m_s), float(yaw_rate_rad_s))

    def advance(self, duration_s: float) -> int:
        """Run physics for ``duration_s`` of sim time; returns contacts begun meanwhile.

        The part of ``duration_s`` short of a whole substep is carried to the next call, so physics
        keeps to the clock however the caller's steps fall (the wall-clock sim loop steps every ~5 ms,
        1.2 substeps at 240 Hz: rounding per call flew ~17 % slow)."""
        before = self.collisions
        self._owed_s += max(0.0, duration_s)
        n = int(math.floor(self._owed_s / self.dt_s + 1e-6))
        self._owed_s = max(0.0, self._owed_s - n * self.dt_s)
        for _ in range(n):
            self._substep()
        return self.collisions - before

    def _track(self, setpoint: tuple[float, float, float, float], pos: np.ndarray, v: np.ndarray, yaw: float,
               yaw_rate: float) -> tuple[np.ndarray, float]:
        """One substep of the velocity-tracking law: the new world velocity and yaw rate."""
        fwd, left, up, yaw_rate_sp = setpoint
        c, s = math.cos(yaw), math.sin(yaw)
        target = np.array([c * fwd - s * left, s * fwd + c * left, up])
        dv_xy = (target[:2] - v[:2]) * (self.dt_s / TAU_XY_S)
        limit = MAX_ACCEL_XY_M_S2 * self.dt_s
        n = float(np.linalg.norm(dv_xy))
        if n > limit:
            dv_xy *= limit / n
        v = np.array([v[0] + dv_xy[0], v[1] + dv_xy[1], v[2] + (target[2] - v[2]) * (self.dt_s / TAU_Z_S)])
        if pos[2] >= self.z_max and v[2] > 0:  # the autopilot's altitude ceiling
            v[2] = 0.0
        return v, yaw_rate + (yaw_rate_sp - yaw_rate) * (self.dt_s / TAU_YAW_S)

    def would_collide(self, setpoint: tuple[float, float, float, float], duration_s: float, probe_every: int = 4,
                      coast_s: float = 0.0) -> bool:
        """Whether holding ``setpoint`` from the present state for ``duration_s`` (then, for ``coast_s``, a hover:
        the stop after the hold) would touch a solid: the tracking law integrated without moving the body, a probe
        every few substeps (at 60 Hz, 5 mm apart at 0.3 m/s). What the shield's false vetoes are measured by."""
        pos, v, yaw, yaw_rate = self.position_m, self.velocity_m_s.copy(), self.yaw_rad, self.yaw_rate_rad_s
        n, m = max(1, int(round(duration_s / self.dt_s))), int(round(coast_s / self.dt_s))
        for i in range(1, n + m + 1):
            v, yaw_rate = self._track(setpoint if i <= n else (0.0, 0.0, 0.0, 0.0), pos, v, yaw, yaw_rate)
            pos, yaw = pos + v * self.dt_s, yaw + yaw_rate * self.dt_s
            if (i % probe_every == 0 or i == n + m) and self.world.sphere_collides(pos):
                return True
        return False

    def _substep(self) -> None:
        yaw, pos = self.yaw_rad, self.position_m
        v, self.yaw_rate_rad_s = self._track(self.setpoint, pos, self.velocity_m_s, yaw, self.yaw_rate_rad_s)
        self.bc.resetBasePositionAndOrientation(self.body, pos.tolist(), yaw_quat(yaw))
        self.bc.resetBaseVelocity(self.body, v.tolist(), [0.0, 0.0, self.yaw_rate_rad_s])
        self.bc.stepSimulation()
        self.time_s += self.dt_s
        lin, _ = self.bc.getBaseVelocity(self.body)
        self.velocity_m_s = np.array(lin)  # contacts have already stopped it where it hit
        contact = any(cp[2] != self.world.probe for cp in self.bc.getContactPoints(bodyA=self.body))
        if contact and not self._in_contact:
            self.collisions += 1
        self._in_contact = contact

    def act(self, action: int) -> MoveResult:
        """Hold the action's velocity reference for ``hold_s`` (paper Sec. V), then report."""
        fwd, up, yaw_rate = action_velocity(action)
        start = self.position_m
        self.set_velocity_body(fwd, 0.0, up, yaw_rate)
        hits = self.advance(self.hold_s)
        return MoveResult(float(np.linalg.norm(self.position_m - start)), hits > 0, action in MOVE_ACTIONS)


def wrap_rad(a: float) -> float:
    """An angle in [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi
