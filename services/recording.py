"""What a recording holds and how it is read back: the MCAP layout shared by the recorder, the replay and reports.

Every Zenoh key of the namespace is one JSON channel, its topic the key below the namespace (``/sim/frame``), its
schema generated from aion_msgs (aion_msgs.jsonio): the record a replay reads, bit for bit (a camera frame's pixels
and depth are stored once, in the typed image channels its JSON names, FRAME_ARRAYS; the reader joins them). Beside
them, typed Foxglove channels (protobuf schemas from foxglove-sdk) that Foxglove and other MCAP tools draw without this
package: the camera, depth, the target's detections, the drone's pose, transform and trajectory.

Times: a message's log time is when the recorder received it (wall clock), its publish time the stamp it carries
(``header.stamp_ns``: the stack clock, the simulator's in lockstep). Chunks are ZSTD-compressed with CRCs and
closed at least once a second, so a recorder killed outright leaves a file readable up to its last second.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import cv2
import foxglove.messages as fg
import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Header, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from scipy.spatial.transform import Rotation

from aion_msgs import SCHEMA_VERSION, EpisodeResult, Features, MavlinkFrames, Message, RgbdFrame, Telemetry
from aion_msgs.jsonio import from_json, json_schema, to_json

PROFILE = "aion"
"""The MCAP profile: channels as laid out here."""
METADATA = "aion"
"""The metadata record with the run's provenance, the namespace and the wire schema version."""
CAMERA_FRAME, BODY_FRAME, WORLD_FRAME = "camera", "base_link", "world"
"""Foxglove frames: the camera's optical frame, the body (FLU), and the world (x north, y west, z up: LOCAL_NED turned
so that z is up, as Foxglove's 3D panel expects)."""
TRAJECTORY_PERIOD_NS = 1_000_000_000
"""The trajectory channel repeats the episode's path once a second (each message holds it all)."""
TRAJECTORY_STEP_M = 0.02
"""A pose joins the trajectory once the drone moved this far from the last one kept."""
RESET_JUMP_M = 1.0
"""A jump in telemetry longer than this is an episode reset: the trajectory starts again."""
FRAME_ARRAYS = {"rgb": "/camera/rgb", "depth_m": "/camera/depth"}
"""RgbdFrame's arrays and the typed channel whose message of the frame's stamp holds each one's bytes."""


class RecordingError(RuntimeError):
    """A recording that cannot be read as one (another version, not MCAP, not ours)."""


@dataclass
class TypedChannels:
    """Turns aion messages into Foxglove messages: (topic, schema class, message) triples."""

    compress: bool = False
    """Camera RGB as PNG (foxglove.CompressedImage) instead of raw."""
    _size: tuple[int, int] = (0, 0)
    _path: list[tuple[float, float, float, float]] = field(default_factory=list)
    _last_path_ns: int | None = None

    def convert(self, topic: str, msg: Message) -> list[tuple[str, Any]]:
        if isinstance(msg, RgbdFrame):
            return self._frame(msg)
        if isinstance(msg, Telemetry):
            return self._telemetry(msg)
        if isinstance(msg, Features):
            return self._detections(msg)
        return []

    def _frame(self, f: RgbdFrame) -> list[tuple[str, Any]]:
        t = stamp(f.header.stamp_ns)
        h, w = f.rgb.shape[:2]
        self._size = (w, h)
        if self.compress:
            ok, png = cv2.imencode(".png", cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
            rgb: Any = fg.CompressedImage(timestamp=t, frame_id=CAMERA_FRAME, data=png.tobytes(), format="png")
        else:
            rgb = fg.RawImage(timestamp=t, frame_id=CAMERA_FRAME, width=w, height=h, encoding="rgb8", step=w * 3, data=f.rgb.tobytes())
        depth = fg.RawImage(timestamp=t, frame_id=CAMERA_FRAME, width=w, height=h, encoding="32FC1", step=w * 4,
                            data=np.ascontiguousarray(f.depth_m, np.float32).tobytes())
        k = f.intrinsics
        calib = fg.CameraCalibration(timestamp=t, frame_id=CAMERA_FRAME, width=w, height=h, distortion_model="plumb_bob",
                                     D=[0.0] * 5, K=[k.fx_px, 0, k.cx_px, 0, k.fy_px, k.cy_px, 0, 0, 1],
                                     R=[1, 0, 0, 0, 1, 0, 0, 0, 1], P=[k.fx_px, 0, k.cx_px, 0, 0, k.fy_px, k.cy_px, 0, 0, 0, 1, 0])
        mount = fg.FrameTransform(timestamp=t, parent_frame_id=BODY_FRAME, child_frame_id=CAMERA_FRAME,
                                  translation=fg.Vector3(x=0.0, y=0.0, z=0.0), rotation=quaternion(camera_in_body(f.camera_pitch_rad)))
        return [("/camera/rgb", rgb), ("/camera/depth", depth), ("/camera/calibration", calib), ("/tf", mount)]

    def _telemetry(self, m: Telemetry) -> list[tuple[str, Any]]:
        t = stamp(m.header.stamp_ns)
        x, y, z, yaw = m.north_m, -m.east_m, -m.down_m, -m.yaw_rad  # NED -> x north, y west, z up; yaw CCW
        position, orientation = fg.Vector3(x=x, y=y, z=z), quaternion(Rotation.from_euler("z", yaw))
        pose = fg.Pose(position=position, orientation=orientation)
        out: list[tuple[str, Any]] = [
            ("/tf", fg.FrameTransform(timestamp=t, parent_frame_id=WORLD_FRAME, child_frame_id=BODY_FRAME,
                                      translation=position, rotation=orientation)),
            ("/drone/pose", fg.PoseInFrame(timestamp=t, frame_id=WORLD_FRAME, pose=pose))]
        last = self._path[-1] if self._path else None
        if last is not None and math.dist(last[:3], (x, y, z)) > RESET_JUMP_M:
            self._path.clear()
        if not self._path or math.dist(self._path[-1][:3], (x, y, z)) >= TRAJECTORY_STEP_M:
            self._path.append((x, y, z, yaw))
        if self._last_path_ns is None or m.header.stamp_ns - self._last_path_ns >= TRAJECTORY_PERIOD_NS:
            self._last_path_ns = m.header.stamp_ns
            poses = [fg.Pose(position=fg.Vector3(x=a, y=b, z=c), orientation=quaternion(Rotation.from_euler("z", d)))
                     for a, b, c, d in self._path]
            out.append(("/drone/trajectory", fg.PosesInFrame(timestamp=t, frame_id=WORLD_FRAME, poses=poses)))
        return out

    def _detections(self, f: Features) -> list[tuple[str, Any]]:
        """The target's box on the camera image, stamped with the frame's capture so Foxglove draws it on that image."""
        w, h = self._size
        t = stamp(f.frame_stamp_ns)
        if not f.target_detected or not w:
            return [("/camera/detections", fg.ImageAnnotations())]
        cx, cy, bw, bh = (float(v) for v in f.f_bbox[:4])
        x0, y0, x1, y1 = (cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h
        green = fg.Color(r=0.1, g=0.9, b=0.2, a=1.0)
        box = fg.PointsAnnotation(timestamp=t, type=fg.PointsAnnotationType.LineLoop, thickness=2.0, outline_color=green,
                                  points=[fg.Point2(x=x0, y=y0), fg.Point2(x=x1, y=y0), fg.Point2(x=x1, y=y1), fg.Point2(x=x0, y=y1)])
        label = fg.TextAnnotation(timestamp=t, position=fg.Point2(x=x0, y=max(y0 - 2, 0)), font_size=10.0, text_color=green,
                                  text=f"{f.target_class} ({f.detection_count})", background_color=fg.Color(r=0, g=0, b=0, a=0.6))
        return [("/camera/detections", fg.ImageAnnotations(points=[box], texts=[label]))]


def scene_update(scene_id: str, target: str, t_ns: int) -> fg.SceneUpdate:
    """The house as boxes in the world frame (the simulator's: x north, y west, z up): walls grey, furniture pale,
    every instance of the target red. Floors and ceilings are left out so the 3D panel looks in from above."""
    from sim.envs import load_scene

    spec = load_scene(scene_id)
    t = stamp(t_ns)

    def cube(centre: Any, half: Any, yaw: float, rgba: tuple[float, float, float, float]) -> fg.CubePrimitive:
        return fg.CubePrimitive(pose=fg.Pose(position=fg.Vector3(x=float(centre[0]), y=float(centre[1]), z=float(centre[2])),
                                             orientation=quaternion(Rotation.from_euler("z", yaw))),
                                size=fg.Vector3(x=2 * float(half[0]), y=2 * float(half[1]), z=2 * float(half[2])),
                                color=fg.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))

    walls = [cube(b.center_m, b.half_m, 0.0, (0.35, 0.35, 0.38, 0.35)) for b in spec.structure if b.kind == "wall"]
    furniture = [cube(c, h, yaw, (0.9, 0.1, 0.1, 0.9) if o.class_name == target else (0.7, 0.7, 0.65, 0.5))
                 for o in spec.objects for c, h, yaw in o.world_boxes()]
    return fg.SceneUpdate(entities=[
        fg.SceneEntity(timestamp=t, frame_id=WORLD_FRAME, id="house", cubes=walls + furniture,
                       metadata=[fg.KeyValuePair(key="scene_id", value=scene_id), fg.KeyValuePair(key="target", value=target)])])


def stamp(t_ns: int) -> fg.Timestamp:
    return fg.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def quaternion(r: Rotation) -> fg.Quaternion:
    x, y, z, w = r.as_quat()
    return fg.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def camera_in_body(pitch_rad: float) -> Rotation:
    """The optical frame (x right, y down, z along the axis) in the body (FLU), the axis pitched ``pitch_rad`` down."""
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    z = np.array([c, 0.0, -s])
    x = np.array([0.0, -1.0, 0.0])
    return Rotation.from_matrix(np.stack([x, np.cross(z, x), z], axis=1))


@dataclass(frozen=True)
class Record:
    """One message on one channel, encoded: what both sinks, the file and the live view, take."""

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    data: bytes
    log_ns: int
    publish_ns: int


class Layout:
    """Turns each aion message into the records of every channel it feeds: its key's JSON channel, the typed
    Foxglove channels, and at an episode's end the house it flew in."""

    def __init__(self, compress: bool = False) -> None:
        self.typed = TypedChannels(compress=compress)
        self._episode_start: dict[int, tuple[int, int]] = {}
        """Per episode id, the log time and stamp of its first frame: where its house's SceneUpdate goes."""
        self.schemas: dict[str, tuple[str, bytes]] = {}
        """Schema name -> (encoding, data), as first met."""
        from pymavlink.dialects.v20 import common as mavlink2

        self._mavlink = mavlink2.MAVLink(None)
        self._mavlink.robust_parsing = True
        """Decodes flight control's tapped frames (MavlinkFrames) into each message's fields, as pymavlink names them."""

    def encode(self, topic: str, msg: Message, log_ns: int) -> list[Record]:
        publish_ns = msg.header.stamp_ns if hasattr(msg, "header") else log_ns
        name = f"aion.{msg.TYPE}"
        if name not in self.schemas:
            self.schemas[name] = ("jsonschema", json.dumps(json_schema(type(msg))).encode())
        obj = to_json(msg, FRAME_ARRAYS if isinstance(msg, RgbdFrame) else None)
        out = [Record(topic, name, "jsonschema", "json", json.dumps(obj, separators=(",", ":")).encode(), log_ns, publish_ns)]
        out += [self._typed(t, fmsg, log_ns, publish_ns) for t, fmsg in self.typed.convert(topic, msg)]
        if isinstance(msg, MavlinkFrames):
            out += self._mavlink_records(msg, log_ns)
        if isinstance(msg, RgbdFrame):
            self._episode_start.setdefault(msg.episode_id, (log_ns, publish_ns))
        elif isinstance(msg, EpisodeResult) and msg.episode_id in self._episode_start:
            # the judge names the house only at the end; the boxes go in at the episode's first frame (MCAP's index
            # orders by log time, so a reader sees them from the start)
            start_log, start_stamp = self._episode_start.pop(msg.episode_id)
            out.append(self._typed("/scene", scene_update(msg.scene_id, msg.target_class, start_stamp), start_log, start_stamp))
        return out

    def _mavlink_records(self, msg: MavlinkFrames, log_ns: int) -> list[Record]:
        """Each frame on ``/mavlink/<direction>/<NAME>``, its publish time when the link sent or read it."""
        return [Record(f"/mavlink/{msg.direction}/{m.get_type()}", "", "", "json", json.dumps(m.to_dict(), default=str).encode(), log_ns, t_ns)
                for t_ns, data in msg.frames() for m in self._mavlink.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]

    def _typed(self, topic: str, fmsg: Any, log_ns: int, publish_ns: int) -> Record:
        s = type(fmsg).get_schema()
        self.schemas.setdefault(s.name, (s.encoding, s.data))
        return Record(topic, s.name, s.encoding, "protobuf", fmsg.encode(), log_ns, publish_ns)


class McapSink:
    """One MCAP file: the layout's channels, provenance as metadata."""

    def __init__(self, stream: IO[bytes], metadata: dict[str, str], compress: bool = False, layout: Layout | None = None) -> None:
        self.writer = Writer(stream, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True)
        self.writer.start(profile=PROFILE, library="aion services.recorder")
        self.writer.add_metadata(METADATA, {**metadata, "schema_version": str(SCHEMA_VERSION)})
        self.writer.flush()
        self.layout = layout or Layout(compress)
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def add(self, topic: str, msg: Message, log_ns: int) -> list[Record]:
        """The message on its key's JSON channel and what the typed channels make of it; returns those records."""
        records = self.layout.encode(topic, msg, log_ns)
        for r in records:
            self.write(r)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        return records

    def write(self, r: Record) -> None:
        key = (r.topic, r.schema_name)
        if key not in self._channels:
            if not r.schema_name:  # self-describing JSON (decoded MAVLink)
                self._schemas[""] = 0
            elif r.schema_name not in self._schemas:
                encoding, data = self.layout.schemas[r.schema_name]
                self._schemas[r.schema_name] = self.writer.register_schema(r.schema_name, encoding, data)
            self._channels[key] = self.writer.register_channel(r.topic, r.message_encoding, self._schemas[r.schema_name])
        self.writer.add_message(self._channels[key], log_time=r.log_ns, publish_time=r.publish_ns, data=r.data)

    def flush(self) -> None:
        """Close the chunk in progress and push it to disk: what a kill cannot take back."""
        self.writer.flush()

    def finish(self) -> None:
        self.writer.finish()


class LiveSink:
    """The same channels served live over the Foxglove WebSocket protocol (foxglove-sdk), loopback by default."""

    def __init__(self, layout: Layout, host: str = "127.0.0.1", port: int = 8765) -> None:
        import foxglove

        self.foxglove, self.layout = foxglove, layout
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name="aion", host=host, port=port, context=self.context)
        self._channels: dict[tuple[str, str], Any] = {}

    @property
    def port(self) -> int:
        return int(self.server.port)

    def write(self, r: Record) -> None:
        key = (r.topic, r.schema_name)
        if key not in self._channels:
            encoding, data = self.layout.schemas.get(r.schema_name, ("", b""))
            schema = self.foxglove.Schema(name=r.schema_name, encoding=encoding, data=data) if r.schema_name else None
            self._channels[key] = self.foxglove.Channel(r.topic, schema=schema, message_encoding=r.message_encoding, context=self.context)
        self._channels[key].log(r.data, log_time=r.log_ns)

    def close(self) -> None:
        self.server.stop()


@dataclass(frozen=True)
class Recorded:
    """One message of a recording's JSON channels, decoded."""

    topic: str
    log_ns: int
    publish_ns: int
    msg: Message


def _records(path: Path) -> Iterator[Any]:
    """Every record in file order, chunks opened and CRCs checked, up to the last complete one: a recorder killed
    mid-chunk leaves a file that ends there, and reads as far as it goes."""
    with open(path, "rb") as f:
        try:
            yield from StreamReader(f, validate_crcs=True).records
        except (EndOfFile, struct.error):  # the file ends inside a record (struct: inside its length fields)
            return
        except McapError as e:
            raise RecordingError(f"{path}: not a readable MCAP file ({type(e).__name__}: {e})") from None


def metadata(path: Path) -> dict[str, str]:
    """The recording's aion metadata; RecordingError if it is not one of ours or of another schema version."""
    header, meta = None, None
    for r in _records(path):
        if isinstance(r, Header):
            header = r
        elif isinstance(r, Metadata) and r.name == METADATA:
            meta = dict(r.metadata)
            break
    if header is None or header.profile != PROFILE or meta is None:
        raise RecordingError(f"{path}: profile {header.profile if header else None!r} without aion metadata: not an aion recording")
    if meta.get("schema_version") != str(SCHEMA_VERSION):
        raise RecordingError(f"{path}: recorded with wire schema version {meta.get('schema_version')}; this build reads "
                             f"version {SCHEMA_VERSION} only (replay it with the release that recorded it)")
    return meta


def messages(path: Path, topics: set[str] | None = None) -> Iterator[Recorded]:
    """The messages of the keys' JSON channels (schema ``aion.*``) in file order (``topics``: only those), as far as
    the file goes; a frame's arrays joined back from the image channels that hold them."""
    metadata(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[str, bool, Schema | None]] = {}
    images = ImageDecoder()
    waiting: dict[tuple[str, int], tuple[dict[str, Any], str, McapMessage, str]] = {}
    """(image channel, publish time) -> the frame's JSON waiting for it, its topic, its record, the field."""
    for r in _records(path):
        if isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, Channel):
            schema = schemas.get(r.schema_id)
            channels[r.id] = (r.topic, r.message_encoding == "json" and schema is not None and schema.name.startswith("aion."), schema)
        elif isinstance(r, McapMessage):
            topic, ours, schema = channels[r.channel_id]
            if ours and (topics is None or topic in topics):
                obj = json.loads(r.data)
                refs = held_elsewhere(obj)
                for field_name, channel in refs:
                    waiting[(channel, r.publish_time)] = (obj, topic, r, field_name)
                if not refs:
                    yield Recorded(topic, r.log_time, r.publish_time, from_json(obj))
            elif (key := (topic, r.publish_time)) in waiting and schema is not None:
                obj, frame_topic, frame, field_name = waiting.pop(key)
                arr = obj[field_name]
                obj[field_name] = {"dtype": arr["dtype"], "shape": arr["shape"], "data": images.pixels(schema, r.data)}
                if not held_elsewhere(obj):
                    yield Recorded(frame_topic, frame.log_time, frame.publish_time, from_json(obj))


def held_elsewhere(obj: dict[str, Any]) -> list[tuple[str, str]]:
    """(field, channel) of each array of a JSON message whose bytes are in another channel (aion_msgs.jsonio.to_json)."""
    return [(k, v["channel"]) for k, v in obj.items() if isinstance(v, dict) and "channel" in v and "data" not in v]


class ImageDecoder:
    """A typed image record's bytes, as the frame held them: RawImage's data as is, CompressedImage's PNG decoded
    (lossless) to RGB. Protobuf classes are built from the schema the file carries."""

    def __init__(self) -> None:
        self._classes: dict[int, Any] = {}

    def pixels(self, schema: Schema, data: bytes) -> bytes:
        msg = self._class(schema).FromString(data)
        if schema.name == "foxglove.CompressedImage":
            bgr = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise RecordingError(f"a {schema.name} whose {msg.format!r} data does not decode")
            return bytes(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).tobytes())
        return bytes(msg.data)

    def _class(self, schema: Schema) -> Any:
        if schema.id not in self._classes:
            from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

            pool = descriptor_pool.DescriptorPool()
            for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                pool.Add(fd)
            self._classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        return self._classes[schema.id]
