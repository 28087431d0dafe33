"""A trained network (AION-g, AION-e or a Table 2 baseline) as a policy: features in, action out.

Checkpoints come from agents.train and are loaded with weights_only=True.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sim.clearance import BODY_CLEARANCE_M, FORWARD_REACH_M
from sim.drone import DONE, FORWARD
from sim.navgrid import CENTRAL_FRACTION, SUCCESS_DIST_M

from .features import forward_blocked, held_back
from .networks import NetConfig, obs_keys, obs_to_tensors
from .registry import make_net


def box_centred(f_bbox: np.ndarray) -> bool:
    """Whether the detected target box (f_bbox: cx, cy, w, h, area, H) is centred as success needs:
    its centre in the central CENTRAL_FRACTION of the image in x and y (docs/reference.md section 1)."""
    lo, hi = (1 - CENTRAL_FRACTION) / 2, (1 + CENTRAL_FRACTION) / 2
    return bool(f_bbox[4] > 0 and lo <= f_bbox[0] <= hi and lo <= f_bbox[1] <= hi)


RANGE_STOP_M = SUCCESS_DIST_M - 0.3
"""Range stop threshold: Done once the centred detection is this near (target_range_m). 0.3 m under the
success distance because the range is to the object's visible surface, the success rule's to its centre.
The default where validation chose none for a checkpoint (selected_rule; docs/evaluation.md)."""


def selected_rule(checkpoint: Path | str, record: Path | None = None) -> dict | None:
    """The inference-time rule validation chose for this checkpoint (checkpoints/selection.json, made by
    ``make validate ARGS=--select``), or None when none was chosen for exactly this file (its sha256 differs)."""
    from .paths import CHECKPOINTS, display_path
    from .provenance import sha256_file

    record_path = record or CHECKPOINTS / "selection.json"
    if not record_path.is_file():
        return None
    entry = json.loads(record_path.read_text()).get(display_path(checkpoint))
    if entry is None or entry.get("sha256") != sha256_file(Path(checkpoint)):
        return None
    return dict(entry)


def in_range(obs: dict[str, np.ndarray], range_m: float) -> bool:
    """Whether the detected target box is centred (box_centred) and its measured range (target_range_m,
    median depth inside the box) is within ``range_m``: what success asks, as far as the sensors show."""
    r = obs.get("target_range_m")
    if r is None:
        raise ValueError("the range stop needs target_range_m in the observation (agents.perception.FeatureExtractor gives it)")
    return box_centred(obs["f_bbox"]) and 0.0 <= float(r[0]) <= range_m


GUARD_HALF_WIDTH_M = BODY_CLEARANCE_M
"""Forward guard corridor, either side of the path: the body's 0.12 m radius (sim.world.DRONE_RADIUS_M) and 3 cm."""
GUARD_AHEAD_M = FORWARD_REACH_M
"""Forward guard reach, 1.06 m: a Forward from full speed flies 0.4 m in its hold, velocity tracking
(tau 0.67 s, sim.drone) coasts 0.54 m more once the next action stops it, and the body's front is a radius
ahead of the camera (sim.clearance, the stopping distance flight control's shield uses too). In training houses
no shorter reach kept every contact away (scripts/forward_guard.py)."""

DONE_ONLY = torch.arange(6) == DONE
"""The goal policy's Done among its 6 logits."""


def gated_logits(logits: torch.Tensor, f_bbox: np.ndarray | None, gate: bool) -> torch.Tensor:
    """With the gate on, Done's logit pushed to -1e9 unless the detected box is centred (the Done gate,
    in acting here and in agents.train --done-gate)."""
    if not gate or (f_bbox is not None and box_centred(f_bbox)):
        return logits
    return logits.masked_fill(DONE_ONLY, -1e9)


class AionPolicy:
    def __init__(self, checkpoint: str | Path, greedy: bool = True, seed: int = 0, no_done: bool = False,
                 done_gate: bool = False, range_stop_m: float = 0.0, guard_m: float = 0.0,
                 guard_half_width_m: float = GUARD_HALF_WIDTH_M) -> None:
        path = Path(checkpoint)
        if not path.exists():
            raise ValueError(f"checkpoint {str(path)!r} not found; train one with `make train-g` / `make train-e`")
        data = torch.load(path, map_location="cpu", weights_only=True)
        self.checkpoint_path = path
        """Where the weights came from (results name it with its sha256, agents.provenance)."""
        self.cfg = NetConfig(**data["net"])
        self.net = make_net(self.cfg)
        self.net.load_state_dict(data["model"])
        self.net.eval()
        self.keys = obs_keys(self.cfg)
        train = data.get("train", {})
        self.done_gate = (done_gate or bool(train.get("done_gate", False))) and self.cfg.n_actions == 6 and not no_done
        """Mask Done unless the detected target box is centred (box_centred): a Done the success rule
        would refuse, as far as the detector shows. Not in the paper; without it that Done is the policy's most common
        failure (scripts/goal_failures.py). It reads only f_bbox, the policy's own input. Always on
        for a checkpoint trained with it (agents.train --done-gate); off with no_done, which leaves no Done to gate."""
        if range_stop_m < 0:
            raise ValueError(f"range_stop_m={range_stop_m}: must be >= 0 (0 = off; {RANGE_STOP_M:.1f} m is the calibrated stop)")
        self.range_stop_m = range_stop_m if self.cfg.n_actions == 6 and not no_done else 0.0
        """Call Done as soon as in_range holds: the trained policy flies on towards the target after it first
        stands where Done would succeed (Table 2 episodes: median step 15 against Done at 27), as the paper's
        distance and box rewards pay for, which costs SPL and collisions. Not in the paper; 0 = off."""
        if guard_m < 0 or guard_half_width_m <= 0:
            raise ValueError(f"guard_m={guard_m}, guard_half_width_m={guard_half_width_m}: need guard_m >= 0 (0 = off; "
                             f"{GUARD_AHEAD_M:.2f} m is the stopping reach) and guard_half_width_m > 0")
        self.guard_m, self.guard_half_width_m = guard_m, guard_half_width_m
        """Forward guard: Forward masked while f_dist shows a return in the corridor guard_half_width_m either
        side of the path within guard_m (agents.features.forward_blocked), so the policy's next choice flies
        instead. The policy's own depth input, as PX4's collision prevention (CP_DIST) uses a range sensor. Not in the paper; 0 = off."""
        self.guard_vetoes = 0
        """Decisions since construction whose unguarded greedy choice was a Forward the guard masked."""
        self.held_back_vetoes = 0
        """Decisions whose greedy choice was a Forward masked because flight control held the last one back (held_back)."""
        if self.guard_m and "f_dist" not in self.keys:
            self.keys = (*self.keys, "f_dist")
        if self.done_gate and "f_bbox" not in self.keys:
            self.keys = (*self.keys, "f_bbox")
        self.name = f"aion-{self.cfg.kind}" if self.cfg.arch == "aion" else self.cfg.arch
        self.steps_trained = int(data.get("steps", 0))
        self.imitation_steps = int(data.get("imitation", {}).get("env_steps", 0))
        """Environment steps of behaviour cloning (agents.imitate) before the A3C steps, if any."""
        self.steps_before_imitation = int(data.get("imitation", {}).get("student_steps", 0))
        """A3C steps the student had before it imitated (agents.imitate --student-from)."""

        def off(key: str) -> tuple[str, ...]:
            return tuple(sorted(n.strip() for n in str(train.get(key, "")).split(",") if n.strip()))

        self.ablated = off("no_input"), off("no_reward")
        """(inputs, reward terms) switched off in training: what a Table 3 row is without."""
        self.train_split = str(train.get("split", "18/4"))
        """The seen/unseen split it was trained on: its unseen classes are unseen only under this split."""
        self.train_perception = str(train.get("perception", "sim"))
        """What its features came from in training: sim (the simulator's masks) or learned (agents.detector)."""
        self.start_geodesic_m = str(train.get("start_geodesic_m", ""))
        """The start range ('lo,hi' m from a success pose) of its last training run; empty: starts anywhere."""
        self.greedy = greedy
        self.no_done = no_done and self.cfg.n_actions == 6
        """Mask Done (exploration runs of a goal policy: 150 steps that never end early)."""
        self.gen = torch.Generator().manual_seed(seed)
        self.reset()

    def reset(self) -> None:
        self.state = self.net.initial_state()
        self.prev = torch.tensor([self.cfg.n_actions])

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> int:
        if missing := [k for k in self.keys if k not in obs]:
            raise ValueError(f"{self.name} needs {missing} in its observation (rgb: perception --rgb-size 64; f_objects: perception --objects; "
                             "f_map: perception --memory, or AionFeatures(memory=True) in process)")
        logits, _, self.state = self.net(obs_to_tensors(obs, self.keys), self.prev, self.state)
        logits = gated_logits(logits, obs.get("f_bbox"), self.done_gate)
        if self.no_done:
            logits[:, DONE] = -torch.inf
        guarded = bool(self.guard_m) and forward_blocked(obs["f_dist"], self.guard_half_width_m, self.guard_m)
        if guarded or held_back(obs):
            vetoed = int(bool(torch.argmax(logits, dim=1).item() == FORWARD))
            self.guard_vetoes += vetoed if guarded else 0
            self.held_back_vetoes += 0 if guarded else vetoed
            logits[:, FORWARD] = -torch.inf
        if self.range_stop_m and in_range(obs, self.range_stop_m):
            a = DONE
        elif self.greedy:
            a = int(torch.argmax(logits, dim=1).item())
        else:
            a = int(torch.multinomial(torch.softmax(logits, dim=1), 1, generator=self.gen).item())  # seeded: reproducible episodes
        self.prev = torch.tensor([a])
        return a


def policy_from_spec(spec: str, **kw: Any) -> AionPolicy:
    """``path`` or ``path:sampled`` (the action drawn from the policy's distribution, seeded; greedy otherwise),
    the form the validation scripts take their checkpoints in."""
    path, sep, mode = spec.partition(":")
    if sep and mode != "sampled":
        raise ValueError(f"checkpoint {spec!r}: after ':' only 'sampled' is allowed (greedy without a suffix)")
    return AionPolicy(path, greedy=not sep, **kw)
