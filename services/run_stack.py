"""Start the four services, fly a few dual-policy episodes, print the metrics, stop everything.

    python -m services.run_stack [--episodes 3] [--scene Beechwood] [--max-steps 80] [--map-explorer] [--guard]

Episodes run in a held-out house with unseen targets (18/4 split) in the
dynamic mode, through real Zenoh sessions between real processes and real
MAVLink on a loopback UDP socket.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from agents.aion_policy import GUARD_AHEAD_M
from agents.baselines import ARCHS, LABELS
from agents.cli import float_in, int_in
from agents.files import write_text
from agents.paths import display_path
from sim import catalog, houses
from sim.envs import load_scene
from sim.metrics import CR_DEFINITION, FCR_DEFINITION, SPL_DEFINITION, EpisodeRecord, summarize

from .common import free_port
from .monitor import LatencyMonitor
from .policy import AION_G_STACK, E_MAP_CHECKPOINT, default_g_checkpoint, resolve_impl
from .stack import Stack, StackSpec

DEFAULT_ZENOH_PORT = 7447


def _port_free(port: int) -> bool:
    import socket

    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a port in TIME_WAIT is free to listen on
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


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
    ap.add_argument("--impl", default="auto", choices=["auto", "aion", "scripted", *ARCHS],
                    help="policies: aion (shipped checkpoints), scripted, a baseline (checkpoints/<name>.pt reaches the goal after AION-e), "
                         f"or auto = aion, which fails naming the file when {display_path(AION_G_STACK)} is missing (default %(default)s)")
    ap.add_argument("--map-explorer", action="store_true",
                    help=f"seat the explorer that reads f_map ({display_path(E_MAP_CHECKPOINT)}, not in the paper); perception builds the map "
                         "from flight control's odometry (perception --memory); with --impl aion or a baseline")
    ap.add_argument("--guard", action="store_true",
                    help=f"forward guard on both trained seats: Forward masked while f_dist shows a return in the body's corridor "
                         f"within {GUARD_AHEAD_M:.2f} m, a Forward's stopping distance (policy --guard-m; not in the paper)")
    ap.add_argument("--out", type=Path, default=Path("runs/stack"), help="logs, latency JSON/CSV and results (default %(default)s)")
    ap.add_argument("--ns", default="aion", help="Zenoh key namespace (default %(default)s)")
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
    if (args.map_explorer or args.guard) and impl == "scripted":
        ap.error("--map-explorer and --guard act on trained seats: use them with --impl aion or a baseline")
    explorer = ["--e-checkpoint", E_MAP_CHECKPOINT] if args.map_explorer else []
    explorer += ["--guard-m", str(GUARD_AHEAD_M)] if args.guard else []
    spec = StackSpec(
        ns=args.ns,
        zenoh_port=DEFAULT_ZENOH_PORT if _port_free(DEFAULT_ZENOH_PORT) else free_port(),
        extra={"policy": ["--inference-hz", str(args.inference_hz), "--impl", impl, *explorer], "flight_control": ["--backend", args.flight_backend],
               "perception": ["--memory"] if args.map_explorer else []},
        log_dir=args.out / "logs",
    )
    print(f"starting sim, perception, policy, flight_control (logs in {spec.log_dir}) ...", flush=True)
    print(f"to swap the policy while it flies, in another terminal: make swap NS={spec.ns} ZENOH={spec.endpoint}", flush=True)
    records, rows = [], []
    t0 = time.monotonic()
    with Stack(spec) as stack:
        assert stack.node is not None
        mon = LatencyMonitor(stack.node)
        waiter = stack.results()
        print(f"stack up in {time.monotonic() - t0:.1f} s; flying {len(episodes)} episode(s) in {args.scene}", flush=True)
        bar = tqdm(episodes, desc="episodes", unit="ep")
        ep_time = 0.0
        for target, seed in bar:
            bar.set_postfix_str(f"target={target}")
            t_ep = time.monotonic()
            ack = stack.command(_reset(stack, args.scene, target, seed, args.max_steps))
            res = waiter.wait(ack.episode_id, args.max_steps * 0.5 * 3 + 60, on_tick=mon.poll)
            ep_time += time.monotonic() - t_ep
            rec = EpisodeRecord(res.success, res.shortest_path_m, res.path_length_m, res.collisions, res.move_steps, res.fcr)
            records.append(rec)
            rows.append({"target": target, "seed": seed, "success": res.success, "steps": res.steps, "path_m": res.path_length_m,
                         "shortest_m": res.shortest_path_m, "collisions": res.collisions, "move_steps": res.move_steps, "fcr": res.fcr, "reason": res.reason})
            tqdm.write(f"  {target:12s} success={res.success!s:5s} steps={res.steps:3d} path={res.path_length_m:5.2f} m "
                       f"collisions={res.collisions} fcr={100 * (res.fcr or 0):4.1f} % ({res.reason})")
        mon.poll()
        lat = mon.summary()
        rate = mon.actions / ep_time if ep_time > 0 else 0.0
        js, cs = mon.write(args.out)
    s = summarize(records)
    goal = f"{'AION-g' if impl == 'aion' else LABELS.get(impl, impl)} from {display_path(default_g_checkpoint(impl))}"
    seat = f"AION-e with f_map from {display_path(E_MAP_CHECKPOINT)}" if args.map_explorer else "AION-e from checkpoints/aion-e.pt, else the scripted explorer"
    who = "scripted pilot (no learned policy)" if impl == "scripted" else f"{goal} ({seat}){', forward guard' if args.guard else ''}"
    print(f"\n{len(records)} episodes in {args.scene} (held-out), unseen targets, dual policy: {who}")
    print(f"  SR {s['sr']:.1f} %  SPL {s['spl']:.1f} %  CR {s['cr']:.1f} %  FCR {s.get('fcr', float('nan')):.1f} %")
    print(f"  decision rate {rate:.2f} Hz (cap {args.inference_hz} Hz, and one decision per 0.5 s action hold)")
    for hop in ("frame_to_features", "frame_to_action", "frame_to_setpoint"):
        h = lat[hop]
        print(f"  latency {hop:18s} p50 {h['p50']:7.1f}  p90 {h['p90']:7.1f}  p99 {h['p99']:7.1f}  max {h['max']:7.1f} ms  (n={h['n']})")
    print(f"  {CR_DEFINITION}\n  {SPL_DEFINITION}\n  {FCR_DEFINITION}")
    write_text(args.out / "episodes.json", json.dumps({"summary": s, "episodes": rows, "latency": lat, "inference_hz": rate}, indent=2))
    print(f"  wrote {js}, {cs}, {args.out / 'episodes.json'}")
    return 0


def _reset(stack: Stack, scene: str, target: str, seed: int, max_steps: int):  # noqa: ANN202
    from aion_msgs import EpisodeCommand

    assert stack.node is not None
    return EpisodeCommand(header=stack.node.header("cmd"), command="reset", scene_id=scene, target_class=target, seed=seed, max_steps=max_steps)


if __name__ == "__main__":
    sys.exit(main())
