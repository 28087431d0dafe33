import dataclasses
import json

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aion_msgs import (
    ALL_MESSAGES,
    Action,
    CameraIntrinsics,
    Clock,
    ClockAck,
    EpisodeCommand,
    EpisodeResult,
    Features,
    Geofence,
    Header,
    Health,
    MavlinkFrames,
    MessageError,
    ObstacleDistance,
    Odometry,
    Pose,
    RgbdFrame,
    Telemetry,
    VelocitySetpoint,
    keys,
)


def hdr(seq: int = 3) -> Header:
    return Header(seq=seq, stamp_ns=123456789, source="test")


def samples():
    rng = np.random.default_rng(0)
    h, w = 8, 10
    frame = RgbdFrame(
        header=hdr(),
        episode_id=1,
        rgb=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
        depth_m=rng.uniform(0, 5, (h, w)).astype(np.float32),
        instance_seg=rng.integers(-1, 5, (h, w)).astype(np.int32),
        instance_classes={1: "Mug", 2: "Toaster"},
        intrinsics=CameraIntrinsics(5.0, 5.0, 4.5, 3.5, w, h),
        camera_pitch_rad=0.52,
        altitude_m=1.2,
        target_class="Mug",
        gt_pose=Pose(1.0, 2.0, 1.2, 0.3),
    )
    feats = Features(
        header=hdr(),
        episode_id=1,
        frame_seq=3,
        frame_stamp_ns=5,
        target_class="Mug",
        f_dist=np.linspace(0, 1, 30, dtype=np.float32),
        f_roi=np.array([0.1, -0.2, 0.5, 1.2], np.float32),
        f_bbox=np.array([0.5, 0.5, 0.1, 0.1, 0.01, 1.2], np.float32),
        f_semantic=np.zeros(9, np.float32),
        target_detected=True,
        detection_count=2,
        altitude_m=1.2,
        target_range_m=1.4,
        f_objects=np.tile(np.array([[1.0, 0.5, 0.4, 0.02]], np.float32), (65, 1)),
        f_map=np.eye(48, dtype=np.uint8)[None].repeat(3, axis=0),
    )
    return [
        hdr(),
        CameraIntrinsics(5.0, 5.0, 4.5, 3.5, 10, 8),
        Pose(1.0, 2.0, 3.0, -1.0),
        frame,
        feats,
        Action(header=hdr(), episode_id=1, action=2, policy="scripted", frame_seq=3, frame_stamp_ns=5),
        VelocitySetpoint(header=hdr(), forward_m_s=0.8, left_m_s=0.0, up_m_s=0.0, yaw_rate_rad_s=0.1, frame_seq=3, frame_stamp_ns=5),
        Telemetry(hdr(), 1.0, 2.0, -1.2, 0.1, 0.0, 0.0, 0.3, 1.2, True, "OFFBOARD", 0),
        Odometry(hdr(), 1.0, -2.0, -1.2, 0.3),
        ObstacleDistance(hdr(), 1, 3, 5, np.r_[np.full(18, 250), np.full(54, 65535)].astype(np.uint16), 5.0, -42.5, 5, 300),
        Geofence(hdr(), 1, -0.5, 9.5, -7.0, 0.2, 0.3, 2.4),
        EpisodeCommand(header=hdr(), command="reset", scene_id="Beechwood", target_class="Laptop", seed=4),
        EpisodeResult(hdr(), 1, "Beechwood", "Laptop", 4, True, 10, 8, 1, 3.2, 2.9, 0.5, "done"),
        Health(hdr(), "policy", "policy-1", {"actions_out": 2.7}, {"decode_errors/aion/perception/features": 3}),
        Clock(hdr(), 7, 175_000_000, {"aion/sim/frame|sim-1": 3}),
        ClockAck(hdr(), 7, {"aion/perception/features|perception-1": 3}),
        MavlinkFrames(hdr(), "tx", np.array([5_000, 5_100], np.int64), np.array([len(_heartbeat())] * 2, np.uint16),
                      np.frombuffer(_heartbeat() * 2, np.uint8)),
    ]


def _heartbeat() -> bytes:
    from pymavlink.dialects.v20 import common as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=191)
    return bytes(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav))


def _eq(a, b):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
        elif dataclasses.is_dataclass(x):
            _eq(x, y)
        else:
            assert x == y, f.name


def test_every_message_has_a_sample():
    assert {type(m) for m in samples()} == set(ALL_MESSAGES)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    back = type(msg).from_bytes(msg.to_bytes())
    _eq(msg, back)


def test_wrong_type_is_rejected_with_field():
    data = samples()[5].to_bytes()  # an Action
    with pytest.raises(MessageError) as e:
        VelocitySetpoint.from_bytes(data)
    assert "_type" in e.value.field


def test_bad_values_name_the_field():
    with pytest.raises(MessageError, match="Action.action"):
        Action(header=hdr(), episode_id=1, action=9, policy="x", frame_seq=0, frame_stamp_ns=0)
    with pytest.raises(MessageError, match="forward_m_s.*not finite"):
        VelocitySetpoint(header=hdr(), forward_m_s=float("nan"), left_m_s=0, up_m_s=0, yaw_rate_rad_s=0, frame_seq=0, frame_stamp_ns=0)
    frame = samples()[3]
    wire = msgpack.unpackb(frame.to_bytes(), raw=False, strict_map_key=False)
    wire["depth_m"]["dtype"] = "float64"
    with pytest.raises(MessageError, match="depth_m"):
        RgbdFrame.from_bytes(msgpack.packb(wire, use_bin_type=True))
    wire = msgpack.unpackb(frame.to_bytes(), raw=False, strict_map_key=False)
    wire["header"]["schema_version"] = 99
    with pytest.raises(MessageError, match="schema version 99"):
        RgbdFrame.from_bytes(msgpack.packb(wire, use_bin_type=True))
    wire = msgpack.unpackb(frame.to_bytes(), raw=False, strict_map_key=False)
    wire["rgb"]["data"] = wire["rgb"]["data"][:-1]
    with pytest.raises(MessageError, match="rgb.*bytes do not fit"):
        RgbdFrame.from_bytes(msgpack.packb(wire, use_bin_type=True))


def test_features_reject_nan():
    f = samples()[4]
    wire = msgpack.unpackb(f.to_bytes(), raw=False, strict_map_key=False)
    arr = np.frombuffer(wire["f_dist"]["data"], np.float32).copy()
    arr[0] = np.nan
    wire["f_dist"]["data"] = arr.tobytes()
    with pytest.raises(MessageError, match="f_dist.*NaN"):
        Features.from_bytes(msgpack.packb(wire, use_bin_type=True))
    wire = msgpack.unpackb(f.to_bytes(), raw=False, strict_map_key=False)
    wire["target_range_m"] = -2.0  # -1 is 'none detected'; below it is nothing
    with pytest.raises(MessageError, match=r"Features.target_range_m.*outside \[-1.0"):
        Features.from_bytes(msgpack.packb(wire, use_bin_type=True))


def test_no_pickle_on_the_wire():
    data = samples()[3].to_bytes()
    assert b"numpy" not in data and b"\x80\x04" not in data[:2]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512), st.sampled_from(ALL_MESSAGES))
def test_random_bytes_only_raise_message_error(data, cls):
    try:
        cls.from_bytes(data)
    except MessageError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_truncated_and_mutated_messages_only_raise_message_error(data):
    msg = data.draw(st.sampled_from(samples()))
    raw = msg.to_bytes()
    cut = data.draw(st.integers(0, len(raw) - 1))
    flips = data.draw(st.lists(st.tuples(st.integers(0, len(raw) - 1), st.integers(0, 255)), max_size=4))
    mutated = bytearray(raw)
    for i, b in flips:
        mutated[i] = b
    for blob in (raw[:cut], bytes(mutated)):
        try:
            type(msg).from_bytes(blob)
        except MessageError:
            pass


@settings(max_examples=100, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8) | st.binary(max_size=8),
                    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=12),
       st.sampled_from(ALL_MESSAGES))
def test_foreign_msgpack_only_raises_message_error(obj, cls):
    try:
        cls.from_bytes(msgpack.packb(obj, use_bin_type=True))
    except MessageError:
        pass


def test_keys_are_distinct():
    topics = [f() for f in keys.ALL_TOPICS] + [keys.episode_control()]
    assert len(set(topics)) == len(topics)
    assert all(t.startswith("aion/") for t in topics)
    assert keys.frames("lab2") == "lab2/sim/frame"


def test_object_states_must_be_rows_of_four_finite_values():
    good = next(m for m in samples() if isinstance(m, Features))
    with pytest.raises(MessageError, match="f_objects"):
        dataclasses.replace(good, f_objects=np.zeros((65, 3), np.float32))
    with pytest.raises(MessageError, match="f_objects"):
        dataclasses.replace(good, f_objects=np.full((65, 4), np.nan, np.float32))


def test_map_must_be_three_uint8_layers_and_odometry_finite():
    good = next(m for m in samples() if isinstance(m, Features))
    with pytest.raises(MessageError, match="f_map.*shape"):
        dataclasses.replace(good, f_map=np.zeros((2, 48, 48), np.uint8))
    with pytest.raises(MessageError, match="f_map.*dtype float32"):
        dataclasses.replace(good, f_map=np.zeros((3, 48, 48), np.float32))
    with pytest.raises(MessageError, match="Odometry.yaw_rad.*not finite"):
        Odometry(hdr(), 1.0, 2.0, -1.0, float("inf"))


def test_mavlink_frames_lengths_must_cover_the_bytes():
    good = next(m for m in samples() if isinstance(m, MavlinkFrames))
    assert [t for t, _ in good.frames()] == [5_000, 5_100] and all(f == _heartbeat() for _, f in good.frames())
    with pytest.raises(MessageError, match="MavlinkFrames.data.*add up to"):
        dataclasses.replace(good, data=good.data[:-1])
    with pytest.raises(MessageError, match="MavlinkFrames.lengths.*2 lengths for 1 frames"):
        dataclasses.replace(good, wall_ns=good.wall_ns[:1])
    with pytest.raises(MessageError, match="MavlinkFrames.lengths.*must be in"):
        dataclasses.replace(good, lengths=np.array([0, 2 * len(_heartbeat())], np.uint16))


# -- JSON (recordings) -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_json_round_trip_is_exact_and_matches_its_schema(msg):
    import jsonschema

    from aion_msgs.jsonio import from_json, json_schema, to_json

    obj = json.loads(json.dumps(to_json(msg)))
    jsonschema.Draft202012Validator(json_schema(type(msg))).validate(obj)
    assert from_json(obj).to_bytes() == msg.to_bytes()
    assert from_json(obj, type(msg)).to_bytes() == msg.to_bytes()


def test_json_errors_name_the_field():
    from aion_msgs.jsonio import from_json, to_json

    obj = to_json(samples()[3])
    with pytest.raises(MessageError, match="RgbdFrame.rgb.data"):
        from_json({**obj, "rgb": {**obj["rgb"], "data": "not base64!"}})
    with pytest.raises(MessageError, match="_type"):
        from_json(obj, Features)



def test_json_array_held_in_another_channel_matches_the_schema_and_needs_its_bytes():
    import jsonschema

    from aion_msgs.jsonio import from_json, json_schema, to_json

    frame = samples()[3]
    ref = json.loads(json.dumps(to_json(frame, {"rgb": "/camera/rgb"})))
    assert ref["rgb"] == {"dtype": "uint8", "shape": list(frame.rgb.shape), "channel": "/camera/rgb"}
    jsonschema.Draft202012Validator(json_schema(type(frame))).validate(ref)
    with pytest.raises(jsonschema.ValidationError):  # neither bytes nor a channel
        jsonschema.Draft202012Validator(json_schema(type(frame))).validate({**ref, "rgb": {"dtype": "uint8", "shape": [1]}})
    with pytest.raises(MessageError, match="RgbdFrame.rgb.*channel '/camera/rgb'"):
        from_json(ref)
    back = {**ref, "rgb": {"dtype": "uint8", "shape": ref["rgb"]["shape"], "data": frame.rgb.tobytes()}}  # as the reader joins it
    assert from_json(back).to_bytes() == frame.to_bytes()


def test_committed_schemas_are_the_generated_ones():
    from aion_msgs.jsonio import SCHEMAS_FILE, all_schemas

    assert json.loads(SCHEMAS_FILE.read_text()) == all_schemas(), "a message changed: run python -m aion_msgs.jsonio --write"
