"""Policy service: features in, discrete actions out, at a capped inference rate.

    python -m services.policy --impl aion --inference-hz 2.7 --action-hold-s 0.5

The dual policy explores until the target has been detected in two
consecutive decisions (``--switch-window 0``: in any two, the paper's rule),
then goal-reaches. ``--impl aion`` flies AION-e then AION-g from their
checkpoints; ``--impl mjo`` (or basemodel, sceneprior, ssnet) puts that
Table 2 baseline in the goal-reaching seat (checkpoints/<impl>.pt) behind
AION-e; ``--impl scripted`` is the hand-written pilot of agents.scripted (no
learning); ``--impl reckless`` never looks (always Forward, or seeded random moves with
``--reckless-mode random``), to test flight control's shield. Each action carries the sequence number and capture stamp of the
frame it answers. Decisions are paced by the inference rate and by the action
hold: the next one answers the first frame captured a hold (0.5 s) after the
last decided frame, so each action is flown whole and judged from a fresh view.
It takes Features from the newest live perception instance only, and only the
newest live policy instance decides (services.common.Succession): the one
swapped in leads, the old one goes quiet.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.baselines import ARCHS
from agents.dual import SWITCH_AFTER_DETECTIONS, SWITCH_WINDOW_DECISIONS, DualPolicy
from agents.features import HELD_BACK
from agents.memory import reads_map
from agents.paths import CHECKPOINTS, display_path
from agents.scripted import RECKLESS_MODES, RecklessPolicy, ScriptedPolicy
from agents.text import TextEncoder
from aion_msgs import Action, EpisodeResult, Features, VelocitySetpoint
from aion_msgs import keys as K
from sim.drone import ACTION_HOLD_S, FORWARD

from .common import FRAME_JITTER_NS, Node, ServiceConfig, Succession, run_main

log = logging.getLogger("aion.policy")
IMPLS = ("scripted", "aion", *ARCHS, "reckless")
HELD_BACK_SHARE = 0.5
"""--shield-aware: a Forward whose setpoints flew less than this share of the speed it asked was held back."""
HAND_WRITTEN = ("scripted", "reckless")
"""The impls that fly without checkpoints."""
AION_G_STACK = str(CHECKPOINTS / "aion-g-seat.pt")
"""The stack flies the dynamic mode and hands the goal seat a target first seen 2-8 m away, so its AION-g is
checkpoints/aion-g-dynamic.pt (A3C in the dynamic mode from checkpoints/aion-g.pt, Table 2's) taught that task by
DAgger of the geodesic oracle (agents.imitate --policy g; docs/experiments.md, "AION-g in the dynamic mode")."""

E_MAP_CHECKPOINT = str(CHECKPOINTS / "ablations" / "aion-e-egocentric-map.pt")
E_CHECKPOINT = str(CHECKPOINTS / "aion-e.pt")
"""The explorer that reads f_map (agents.memory; docs/experiments.md, AION-e): it needs perception --memory."""


def resolve_impl(impl: str) -> str:
    """auto: the trained AION policies, which ship; never a silent fall-back to the scripted pilot."""
    if impl != "auto":
        return impl
    if missing := [p for p in (AION_G_STACK, E_CHECKPOINT) if not Path(p).is_file()]:
        raise ValueError(f"--impl auto flies the shipped AION policies, but {', '.join(map(display_path, missing))} is missing "
                         "(restore it with git, or pass --impl scripted for the hand-written pilot)")
    return "aion"


def default_g_checkpoint(impl: str) -> str:
    """The goal seat's checkpoint for an --impl: AION_G_STACK for aion, checkpoints/<impl>.pt for a baseline."""
    return AION_G_STACK if impl == "aion" else str(CHECKPOINTS / f"{impl}.pt")


@dataclass
class PolicyConfig(ServiceConfig):
    impl: str = "scripted"
    """scripted: the hand-written pilot; aion: trained AION-e then AION-g from the checkpoints below;
    basemodel, sceneprior, mjo, ssnet: that baseline (checkpoints/<impl>.pt) reaches the goal after AION-e;
    reckless: a pilot that never looks (agents.scripted.RecklessPolicy), to test flight control's shield."""
    reckless_mode: str = "forward"
    """--impl reckless: forward (always Forward) or random (seeded random moves and turns, never Done)."""
    reckless_seed: int = 0
    """--impl reckless --reckless-mode random: the seed; episode k draws from (seed, k)."""
    g_checkpoint: str = ""
    """Goal-reaching checkpoint (default checkpoints/aion-g-seat.pt for aion, checkpoints/<impl>.pt for a baseline)."""
    e_checkpoint: str = E_CHECKPOINT
    """AION-e checkpoint; '' (or a missing file: the log says so) puts the scripted explorer in its seat. One that reads
    f_map (E_MAP_CHECKPOINT) needs perception --memory."""
    switch_window: int = SWITCH_WINDOW_DECISIONS
    """Hand over to the goal seat when the target was detected in two of this many consecutive decisions;
    0 = two anywhere in the episode, the paper's rule (agents.dual)."""
    done_gate: bool = False
    """Mask the goal policy's Done until the detected target box is centred (not in the paper; see
    agents.aion_policy.box_centred and results/table2.md's rows '+ Done gate')."""
    range_stop_m: float = 0.0
    """The goal policy says Done as soon as the detected target box is centred and its measured range
    (Features.target_range_m) is within this (not in the paper; agents.aion_policy.in_range, calibrated 1.2 m); 0 = off."""
    guard_m: float = 0.0
    """Forward guard reach for both trained seats: Forward masked while f_dist shows a return in the body's corridor
    within this (not in the paper; agents.aion_policy.GUARD_AHEAD_M, a Forward's stopping distance, is 1.06 m); 0 = off.
    The scripted explorer is not guarded."""
    shield_aware: bool = False
    """Mask both trained seats' Forward at the decision after one that flight control's shield held back (its setpoints,
    aion/flight/setpoint, flew under HELD_BACK_SHARE of the asked speed): that Forward left the view as it was, and a
    greedy seat would ask it again. Not in the paper; off, as the validation houses chose (it ended the stalls and
    won no episode: docs/stack.md)."""
    inference_hz: float = 2.7
    """Upper bound on decisions per second (the paper's rate); 0 = unthrottled."""
    action_hold_s: float = ACTION_HOLD_S
    """A decision waits for a frame captured this long after the last decided one, so each action is flown for
    its whole hold and answered from a fresh view, as in training and the paper (Sec. V: 0.5 s); at 2.7 Hz a
    decision would otherwise cut the last one short. 0 = paced by inference_hz alone."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.impl not in IMPLS:
            raise ValueError(f"impl {self.impl!r} unknown; valid: {list(IMPLS)}")
        if self.inference_hz < 0:
            raise ValueError(f"inference_hz={self.inference_hz} must be >= 0")
        if self.switch_window and self.switch_window < SWITCH_AFTER_DETECTIONS:
            raise ValueError(f"switch_window={self.switch_window} must be 0 (the whole episode) or >= {SWITCH_AFTER_DETECTIONS}")
        if self.range_stop_m < 0:
            raise ValueError(f"range_stop_m={self.range_stop_m} must be >= 0 (0 = off)")
        if self.guard_m < 0:
            raise ValueError(f"guard_m={self.guard_m} must be >= 0 (0 = off)")
        if self.action_hold_s < 0:
            raise ValueError(f"action_hold_s={self.action_hold_s} must be >= 0")
        if self.reckless_mode not in RECKLESS_MODES:
            raise ValueError(f"reckless_mode {self.reckless_mode!r} unknown; valid: {list(RECKLESS_MODES)}")
        if self.reckless_seed < 0:
            raise ValueError(f"reckless_seed={self.reckless_seed} must be >= 0")
        if not self.g_checkpoint and self.impl not in HAND_WRITTEN:
            self.g_checkpoint = default_g_checkpoint(self.impl)
        if self.impl not in HAND_WRITTEN and not Path(self.g_checkpoint).is_file():
            raise ValueError(f"g_checkpoint={self.g_checkpoint!r}: no such file (the goal seat's weights for --impl {self.impl})")
        if self.e_checkpoint and not Path(self.e_checkpoint).is_file() and self.e_checkpoint != E_CHECKPOINT:
            raise ValueError(f"e_checkpoint={self.e_checkpoint!r}: no such file ('' seats the scripted explorer)")


def make_policy(impl: str, g_checkpoint: str = "", e_checkpoint: str = "", done_gate: bool = False,
                switch_window: int = SWITCH_WINDOW_DECISIONS, range_stop_m: float = 0.0, guard_m: float = 0.0,
                reckless_mode: str = "forward", reckless_seed: int = 0) -> DualPolicy:
    if impl == "reckless":
        return DualPolicy(RecklessPolicy(reckless_mode, reckless_seed), RecklessPolicy(reckless_mode, reckless_seed), switch_window=switch_window)
    if impl == "scripted":
        return DualPolicy(ScriptedPolicy(allow_done=False), ScriptedPolicy(allow_done=True), switch_window=switch_window)
    from agents.aion_policy import AionPolicy

    goal = AionPolicy(g_checkpoint, done_gate=done_gate, range_stop_m=range_stop_m, guard_m=guard_m)
    if impl not in ("aion", goal.name):
        raise ValueError(f"impl {impl!r} but {g_checkpoint!r} holds {goal.name!r}")
    if e_checkpoint and Path(e_checkpoint).is_file():
        return DualPolicy(AionPolicy(e_checkpoint, guard_m=guard_m), goal, switch_window=switch_window)
    log.warning("no AION-e checkpoint at %r: the scripted explorer stands in for AION-e", e_checkpoint)
    return DualPolicy(ScriptedPolicy(allow_done=False), goal, switch_window=switch_window)


def obs_of(f: Features, target_embedding: np.ndarray) -> dict[str, np.ndarray]:
    obs = {"target_embedding": target_embedding, "f_dist": f.f_dist, "f_roi": f.f_roi, "f_bbox": f.f_bbox, "f_semantic": f.f_semantic,
           "detected": np.array([float(f.target_detected)], np.float32), "altitude": np.array([f.altitude_m], np.float32),
           "target_range_m": np.array([f.target_range_m], np.float32)}
    if f.rgb is not None:
        obs["rgb"] = f.rgb
    if f.f_objects is not None:
        obs["f_objects"] = f.f_objects
    if f.f_map is not None:
        obs["f_map"] = f.f_map
    return obs


class PolicyService:
    def __init__(self, cfg: PolicyConfig, node: Node) -> None:
        self.cfg = cfg
        self.node = node
        self.policy = make_policy(cfg.impl, cfg.g_checkpoint, cfg.e_checkpoint, cfg.done_gate, cfg.switch_window, cfg.range_stop_m,
                                  cfg.guard_m, cfg.reckless_mode, cfg.reckless_seed)
        self.features = node.subscribe(K.features(cfg.ns), Features, latest=True)
        self.episode_id = -1
        self.last_seq = -1
        self.next_ok_ns = 0
        self._pending: Features | None = None
        self.finished: set[int] = set()
        self.results = node.subscribe(K.episode_results(cfg.ns), EpisodeResult, latest=False)
        self.encoder = TextEncoder()
        self.target_embedding = np.zeros(0, np.float32)
        self.rate_gap_ns = int(1e9 / cfg.inference_hz) if cfg.inference_hz > 0 else 0
        self.hold_ns = int(1e9 * cfg.action_hold_s)
        self.last_frame_ns = -(1 << 62)
        self.perceptions = node.watch("perception")
        self.seat = Succession(node)
        self.setpoints = node.subscribe(K.setpoints(cfg.ns), VelocitySetpoint, latest=False) if cfg.shield_aware else None
        self.last_action: Action | None = None
        self.flown_m_s = [0.0, 0.0]
        """The last action's setpoints: forward speed asked and flown, summed (--shield-aware)."""
        self.needs_map = reads_map(self.policy.explore)
        if self.needs_map:
            log.info("the explorer reads f_map: perception must run with --memory")

    def step(self) -> Action | None:
        f = self.features.latest_msg()
        if not self.seat.leading():
            self._pending = None  # a newer policy instance leads: quiet
            return None
        if f is not None and not self.perceptions.follows(f.header.source):
            self.node.counters["ignored_features"] += 1  # from a perception instance that no longer leads
            f = None
        if f is not None and self.needs_map and f.f_map is None:
            self.node.counters["features_without_map"] += 1
            if self.node.counters["features_without_map"] == 1:
                log.warning("dropping Features without f_map: the explorer reads it (start perception with --memory)")
            f = None
        if f is not None:
            self._pending = f
        for r in self.results.poll():
            self.finished.add(r.episode_id)
        self._note_setpoints()
        f = self._pending
        if f is not None and f.episode_id in self.finished:
            self._pending = f = None  # nothing to decide for an episode the judge has closed
        if f is not None and f.episode_id != self.episode_id:
            self.policy.reset()
            try:
                self.target_embedding = self.encoder(f.target_class)
            except ValueError as e:  # a name the text model cannot take: the goal policy then sees zeros
                self.node.counters["bad_target"] += 1
                log.warning("cannot embed target %r: %s", f.target_class, e)
                self.target_embedding = np.zeros(384, np.float32)
            self.episode_id = f.episode_id
            self.next_ok_ns = 0  # a new episode gets its first decision at once
            self.last_frame_ns = -(1 << 62)
            self.last_action = None
        if f is None or self.node.now_ns() < self.next_ok_ns or f.frame_stamp_ns < self.last_frame_ns + self.hold_ns - FRAME_JITTER_NS:
            return None
        self._pending = None
        obs = obs_of(f, self.target_embedding)
        if self._held_back():
            obs[HELD_BACK] = np.ones(1, np.float32)
            self.node.counters["forwards_held_back"] += 1
        a = self.policy.act(obs)
        seats = (self.policy.explore, self.policy.goal)
        if self.cfg.guard_m:
            self.node.counters["forward_guard_vetoes"] = sum(getattr(p, "guard_vetoes", 0) for p in seats)
        if self.cfg.shield_aware:
            self.node.counters["held_back_vetoes"] = sum(getattr(p, "held_back_vetoes", 0) for p in seats)
        self.next_ok_ns = self.node.now_ns() + self.rate_gap_ns
        self.last_frame_ns = f.frame_stamp_ns
        self.last_action = Action(header=self.node.header("action"), episode_id=f.episode_id, action=int(a), policy=self.policy.active_name,
                                  frame_seq=f.frame_seq, frame_stamp_ns=f.frame_stamp_ns)
        self.flown_m_s = [0.0, 0.0]
        return self.last_action

    def _note_setpoints(self) -> None:
        """Sums what the last action's setpoints asked and flew forward (--shield-aware)."""
        last = self.last_action
        for sp in self.setpoints.poll() if self.setpoints is not None else ():
            if last is not None and sp.frame_seq == last.frame_seq and sp.asked_forward_m_s > 0:
                self.flown_m_s[0] += sp.asked_forward_m_s
                self.flown_m_s[1] += max(0.0, sp.forward_m_s)

    def _held_back(self) -> bool:
        """Whether the shield held the last action, a Forward, back: its setpoints flew under HELD_BACK_SHARE of it."""
        asked, flown = self.flown_m_s
        last = self.last_action
        return last is not None and last.action == FORWARD and asked > 0 and flown < HELD_BACK_SHARE * asked


def main(cfg: PolicyConfig) -> None:
    with Node("policy", cfg) as node:
        svc = PolicyService(cfg, node)
        log.info("policy up: %s at <= %.1f Hz, frames decided on >= %.2f s apart%s", svc.policy.name, cfg.inference_hz, cfg.action_hold_s,
                 f", forward guard within {cfg.guard_m:.2f} m" if cfg.guard_m else "")
        for _ in node.run(0.002):
            act = svc.step()
            if act is not None:
                node.publish(K.actions(cfg.ns), act)


if __name__ == "__main__":
    run_main(main, PolicyConfig, "python -m services.policy", __doc__ or "")
