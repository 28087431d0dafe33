"""How far the drone goes before it can stop, and whether that path is clear: the one computation behind the
policy's forward guard (agents.aion_policy) and flight control's shield (services.shield).

The vehicle tracks a velocity reference with a first-order lag (sim.drone: tau 0.67 s horizontally, 0.25 s
vertically, at most 3 m/s^2 horizontally). Commanding ``v_cmd`` for ``hold_s`` from velocity ``v0`` and then
zero moves the drone, in total, exactly ``v_cmd * hold_s + v0 * tau`` (the lag's transients cancel), and every
point of the way lies in the parallelogram spanned by ``v0 * tau`` and ``v_cmd * hold_s``, since the velocity
is at every instant a positive mix of the two. Where the acceleration limit binds (a velocity change above
``a * tau``, 2 m/s, beyond what the paper's actions ask) the lag is slower: :func:`stop_distance_m` adds the
part flown at the limit.
"""

from __future__ import annotations

import math

import numpy as np

from .drone import ACTION_HOLD_S, FORWARD_M_S, MAX_ACCEL_XY_M_S2, TAU_XY_S
from .world import DRONE_RADIUS_M

BODY_CLEARANCE_M = DRONE_RADIUS_M + 0.03
"""The body's radius (0.12 m) and 3 cm: how far from the path's centre line an obstacle must stay."""


def stop_distance_m(speed_m_s: float, tau_s: float = TAU_XY_S, accel_max_m_s2: float = MAX_ACCEL_XY_M_S2) -> float:
    """Distance to rest from ``speed_m_s`` once the reference drops to zero: ``v * tau`` under the lag; above
    ``a * tau`` the first part is flown at the acceleration limit, ``(v^2 - (a tau)^2) / 2a`` more."""
    v = abs(float(speed_m_s))
    knee = accel_max_m_s2 * tau_s
    if v <= knee:
        return v * tau_s
    return (v * v - knee * knee) / (2.0 * accel_max_m_s2) + knee * tau_s


def travel_m(v_cmd_m_s: float, v0_m_s: float, hold_s: float = ACTION_HOLD_S, tau_s: float = TAU_XY_S,
             accel_max_m_s2: float = MAX_ACCEL_XY_M_S2) -> float:
    """Straight-line distance flown when ``v_cmd_m_s`` is held ``hold_s`` from ``v0_m_s`` (same direction), then
    the drone stops: ``v_cmd * hold + v0 * tau`` under the lag, plus the acceleration-limited excess."""
    excess = stop_distance_m(v_cmd_m_s, tau_s, accel_max_m_s2) - abs(v_cmd_m_s) * tau_s
    return abs(v_cmd_m_s) * hold_s + excess + stop_distance_m(v0_m_s, tau_s, accel_max_m_s2)


def brake_distance_m(speed_m_s: float, brake_m_s: float = FORWARD_M_S, tau_s: float = TAU_XY_S,
                     accel_max_m_s2: float = MAX_ACCEL_XY_M_S2) -> float:
    """Distance to rest from ``speed_m_s`` when the reference is set to ``brake_m_s`` against the motion (how
    flight control's shield stops): under the lag ``v tau - V tau ln((v + V) / V)``, 0.165 m from 0.8 m/s against
    stop_distance_m's 0.536 m; where the acceleration limit binds (v + V above ``a tau``), the part flown at it first."""
    v, big_v = abs(float(speed_m_s)), float(brake_m_s)
    if big_v <= 0.0:
        return stop_distance_m(v, tau_s, accel_max_m_s2)
    knee = accel_max_m_s2 * tau_s - big_v  # the speed below which the lag, not the limit, sets the deceleration
    limited = 0.0
    if v > knee > 0.0:
        limited, v = (v * v - knee * knee) / (2.0 * accel_max_m_s2), knee
    return limited + v * tau_s - big_v * tau_s * math.log((v + big_v) / big_v)


def lag_step(v0_m_s: np.ndarray, ref_m_s: np.ndarray, dt_s: float, tau_s: float = TAU_XY_S) -> tuple[np.ndarray, np.ndarray]:
    """Displacement and velocity after holding the velocity reference ``ref_m_s`` for ``dt_s`` from ``v0_m_s``
    (horizontal vectors) under the lag, below the acceleration limit (the actions ask at most 1.6 m/s of change)."""
    decay = math.exp(-dt_s / tau_s)
    v0, ref = np.asarray(v0_m_s, np.float64), np.asarray(ref_m_s, np.float64)
    return ref * dt_s + (v0 - ref) * tau_s * (1.0 - decay), ref + (v0 - ref) * decay


FORWARD_REACH_M = travel_m(FORWARD_M_S, FORWARD_M_S) + DRONE_RADIUS_M
"""1.06 m: a Forward held from full speed flies 0.4 m, then coasts 0.54 m to rest, and the body's front is a
radius ahead of the camera (the policy's forward guard reach)."""


def corridor_clearance_m(forward_m: np.ndarray, lateral_m: np.ndarray, half_width_m: float = BODY_CLEARANCE_M) -> float:
    """Free length straight ahead: the nearest ``forward_m`` of the points (body frame) inside the corridor
    ``|lateral_m| < half_width_m`` ahead of the body; inf when none is."""
    fwd = np.asarray(forward_m, np.float64)
    inside = (np.abs(np.asarray(lateral_m, np.float64)) < half_width_m) & (fwd >= 0.0)
    return float(fwd[inside].min()) if inside.any() else math.inf


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each point of ``p`` (N x 2) from the segment a-b."""
    ab = b - a
    denom = float(ab @ ab)
    t = np.zeros(len(p)) if denom < 1e-12 else np.clip((p - a) @ ab / denom, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def sweep_distance_m(points_m: np.ndarray, momentum_m: np.ndarray, command_m: np.ndarray) -> np.ndarray:
    """Distance of each point (N x 2, horizontal, any frame centred on the body) from the region the body's centre
    can sweep: the parallelogram spanned by ``momentum_m`` (v0 * tau) and ``command_m`` (v_cmd * hold); 0 inside."""
    p = np.asarray(points_m, np.float64).reshape(-1, 2)
    u, w = np.asarray(momentum_m, np.float64), np.asarray(command_m, np.float64)
    corners = [np.zeros(2), u, u + w, w]
    d = np.min([_segment_distance(p, corners[i], corners[(i + 1) % 4]) for i in range(4)], axis=0)
    cross = u[0] * w[1] - u[1] * w[0]
    if abs(cross) > 1e-12:  # solve p = a u + b w: inside when both coefficients are in [0, 1]
        a = (p[:, 0] * w[1] - p[:, 1] * w[0]) / cross
        b = (u[0] * p[:, 1] - u[1] * p[:, 0]) / cross
        d = np.where((a >= 0) & (a <= 1) & (b >= 0) & (b <= 1), 0.0, d)
    return d
