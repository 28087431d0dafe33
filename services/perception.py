"""Perception service: latest camera frame in, AION features out.

    python -m services.perception --backend sim

Frames are taken from a latest-value channel, so a slow backend skips frames
instead of queueing them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from agents.features import DepthGeometry
from agents.perception import BACKENDS, DetectorNoise, FeatureExtractor, make_backend
from agents.text import TextEncoder
from aion_msgs import Features, RgbdFrame
from aion_msgs import keys as K
from sim import catalog

from .common import Node, ServiceConfig, run_main

log = logging.getLogger("aion.perception")


@dataclass
class PerceptionConfig(ServiceConfig):
    backend: str = "sim"
    """Perception backend (see agents.perception.BACKENDS)."""
    miss_rate: float = DetectorNoise.miss_rate
    """Detector miss rate per frame (sim backend)."""
    box_jitter: float = DetectorNoise.box_jitter
    """Box-edge noise, fraction of the box size (sim backend)."""
    false_positive_rate: float = DetectorNoise.false_positive_rate
    """False detections per frame (sim backend)."""
    rgb_size: int = 64
    """Side of the RGB thumbnail sent on for an f_rgb encoder (0: none)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r} unknown; valid: {sorted(BACKENDS)}")


def class_lut(instance_classes: dict[int, str]) -> np.ndarray:
    """Lookup table: instance id + 1 -> catalog class index (-1 for background and unknown classes)."""
    n = max([0, *instance_classes]) + 2
    lut = np.full(n, -1, dtype=np.int32)
    for iid, name in instance_classes.items():
        lut[iid + 1] = catalog.CLASS_INDEX.get(name, -1)
    return lut


def class_map(frame: RgbdFrame, lut: np.ndarray | None = None) -> np.ndarray:
    """Instance ids -> catalog class indices."""
    lut = class_lut(frame.instance_classes) if lut is None else lut
    return lut[np.clip(frame.instance_seg + 1, 0, len(lut) - 1)]


class PerceptionService:
    def __init__(self, cfg: PerceptionConfig, node: Node) -> None:
        self.cfg = cfg
        self.node = node
        self.encoder = TextEncoder()
        self.frames = node.subscribe(K.frames(cfg.ns), RgbdFrame, latest=True)
        self.extractor: FeatureExtractor | None = None
        self._geo_key: tuple | None = None
        self.episode_id = -1
        self._lut: np.ndarray | None = None

    def _extractor_for(self, frame: RgbdFrame) -> FeatureExtractor:
        i = frame.intrinsics
        key = (i.width_px, i.height_px, i.fx_px, i.fy_px, i.cx_px, i.cy_px, frame.camera_pitch_rad)
        if self.extractor is None or key != self._geo_key:
            geo = DepthGeometry(i.width_px, i.height_px, i.fx_px, i.fy_px, i.cx_px, i.cy_px, frame.camera_pitch_rad)
            kwargs: dict[str, object] = {"encoder": self.encoder}
            if self.cfg.backend == "sim":
                kwargs["noise"] = DetectorNoise(self.cfg.miss_rate, self.cfg.box_jitter, self.cfg.false_positive_rate)
            self.extractor = FeatureExtractor(geo, make_backend(self.cfg.backend, **kwargs), self.encoder, self.cfg.rgb_size, objects=True)
            self._geo_key = key
            self.episode_id = -1
        return self.extractor

    def handle(self, frame: RgbdFrame) -> Features | None:
        ex = self._extractor_for(frame)
        if frame.episode_id != self.episode_id:
            try:
                ex.reset(frame.target_class, seed=frame.episode_seed)
            except ValueError as e:
                self.node.counters["bad_target"] += 1
                log.warning("cannot embed target %r: %s", frame.target_class, e)
                return None
            self.episode_id = frame.episode_id
            self._lut = class_lut(frame.instance_classes)  # the scene, so the table, is fixed per episode
        f = ex(frame.rgb, frame.depth_m, class_map(frame, self._lut), frame.altitude_m)
        return Features(
            header=self.node.header("features"), episode_id=frame.episode_id, frame_seq=frame.header.seq,
            frame_stamp_ns=frame.header.stamp_ns, target_class=frame.target_class, f_dist=f["f_dist"], f_roi=f["f_roi"],
            f_bbox=f["f_bbox"], f_semantic=f["f_semantic"], target_detected=bool(f["detected"][0] > 0),
            detection_count=ex.detection_count, altitude_m=frame.altitude_m, target_range_m=float(f["target_range_m"][0]),
            rgb=f.get("rgb"), f_objects=f["f_objects"],
        )


def main(cfg: PerceptionConfig) -> None:
    with Node("perception", cfg) as node:
        svc = PerceptionService(cfg, node)
        log.info("perception up: backend %s", cfg.backend)
        for _ in node.run(0.002):
            frame = svc.frames.latest_msg()
            if frame is None:
                continue
            node.tick("frames_in")
            out = svc.handle(frame)
            if out is not None:
                node.publish(K.features(cfg.ns), out)


if __name__ == "__main__":
    run_main(main, PerceptionConfig, "python -m services.perception", __doc__ or "")
