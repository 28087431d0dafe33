"""Flight control: discrete actions -> held velocity references -> MAVLink offboard setpoints.

    python -m services.flight_control --mavlink-url udpin://127.0.0.1:14540

Forward is 0.8 m/s, Ascend/Descend +-0.15 m/s, turns +-25 deg/s (paper Sec. V);
each action is held for ``--action-hold-s`` and setpoints stream at 20 Hz.
It arms and switches to OFFBOARD itself once the stream has run; it hovers
when the action is stale or missing, and on Done it hovers and reports to the
simulator's judge. It relays the vehicle's local position (LOCAL_POSITION_NED
with ATTITUDE's yaw) as Odometry. Only actions of the newest live policy instance are
followed; while a new one takes over the drone hovers. Only the newest live
flight control streams (services.common.Succession): one swapped in on a second
MAVLink link of the vehicle waits until the old one has gone quiet, then flies
on from the action being held.

The same command flies a real PX4 SITL (which sends to udp 14540):
``python -m services.flight_control --mavlink-url udpin://0.0.0.0:14540``.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from aion_msgs import (
    Action,
    EpisodeCommand,
    EpisodeResult,
    Geofence,
    Header,
    MavlinkFrames,
    ObstacleDistance,
    Odometry,
    VelocitySetpoint,
)
from aion_msgs import keys as K
from aion_msgs.messages import MAVLINK_BATCH_MAX
from sim.clearance import BODY_CLEARANCE_M
from sim.drone import DONE, action_velocity

from . import mavlink_signing
from .common import Node, ServiceConfig, Succession, now_ns, run_main
from .mavlink_tap import Tapped
from .shield import KINDS, Pose, Shield, valid_setpoint

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink
log = logging.getLogger("aion.flight")
PX4_OFFBOARD = 6
POLL_S = 0.002
TAP_PERIOD_S = 0.1
"""--tap-mavlink publishes the frames of its link at least this often, in batches (each frame keeps its own time)."""
"""Actions are polled this often; the 20 Hz stream and new actions go out from the same loop."""
HANDOVER_GAP_S = 0.3
"""A flight control taking over from a live one sends its first setpoint this long after it went live, and only once no
other instance's setpoint has been seen for QUIET_S: the old one has gone quiet, so two never stream at once. The
vehicle holds the last setpoint meanwhile (PX4 does until COM_OF_LOSS_T, 1 s)."""
QUIET_S = 0.15


@dataclass
class FlightConfig(ServiceConfig):
    mavlink_url: str = "udpin://127.0.0.1:14540"
    """Where to listen for the vehicle: udpin://host:port (PX4 SITL and our sim send to 14540)."""
    backend: str = "pymavlink"
    """MAVLink library: pymavlink or mavsdk."""
    action_hold_s: float = 0.5
    """How long each action's velocity reference is held."""
    setpoint_hz: float = 20.0
    """Setpoint stream rate (PX4 needs > 2 Hz)."""
    shield: str = "on"
    """on: every setpoint is limited so the drone can stop short of what the depth camera saw and stays in the geofence
    (services.shield); off: setpoints as the actions ask, the paper's setup. Malformed input gets a hover either way."""
    shield_margin_m: float = BODY_CLEARANCE_M
    """Closest the body's centre may come to an obstacle: its 0.12 m radius and 3 cm."""
    shield_max_age_s: float = 0.5
    """Obstacle data older than this is none: no horizontal motion until fresh data comes (PX4's CP_GO_NO_DATA = 0)."""
    shield_memory_s: float = 3.0
    """How long each scan stays in the shield's map, placed by odometry where it was taken (PX4's sector timeout,
    RANGE_STREAM_TIMEOUT_US, is 0.5 s; 3 s, chosen on the validation houses, keeps a corner the +-37.5 deg camera passed)."""
    shield_near_memory_s: float = 0.0
    """How long the points a scan saw within 0.5 m of the body stay in the shield's map while the body is within 1 m of
    them (services.shield), for a drone that creeps longer than ``shield_memory_s`` beside what it passed; 0: none."""
    shield_delay_s: float = 0.05
    """Added to each plan's horizon for the odometry's age on arrival and the vehicle's reaction (PX4's CP_DELAY plays
    this part there; the stack's own: telemetry at 30 Hz, setpoints taken at the next 25 ms sim tick)."""
    shield_guide_deg: float = 0.0
    """How far left or right the shield may turn a command with an obstacle within reach, to the direction with the most
    room (PX4's CP_GUIDE_ANG, 30 deg there); 0: it only slows or stops it, as chosen on the validation houses (the
    same SR, fewer false vetoes; docs/stack.md)."""
    fence: str = ""
    """Geofence north_min,north_max,east_min,east_max,alt_min,alt_max (m, LOCAL_NED, altitude above the floor);
    '' takes the scene's bounds the simulator publishes."""
    mavlink_signing_key: str = ""
    """A MAVLink 2 signing key file (services.mavlink_signing), the vehicle's own: sign every frame, take only signed
    ones but HEARTBEAT and RADIO_STATUS (pymavlink backend); '' signs nothing."""
    tap_mavlink: bool = False
    """Publish every MAVLink frame of the link, both ways, as MavlinkFrames (what a recording decodes); on the mavsdk
    backend through a relay in front of mavsdk_server (services.mavlink_tap), whose traffic stays inside it otherwise."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.shield not in ("on", "off"):
            raise ValueError(f"shield {self.shield!r} unknown; valid: ['off', 'on']")
        if not 0.0 <= self.shield_margin_m <= 2.0 or not 0.0 < self.shield_max_age_s <= 5.0:
            raise ValueError(f"shield_margin_m={self.shield_margin_m} must be in [0, 2] m and shield_max_age_s={self.shield_max_age_s} in (0, 5] s")
        if not 0.0 <= self.shield_memory_s <= 20.0:
            raise ValueError(f"shield_memory_s={self.shield_memory_s} must be in [0, 20] s")
        if not 0.0 <= self.shield_near_memory_s <= 300.0:
            raise ValueError(f"shield_near_memory_s={self.shield_near_memory_s} must be in [0, 300] s")
        if not 0.0 <= self.shield_delay_s <= 1.0:
            raise ValueError(f"shield_delay_s={self.shield_delay_s} must be in [0, 1] s")
        if not 0.0 <= self.shield_guide_deg <= 90.0:
            raise ValueError(f"shield_guide_deg={self.shield_guide_deg} must be in [0, 90] deg (PX4's CP_GUIDE_ANG range)")
        parse_fence(self.fence)
        if self.backend not in ("pymavlink", "mavsdk"):
            raise ValueError(f"backend {self.backend!r} unknown; valid: ['mavsdk', 'pymavlink']")
        if not self.mavlink_url.startswith("udpin://"):
            raise ValueError(f"mavlink_url {self.mavlink_url!r} must look like udpin://127.0.0.1:14540")
        if self.mavlink_signing_key:
            mavlink_signing.read_key(self.mavlink_signing_key)
            if self.backend != "pymavlink":
                raise ValueError(f"mavlink_signing_key with backend {self.backend!r}: signing is wired to the pymavlink backend only")
        if self.setpoint_hz <= 2.0:
            raise ValueError(f"setpoint_hz={self.setpoint_hz} must exceed 2 (PX4 leaves OFFBOARD below that)")


def parse_fence(text: str) -> Geofence | None:
    """--fence as a Geofence (None for ''); a ValueError naming the field otherwise."""
    if not text:
        return None
    try:
        v = [float(x) for x in text.split(",")]
        if len(v) != 6:
            raise ValueError
        return Geofence(Header(0, 0, "config"), 0, *v)
    except Exception as e:  # float() or the message's own check
        raise ValueError(f"fence={text!r} must be north_min,north_max,east_min,east_max,alt_min,alt_max (m), each min below its max"
                         f"{': ' + str(e) if str(e) else ''}") from None


class PymavlinkLink:
    """Offboard control over pymavlink, as an onboard computer would do it."""

    def __init__(self, url: str, signing_key: bytes = b"") -> None:
        hostport = url.removeprefix("udpin://")
        self.conn = mavutil.mavlink_connection(f"udpin:{hostport}", source_system=255, source_component=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, dialect="common")
        if signing_key:
            mavlink_signing.sign(self.conn, signing_key)
        self.target = (1, 1)
        self.heartbeat_ns = 0
        self.armed = False
        self.offboard = False
        self.t0_ns = now_ns()
        self.pose_ned: tuple[float, float, float, float] | None = None
        """North, east, down (m) of the latest LOCAL_POSITION_NED and the latest ATTITUDE yaw (rad, clockwise from north)."""
        self.velocity_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
        """North, east, down (m/s) of the latest LOCAL_POSITION_NED."""
        self.pose_count = 0
        self._yaw_rad: float | None = None
        self.tapped: deque[Tapped] | None = None
        """With tap(): each MAVLink frame sent or received since the last drain."""

    def tap(self) -> None:
        self.tapped = deque(maxlen=4096)
        self.conn.mav.set_send_callback(self._sent)

    def _sent(self, msg: Any) -> None:
        if self.tapped is not None:
            self.tapped.append(Tapped("tx", msg.get_type(), time.time_ns(), bytes(msg.get_msgbuf())))

    def poll(self) -> None:
        position = None
        while True:
            try:
                msg = self.conn.recv_match(blocking=False)
            except (OSError, ValueError, mavlink.MAVError):
                msg = None
            if msg is None:
                break
            kind = msg.get_type()
            if self.tapped is not None and kind != "BAD_DATA":
                self.tapped.append(Tapped("rx", kind, time.time_ns(), bytes(msg.get_msgbuf())))
            if kind == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                self.target = (msg.get_srcSystem(), msg.get_srcComponent())
                self.heartbeat_ns = now_ns()
                self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self.offboard = (msg.custom_mode >> 16) & 0xFF == PX4_OFFBOARD
            elif kind == "LOCAL_POSITION_NED":
                position = (float(msg.x), float(msg.y), float(msg.z))
                self.velocity_ned = (float(msg.vx), float(msg.vy), float(msg.vz))
            elif kind == "ATTITUDE":
                self._yaw_rad = float(msg.yaw)
        if position is not None and self._yaw_rad is not None:  # PX4 sends both each cycle: pair the newest of each
            self.pose_ned = (*position, self._yaw_rad)
            self.pose_count += 1

    @property
    def connected(self) -> bool:
        return self.heartbeat_ns > 0 and now_ns() - self.heartbeat_ns < 3_000_000_000

    def send_velocity_body(self, forward_m_s: float, left_m_s: float, up_m_s: float, yaw_rate_rad_s: float) -> None:
        """BODY_NED: x forward, y right, z down; yaw rate clockwise positive."""
        ms = (now_ns() - self.t0_ns) // 1_000_000 & 0xFFFFFFFF
        self.conn.mav.set_position_target_local_ned_send(
            ms, *self.target, mavlink.MAV_FRAME_BODY_NED, 1479, 0, 0, 0, forward_m_s, -left_m_s, -up_m_s, 0, 0, 0, 0, -yaw_rate_rad_s
        )

    def send_obstacle_distance(self, scan: ObstacleDistance) -> None:
        """OBSTACLE_DISTANCE, as a companion computer sends its depth camera's view to PX4."""
        self.conn.mav.obstacle_distance_send(
            scan.frame_stamp_ns // 1000, mavlink.MAV_DISTANCE_SENSOR_UNKNOWN, [int(d) for d in scan.distances_cm], 0,
            scan.min_distance_cm, scan.max_distance_cm, scan.increment_deg, scan.angle_offset_deg, mavlink.MAV_FRAME_BODY_FRD)

    def arm(self) -> None:
        self.conn.mav.command_long_send(*self.target, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)

    def start_offboard(self) -> None:
        self.conn.mav.command_long_send(*self.target, mavlink.MAV_CMD_DO_SET_MODE, 0, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_OFFBOARD, 0, 0, 0, 0, 0)

    def close(self) -> None:
        self.conn.close()


class FlightControl:
    def __init__(self, cfg: FlightConfig, node: Node, link: PymavlinkLink) -> None:
        self.cfg = cfg
        self.node = node
        self.link = link
        self.actions = node.subscribe(K.actions(cfg.ns), Action, latest=False)
        self.current: Action | None = None
        self.current_start_ns = 0
        self.leader: str | None = None
        self.policies = node.watch("policy")
        self.done_episodes: set[int] = set()
        self.episode_id = 0
        self.finished: set[int] = set()
        self.results = node.subscribe(K.episode_results(cfg.ns), EpisodeResult, latest=False)
        self.stream_start_ns: int | None = None  # stack time of the first setpoint
        self._last_sp_ns = -(1 << 62)
        self._last_mode_req = -(1 << 62)
        self.episode_control = K.episode_control(cfg.ns)
        self._pose_count = 0
        self._in_offboard = False
        self._left_ns = 0
        """When the vehicle last left OFFBOARD (0: never since it first entered)."""
        self.seat = Succession(node)
        self._lead_from_ns: int | None = None
        self.others = node.subscribe(K.setpoints(cfg.ns), VelocitySetpoint, latest=False)
        self._other_sp_ns = -(1 << 62)
        self.shield = Shield(cfg.shield_margin_m, cfg.shield_max_age_s, cfg.action_hold_s, parse_fence(cfg.fence),
                             cfg.shield_memory_s, 1.0 / cfg.setpoint_hz, cfg.shield_delay_s, cfg.shield_guide_deg,
                             near_memory_s=cfg.shield_near_memory_s) if cfg.shield == "on" else None
        self.scans = node.subscribe(K.obstacles(cfg.ns), ObstacleDistance, latest=True)
        self.band_scans = node.subscribe(K.obstacles_band(cfg.ns), ObstacleDistance, latest=True)
        self.fences = node.subscribe(K.geofence(cfg.ns), Geofence, latest=True)
        self._bad_actions = 0
        self._intervened: tuple[object, set[str]] = (None, set())
        for kind in KINDS:
            node.counters[f"shield_{kind}"] += 0  # in Health from the start: zero is a figure too

    def _leading(self, t_ns: int) -> bool:
        """Whether this instance streams: the newest live one, after HANDOVER_GAP_S and QUIET_S when it takes over."""
        for sp in self.others.poll():
            if sp.header.source != self.node.instance:
                self._other_sp_ns = t_ns
        if not self.seat.leading():
            self._lead_from_ns = None
            return False
        if self._lead_from_ns is None:
            taking_over = len(self.seat.watch.since) > 1
            self._lead_from_ns = t_ns + int(HANDOVER_GAP_S * 1e9 if taking_over else 0)
            if taking_over:
                log.info("taking over the vehicle from %s", ", ".join(n for n in self.seat.watch.since if n != self.node.instance))
        if t_ns < self._lead_from_ns or t_ns - self._other_sp_ns < QUIET_S * 1e9:
            return False
        if self.stream_start_ns is None:
            self.stream_start_ns = t_ns
        return True

    def _refresh_leader(self) -> None:
        """Follow the newest live policy instance; hover until its first action arrives."""
        newest = self.policies.newest()
        if newest != self.leader:
            log.info("policy leader: %s -> %s", self.leader, newest)
            self.node.counters["handovers"] += int(self.leader is not None)
            self.leader = newest
            self.current = None

    def _accept(self, a: Action) -> bool:
        if a.header.source == self.leader:
            return True
        self.node.counters["ignored_actions"] += 1
        return False

    def reference(self, t_ns: int) -> tuple[tuple[float, float, float, float], Action | None]:
        """Velocity reference (forward, left, up, yaw rate) now, and the action behind it."""
        a = self.current
        if a is None or a.action == DONE or t_ns - self.current_start_ns > self.cfg.action_hold_s * 1e9:
            return (0.0, 0.0, 0.0, 0.0), a  # hover: stale, missing, or Done
        fwd, up, yaw_rate = action_velocity(a.action)
        return (fwd, 0.0, up, yaw_rate), a

    def _take_inputs(self, leading: bool) -> None:
        """Obstacle scans (the level one forwarded to the vehicle as OBSTACLE_DISTANCE), the geofence, and malformed Actions: one
        that could not be decoded drops the action being held, so the drone hovers."""
        band = self.band_scans.latest_msg()
        if band is not None and self.shield is not None:
            self.shield.on_band_scan(band)
        scan = self.scans.latest_msg()
        if scan is not None:
            if self.shield is not None:
                self.shield.on_scan(scan)
            if leading:
                self.link.send_obstacle_distance(scan)
        fence = self.fences.latest_msg()
        if fence is not None and self.shield is not None:
            self.shield.on_geofence(fence)
        bad = self.node.counters[f"decode_errors/{K.actions(self.cfg.ns)}"]
        if bad != self._bad_actions:
            self._bad_actions = bad
            self.current = None
            self.node.counters["shield_bad_input"] += 1

    def _guard(self, ref: tuple[float, float, float, float], held: Action | None, t_ns: int) -> tuple[tuple[float, float, float, float], str | None]:
        """The shield's setpoint (or, with it off, the asked one unless malformed) and its intervention; each
        intervention counted once per kind per action, each limited setpoint once."""
        kind: str | None
        if self.shield is not None:
            ref, kind = self.shield.limit(ref, t_ns)
        elif not valid_setpoint(ref):
            ref, kind = (0.0, 0.0, 0.0, 0.0), "bad_input"
        else:
            kind = None
        if kind is None:
            return ref, None
        self.node.counters["shield_setpoints_limited"] += 1
        key = (held.episode_id, held.frame_seq, held.header.seq) if held is not None else None
        if key != self._intervened[0]:
            self._intervened = (key, set())
        if kind not in self._intervened[1]:
            self._intervened[1].add(kind)
            self.node.counters[f"shield_{kind}"] += 1
        return ref, kind

    def step(self, t_ns: int) -> None:
        self._refresh_leader()
        for r in self.results.poll():
            self.finished.add(r.episode_id)
        leading = self._leading(t_ns)
        self._take_inputs(leading)
        if not leading:
            self.stream_start_ns = None
        fresh = False
        for a in self.actions.poll():
            if not self._accept(a) or a.episode_id < self.episode_id or a.episode_id in self.finished:
                continue  # from another policy, or a late action of a finished episode
            self.episode_id = a.episode_id
            self.current = a
            self.current_start_ns = t_ns
            fresh = True
            if a.action == DONE and a.episode_id not in self.done_episodes:
                self.done_episodes.add(a.episode_id)
                if leading:
                    self._report_done(a)
        if not leading:
            self.link.poll()  # a quiet instance keeps hearing the vehicle and following the actions, and sends nothing
            return
        if not fresh and t_ns - self._last_sp_ns < 0.999e9 / self.cfg.setpoint_hz:
            self._read_vehicle()  # telemetry is read between setpoints, never ahead of a new action
            return  # between stream setpoints; a new action goes out at once
        self._last_sp_ns = t_ns
        if self.episode_id in self.finished:
            self.current = None  # the judge has spoken: hover until the next episode's first action
        asked, held = self.reference(t_ns)
        ref, kind = self._guard(asked, held, t_ns)
        self.link.send_velocity_body(*ref)
        self.node.tick("setpoints_out")
        if held is not None:
            asked = asked if valid_setpoint(asked) else ref  # a malformed ask cannot go on the wire
            self.node.publish(K.setpoints(self.cfg.ns), VelocitySetpoint(
                header=self.node.header("setpoint"), forward_m_s=ref[0], left_m_s=ref[1], up_m_s=ref[2], yaw_rate_rad_s=ref[3],
                frame_seq=held.frame_seq, frame_stamp_ns=held.frame_stamp_ns, shield=kind or "",
                asked_forward_m_s=asked[0], asked_left_m_s=asked[1], asked_up_m_s=asked[2], asked_yaw_rate_rad_s=asked[3],
            ))
        self._read_vehicle()
        self._manage_mode(t_ns)

    def _read_vehicle(self) -> None:
        """Read the vehicle's messages; relay each new local position as Odometry (perception --memory places f_map by it)."""
        self.link.poll()
        if self.link.pose_count == self._pose_count or self.link.pose_ned is None:
            return
        self._pose_count = self.link.pose_count
        n, e, d, yaw = self.link.pose_ned
        if self.shield is not None:
            self.shield.on_pose(Pose(self.node.now_ns(), n, e, d, yaw, self.link.velocity_ned))
        self.node.publish(K.odometry(self.cfg.ns), Odometry(self.node.header("odometry"), n, e, d, yaw))

    def publish_tapped(self, force: bool = False) -> None:
        """The MAVLink frames the link saw (--tap-mavlink), one MavlinkFrames per direction once the oldest waited
        TAP_PERIOD_S or MAVLINK_BATCH_MAX wait (``force``: now, whatever waits); dropped while nothing subscribes."""
        tapped = getattr(self.link, "tapped", None)
        if not tapped or not (force or len(tapped) >= MAVLINK_BATCH_MAX or time.time_ns() - tapped[0].wall_ns >= TAP_PERIOD_S * 1e9):
            return
        if not self.node.subscribed(K.mavlink(self.cfg.ns)):  # no recorder or live view: nothing to encode for
            tapped.clear()
            return
        batches: dict[str, list[Tapped]] = {"tx": [], "rx": []}
        while tapped:
            f = tapped.popleft()
            batch = batches[f.direction]
            batch.append(f)
            if len(batch) == MAVLINK_BATCH_MAX:
                self._publish_frames(batch)
                batch.clear()
        for batch in batches.values():
            if batch:
                self._publish_frames(batch)

    def _publish_frames(self, batch: list[Tapped]) -> None:
        msg = MavlinkFrames(self.node.header("mavlink"), batch[0].direction, np.array([f.wall_ns for f in batch], np.int64),
                            np.array([len(f.data) for f in batch], np.uint16), np.frombuffer(b"".join(f.data for f in batch), np.uint8))
        self.node.publish(K.mavlink(self.cfg.ns), msg)

    def _watch_mode(self, t_ns: int) -> None:
        """Log and count every way in and out of OFFBOARD once it was reached: a failsafe and its recovery are never silent."""
        now = self.link.connected and self.link.armed and self.link.offboard
        if now == self._in_offboard:
            return
        if now:
            log.info("vehicle in OFFBOARD%s", " again (recovered)" if self._left_ns else "")
            if self._left_ns:
                self.node.counters["offboard_recoveries"] += 1
                log.warning("offboard recovered after %.1f s out of it", (t_ns - self._left_ns) / 1e9)
        else:
            self._left_ns = t_ns
            self.node.counters["offboard_lost"] += 1
            log.warning("vehicle left OFFBOARD (armed=%s, connected=%s): hovering until it is back", self.link.armed, self.link.connected)
        self._in_offboard = now

    def _manage_mode(self, t_ns: int) -> None:
        """Arm, then ask for OFFBOARD once the stream has run 1.2 s; again after any failsafe."""
        self._watch_mode(t_ns)
        assert self.stream_start_ns is not None
        if not self.link.connected or t_ns - self.stream_start_ns < 1.2e9 or t_ns - self._last_mode_req < 1e9:
            return
        if not self.link.armed:
            self._last_mode_req = t_ns
            self.link.arm()
        elif not self.link.offboard:
            self._last_mode_req = t_ns
            self.link.start_offboard()

    def _report_done(self, a: Action) -> None:
        cmd = EpisodeCommand(header=self.node.header("done"), command="done", episode_id=a.episode_id)
        self.node.session.get(self.episode_control, payload=cmd.to_bytes(), timeout=5.0, handler=zenoh.handlers.FifoChannel(4))
        log.info("Done for episode %d (frame %d): hovering, reported to the judge", a.episode_id, a.frame_seq)


def main(cfg: FlightConfig) -> None:
    link: Any
    if cfg.backend == "mavsdk":
        from .mavsdk_link import MavsdkLink

        link = MavsdkLink(cfg.mavlink_url, tap=cfg.tap_mavlink)
    else:
        link = PymavlinkLink(cfg.mavlink_url, mavlink_signing.read_key(cfg.mavlink_signing_key) if cfg.mavlink_signing_key else b"")
    with Node("flight_control", cfg) as node:
        fc = FlightControl(cfg, node, link)
        if cfg.tap_mavlink and isinstance(link, PymavlinkLink):
            link.tap()
        log.info("flight control up: %s on %s, hold %.2f s, %g Hz, shield %s", cfg.backend, cfg.mavlink_url, cfg.action_hold_s, cfg.setpoint_hz,
                 f"on (margin {cfg.shield_margin_m:.2f} m, data <= {cfg.shield_max_age_s:.2f} s old, scans kept {cfg.shield_memory_s:g} s, near points {cfg.shield_near_memory_s:g} s)" if fc.shield else "off")
        try:
            for t in node.run(POLL_S):
                fc.step(t)
                fc.publish_tapped()
                node.counters["armed"] = int(link.armed)
                node.counters["offboard"] = int(link.offboard)
                if cfg.mavlink_signing_key:
                    node.counters["mavlink_signing_rejected"] = mavlink_signing.rejected(link.conn)
        finally:
            fc.publish_tapped(force=True)
            link.close()


if __name__ == "__main__":
    run_main(main, FlightConfig, "python -m services.flight_control", __doc__ or "")
