"""Perception service: latest camera frame in, AION features out.

    python -m services.perception --backend sim
    python -m services.perception --backend learned      # pixels alone: no ground truth read

Frames are taken from a latest-value channel, so a slow backend skips frames
instead of queueing them. ``--memory`` adds f_map (agents.memory, not in the
paper) for an explorer that reads it, placed by flight control's Odometry (the
vehicle's MAVLink local position): each frame waits for the first odometry
received at or after its capture. Only the newest live perception instance
publishes (services.common.Succession): a swapped-in one takes over, the old
one goes quiet; the new one's f_map starts empty.
"""

from __future__ import annotations

import logging
import os
from collections import deque
from dataclasses import dataclass

import numpy as np

from agents.features import (
    LEVEL_SLICE_HALF_M,
    OBSTACLE_MAX_CM,
    OBSTACLE_MIN_CM,
    DepthGeometry,
    ObstacleScan,
)
from agents.memory import LAYERS, MAP_CELLS, EgoMap
from agents.perception import (
    BACKENDS,
    PIXEL_BACKENDS,
    DetectorNoise,
    FeatureExtractor,
    PerceptionBackend,
    make_backend,
)
from agents.text import TextEncoder
from aion_msgs import Features, ObstacleDistance, Odometry, RgbdFrame
from aion_msgs import keys as K
from sim import catalog
from sim.drone import ACTION_HOLD_S
from sim.metrics import RayCaster

from .common import FRAME_JITTER_NS, Node, ServiceConfig, Succession, run_main

log = logging.getLogger("aion.perception")


@dataclass
class PerceptionConfig(ServiceConfig):
    backend: str = "sim"
    """Perception backend (see agents.perception.BACKENDS): ``sim`` reads the frames' instance masks, ``learned`` pixels alone."""
    weights: str = ""
    """Pixel backends: the learned detector's weights (default checkpoints/perception/detector-<split>.pt), or the
    folder of a pretrained owlvit / clip / dinov2 model, or a YOLO ONNX export (agents.pretrained)."""
    split: str = "18/4"
    """learned: the class split whose detector to load when --weights is not given; dinov2: whose heads to load from the folder."""
    miss_rate: float = DetectorNoise.miss_rate
    """Detector miss rate per frame (sim backend)."""
    box_jitter: float = DetectorNoise.box_jitter
    """Box-edge noise, fraction of the box size (sim backend)."""
    false_positive_rate: float = DetectorNoise.false_positive_rate
    """False detections per frame (sim backend)."""
    rgb_size: int = 64
    """Side of the RGB thumbnail sent on for an f_rgb encoder (0: none)."""
    memory: bool = False
    """Add f_map (agents.memory, not in the paper), placed by flight control's Odometry, for an explorer that reads it
    (checkpoints/ablations/aion-e-egocentric-map.pt)."""
    map_every_s: float = ACTION_HOLD_S
    """f_map takes in a frame captured at least this long after the last one it took, one view per decision as in training."""
    odometry_wait_s: float = 0.25
    """How long a frame waits for odometry received after its capture before the newest older one places it."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r} unknown; valid: {sorted(BACKENDS)}")
        if self.split not in catalog.SPLITS:
            raise ValueError(f"split {self.split!r} unknown; valid: {sorted(catalog.SPLITS)}")
        if self.weights and self.backend not in PIXEL_BACKENDS:
            raise ValueError(f"weights={self.weights!r} is for --backend {'/'.join(PIXEL_BACKENDS)}, not {self.backend!r}")
        if self.weights and not os.path.exists(self.weights):
            raise ValueError(f"weights={self.weights!r}: no such file or folder")
        if self.backend in PIXEL_BACKENDS and self.backend != "learned" and not self.weights:
            what = "an ONNX file exported by Ultralytics" if self.backend == "yolo" else "a local folder written by save_pretrained"
            raise ValueError(f"backend={self.backend!r} needs --weights, {what} (docs/perception.md)")
        if self.map_every_s < 0 or self.odometry_wait_s < 0:
            raise ValueError(f"map_every_s={self.map_every_s} and odometry_wait_s={self.odometry_wait_s} must be >= 0")


def class_lut(instance_classes: dict[int, str]) -> np.ndarray:
    """Lookup table: instance id + 1 -> catalog class index (-1 for background and unknown classes)."""
    n = max([0, *instance_classes]) + 2
    lut = np.full(n, -1, dtype=np.int32)
    for iid, name in instance_classes.items():
        lut[iid + 1] = catalog.CLASS_INDEX.get(name, -1)
    return lut


def class_map(frame: RgbdFrame, lut: np.ndarray | None = None) -> np.ndarray | None:
    """Instance ids -> catalog class indices; None for a frame without masks."""
    if frame.instance_seg is None or frame.instance_classes is None:
        return None
    lut = class_lut(frame.instance_classes) if lut is None else lut
    return lut[np.clip(frame.instance_seg + 1, 0, len(lut) - 1)]


def odometry_pose(o: Odometry, altitude_m: float) -> tuple[np.ndarray, float]:
    """LOCAL_NED (north, east, yaw clockwise) -> the z-up frame f_map is drawn in (x north, y west, yaw
    counter-clockwise), with the frame's altitude as height: the simulator's world frame up to a shift."""
    return np.array([o.north_m, -o.east_m, altitude_m]), -o.yaw_rad


class OdometryMap:
    """f_map in the stack: agents.memory.EgoMap placed by the vehicle's odometry, one view per map_every_s."""

    def __init__(self, geo: DepthGeometry, every_s: float) -> None:
        self.map = EgoMap(RayCaster(geo))
        self.every_ns = int(every_s * 1e9)
        self.last_ns = -(1 << 62)

    def reset(self, position_m: np.ndarray) -> None:
        self.map.reset(position_m)
        self.last_ns = -(1 << 62)

    def __call__(self, stamp_ns: int, position_m: np.ndarray, yaw_rad: float, depth_m: np.ndarray) -> np.ndarray:
        if stamp_ns >= self.last_ns + self.every_ns - FRAME_JITTER_NS:
            self.map.update(position_m, yaw_rad, depth_m)
            self.last_ns = stamp_ns
        return self.map.egocentric(position_m, yaw_rad)


class PerceptionService:
    def __init__(self, cfg: PerceptionConfig, node: Node) -> None:
        self.cfg = cfg
        self.node = node
        self.encoder = TextEncoder()
        self.backend = self._backend()  # once: a learned backend's weights load (or fail) at start-up
        self.frames = node.subscribe(K.frames(cfg.ns), RgbdFrame, latest=True)
        self.extractor: FeatureExtractor | None = None
        self.scan: ObstacleScan | None = None
        self.band_scan: ObstacleScan | None = None
        self._geo_key: tuple | None = None
        self.episode_id = -1
        self._lut: np.ndarray | None = None
        self.odometry = node.subscribe(K.odometry(cfg.ns), Odometry, latest=False) if cfg.memory else None
        self._poses: deque[Odometry] = deque(maxlen=256)
        self._map: OdometryMap | None = None
        self._waiting: RgbdFrame | None = None
        self._waiting_since_ns = 0
        self._map_episode = -1
        self.seat = Succession(node)

    def _backend(self) -> PerceptionBackend:
        cfg = self.cfg
        if cfg.backend == "sim":
            return make_backend("sim", noise=DetectorNoise(cfg.miss_rate, cfg.box_jitter, cfg.false_positive_rate), encoder=self.encoder)
        return make_backend(cfg.backend, weights=cfg.weights or None, split=cfg.split, encoder=self.encoder)

    def _extractor_for(self, frame: RgbdFrame) -> FeatureExtractor:
        i = frame.intrinsics
        key = (i.width_px, i.height_px, i.fx_px, i.fy_px, i.cx_px, i.cy_px, frame.camera_pitch_rad)
        if self.extractor is None or key != self._geo_key:
            geo = DepthGeometry(i.width_px, i.height_px, i.fx_px, i.fy_px, i.cx_px, i.cy_px, frame.camera_pitch_rad)
            self.extractor = FeatureExtractor(geo, self.backend, self.encoder, self.cfg.rgb_size, objects=True)
            self._map = OdometryMap(geo, self.cfg.map_every_s) if self.cfg.memory else None
            self.scan = ObstacleScan(geo, slice_half_m=LEVEL_SLICE_HALF_M)
            self.band_scan = ObstacleScan(geo)
            self._geo_key = key
            self.episode_id = self._map_episode = -1
        return self.extractor

    def step(self) -> Features | None:
        """The features of the newest frame; with --memory, once the odometry that places it has come."""
        frame = self.frames.latest_msg()
        if not self.seat.leading():
            self._waiting = None  # a newer instance leads: quiet, no duplicate Features
            return None
        if frame is not None:
            self.node.tick("frames_in")
            self.node.publish(K.obstacles_band(self.cfg.ns), self.obstacles(frame, band=True))
            self.node.publish(K.obstacles(self.cfg.ns), self.obstacles(frame))  # at once: flight control's shield waits on it
            if self._waiting is not None:
                self.node.counters["frames_unplaced"] += 1  # a newer frame came before odometry for this one
            self._waiting, self._waiting_since_ns = frame, self.node.now_ns()
        if self._waiting is None:
            return None
        odom = None
        if self.odometry is not None:
            self._poses.extend(self.odometry.poll())
            odom = self._odometry_for(self._waiting.header.stamp_ns)
            if odom is None and self.node.now_ns() - self._waiting_since_ns < self.cfg.odometry_wait_s * 1e9:
                return None
        frame, self._waiting = self._waiting, None
        return self.handle(frame, odom)

    def obstacles(self, frame: RgbdFrame, band: bool = False) -> ObstacleDistance:
        """The frame's depth as OBSTACLE_DISTANCE sectors (agents.features.ObstacleScan): the level slice, or with
        ``band`` f_dist's wider one."""
        self._extractor_for(frame)
        scan = self.band_scan if band else self.scan
        assert scan is not None
        return ObstacleDistance(self.node.header("obstacles_band" if band else "obstacles"), frame.episode_id, frame.header.seq, frame.header.stamp_ns,
                                scan(frame.depth_m, frame.altitude_m), scan.increment_deg, scan.angle_offset_deg, OBSTACLE_MIN_CM, OBSTACLE_MAX_CM)

    def _odometry_for(self, stamp_ns: int) -> Odometry | None:
        """The first odometry received at or after the capture: never one from before an episode's start teleport."""
        return next((o for o in self._poses if o.header.stamp_ns >= stamp_ns), None)

    def _f_map(self, frame: RgbdFrame, odom: Odometry | None) -> np.ndarray:
        assert self._map is not None
        if odom is None:
            odom = self._poses[-1] if self._poses else None
            self.node.counters["frames_odometry_late" if odom else "frames_without_odometry"] += 1
            if odom is None:
                if self.node.counters["frames_without_odometry"] == 1:
                    log.warning("no Odometry on %s yet: f_map stays empty (is flight control up?)", K.odometry(self.cfg.ns))
                return np.zeros((len(LAYERS), MAP_CELLS, MAP_CELLS), np.uint8)
        position_m, yaw_rad = odometry_pose(odom, frame.altitude_m)
        if frame.episode_id != self._map_episode:
            self._map.reset(position_m)
            self._map_episode = frame.episode_id
        return self._map(frame.header.stamp_ns, position_m, yaw_rad, frame.depth_m)

    def _readable(self, frame: RgbdFrame) -> bool:
        """A sim-backend frame needs masks (else it is counted and dropped); a learned backend counts the
        frames that carried ground truth it did not read, which the stack asserts is none."""
        c = self.node.counters
        if self.cfg.backend == "sim" and frame.instance_seg is None:
            c["frames_without_ground_truth"] += 1
            if c["frames_without_ground_truth"] == 1:
                log.warning("frame %d has no instance masks: the sim backend cannot read it (use --backend learned); dropped", frame.header.seq)
            return False
        if self.cfg.backend in PIXEL_BACKENDS and frame.has_ground_truth:
            c["frames_with_ground_truth"] += 1
        return True

    def handle(self, frame: RgbdFrame, odom: Odometry | None = None) -> Features | None:
        if not self._readable(frame):
            return None
        ex = self._extractor_for(frame)
        if frame.episode_id != self.episode_id:
            try:
                ex.reset(frame.target_class, seed=frame.episode_seed)
            except ValueError as e:
                self.node.counters["bad_target"] += 1
                log.warning("cannot embed target %r: %s", frame.target_class, e)
                return None
            self.episode_id = frame.episode_id
            # the scene, so the table, is fixed per episode
            self._lut = class_lut(frame.instance_classes) if frame.instance_classes is not None else None
        semantic = class_map(frame, self._lut) if self.cfg.backend not in PIXEL_BACKENDS else None  # never handed to a pixel backend
        f = ex(frame.rgb, frame.depth_m, semantic, frame.altitude_m)
        return Features(
            header=self.node.header("features"), episode_id=frame.episode_id, frame_seq=frame.header.seq,
            frame_stamp_ns=frame.header.stamp_ns, target_class=frame.target_class, f_dist=f["f_dist"], f_roi=f["f_roi"],
            f_bbox=f["f_bbox"], f_semantic=f["f_semantic"], target_detected=bool(f["detected"][0] > 0),
            detection_count=ex.detection_count, altitude_m=frame.altitude_m, target_range_m=float(f["target_range_m"][0]),
            rgb=f.get("rgb"), f_objects=f["f_objects"], f_map=self._f_map(frame, odom) if self._map is not None else None,
        )


def main(cfg: PerceptionConfig) -> None:
    with Node("perception", cfg) as node:
        svc = PerceptionService(cfg, node)
        log.info("perception up: backend %s%s", cfg.backend, ", f_map from odometry" if cfg.memory else "")
        for _ in node.run(0.002):
            out = svc.step()
            if out is not None:
                node.publish(K.features(cfg.ns), out)


if __name__ == "__main__":
    run_main(main, PerceptionConfig, "python -m services.perception", __doc__ or "")
