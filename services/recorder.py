"""Recorder: every key of a stack's namespace into one MCAP file that Foxglove opens (layout: services.recording),
and the same channels served live to Foxglove over its WebSocket protocol.

    python -m services.recorder --ns aion --connect tcp/127.0.0.1:17447 --out runs/flight.mcap [--compress]
    python -m services.recorder --ns aion --connect tcp/127.0.0.1:17447 --foxglove-port 8765   (live only)

Or ``--record`` / ``--foxglove [PORT]`` on run_stack, sweep and dual_eval. The live view binds to loopback unless
``--foxglove-host`` says otherwise (it has no access control: keep it off shared networks). It takes no part in lockstep (it never acks a tick) and sends
nothing but its Health; a malformed message is counted, logged once per key and left out. On SIGINT or SIGTERM the
file is finished with its summary and index; killed outright, it stays readable up to the last second's chunk.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.provenance import run as run_provenance
from aion_msgs import MessageError, decode_any

from .common import Node, ServiceConfig, run_main
from .recording import Layout, LiveSink, McapSink

log = logging.getLogger("aion.recorder")
IDLE_LAG_S = 2.0
"""Behind by more than this (its oldest queued message's age), the writer leaves SCHED_IDLE until it has caught up."""
MIN_FREE_MB = 64
"""A recording does not start on a disk with less room than this: it would fail part-way, losing the end."""


@dataclass
class RecorderConfig(ServiceConfig):
    out: str = ""
    """The MCAP file to write (its folder is made; an existing file is not overwritten); '' writes none."""
    foxglove_port: int = -1
    """Serve the channels live to Foxglove (ws://<host>:<port>); 0: a free port; -1: no live view."""
    foxglove_host: str = "127.0.0.1"
    """Where the live view listens."""
    compress: bool = False
    """Camera RGB as PNG (foxglove.CompressedImage) rather than raw; the JSON channels keep every message exactly."""
    flush_s: float = 1.0
    """Close a chunk at least this often: what a kill can lose."""
    overwrite: bool = False
    """Replace an existing file at --out."""
    meta: str = ""
    """A JSON object of strings the driver adds to the recording's metadata (the services' flags, the episodes)."""
    nice: int = 10
    """Scheduling niceness added to the recorder: on a busy machine the flight's services go first (it only lags)."""
    idle: bool = True
    """Write on Linux's SCHED_IDLE, on cores nothing else wants (receiving stays at --nice, so no publisher waits on it);
    behind by IDLE_LAG_S it writes at --nice until it caught up. Off: always at --nice."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.05 <= self.flush_s <= 60.0:
            raise ValueError(f"flush_s={self.flush_s} must be in [0.05, 60] s")
        if not self.out and self.foxglove_port < 0:
            raise ValueError("out='' and foxglove_port=-1: nothing to do; give --out FILE.mcap and/or --foxglove-port")
        if not 0 <= self.nice <= 19:
            raise ValueError(f"nice={self.nice} must be in [0, 19]")
        if not -1 <= self.foxglove_port <= 65535:
            raise ValueError(f"foxglove_port={self.foxglove_port} must be -1 (off), 0 (a free port) or 1..65535")
        if self.out:
            check_output(Path(self.out), self.overwrite)
        try:
            extra = json.loads(self.meta) if self.meta else {}
        except json.JSONDecodeError as e:
            raise ValueError(f"meta={self.meta[:40]!r} is not JSON: {e}") from None
        if not isinstance(extra, dict) or not all(isinstance(v, str) for v in extra.values()):
            raise ValueError(f"meta={self.meta[:40]!r} must be a JSON object of strings")


def check_output(path: Path, overwrite: bool = False) -> None:
    """At parse time, a ValueError naming the path when the recording could not be written whole."""
    if path.suffix != ".mcap":
        raise ValueError(f"out={str(path)!r} must end in .mcap")
    if path.exists() and not overwrite:
        raise ValueError(f"out={str(path)!r} exists; pass --overwrite or choose another path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"out={str(path)!r}: its folder cannot be made ({e.strerror or e})") from None
    if not os.access(path.parent, os.W_OK):
        raise ValueError(f"out={str(path)!r}: its folder {str(path.parent)!r} is not writable")
    free_mb = shutil.disk_usage(path.parent).free / 2**20
    if free_mb < MIN_FREE_MB:
        raise ValueError(f"out={str(path)!r}: only {free_mb:.0f} MiB free on that disk; a recording needs at least {MIN_FREE_MB} MiB")


class Recorder:
    """Subscribes to ``<ns>/**``; its callback only stamps the receive time and queues the payload."""

    def __init__(self, node: Node, sink: McapSink | None, live: LiveSink | None, layout: Layout) -> None:
        self.node, self.sink, self.live, self.layout = node, sink, live, layout
        self.counts: dict[str, int] = {}
        self.prefix = f"{node.cfg.ns}/"
        self.queue: deque[tuple[int, str, bytes]] = deque()
        self._bad_logged: set[str] = set()
        self._idle = False

        def hand_over(sample: Any, q: deque[tuple[int, str, bytes]] = self.queue) -> None:
            q.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

        self.sub = node.session.declare_subscriber(f"{node.cfg.ns}/**", hand_over)

    def pace(self, idle: bool) -> None:
        """The writing thread on SCHED_IDLE while it keeps up, at its niceness while it is IDLE_LAG_S behind."""
        behind = bool(self.queue) and time.time_ns() - self.queue[0][0] > IDLE_LAG_S * 1e9
        want = idle and not behind
        if want != self._idle and hasattr(os, "SCHED_IDLE"):
            os.sched_setscheduler(0, os.SCHED_IDLE if want else os.SCHED_OTHER, os.sched_param(0))
            self._idle = want
            if behind:
                self.node.counters["fell_behind"] += 1
                log.info("%.0f s behind: writing at nice %d until caught up", IDLE_LAG_S, os.getpriority(os.PRIO_PROCESS, 0))

    def drain(self) -> int:
        """Write what arrived; returns how many messages."""
        n = 0
        while self.queue:
            log_ns, key, payload = self.queue.popleft()
            topic = "/" + key.removeprefix(self.prefix)
            try:
                msg = decode_any(payload)
            except MessageError as e:
                self.node.counters[f"decode_errors{topic}"] += 1
                if topic not in self._bad_logged:
                    self._bad_logged.add(topic)
                    log.warning("not recording a malformed message on %s: %s (further ones there are only counted)", key, e)
                continue
            for r in self.layout.encode(topic, msg, log_ns):
                if self.sink is not None:
                    self.sink.write(r)
                if self.live is not None:
                    self.live.write(r)
            self.counts[topic] = self.counts.get(topic, 0) + 1
            self.node.counters["recorded"] += 1
            n += 1
        return n


def main(cfg: RecorderConfig) -> None:
    if cfg.nice:
        os.nice(cfg.nice)
    layout = Layout(cfg.compress)
    stream = open(cfg.out, "wb") if cfg.out else None  # noqa: SIM115 - closed below, after the summary is written
    meta = {**run_provenance(), "ns": cfg.ns, "clock": cfg.clock, "recorder": cfg.instance or f"recorder-{os.getpid()}",
            "compress": str(cfg.compress).lower(), **(json.loads(cfg.meta) if cfg.meta else {})}
    sink = McapSink(stream, meta, layout=layout) if stream is not None else None
    live = LiveSink(layout, cfg.foxglove_host, cfg.foxglove_port) if cfg.foxglove_port >= 0 else None
    rec: Recorder | None = None
    try:
        with Node("recorder", cfg) as node:
            rec = Recorder(node, sink, live, layout)
            log.info("recording %s/**%s%s", cfg.ns, f" into {cfg.out}" if cfg.out else "",
                     f"; Foxglove live view on ws://{cfg.foxglove_host}:{live.port}" if live else "")
            last_flush = time.monotonic()
            for _ in node.loop(0.05):
                rec.pace(cfg.idle)
                rec.drain()
                if sink is not None and time.monotonic() - last_flush >= cfg.flush_s:
                    sink.flush()
                    last_flush = time.monotonic()
            rec.sub.undeclare()
            rec.drain()
    finally:
        if sink is not None and stream is not None:
            sink.finish()
            stream.close()
        if live is not None:
            live.close()
    if cfg.out and rec is not None:
        log.info("recorded %d messages on %d keys into %s (%.1f MiB)", sum(rec.counts.values()), len(rec.counts), cfg.out,
                 os.path.getsize(cfg.out) / 2**20)


if __name__ == "__main__":
    run_main(main, RecorderConfig, "python -m services.recorder", __doc__ or "")
