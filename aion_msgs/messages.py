"""Typed wire messages.

Frames and sign conventions:

* **World frame** (simulator, ground truth): right-handed, z up (ENU-like);
  ``yaw_rad`` is measured counter-clockwise about +z from +x.
* **Body frame** (setpoints): FLU, x forward, y left, z up; a positive
  ``yaw_rate_rad_s`` turns left (counter-clockwise seen from above).
* **Camera frame**: OpenCV, x right, y down, z along the optical axis;
  ``camera_pitch_rad`` > 0 tilts the optical axis down from the horizon.
* **Telemetry** follows MAVLink's LOCAL_NED: north, east, down; its yaw is
  clockwise from north.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .codec import (
    SCHEMA_VERSION,
    Message,
    MessageError,
    array_spec,
    bool_spec,
    dict_spec,
    field,
    float_spec,
    int_spec,
    nested,
    optional,
    str_spec,
)

ACTION_NAMES: tuple[str, ...] = ("Ascend", "Descend", "Forward", "TurnLeft", "TurnRight", "Done")
"""Reference action order (index 0..5); the exploration policy uses the first five."""

MAX_IMAGE_SIDE = 1024
_U64 = (1 << 64) - 1


def _schema_version(path: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError(path, f"expected int, got {type(v).__name__}")
    if v != SCHEMA_VERSION:
        raise MessageError(path, f"schema version {v} unsupported (this build speaks {SCHEMA_VERSION})")
    return v


@dataclass(frozen=True)
class Header(Message):
    """Carried by every message: who sent it, when, and its place in the stream."""

    TYPE = "Header"
    seq: int = field(int_spec(0, _U64), doc="per-source sequence number, starts at 0")
    stamp_ns: int = field(int_spec(0, _U64), doc="send time, nanoseconds on the stack clock")
    source: str = field(str_spec(128), doc="sending service instance name")
    schema_version: int = field(_schema_version, default=SCHEMA_VERSION, doc="wire schema version")


def header_spec() -> Any:
    return nested(Header)


@dataclass(frozen=True)
class CameraIntrinsics(Message):
    """Pinhole intrinsics in pixels for an image of ``width_px`` x ``height_px``."""

    TYPE = "CameraIntrinsics"
    fx_px: float = field(float_spec(1e-6, 1e6))
    fy_px: float = field(float_spec(1e-6, 1e6))
    cx_px: float = field(float_spec(-1e6, 1e6))
    cy_px: float = field(float_spec(-1e6, 1e6))
    width_px: int = field(int_spec(1, MAX_IMAGE_SIDE))
    height_px: int = field(int_spec(1, MAX_IMAGE_SIDE))


@dataclass(frozen=True)
class Pose(Message):
    """Ground-truth pose in the world frame (z up, yaw CCW from +x)."""

    TYPE = "Pose"
    x_m: float = field(float_spec())
    y_m: float = field(float_spec())
    z_m: float = field(float_spec())
    yaw_rad: float = field(float_spec())


@dataclass(frozen=True)
class RgbdFrame(Message):
    """One camera capture: RGB, depth, intrinsics and altitude are what any camera gives. The ground-truth
    fields (``instance_seg`` with ``instance_classes``, ``gt_pose``) are optional: the simulator adds them for
    its ``sim`` perception backend and its judge; a real camera, a SITL bridge or ``--ground-truth off``
    leaves them out, and the ``learned`` backend never reads them."""

    TYPE = "RgbdFrame"
    header: Header = field(header_spec())
    episode_id: int = field(int_spec(0, _U64))
    rgb: np.ndarray = field(array_spec("uint8", (None, None, 3)), doc="HxWx3 RGB")
    depth_m: np.ndarray = field(array_spec("float32", (None, None)), doc="HxW metric depth along the optical axis; NaN/inf = invalid")
    intrinsics: CameraIntrinsics = field(nested(CameraIntrinsics))
    camera_pitch_rad: float = field(float_spec(-1.6, 1.6), doc="> 0 looks down")
    altitude_m: float = field(float_spec(-100.0, 1000.0), doc="height of the camera above the floor")
    target_class: str = field(str_spec(64), doc="class the drone is looking for")
    gt_pose: Pose | None = field(optional(nested(Pose)), default=None)
    episode_seed: int = field(int_spec(0, _U64), default=0, doc="seed of the episode: perception noise derives from it")
    instance_seg: np.ndarray | None = field(optional(array_spec("int32", (None, None))), default=None,
                                           doc="HxW instance ids, -1 = background (simulator ground truth)")
    instance_classes: dict[int, str] | None = field(optional(dict_spec(int_spec(0, 1 << 31), str_spec(64))), default=None,
                                                    doc="instance id -> class name (with instance_seg)")

    @property
    def has_ground_truth(self) -> bool:
        return self.instance_seg is not None or self.gt_pose is not None

    def __post_init__(self) -> None:
        super().__post_init__()
        h, w = self.rgb.shape[:2]
        if self.depth_m.shape != (h, w):
            raise MessageError("RgbdFrame.depth_m", f"shape {self.depth_m.shape} differs from rgb {(h, w)}")
        if h == 0 or w == 0:
            raise MessageError("RgbdFrame.rgb", f"shape {self.rgb.shape}: the image is empty; need H, W >= 1")
        if self.instance_seg is not None and self.instance_seg.shape != (h, w):
            raise MessageError("RgbdFrame.instance_seg", f"shape {self.instance_seg.shape} differs from rgb {(h, w)}")
        if (self.instance_seg is None) != (self.instance_classes is None):
            raise MessageError("RgbdFrame.instance_classes", "instance_seg and instance_classes come together or not at all")
        if (self.intrinsics.width_px, self.intrinsics.height_px) != (w, h):
            raise MessageError("RgbdFrame.intrinsics", f"size {(self.intrinsics.width_px, self.intrinsics.height_px)} differs from image {(w, h)}")


@dataclass(frozen=True)
class Features(Message):
    """AION features computed from one frame (paper Sec. III-B/C)."""

    TYPE = "Features"
    header: Header = field(header_spec())
    episode_id: int = field(int_spec(0, _U64))
    frame_seq: int = field(int_spec(0, _U64), doc="seq of the RgbdFrame these answer")
    frame_stamp_ns: int = field(int_spec(0, _U64), doc="capture stamp of that frame")
    target_class: str = field(str_spec(64))
    f_dist: np.ndarray = field(array_spec("float32", (None,), finite=True), doc="N sector ranges / 3 m, in [0, 1]")
    f_roi: np.ndarray = field(array_spec("float32", (4,), finite=True), doc="[dx, dy, depth/10, H]")
    f_bbox: np.ndarray = field(array_spec("float32", (6,), finite=True), doc="[cx, cy, w, h, area, H]")
    f_semantic: np.ndarray = field(array_spec("float32", (9,), finite=True), doc="3x3 patch-target similarity")
    target_detected: bool = field(bool_spec(), doc="target detected in this frame")
    detection_count: int = field(int_spec(0, _U64), doc="frames with the target detected so far this episode")
    altitude_m: float = field(float_spec())
    target_range_m: float = field(float_spec(-1.0), default=-1.0,
                                  doc="median 3D range (m, from the camera) of the depth inside the target box; -1 when none is detected")
    rgb: np.ndarray | None = field(optional(array_spec("uint8", (None, None, 3))), default=None, doc="optional downsampled RGB for an f_rgb encoder in the policy")
    f_objects: np.ndarray | None = field(optional(array_spec("float32", (None, 4), finite=True)), default=None,
                                         doc="per catalog class: [detected, box cx, box cy, area ratio] (object-graph baselines)")
    f_map: np.ndarray | None = field(optional(array_spec("uint8", (3, None, None))), default=None,
                                     doc="egocentric map (layer seen/obstacle/visited, row, col), 0/1, nose towards row 0 "
                                         "(agents.memory; perception --memory only)")


@dataclass(frozen=True)
class Action(Message):
    """A discrete policy decision, tied to the frame it answers."""

    TYPE = "Action"
    header: Header = field(header_spec())
    episode_id: int = field(int_spec(0, _U64))
    action: int = field(int_spec(0, len(ACTION_NAMES) - 1), doc="index into ACTION_NAMES")
    policy: str = field(str_spec(64), doc="e.g. aion-e, aion-g, scripted")
    frame_seq: int = field(int_spec(0, _U64))
    frame_stamp_ns: int = field(int_spec(0, _U64))

    @property
    def action_name(self) -> str:
        return ACTION_NAMES[self.action]


SHIELD_KINDS = ("guided", "clamped", "stopped", "fenced", "stale", "bad_input")
"""Flight control's interventions, most severe last: a setpoint turned past an obstacle, a slower one, none of the
commanded motion, held by the geofence, no fresh obstacle data, a malformed input (services.shield)."""


@dataclass(frozen=True)
class VelocitySetpoint(Message):
    """Body-frame (FLU) velocity reference; positive yaw rate turns left."""

    TYPE = "VelocitySetpoint"
    header: Header = field(header_spec())
    forward_m_s: float = field(float_spec(-20.0, 20.0))
    left_m_s: float = field(float_spec(-20.0, 20.0))
    up_m_s: float = field(float_spec(-10.0, 10.0))
    yaw_rate_rad_s: float = field(float_spec(-10.0, 10.0))
    frame_seq: int = field(int_spec(0, _U64), doc="frame behind the action behind this setpoint")
    frame_stamp_ns: int = field(int_spec(0, _U64))
    shield: str = field(str_spec(16, ("", *SHIELD_KINDS)), default="", doc="the shield's intervention on it ('' none)")
    asked_forward_m_s: float = field(float_spec(-20.0, 20.0), default=0.0, doc="what the action asked for, before the shield")
    asked_left_m_s: float = field(float_spec(-20.0, 20.0), default=0.0)
    asked_up_m_s: float = field(float_spec(-10.0, 10.0), default=0.0)
    asked_yaw_rate_rad_s: float = field(float_spec(-10.0, 10.0), default=0.0)


@dataclass(frozen=True)
class Telemetry(Message):
    """Vehicle state as an autopilot reports it (LOCAL_NED, yaw clockwise from north)."""

    TYPE = "Telemetry"
    header: Header = field(header_spec())
    north_m: float = field(float_spec())
    east_m: float = field(float_spec())
    down_m: float = field(float_spec())
    north_m_s: float = field(float_spec())
    east_m_s: float = field(float_spec())
    down_m_s: float = field(float_spec())
    yaw_rad: float = field(float_spec())
    altitude_m: float = field(float_spec())
    armed: bool = field(bool_spec())
    mode: str = field(str_spec(32), doc="PX4 flight mode name, e.g. OFFBOARD, HOLD")
    collisions: int = field(int_spec(0, _U64), doc="contacts counted since the episode began")


@dataclass(frozen=True)
class Odometry(Message):
    """The vehicle's own pose estimate as its autopilot reports it over MAVLink (LOCAL_POSITION_NED, ATTITUDE's
    yaw), relayed by flight control: what the drone may place its own observations by (f_map), unlike
    RgbdFrame.gt_pose. ``header.stamp_ns`` is when flight control received it."""

    TYPE = "Odometry"
    header: Header = field(header_spec())
    north_m: float = field(float_spec())
    east_m: float = field(float_spec())
    down_m: float = field(float_spec())
    yaw_rad: float = field(float_spec(), doc="clockwise from north")


OBSTACLE_BINS = 72
"""OBSTACLE_DISTANCE's 72 sectors (MAVLink common.xml)."""
OBSTACLE_UNKNOWN_CM = 65535
"""UINT16_MAX: nothing known in that sector (outside the sensor's view); max_distance_cm + 1 means seen free."""


def obstacle_sector(bearing_deg: np.ndarray, angle_offset_deg: float | np.ndarray, increment_deg: float | np.ndarray) -> np.ndarray:
    """The OBSTACLE_DISTANCE sector of each bearing (deg clockwise from the nose): counted from sector 0's leading
    edge round the circle, so a bearing past the last sector of a scan that spans less than the circle gets an
    index of OBSTACLE_BINS or more (outside it)."""
    return np.floor(np.mod(bearing_deg - angle_offset_deg + increment_deg / 2, 360.0) / increment_deg).astype(np.int64)


@dataclass(frozen=True)
class ObstacleDistance(Message):
    """Nearest obstacle per horizontal sector around the body, from one depth frame, in MAVLink's OBSTACLE_DISTANCE
    convention (frame BODY_FRD): sector i is centred ``angle_offset_deg + i * increment_deg`` clockwise from the nose;
    distances in cm; OBSTACLE_UNKNOWN_CM where the camera did not look, ``max_distance_cm + 1`` where it saw nothing
    in range. Only obstacles at the body's height (the floor excluded) count."""

    TYPE = "ObstacleDistance"
    header: Header = field(header_spec())
    episode_id: int = field(int_spec(0, _U64))
    frame_seq: int = field(int_spec(0, _U64), doc="seq of the RgbdFrame it was computed from")
    frame_stamp_ns: int = field(int_spec(0, _U64), doc="capture stamp of that frame: the data's age is measured from it")
    distances_cm: np.ndarray = field(array_spec("uint16", (OBSTACLE_BINS,)), doc="per sector, cm")
    increment_deg: float = field(float_spec(1.0, 5.0), doc="sector width")
    angle_offset_deg: float = field(float_spec(-180.0, 180.0), doc="centre of sector 0, clockwise from the nose")
    min_distance_cm: int = field(int_spec(0, 65535))
    max_distance_cm: int = field(int_spec(1, 65534))

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.min_distance_cm >= self.max_distance_cm:
            raise MessageError("ObstacleDistance.min_distance_cm", f"{self.min_distance_cm} must be below max_distance_cm {self.max_distance_cm}")


@dataclass(frozen=True)
class Geofence(Message):
    """Where the vehicle may fly in an episode, in the vehicle's LOCAL_NED frame: a horizontal box and an altitude band
    (height above the floor). The simulator publishes the scene's bounds; flight control holds every setpoint inside."""

    TYPE = "Geofence"
    header: Header = field(header_spec())
    episode_id: int = field(int_spec(0, _U64))
    north_min_m: float = field(float_spec())
    north_max_m: float = field(float_spec())
    east_min_m: float = field(float_spec())
    east_max_m: float = field(float_spec())
    alt_min_m: float = field(float_spec(0.0))
    alt_max_m: float = field(float_spec(0.0))

    def __post_init__(self) -> None:
        super().__post_init__()
        for lo, hi in (("north_min_m", "north_max_m"), ("east_min_m", "east_max_m"), ("alt_min_m", "alt_max_m")):
            if getattr(self, lo) >= getattr(self, hi):
                raise MessageError(f"Geofence.{lo}", f"{getattr(self, lo)} must be below {hi} {getattr(self, hi)}")


EPISODE_COMMANDS = ("reset", "stop", "done")
"""reset: start an episode; stop: end it now; done: flight control reports the policy's Done (the judge decides)."""
MOTION_MODES = ("discrete", "dynamic")


@dataclass(frozen=True)
class EpisodeCommand(Message):
    """Asks the simulator to start or stop an episode."""

    TYPE = "EpisodeCommand"
    header: Header = field(header_spec())
    command: str = field(str_spec(16, EPISODE_COMMANDS))
    scene_id: str = field(str_spec(64), default="")
    target_class: str = field(str_spec(64), default="")
    seed: int = field(int_spec(0, _U64), default=0)
    max_steps: int = field(int_spec(1, 100_000), default=100)
    motion_mode: str = field(str_spec(16, MOTION_MODES), default="dynamic")
    episode_id: int = field(int_spec(0, _U64), default=0, doc="set by the simulator in its reply; names the episode a done/stop is for")


@dataclass(frozen=True)
class EpisodeResult(Message):
    """What the judge decided, with the inputs of SR/SPL/CR/FCR."""

    TYPE = "EpisodeResult"
    header: Header = field(header_spec())
    episode_id: int = field(int_spec(0, _U64))
    scene_id: str = field(str_spec(64))
    target_class: str = field(str_spec(64))
    seed: int = field(int_spec(0, _U64))
    success: bool = field(bool_spec())
    steps: int = field(int_spec(0, 1_000_000))
    move_steps: int = field(int_spec(0, 1_000_000), doc="steps that tried to translate the drone")
    collisions: int = field(int_spec(0, 1_000_000))
    path_length_m: float = field(float_spec(0.0))
    shortest_path_m: float = field(float_spec(0.0), doc="geodesic start-to-success-region length")
    fcr: float | None = field(optional(float_spec(0.0, 1.0)), default=None)
    reason: str = field(str_spec(64), default="", doc="done, timeout, stopped")


@dataclass(frozen=True)
class Health(Message):
    """1 Hz status of one service instance: rates in Hz, counters since start."""

    TYPE = "Health"
    header: Header = field(header_spec())
    role: str = field(str_spec(32))
    instance: str = field(str_spec(128))
    rates_hz: dict[str, float] = field(dict_spec(str_spec(64), float_spec(0.0)), doc="e.g. frames_in, actions_out")
    counters: dict[str, int] = field(dict_spec(str_spec(64), int_spec(0, _U64)), doc="drops, decode errors per key, ...")


@dataclass(frozen=True)
class Clock(Message):
    """Lockstep sim clock: tick ``tick`` starts at ``sim_time_ns``. ``published`` maps
    "<key>|<instance>" to the last header.seq published there before this tick, so a
    receiver can wait until it has seen everything it must process in this tick."""

    TYPE = "Clock"
    header: Header = field(header_spec())
    tick: int = field(int_spec(0, _U64))
    sim_time_ns: int = field(int_spec(0, _U64))
    published: dict[str, int] = field(dict_spec(str_spec(256), int_spec(0, _U64)))


@dataclass(frozen=True)
class ClockAck(Message):
    """A service finished tick ``tick``; ``published`` as in Clock, for what it sent."""

    TYPE = "ClockAck"
    header: Header = field(header_spec())
    tick: int = field(int_spec(0, _U64))
    published: dict[str, int] = field(dict_spec(str_spec(256), int_spec(0, _U64)))


MAVLINK_DIRECTIONS = ("tx", "rx")
"""tx: flight control to the vehicle; rx: the vehicle to flight control."""


MAVLINK_FRAME_MAX = 280
"""Bytes in the longest MAVLink 2 frame (signed, full payload)."""
MAVLINK_BATCH_MAX = 256
"""Frames in one MavlinkFrames at most."""


@dataclass(frozen=True)
class MavlinkFrames(Message):
    """The MAVLink frames that crossed flight control's link in one direction since its last such message (flight control
    --tap-mavlink), for recordings. A batch: the link's ~170 frames/s cost the stack ~20 messages/s."""

    TYPE = "MavlinkFrames"
    header: Header = field(header_spec())
    direction: str = field(str_spec(2, MAVLINK_DIRECTIONS), doc="tx: to the vehicle; rx: from it")
    wall_ns: np.ndarray = field(array_spec("int64", (None,), max_elems=MAVLINK_BATCH_MAX),
                                doc="when the link sent or read each frame (wall clock, ns since the epoch)")
    lengths: np.ndarray = field(array_spec("uint16", (None,), max_elems=MAVLINK_BATCH_MAX), doc="each frame's bytes")
    data: np.ndarray = field(array_spec("uint8", (None,), max_elems=MAVLINK_BATCH_MAX * MAVLINK_FRAME_MAX),
                             doc="the frames end to end, headers and checksums included")

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.lengths) != len(self.wall_ns):
            raise MessageError("MavlinkFrames.lengths", f"{len(self.lengths)} lengths for {len(self.wall_ns)} frames")
        if len(self.lengths) and not 1 <= int(self.lengths.min()) <= int(self.lengths.max()) <= MAVLINK_FRAME_MAX:
            raise MessageError("MavlinkFrames.lengths", f"{self.lengths.tolist()[:8]}: each must be in [1, {MAVLINK_FRAME_MAX}] bytes")
        if int(self.lengths.sum()) != len(self.data):
            raise MessageError("MavlinkFrames.data", f"{len(self.data)} bytes; the lengths add up to {int(self.lengths.sum())}")

    def frames(self) -> list[tuple[int, bytes]]:
        """(wall_ns, frame bytes) of each frame, in order."""
        ends = np.cumsum(self.lengths, dtype=np.int64)
        raw = self.data.tobytes()
        return [(int(t), raw[e - n:e]) for t, n, e in zip(self.wall_ns, self.lengths.astype(np.int64), ends, strict=True)]


ALL_MESSAGES: tuple[type[Message], ...] = (
    Header,
    CameraIntrinsics,
    Pose,
    RgbdFrame,
    Features,
    Action,
    VelocitySetpoint,
    Telemetry,
    Odometry,
    ObstacleDistance,
    Geofence,
    EpisodeCommand,
    EpisodeResult,
    Health,
    Clock,
    ClockAck,
    MavlinkFrames,
)

BY_TYPE: dict[str, type[Message]] = {m.TYPE: m for m in ALL_MESSAGES}
"""Each message class by its wire ``_type``."""


def decode_any(data: bytes | bytearray | memoryview) -> Message:
    """The message a payload holds, whatever its type (a recorder hears every key): MessageError if none."""
    import msgpack

    try:
        kind = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False, max_bin_len=64 << 20).get("_type")
    except Exception as e:  # msgpack raises many types, and a non-map has no .get; all mean "not a message"
        raise MessageError("payload", f"not a msgpack map ({type(e).__name__}: {e})") from None
    if kind not in BY_TYPE:
        raise MessageError("_type", f"message type {kind!r} unknown; valid: {sorted(BY_TYPE)}")
    return BY_TYPE[kind].from_bytes(data)
