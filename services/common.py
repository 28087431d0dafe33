"""What every service shares: config -> CLI, the Zenoh session, liveliness,
health, decoding that never kills a service, and injected delay/jitter/drop.

Zenoh rules (docs/reference.md section 7): subscribers hand samples to Rust-side
channels (a RingChannel(1) for latest-value topics, a FIFO otherwise), so no
Python runs in Zenoh callbacks; large frames are published with BLOCK
congestion control; the session is closed on SIGINT/SIGTERM; services are
started as subprocesses, never forked after a session exists.
"""

from __future__ import annotations

import gc
import heapq
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np
import zenoh

from agents.cli import parse_dataclass
from aion_msgs import Clock, ClockAck, Header, Health, Message, MessageError
from aion_msgs import keys as K

from .zenoh_config import DEFAULT_ENDPOINT, MODES, auth_settings, session_config, tls_settings

GIL_SWITCH_S = 0.0005
log = logging.getLogger("aion")

M = TypeVar("M", bound=Message)
FRAME_JITTER_NS = 20_000_000
"""A frame captured this much less than one hold after the last one taken still counts as a hold later: the policy's
decisions and perception's f_map views pick the same frames."""


def now_ns() -> int:
    """The stack clock: wall time in ns, comparable across processes on one host."""
    return time.time_ns()


@dataclass
class ServiceConfig:
    """Options every service has."""

    instance: str = ""
    """Instance name (default: <role>-<pid>)."""
    ns: str = K.DEFAULT_NS
    """Key namespace, so several stacks can share a Zenoh network."""
    connect: str = DEFAULT_ENDPOINT
    """Comma-separated Zenoh endpoints to connect to (default: the sim service's loopback port)."""
    listen: str = ""
    """Comma-separated Zenoh endpoints to listen on (default: an ephemeral loopback port)."""
    zenoh_config: str = ""
    """A Zenoh JSON5 config file; --connect/--listen are applied on top."""
    zenoh_mode: str = "peer"
    """peer (one host: loopback peers), client (of its host's router, a topology's hosts) or router."""
    tls_dir: str = ""
    """A services.certs folder: every link mutual TLS (tls/ endpoints), this instance presenting --tls-identity's certificate."""
    tls_identity: str = ""
    """The certificate this instance presents (default: its role), whose common name the routers' access control reads."""
    inject_delay_ms: float = 0.0
    """Delay added to every message this service receives."""
    inject_jitter_ms: float = 0.0
    """Std of Gaussian jitter added to that delay (clipped at 0)."""
    inject_drop: float = 0.0
    """Probability of dropping each received message."""
    inject_seed: int = 0
    """Seed of the injection noise."""
    inject_stall_ms: float = 0.0
    """Wall-clock ms the service loop pauses once every --inject-stall-every-s of stack time (a GC pause, a slow disk)."""
    inject_stall_every_s: float = 5.0
    """Stack-time seconds between injected stalls."""
    clock: str = "wall"
    """wall: real time. sim: lockstep on the simulator's clock (faster than real time, reproducible)."""
    log_level: str = "INFO"
    torch_threads: int = 1
    """torch's intra-op threads where a service runs nets (policy, learned perception): theirs are small, and a
    second thread only spins against the stack's other processes (e2e p50 29 -> 27 ms on 2 cores, bench/stack_latency)."""

    def __post_init__(self) -> None:
        if not 1 <= self.torch_threads <= 256:
            raise ValueError(f"torch_threads={self.torch_threads} must be in [1, 256]")
        if self.zenoh_mode not in MODES:
            raise ValueError(f"zenoh_mode {self.zenoh_mode!r} unknown; valid: {list(MODES)}")
        if self.tls_dir and not os.path.isfile(os.path.join(self.tls_dir, "ca.pem")):
            raise ValueError(f"tls_dir={self.tls_dir!r} holds no ca.pem (python -m services.certs makes the folder)")
        if self.zenoh_mode == "client" and self.listen:
            raise ValueError(f"listen={self.listen!r} with zenoh_mode client: a client does not listen (pass --listen '')")
        if self.clock not in ("wall", "sim"):
            raise ValueError(f"clock {self.clock!r} unknown; valid: ['sim', 'wall']")
        if self.inject_stall_ms < 0 or self.inject_stall_every_s <= 0:
            raise ValueError(f"inject: stall_ms={self.inject_stall_ms} must be >= 0 and stall_every_s={self.inject_stall_every_s} > 0")
        if self.inject_delay_ms < 0 or self.inject_jitter_ms < 0:
            raise ValueError(f"inject_delay_ms={self.inject_delay_ms}, inject_jitter_ms={self.inject_jitter_ms}: each must be >= 0 ms")
        if not 0.0 <= self.inject_drop <= 1.0:
            raise ValueError(f"inject_drop={self.inject_drop} must be a probability in [0, 1]")


def zenoh_config(cfg: ServiceConfig, role: str = "", acl: dict[str, Any] | None = None) -> zenoh.Config:
    """The service's session configuration (services.zenoh_config builds every one)."""
    identity = cfg.tls_identity or role
    tls = tls_settings(cfg.tls_dir, identity) if cfg.tls_dir else None
    auth = auth_settings(cfg.tls_dir, identity, cfg.zenoh_mode == "router") if cfg.tls_dir else None
    return session_config(cfg.zenoh_mode, cfg.connect, cfg.listen, cfg.zenoh_config, tls, acl, auth)


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port (TCP, or UDP with SOCK_DGRAM) nothing holds now; the caller binds it a moment later."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Injector:
    """Seeded delay, jitter and drop for received messages."""

    def __init__(self, delay_ms: float, jitter_ms: float, drop: float, seed: int) -> None:
        if delay_ms < 0 or jitter_ms < 0 or not 0.0 <= drop <= 1.0:
            raise ValueError(f"inject: delay_ms={delay_ms} and jitter_ms={jitter_ms} must be >= 0, drop={drop} in [0, 1]")
        self.delay_ns = int(delay_ms * 1e6)
        self.jitter_ns = jitter_ms * 1e6
        self.drop = drop
        self.rng = np.random.default_rng(seed)
        self.active = delay_ms > 0 or jitter_ms > 0 or drop > 0

    def release_at(self, t_ns: int) -> int | None:
        """When a message received at ``t_ns`` becomes visible, or None when dropped."""
        if self.drop and self.rng.random() < self.drop:
            return None
        extra = self.rng.normal(0.0, self.jitter_ns) if self.jitter_ns else 0.0
        return t_ns + self.delay_ns + max(0, int(extra))


class Inbox(Generic[M]):
    """Decoded messages of one key, through injection; malformed ones are logged once, counted, dropped."""

    def __init__(self, node: Node, key: str, cls: type[M], latest: bool) -> None:
        self.node = node
        self.key = key
        self.cls = cls
        self.latest = latest
        ring = latest and not node.injector.active and node.cfg.clock == "wall"
        # The callback only hands the sample over (a one-slot deque is the latest-value channel)
        # and wakes the service loop, so a frame is handled as soon as it lands.
        self._q: deque[Any] = deque(maxlen=1 if ring else 4096)
        wake = node.wake

        def hand_over(sample: Any, q: deque[Any] = self._q) -> None:
            q.append(sample)
            wake.set()

        self.sub = node.session.declare_subscriber(key, hand_over)
        self._pending: list[tuple[int, int, M]] = []
        self._n = 0
        self.seen: dict[str, int] = {}  # source -> highest header.seq received (lockstep barrier)
        self.allowed: dict[str, int] = {}  # lockstep: source -> highest seq this tick may process
        self._held: list[M] = []  # lockstep: arrived, not yet announced by the clock
        node.inboxes.append(self)

    def _pull(self) -> None:
        while self._q:
            sample = self._q.popleft()
            msg = self.node.decode(self.key, self.cls, sample.payload.to_bytes())
            if msg is None:
                continue
            hdr = getattr(msg, "header", None)
            if hdr is not None:
                self.seen[hdr.source] = max(self.seen.get(hdr.source, -1), hdr.seq)
            if self.node.cfg.clock == "sim":
                self._held.append(msg)  # processed in the tick whose clock announces it
            else:
                self._admit(msg)

    def _admit(self, msg: M) -> None:
        t = self.node.now_ns()
        rel = self.node.injector.release_at(t) if self.node.injector.active else t
        if rel is None:
            self.node.counters[f"injected_drops/{self.key}"] += 1
            return
        self._n += 1
        heapq.heappush(self._pending, (rel, self._n, msg))

    def _release_announced(self) -> None:
        keep = []
        for msg in self._held:
            hdr = getattr(msg, "header", None)
            if hdr is not None and hdr.seq <= self.allowed.get(hdr.source, -1):
                self._admit(msg)
            else:
                keep.append(msg)
        self._held = keep

    def poll(self) -> list[M]:
        """Messages released by now, oldest first (only the newest one for latest-value inboxes)."""
        self._pull()
        if self._held:
            self._release_announced()
        t = self.node.now_ns()
        out = []
        while self._pending and self._pending[0][0] <= t:
            out.append(heapq.heappop(self._pending)[2])
        if self.latest and len(out) > 1:
            self.node.counters[f"superseded/{self.key}"] += len(out) - 1
            out = out[-1:]
        return out

    def latest_msg(self) -> M | None:
        msgs = self.poll()
        return msgs[-1] if msgs else None


class RateMeter:
    def __init__(self, window_s: float = 5.0) -> None:
        self.window_ns = int(window_s * 1e9)
        self.t: deque[int] = deque()

    def tick(self) -> None:
        self.t.append(now_ns())

    def rate(self) -> float:
        t = now_ns()
        while self.t and t - self.t[0] > self.window_ns:
            self.t.popleft()
        return len(self.t) / (self.window_ns / 1e9) if self.t else 0.0


class LivelinessWatch:
    """Live instances of one role ("*": of every role), in the order they appeared (non-blocking)."""

    def __init__(self, node: Node, role: str) -> None:
        self.sub = node.session.liveliness().declare_subscriber(
            K.liveliness(role, "*", node.cfg.ns), zenoh.handlers.FifoChannel(64), history=True
        )
        self.since: dict[str, int] = {}

    def poll(self) -> dict[str, int]:
        while (s := self.sub.try_recv()) is not None:
            name = str(s.key_expr).rsplit("/", 1)[-1]
            log.debug("liveliness %s %s", s.kind, s.key_expr)
            if s.kind == zenoh.SampleKind.PUT:
                self.since.setdefault(name, now_ns())
            else:
                self.since.pop(name, None)
        return self.since

    def newest(self) -> str | None:
        live = self.poll()
        return max(live, key=lambda k: live[k]) if live else None

    def follows(self, source: str) -> bool:
        """Whether a consumer takes a message from ``source``: the newest live instance's only; anyone's while
        no instance of the role is live (a bridge or test publishing without a liveliness token)."""
        newest = self.newest()
        return newest is None or source == newest


class Succession:
    """Swapping a service: the newest live instance of a role leads, the others stay quiet, so a swap never
    doubles a stream (no duplicate Features, never two flight controls streaming setpoints; docs/stack.md).

    Made before :meth:`Node.ready`: the instances already live are read with a liveliness query, so every one
    of them is older than this one, and one that appears later is newer, in every process alike."""

    def __init__(self, node: Node, query_timeout_s: float = 2.0) -> None:
        self.node = node
        self.watch = node.watch(node.role)
        for reply in node.session.liveliness().get(K.liveliness(node.role, "*", node.cfg.ns), timeout=query_timeout_s):
            if reply.ok is not None:
                self.watch.since.setdefault(str(reply.ok.key_expr).rsplit("/", 1)[-1], 0)
        self._was_leading: bool | None = None

    def leading(self) -> bool:
        """True while no instance of the role went live after this one (before it is ready: while no other is live)."""
        live = self.watch.poll()
        if self.node.ready_ns is None:
            return not live
        live.setdefault(self.node.instance, self.node.ready_ns)
        now = max(live, key=lambda k: live[k]) == self.node.instance
        if now != self._was_leading:
            if self._was_leading is not None:
                log.info("%s: %s", self.node.instance, "leading again" if now else f"{max(live, key=lambda k: live[k])} took over; going quiet")
                self.node.counters["handed_over" if not now else "took_back"] += 1
            self._was_leading = now
        return now


def stop_process(p: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> None:
    """Ask a child process to stop (``sig``) and kill it if it has not within ``timeout_s``."""
    if p.poll() is None:
        p.send_signal(sig)
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


class Node:
    """One service instance's Zenoh presence. Use as a context manager."""

    def __init__(self, role: str, cfg: ServiceConfig, acl: dict[str, Any] | None = None) -> None:
        logging.basicConfig(level=getattr(logging, cfg.log_level.upper(), logging.INFO), format=f"%(asctime)s {role} %(levelname)s %(message)s")
        self.role = role
        self.cfg = cfg
        # A sample landing while the loop computes waits for the GIL up to the switch interval
        # (5 ms by default); 0.5 ms keeps that hand-over off the latency budget.
        sys.setswitchinterval(GIL_SWITCH_S)
        self.instance = cfg.instance or f"{role}-{os.getpid()}"
        self.injector = Injector(cfg.inject_delay_ms, cfg.inject_jitter_ms, cfg.inject_drop, cfg.inject_seed)
        self.counters: Counter[str] = Counter()
        self.rates: dict[str, RateMeter] = {}
        self._seq: Counter[str] = Counter()
        self._errors_logged: set[tuple[str, str]] = set()
        self.stop = False
        self._next_stall_ns: int | None = None
        self._publishers: dict[str, Any] = {}
        self.inboxes: list[Inbox[Any]] = []
        self.wake = threading.Event()
        self.published: dict[str, int] = {}  # "<key>|<instance>" -> last header.seq (lockstep)
        self.sim_time_ns = 0
        self.lockstep_timeouts = 0
        self.session = zenoh.open(zenoh_config(cfg, role, acl))
        self._transports = self.session.info.declare_transport_events_listener(zenoh.handlers.RingChannel(256))  # never blocks Zenoh
        self.token: Any = None
        self.ready_ns: int | None = None
        """Wall time this instance declared its liveliness token (Succession ranks instances by it)."""
        self._last_health = 0

    def ready(self) -> None:
        """Declare the liveliness token: others may now rely on this instance.

        Everything built during start-up (models, scenes, the text encoder's tables) is moved out of
        the cyclic collector's reach first: a full collection over those objects is a pause of tens of
        milliseconds that would land on a random frame."""
        if self.token is None:
            gc.collect()
            gc.freeze()
            self.ready_ns = now_ns()
            self.token = self.session.liveliness().declare_token(K.liveliness(self.role, self.instance, self.cfg.ns))

    def __enter__(self) -> Node:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.stop = True

    def close(self) -> None:
        if not self.session.is_closed():
            if self.token is not None:
                try:
                    self.token.undeclare()
                except Exception:  # the session may already be shutting down
                    pass
            self.session.close()

    # -- messages -----------------------------------------------------------------
    def now_ns(self) -> int:
        """The stack clock: wall time, or the simulator's tick time in lockstep."""
        return self.sim_time_ns if self.cfg.clock == "sim" else time.time_ns()

    def header(self, stream: str) -> Header:
        seq = self._seq[stream]
        self._seq[stream] += 1
        return Header(seq=seq, stamp_ns=self.now_ns(), source=self.instance)

    def decode(self, key: str, cls: type[M], data: bytes) -> M | None:
        try:
            return cls.from_bytes(data)
        except MessageError as e:
            self.counters[f"decode_errors/{key}"] += 1
            kind = (key, e.field)
            if kind not in self._errors_logged:
                self._errors_logged.add(kind)
                log.warning("dropping malformed message on %s: %s (further ones of this kind are only counted)", key, e)
            return None

    def subscribe(self, key: str, cls: type[M], latest: bool = True) -> Inbox[M]:
        return Inbox(self, key, cls, latest)

    def publisher(self, key: str, large: bool = False) -> zenoh.Publisher:
        """The session's publisher of ``key``, declared once: BLOCK for large messages and in lockstep, DROP otherwise."""
        pub = self._publishers.get(key)
        if pub is None:
            # lockstep counts on every message arriving (a dropped Clock, ack or announced message
            # stalls the tick and changes the episode), so there nothing may be dropped
            cc = zenoh.CongestionControl.BLOCK if large or self.cfg.clock == "sim" else zenoh.CongestionControl.DROP
            # express: no batching delay; every message here is latency-relevant
            pub = self._publishers[key] = self.session.declare_publisher(key, congestion_control=cc, express=True)
        return pub

    def subscribed(self, key: str) -> bool:
        """Whether any subscriber matches ``key`` now (Zenoh's matching status): work only a listener needs can wait for one."""
        status: Any = self.publisher(key).matching_status  # a MatchingStatus (the stubs say bool)
        return bool(getattr(status, "matching", status))

    def publish(self, key: str, msg: Message, large: bool = False) -> None:
        pub = self.publisher(key, large)
        pub.put(msg.to_bytes())
        hdr = getattr(msg, "header", None)
        if hdr is not None:
            self.published[f"{key}|{hdr.source}"] = hdr.seq
        self.tick(f"{key}_out")

    def tick(self, name: str) -> None:
        self.rates.setdefault(name, RateMeter()).tick()

    def _count_transports(self) -> None:
        """Zenoh sessions to other nodes lost, and opened again after a loss (a router restarted, a link back)."""
        while (event := self._transports.try_recv()) is not None:
            t = event.transport
            if self.cfg.zenoh_mode == "router" and str(t.whatami) == "client":
                continue  # a router's clients come and go with the services; its links to other routers are the news
            if event.kind == zenoh.SampleKind.DELETE:
                self.counters["zenoh_transports_closed"] += 1
                log.warning("lost the Zenoh session to %s %s", t.whatami, t.zid)
            elif self.counters["zenoh_transports_closed"] > self.counters["zenoh_reconnects"]:
                self.counters["zenoh_reconnects"] += 1
                log.info("Zenoh session to %s %s open again", t.whatami, t.zid)

    def health(self) -> None:
        """Publish health at 1 Hz (call often; it rate-limits itself)."""
        t = now_ns()
        if t - self._last_health < 1_000_000_000:
            return
        self._last_health = t
        self._count_transports()
        msg = Health(
            header=self.header("health"),
            role=self.role,
            instance=self.instance,
            rates_hz={k: m.rate() for k, m in self.rates.items()},
            counters=dict(self.counters),
        )
        self.session.put(K.health(self.role, self.instance, self.cfg.ns), msg.to_bytes())

    def watch(self, role: str) -> LivelinessWatch:
        return LivelinessWatch(self, role)

    def run(self, period_s: float) -> Iterator[int]:
        """The service loop: every ``period_s`` of wall time, or every sim tick in lockstep.
        Yields the stack time in ns."""
        return self._ticks() if self.cfg.clock == "sim" else self.loop(period_s)

    def _ticks(self) -> Iterator[int]:
        """Lockstep: wait for each Clock, then for every message it announces, run one step, ack."""
        self.ready()
        sub = self.session.declare_subscriber(K.clock(self.cfg.ns), zenoh.handlers.FifoChannel(4096))
        ack_key = K.clock_ack(self.role, self.instance, self.cfg.ns)
        while not self.stop:
            self.health()  # every pass (1 Hz, rate-limited): a service catching up on queued ticks is busy, not silent
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.0003)
                continue
            clock = self.decode(K.clock(self.cfg.ns), Clock, sample.payload.to_bytes())
            if clock is None:
                continue
            self.sim_time_ns = clock.sim_time_ns
            self._await(clock.published)
            yield clock.sim_time_ns
            self.stall()
            ack = ClockAck(header=self.header("clock_ack"), tick=clock.tick, published=dict(self.published))
            self.session.put(ack_key, ack.to_bytes(), congestion_control=zenoh.CongestionControl.BLOCK)

    def announce(self, published: dict[str, int]) -> list[tuple[Inbox[Any], str, int]]:
        """Lockstep: let each inbox process what ``published`` lists; returns what is still to arrive."""
        want = []
        for inbox in self.inboxes:
            for k, seq in published.items():
                key, _, src = k.rpartition("|")
                if key == inbox.key and src != self.instance:
                    inbox.allowed[src] = seq
                    want.append((inbox, src, seq))
        return want

    def _await(self, published: dict[str, int], timeout_s: float = 10.0) -> None:
        """Until every inbox has received what the clock says was published to it (already sent, so
        only a message lost with its dying publisher is given up on)."""
        want = self.announce(published)
        t_end = time.monotonic() + timeout_s
        while want:
            for inbox in {w[0] for w in want}:
                inbox._pull()
            want = [w for w in want if w[0].seen.get(w[1], -1) < w[2]]
            if not want:
                return
            self.health()  # waiting, not hung: the driver's silence check stays quiet
            if time.monotonic() > t_end:
                log.warning("lockstep: %d announced messages not here after %.0f s; going on without them", len(want), timeout_s)
                self.lockstep_timeouts += 1
                self.counters["lockstep_timeouts"] += 1
                return
            time.sleep(0.0002)

    def stall(self) -> None:
        """Injected fault: the loop pauses in wall time (in lockstep the whole stack must wait for it)."""
        if not self.cfg.inject_stall_ms:
            return
        t = self.now_ns()
        if self._next_stall_ns is None:
            self._next_stall_ns = t + int(self.cfg.inject_stall_every_s * 1e9)
        elif t >= self._next_stall_ns:
            self._next_stall_ns = t + int(self.cfg.inject_stall_every_s * 1e9)
            self.counters["injected_stalls"] += 1
            time.sleep(self.cfg.inject_stall_ms / 1e3)

    def loop(self, period_s: float) -> Iterator[int]:
        """Yields every ``period_s`` or as soon as a message arrives, until a signal; publishes health.
        Declares the liveliness token first (the service is set up by now)."""
        self.ready()
        while not self.stop:
            yield now_ns()
            self.stall()
            self.health()
            self.wake.wait(period_s)  # a message arriving ends the wait early
            self.wake.clear()


def run_main(main: Callable[[Any], None], cls: type[ServiceConfig], prog: str, doc: str) -> None:
    cfg = parse_dataclass(cls, prog, doc)
    limit_torch_threads(cfg.torch_threads)
    main(cfg)


def limit_torch_threads(n: int) -> None:
    """torch's intra-op pool to ``n`` threads, whether torch is imported already or later (it reads OMP_NUM_THREADS)."""
    os.environ["OMP_NUM_THREADS"] = str(n)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
