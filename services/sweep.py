"""Latency sweep: the same episodes at several injected latencies and inference rates.

    python -m services.sweep [--latencies-ms 0,100,200,400,800] [--inference-hz 2.7] [--episodes 20]

Each point starts a fresh four-service stack in lockstep on the sim clock
(faster than real time; the same seed and latency give the same episode)
with the delay injected on what the policy receives (features), and flies the
same seeded list of unseen-target episodes in the held-out houses. Writes
sweep.csv, sweep.json, per-point latency CSVs, and two plots: task metrics
against latency, and the end-to-end latency distribution per point. A service
that dies is named with the end of its log and the sweep exits 3 (or, with
``--restart on-failure``, it is started again and the point flies on).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from agents.cli import float_in, floats_in, int_in  # noqa: E402
from agents.files import save_figure, write_csv  # noqa: E402
from agents.paths import display_path  # noqa: E402
from aion_msgs import EpisodeCommand, EpisodeResult  # noqa: E402
from sim import catalog, houses  # noqa: E402
from sim.envs import load_scene  # noqa: E402
from sim.metrics import CR_DEFINITION, EpisodeRecord, summarize  # noqa: E402

from .monitor import LatencyMonitor  # noqa: E402
from .policy import AION_G_STACK, IMPLS, resolve_impl  # noqa: E402
from .stack import ServiceDied, Stack, StackSpec, add_stack_args, exit_died, spec_args  # noqa: E402


def episode_list(n: int, seed: int) -> list[tuple[str, str, int]]:
    """(house, unseen target, seed), cycling the held-out houses; fixed by ``seed``."""
    rng = np.random.default_rng(seed)
    unseen = catalog.split_classes("18/4", "unseen")
    out = []
    for i in range(n):
        house = houses.EVAL_HOUSES[i % len(houses.EVAL_HOUSES)]
        present = [t for t in unseen if t in load_scene(house).target_classes()]
        out.append((house, present[(i // len(houses.EVAL_HOUSES)) % len(present)], int(rng.integers(2**31))))
    return out


def record_of(r: EpisodeResult) -> EpisodeRecord:
    return EpisodeRecord(r.success, r.shortest_path_m, r.path_length_m, r.collisions, r.move_steps, r.fcr)


def fly_episodes(st: Stack, episodes: list[tuple[str, str, int]], max_steps: int, mon: LatencyMonitor, bar: tqdm, label: str) -> list[EpisodeResult]:
    """Fly (scene, target, seed) episodes through a running stack; the judge's results in order."""
    assert st.node is not None
    waiter = st.results()
    out: list[EpisodeResult] = []
    for scene, target, seed in episodes:
        ack = st.command(EpisodeCommand(header=st.node.header("c"), command="reset", scene_id=scene, target_class=target, seed=seed, max_steps=max_steps))
        out.append(waiter.wait(ack.episode_id, max_steps * 0.5 * 4 + 120, on_tick=st.watching(mon.poll)))
        bar.update()
        bar.set_postfix_str(f"{label} SR={summarize([record_of(r) for r in out])['sr']:.0f}%")
    mon.poll()
    return out


def run_point(delay_ms: float, jitter_ms: float, hz: float, episodes: list[tuple[str, str, int]], max_steps: int, out: Path, bar: tqdm,
              impl: str = "scripted", ports: dict | None = None, shield: str = "off") -> dict:
    spec = StackSpec(
        **(ports or {}),
        clock="sim",
        log_dir=out / "logs" / f"d{int(delay_ms)}_hz{hz:g}",
        extra={"policy": ["--impl", impl, "--inference-hz", str(hz), "--inject-delay-ms", str(delay_ms), "--inject-jitter-ms", str(jitter_ms),
                          "--inject-seed", "0"], "flight_control": ["--shield", shield]},
    )
    t0 = time.monotonic()
    with Stack(spec) as st:
        assert st.node is not None
        mon = LatencyMonitor(st.node)
        results = fly_episodes(st, episodes, max_steps, mon, bar, f"delay={delay_ms:g}ms hz={hz:g}")
        lat = mon.summary()
        mon.write(out, f"latency_d{int(delay_ms)}_hz{hz:g}")
        e2e = [v for _, v in mon.samples["frame_to_setpoint"]]
    s = summarize([record_of(r) for r in results])
    return {"delay_ms": delay_ms, "jitter_ms": jitter_ms, "inference_hz": hz, "episodes": len(results), "sr": s["sr"], "spl": s["spl"],
            "cr": s["cr"], "fcr": s.get("fcr", float("nan")), "sim_e2e_p50_ms": lat["frame_to_setpoint"]["p50"],
            "sim_e2e_p90_ms": lat["frame_to_setpoint"]["p90"], "sim_e2e_p99_ms": lat["frame_to_setpoint"]["p99"],
            "sim_e2e_max_ms": lat["frame_to_setpoint"]["max"], "wall_s": time.monotonic() - t0, "_e2e": e2e}
    # Lockstep: every stamp is sim time, so the latency columns are sim-clock figures (named sim_*), set by the
    # injected delay and the tick, frame and setpoint periods, not by how fast this machine ran.


def plot(rows: list[dict], out: Path, who: str) -> list[Path]:
    paths = []
    fig, ax = plt.subplots(figsize=(6, 4))
    for hz in sorted({r["inference_hz"] for r in rows}):
        rr = sorted((r for r in rows if r["inference_hz"] == hz), key=lambda r: r["delay_ms"])
        x = [r["delay_ms"] for r in rr]
        for key, style in (("sr", "o-"), ("spl", "s--"), ("cr", "^:")):
            ax.plot(x, [r[key] for r in rr], style, label=f"{key.upper()} @ {hz:g} Hz")
    ax.set_xlabel("injected latency on the policy's input (ms)")
    ax.set_ylabel("%")
    ax.set_title(f"Dual policy ({who}), held-out houses, unseen targets", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out / "sweep_metrics.png"))
    fig, ax = plt.subplots(figsize=(6, 4))
    data = [r["_e2e"] or [float("nan")] for r in rows]
    ax.boxplot(data, tick_labels=[f"{r['delay_ms']:g}ms\n{r['inference_hz']:g}Hz" for r in rows], showfliers=True)
    ax.set_ylabel("capture -> setpoint on the MAVLink wire (ms, sim time)")
    ax.set_title("End-to-end latency per sweep point")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out / "sweep_latency.png"))
    return paths


def _save(fig, path: Path) -> Path:  # noqa: ANN001
    fig.tight_layout()
    return save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--latencies-ms", type=floats_in(0.0, 60_000.0, "ms"), default="0,100,200,400,800", help="comma-separated injected delays (default %(default)s)")
    ap.add_argument("--jitter-ms", type=float_in(0.0, 60_000.0, "ms"), default=0.0, help="Gaussian jitter std added to each delay (default %(default)s)")
    ap.add_argument("--inference-hz", type=floats_in(0.01, 100.0, "Hz"), default="2.7",
                    help="comma-separated policy rate caps; above 2 Hz the 0.5 s action hold paces decisions (default %(default)s)")
    ap.add_argument("--episodes", type=int_in(1, 10_000), default=20, help="episodes per point (default %(default)s)")
    ap.add_argument("--max-steps", type=int_in(1, 10_000), default=80, help="actions per episode, each held 0.5 s (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the episode list (default %(default)s)")
    ap.add_argument("--impl", default="auto", choices=["auto", *IMPLS],
                    help=f"policy service --impl; auto = aion, which fails naming the file when {display_path(AION_G_STACK)} is missing (default %(default)s)")
    ap.add_argument("--shield", default="off", choices=["on", "off"],
                    help="flight control's shield (services.shield); off, the paper's setup, by default so points compare with it")
    ap.add_argument("--out", type=Path, default=Path("runs/sweep"), help="output folder (default %(default)s)")
    add_stack_args(ap)
    args = ap.parse_args(argv)
    ports = spec_args(ap, args)
    delays, rates = args.latencies_ms, args.inference_hz
    logging.basicConfig(level=logging.WARNING)
    args.out.mkdir(parents=True, exist_ok=True)
    episodes = episode_list(args.episodes, args.seed)
    try:
        impl = resolve_impl(args.impl)
    except ValueError as e:
        ap.error(str(e))
    who = "scripted pilot, no learning" if impl == "scripted" else f"AION-e + {'AION-g' if impl == 'aion' else impl}"
    print(f"sweep: policy {who}, shield {args.shield}; each point's stack on {StackSpec(**ports).describe()}")
    rows = []
    t0 = time.monotonic()
    try:
        with tqdm(total=len(delays) * len(rates) * len(episodes), desc="sweep", unit="ep") as bar:
            for hz in rates:
                for d in delays:
                    rows.append(run_point(d, args.jitter_ms, hz, episodes, args.max_steps, args.out, bar, impl, ports, args.shield))
    except ServiceDied as e:
        return exit_died(e)
    keys = [k for k in rows[0] if not k.startswith("_")]
    write_csv(args.out / "sweep.csv", [{k: r[k] for k in keys} for r in rows])
    (args.out / "sweep.json").write_text(json.dumps({"points": [{k: r[k] for k in keys} for r in rows], "cr_definition": CR_DEFINITION}, indent=2))
    pngs = plot(rows, args.out, who)
    print(f"\n{'delay ms':>9}{'Hz':>6}{'SR %':>7}{'SPL %':>7}{'CR %':>7}{'FCR %':>7}{'sim p50':>9}{'sim p99':>9}{'wall s':>8}   (latency: ms of sim time)")
    for r in rows:
        print(f"{r['delay_ms']:9g}{r['inference_hz']:6g}{r['sr']:7.1f}{r['spl']:7.1f}{r['cr']:7.1f}{r['fcr']:7.1f}{r['sim_e2e_p50_ms']:9.1f}"
              f"{r['sim_e2e_p99_ms']:9.1f}{r['wall_s']:8.0f}")
    print(f"{CR_DEFINITION}\nsweep took {time.monotonic() - t0:.0f} s; wrote {args.out / 'sweep.csv'}, {args.out / 'sweep.json'}, " + ", ".join(map(str, pngs)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
