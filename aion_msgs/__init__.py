"""Typed AION wire messages (msgpack), validated on decode."""

from .codec import SCHEMA_VERSION, Message, MessageError
from .messages import (
    ACTION_NAMES,
    ALL_MESSAGES,
    Action,
    CameraIntrinsics,
    Clock,
    ClockAck,
    EpisodeCommand,
    EpisodeResult,
    Features,
    Header,
    Health,
    Odometry,
    Pose,
    RgbdFrame,
    Telemetry,
    VelocitySetpoint,
)

__all__ = [
    "ACTION_NAMES",
    "ALL_MESSAGES",
    "SCHEMA_VERSION",
    "Action",
    "CameraIntrinsics",
    "Clock",
    "ClockAck",
    "EpisodeCommand",
    "EpisodeResult",
    "Features",
    "Header",
    "Health",
    "Message",
    "MessageError",
    "Odometry",
    "Pose",
    "RgbdFrame",
    "Telemetry",
    "VelocitySetpoint",
]
