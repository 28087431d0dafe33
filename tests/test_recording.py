"""Recordings: the MCAP layout read back, a killed recorder's file, clear errors, and a recorded flight replayed."""

import json
import os
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from aion_msgs import SCHEMA_VERSION, Action, Telemetry
from aion_msgs import keys as K
from services.recorder import check_output
from services.recording import McapSink, RecordingError, messages, metadata
from tests.test_msgs import hdr, samples

ROOT = Path(__file__).resolve().parent.parent


def write(path: Path, msgs, meta=None, **kw) -> None:
    with open(path, "wb") as f:
        sink = McapSink(f, meta or {"run_command": "test"}, **kw)
        for i, m in enumerate(msgs):
            sink.add(f"/t/{type(m).__name__}", m, 1_000 + i)
        sink.finish()


def wait_live(node, role: str, timeout_s: float = 60.0) -> None:
    watch = node.watch(role)
    t_end = time.monotonic() + timeout_s
    while not watch.poll() and time.monotonic() < t_end:
        time.sleep(0.1)
    assert watch.poll(), f"{role} never went live"


def test_every_message_reads_back_exactly_with_foxglove_channels_beside(tmp_path):
    path = tmp_path / "r.mcap"
    msgs = samples()
    write(path, msgs)
    back = list(messages(path))
    assert [r.msg.to_bytes() for r in back] == [m.to_bytes() for m in msgs]
    assert [r.log_ns for r in back] == [1_000 + i for i in range(len(msgs))]
    assert all(r.publish_ns == m.header.stamp_ns for r, m in zip(back, msgs, strict=True) if hasattr(m, "header"))
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {ch.topic: (summary.schemas[ch.schema_id].name if ch.schema_id else '') for ch in summary.channels.values()}
    assert schemas["/camera/rgb"] == "foxglove.RawImage" and schemas["/camera/depth"] == "foxglove.RawImage"
    assert schemas["/tf"] == "foxglove.FrameTransform" and schemas["/drone/pose"] == "foxglove.PoseInFrame"
    assert schemas["/drone/trajectory"] == "foxglove.PosesInFrame" and schemas["/camera/detections"] == "foxglove.ImageAnnotations"
    assert schemas["/t/Features"] == "aion.Features" and schemas["/scene"] == "foxglove.SceneUpdate"  # Beechwood, from the result
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert schemas["/mavlink/tx/HEARTBEAT"] == ""  # flight control's tapped frame, decoded by pymavlink: self-describing JSON
    with open(path, "rb") as f:
        beats = [(m.publish_time, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages(topics=["/mavlink/tx/HEARTBEAT"])]
    assert [t for t, _ in beats] == [5_000, 5_100]  # one record per frame of the batch, at the time the link sent it
    assert all(b["mavpackettype"] == "HEARTBEAT" and b["type"] == 18 and b["system_status"] == 4 for _, b in beats)


def test_compressed_camera_decodes_to_the_published_pixels(tmp_path):
    import cv2
    import foxglove.messages as fg  # noqa: F401 - the schema names come from it

    frame = samples()[3]
    path = tmp_path / "c.mcap"
    write(path, [frame], compress=True)
    with open(path, "rb") as f:
        reader = make_reader(f)
        got = {ch.topic: (sch.name, m.data) for sch, ch, m in reader.iter_messages()}
    assert got["/camera/rgb"][0] == "foxglove.CompressedImage"
    # protobuf: the PNG is the one bytes field that starts with PNG's magic
    data = got["/camera/rgb"][1]
    png = data[data.index(b"\x89PNG"):]
    assert np.array_equal(cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB), frame.rgb)
    depth = got["/camera/depth"][1]
    assert frame.depth_m.tobytes() in depth  # 32FC1, the array's bytes as they were
    # stored once: the frame's JSON names the image channels, and reads back whole from them (PNG is lossless)
    stored = json.loads(got["/t/RgbdFrame"][1])
    assert stored["rgb"]["channel"] == "/camera/rgb" and stored["depth_m"]["channel"] == "/camera/depth" and "data" not in stored["rgb"]
    assert len(got["/t/RgbdFrame"][1]) < 2_000
    assert [r.msg.to_bytes() for r in messages(path)] == [frame.to_bytes()]


def test_truncated_file_reads_to_its_last_complete_chunk(tmp_path):
    path = tmp_path / "t.mcap"
    with open(path, "wb") as f:
        sink = McapSink(f, {})
        for i in range(30):
            sink.add("/flight/odometry", Telemetry(hdr(i), 1.0, 2.0, -1.0, 0, 0, 0, 0.1, 1.0, True, "OFFBOARD", 0), 10 + i)
            if i % 10 == 9:
                sink.flush()  # a chunk per 10, as the recorder closes one a second
        data = f.tell()
    raw = path.read_bytes()[:data - 5]  # killed mid-way through whatever came next: no summary, no footer
    path.write_bytes(raw)
    assert len(list(messages(path))) == 30
    path.write_bytes(raw[: len(raw) // 2])
    n = len(list(messages(path)))
    assert 0 < n < 30 and n % 10 == 0


def test_clear_errors_for_other_versions_and_files(tmp_path, monkeypatch):
    import services.recording

    path = tmp_path / "v.mcap"
    write(path, [samples()[5]])
    assert metadata(path)["schema_version"] == str(SCHEMA_VERSION)
    monkeypatch.setattr(services.recording, "SCHEMA_VERSION", SCHEMA_VERSION - 1)  # as an older build wrote it
    write(path, [samples()[5]])
    monkeypatch.undo()
    with pytest.raises(RecordingError, match=f"version {SCHEMA_VERSION - 1}; this build reads version {SCHEMA_VERSION}"):
        metadata(path)
    (tmp_path / "x.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not a readable MCAP"):
        metadata(tmp_path / "x.mcap")
    with pytest.raises(ValueError, match="must end in .mcap"):
        check_output(tmp_path / "r.txt")
    with pytest.raises(ValueError, match="exists; pass --overwrite"):
        check_output(tmp_path / "x.mcap")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):  # root writes anywhere
            with pytest.raises(ValueError, match="not writable"):
                check_output(ro / "r.mcap")
    finally:
        ro.chmod(0o700)


def test_recorder_killed_outright_leaves_a_readable_file(tmp_path):
    from services.common import Node, ServiceConfig, free_port

    port = free_port()
    ns = f"rec{os.getpid()}"
    out = tmp_path / "k.mcap"
    with Node("pub", ServiceConfig(instance="pub", ns=ns, connect="", listen=f"tcp/127.0.0.1:{port}", log_level="WARNING")) as node:
        proc = subprocess.Popen([sys.executable, "-m", "services.recorder", "--ns", ns, "--connect", f"tcp/127.0.0.1:{port}",
                                 "--out", str(out), "--flush-s", "0.2"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        try:
            wait_live(node, "recorder")
            for i in range(40):
                node.publish(K.actions(ns), Action(node.header("action"), 1, i % 5, "test", i, i))
                time.sleep(0.02)
            node.session.put(K.actions(ns), b"\x93garbage")  # counted and left out, never fatal
            time.sleep(1.0)  # > flush_s: the chunk with them is on disk
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
    got = [r.msg for r in messages(out) if isinstance(r.msg, Action)]
    assert [a.action for a in got] == [i % 5 for i in range(40)]


def test_recorded_flight_replays_into_the_same_services_exactly(tmp_path):
    """A flight recorded by run_stack --record, replayed into the perception and policy it names: every decision
    and every feature vector as recorded."""
    out = tmp_path / "stack"
    subprocess.run([sys.executable, "-m", "services.run_stack", "--record", "--episodes", "1", "--max-steps", "12", "--out", str(out)],
                   cwd=ROOT, check=True, timeout=400, capture_output=True)
    rec = next((out / "logs").glob("recording-*.mcap"))
    r = subprocess.run([sys.executable, "-m", "services.replay", str(rec), "--compare", "--out", str(tmp_path / "replay")],
                       cwd=ROOT, check=True, timeout=400, capture_output=True, text=True)
    result = json.loads((tmp_path / "replay" / "compare.json").read_text())
    assert result["matched"] >= 10 and result["agreement"] == 1.0, r.stdout[-2000:]
    assert result["features_differ"] == 0 and result["features_same"] >= 40, r.stdout[-2000:]


def test_lockstep_recording_replays_in_lockstep_exactly(tmp_path):
    """A dual_eval recording (lockstep on the sim clock) replayed on its recorded ticks: the policy's rate limit and
    holds fall on the recorded frames, so every decision and feature vector is as recorded."""
    subprocess.run([sys.executable, "-m", "services.dual_eval", "--impls", "aion", "--episodes", "1", "--max-steps", "8", "--houses", "Chemistry",
                    "--record", "--out", str(tmp_path / "table"), "--logs", str(tmp_path / "logs")], cwd=ROOT, check=True, timeout=400, capture_output=True)
    rec = next((tmp_path / "logs").glob("*/recording-*.mcap"))
    meta = metadata(rec)
    assert meta["clock"] == "sim" and meta["topology"] == "one host, loopback peers" and meta["checkpoints"] and json.loads(meta["episodes"])
    r = subprocess.run([sys.executable, "-m", "services.replay", str(rec), "--compare", "--out", str(tmp_path / "replay")],
                       cwd=ROOT, check=True, timeout=400, capture_output=True, text=True)
    assert "in lockstep on the recorded sim clock" in r.stdout and " ticks in " in r.stdout
    result = json.loads((tmp_path / "replay" / "compare.json").read_text())
    assert result["clock"] == "sim" and result["matched"] >= 20 and result["agreement"] == 1.0, r.stdout[-2000:]
    assert result["features_differ"] == 0 and result["features_same"] >= 100, r.stdout[-2000:]


def test_live_view_serves_camera_and_pose_to_a_foxglove_client(tmp_path):
    """The recorder's --foxglove-port speaks Foxglove's WebSocket protocol: channels advertised, an image and a
    pose received after subscribing."""
    import struct

    from websockets.sync.client import connect

    from services.common import Node, ServiceConfig, free_port

    zport, wport, ns = free_port(), free_port(), f"live{os.getpid()}"
    frame, telemetry = samples()[3], samples()[7]
    assert isinstance(telemetry, Telemetry)
    with Node("pub", ServiceConfig(instance="pub", ns=ns, connect="", listen=f"tcp/127.0.0.1:{zport}", log_level="WARNING")) as node:
        proc = subprocess.Popen([sys.executable, "-m", "services.recorder", "--ns", ns, "--connect", f"tcp/127.0.0.1:{zport}",
                                 "--foxglove-port", str(wport)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        try:
            wait_live(node, "recorder")
            channels: dict[str, int] = {}
            got: set[str] = set()
            with connect(f"ws://127.0.0.1:{wport}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
                t_end = time.monotonic() + 30
                while time.monotonic() < t_end and got != {"/camera/rgb", "/drone/pose"}:
                    node.publish(K.frames(ns), frame, large=True)
                    node.publish(K.telemetry(ns), telemetry)
                    try:
                        m = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    if isinstance(m, str):
                        msg = json.loads(m)
                        if msg["op"] == "advertise":
                            new = {c["topic"]: c["id"] for c in msg["channels"] if c["topic"] in ("/camera/rgb", "/drone/pose")}
                            assert all(c["schemaName"].startswith("foxglove.") for c in msg["channels"] if c["topic"] in new)
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": cid, "channelId": cid} for cid in new.values()]}))
                            channels.update(new)
                    elif m[0] == 1:  # message data: opcode, subscription id, log time, payload
                        sub = struct.unpack("<I", m[1:5])[0]
                        got |= {t for t, cid in channels.items() if cid == sub}
                        if sub == channels.get("/camera/rgb"):
                            assert frame.rgb.tobytes() in m  # the published pixels, rgb8
            assert got == {"/camera/rgb", "/drone/pose"}
        finally:
            proc.terminate()
            proc.wait(20)


def test_episode_reports_fetch_their_frames_in_one_pass_that_stops_when_all_are_found(tmp_path, monkeypatch):
    from aion_msgs import CameraIntrinsics, Header, RgbdFrame
    from services import episode_report

    def frame(ep: int, seq: int) -> RgbdFrame:
        return RgbdFrame(header=Header(seq=seq, stamp_ns=1_000 + seq, source="cam"), episode_id=ep, rgb=np.full((8, 8, 3), seq, np.uint8),
                         depth_m=np.ones((8, 8), np.float32), intrinsics=CameraIntrinsics(4.0, 4.0, 4.0, 4.0, 8, 8),
                         camera_pitch_rad=0.5, altitude_m=1.0, target_class="Mug")

    path = tmp_path / "r.mcap"
    with open(path, "wb") as f:
        sink = McapSink(f, {"run_command": "test"})
        for seq in range(1, 31):
            sink.add("/sim/frame", frame(1 if seq <= 15 else 2, seq), 1_000 + seq)
        sink.finish()
    read: list[int] = []
    real = episode_report.messages

    def counting(p, topics=None):  # noqa: ANN001, ANN202
        for r in real(p, topics):
            read.append(r.msg.header.seq)
            yield r

    monkeypatch.setattr(episode_report, "messages", counting)
    got = episode_report.frames_of(path, {(1, 4), (2, 20), (2, 99)})
    assert sorted(got) == [(1, 4), (2, 20)] and int(got[(2, 20)].rgb[0, 0, 0]) == 20 and len(read) == 30  # (2, 99) absent: to the end
    read.clear()
    assert sorted(episode_report.frames_of(path, {(1, 4), (2, 20)})) == [(1, 4), (2, 20)] and read[-1] == 20  # stops at the last one wanted
    assert episode_report.frames_of(path, set()) == {}


def test_recorder_writes_on_idle_cores_until_it_falls_behind():
    """The writing thread runs on SCHED_IDLE while it keeps up; IDLE_LAG_S behind it takes its niceness back (counted),
    and returns to SCHED_IDLE once the queue is empty."""
    import threading
    from collections import Counter
    from types import SimpleNamespace

    from services.recorder import IDLE_LAG_S, Recorder

    seen: list[int] = []

    def in_thread() -> None:  # its own thread: the test's main thread keeps its policy
        rec = Recorder.__new__(Recorder)
        rec.node, rec.queue, rec._idle = SimpleNamespace(counters=Counter()), deque(), False
        rec.pace(True)
        seen.append(os.sched_getscheduler(0))
        rec.queue.append((time.time_ns() - int((IDLE_LAG_S + 1) * 1e9), "/k", b""))
        rec.pace(True)
        seen.append(os.sched_getscheduler(0))
        rec.queue.clear()
        rec.pace(True)
        seen.append(os.sched_getscheduler(0))
        rec.pace(False)
        seen.append(os.sched_getscheduler(0))
        seen.append(rec.node.counters["fell_behind"])

    t = threading.Thread(target=in_thread)
    t.start()
    t.join()
    assert seen == [os.SCHED_IDLE, os.SCHED_OTHER, os.SCHED_IDLE, os.SCHED_OTHER, 1]
