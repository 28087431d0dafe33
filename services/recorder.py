"""Recorder: every key of a stack's namespace into one MCAP file that Foxglove opens (layout: services.recording).

    python -m services.recorder --ns aion --connect tcp/127.0.0.1:17447 --out runs/flight.mcap [--compress]

Or ``--record`` on run_stack, sweep and dual_eval. It takes no part in lockstep (it never acks a tick) and sends
nothing but its Health; a malformed message is counted, logged once per key and left out. On SIGINT or SIGTERM the
file is finished with its summary and index; killed outright, it stays readable up to the last second's chunk.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.provenance import run as run_provenance
from aion_msgs import MessageError, decode_any

from .common import Node, ServiceConfig, run_main
from .recording import McapSink

log = logging.getLogger("aion.recorder")
MIN_FREE_MB = 64
"""A recording does not start on a disk with less room than this: it would fail part-way, losing the end."""


@dataclass
class RecorderConfig(ServiceConfig):
    out: str = "runs/recording.mcap"
    """The MCAP file to write (its folder is made; an existing file is not overwritten)."""
    compress: bool = False
    """Camera RGB as PNG (foxglove.CompressedImage) rather than raw; the JSON channels keep every message exactly."""
    flush_s: float = 1.0
    """Close a chunk at least this often: what a kill can lose."""
    overwrite: bool = False
    """Replace an existing file at --out."""
    meta: str = ""
    """A JSON object of strings the driver adds to the recording's metadata (the services' flags, the episodes)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.05 <= self.flush_s <= 60.0:
            raise ValueError(f"flush_s={self.flush_s} must be in [0.05, 60] s")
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

    def __init__(self, node: Node, sink: McapSink) -> None:
        self.node, self.sink = node, sink
        self.prefix = f"{node.cfg.ns}/"
        self.queue: deque[tuple[int, str, bytes]] = deque()
        self._bad_logged: set[str] = set()

        def hand_over(sample: Any, q: deque[tuple[int, str, bytes]] = self.queue, wake: threading.Event = node.wake) -> None:
            q.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))
            wake.set()

        self.sub = node.session.declare_subscriber(f"{node.cfg.ns}/**", hand_over)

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
            self.sink.add(topic, msg, log_ns)
            self.node.counters["recorded"] += 1
            n += 1
        return n


def main(cfg: RecorderConfig) -> None:
    stream = open(cfg.out, "wb")  # noqa: SIM115 - closed below, after the summary is written
    meta = {**run_provenance(), "ns": cfg.ns, "clock": cfg.clock, "recorder": cfg.instance or f"recorder-{os.getpid()}",
            "compress": str(cfg.compress).lower(), **(json.loads(cfg.meta) if cfg.meta else {})}
    sink = McapSink(stream, meta, compress=cfg.compress)
    try:
        with Node("recorder", cfg) as node:
            rec = Recorder(node, sink)
            log.info("recording %s/** into %s", cfg.ns, cfg.out)
            last_flush = time.monotonic()
            for _ in node.loop(0.05):
                rec.drain()
                if time.monotonic() - last_flush >= cfg.flush_s:
                    sink.flush()
                    last_flush = time.monotonic()
            rec.sub.undeclare()
            rec.drain()
    finally:
        sink.finish()
        stream.close()
    total = sum(sink.counts.values())
    log.info("recorded %d messages on %d keys into %s (%.1f MiB)", total, len(sink.counts), cfg.out, os.path.getsize(cfg.out) / 2**20)


if __name__ == "__main__":
    run_main(main, RecorderConfig, "python -m services.recorder", __doc__ or "")
