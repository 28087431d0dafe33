"""AION rewards (paper eqs. r_g and r_e; docs/reference.md section 3), every constant named here.

Goal reaching: r_g = R_d + R_parent + R_bbox + R_suc + R_c + gamma_g
Exploration:   r_e = R_forward + R_dir + R_safe + gamma_e  (+ R_cov, our departure, off by default)

Each term can be switched off (ablations, paper Table 3) through the config.
The functions take plain numbers so each term is testable against its formula.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from sim import catalog
from sim.drone import FORWARD

from .features import ROI_DEPTH_SCALE_M

# goal reaching
R_SUCCESS = 5.0
R_COLLISION = -0.1
STEP_PENALTY_G = -0.02
BBOX_REWARD_CAP = 0.1
PARENT_REWARD_SCALE = 1.0  # r_p = scale * prior(target -> parent)
# exploration
FORWARD_REWARD_CLIP = 0.2
DIRECTION_COEF = -0.75
DIRECTION_THRESHOLD = 0.3
DIRECTION_DY_WEIGHT = 2.0
SAFETY_RHO_THR = 1.0 / 3.0  # 1 m at the 3 m f_dist range
SAFETY_GAIN = 2.0
STEP_PENALTY_E = -0.01


@dataclass(frozen=True)
class GoalRewardConfig:
    """Terms of r_g; set one False for an ablation."""

    distance: bool = True
    parent: bool = True
    bbox: bool = True
    success: bool = True
    collision: bool = True
    step: bool = True


@dataclass(frozen=True)
class ExploreRewardConfig:
    """Terms of r_e; set one False for an ablation."""

    forward: bool = True
    direction: bool = True
    safety: bool = True
    step: bool = True
    forward_sign: int = 1
    """+1: R_forward as the paper's equation writes it, clip(z(t+1) - z(t)), which pays when deeper
    space opens up and is slightly negative for flying at the ROI. -1: clip(z(t) - z(t+1)), paying
    for closing on the ROI as the paper's text ("approaching reward") describes."""
    forward_depth_m: bool = False
    """False: the change of f_ROI's depth entry (mean depth / 10, the reference's scale), at most 0.015
    per 0.15 m Forward step. True: the change in metres, so one step can earn up to 0.15, the scale of R_dir."""
    no_roi_penalty: bool = False
    """False: no ROI in view scores R_dir = 0. True: the equation on f_ROI's no-ROI value (dx = dy = -1),
    -0.75 sqrt(5) = -1.68, so facing a wall up close is no refuge from R_dir (with False, training on
    R_dir alone learns exactly that: fly Forward into a wall and stay)."""
    coverage_per_m2: float = 0.0
    """Not in the paper: R_cov = coverage_per_m2 x the free floor area first seen this step (m^2, the
    FCR numerator's growth; the reward may use the map, the policy never sees it). 0 = the paper's r_e,
    which ranks hovering with the ROI centred above flying through the house
    (scripts/explore_reward_terms.py)."""

    def __post_init__(self) -> None:
        if self.forward_sign not in (1, -1):
            raise ValueError(f"forward_sign={self.forward_sign!r}; allowed: 1 (paper equation) or -1 (approach)")
        if not (math.isfinite(self.coverage_per_m2) and self.coverage_per_m2 >= 0):
            raise ValueError(f"coverage_per_m2={self.coverage_per_m2!r}; allowed: a finite number >= 0 (0 = the paper's r_e)")


def r_distance(prev_dist_m: float, dist_m: float) -> float:
    """R_d: progress towards the closest target instance. The paper writes ||d_{t-1} - d_t||; we
    follow the reference's signed progress d_{t-1} - d_t, so moving away is penalised."""
    if not (math.isfinite(prev_dist_m) and math.isfinite(dist_m)):
        return 0.0
    return prev_dist_m - dist_m


def r_bbox(area_ratio: float) -> float:
    """R_bbox = min(S_bbox / S_all, 0.1)."""
    return min(max(area_ratio, 0.0), BBOX_REWARD_CAP)


def r_parent(target: str, newly_seen: set[str]) -> float:
    """R_parent: prior-weighted reward the first time a parent of the target is seen (MJO)."""
    priors = catalog.PARENT_PRIORS.get(target, {})
    return PARENT_REWARD_SCALE * sum(priors.get(p, 0.0) for p in newly_seen if p != "Wall")


def r_forward(prev_roi_depth: float, roi_depth: float, action: int, sign: int = 1, scale: float = 1.0) -> float:
    """R_forward = clip(sign scale (z_ROI^{t+1} - z_ROI^t), -0.2, 0.2) on a Forward step (no ROI: 0)."""
    if action != FORWARD or prev_roi_depth < 0 or roi_depth < 0:
        return 0.0
    return float(np.clip(sign * scale * (roi_depth - prev_roi_depth), -FORWARD_REWARD_CLIP, FORWARD_REWARD_CLIP))


def r_direction(dx: float, dy: float, no_roi_penalty: bool = False) -> float:
    """R_dir = -0.75 d when d = sqrt(dx^2 + (2 dy)^2) > 0.3, else 0 (no ROI: 0, or the equation on (-1, -1))."""
    if dx == -1.0 and dy == -1.0 and not no_roi_penalty:
        return 0.0
    d = math.hypot(dx, DIRECTION_DY_WEIGHT * dy)
    return DIRECTION_COEF * d if d > DIRECTION_THRESHOLD else 0.0


def r_safety(f_dist: np.ndarray) -> float:
    """R_safe = 1 - exp(2 (rho_thr - rho_min)) when rho_min <= rho_thr, else 0."""
    rho_min = float(np.min(f_dist))
    return 1.0 - math.exp(SAFETY_GAIN * (SAFETY_RHO_THR - rho_min)) if rho_min <= SAFETY_RHO_THR else 0.0


def goal_reward(cfg: GoalRewardConfig, *, prev_dist_m: float, dist_m: float, target: str, newly_seen_parents: set[str],
                bbox_area: float, success: bool, collided: bool) -> dict[str, float]:
    terms = {
        "distance": r_distance(prev_dist_m, dist_m) if cfg.distance else 0.0,
        "parent": r_parent(target, newly_seen_parents) if cfg.parent else 0.0,
        "bbox": r_bbox(bbox_area) if cfg.bbox else 0.0,
        "success": R_SUCCESS if (cfg.success and success) else 0.0,
        "collision": R_COLLISION if (cfg.collision and collided) else 0.0,
        "step": STEP_PENALTY_G if cfg.step else 0.0,
    }
    terms["total"] = sum(terms.values())
    return terms


def explore_reward(cfg: ExploreRewardConfig, *, prev_roi: np.ndarray, roi: np.ndarray, f_dist: np.ndarray, action: int,
                   new_area_m2: float = 0.0) -> dict[str, float]:
    terms = {
        "forward": r_forward(float(prev_roi[2]), float(roi[2]), action, cfg.forward_sign, ROI_DEPTH_SCALE_M if cfg.forward_depth_m else 1.0)
        if cfg.forward else 0.0,
        "direction": r_direction(float(roi[0]), float(roi[1]), cfg.no_roi_penalty) if cfg.direction else 0.0,
        "safety": r_safety(f_dist) if cfg.safety else 0.0,
        "step": STEP_PENALTY_E if cfg.step else 0.0,
        "coverage": cfg.coverage_per_m2 * max(new_area_m2, 0.0),
    }
    terms["total"] = sum(terms.values())
    return terms


@dataclass
class _GoalState:
    prev_dist: float = math.inf
    seen_parents: set[str] = field(default_factory=set)


class GoalReward(gym.Wrapper):
    """r_g on top of AionFeatures(ObjectNavEnv); the terms go to info["reward_terms"]."""

    def __init__(self, env: gym.Env, cfg: GoalRewardConfig | None = None) -> None:
        super().__init__(env)
        self.cfg = cfg or GoalRewardConfig()
        self._s = _GoalState()

    def reset(self, **kw):  # noqa: ANN003, ANN201
        obs, info = self.env.reset(**kw)
        self._s = _GoalState(info["distance_to_target_m"], self._parents(info))
        return obs, info

    def _parents(self, info: dict) -> set[str]:
        return set(info["visible_classes"]) & set(catalog.PARENT_PRIORS.get(info["target_class"], {}))

    def step(self, action: int):  # noqa: ANN201
        obs, _, term, trunc, info = self.env.step(action)
        seen = self._parents(info)
        terms = goal_reward(self.cfg, prev_dist_m=self._s.prev_dist, dist_m=info["distance_to_target_m"], target=info["target_class"],
                            newly_seen_parents=seen - self._s.seen_parents, bbox_area=float(obs["f_bbox"][4]),
                            success=bool(info["success"]), collided=bool(info["collided"]))
        self._s.prev_dist = info["distance_to_target_m"]
        self._s.seen_parents |= seen
        info["reward_terms"] = terms
        return obs, terms["total"], term, trunc, info


class ExploreReward(gym.Wrapper):
    """r_e on top of AionFeatures(ExplorationEnv)."""

    def __init__(self, env: gym.Env, cfg: ExploreRewardConfig | None = None) -> None:
        super().__init__(env)
        self.cfg = cfg or ExploreRewardConfig()
        self._prev_roi = np.array([-1, -1, -1, 0], np.float32)
        self._prev_area_m2 = 0.0

    def reset(self, **kw):  # noqa: ANN003, ANN201
        obs, info = self.env.reset(**kw)
        self._prev_roi = obs["f_roi"].copy()
        self._prev_area_m2 = info["observed_free_m2"]
        return obs, info

    def step(self, action: int):  # noqa: ANN201
        obs, _, term, trunc, info = self.env.step(action)
        terms = explore_reward(self.cfg, prev_roi=self._prev_roi, roi=obs["f_roi"], f_dist=obs["f_dist"], action=int(action),
                               new_area_m2=info["observed_free_m2"] - self._prev_area_m2)
        self._prev_roi = obs["f_roi"].copy()
        self._prev_area_m2 = info["observed_free_m2"]
        info["reward_terms"] = terms
        return obs, terms["total"], term, trunc, info
