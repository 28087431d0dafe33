"""A PX4-compatible vehicle on a MAVLink 2 UDP endpoint, flying sim.drone.DynamicMotion.

It speaks the part of PX4 that offboard control uses (docs/reference.md section 6):
heartbeat with PX4's autopilot id and custom-mode encoding, ARM and
DO_SET_MODE acknowledged, OFFBOARD accepted once a velocity setpoint newer than
COM_OF_LOSS_T has arrived (PX4's own check, src/modules/commander/
HealthAndArmingChecks/checks/offboardCheck.cpp; its docs ask for a second of
stream first, its code does not, so MAVSDK's usual one-setpoint-then-start()
flow works as on PX4), velocity + yaw-rate setpoints in
BODY_NED or LOCAL_NED (type_mask 1479), the telemetry MAVSDK and
QGroundControl wait for, AUTOPILOT_VERSION / message-interval requests, and
the failsafe: no setpoint for COM_OF_LOSS_T leaves OFFBOARD for Hold.

Like PX4 SITL it sends to the offboard port (default udp 14540) where MAVSDK
(``udpin://0.0.0.0:14540``) or our flight control listens. Several targets
(``127.0.0.1:14540,127.0.0.1:14541``) are several MAVLink links, as PX4 runs one
mavlink instance per partner (src/modules/mavlink/mavlink_main.cpp): each gets
heartbeat and telemetry, commands are acknowledged on the link they came on, and
setpoints from any link fly the vehicle (a swapped-in flight control uses the
second). ``stats.stream_overlaps`` counts setpoints that came while another link
was streaming, which PX4 would take without a word.

Frames: world x = north, world y = west (z up), so NED east = -y, down = -z,
and NED yaw (clockwise from north) = -world yaw.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: MAVLink 2

from pymavlink import mavutil  # noqa: E402

from sim.drone import DynamicMotion  # noqa: E402

from . import mavlink_signing  # noqa: E402

mavlink = mavutil.mavlink

PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_LAND = 3, 6
MODE_NAMES = {(PX4_MAIN_OFFBOARD, 0): "OFFBOARD", (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER): "HOLD", (PX4_MAIN_POSCTL, 0): "POSCTL",
              (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND): "LAND", (PX4_MAIN_MANUAL, 0): "MANUAL", (PX4_MAIN_ALTCTL, 0): "ALTCTL"}
TYPE_MASK_VEL_YAWRATE = 1479
COM_OF_LOSS_T_S = 1.0
"""PX4's COM_OF_LOSS_T default: an offboard setpoint older than this is lost (no OFFBOARD; in OFFBOARD, the failsafe)."""
# Home of the local frame (a spot in Singapore, where AION was made); only for GLOBAL_POSITION_INT.
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 1.2966, 103.7764, 10.0


MPC_XY_P, MPC_Z_P = 0.95, 1.0
"""PX4's position gains (m/s per m of error; src/modules/mc_pos_control/multicopter_position_control_gain_params.yaml)."""
MPC_XY_VEL_MAX_M_S, MPC_Z_VEL_MAX_UP_M_S, MPC_Z_VEL_MAX_DN_M_S = 12.0, 3.0, 1.5
"""PX4's velocity limits (multicopter_position_control_limits_params.yaml)."""
MC_YAW_P, MC_YAWRATE_MAX_RAD_S = 2.8, math.radians(200.0)
"""PX4's yaw gain (rad/s per rad) and yaw-rate limit (src/modules/mc_att_control)."""


@dataclass
class Setpoint:
    """The latest offboard setpoint, in the message's own frame: NED position (LOCAL_NED only), velocity (BODY_NED:
    forward, right, down; LOCAL_NED: north, east, down), NED yaw or yaw rate (clockwise)."""

    position_ned_m: tuple[float, float, float] | None = None
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    body: bool = True
    yaw_ned_rad: float | None = None
    yaw_rate_ned_rad_s: float = 0.0


def custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def decode_custom_mode(mode: int) -> tuple[int, int]:
    return (mode >> 16) & 0xFF, (mode >> 24) & 0xFF


@dataclass
class VehicleStats:
    setpoints: int = 0
    commands: int = 0
    failsafes: int = 0
    rejected_offboard: int = 0
    stream_overlaps: int = 0
    obstacle_distances: int = 0
    signing_rejected: int = 0
    """Frames dropped for a missing or wrong MAVLink 2 signature (with a signing key; services.mavlink_signing)."""
    """OBSTACLE_DISTANCE messages received: a companion's depth view. PX4 feeds them to collision prevention, which
    acts in Position mode only (src/lib/collision_prevention), so in OFFBOARD they change nothing; kept for the count."""


def parse_target(target: str) -> list[tuple[str, int]]:
    """Comma-separated ``host:port`` of the MAVLink peers the vehicle sends to, one link each; a ValueError naming the field otherwise."""
    out = []
    for one in target.split(","):
        host, _, port = one.strip().rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"mavlink_target={target!r} must be host:port[,host:port] with ports in 1..65535, e.g. 127.0.0.1:14540")
        out.append((host, int(port)))
    return out


SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
           | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
"""SYS_STATUS present, enabled and healthy (PX4: src/modules/mavlink/streams/SYS_STATUS.hpp, from the health report): MAVSDK's
telemetry health (is_global_position_ok, armable) reads these bits, and its examples wait for them."""
OVERLAP_S = 0.1
"""A setpoint on one link less than this after one on another counts as two streams at once (20 Hz streams are 0.05 s apart)."""


class Px4Vehicle:
    """MAVLink side of the simulated drone. Call :meth:`tick` from the sim loop with sim time."""

    def __init__(self, motion: DynamicMotion, target: str = "127.0.0.1:14540", telemetry_hz: float = 30.0, signing_key: bytes = b"") -> None:
        self.motion = motion
        self.links = [mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=1, source_component=1, dialect="common")
                      for host, port in parse_target(target)]
        for link in self.links if signing_key else ():
            mavlink_signing.sign(link, signing_key)
        self.conn = self.links[0]
        """The link being answered (the one the message in hand came on); heartbeat and telemetry go to every link."""
        self._last_sp_link: dict[int, float] = {}
        self.armed = False
        self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER
        self.failsafe = False
        self.stats = VehicleStats()
        self.telemetry_period_s = 1.0 / telemetry_hz
        self._last_hb = -math.inf
        self._last_tel = -math.inf
        self._last_sp = -math.inf
        self.setpoint = Setpoint()
        self.t_s = 0.0

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get((self.main_mode, self.sub_mode), f"{self.main_mode}.{self.sub_mode}")

    @property
    def offboard(self) -> bool:
        return self.main_mode == PX4_MAIN_OFFBOARD

    def close(self) -> None:
        for link in self.links:
            link.close()

    # -- main hook ----------------------------------------------------------------------
    def tick(self, t_s: float) -> None:
        """Read MAVLink, apply the mode logic, command the motion, send heartbeat and telemetry."""
        self.t_s = t_s
        for i, link in enumerate(self.links):
            self.conn = link
            while True:
                try:
                    msg = link.recv_match(blocking=False)
                except (OSError, ValueError, mavlink.MAVError):
                    msg = None  # not MAVLink, or nobody listening yet: ignore like PX4 does
                if msg is None:
                    break
                self._handle(msg, i)
        self.stats.signing_rejected = sum(mavlink_signing.rejected(link) for link in self.links)
        if self.offboard and t_s - self._last_sp > COM_OF_LOSS_T_S:
            self._enter_failsafe()
        if self.armed and self.offboard:
            self.motion.set_velocity_body(*self.command())
        else:
            self.motion.set_velocity_body(0.0, 0.0, 0.0, 0.0)  # Hold: the position controller stops it
        for link in self.links:
            self.conn = link
            if t_s - self._last_hb >= 1.0:
                self._heartbeat()
            if t_s - self._last_tel >= self.telemetry_period_s:
                self._telemetry()
        if t_s - self._last_hb >= 1.0:
            self._last_hb = t_s
        if t_s - self._last_tel >= self.telemetry_period_s:
            self._last_tel = t_s

    def reset(self) -> None:
        """A new episode: keep arming and mode, forget the last setpoint."""
        self.setpoint = Setpoint()

    def rebase(self, t_s: float) -> None:
        """The sim clock jumped forward (lockstep episode alignment): carry the setpoint stream over, and restart
        telemetry and heartbeat on the new time, so their phase (which pose flight control's shield reads at an
        action) does not depend on when the reset arrived."""
        shift = t_s - self.t_s
        self._last_sp += shift
        self._last_hb = self._last_tel = -math.inf  # due at once: ``t - (t - period)`` may round below the period
        self._last_sp_link = {i: t + shift for i, t in self._last_sp_link.items()}
        self.t_s = t_s

    # -- inbound ----------------------------------------------------------------------------
    def _handle(self, msg, link: int = 0) -> None:  # noqa: ANN001 - pymavlink message classes
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg, link)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self.stats.commands += 1
            self._on_command(msg)
        elif kind == "SET_MODE":
            self._set_mode(msg.custom_mode >> 16 & 0xFF, msg.custom_mode >> 24 & 0xFF)
        elif kind == "OBSTACLE_DISTANCE":
            self.stats.obstacle_distances += 1

    def _on_setpoint(self, msg, link: int = 0) -> None:  # noqa: ANN001
        """Take position and/or velocity with yaw or yaw rate, as mavlink_receiver.cpp does (the type_mask's ignore bits);
        the controller in :meth:`command` follows it every tick."""
        mask = int(msg.type_mask)
        use_pos, use_vel = mask & 0b111 != 0b111, mask & 0b111000 != 0b111000
        frame = msg.coordinate_frame
        if not (use_pos or use_vel) or frame not in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_LOCAL_NED) or (
                use_pos and frame != mavlink.MAV_FRAME_LOCAL_NED):
            return  # acceleration or thrust only, other frames, body-frame positions: not emulated
        self.stats.setpoints += 1
        if any(t > self.t_s - OVERLAP_S for i, t in self._last_sp_link.items() if i != link):
            self.stats.stream_overlaps += 1
        self._last_sp_link[link] = self.t_s
        self._last_sp = self.t_s
        self.setpoint = Setpoint(
            position_ned_m=(float(msg.x), float(msg.y), float(msg.z)) if use_pos else None,
            velocity_m_s=(float(msg.vx), float(msg.vy), float(msg.vz)) if use_vel else (0.0, 0.0, 0.0),
            body=frame == mavlink.MAV_FRAME_BODY_NED,
            yaw_ned_rad=None if mask & (1 << 10) else float(msg.yaw),
            yaw_rate_ned_rad_s=0.0 if mask & (1 << 11) else float(msg.yaw_rate),
        )

    def command(self) -> tuple[float, float, float, float]:
        """The setpoint as a body-frame velocity (forward, left, up) and yaw rate (counter-clockwise): a position error
        through MPC_XY_P / MPC_Z_P plus the velocity feed-forward, clipped to MPC_XY_VEL_MAX and MPC_Z_VEL_MAX_UP/DN
        (mc_pos_control); a yaw error through MC_YAW_P, clipped to MC_YAWRATE_MAX (mc_att_control)."""
        sp = self.setpoint
        yaw = self.motion.yaw_rad  # world (counter-clockwise); NED yaw is -yaw
        if sp.body:
            fwd, left, up = sp.velocity_m_s[0], -sp.velocity_m_s[1], -sp.velocity_m_s[2]
        else:
            vn, ve, vd = sp.velocity_m_s
            if sp.position_ned_m is not None:
                n, e, d = self.ned_state()[:3]
                vn += MPC_XY_P * (sp.position_ned_m[0] - n)
                ve += MPC_XY_P * (sp.position_ned_m[1] - e)
                vd += MPC_Z_P * (sp.position_ned_m[2] - d)
            if (h := math.hypot(vn, ve)) > MPC_XY_VEL_MAX_M_S:
                vn, ve = vn * MPC_XY_VEL_MAX_M_S / h, ve * MPC_XY_VEL_MAX_M_S / h
            vd = min(max(vd, -MPC_Z_VEL_MAX_UP_M_S), MPC_Z_VEL_MAX_DN_M_S)
            vx_w, vy_w = vn, -ve  # world x north, y west
            fwd = math.cos(yaw) * vx_w + math.sin(yaw) * vy_w
            left = -math.sin(yaw) * vx_w + math.cos(yaw) * vy_w
            up = -vd
        if sp.yaw_ned_rad is not None:
            err = (sp.yaw_ned_rad - (-yaw) + math.pi) % (2 * math.pi) - math.pi
            yaw_rate_ned = min(max(MC_YAW_P * err, -MC_YAWRATE_MAX_RAD_S), MC_YAWRATE_MAX_RAD_S)
        else:
            yaw_rate_ned = sp.yaw_rate_ned_rad_s
        return fwd, left, up, -yaw_rate_ned

    def _offboard_available(self) -> bool:
        """PX4's offboardCheck.cpp: a setpoint with a control mode (here velocity, the only one taken) newer than COM_OF_LOSS_T."""
        return self.t_s - self._last_sp <= COM_OF_LOSS_T_S

    def _on_command(self, msg) -> None:  # noqa: ANN001
        cmd = msg.command
        result = mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = msg.param1 >= 0.5
            if not self.armed:
                self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            result = self._set_mode(int(msg.param2), int(msg.param3))
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            result = self._send_requested(int(msg.param1))
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = mavlink.MAV_RESULT_ACCEPTED
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._autopilot_version()
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self.conn.mav.command_ack_send(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _set_mode(self, main: int, sub: int) -> int:
        if main == PX4_MAIN_OFFBOARD:
            if not self._offboard_available():
                self.stats.rejected_offboard += 1
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self.failsafe = False
        self.main_mode, self.sub_mode = main, (sub if main == PX4_MAIN_AUTO else 0)
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter_failsafe(self) -> None:
        self.stats.failsafes += 1
        self.failsafe = True
        self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER
        self.setpoint = Setpoint()

    def _send_requested(self, msg_id: int) -> int:
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._autopilot_version()
        elif msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            self._home()
        elif msg_id in (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE):
            self._telemetry()
        else:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return mavlink.MAV_RESULT_ACCEPTED

    # -- outbound -----------------------------------------------------------------------------
    def _heartbeat(self) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = mavlink.MAV_STATE_CRITICAL if self.failsafe else (mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY)
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, custom_mode(self.main_mode, self.sub_mode), status)

    def ned_state(self) -> tuple[float, float, float, float, float, float, float]:
        p = self.motion.position_m
        v = self.motion.velocity_m_s
        return (float(p[0]), float(-p[1]), float(-p[2]), float(v[0]), float(-v[1]), float(-v[2]), float(-self.motion.yaw_rad))

    def _telemetry(self) -> None:
        ms = int(self.t_s * 1000) & 0xFFFFFFFF
        us = int(self.t_s * 1e6)
        n, e, d, vn, ve, vd, yaw = self.ned_state()
        m = self.conn.mav
        m.local_position_ned_send(ms, n, e, d, vn, ve, vd)
        m.attitude_send(ms, 0.0, 0.0, yaw, 0.0, 0.0, -self.motion.yaw_rate_rad_s)
        m.altitude_send(us, HOME_ALT_M - d, HOME_ALT_M - d, -d, -d, -d, -d)
        landed = mavlink.MAV_LANDED_STATE_IN_AIR if self.armed else mavlink.MAV_LANDED_STATE_ON_GROUND
        m.extended_sys_state_send(mavlink.MAV_VTOL_STATE_MC, landed)
        m.sys_status_send(SENSORS, SENSORS, SENSORS, 100, 16000, 500, 90, 0, 0, 0, 0, 0, 0)
        lat = HOME_LAT_DEG + n / 111_320.0
        lon = HOME_LON_DEG + e / (111_320.0 * math.cos(math.radians(HOME_LAT_DEG)))
        hdg = int((math.degrees(yaw) % 360) * 100)
        m.global_position_int_send(ms, int(lat * 1e7), int(lon * 1e7), int((HOME_ALT_M - d) * 1000), int(-d * 1000), int(vn * 100), int(ve * 100), int(vd * 100), hdg)
        if int(self.t_s) != int(self.t_s - self.telemetry_period_s):
            self._home()

    def _home(self) -> None:
        self.conn.mav.home_position_send(int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7), int(HOME_ALT_M * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _autopilot_version(self) -> None:
        caps = mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        self.conn.mav.autopilot_version_send(caps, 0x010E0000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)
