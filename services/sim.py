"""Simulator service: the PyBullet world in dynamic mode behind a PX4-compatible
MAVLink vehicle, camera frames on Zenoh, episode control and the judge.

    python -m services.sim --mavlink-target 127.0.0.1:14540

Episodes are started by an EpisodeCommand(reset) query on ``<ns>/sim/episode``;
flight control reports the policy's Done with EpisodeCommand(done); the
result (SR/SPL/CR/FCR inputs) is published on ``<ns>/sim/result``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from aion_msgs import (
    CameraIntrinsics,
    Clock,
    ClockAck,
    EpisodeCommand,
    EpisodeResult,
    Geofence,
    MessageError,
    Pose,
    RgbdFrame,
    Telemetry,
    VelocitySetpoint,
)
from aion_msgs import keys as K
from sim import catalog
from sim.clearance import BODY_CLEARANCE_M
from sim.drone import ACTION_HOLD_S, TAU_XY_S, DynamicMotion
from sim.envs import check_scene_id, judge_done, load_scene
from sim.metrics import CoverageMap
from sim.navgrid import CEILING_MARGIN_M, MIN_ALT_M, NavGrid
from sim.scene import SceneSpec
from sim.world import CameraConfig, World

from . import mavlink_signing
from .common import DEFAULT_ENDPOINT, Node, ServiceConfig, run_main
from .monitor import VETO_COUNTS
from .vehicle import Px4Vehicle, parse_target

log = logging.getLogger("aion.sim")
EPISODE_ALIGN_S = 10.0
COVERAGE_DEFER_S = 0.03  # a frame's coverage is applied this long after it is published
GEOFENCE_EVERY_S = 1.0
"""The scene's geofence is published at each episode's start and this often after, for a flight control that joins late."""


def altitude_band_m(spec: SceneSpec) -> tuple[float, float]:
    """The geofence's altitude band: MIN_ALT_M up to CEILING_MARGIN_M under the ceiling, and no higher than the shield's
    margin under the lowest door lintel (1.95 m in a house): the camera never sees over the body, and three Table 5
    contacts at 2ceac1b were AION-g climbing into a lintel in a doorway."""
    return MIN_ALT_M, min(spec.ceiling_m - CEILING_MARGIN_M, spec.headroom_m - BODY_CLEARANCE_M)


@dataclass
class SimConfig(ServiceConfig):
    listen: str = DEFAULT_ENDPOINT
    """Zenoh endpoints to listen on; the other services connect here."""
    connect: str = ""
    """Zenoh endpoints to connect to (none by default: the sim is the rendezvous)."""
    mavlink_target: str = "127.0.0.1:14540"
    """host:port the vehicle sends MAVLink to (where flight control or MAVSDK listens), as PX4 SITL does; comma-separated
    for one link per partner (a second flight control swapped in listens on the second)."""
    frame_hz: float = 10.0
    """Camera frames published per second (sim time)."""
    physics_hz: float = 240.0
    """Physics rate."""
    image_size: int = 128
    """Camera image side in pixels (16..300)."""
    pitch_deg: float = 30.0
    """Camera pitch, down positive."""
    action_hold_s: float = ACTION_HOLD_S
    """Seconds one action lasts: an episode of max_steps lasts max_steps * action_hold_s of sim time."""
    idle_scene: str = "Beechwood"
    """Scene loaded before the first episode."""
    ground_truth: bool = True
    """Send instance masks and the pose in each frame (for the sim perception backend); --no-ground-truth sends
    what a real camera gives: RGB, depth, intrinsics and altitude (the judge keeps its own ground truth)."""
    tick_s: float = 0.025
    """Lockstep (--clock sim): sim time advanced per tick; every service steps once per tick."""
    ack_timeout_s: float = 60.0
    """Lockstep: wall seconds to wait for a live service's ack before going on without it (one that left is not waited for)."""
    mavlink_signing_key: str = ""
    """A MAVLink 2 signing key file (services.mavlink_signing): the vehicle signs what it sends and takes only signed
    frames but HEARTBEAT and RADIO_STATUS, as PX4 does with a key; '' signs nothing (PX4's default)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.001 <= self.tick_s <= 0.1:
            raise ValueError(f"tick_s={self.tick_s} must be in [0.001, 0.1]")
        if self.frame_hz <= 0 or self.frame_hz > 60:
            raise ValueError(f"frame_hz={self.frame_hz} must be in (0, 60]")
        parse_target(self.mavlink_target)
        if self.mavlink_signing_key:
            mavlink_signing.read_key(self.mavlink_signing_key)
        try:
            check_scene_id(self.idle_scene)
        except ValueError as e:
            raise ValueError(f"idle_scene: {e}") from None


OBSTACLE_VETOES = ("guided", "clamped", "stopped")
"""The shield's interventions for an obstacle (aion_msgs.SHIELD_KINDS), whose false ones the sim counts."""
STOP_S = 4 * TAU_XY_S
"""The hover after a judged hold: the velocity lag leaves 2 % of the speed (1.6 cm/s of a Forward)."""


class Episode:
    """Book-keeping of one episode in the dynamic mode."""

    def __init__(self, cmd: EpisodeCommand, episode_id: int, world: World, motion: DynamicMotion, grid: NavGrid, hold_s: float) -> None:
        self.cmd = cmd
        self.id = episode_id
        self.world = world
        self.motion = motion
        self.grid = grid
        self.t0_s: float | None = None
        self.hold_s = hold_s
        self.path_m = 0.0
        self.last_pos = motion.position_m
        self.move_frames: set[int] = set()
        self.vetoed_frames: set[int] = set()
        self.coverage = CoverageMap(grid, world.camera)
        self.pending_view: tuple[np.ndarray, float, np.ndarray] | None = None
        self.shortest_m = 0.0
        self.last_instances: np.ndarray | None = None

    def elapsed_s(self, t_s: float) -> float:
        return 0.0 if self.t0_s is None else t_s - self.t0_s

    def flush_coverage(self) -> None:
        """Coverage of the last frame's view, applied after the frame's pipeline has run: keeps this
        CPU work off the capture-to-setpoint path (the union of views does not depend on when)."""
        if self.pending_view is not None:
            self.coverage.update(*self.pending_view)
            self.pending_view = None


class SimService:
    def __init__(self, cfg: SimConfig, node: Node) -> None:
        self.cfg = cfg
        self.node = node
        self.camera = CameraConfig(width_px=cfg.image_size, height_px=cfg.image_size, pitch_deg=cfg.pitch_deg)
        self.t_s = 0.0
        self.episode: Episode | None = None
        self.next_episode_id = 1
        self.world: World
        self.motion: DynamicMotion
        self.grid: NavGrid
        self._load(cfg.idle_scene)
        self.vehicle = Px4Vehicle(self.motion, cfg.mavlink_target,
                                  signing_key=mavlink_signing.read_key(cfg.mavlink_signing_key) if cfg.mavlink_signing_key else b"")
        ns = cfg.ns
        self.queries = node.session.declare_queryable(K.episode_control(ns), zenoh.handlers.FifoChannel(64))
        self.setpoints = node.subscribe(K.setpoints(ns), VelocitySetpoint, latest=False)
        for k in VETO_COUNTS:
            node.counters[f"shield_{k}"] += 0  # in Health from the start: no veto is a figure too
        self._last_frame_t = -math.inf
        self._last_fence_t = -math.inf

    def _load(self, scene_id: str) -> None:
        if hasattr(self, "world"):
            if self.world.spec.scene_id == scene_id:
                return
            self.world.close()
        spec = load_scene(scene_id)
        self.world = World(spec, self.camera)
        self.motion = DynamicMotion(self.world, physics_hz=self.cfg.physics_hz, hold_s=self.cfg.action_hold_s)
        self.grid = NavGrid.build(spec)
        nodes = self.grid.start_nodes()
        self.motion.reset(self.grid.node_xyz(nodes[:1])[0], 0.0)
        if hasattr(self, "vehicle"):
            self.vehicle.motion = self.motion

    # -- episode control ------------------------------------------------------------------
    def _handle_queries(self) -> None:
        while (q := self.queries.try_recv()) is not None:
            payload = q.payload.to_bytes() if q.payload is not None else b""
            try:
                cmd = EpisodeCommand.from_bytes(payload)
            except MessageError as e:
                self.node.counters[f"decode_errors/{K.episode_control(self.cfg.ns)}"] += 1
                q.reply_err(f"malformed EpisodeCommand: {e}".encode())
                continue
            try:
                reply = self._command(cmd)
            except ValueError as e:  # unknown scene or target: tell the caller, keep running
                q.reply_err(str(e).encode())
                continue
            q.reply(q.key_expr, reply.to_bytes())

    def _command(self, cmd: EpisodeCommand) -> EpisodeCommand:
        if cmd.command == "reset":
            return self._reset(cmd)
        ep = self.episode
        if ep is not None and cmd.episode_id in (0, ep.id):
            self._finish(success=cmd.command == "done" and self._judge(), reason=cmd.command)
        return EpisodeCommand(header=self.node.header("episode"), command=cmd.command, episode_id=cmd.episode_id)

    def _reset(self, cmd: EpisodeCommand) -> EpisodeCommand:
        catalog.check_target(cmd.target_class)
        if self.episode is not None:
            self._finish(success=False, reason="preempted")
        self._load(cmd.scene_id)
        if self.cfg.clock == "sim":
            # Lockstep: start every episode on a 10 s boundary of sim time, so the phase of every
            # timer in the stack (setpoints, holds, inference slots) is the same whenever the
            # reset arrived: same seed and latency, same episode.
            self.t_s = math.ceil(self.t_s / EPISODE_ALIGN_S + 1e-9) * EPISODE_ALIGN_S
            self.vehicle.rebase(self.t_s)
        rng = np.random.default_rng(cmd.seed)
        nodes = self.grid.start_nodes()
        start = self.grid.node_xyz(np.array([nodes[rng.integers(len(nodes))]]))[0]
        yaw = float(rng.integers(12)) * math.pi / 6
        self.motion.reset(start, yaw)
        self.vehicle.reset()
        ep = Episode(cmd, self.next_episode_id, self.world, self.motion, self.grid, self.cfg.action_hold_s)
        self.next_episode_id += 1
        goal = self.grid.success_nodes(cmd.target_class, self.camera.pitch_rad, math.radians(self.camera.fov_deg))
        ep.shortest_m = float(self.grid.distances_from(goal)[self.grid.nearest_node(start)])
        ep.t0_s = self.t_s
        self.episode = ep
        self._last_frame_t = -math.inf
        self._publish_geofence(ep)
        log.info("episode %d: %s target %s seed %d", ep.id, cmd.scene_id, cmd.target_class, cmd.seed)
        return EpisodeCommand(
            header=self.node.header("episode"), command="reset", scene_id=cmd.scene_id, target_class=cmd.target_class,
            seed=cmd.seed, max_steps=cmd.max_steps, motion_mode=cmd.motion_mode, episode_id=ep.id,
        )

    def geofence(self, ep: Episode) -> Geofence:
        """The scene's floor-plan bounding box and the altitude band the navigation grid spans (MIN_ALT_M up to
        CEILING_MARGIN_M under the ceiling, or less: altitude_band_m), in the vehicle's LOCAL_NED (north = x, east = -y)."""
        x0, y0, x1, y1 = self.world.spec.bounds_xy
        return Geofence(self.node.header("geofence"), ep.id, x0, x1, -y1, -y0, *altitude_band_m(self.world.spec))

    def _publish_geofence(self, ep: Episode) -> None:
        self.node.publish(K.geofence(self.cfg.ns), self.geofence(ep))
        self._last_fence_t = self.t_s

    def _judge(self) -> bool:
        ep = self.episode
        if ep is None:
            return False
        _, _, inst = self.world.render(self.motion.position_m, self.motion.yaw_rad)  # what the drone sees now
        mask = self.world.class_seg(inst) == catalog.CLASS_INDEX[ep.cmd.target_class]
        return judge_done(self.world.spec, ep.cmd.target_class, inst, mask, self.motion.position_m)

    def _finish(self, success: bool, reason: str) -> None:
        ep = self.episode
        if ep is None:
            return
        self.episode = None
        ep.flush_coverage()
        steps = int(round(ep.elapsed_s(self.t_s) / ep.hold_s))
        res = EpisodeResult(
            header=self.node.header("result"), episode_id=ep.id, scene_id=ep.cmd.scene_id, target_class=ep.cmd.target_class,
            seed=ep.cmd.seed, success=success, steps=steps, move_steps=len(ep.move_frames), collisions=ep.motion.collisions,
            path_length_m=ep.path_m, shortest_path_m=ep.shortest_m if math.isfinite(ep.shortest_m) else 0.0,
            fcr=ep.coverage.fcr(), reason=reason,
        )
        self.node.publish(K.episode_results(self.cfg.ns), res)
        log.info("episode %d ended (%s): success=%s steps=%d collisions=%d", ep.id, reason, success, steps, ep.motion.collisions)

    # -- the loop -----------------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        self._handle_queries()
        self.vehicle.tick(self.t_s)
        self.motion.advance(dt_s)
        self.t_s += dt_s
        if self.cfg.clock == "sim":
            self.node.sim_time_ns = int(round(self.t_s * 1e9))  # stamps below carry this tick's time
        ep = self.episode
        for sp in self.setpoints.poll():
            if ep is not None and max(abs(sp.asked_forward_m_s), abs(sp.asked_up_m_s), abs(sp.asked_left_m_s)) > 1e-6:  # a move asked
                ep.move_frames.add(sp.frame_seq)
            if ep is not None and sp.shield in OBSTACLE_VETOES and sp.frame_seq not in ep.vetoed_frames:
                self._judge_veto(ep, sp)
        if ep is None:
            return
        pos = self.motion.position_m
        ep.path_m += float(np.linalg.norm(pos - ep.last_pos))
        ep.last_pos = pos
        if ep.elapsed_s(self.t_s) >= ep.cmd.max_steps * ep.hold_s:
            self._finish(success=False, reason="timeout")
            return
        if self.t_s - self._last_fence_t >= GEOFENCE_EVERY_S:
            self._publish_geofence(ep)
        since_frame_s = self.t_s - self._last_frame_t
        frame_due = since_frame_s >= 1.0 / self.cfg.frame_hz - 1e-9
        if frame_due or since_frame_s >= COVERAGE_DEFER_S:  # at the latest before the next view replaces it
            ep.flush_coverage()
        if frame_due:
            self._last_frame_t = self.t_s
            self._publish_frame(ep)

    def _judge_veto(self, ep: Episode, sp: VelocitySetpoint) -> None:
        """The first time flight control's shield held back an action's motion for an obstacle: would the asked
        setpoint, held a whole hold from here, have touched anything? If not, the veto was false; and needless if
        the stop after that hold (a hover for STOP_S) would have touched nothing either."""
        ep.vetoed_frames.add(sp.frame_seq)
        self.node.counters["shield_vetoes"] += 1
        asked = (sp.asked_forward_m_s, sp.asked_left_m_s, sp.asked_up_m_s, sp.asked_yaw_rate_rad_s)
        if not self.motion.would_collide(asked, ep.hold_s):
            self.node.counters["shield_false_vetoes"] += 1
            if not self.motion.would_collide(asked, ep.hold_s, coast_s=STOP_S):
                self.node.counters["shield_needless_vetoes"] += 1

    def _publish_frame(self, ep: Episode) -> None:
        hdr = self.node.header("frame")  # stamped at capture, before rendering
        pos, yaw = self.motion.position_m, self.motion.yaw_rad
        n, e, d, vn, ve, vd, yaw_ned = self.vehicle.ned_state()  # the pose at capture, sent before the frame
        self.node.publish(K.telemetry(self.cfg.ns), Telemetry(
            self.node.header("telemetry"), n, e, d, vn, ve, vd, yaw_ned, float(pos[2]), self.vehicle.armed, self.vehicle.mode_name, ep.motion.collisions,
        ))
        rgb, depth, inst = self.world.render(pos, yaw)
        cam = self.camera
        gt = self.cfg.ground_truth
        frame = RgbdFrame(
            header=hdr,
            episode_id=ep.id, rgb=rgb, depth_m=depth,
            intrinsics=CameraIntrinsics(cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, cam.width_px, cam.height_px),
            camera_pitch_rad=cam.pitch_rad, altitude_m=float(pos[2]), target_class=ep.cmd.target_class,
            episode_seed=ep.cmd.seed,
            instance_seg=inst if gt else None, instance_classes=self.world.instance_class if gt else None,
            gt_pose=Pose(float(pos[0]), float(pos[1]), float(pos[2]), float(yaw)) if gt else None,
        )
        self.node.publish(K.frames(self.cfg.ns), frame, large=True)
        ep.pending_view = (pos, yaw, depth)

    def close(self) -> None:
        self.vehicle.close()
        self.world.close()


def _count(node: Node, svc: SimService) -> None:
    node.counters["vehicle_setpoints"] = svc.vehicle.stats.setpoints
    node.counters["vehicle_failsafes"] = svc.vehicle.stats.failsafes
    node.counters["vehicle_stream_overlaps"] = svc.vehicle.stats.stream_overlaps
    node.counters["vehicle_obstacle_distances"] = svc.vehicle.stats.obstacle_distances
    node.counters["vehicle_signing_rejected"] = svc.vehicle.stats.signing_rejected
    node.counters["vehicle_armed"] = int(svc.vehicle.armed)
    node.counters["vehicle_offboard"] = int(svc.vehicle.offboard)


def run_realtime(node: Node, svc: SimService) -> None:
    last = time.monotonic()
    for _ in node.loop(0.005):
        t = time.monotonic()
        svc.step(min(t - last, 0.1))  # a stall is not replayed as one huge step
        last = t
        _count(node, svc)


def run_lockstep(node: Node, svc: SimService, cfg: SimConfig) -> None:
    """Advance sim time one tick at a time; each tick waits for every joined service's ack.

    A service joins with its first ack. A slow one is waited for as long as its liveliness
    token lives (a timeout would make the episode depend on the machine's load); one that
    left (killed) is dropped at once, one alive but silent after ``ack_timeout_s``."""
    node.ready()
    acks = node.session.declare_subscriber(f"{cfg.ns}/clock_ack/**", zenoh.handlers.FifoChannel(4096))
    alive = node.watch("*")
    ever_alive: set[str] = set()
    joined: dict[str, int] = {}
    published: dict[str, int] = {}
    tick = 0
    while not node.stop:
        svc.step(cfg.tick_s if tick > 0 else 0.0)
        node.stall()
        published.update(node.published)
        node.publish(K.clock(cfg.ns), Clock(header=node.header("clock"), tick=tick, sim_time_ns=node.sim_time_ns, published=dict(published)))
        waiting = set(joined)
        t_end = time.monotonic() + cfg.ack_timeout_s
        while not node.stop:
            while (s := acks.try_recv()) is not None:
                ack = node.decode(str(s.key_expr), ClockAck, s.payload.to_bytes())
                if ack is None:
                    continue
                joined[ack.header.source] = ack.tick
                published.update(ack.published)
                if ack.tick == tick:
                    waiting.discard(ack.header.source)
            live = alive.poll()
            ever_alive.update(live)
            for name in waiting & (ever_alive - set(live)):
                log.warning("lockstep: %s left before acking tick %d; going on without it", name, tick)
                joined.pop(name, None)
                waiting.discard(name)
                node.counters["lockstep_left"] += 1
            if not waiting:
                break
            node.health()  # waiting on a slow service is lockstep's contract, not silence (1 Hz, rate-limited)
            if time.monotonic() > t_end:
                for name in waiting:
                    log.warning("lockstep: %s alive but no ack for tick %d in %.0f s; going on without it", name, tick, cfg.ack_timeout_s)
                    joined.pop(name, None)
                node.counters["lockstep_timeouts"] += 1
                break
            time.sleep(0.0002)
        node.announce(published)  # the next step may process what the services sent in this tick
        node.health()
        _count(node, svc)
        tick += 1


def main(cfg: SimConfig) -> None:
    with Node("sim", cfg) as node:
        svc = SimService(cfg, node)
        log.info("sim up: MAVLink to %s, frames at %.1f Hz, clock %s", cfg.mavlink_target, cfg.frame_hz, cfg.clock)
        try:
            run_lockstep(node, svc, cfg) if cfg.clock == "sim" else run_realtime(node, svc)
        finally:
            svc.close()


if __name__ == "__main__":
    run_main(main, SimConfig, "python -m services.sim", __doc__ or "")
