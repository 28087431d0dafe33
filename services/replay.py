"""Replay a recorded flight into perception and a policy, open loop: the regression test of a changed model.

    python -m services.replay runs/stack/2026-12-22T12-00-00Z.mcap --compare [--rate 2] [--policy-args "--impl mjo"]

The recording's camera frames, telemetry, odometry, geofences and episode results are published again on Zenoh with
their recorded timing (``--rate 2``: twice as fast), in a fresh namespace, to a perception and a policy this command
starts with the flags the recording names (or ``--perception-args`` / ``--policy-args``). ``--services none``
starts nothing: run your own against ``--ns``. With ``--compare`` it prints, per decision, the new policy's action
beside the recorded one and the agreement, and checks each new feature vector against the recorded one bit for bit
(the same perception must reproduce them exactly). Nothing flies: the new actions move no drone.

A lockstep recording (dual_eval's, ``--clock sim``) is replayed in lockstep: the services run on the recorded sim
clock, and each recorded tick's Clock goes out once the inputs it announced have, and the next only after every
service acked it, as the simulator does; so their rate limits and holds fall on the recorded frames.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from agents.cli import float_in
from agents.files import write_text
from aion_msgs import Action, Clock, ClockAck, Features, Message, RgbdFrame
from aion_msgs import keys as K

from .common import Node, ServiceConfig, free_port
from .recording import RecordingError, messages, metadata

log = logging.getLogger("aion.replay")
INPUTS = ("/sim/frame", "/sim/telemetry", "/flight/odometry", "/sim/geofence", "/sim/result")
"""What is published again: what perception, the policy and flight control read from the simulator and the vehicle."""
OUTPUTS = ("/policy/action", "/perception/features")
"""What is compared: what the services replayed into produce."""
SERVICES = ("perception", "policy")
FEATURE_FIELDS = ("f_dist", "f_roi", "f_bbox", "f_semantic", "target_detected", "detection_count", "altitude_m", "target_range_m",
                  "rgb", "f_objects", "f_map")
"""What perception computes from a frame (its header, stamps and sequence numbers are the new run's own)."""


@dataclass
class Comparison:
    """The new run's outputs against the recorded ones, joined by (episode, frame seq)."""

    recorded_actions: dict[tuple[int, int], Action] = field(default_factory=dict)
    recorded_features: dict[tuple[int, int], Features] = field(default_factory=dict)
    decisions: list[dict[str, Any]] = field(default_factory=list)
    features_same: int = 0
    features_differ: list[tuple[int, int, str]] = field(default_factory=list)
    features_unmatched: int = 0
    answered: set[tuple[int, int]] = field(default_factory=set)
    """The frames the new perception answered."""
    frames_skipped: int = 0
    """Frames not published again because the recorded perception never answered them (paced replay)."""

    def on_action(self, a: Action) -> None:
        old = self.recorded_actions.get((a.episode_id, a.frame_seq))
        self.decisions.append({"episode": a.episode_id, "frame_seq": a.frame_seq, "new": a.action_name,
                               "recorded": old.action_name if old else None, "agree": old is not None and old.action == a.action})

    def on_features(self, f: Features) -> None:
        self.answered.add((f.episode_id, f.frame_seq))
        old = self.recorded_features.get((f.episode_id, f.frame_seq))
        if old is None:
            self.features_unmatched += 1
            return
        differ = next((n for n in FEATURE_FIELDS if not same(getattr(f, n), getattr(old, n))), None)
        if differ is None:
            self.features_same += 1
        else:
            self.features_differ.append((f.episode_id, f.frame_seq, differ))

    def summary(self) -> dict[str, Any]:
        matched = [d for d in self.decisions if d["recorded"] is not None]
        agree = sum(d["agree"] for d in matched)
        return {"decisions": len(self.decisions), "matched": len(matched), "agree": agree,
                "agreement": agree / len(matched) if matched else float("nan"), "recorded_decisions": len(self.recorded_actions),
                "features_same": self.features_same, "features_differ": len(self.features_differ),
                "features_unmatched": self.features_unmatched, "frames_skipped": self.frames_skipped,
                "first_differences": self.features_differ[:5]}


def same(a: Any, b: Any) -> bool:
    """Equal, arrays bit for bit (dtype, shape and bytes; NaNs in the same places)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and a.tobytes() == b.tobytes())
    return bool(a == b)


def recorded_outputs(path: Path) -> Comparison:
    c = Comparison()
    for r in messages(path, set(OUTPUTS)):
        m = r.msg
        if isinstance(m, Action):
            c.recorded_actions.setdefault((m.episode_id, m.frame_seq), m)
        elif isinstance(m, Features):
            c.recorded_features.setdefault((m.episode_id, m.frame_seq), m)
    return c


CLOCK = "/sim/clock"


def service_argv(role: str, ns: str, endpoint: str, extra: list[str], clock: str = "wall") -> list[str]:
    return [sys.executable, "-m", f"services.{role}", "--ns", ns, "--instance", instance_of(role), "--clock", clock,
            "--connect", endpoint, *extra]


def instance_of(role: str) -> str:
    return f"{role}-replay"


def start_services(node: Node, endpoint: str, args_by_role: dict[str, list[str]], log_dir: Path, clock: str = "wall",
                   timeout_s: float = 90.0) -> list[subprocess.Popen]:
    """The services to replay into, started as processes (never forked from this one), live before the first frame."""
    log_dir.mkdir(parents=True, exist_ok=True)
    procs = []
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    for role, extra in args_by_role.items():
        out = open(log_dir / f"{role}-replay.log", "wb")  # noqa: SIM115 - owned by the process
        procs.append(subprocess.Popen(service_argv(role, node.cfg.ns, endpoint, extra, clock), stdout=out, stderr=subprocess.STDOUT,
                                      env=env, start_new_session=True))
    watches = {role: node.watch(role) for role in args_by_role}
    t_end = time.monotonic() + timeout_s
    while not all(w.poll() for w in watches.values()):
        if dead := [(r, p.returncode) for r, p in zip(args_by_role, procs, strict=True) if p.poll() is not None]:
            stop(procs)
            raise RuntimeError(f"service {dead[0][0]} exited with code {dead[0][1]} during start-up (log: {log_dir})")
        if time.monotonic() > t_end:
            stop(procs)
            raise TimeoutError(f"services {[r for r, w in watches.items() if not w.poll()]} not alive after {timeout_s:.0f} s (logs: {log_dir})")
        time.sleep(0.1)
    return procs


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


def _put(node: Node, key: str, msg: Message) -> None:
    """The recorded message as it was sent, with its own header, sequence and stamps; BLOCK, as frames go."""
    node.publisher(key, large=True).put(msg.to_bytes())


def listen(node: Node, comparison: Comparison) -> Callable[[], None]:
    """Subscribes to the new services' actions and features; the returned call feeds what arrived to ``comparison``."""
    actions = node.subscribe(K.actions(node.cfg.ns), Action, latest=False)
    features = node.subscribe(K.features(node.cfg.ns), Features, latest=False)

    def drain() -> None:
        for a in actions.poll():
            comparison.on_action(a)
        for f in features.poll():
            comparison.on_features(f)

    return drain


def replay(path: Path, node: Node, rate: float, comparison: Comparison, episodes: set[int] | None, paced: bool,
           answer_timeout_s: float = 10.0) -> int:
    """Publish the recorded inputs with their recorded spacing (divided by ``rate``); feed the new outputs to the
    comparison as they come. Paced: only the frames the recorded perception answered, each once the new perception
    answered the one before (its noise is one stream per episode: a frame skipped in one run and not in the other
    would shift every draw after it). Returns how many messages went out."""
    drain = listen(node, comparison)
    sent, t0, first, last_frame = 0, time.monotonic(), None, None
    for rec in messages(path, set(INPUTS)):
        if episodes is not None and getattr(rec.msg, "episode_id", None) not in (None, *episodes):
            continue
        frame = (rec.msg.episode_id, rec.msg.header.seq) if isinstance(rec.msg, RgbdFrame) else None
        if paced and frame is not None:
            if frame not in comparison.recorded_features:
                comparison.frames_skipped += 1
                continue
            t_end = time.monotonic() + answer_timeout_s
            while last_frame is not None and last_frame not in comparison.answered and time.monotonic() < t_end:
                drain()
                time.sleep(0.001)
        first = rec.log_ns if first is None else first
        due = t0 + (rec.log_ns - first) / 1e9 / rate
        while (wait := due - time.monotonic()) > 0:
            drain()
            time.sleep(min(wait, 0.005))
        _put(node, f"{node.cfg.ns}{rec.topic}", rec.msg)
        last_frame = frame or last_frame
        sent += 1
    t_end = time.monotonic() + 2.0  # the last frame's features and action
    while time.monotonic() < t_end:
        drain()
        time.sleep(0.01)
    return sent


class Lockstep:
    """The simulator's side of lockstep, from a recording: announces what went out, waits for every service's ack."""

    def __init__(self, node: Node, recorded_ns: str, procs: dict[str, subprocess.Popen], on_wait: Any,
                 ack_timeout_s: float = 60.0) -> None:
        self.node, self.recorded_ns, self.procs, self.on_wait, self.ack_timeout_s = node, recorded_ns, procs, on_wait, ack_timeout_s
        self.joined = set(procs)
        """Instances whose ack each tick waits for: those started here, and any other that acked once (as the sim joins them)."""
        self.acks = node.session.declare_subscriber(f"{node.cfg.ns}/clock_ack/**", zenoh.handlers.FifoChannel(4096))
        self.passed: dict[str, int] = {}
        """'<topic>|<source>' -> the highest seq of the recording read past (sent, or left out with its episode)."""
        self.published: dict[str, int] = {}
        """What the next Clock announces, keys in the replay's namespace: the inputs sent and what the services acked."""
        self.ticks = 0

    def on_input(self, topic: str, msg: Message, sent: bool) -> None:
        key = f"{topic}|{msg.header.source}"  # type: ignore[attr-defined]
        seq = msg.header.seq  # type: ignore[attr-defined]
        self.passed[key] = max(self.passed.get(key, -1), seq)
        if sent:
            self.published[f"{self.node.cfg.ns}{key}"] = seq

    def ready(self, clock: Clock) -> bool:
        """Whether every input ``clock`` announced has been read past (an input the recorder heard after its tick waits)."""
        for k, seq in clock.published.items():
            key = k.removeprefix(self.recorded_ns)
            if key.rpartition("|")[0] in INPUTS and self.passed.get(key, -1) < seq:
                return False
        return True

    def tick(self, clock: Clock) -> None:
        """Publish the recorded tick with what this replay announces; return once every joined service acked it."""
        msg = Clock(header=clock.header, tick=clock.tick, sim_time_ns=clock.sim_time_ns, published=dict(self.published))
        _put(self.node, K.clock(self.node.cfg.ns), msg)
        waiting, t_end = set(self.joined), time.monotonic() + self.ack_timeout_s
        while True:
            while (sample := self.acks.try_recv()) is not None:
                ack = self.node.decode(str(sample.key_expr), ClockAck, sample.payload.to_bytes())
                if ack is None:
                    continue
                self.joined.add(ack.header.source)
                self.published.update(ack.published)
                if ack.tick == clock.tick:
                    waiting.discard(ack.header.source)
            self.on_wait()
            if not waiting:
                break
            if dead := [n for n in waiting if n in self.procs and self.procs[n].poll() is not None]:
                raise RuntimeError(f"service {dead[0]} exited with code {self.procs[dead[0]].returncode} before acking tick {clock.tick}")
            if time.monotonic() > t_end:
                raise TimeoutError(f"no ack of tick {clock.tick} from {sorted(waiting)} in {self.ack_timeout_s:.0f} s")
            time.sleep(0.0002)
        self.ticks += 1


def replay_lockstep(path: Path, node: Node, comparison: Comparison, episodes: set[int] | None, recorded_ns: str,
                    procs: dict[str, subprocess.Popen]) -> tuple[int, int]:
    """Every recorded input, in file order, with the recorded ticks between them (Lockstep); returns the messages
    and the ticks sent."""
    drain = listen(node, comparison)
    step = Lockstep(node, recorded_ns, procs, drain)
    pending: list[Clock] = []
    sent = 0
    for rec in messages(path, {*INPUTS, CLOCK}):
        if isinstance(rec.msg, Clock):
            pending.append(rec.msg)
        else:
            keep = episodes is None or getattr(rec.msg, "episode_id", None) in (None, *episodes)
            if keep:
                _put(node, f"{node.cfg.ns}{rec.topic}", rec.msg)
                sent += 1
            step.on_input(rec.topic, rec.msg, keep)
        while pending and step.ready(pending[0]):
            step.tick(pending.pop(0))
    for clock in pending:  # the file ended before what they announced: the services go on without it, as they would live
        step.tick(clock)
    drain()
    return sent, step.ticks


def print_comparison(c: Comparison, max_rows: int) -> None:
    print(f"\n{'episode':>7} {'frame':>6}  {'recorded':9} {'new':9}")
    for d in c.decisions[:max_rows]:
        mark = "" if d["agree"] else ("  <- differs" if d["recorded"] else "  (no recorded decision on this frame)")
        print(f"{d['episode']:>7} {d['frame_seq']:>6}  {d['recorded'] or '-':9} {d['new']:9}{mark}")
    if len(c.decisions) > max_rows:
        print(f"  ... {len(c.decisions) - max_rows} more (all in the JSON)")
    s = c.summary()
    print(f"\nagreement {s['agree']} of {s['matched']} decisions on recorded frames ({100 * s['agreement']:.1f} %); "
          f"{s['decisions'] - s['matched']} on frames the recorded policy skipped; {s['recorded_decisions']} recorded")
    print(f"features: {s['features_same']} identical to the recording bit for bit, {s['features_differ']} differ"
          + (f" (first: episode {s['first_differences'][0][0]}, frame {s['first_differences'][0][1]}, {s['first_differences'][0][2]})"
             if s["first_differences"] else "") + f", {s['features_unmatched']} on frames not recorded"
          + (f"; {s['frames_skipped']} frames the recorded perception skipped were left out (paced)" if s["frames_skipped"] else ""))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.replay", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", type=Path, help="an MCAP recording (services.recorder, run_stack --record)")
    ap.add_argument("--rate", type=float_in(0.05, 20.0, "x"), default=1.0, help="speed against the recorded timing, wall-clock replay only "
                    "(default %(default)s)")
    ap.add_argument("--clock", choices=("auto", "wall", "sim"), default="auto", help="sim: lockstep on the recorded sim clock, as fast as the "
                    "services go; wall: the recorded timing; auto: as the recording was made (default %(default)s)")
    ap.add_argument("--compare", action="store_true", help="compare the new actions and features with the recorded ones")
    ap.add_argument("--paced", action=argparse.BooleanOptionalAction, default=True,
                    help="publish only the frames the recorded perception answered, each after the new perception answered the "
                         "one before (what makes features reproduce bit for bit); --no-paced: every frame on the recorded timing "
                         "(default %(default)s)")
    ap.add_argument("--services", default=",".join(SERVICES), help=f"services to start and replay into, comma-separated from {list(SERVICES)}, "
                    "or 'none' (default %(default)s)")
    ap.add_argument("--perception-args", default=None, help="perception's flags (default: the recording's)")
    ap.add_argument("--policy-args", default=None, help="the policy's flags, e.g. '--impl mjo' (default: the recording's)")
    ap.add_argument("--episodes", default="", help="comma-separated episode ids to replay (default: all)")
    ap.add_argument("--ns", default=f"replay{os.getpid()}", help="Zenoh namespace to publish in (default: a fresh one, so a live stack is untouched)")
    ap.add_argument("--zenoh-port", type=int, default=0, help="loopback TCP port the replay listens on for the services (default: a free one)")
    ap.add_argument("--out", type=Path, default=Path("runs/replay"), help="logs and compare.json (default %(default)s)")
    ap.add_argument("--rows", type=int, default=40, help="decisions printed (default %(default)s)")
    args = ap.parse_args(argv)
    if not args.file.is_file():
        ap.error(f"file {str(args.file)!r}: no such file")
    try:
        meta = metadata(args.file)
    except RecordingError as e:
        ap.error(str(e))
    roles = [] if args.services == "none" else [r for r in args.services.split(",") if r]
    if bad := [r for r in roles if r not in SERVICES]:
        ap.error(f"--services {bad} unknown; valid: {list(SERVICES)} or 'none'")
    try:
        episodes = {int(e) for e in args.episodes.split(",") if e} or None
    except ValueError:
        ap.error(f"--episodes {args.episodes!r} must be comma-separated integers")
    recorded = json.loads(meta.get("services", "{}"))
    given = {"perception": args.perception_args, "policy": args.policy_args}
    by_role = {r: shlex.split(given[r]) if given[r] is not None else list(recorded.get(r, [])) for r in roles}
    logging.basicConfig(level=logging.WARNING)
    port = args.zenoh_port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    comparison = recorded_outputs(args.file)
    clock = meta.get("clock", "wall") if args.clock == "auto" else args.clock
    pace = "in lockstep on the recorded sim clock" if clock == "sim" else f"at {args.rate:g}x"
    print(f"replaying {args.file} (recorded {meta.get('run_date', '?')} by {meta.get('run_command', '?')}, commit {meta.get('run_commit', '?')[:12]}) "
          f"{pace} into namespace {args.ns} on {endpoint}", flush=True)
    with Node("replay", ServiceConfig(instance="replay", ns=args.ns, connect="", listen=endpoint, log_level="WARNING")) as node:
        procs = start_services(node, endpoint, by_role, args.out / "logs", clock) if by_role else []
        try:
            print(f"  {', '.join(f'{r} {shlex.join(a)}' for r, a in by_role.items()) or 'no services started'}", flush=True)
            t0 = time.monotonic()
            if clock == "sim":
                sent, ticks = replay_lockstep(args.file, node, comparison, episodes, meta.get("ns", "aion"),
                                              {instance_of(r): p for r, p in zip(by_role, procs, strict=True)})
                print(f"  published {sent} recorded messages over {ticks} ticks in {time.monotonic() - t0:.1f} s", flush=True)
            else:
                sent = replay(args.file, node, args.rate, comparison, episodes, args.paced and "perception" in by_role)
                print(f"  published {sent} recorded messages in {time.monotonic() - t0:.1f} s", flush=True)
        finally:
            stop(procs)
    if args.compare:
        print_comparison(comparison, args.rows)
        write_text(args.out / "compare.json", json.dumps({"file": str(args.file), "recording": meta, "services": by_role, "clock": clock,
                                                           "rate": args.rate if clock == "wall" else None,
                                                           **comparison.summary(), "per_decision": comparison.decisions}, indent=1))
        print(f"  wrote {args.out / 'compare.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
