"""Start the four services, fly a few dual-policy episodes, print the metrics, stop everything.

    python -m services.run_stack [--episodes 3] [--scene Beechwood] [--max-steps 150] [--map-explorer] [--guard]
                                 [--impl reckless [--reckless-mode random]] [--shield on|off]

Episodes run in a held-out house with unseen targets (18/4 split) in the
dynamic mode, through real Zenoh sessions between real processes and real
MAVLink on a loopback UDP socket. Each episode's result is appended to
<out>/episodes.jsonl the moment it ends, the summary to <out>/summary.json.
Ctrl-C, SIGTERM and SIGHUP stop every service and keep what was flown (exit
130); a service that dies or goes silent is reported by name with the end of
its log, and the run exits 3, unless ``--restart on-failure`` started it again
and the new instance went live (the episode flies on; its line names the restart).
Flight control's shield is on by default (``--shield off``: the paper's setup); the
summary counts its interventions by kind and the collisions.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from agents.aion_policy import GUARD_AHEAD_M
from agents.baselines import ARCHS, LABELS
from agents.cli import float_in, int_in
from agents.files import write_text
from agents.parallel import raise_interrupt
from agents.paths import display_path
from agents.provenance import checkpoints_id, command_line, git_commit
from agents.scripted import RECKLESS_MODES
from sim import catalog, houses
from sim.envs import load_scene
from sim.metrics import CR_DEFINITION, FCR_DEFINITION, SPL_DEFINITION, EpisodeRecord, summarize

from .episode_report import write_reports
from .monitor import LatencyMonitor, veto_shares
from .policy import (
    AION_G_STACK,
    E_CHECKPOINT,
    E_MAP_CHECKPOINT,
    HAND_WRITTEN,
    default_g_checkpoint,
    resolve_impl,
)
from .shield import KINDS
from .stack import ServiceDied, Stack, StackSpec, add_stack_args, spec_args
from .topology import link_lines

ZENOH_PORT, MAVLINK_PORT = 17447, 14640
"""Defaults beside, never on, zenohd's 7447 and PX4 SITL's 14540, so a real router or SITL on the same machine keeps its ports."""


def episode_list(scene: str, n: int, seed: int) -> list[tuple[str, int]]:
    """(target, seed) pairs: unseen targets present in the scene, round robin, seeded."""
    present = set(load_scene(scene).target_classes())
    unseen = [t for t in catalog.split_classes("18/4", "unseen") if t in present]
    if not unseen:
        raise ValueError(f"scene {scene!r} holds no unseen target of the 18/4 split")
    rng = np.random.default_rng(seed)
    return [(unseen[i % len(unseen)], int(rng.integers(2**31))) for i in range(n)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.run_stack", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int_in(1, 10_000), default=3, help="episodes to fly (default %(default)s)")
    ap.add_argument("--scene", default="Beechwood", help=f"scene id (default %(default)s; held-out: {', '.join(houses.EVAL_HOUSES)})")
    ap.add_argument("--max-steps", type=int_in(1, 10_000), default=150, help="actions per episode, each held 0.5 s (default %(default)s, Table 5's)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the episode list (default %(default)s)")
    ap.add_argument("--inference-hz", type=float_in(0.0, 100.0, "Hz"), default=2.7, help="policy rate cap; decisions are also at least one 0.5 s action hold apart (default %(default)s)")
    ap.add_argument("--flight-backend", default="pymavlink", choices=["pymavlink", "mavsdk"], help="MAVLink library of flight control")
    ap.add_argument("--impl", default="auto", choices=["auto", "aion", "scripted", *ARCHS, "reckless"],
                    help="policies: aion (shipped checkpoints), scripted, a baseline (checkpoints/<name>.pt reaches the goal after AION-e), "
                         "reckless (never looks: always Forward, or random with --reckless-mode random; to test the shield), "
                         f"or auto = aion, which fails naming the file when {display_path(AION_G_STACK)} is missing (default %(default)s)")
    ap.add_argument("--map-explorer", action="store_true",
                    help=f"seat the explorer that reads f_map ({display_path(E_MAP_CHECKPOINT)}, not in the paper); perception builds the map "
                         "from flight control's odometry (perception --memory); with --impl aion or a baseline")
    ap.add_argument("--guard", action="store_true",
                    help=f"forward guard on both trained seats: Forward masked while f_dist shows a return in the body's corridor "
                         f"within {GUARD_AHEAD_M:.2f} m, a Forward's stopping distance (policy --guard-m; not in the paper)")
    ap.add_argument("--reckless-mode", default="forward", choices=list(RECKLESS_MODES), help="with --impl reckless: always Forward, or "
                    "seeded random moves and turns (default %(default)s)")
    ap.add_argument("--shield", default="on", choices=["on", "off"],
                    help="flight control's shield (services.shield): setpoints limited so the drone can stop short of what the depth "
                         "camera saw and stays in the scene's geofence; off = the paper's setup (default %(default)s)")
    ap.add_argument("--perception", default="sim", choices=["sim", "learned"],
                    help="perception backend: sim (the simulator's instance masks with a detector-noise model) or learned (the "
                         "detector of checkpoints/perception/ on pixels alone; the sim then sends frames without ground truth, "
                         "and the run fails if any reached perception) (default %(default)s)")
    ap.add_argument("--out", type=Path, default=Path("runs/stack"), help="logs, latency JSON/CSV and results (default %(default)s)")
    ap.add_argument("--ns", default="aion", help="Zenoh key namespace (default %(default)s)")
    add_stack_args(ap, ZENOH_PORT, MAVLINK_PORT)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    try:
        episodes = episode_list(args.scene, args.episodes, args.seed)
    except ValueError as e:
        ap.error(str(e))
    try:
        impl = resolve_impl(args.impl)
    except ValueError as e:
        ap.error(str(e))
    if (args.map_explorer or args.guard) and impl in HAND_WRITTEN:
        ap.error("--map-explorer and --guard act on trained seats: use them with --impl aion or a baseline")
    explorer = ["--e-checkpoint", E_MAP_CHECKPOINT] if args.map_explorer else []
    explorer += ["--guard-m", str(GUARD_AHEAD_M)] if args.guard else []
    spec = StackSpec(
        ns=args.ns,
        **spec_args(ap, args),
        extra={"policy": ["--inference-hz", str(args.inference_hz), "--impl", impl, *explorer, "--reckless-mode", args.reckless_mode, "--reckless-seed", str(args.seed)],
               "flight_control": ["--backend", args.flight_backend, "--shield", args.shield],
               "perception": [*(["--memory"] if args.map_explorer else []), "--backend", args.perception],
               **({"sim": ["--no-ground-truth"]} if args.perception == "learned" else {})},
        log_dir=args.out / "logs",
        record_meta={"run_command": command_line(), "run_commit": git_commit(), "scene": args.scene,  # the recorder's names this run
                     "episodes": json.dumps(episodes), "checkpoints": checkpoints_id(
            *((E_MAP_CHECKPOINT if args.map_explorer else E_CHECKPOINT, default_g_checkpoint(impl)) if impl not in HAND_WRITTEN else ()))},
    )
    if spec.attach is not None:
        print(f"attaching to the services already running on {spec.describe()}: they fly with the flags services.deploy gave "
              "them (--impl, --shield and --perception here only name them in the report) ...", flush=True)
    else:
        print(f"starting sim, perception, policy, flight_control on {spec.describe()} (logs in {spec.log_dir}) ...", flush=True)
    if spec.foxglove_port is not None:
        print(f"live view: open Foxglove, Open connection -> Foxglove WebSocket, ws://127.0.0.1:{spec.foxglove_port}", flush=True)
    if spec.topology is None:
        print(f"to swap a service while it flies, in another terminal: make swap SERVICE=policy|perception|flight_control NS={spec.ns} "
              f"ZENOH={spec.endpoint} MAVLINK={spec.mavlink_swap_port}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    journal = args.out / "episodes.jsonl"
    journal.write_text("")  # this run's episodes, one line each the moment it ends
    rows: list[dict] = []
    lat: dict = {}
    rate, ending, died = 0.0, "done", None
    restarts: list[dict] = []
    vehicle: dict[str, int] = {}
    perception_counters: dict[str, int] = {}
    links: dict[str, dict] = {}
    sessions: dict[str, dict[str, int]] = {}
    written: list[Path] = []
    t0 = time.monotonic()
    previous = {sig: signal.signal(sig, raise_interrupt) for sig in (signal.SIGTERM, signal.SIGHUP)}  # stop as Ctrl-C does
    try:
        with Stack(spec) as stack:
            assert stack.node is not None
            mon = LatencyMonitor(stack.node)
            pids = ", ".join(f"{n} (pid {p.pid})" for n, p in stack.procs.items())
            print(f"stack up in {time.monotonic() - t0:.1f} s: {pids}; flying {len(episodes)} episode(s) in {args.scene}", flush=True)
            try:
                ep_time = fly(stack, mon, episodes, args, rows, journal)
            except KeyboardInterrupt:
                ending, ep_time = "interrupted", 0.0
            except ServiceDied as e:
                ending, died, ep_time = "service died", e, 0.0
                print(f"\n{e} during an episode, at {e.when}; the last lines of its log:\n{e.log_tail}", flush=True)
            restarts = stack.restarts
            settle_until = time.monotonic() + 1.2  # flight control's next 1 Hz Health carries the last episode's interventions
            while time.monotonic() < settle_until:
                mon.poll()
                time.sleep(0.05)
            lat = mon.summary()
            sim_counters = stack.counters()
            vehicle = {k.removeprefix("vehicle_"): v for k, v in sim_counters.items() if k.startswith("vehicle_")}
            lat.setdefault("shield", {}).update({k.removeprefix("shield_"): v for k, v in sim_counters.items() if k.startswith("shield_")})
            perception_counters = stack.counters("perception")
            links = spec.hosts.link_counts() if spec.hosts is not None else {}
            sessions = {n: z for n in stack.procs if (z := {k: v for k, v in stack.counters(n).items() if k.startswith("zenoh_")})}
            rate = mon.actions / ep_time if ep_time > 0 else 0.0
            written += mon.write(args.out)
    except KeyboardInterrupt:  # during start-up or shut-down
        ending = "interrupted"
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    report(rows, lat, rate, impl, args, ending)
    for line in link_lines(links):
        print(f"  {line}")
    if sessions:
        print("  Zenoh sessions lost, reopened and refused (Health): " + "; ".join(f"{n} {z}" for n, z in sessions.items()))
    leaked = ground_truth_leak(args.perception, perception_counters)
    for r in restarts:
        print(f"  {r['why']}: restarted as {r['as']}, which went live (--restart on-failure)")
    write_text(args.out / "episodes.json", json.dumps({"summary": summarize([_record(r) for r in rows]), "episodes": rows, "latency": lat,
                                                        "inference_hz": rate, "ending": ending}, indent=2))
    write_text(args.out / "summary.json", json.dumps({"episodes": len(rows), "asked": len(episodes), "ending": ending,
                                                       **({"died": died.name, "exit_code": died.returncode, "why": str(died), "at": died.when} if died else {}),
                                                       "restarts": [{k: r[k] for k in ("service", "why", "as")} for r in restarts],
                                                       "shield": args.shield, "interventions": {k: int(v) for k, v in lat.get("shield", {}).items()},
                                                       "vehicle": vehicle, "perception": args.perception,
                                                       "perception_counters": perception_counters, "links": links, "sessions": sessions,
                                                       **summarize([_record(r) for r in rows])}, indent=2))
    print("  wrote " + ", ".join(map(str, [journal, args.out / "summary.json", args.out / "episodes.json", *written])))
    if spec.record and spec.record_path.is_file():
        print(f"  recorded {spec.record_path} ({spec.record_path.stat().st_size / 2**20:.1f} MiB): open it in Foxglove, or "
              f"python -m services.replay {spec.record_path} --compare")
        if reports := write_reports(spec.record_path):
            print(f"  episode reports: {reports[0].parent}/ ({', '.join(p.name for p in reports)})")
    if ending == "interrupted":
        print(f"interrupted after {len(rows)} of {len(episodes)} episode(s): every service stopped, the episodes flown are kept")
        return 130
    return 3 if died else 4 if leaked else 0


def ground_truth_leak(backend: str, counters: dict[str, int]) -> bool:
    """With learned perception, whether any frame that reached perception carried ground truth (it must not)."""
    if backend != "learned":
        return False
    n = counters.get("frames_with_ground_truth", 0)
    print(f"  perception learned: {n} frame(s) with ground truth reached it" + ("" if n == 0 else " -- it must be none: FAILED"))
    return n > 0


def _record(r: dict) -> EpisodeRecord:
    return EpisodeRecord(r["success"], r["shortest_m"], r["path_m"], r["collisions"], r["move_steps"], r["fcr"])


def fly(stack: Stack, mon: LatencyMonitor, episodes: list[tuple[str, int]], args: argparse.Namespace, rows: list[dict],
        journal: Path) -> float:
    """Fly the episodes, appending each result to ``rows`` and to the journal as it ends; seconds spent in episodes.
    A service that dies raises ServiceDied at once (the episode's line names it)."""
    waiter = stack.results()
    ep_time = 0.0
    bar = tqdm(episodes, desc="episodes", unit="ep")
    for target, seed in bar:
        bar.set_postfix_str(f"target={target}")
        t_ep = time.monotonic()
        before = len(stack.restarts)
        ack = stack.command(_reset(stack, args.scene, target, seed, args.max_steps))
        try:
            res = waiter.wait(ack.episode_id, args.max_steps * 0.5 * 3 + 60, on_tick=stack.watching(mon.poll))
        except ServiceDied as e:
            _journal(journal, {"target": target, "seed": seed, "success": False, "reason": str(e)})
            raise
        ep_time += time.monotonic() - t_ep
        row = {"target": target, "seed": seed, "success": res.success, "steps": res.steps, "path_m": res.path_length_m,
               "shortest_m": res.shortest_path_m, "collisions": res.collisions, "move_steps": res.move_steps, "fcr": res.fcr, "reason": res.reason}
        if restarted := [f"{r['why']}; restarted as {r['as']}" for r in stack.restarts[before:]]:
            row["restarts"] = restarted
        rows.append(row)
        _journal(journal, row)
        tqdm.write(f"  {target:12s} success={res.success!s:5s} steps={res.steps:3d} path={res.path_length_m:5.2f} m "
                   f"collisions={res.collisions} fcr={100 * (res.fcr or 0):4.1f} % ({res.reason})")
    return ep_time


def _journal(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def report(rows: list[dict], lat: dict, rate: float, impl: str, args: argparse.Namespace, ending: str) -> None:
    s = summarize([_record(r) for r in rows])
    goal = f"{'AION-g' if impl == 'aion' else LABELS.get(impl, impl)} from {display_path(default_g_checkpoint(impl))}"
    seat = f"AION-e with f_map from {display_path(E_MAP_CHECKPOINT)}" if args.map_explorer else "AION-e from checkpoints/aion-e.pt, else the scripted explorer"
    who = {"scripted": "scripted pilot (no learned policy)", "reckless": f"reckless pilot ({args.reckless_mode}; never looks)"}.get(
        impl, f"{goal} ({seat}){', forward guard' if args.guard else ''}")
    flown = f"{len(rows)} episodes" + ("" if ending == "done" else f" ({ending})")
    print(f"\n{flown} in {args.scene} (held-out), unseen targets, dual policy: {who}")
    print(f"  SR {s['sr']:.1f} %  SPL {s['spl']:.1f} %  CR {s['cr']:.1f} %  FCR {s.get('fcr', float('nan')):.1f} %")
    print(f"  collisions {sum(r['collisions'] for r in rows)} in {len(rows)} episode(s); {shield_line(args.shield, lat.get('shield', {}))}")
    print(f"  decision rate {rate:.2f} Hz (cap {args.inference_hz} Hz, and one decision per 0.5 s action hold)")
    for hop in ("frame_to_features", "frame_to_action", "frame_to_setpoint"):
        if hop in lat:
            h = lat[hop]
            print(f"  latency {hop:18s} p50 {h['p50']:7.1f}  p90 {h['p90']:7.1f}  p99 {h['p99']:7.1f}  max {h['max']:7.1f} ms  (n={h['n']})")
    print(f"  {CR_DEFINITION}\n  {SPL_DEFINITION}\n  {FCR_DEFINITION}")


def shield_line(mode: str, counts: dict[str, float]) -> str:
    """The shield's interventions as one line (services.shield.KINDS, counted once per kind per action)."""
    if mode == "off":
        return "shield off (the paper's setup)"
    kinds = ", ".join(f"{k.replace('_', ' ')} {int(counts.get(k, 0))}" for k in KINDS)
    judged = f"; {veto_shares(counts)}" if counts.get("vetoes") else ""
    return f"shield on: interventions {kinds}; {int(counts.get('setpoints_limited', 0))} setpoints limited{judged}"


def _reset(stack: Stack, scene: str, target: str, seed: int, max_steps: int):  # noqa: ANN202
    from aion_msgs import EpisodeCommand

    assert stack.node is not None
    return EpisodeCommand(header=stack.node.header("cmd"), command="reset", scene_id=scene, target_class=target, seed=seed, max_steps=max_steps)


if __name__ == "__main__":
    sys.exit(main())
