"""Zenoh key expressions: the one place that names them.

``ns`` is a namespace so several stacks can share a Zenoh network; it
defaults to ``aion``. Payloads are msgpack messages of :mod:`aion_msgs.messages`.
"""

from __future__ import annotations

DEFAULT_NS = "aion"


def frames(ns: str = DEFAULT_NS) -> str:
    """RgbdFrame, published by the simulator (large: BLOCK congestion control)."""
    return f"{ns}/sim/frame"


def features(ns: str = DEFAULT_NS) -> str:
    """Features, published by perception."""
    return f"{ns}/perception/features"


def obstacles(ns: str = DEFAULT_NS) -> str:
    """ObstacleDistance, published by perception from each frame's depth: what level flight can meet (within 0.15 m
    of the camera's height); flight control's shield reads it and forwards it to the vehicle."""
    return f"{ns}/perception/obstacles"


def obstacles_band(ns: str = DEFAULT_NS) -> str:
    """ObstacleDistance of the same frame over f_dist's wider slice (0.25 m), published just before ``obstacles``:
    what a climb or descent can meet (the shield holds vertical motion by it)."""
    return f"{ns}/perception/obstacles_band"


def actions(ns: str = DEFAULT_NS) -> str:
    """Action, published by the policy."""
    return f"{ns}/policy/action"


def setpoints(ns: str = DEFAULT_NS) -> str:
    """VelocitySetpoint, published by flight control for monitoring (the vehicle gets MAVLink)."""
    return f"{ns}/flight/setpoint"


def odometry(ns: str = DEFAULT_NS) -> str:
    """Odometry, published by flight control from the vehicle's MAVLink local position."""
    return f"{ns}/flight/odometry"


def mavlink(ns: str = DEFAULT_NS) -> str:
    """MavlinkFrames, the MAVLink frames of flight control's link in both directions, in batches (flight control --tap-mavlink)."""
    return f"{ns}/flight/mavlink"


def telemetry(ns: str = DEFAULT_NS) -> str:
    """Telemetry, published by the simulator's vehicle."""
    return f"{ns}/sim/telemetry"


def geofence(ns: str = DEFAULT_NS) -> str:
    """Geofence, published by the simulator at each episode's start and every second."""
    return f"{ns}/sim/geofence"


def episode_control(ns: str = DEFAULT_NS) -> str:
    """Queryable: EpisodeCommand in, EpisodeResult or ack out."""
    return f"{ns}/sim/episode"


def episode_results(ns: str = DEFAULT_NS) -> str:
    """EpisodeResult, published by the simulator's judge."""
    return f"{ns}/sim/result"


def clock(ns: str = DEFAULT_NS) -> str:
    """Clock, published by the simulator in lockstep mode (one per tick)."""
    return f"{ns}/sim/clock"


def clock_ack(role: str, instance: str, ns: str = DEFAULT_NS) -> str:
    """ClockAck of one service instance in lockstep mode."""
    return f"{ns}/clock_ack/{role}/{instance}"


def health(role: str, instance: str, ns: str = DEFAULT_NS) -> str:
    """1 Hz health of one service instance."""
    return f"{ns}/health/{role}/{instance}"


def liveliness(role: str, instance: str, ns: str = DEFAULT_NS) -> str:
    """Liveliness token of one service instance."""
    return f"{ns}/alive/{role}/{instance}"


ALL_TOPICS = (frames, features, obstacles, obstacles_band, actions, setpoints, odometry, mavlink, telemetry, geofence, episode_results)
