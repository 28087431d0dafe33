"""Gymnasium wrapper: raw sim observations -> AION feature vectors."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim.metrics import RayCaster
from sim.world import CameraConfig

from .features import MAX_RANGE_M, N_SECTORS, NO_RANGE_M, DepthGeometry
from .memory import LAYERS, MAP_CELLS, EgoMap, Odometry
from .perception import N_OBJECTS, DetectorNoise, FeatureExtractor, PerceptionBackend, SimPerception
from .text import EMBED_DIM, TextEncoder


def geometry_of(camera: CameraConfig) -> DepthGeometry:
    return DepthGeometry(camera.width_px, camera.height_px, camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px, camera.pitch_rad)


class AionFeatures(gym.Wrapper):
    """Adds nothing the drone could not sense: features from RGB-D, the class map and altitude (``backend``:
    another perception backend than the sim's masks, e.g. agents.detector.LearnedPerception on pixels alone).

    The detector's noise is seeded from the episode seed (``noise_seed`` in
    reset options overrides it), so episodes stay reproducible. ``memory`` adds
    f_map (agents.memory), which also reads the drone's odometry: its pose
    relative to the episode's start, drifting by ``odometry_drift`` (agents.memory.Odometry).
    """

    def __init__(self, env: gym.Env, noise: DetectorNoise | None = None, rgb_size: int = 64, objects: bool = False,
                 memory: bool = False, odometry_drift: float = 0.0, backend: PerceptionBackend | None = None) -> None:
        super().__init__(env)
        camera: CameraConfig = env.unwrapped.config.camera  # type: ignore[attr-defined]
        encoder = TextEncoder()
        if backend is not None and noise is not None:
            raise ValueError("noise is the sim backend's detector-error model; a given backend brings its own errors")
        self.extractor = FeatureExtractor(geometry_of(camera), backend or SimPerception(noise, encoder), encoder, rgb_size, objects)
        f = np.float32
        obs: dict[str, spaces.Space] = {
            "f_dist": spaces.Box(0.0, 1.0, (N_SECTORS,), f),
            "f_roi": spaces.Box(-1.0, 10.0, (4,), f),
            "f_bbox": spaces.Box(0.0, 10.0, (6,), f),
            "f_semantic": spaces.Box(-1.0, 1.0, (9,), f),
            "detected": spaces.Box(0.0, 1.0, (1,), f),
            "target_range_m": spaces.Box(NO_RANGE_M, MAX_RANGE_M, (1,), f),
            "target_embedding": spaces.Box(-1.0, 1.0, (EMBED_DIM,), f),
            "altitude": spaces.Box(0.0, 10.0, (1,), f),
        }
        if objects:
            obs["f_objects"] = spaces.Box(0.0, 1.0, (N_OBJECTS, 4), f)
        self.memory = EgoMap(RayCaster(camera)) if memory else None
        self.odometry = Odometry(odometry_drift)
        if memory:
            obs["f_map"] = spaces.Box(0, 1, (len(LAYERS), MAP_CELLS, MAP_CELLS), np.uint8)
        if rgb_size:
            obs["rgb"] = spaces.Box(0, 255, (rgb_size, rgb_size, 3), np.uint8)
        self.observation_space = spaces.Dict(obs)
        self._seed_counter = 0

    def _features(self, raw: dict[str, Any], info: dict[str, Any]) -> dict[str, np.ndarray]:
        alt = float(raw["altitude"][0])
        out = self.extractor(raw["rgb"], raw["depth"], raw["semantic"], alt)
        out["target_embedding"] = self.extractor.target_embedding.copy()  # the caller's own: never the extractor's array
        out["altitude"] = raw["altitude"]
        if self.memory is not None:
            *position_m, yaw_rad = info["pose"]
            est_m, est_yaw = self.odometry.update(np.array(position_m), yaw_rad)
            self.memory.update(est_m, est_yaw, raw["depth"])
            out["f_map"] = self.memory.egocentric(est_m, est_yaw)
        return out

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        options = dict(options or {})
        noise_seed = options.pop("noise_seed", None)
        raw, info = self.env.reset(seed=seed, options=options or None)
        if noise_seed is None:
            noise_seed = int(self.env.unwrapped.np_random.integers(2**31))
        self.extractor.reset(raw["target"], noise_seed)
        if self.memory is not None:
            self.memory.reset(np.array(info["pose"][:2]))
            self.odometry.reset(np.array(info["pose"][:3]), info["pose"][3], noise_seed)
        obs = self._features(raw, info)
        info["detection_count"] = self.extractor.detection_count
        return obs, info

    def step(self, action: int) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        raw, reward, terminated, truncated, info = self.env.step(action)
        obs = self._features(raw, info)
        info["detection_count"] = self.extractor.detection_count
        return obs, float(reward), terminated, truncated, info
