"""The dual policy (paper Sec. III): explore until the target has been detected
in two frames, then goal-reach. Works with any pair of policies that take a
feature dict and return an action index.

The detections counted are those of the frames the policy decides on (the
``detected`` feature), not of every frame a faster camera and detector see: in
the stack perception runs at 10 Hz against 2 decisions a second, and counting
its frames would make two detector false positives five times as likely per
decision as in training and in process."""

from __future__ import annotations

import logging
from typing import Protocol

import numpy as np

SWITCH_AFTER_DETECTIONS = 2
log = logging.getLogger("aion.dual")


class Policy(Protocol):
    name: str

    def reset(self) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> int: ...


class DualPolicy:
    def __init__(self, explore: Policy, goal: Policy, switch_after: int = SWITCH_AFTER_DETECTIONS) -> None:
        self.explore = explore
        self.goal = goal
        self.switch_after = switch_after
        self.name = f"dual({explore.name},{goal.name})"
        self.reset()

    def reset(self) -> None:
        self.mode = "explore"
        self.detections = 0
        """Decisions whose frame had the target detected."""
        self.steps = 0
        """Decisions since reset; the hand-over step is logged, so a log tells a search that never found the target
        from a goal seat that failed after it."""
        self.explore.reset()
        self.goal.reset()

    def act(self, obs: dict[str, np.ndarray]) -> int:
        self.steps += 1
        self.detections += int(float(obs["detected"][0]) > 0)
        if self.mode == "explore" and self.detections >= self.switch_after:
            self.mode = "goal"
            log.info("hand-over to %s at decision %d (%d detections)", self.goal.name, self.steps, self.detections)
        if self.mode == "explore":
            return min(self.explore.act(obs), 4)  # exploration has no Done
        return self.goal.act(obs)

    @property
    def active_name(self) -> str:
        return self.explore.name if self.mode == "explore" else self.goal.name
