"""A hand-written policy over the AION features (no learning), clearly named
``scripted``: a smoke-test pilot and a floor for the trained policies.

Goal-reaching: centre the target's box by turning and climbing, fly at it
while the way ahead is clear, say Done when it is close. Without a
detection: one full scan, then follow the depth ROI, turning away from
obstacles.
"""

from __future__ import annotations

import numpy as np

from sim.drone import ASCEND, DESCEND, DONE, FORWARD, TURN_LEFT, TURN_RIGHT

SAFE_RHO = 1.0 / 3.0  # 1 m (paper's rho_thr)


class ScriptedPolicy:
    name = "scripted"

    def __init__(self, allow_done: bool = True, scan_steps: int = 12) -> None:
        self.allow_done = allow_done
        self.scan_steps = scan_steps
        self.reset()

    def reset(self) -> None:
        self.t = 0

    def act(self, obs: dict[str, np.ndarray]) -> int:
        self.t += 1
        d = obs["f_dist"]
        n = len(d)
        ahead = float(d[n // 2 - 3 : n // 2 + 3].min())
        cx, cy, w, h, area, _ = (float(v) for v in obs["f_bbox"])
        if obs["detected"][0] > 0 and area > 0:
            if cx < 0.38:
                return TURN_LEFT
            if cx > 0.62:
                return TURN_RIGHT
            if cy > 0.8:
                return DESCEND
            if cy < 0.2:
                return ASCEND
            if self.allow_done and (ahead < 0.45 or area > 0.04):
                return DONE
            return FORWARD if ahead > 0.2 else ASCEND
        if self.t <= self.scan_steps:
            return TURN_LEFT
        dx, dy, depth, _ = (float(v) for v in obs["f_roi"])
        if ahead < SAFE_RHO:
            return TURN_LEFT if d[: n // 2].mean() > d[n // 2 :].mean() else TURN_RIGHT
        if depth > 0 and abs(dx) > 0.15:
            return TURN_RIGHT if dx > 0 else TURN_LEFT
        return FORWARD


RECKLESS_MODES = ("forward", "random")


class RecklessPolicy:
    """A pilot that never looks: always Forward, or seeded random moves and turns (never Done). It exists to
    test what stands between a policy and the vehicle (services.shield), never to navigate."""

    name = "reckless"

    def __init__(self, mode: str = "forward", seed: int = 0) -> None:
        if mode not in RECKLESS_MODES:
            raise ValueError(f"reckless mode {mode!r} unknown; valid: {list(RECKLESS_MODES)}")
        self.mode, self.seed, self.episodes = mode, seed, 0
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """Each episode draws from its own stream: (seed, episode count)."""
        self.rng = np.random.default_rng([self.seed, self.episodes])
        self.episodes += 1

    def act(self, obs: dict[str, np.ndarray]) -> int:
        return FORWARD if self.mode == "forward" else int(self.rng.choice([ASCEND, DESCEND, FORWARD, TURN_LEFT, TURN_RIGHT]))
