"""The dual policy (paper Sec. III): explore until the target has been detected
in two frames, then goal-reach. Works with any pair of policies that take a
feature dict and return an action index.

The detections counted are those of the frames the policy decides on (the
``detected`` feature), not of every frame a faster camera and detector see: in
the stack perception runs at 10 Hz against 2 decisions a second, and counting
its frames would make two detector false positives five times as likely per
decision as in training and in process.

``switch_window`` (not in the paper) asks the two detections to fall within
that many consecutive decisions; 0 counts them over the whole episode, as the
paper does. The reference counts ground-truth boxes, which never fire on an
absent target; a noisy detector's false positives come one frame at a time
while a real sighting lasts, and two of them an episode apart handed the
drone to the goal seat with the target nowhere in view (docs/experiments.md, Table 5)."""

from __future__ import annotations

import logging
from collections import deque
from typing import Protocol

import numpy as np

SWITCH_AFTER_DETECTIONS = 2
SWITCH_WINDOW_DECISIONS = 2
"""The detections must be in consecutive decisions (see the module docstring)."""
log = logging.getLogger("aion.dual")


class Policy(Protocol):
    name: str

    def reset(self) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> int: ...


class DualPolicy:
    def __init__(self, explore: Policy, goal: Policy, switch_after: int = SWITCH_AFTER_DETECTIONS,
                 switch_window: int = SWITCH_WINDOW_DECISIONS) -> None:
        if switch_window and switch_window < switch_after:
            raise ValueError(f"switch_window={switch_window} must be 0 (whole episode) or >= switch_after={switch_after}")
        self.explore = explore
        self.goal = goal
        self.switch_after = switch_after
        self.switch_window = switch_window
        self.name = f"dual({explore.name},{goal.name})"
        self.reset()

    def reset(self) -> None:
        self.mode = "explore"
        self.detections = 0
        """Decisions whose frame had the target detected."""
        self._recent: deque[int] = deque(maxlen=self.switch_after)
        """Decision numbers of the last switch_after detections."""
        self.steps = 0
        """Decisions since reset; the hand-over step is logged, so a log tells a search that never found the target
        from a goal seat that failed after it."""
        self.explore.reset()
        self.goal.reset()

    def act(self, obs: dict[str, np.ndarray]) -> int:
        self.steps += 1
        if float(obs["detected"][0]) > 0:
            self.detections += 1
            self._recent.append(self.steps)
        if self.mode == "explore" and len(self._recent) == self.switch_after and self._within_window():
            self.mode = "goal"
            log.info("hand-over to %s at decision %d (%d detections)", self.goal.name, self.steps, self.detections)
        if self.mode == "explore":
            return min(self.explore.act(obs), 4)  # exploration has no Done
        return self.goal.act(obs)

    def _within_window(self) -> bool:
        """The oldest of the last switch_after detections is within switch_window decisions (0: any)."""
        return not self.switch_window or self.steps - self._recent[0] < self.switch_window

    @property
    def active_name(self) -> str:
        return self.explore.name if self.mode == "explore" else self.goal.name
