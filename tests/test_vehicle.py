"""The PX4-compatible vehicle over real MAVLink bytes on loopback UDP, driven by sim time."""

import os
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from aion_msgs import Header, Odometry  # noqa: E402
from services.vehicle import PX4_MAIN_OFFBOARD, Px4Vehicle, decode_custom_mode  # noqa: E402
from sim.drone import DynamicMotion  # noqa: E402
from sim.world import World  # noqa: E402
from tests.helpers import empty_room  # noqa: E402

mav = mavutil.mavlink


def _udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def rig():
    world = World(empty_room(10.0, 6.0))
    motion = DynamicMotion(world)
    motion.reset(np.array([2.0, 3.0, 1.2]), 0.0)
    port = _udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    vehicle = Px4Vehicle(motion, f"127.0.0.1:{port}")
    yield world, motion, vehicle, gcs
    vehicle.close()
    gcs.close()
    world.close()


def _run(vehicle, motion, gcs, seconds, t0, setpoint=None, dt=0.02):
    """Advance sim time; optionally stream a BODY_NED velocity setpoint at 1/dt Hz. Returns msgs seen."""
    seen = []
    t = t0
    while t < t0 + seconds:
        if setpoint is not None:
            gcs.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_BODY_NED, 1479, 0, 0, 0, *setpoint, 0, 0, 0, 0, 0)
        time.sleep(0.001)
        vehicle.tick(t)
        motion.advance(dt)
        t += dt
        while (m := gcs.recv_match(blocking=False)) is not None:
            seen.append(m)
    return t, seen


def _physics_thread(vehicle, motion, speedup=1.0):
    """Tick the vehicle and fly the physics on a thread, ``speedup`` times the wall clock, until the event is set."""
    stop = threading.Event()

    def physics():
        t, last = 0.0, time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            vehicle.tick(t)
            motion.advance(speedup * (now - last))
            t += speedup * (now - last)
            last = now
            time.sleep(0.004)

    th = threading.Thread(target=physics, daemon=True)
    th.start()
    return stop, th


def _ack(seen, cmd):
    acks = [m for m in seen if m.get_type() == "COMMAND_ACK" and m.command == cmd]
    return acks[-1].result if acks else None


def test_px4_heartbeat_arming_offboard_and_failsafe(rig):
    world, motion, vehicle, gcs = rig
    t, seen = _run(vehicle, motion, gcs, 1.1, 0.0)
    hb = [m for m in seen if m.get_type() == "HEARTBEAT"][-1]
    assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav.MAV_TYPE_QUADROTOR
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    kinds = {m.get_type() for m in seen}
    assert {"LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "ALTITUDE", "SYS_STATUS", "HOME_POSITION", "GLOBAL_POSITION_INT"} <= kinds
    # OFFBOARD before any setpoint stream is refused
    gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, PX4_MAIN_OFFBOARD, 0, 0, 0, 0, 0)
    t, seen = _run(vehicle, motion, gcs, 0.2, t)
    assert _ack(seen, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    t, seen = _run(vehicle, motion, gcs, 1.2, t, setpoint=(0.0, 0.0, 0.0, 0.0))
    assert _ack(seen, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, PX4_MAIN_OFFBOARD, 0, 0, 0, 0, 0)
    t, seen = _run(vehicle, motion, gcs, 0.3, t, setpoint=(0.0, 0.0, 0.0, 0.0))
    assert _ack(seen, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED and vehicle.mode_name == "OFFBOARD"
    # forward 0.8 m/s in BODY_NED for 3 s: the drone (yaw 0 = north = world +x) moves +x
    x0 = motion.position_m[0]
    t, seen = _run(vehicle, motion, gcs, 3.0, t, setpoint=(0.8, 0.0, 0.0, 0.0))
    assert motion.position_m[0] - x0 > 1.2
    hb = [m for m in seen if m.get_type() == "HEARTBEAT"][-1]
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and decode_custom_mode(hb.custom_mode)[0] == PX4_MAIN_OFFBOARD
    lpn = [m for m in seen if m.get_type() == "LOCAL_POSITION_NED"][-1]
    assert lpn.vx > 0.5 and abs(lpn.vy) < 0.1
    # the stream stops: after COM_OF_LOSS_T (1 s) the vehicle leaves OFFBOARD and holds
    t, seen = _run(vehicle, motion, gcs, 0.9, t)
    assert vehicle.mode_name == "OFFBOARD"
    t, seen = _run(vehicle, motion, gcs, 0.3, t)
    assert vehicle.mode_name == "HOLD" and vehicle.failsafe and vehicle.stats.failsafes == 1
    t, seen = _run(vehicle, motion, gcs, 2.5, t)
    assert np.linalg.norm(motion.velocity_m_s) < 0.1
    hb = [m for m in seen if m.get_type() == "HEARTBEAT"][-1]
    assert hb.system_status == mav.MAV_STATE_CRITICAL


def test_offboard_needs_one_fresh_setpoint_as_px4s_check_does(rig):
    """PX4 (commander/HealthAndArmingChecks/checks/offboardCheck.cpp) accepts OFFBOARD once a setpoint with a control mode
    is newer than COM_OF_LOSS_T: no stream of a second first. A setpoint older than that is lost."""
    world, motion, vehicle, gcs = rig
    t, _ = _run(vehicle, motion, gcs, 0.3, 0.0)
    gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    gcs.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_BODY_NED, 1479, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    t, _ = _run(vehicle, motion, gcs, 0.05, t)
    gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, PX4_MAIN_OFFBOARD, 0, 0, 0, 0, 0)
    t, seen = _run(vehicle, motion, gcs, 0.1, t)
    assert _ack(seen, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED and vehicle.mode_name == "OFFBOARD"
    t, _ = _run(vehicle, motion, gcs, 1.2, t)  # that one setpoint ages past COM_OF_LOSS_T: the failsafe, then no re-entry
    assert vehicle.mode_name == "HOLD" and vehicle.stats.failsafes == 1
    gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, PX4_MAIN_OFFBOARD, 0, 0, 0, 0, 0)
    t, seen = _run(vehicle, motion, gcs, 0.1, t)
    assert _ack(seen, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_TEMPORARILY_REJECTED and vehicle.mode_name == "HOLD"


def test_a_signing_vehicle_takes_signed_frames_only_as_px4_does(tmp_path):
    """With a MAVLink 2 signing key (mavlink_sign_control.cpp): an unsigned ARM or one signed with another key is
    dropped and counted, an unsigned HEARTBEAT is taken, the same key's ARM is accepted, and every frame the vehicle
    sends is signed."""
    from services import mavlink_signing

    key = mavlink_signing.read_key(str(mavlink_signing.write_key(tmp_path / "mavlink.key")))
    assert (tmp_path / "mavlink.key").stat().st_mode & 0o777 == 0o600
    with pytest.raises(ValueError, match="must hold 32 bytes"):
        mavlink_signing.read_key(str(tmp_path.joinpath("short.key").write_text("abcd") and tmp_path / "short.key"))
    world = World(empty_room(10.0, 6.0))
    motion = DynamicMotion(world)
    motion.reset(np.array([2.0, 3.0, 1.2]), 0.0)
    port = _udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    vehicle = Px4Vehicle(motion, f"127.0.0.1:{port}", signing_key=key)
    try:
        t, seen = _run(vehicle, motion, gcs, 1.1, 0.0)
        frames = [bytes(m.get_msgbuf()) for m in seen if m.get_type() != "BAD_DATA"]
        assert frames and all(f[0] == 0xFD and f[2] & 0x01 for f in frames)  # MAVLink 2, the "signed" incompat flag, each
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)  # unsigned
        mavlink_signing.sign(gcs, bytes(32))  # another key
        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        t, seen = _run(vehicle, motion, gcs, 0.3, t)
        assert not vehicle.armed and _ack(seen, mav.MAV_CMD_COMPONENT_ARM_DISARM) is None
        assert vehicle.stats.signing_rejected == 2  # the unsigned HEARTBEAT passed
        mavlink_signing.sign(gcs, key)
        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        t, seen = _run(vehicle, motion, gcs, 0.3, t)
        assert vehicle.armed and _ack(seen, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
        assert vehicle.stats.signing_rejected == 2
    finally:
        vehicle.close()
        gcs.close()
        world.close()


def test_unknown_commands_are_acked_unsupported_and_garbage_ignored(rig):
    world, motion, vehicle, gcs = rig
    t, _ = _run(vehicle, motion, gcs, 0.2, 0.0)
    gcs.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 5)
    gcs.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    gcs.port.sendto(b"\x00\xffnot mavlink at all" * 10, vehicle.conn.port.getsockname())
    t, seen = _run(vehicle, motion, gcs, 0.3, t)
    assert _ack(seen, mav.MAV_CMD_NAV_TAKEOFF) == mav.MAV_RESULT_UNSUPPORTED
    assert _ack(seen, mav.MAV_CMD_REQUEST_MESSAGE) == mav.MAV_RESULT_ACCEPTED
    assert any(m.get_type() == "AUTOPILOT_VERSION" for m in seen)


def test_mavsdk_arms_starts_offboard_and_moves_forward(rig):
    """The real MAVSDK library against the vehicle, stepped in real time on a thread."""
    import asyncio

    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard.offboard import OffboardAsync, VelocityBodyYawspeed

    world, motion, vehicle, gcs = rig
    gcs.close()  # free the port: MAVSDK listens there instead
    port = vehicle.conn.destination_addr[1]
    stop, th = _physics_thread(vehicle, motion)

    async def fly():
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None
        action, offboard = ActionAsync(system), OffboardAsync(system)
        await action.arm()
        # MAVSDK's documented flow: one setpoint, then start() at once (PX4's offboardCheck.cpp wants no more)
        await offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        await offboard.start()
        x0 = motion.position_m[0]
        await offboard.set_velocity_body(VelocityBodyYawspeed(0.8, 0.0, 0.0, 0.0))
        await asyncio.sleep(2.5)
        moved = motion.position_m[0] - x0
        await offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        destroy = getattr(sdk, "destroy", None)
        if destroy is not None:
            r = destroy()
            if asyncio.iscoroutine(r):
                await r
        return moved

    try:
        moved = asyncio.run(asyncio.wait_for(fly(), 40))
    finally:
        stop.set()
        th.join(5)
    assert vehicle.armed and vehicle.mode_name == "OFFBOARD"
    assert moved > 0.8, moved
    assert vehicle.stats.setpoints > 20


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_flight_control_links_read_the_vehicles_local_position(rig, backend):
    """The odometry flight control relays (perception --memory places f_map by it) is the vehicle's pose, in our frame again."""
    from services.flight_control import PymavlinkLink
    from services.perception import odometry_pose

    world, motion, vehicle, gcs = rig
    gcs.close()  # the link listens on the offboard port instead
    port = vehicle.conn.destination_addr[1]
    motion.reset(np.array([2.5, 3.5, 1.1]), 2.2)  # yaw past 90 degrees: a sign or axis slip shows
    if backend == "mavsdk":
        from services.mavsdk_link import MavsdkLink

        link = MavsdkLink(f"udpin://127.0.0.1:{port}")
    else:
        link = PymavlinkLink(f"udpin://127.0.0.1:{port}")
    t, t_end = 0.0, time.monotonic() + 20.0
    try:
        while link.pose_count < 3 and time.monotonic() < t_end:
            vehicle.tick(t)
            t += 0.02
            time.sleep(0.01)
            link.poll()
        assert link.pose_count >= 3 and link.pose_ned is not None
        n, e, d, yaw_ned = link.pose_ned
        assert (n, e, d, yaw_ned) == pytest.approx(vehicle.ned_state()[:3] + vehicle.ned_state()[6:], abs=1e-4)
        position_m, yaw_rad = odometry_pose(Odometry(Header(seq=0, stamp_ns=0, source="t"), n, e, d, yaw_ned), 1.1)
        assert position_m == pytest.approx(motion.position_m, abs=1e-4) and yaw_rad == pytest.approx(2.2, abs=1e-4)
    finally:
        link.close()


def test_the_mavsdk_backend_is_tapped_both_ways_through_a_relay(rig):
    """--tap-mavlink on the mavsdk backend: the vehicle's frames reach mavsdk_server through the relay (the pose
    arrives) and both directions are kept as decodable frames, as the pymavlink backend's tap keeps them."""
    from pymavlink.dialects.v20 import common as mavlink2

    from services.mavsdk_link import MavsdkLink

    world, motion, vehicle, gcs = rig
    gcs.close()
    port = vehicle.conn.destination_addr[1]
    link = MavsdkLink(f"udpin://127.0.0.1:{port}", tap=True)
    assert link._tap is not None and link._tap.inner_url != link.url
    seen: list = []
    t, t_end = 0.0, time.monotonic() + 20.0
    try:
        while (link.pose_count < 3 or not {f.direction for f in seen} >= {"rx", "tx"}) and time.monotonic() < t_end:
            vehicle.tick(t)
            t += 0.02
            time.sleep(0.01)
            link.poll()
            while link.tapped:
                seen.append(link.tapped.popleft())
        assert link.pose_count >= 3 and link.pose_ned == pytest.approx(vehicle.ned_state()[:3] + vehicle.ned_state()[6:], abs=1e-4)
    finally:
        link.close()
    rx = {f.name for f in seen if f.direction == "rx"}
    tx = {f.name for f in seen if f.direction == "tx"}
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "AUTOPILOT_VERSION"} <= rx and "COMMAND_LONG" in tx  # MAVSDK asks, the vehicle answers
    parser = mavlink2.MAVLink(None)
    for f in seen[:50]:
        assert parser.decode(bytearray(f.data)).get_type() == f.name and abs(f.wall_ns - time.time_ns()) < 60e9
    assert link._tap.forwarded["rx"] > 0 and link._tap.forwarded["tx"] > 0


def test_flight_control_logs_and_counts_every_failsafe_and_recovery(caplog):
    """A vehicle that drops out of OFFBOARD and comes back is never silent: both are logged and counted in Health."""
    from collections import Counter
    from types import SimpleNamespace

    from services.flight_control import FlightControl

    fc = object.__new__(FlightControl)
    fc.link = SimpleNamespace(connected=True, armed=True, offboard=False)
    fc.node = SimpleNamespace(counters=Counter())
    fc._in_offboard, fc._left_ns = False, 0
    caplog.set_level("INFO", logger="aion.flight")
    for t_s, offboard in ((1, False), (2, True), (3, True), (4, False), (8, True)):
        fc.link.offboard = offboard
        fc._watch_mode(int(t_s * 1e9))
    assert fc.node.counters == Counter(offboard_lost=1, offboard_recoveries=1)
    text = caplog.text
    assert "left OFFBOARD" in text and "recovered after 4.0 s" in text


SPEEDUP = 5.0
"""The example flows' sleeps are sim time: physics runs this much faster than the wall clock (their 26-55 s in 5-11 s).
MAVSDK resends setpoints at 20 Hz of wall time, 4 Hz of sim time: still well inside COM_OF_LOSS_T."""


def _example_flow(flow):
    """One of MAVSDK-Python's offboard examples (examples/offboard_{position_ned,velocity_ned,velocity_body}.py), call for call,
    in a 50 m hall around the local origin, on MAVSDK 4.x's asyncio binding; each sleep is divided by SPEEDUP. Returns the
    vehicle's NED pose (north, east, down, yaw deg) after each step, and the mode after offboard.stop()."""
    import asyncio

    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard.offboard import PositionNedYaw, VelocityBodyYawspeed, VelocityNedYaw

    world = World(empty_room(50.0, 50.0, ceiling=14.0, x0=-25.0, y0=-25.0))
    motion = DynamicMotion(world)
    motion.reset(np.array([0.0, 0.0, 0.3]), 0.0)
    port = _udp_port()
    vehicle = Px4Vehicle(motion, f"127.0.0.1:{port}")

    def pose():
        n, e, d, *_, yaw = vehicle.ned_state()
        return n, e, d, float(np.degrees(yaw)) % 360.0

    steps = {
        "position_ned": [(PositionNedYaw(0.0, 0.0, -5.0, 0.0), 10), (PositionNedYaw(5.0, 0.0, -5.0, 90.0), 10),
                         (PositionNedYaw(5.0, 10.0, -5.0, 90.0), 15), (PositionNedYaw(0.0, 10.0, 0.0, 180.0), 10)],
        "velocity_ned": [(VelocityNedYaw(0.0, 0.0, -2.0, 0.0), 4), (VelocityNedYaw(2.0, 0.0, 0.0, 90.0), 4), (VelocityNedYaw(-2.0, 0.0, 0.0, 270.0), 4),
                         (VelocityNedYaw(0.0, -2.0, 0.0, 90.0), 4), (VelocityNedYaw(0.0, 2.0, 0.0, 90.0), 4), (VelocityNedYaw(0.0, 0.0, 0.0, 180.0), 2),
                         (VelocityNedYaw(0.0, 0.0, 1.0, 0.0), 4)],
        "velocity_body": [(VelocityBodyYawspeed(0.0, 0.0, -1.0, 60.0), 5), (VelocityBodyYawspeed(0.0, 0.0, 0.0, -60.0), 5),
                          (VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0), 2), (VelocityBodyYawspeed(5.0, 0.0, 0.0, 30.0), 15),
                          (VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0), 5), (VelocityBodyYawspeed(0.0, -5.0, 0.0, 30.0), 15),
                          (VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0), 8)],
    }[flow]
    initial = {"position_ned": PositionNedYaw(0.0, 0.0, 0.0, 0.0), "velocity_ned": VelocityNedYaw(0.0, 0.0, 0.0, 0.0),
               "velocity_body": VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0)}[flow]

    async def fly():
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None
        action, offboard, telemetry = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
        async for health in telemetry.subscribe_health():  # what the examples wait for
            if health.is_global_position_ok and health.is_home_position_ok:
                break
        await action.arm()
        send = {"position_ned": offboard.set_position_ned, "velocity_ned": offboard.set_velocity_ned,
                "velocity_body": offboard.set_velocity_body}[flow]
        await send(initial)
        await offboard.start()
        poses = []
        for setpoint, sleep_s in steps:
            await send(setpoint)
            await asyncio.sleep(sleep_s / SPEEDUP)
            poses.append(pose())
        await offboard.stop()
        await asyncio.sleep(0.5)
        return poses, vehicle.mode_name

    stop, th = _physics_thread(vehicle, motion, SPEEDUP)
    try:
        return asyncio.run(asyncio.wait_for(fly(), 60))
    finally:
        stop.set()
        th.join(5)
        vehicle.close()
        world.close()


def _yaw_err_deg(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("flow", ["position_ned", "velocity_ned", "velocity_body"])
def test_mavsdk_offboard_examples_fly_as_on_px4(flow):
    """MAVSDK's three offboard examples, unchanged but for the binding and sped-up sleeps: each setpoint is reached (position
    and yaw through PX4's position and yaw gains), and offboard.stop() leaves OFFBOARD for Hold."""
    poses, mode_after_stop = _example_flow(flow)
    assert mode_after_stop == "HOLD"
    if flow == "position_ned":
        for (n, e, d, yaw), (n_sp, e_sp, d_sp, yaw_sp) in zip(poses[:3], [(0, 0, -5, 0), (5, 0, -5, 90), (5, 10, -5, 90)], strict=True):
            assert np.hypot(n - n_sp, e - e_sp) < 0.5 and abs(d - d_sp) < 0.3 and _yaw_err_deg(yaw, yaw_sp) < 5, (n, e, d, yaw)
        n, e, d, yaw = poses[3]
        assert np.hypot(n, e - 10) < 0.5 and d > -0.6 and _yaw_err_deg(yaw, 180) < 5, poses[3]  # down to the floor
    elif flow == "velocity_ned":
        assert -9.0 < poses[0][2] < -7.0  # 2 m/s up for 4 s
        assert 6.5 < poses[1][0] < 9.0 and _yaw_err_deg(poses[1][3], 90) < 5  # north, facing east
        assert _yaw_err_deg(poses[2][3], 270) < 5 and poses[2][0] < 3.0  # back south (3 m/s2 to turn 2 m/s around), facing west
        assert poses[3][1] < -5.0 and poses[4][1] > poses[3][1] + 4.0  # west, then back east
        assert _yaw_err_deg(poses[5][3], 180) < 5 and -5.5 < poses[6][2] < -3.0  # turned south, then 4 m down
    else:
        assert -6.0 < poses[0][2] < -4.5  # climbed 1 m/s for 5 s while turning
        assert _yaw_err_deg(poses[1][3], 0) < 20  # turned back about as far as it turned (the sped-up sleeps jitter)
        assert max(np.hypot(p[0], p[1]) for p in poses[3:]) > 8.0  # the 5 m/s circles carry it away from the start
