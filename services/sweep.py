"""Latency sweep: the same episodes at several injected latencies and inference rates, or over a network link.

    python -m services.sweep [--latencies-ms 0,100,200,400,800] [--inference-hz 2.7] [--episodes 20]
    python -m services.sweep --topology topologies/three-hosts.toml --link-delay-ms 0,25,50,100,200 [--link-loss-pct 0,5]

Each point starts a fresh four-service stack in lockstep on the sim clock
(faster than real time; the same seed and latency give the same episode)
with the delay injected on what the policy receives (features), and flies the
same seeded list of unseen-target episodes in the held-out houses. With
``--link-delay-ms``/``--link-loss-pct`` each point instead flies the topology
with those conditions on one host's link (services.wire), on the wall clock,
since a network delays in wall time and lockstep would wait it out. Writes
sweep.csv, sweep.json, per-point latency CSVs, and two plots: task metrics
against latency, and the end-to-end latency distribution per point. A service
that dies is named with the end of its log and the sweep exits 3 (or, with
``--restart on-failure``, it is started again and the point flies on).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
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
from .topology import Host, Topology  # noqa: E402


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


@dataclass(frozen=True)
class Point:
    """One sweep point: a latency injected on the policy's input (lockstep, sim clock) or a topology host's link
    conditions (wall clock: a network delays in wall time, which lockstep would wait out)."""

    hz: float
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    link_host: str = ""
    link_delay_ms: float = 0.0
    link_loss_pct: float = 0.0

    @property
    def clock(self) -> str:
        return "wall" if self.link_host else "sim"

    @property
    def tag(self) -> str:
        if self.link_host:
            return f"link{self.link_delay_ms:g}ms_loss{self.link_loss_pct:g}_hz{self.hz:g}"
        return f"d{int(self.delay_ms)}_hz{self.hz:g}"

    def label(self) -> str:
        if self.link_host:
            return f"{self.link_host} link {self.link_delay_ms:g}ms loss {self.link_loss_pct:g}% hz={self.hz:g}"
        return f"delay={self.delay_ms:g}ms hz={self.hz:g}"


def with_link(t: Topology, host: str, delay_ms: float, loss_pct: float) -> Topology:
    """The topology with ``host``'s link delay and loss set (its other conditions kept; zeros dropped, as a file's)."""
    def relinked(h: Host) -> Host:
        link = {**dict(h.link), "delay_ms": delay_ms, "loss_pct": loss_pct}
        return dataclasses.replace(h, link=tuple((k, float(v)) for k, v in link.items() if v))
    return dataclasses.replace(t, hosts=tuple(relinked(h) if h.name == host else h for h in t.hosts))


def run_point(pt: Point, episodes: list[tuple[str, str, int]], max_steps: int, out: Path, bar: tqdm,
              impl: str = "scripted", ports: dict | None = None, shield: str = "off") -> dict:
    ports = dict(ports or {})
    if pt.link_host:
        ports["topology"] = with_link(ports["topology"], pt.link_host, pt.link_delay_ms, pt.link_loss_pct)
    spec = StackSpec(
        **ports,
        clock=pt.clock,
        log_dir=out / "logs" / pt.tag,
        extra={"policy": ["--impl", impl, "--inference-hz", str(pt.hz), "--inject-delay-ms", str(pt.delay_ms), "--inject-jitter-ms",
                          str(pt.jitter_ms), "--inject-seed", "0"], "flight_control": ["--shield", shield]},
    )
    t0 = time.monotonic()
    with Stack(spec) as st:
        assert st.node is not None
        mon = LatencyMonitor(st.node)
        results = fly_episodes(st, episodes, max_steps, mon, bar, pt.label())
        lat = mon.summary()
        mon.write(out, f"latency_{pt.tag}")
        e2e = [v for _, v in mon.samples["frame_to_setpoint"]]
        links = spec.hosts.link_counts() if spec.hosts is not None else {}
    s = summarize([record_of(r) for r in results])
    # In lockstep every stamp is sim time: the latency columns are then sim-clock figures (sim_*), set by the injected
    # delay and the tick, frame and setpoint periods, not by how fast this machine ran; over a link, wall-clock ones.
    c = pt.clock
    row = {"delay_ms": pt.delay_ms, "jitter_ms": pt.jitter_ms, "link_host": pt.link_host, "link_delay_ms": pt.link_delay_ms,
           "link_loss_pct": pt.link_loss_pct, "inference_hz": pt.hz, "episodes": len(results), "sr": s["sr"], "spl": s["spl"], "cr": s["cr"],
           "fcr": s.get("fcr", float("nan")), **{f"{c}_e2e_{q}_ms": lat["frame_to_setpoint"][q] for q in ("p50", "p90", "p99", "max")},
           "wall_s": time.monotonic() - t0, "_e2e": e2e}
    if pt.link_host and (w := links.get(pt.link_host, {})).get("in"):
        row["link_dropped_frames"] = w["in"]["dropped"] + w["out"]["dropped"]
        row["tcp_retrans_segs"] = sum(v["tcp_retrans_segs"] or 0 for v in links.values())
    return row


def sr_resolution(rows: list[dict]) -> tuple[float, int]:
    """Two standard errors of an SR difference between two points of this many episodes (points), and the episodes
    per point at which a 10-point difference reaches two standard errors, both at the first point's SR."""
    n = rows[0]["episodes"]
    p = min(max(rows[0]["sr"] / 100.0, 0.05), 0.95)
    return 200.0 * math.sqrt(2 * p * (1 - p) / n), math.ceil(800 * p * (1 - p))


def plot(rows: list[dict], out: Path, who: str) -> list[Path]:
    paths = []
    link = bool(rows[0]["link_host"])
    x_key, group, unit = ("link_delay_ms", "link_loss_pct", "% loss") if link else ("delay_ms", "inference_hz", "Hz")
    fig, ax = plt.subplots(figsize=(6, 4))
    for g in sorted({r[group] for r in rows}):
        rr = sorted((r for r in rows if r[group] == g), key=lambda r: r[x_key])
        x = [r[x_key] for r in rr]
        for key, style in (("sr", "o-"), ("spl", "s--"), ("cr", "^:")):
            ax.plot(x, [r[key] for r in rr], style, label=f"{key.upper()} @ {g:g} {unit}")
    ax.set_xlabel(f"one-way delay on {rows[0]['link_host']}'s link (ms, wall clock)" if link else "injected latency on the policy's input (ms)")
    ax.set_ylabel("%")
    ax.set_title(f"Dual policy ({who}), held-out houses, unseen targets", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out / "sweep_metrics.png"))
    fig, ax = plt.subplots(figsize=(6, 4))
    data = [r["_e2e"] or [float("nan")] for r in rows]
    ax.boxplot(data, tick_labels=[f"{r[x_key]:g}ms\n{r[group]:g}{'%' if link else 'Hz'}" for r in rows], showfliers=True)
    ax.set_ylabel(f"capture -> setpoint on the MAVLink wire (ms, {'wall' if link else 'sim'} time)")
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
    ap.add_argument("--link-delay-ms", type=floats_in(0.0, 5000.0, "ms"), default=None,
                    help="with --topology: sweep these one-way delays on --link-host's link instead of injected latencies, on the "
                         "wall clock (a network delays in wall time); e.g. 0,25,50,100,200")
    ap.add_argument("--link-loss-pct", type=floats_in(0.0, 50.0, "%"), default=None,
                    help="with --topology: and these frame losses on that link, each way (default 0)")
    ap.add_argument("--link-host", default="", help="the topology host whose link is swept (default: the policy's host)")
    ap.add_argument("--out", type=Path, default=Path("runs/sweep"), help="output folder (default %(default)s)")
    add_stack_args(ap)
    args = ap.parse_args(argv)
    ports = spec_args(ap, args)
    points = sweep_points(ap, args, ports)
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
        with tqdm(total=len(points) * len(episodes), desc="sweep", unit="ep") as bar:
            for pt in points:
                rows.append(run_point(pt, episodes, args.max_steps, args.out, bar, impl, ports, args.shield))
    except ServiceDied as e:
        return exit_died(e)
    keys = list(dict.fromkeys(k for r in rows for k in r if not k.startswith("_")))
    two_se, needed = sr_resolution(rows)
    resolution = (f"with {rows[0]['episodes']} episodes a point, SR differences under {two_se:.1f} points are within two standard "
                  f"errors (noise); a 10-point difference needs about {needed} episodes a point")
    write_csv(args.out / "sweep.csv", [{k: r.get(k, "") for k in keys} for r in rows])
    (args.out / "sweep.json").write_text(json.dumps({"points": [{k: r.get(k) for k in keys} for r in rows], "cr_definition": CR_DEFINITION,
                                                     "sr_resolution": resolution}, indent=2))
    pngs = plot(rows, args.out, who)
    print_table(rows)
    print(f"{resolution}\n{CR_DEFINITION}\nsweep took {time.monotonic() - t0:.0f} s; wrote {args.out / 'sweep.csv'}, {args.out / 'sweep.json'}, "
          + ", ".join(map(str, pngs)))
    return 0


def sweep_points(ap: argparse.ArgumentParser, args: argparse.Namespace, ports: dict) -> list[Point]:
    """The points asked for: injected latencies by default, a topology host's link conditions with --link-*."""
    if args.link_delay_ms is None and args.link_loss_pct is None:
        if args.link_host:
            ap.error("--link-host needs --link-delay-ms or --link-loss-pct")
        return [Point(hz, d, args.jitter_ms) for hz in args.inference_hz for d in args.latencies_ms]
    topology = ports.get("topology")
    if topology is None:
        ap.error("--link-delay-ms/--link-loss-pct sweep a topology host's link: give --topology (e.g. topologies/three-hosts.toml)")
    host = args.link_host or topology.host_of("policy").name
    if host not in [h.name for h in topology.hosts]:
        ap.error(f"--link-host {host!r} unknown; valid: {[h.name for h in topology.hosts]}")
    return [Point(hz, link_host=host, link_delay_ms=d, link_loss_pct=loss) for hz in args.inference_hz
            for loss in (args.link_loss_pct or [0.0]) for d in (args.link_delay_ms or [0.0])]


def print_table(rows: list[dict]) -> None:
    link = bool(rows[0]["link_host"])
    c = "wall" if link else "sim"
    head = f"{'link ms':>8}{'loss %':>7}" if link else f"{'delay ms':>9}"
    print(f"\n{head}{'Hz':>6}{'SR %':>7}{'SPL %':>7}{'CR %':>7}{'FCR %':>7}{c + ' p50':>9}{c + ' p99':>9}{'wall s':>8}   (latency: ms of {c} time)")
    for r in rows:
        first = f"{r['link_delay_ms']:8g}{r['link_loss_pct']:7g}" if link else f"{r['delay_ms']:9g}"
        print(f"{first}{r['inference_hz']:6g}{r['sr']:7.1f}{r['spl']:7.1f}{r['cr']:7.1f}{r['fcr']:7.1f}{r[c + '_e2e_p50_ms']:9.1f}"
              f"{r[c + '_e2e_p99_ms']:9.1f}{r['wall_s']:8.0f}")


if __name__ == "__main__":
    raise SystemExit(main())
