"""End-to-end latency through the four service processes against the same pipeline in one process.

    python bench/stack_latency.py [--seconds 10] [--frames 120] [--repeats 3]

End to end = camera capture -> the setpoint of the action answering that frame
written to the MAVLink socket. In process, at the camera poses the 4-process run flew
just before (render cost depends on the view): render, RgbdFrame and Features
through msgpack, the perception backend, the policy, the flight-control
reference and a pymavlink send, back to back. Across processes: the real
stack (wall clock) with the policy unthrottled. Backends: the sim perception
backend (masks + detector noise, MiniLM patch similarities) and the policy
`--impl` flies (default aion: the shipped AION-e and AION-g, as make run-stack
does). Also the unthrottled closed-loop decision rate of that policy (frames at 60 Hz),
the scripted pilot's beside it for reference, and the four processes' resident
memory, and what recording costs (services.recorder on every key, flight control's MAVLink tap with it):
in one flight of one stack, phases without a recorder and with one joined alternate, and each recorded
phase's e2e p50 is set over the mean of the unrecorded phases either side of it (the pair differs by the
recorder alone, not by the stack's start or the flight); the file's size per minute of flight, raw and
with --compress; and, where network namespaces can be made (root), the same 4-process run across
topologies/three-hosts.toml (each host a namespace with its own Zenoh router, services as clients) against
loopback peers. The last line is machine-readable.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from pymavlink import mavutil  # noqa: E402

import services.perception as perception_module  # noqa: E402
from agents.text import TextEncoder  # noqa: E402
from aion_msgs import Action, CameraIntrinsics, EpisodeCommand, Features, Header, RgbdFrame, Telemetry  # noqa: E402
from aion_msgs import keys as K  # noqa: E402
from services.common import ServiceConfig, free_port  # noqa: E402
from services.monitor import LatencyMonitor, percentiles  # noqa: E402
from services.perception import PerceptionConfig, PerceptionService  # noqa: E402
from services.policy import E_CHECKPOINT, IMPLS, default_g_checkpoint, make_policy, obs_of  # noqa: E402
from services.stack import Stack, StackSpec  # noqa: E402
from services.topology import Topology, can_make_hosts, load  # noqa: E402
from sim.drone import action_velocity  # noqa: E402
from sim.envs import load_scene  # noqa: E402
from sim.world import CameraConfig, World  # noqa: E402

SCENE, TARGET = "Beechwood", "Laptop"
THREE_HOSTS = Path(__file__).resolve().parent.parent / "topologies" / "three-hosts.toml"
THREE_HOSTS_50MS = THREE_HOSTS.with_name("three-hosts-50ms.toml")
FRAME_HZ = 10.0  # camera rate for the latency phases, on both paths
REF_P50_RATIO, REF_P99_OVER_P50, REF_HZ, REF_RSS_MB, REF_RECORD_RATIO = 1.2, 2.0, 30.0, 2048.0, 1.05
EMBEDDING = TextEncoder()(TARGET)
Pose = tuple[float, float, float, float]  # x, y, z (m), yaw (rad) in the sim's frame


class _FakeNode:
    """Just enough of services.common.Node for PerceptionService to run without Zenoh."""

    def __init__(self) -> None:
        from collections import Counter

        self.counters: Counter[str] = Counter()
        self.cfg = ServiceConfig()
        self.seq = 0

    def header(self, stream: str) -> Header:
        self.seq += 1
        return Header(seq=self.seq, stamp_ns=time.time_ns(), source="inproc")

    def subscribe(self, *a, **k):  # noqa: ANN002, ANN003, ANN201
        return None


class _Alone:
    """In one process there is no other perception instance to hand over to: it always leads."""

    def __init__(self, node: object) -> None:
        pass

    def leading(self) -> bool:
        return True


STAGES = ("render", "frame_codec", "perception", "features_codec", "policy", "action_to_mavlink")
"""The in-process pipeline's stages, timed per frame: what each hop of the 4-process stack does besides waiting."""
HOP_STAGES = {"capture -> features": ("render", "frame_codec", "perception"), "features -> action": ("features_codec", "policy"),
              "action -> setpoint": ("action_to_mavlink",)}


def in_process(poses: list[Pose], frame_hz: float, impl: str, stages: dict[str, list[float]] | None = None) -> list[float]:
    """The pipeline at the poses the 4-process run flew (render cost depends on the view), one frame
    every 1/frame_hz s as there (back to back, caches stay warm and the figure is flattered); each stage's
    time (ms, STAGES) is appended to ``stages`` when given."""
    spec = load_scene(SCENE)
    cam = CameraConfig()
    world = World(spec, cam)
    node = _FakeNode()
    perception_module.Succession = _Alone  # type: ignore[assignment,misc]
    perception = PerceptionService(PerceptionConfig(), node)  # type: ignore[arg-type]
    policy = make_policy(impl, default_g_checkpoint(impl) if impl != "scripted" else "", E_CHECKPOINT)
    port = free_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    tx = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=191)
    out = []
    next_s = time.monotonic()
    for i, (x_m, y_m, z_m, yaw) in enumerate(poses):
        next_s += 1.0 / frame_hz
        pos = np.array([x_m, y_m, z_m])
        t0 = time.time_ns()
        marks = [time.perf_counter()]
        rgb, depth, inst = world.render(pos, yaw)
        marks.append(time.perf_counter())
        frame = RgbdFrame(
            header=Header(seq=i, stamp_ns=t0, source="inproc"), episode_id=1, rgb=rgb, depth_m=depth, instance_seg=inst,
            instance_classes=dict(world.instance_class), intrinsics=CameraIntrinsics(cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, cam.width_px, cam.height_px),
            camera_pitch_rad=cam.pitch_rad, altitude_m=float(pos[2]), target_class=TARGET, episode_seed=1,
        )
        frame = RgbdFrame.from_bytes(frame.to_bytes())
        marks.append(time.perf_counter())
        feats = perception.handle(frame)
        assert feats is not None
        marks.append(time.perf_counter())
        feats = Features.from_bytes(feats.to_bytes())
        marks.append(time.perf_counter())
        a = policy.act(obs_of(feats, EMBEDDING))
        marks.append(time.perf_counter())
        act = Action.from_bytes(Action(header=node.header("a"), episode_id=1, action=int(a), policy="x", frame_seq=i, frame_stamp_ns=t0).to_bytes())
        fwd, up, yaw_rate = action_velocity(act.action)
        tx.mav.set_position_target_local_ned_send(0, 1, 1, 8, 1479, 0, 0, 0, fwd, 0, -up, 0, 0, 0, 0, -yaw_rate)
        marks.append(time.perf_counter())
        out.append((time.time_ns() - t0) / 1e6)
        if stages is not None:
            for name, t_a, t_b in zip(STAGES, marks[:-1], marks[1:], strict=True):
                stages.setdefault(name, []).append((t_b - t_a) * 1e3)
        time.sleep(max(0.0, next_s - time.monotonic()))
    world.close()
    rx.close()
    tx.close()
    return out


def echo_peer(port: int, seconds: float) -> None:
    """The far end of the transport probe: the services' pattern (callback hands over, loop wakes) answering 16 bytes."""
    import collections
    import threading

    import zenoh

    from services.common import ServiceConfig, zenoh_config

    session = zenoh.open(zenoh_config(ServiceConfig(connect=f"tcp/127.0.0.1:{port}")))
    q: collections.deque = collections.deque()
    wake = threading.Event()

    def hand_over(sample: object) -> None:
        q.append(sample)
        wake.set()

    sub = session.declare_subscriber("bench/ping", hand_over)
    pub = session.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        wake.wait(0.002)
        wake.clear()
        while q:
            pub.put(q.popleft().payload.to_bytes()[:16])
    sub.undeclare()
    session.close()


def transport_floor(sizes: tuple[int, ...] = (200, 182_000), n: int = 100) -> dict[int, float]:
    """One-way Zenoh hop between two idle processes on loopback (half the ping-pong round trip), p50 ms per payload size."""
    import collections
    import subprocess
    import sys
    import threading

    import zenoh

    from services.common import ServiceConfig, zenoh_config

    port = free_port()
    session = zenoh.open(zenoh_config(ServiceConfig(listen=f"tcp/127.0.0.1:{port}")))
    arrivals: collections.deque = collections.deque()
    got = threading.Event()

    def on_pong(sample: object) -> None:
        arrivals.append(time.perf_counter_ns())
        got.set()

    sub = session.declare_subscriber("bench/pong", on_pong)
    pub = session.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    peer = subprocess.Popen([sys.executable, __file__, "--echo-port", str(port), "--echo-seconds", str(10 + 0.05 * n * len(sizes))])
    out = {}
    try:
        time.sleep(3.0)  # the peer connects
        for size in sizes:
            payload, rtts = bytes(size), []
            for _ in range(n):
                arrivals.clear()
                got.clear()
                t0 = time.perf_counter_ns()
                pub.put(payload)
                if got.wait(1.0):
                    rtts.append((arrivals[0] - t0) / 1e6)
                time.sleep(0.02)
            out[size] = float(np.median(rtts)) / 2 if rtts else float("nan")
    finally:
        peer.wait(60)
        sub.undeclare()
        session.close()
    return out


def rss_mb(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
    return total / 1024.0


def recording_mib_per_min(path: Path) -> float:
    """The recording's size over the span of its messages, per minute."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        st = make_reader(f).get_summary().statistics
    return path.stat().st_size / 2**20 / max((st.message_end_time - st.message_start_time) / 60e9, 1e-9)


def compressed_mib_per_min(path: Path) -> float:
    """The same flight's size per minute with --compress: the recording's messages written again with the camera's
    RGB as PNG, a chunk closed every second of log time as the recorder closes them."""
    from services.recording import McapSink, messages, metadata

    out = path.with_name(f"{path.stem}-compressed.mcap")
    with open(out, "wb") as f:
        sink = McapSink(f, metadata(path), compress=True)
        chunk_s = None
        for r in messages(path):
            if chunk_s is not None and r.log_ns // 1_000_000_000 != chunk_s:
                sink.flush()
            chunk_s = r.log_ns // 1_000_000_000
            sink.add(r.topic, r.msg, r.log_ns)
        sink.finish()
    return recording_mib_per_min(out)


def stack_spec(log_dir: Path, frame_hz: float, impl: str, shield: str = "off", **kw: Any) -> StackSpec:
    """The benchmarked stack: the policy unthrottled, frames at ``frame_hz``; flight control's shield off, as the
    in-process path has none, so both do the same work (the shield's own cost is its own phase)."""
    extra = kw.pop("extra", {})
    fc = ["--shield", shield, *extra.pop("flight_control", [])]
    return StackSpec(log_dir=log_dir, extra={"policy": ["--impl", impl, "--inference-hz", "0", "--action-hold-s", "0"],
                                             "sim": ["--frame-hz", str(frame_hz)], "flight_control": fc, **extra}, **kw)


def reset(st: Stack) -> None:
    assert st.node is not None
    st.command(EpisodeCommand(header=st.node.header("c"), command="reset", scene_id=SCENE, target_class=TARGET, seed=1, max_steps=10_000))


class Flight:
    """One flight that goes on for as long as a phase needs: the episode is started again whenever the judge ends
    it (AION-g finds the Laptop and says Done), so that no phase runs out of decisions."""

    def __init__(self, st: Stack) -> None:
        self.st, self.results = st, st.results()
        reset(st)

    def tick(self) -> None:
        self.results.poll()
        if self.results.got:
            self.results.got.clear()
            reset(self.st)


def across_processes(seconds: float, frame_hz: float, log_dir: Path, impl: str,
                     topology: Topology | None = None, shield: str = "off") -> tuple[dict, float, float, list[Pose]]:
    """Latency, action rate, RSS, and the camera poses of the frames (from the telemetry sent with each)."""
    spec = stack_spec(log_dir, frame_hz, impl, shield, topology=topology)
    with Stack(spec) as st:
        assert st.node is not None
        mon = LatencyMonitor(st.node)
        telemetry = st.node.subscribe(K.telemetry(st.node.cfg.ns), Telemetry, latest=False)
        flight = Flight(st)
        time.sleep(1.0)
        mon.poll()
        mon.reset()
        telemetry.poll()
        poses: list[Pose] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            mon.poll()
            poses += [(t.north_m, -t.east_m, -t.down_m, -t.yaw_rad) for t in telemetry.poll()]  # NED back to the sim's frame
            flight.tick()
            time.sleep(0.05)  # the monitor batches its decoding, away from each hop
        mon.poll()
        rate = mon.actions / (time.monotonic() - t0)
        mem = rss_mb([p.pid for p in st.procs.values()])
        st.command(EpisodeCommand(header=st.node.header("c"), command="stop"))
    return mon.summary(), rate, mem, poses


def e2e_p50(mon: LatencyMonitor, flight: Flight, seconds: float) -> float:
    """The e2e p50 (ms) over the next ``seconds`` of flight."""
    mon.poll()
    mon.reset()
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        time.sleep(0.05)
        mon.poll()
        flight.tick()
    return float(mon.summary()["frame_to_setpoint"]["p50"])


def recording_cost(seconds: float, log_dir: Path, impl: str, recorded: int = 3) -> tuple[float, dict[str, float]]:
    """The median over recorded phases of (e2e p50 recorded) / (mean e2e p50 of the unrecorded phases either side),
    phases of ``seconds`` alternating in one flight; and MiB per minute of the first recording, raw and --compress."""
    spec = stack_spec(log_dir, FRAME_HZ, impl, extra={"flight_control": ["--tap-mavlink"]})  # the tap idles until a recorder listens
    ratios: list[float] = []
    first: Path | None = None
    with Stack(spec) as st:
        assert st.node is not None
        mon = LatencyMonitor(st.node)
        flight = Flight(st)
        time.sleep(1.0)
        before = e2e_p50(mon, flight, seconds)
        for i in range(recorded):
            st.spec.record = True
            name = f"recorder-{i + 2}"
            st.start_role("recorder", name)
            st.wait_alive([name], 60.0)
            time.sleep(1.0)  # past its start-up
            on = e2e_p50(mon, flight, seconds)
            st.stop_role(name)
            path = spec.record_path.with_name(f"{spec.record_path.stem}-{i + 2}.mcap")
            first = first or path
            time.sleep(1.0)  # past its finishing the file
            after = e2e_p50(mon, flight, seconds)
            ratios.append(on / ((before + after) / 2))
            before = after
        st.command(EpisodeCommand(header=st.node.header("c"), command="stop"))
    assert first is not None
    return float(np.median(ratios)), {"raw": recording_mib_per_min(first), "png": compressed_mib_per_min(first)}


def print_hops(m: dict[str, float]) -> None:
    """Each hop of the 4-process stack beside the work it holds, timed in process (medians of per-repeat p50s): the
    gap is what crossing processes adds (codec copies on the wire, Zenoh, waking the receiver, four processes
    sharing the cores)."""
    four = {"capture -> features": m["features_p50"], "features -> action": m["action_p50"] - m["features_p50"],
            "action -> setpoint": m["e2e_p50"] - m["action_p50"]}
    print(f"{'per hop, p50 (ms)':34s}{'4 procs':>10s}{'work':>8s}{'gap':>8s}   work timed in process: "
          + ", ".join(f"{k} {m['stage_' + k]:.1f}" for k in STAGES))
    for hop, names in HOP_STAGES.items():
        work = sum(m["stage_" + k] for k in names)
        print(f"{'  ' + hop:34s}{four[hop]:10.1f}{work:8.1f}{four[hop] - work:8.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of flight per stack phase (default %(default)s)")
    ap.add_argument("--frames", type=int, default=120, help="at most this many of the flown poses replayed in process per repeat (default %(default)s)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved in-process / 4-process repeats; medians reported (default %(default)s)")
    ap.add_argument("--impl", default="aion", choices=IMPLS, help="the policy flown (default %(default)s: the shipped AION-e and AION-g, "
                    "make run-stack's)")
    ap.add_argument("--out", type=Path, default=Path("runs/bench"), help="logs (default %(default)s)")
    ap.add_argument("--echo-port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--echo-seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.echo_port:
        echo_peer(args.echo_port, args.echo_seconds)
        return
    three = load(THREE_HOSTS) if not can_make_hosts() else None
    three_50ms = load(THREE_HOSTS_50MS) if three else None
    if three is None:
        print(f"three hosts: not measured ({can_make_hosts()})")
    # The machine is shared: each repeat pairs an in-process run with a 4-process run taken right
    # after it, and the figures are medians over repeats (a ratio in one run, as the reference asks).
    reps = []
    for i in range(args.repeats):
        lat, _, mem, poses = across_processes(args.seconds, FRAME_HZ, args.out / f"logs_10hz_{i}", args.impl)
        stages: dict[str, list[float]] = {}
        inproc = percentiles(in_process(poses[: args.frames], FRAME_HZ, args.impl, stages))
        _, rate, _, _ = across_processes(args.seconds / 2, 60.0, args.out / f"logs_60hz_{i}", args.impl)
        _, scripted_rate, _, _ = (0.0, rate, 0.0, []) if args.impl == "scripted" else across_processes(
            args.seconds / 2, 60.0, args.out / f"logs_60hz_scripted_{i}", "scripted")
        record_ratio, sizes = recording_cost(args.seconds * 0.8, args.out / f"logs_10hz_rec_{i}", args.impl)
        hosts = across_processes(args.seconds, FRAME_HZ, args.out / f"logs_10hz_hosts_{i}", args.impl, topology=three)[0] if three else None
        slow = across_processes(args.seconds, FRAME_HZ, args.out / f"logs_10hz_hosts50_{i}", args.impl, topology=three_50ms)[0] if three_50ms else None
        shielded = across_processes(args.seconds, FRAME_HZ, args.out / f"logs_10hz_shield_{i}", args.impl, shield="on")[0]["frame_to_setpoint"]
        e2e = lat["frame_to_setpoint"]
        reps.append({"record_ratio": record_ratio, "shield_p50": shielded["p50"], **{f"record_mib_min_{k}": v for k, v in sizes.items()},
                     **({"hosts_p50": hosts["frame_to_setpoint"]["p50"], "hosts_ratio": hosts["frame_to_setpoint"]["p50"] / e2e["p50"]}
                        if hosts else {}), **({"hosts50_p50": slow["frame_to_setpoint"]["p50"]} if slow else {}), "inproc_p50": inproc["p50"], "inproc_p99": inproc["p99"], "e2e_p50": e2e["p50"], "e2e_p99": e2e["p99"], "n": e2e["n"],
                     "features_p50": lat["frame_to_features"]["p50"], "action_p50": lat["frame_to_action"]["p50"],
                     **{f"stage_{k}": float(np.median(v)) for k, v in stages.items()}, "ratio": e2e["p50"] / inproc["p50"],
                     "p99_over": e2e["p99"] / e2e["p50"], "rate": rate, "scripted_rate": scripted_rate, "mem": mem})
        r = reps[-1]
        print(f"repeat {i + 1}/{args.repeats}: in-process p50 {r['inproc_p50']:.1f} ms, 4 processes p50 {r['e2e_p50']:.1f} / p99 {r['e2e_p99']:.1f} ms, "
              f"ratio {r['ratio']:.2f}, unthrottled {r['rate']:.1f} Hz; recording's cost {r['record_ratio']:.3f}", flush=True)
    m = {k: float(np.median([r[k] for r in reps if k in r])) for k in {k for r in reps for k in r}}
    floor = transport_floor()
    print(f"\nmedians over {args.repeats} repeats{'':4s}{'measured':>10s}{'reference':>11s}")
    print(f"{'in-process p50 / p99 (ms)':34s}{m['inproc_p50']:10.1f} / {m['inproc_p99']:.1f}")
    print(f"{'4 processes e2e p50 / p99 (ms)':34s}{m['e2e_p50']:10.1f} / {m['e2e_p99']:.1f}   (n={int(sum(r['n'] for r in reps))})")
    for hop, key in (("frame_to_features", "features_p50"), ("frame_to_action", "action_p50")):
        print(f"{'  ' + hop + ' p50 (ms)':34s}{m[key]:10.1f}")
    print(f"{'  one Zenoh hop, idle peers (ms)':34s}{floor[200]:10.2f} (200 B) / {floor[182_000]:.2f} (182 KB, one RgbdFrame)")
    print_hops(m)
    print(f"{'p50 ratio (4 processes / 1)':34s}{m['ratio']:10.2f}{'<= ' + str(REF_P50_RATIO):>11s}   (shield off on both paths)")
    print(f"{'  e2e p50, shield on (ms)':34s}{m['shield_p50']:10.1f}   (run_stack's default: +{m['shield_p50'] - m['e2e_p50']:.1f} ms "
          "of planning in flight control)")
    print(f"{'p99 / p50 (4 processes)':34s}{m['p99_over']:10.2f}{'<= ' + str(REF_P99_OVER_P50):>11s}")
    print(f"{'unthrottled decisions, ' + args.impl + ' (Hz)':34s}{m['rate']:10.1f}{'>= ' + str(REF_HZ):>11s}   "
          "(closed loop, frames at 60 Hz; paper: 2.7 Hz on a GPU with YOLO/CLIP/DINOv2)")
    print(f"{'  the same, scripted pilot (Hz)':34s}{m['scripted_rate']:10.1f}   (no network: the stack's own ceiling)")
    print(f"{'RSS of the 4 processes (MB)':34s}{m['mem']:10.0f}{'< ' + str(int(REF_RSS_MB)):>11s}")
    print(f"{'e2e p50 recording / not':34s}{m['record_ratio']:10.3f}{'<= ' + str(REF_RECORD_RATIO):>11s}   "
          "(recorder on every key joining one flight, against the phases either side)")
    png = f" / {m['record_mib_min_png']:.0f} with --compress" if "record_mib_min_png" in m else ""
    if "hosts_p50" in m:
        print(f"{'3 hosts e2e p50 (ms), / loopback':34s}{m['hosts_p50']:10.1f} / {m['hosts_ratio']:.2f}   "
              "(namespaces, a router each, services as clients; paired per repeat)")
    if "hosts50_p50" in m:
        print(f"{'  the same, 50 ms on compute (ms)':34s}{m['hosts50_p50']:10.1f}   (+{m['hosts50_p50'] - m['hosts_p50']:.0f} ms: the frame "
              "crosses compute's link in, the action out; services.wire)")
    print(f"{'recording size (MiB per minute)':34s}{m['record_mib_min_raw']:10.0f}{png}   (frames at {FRAME_HZ:g} Hz, 128 x 128 RGB-D)")
    print(f"backends: perception=sim (masks + detector noise, MiniLM patch similarities), policy={args.impl}, flight=pymavlink; "
          f"render of the {SCENE} house at the same flown poses on both paths (capture stamp before rendering)")
    print(
        f"stack_latency: e2e_p50_ms={m['e2e_p50']:.2f} e2e_p99_ms={m['e2e_p99']:.2f} inproc_p50_ms={m['inproc_p50']:.2f} "
        f"p50_ratio={m['ratio']:.3f} p99_over_p50={m['p99_over']:.3f} unthrottled_hz={m['rate']:.1f} "
        f"scripted_unthrottled_hz={m['scripted_rate']:.1f} policy={args.impl} rss_mb={m['mem']:.0f} "
        f"record_p50_ratio={m['record_ratio']:.3f} record_mib_per_min={m['record_mib_min_raw']:.1f}"
        + (f" hosts_e2e_p50_ms={m['hosts_p50']:.2f} hosts_p50_ratio={m['hosts_ratio']:.3f}" if "hosts_p50" in m else "")
        + (f" hosts_50ms_e2e_p50_ms={m['hosts50_p50']:.2f}" if "hosts50_p50" in m else "")
        + f" shield_e2e_p50_ms={m['shield_p50']:.2f}"
    )


if __name__ == "__main__":
    main()
